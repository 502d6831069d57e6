"""Shared fixtures. Real clips come from ``LOWDIM_MOCAP_DIR`` (the Makefile points it at
the curated CMU copy); tests that need them fail loudly when it is missing, since a
skipped data test proves nothing."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from schemas.spec import JobSpec
from solver.database import MotionDatabase
from tests.specs import sketch_13_11


def _mocap_dir() -> Path:
    value = os.environ.get("LOWDIM_MOCAP_DIR")
    if not value:
        raise RuntimeError("set LOWDIM_MOCAP_DIR to the motion-capture folder (make test does)")
    path = Path(value)
    if not (path / "MANIFEST.tsv").is_file():
        raise RuntimeError(f"LOWDIM_MOCAP_DIR={value} holds no MANIFEST.tsv")
    return path


@pytest.fixture(scope="session")
def mocap_dir() -> Path:
    """The motion-capture database folder."""
    return _mocap_dir()


@pytest.fixture(scope="module")
def db(mocap_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> MotionDatabase:
    """The database with an index cache of the test module's own."""
    return MotionDatabase(mocap_dir, cache_dir=tmp_path_factory.mktemp("cache"))


@pytest.fixture(scope="module")
def jump_spec(db: MotionDatabase) -> JobSpec:
    """13_11's whole forward jump, sketched, on a coarse grid: 15 samples per second and
    10 control points (a small problem for unit tests)."""
    return sketch_13_11(db, sample_fps=15.0, control_points=10)


def all_bvh_clips() -> list[Path]:
    """Every BVH file of the database, for parametrized tests."""
    return sorted(_mocap_dir().glob("*/*.bvh"))
