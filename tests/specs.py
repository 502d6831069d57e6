"""Job specs the tests solve: CMU 13_11 sketched by ``spec-from-clip`` with the basis of
its two nearest jumps of subject 13 (13_13, 13_39, 13_40); and what every problem whose
root turns by splines of its own must meet at its ends."""

from __future__ import annotations

import torch

from schemas.spec import BasisChoice, JobSpec
from solver.check import database_poses, resolve_pose
from solver.database import MotionDatabase
from solver.kinematics import forward_kinematics
from solver.problem import Problem, stack_problems, trajectory
from solver.sketch import spec_from_clip
from solver.synthesis import StageEvaluator

BASIS = ["13_13", "13_39", "13_40"]


def sketch_13_11(db: MotionDatabase, frames: int | None = None, **solver: object) -> JobSpec:
    """The spec of 13_11's first ``frames`` frames (all: the whole forward jump) with the
    solver options ``solver`` changed (e.g. ``sample_fps=15.0, control_points=10``)."""
    motion = db.load("13_11")
    if frames is not None:
        motion = motion.slice_frames(0, frames)
    made = spec_from_clip(motion, db.get("13_11"), BasisChoice(clips=BASIS), "13_11")
    return made.model_copy(update={"solver": made.solver.model_copy(update=solver)})


def assert_turned_root_meets_its_poses(db: MotionDatabase, problem: Problem, spec: JobSpec) -> None:
    """At the initial guess: the first and last root rotations are the start and end
    poses' (to 1e-6), stage 1's pose rows vanish, and a stack of the problem with itself
    evaluates as the problem does."""
    x = problem.initial.clone()
    R = forward_kinematics(problem.skeleton, trajectory(problem, x).q[0]).rotation[:, 0]
    poses = database_poses(db)
    for sample, pose in ((0, spec.start_pose), (-1, spec.end_pose)):
        channels = resolve_pose(pose, problem.skeleton, poses, "pose")
        wanted = forward_kinematics(problem.skeleton, torch.from_numpy(channels)[None])
        torch.testing.assert_close(R[sample], wanted.rotation[0, 0], rtol=0, atol=1e-6)
    cons = StageEvaluator(problem, 1).evaluate(x)[3]
    rows = [i for i, f in enumerate(cons.eq_families) if f in ("start_pose", "end_pose")]
    assert float(cons.eq[0, rows].abs().max()) < 1e-9
    both = stack_problems([problem, problem])
    stacked = StageEvaluator(both, 1).evaluate(torch.cat([x, x]))[3]
    torch.testing.assert_close(stacked.eq[1], cons.eq[0], rtol=1e-10, atol=1e-12)
