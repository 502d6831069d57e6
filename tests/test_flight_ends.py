"""Motions that begin or end in the air (a run): the flight's parabola starts from the
start pose's centre of mass (or ends at the end pose's), with no stance on that side."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from schemas.spec import BasisChoice, JobSpec
from solver.database import MotionDatabase
from solver.dynamics import GRAVITY, center_of_mass
from solver.problem import build_problem, trajectory
from solver.sketch import spec_from_clip
from solver.synthesis import StageEvaluator


@pytest.fixture(scope="module")
def db(mocap_dir, tmp_path_factory) -> MotionDatabase:
    return MotionDatabase(mocap_dir, cache_dir=tmp_path_factory.mktemp("cache"))


@pytest.fixture(scope="module")
def run(db: MotionDatabase) -> JobSpec:
    """CMU 09_02 from its first lift-off (frame 10) sketched: it starts and ends in the
    air."""
    airborne = db.load("09_02").slice_frames(10)
    spec = spec_from_clip(airborne, db.get("09_02"), BasisChoice(clips=["09_01"]), "09_02")
    return spec.model_copy(
        update={"solver": spec.solver.model_copy(update={"sample_fps": 30.0, "control_points": 10})}
    )


def test_a_run_that_starts_and_ends_in_the_air_is_ballistic_at_its_poses(
    db: MotionDatabase, run: JobSpec
) -> None:
    assert run.phases[0].is_flight and not run.phases[1].is_flight
    problem = build_problem(db, run)
    first = 0  # the flight that begins the motion
    assert int(problem.lift_off[first]) == 0
    assert bool((problem.velocity_weights[first, 0] == 0).all())
    assert bool((problem.velocity_weights[first, 1] != 0).any())
    with torch.no_grad():
        motion = trajectory(problem, problem.initial)
        touchdown = int(problem.touchdown[first])
        samples = torch.arange(0, touchdown + 1)
        com = center_of_mass(problem.body, motion.q[:, samples])[0]
    t = problem.times[samples].numpy()
    for axis in range(3):
        fit = np.polyfit(t, com[:, axis].numpy(), 2)
        assert fit[0] == pytest.approx(0.5 * float(GRAVITY[axis]), abs=1e-8)
    # no stance before the first flight: its side of the velocity gap is no constraint
    assert bool((motion.velocity_gap[0, first, 0] == 0).all())
    assert float(motion.velocity_gap[0, first, 1].abs().max()) > 0
    # it ends in the air too: the last parabola ends at the end pose's centre of mass
    assert run.phases[-1].is_flight
    last = problem.flights - 1
    assert int(problem.touchdown[last]) == problem.samples - 1
    assert bool((motion.velocity_gap[0, last, 1] == 0).all())
    with torch.no_grad():
        tail = torch.arange(int(problem.lift_off[last]), problem.samples)
        com = center_of_mass(problem.body, motion.q[:, tail])[0]
    fit = np.polyfit(problem.times[tail].numpy(), com[:, 1].numpy(), 2)
    assert fit[0] == pytest.approx(0.5 * float(GRAVITY[1]), abs=1e-8)
    with torch.no_grad():
        _, _, terms, cons = StageEvaluator(problem, 2).evaluate(problem.initial)
    assert bool(torch.isfinite(terms.total).all()) and bool(torch.isfinite(cons.eq).all())


def test_a_motion_all_in_the_air_is_refused(db: MotionDatabase, run: JobSpec) -> None:
    flight = run.phases[0]
    airborne = run.model_copy(update={"phases": [flight]})
    with pytest.raises(ValueError, match="needs a phase on the ground"):
        build_problem(db, airborne)
