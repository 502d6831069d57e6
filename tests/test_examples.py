"""Every example spec in ``examples/`` is a valid job spec whose problem builds on the
database, with its basis clips apart from its character's clip."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from schemas.spec import JobSpec
from solver.constraints import pose_constraints
from solver.database import MotionDatabase
from solver.problem import build_problem, stack_problems, trajectory

EXAMPLES = sorted((Path(__file__).parent.parent / "examples").glob("*.json"))


@pytest.fixture(scope="module")
def db(mocap_dir, tmp_path_factory) -> MotionDatabase:
    return MotionDatabase(mocap_dir, cache_dir=tmp_path_factory.mktemp("cache"))


def test_there_are_examples() -> None:
    assert len(EXAMPLES) >= 2


@pytest.mark.parametrize("path", EXAMPLES, ids=[p.stem for p in EXAMPLES])
def test_example_builds(path: Path, db: MotionDatabase) -> None:
    spec = JobSpec.model_validate(json.loads(path.read_text(encoding="utf-8")))
    problem = build_problem(db, spec)
    assert spec.character.clip not in problem.basis.clips
    assert problem.num_unknowns == problem.initial.numel()
    assert problem.flights == sum(phase.is_flight for phase in spec.phases)
    # The initial guess interpolates the start and end poses: it meets them exactly,
    # within the unknowns' bounds (a pose beyond a bound would leave its row violated
    # for good).
    stacked = stack_problems([problem])
    rows, _ = pose_constraints(stacked, stacked.initial, trajectory(stacked, stacked.initial))
    assert float(rows.abs().max()) < 1e-9
