"""What every solver benchmark starts with."""

from __future__ import annotations

import json
import os
import platform
from pathlib import Path

import torch

from solver.database import MotionDatabase


def single_thread_database() -> MotionDatabase:
    """One torch thread (times compare across runs and machines) and the database of
    ``LOWDIM_MOCAP_DIR`` (cache in ``LOWDIM_CACHE_DIR`` when set)."""
    torch.set_num_threads(1)
    mocap = os.environ.get("LOWDIM_MOCAP_DIR")
    if not mocap:
        raise SystemExit("set LOWDIM_MOCAP_DIR to the motion-capture folder")
    return MotionDatabase(Path(mocap), cache_dir=os.environ.get("LOWDIM_CACHE_DIR"))


RESULTS = Path(__file__).parent / "results"


def single_thread_machine() -> dict[str, object]:
    """What a one-thread solver benchmark ran on, for its results file."""
    return {"platform": platform.platform(), "cpus": os.cpu_count(), "torch_threads": 1}


def write_results(name: str, out: dict[str, object]) -> Path:
    """Write ``out`` to ``bench/results/NAME`` (JSON) and say where."""
    RESULTS.mkdir(exist_ok=True)
    path = RESULTS / name
    path.write_text(json.dumps(out, indent=2) + "\n", encoding="utf-8")
    print(f"wrote {path}")
    return path
