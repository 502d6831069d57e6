"""The root's heading taken out of the PCA space (Section 4.1, for turns larger than the
basis clips'): the split of a rotation, the heading-free basis, and the motion that
carries its heading as a spline of its own, checked against forward kinematics."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from schemas.spec import BasisChoice, JobSpec
from solver.bvh import format_bvh, parse_bvh
from solver.database import MotionDatabase
from solver.feasibility import problem_conflicts
from solver.kinematics import forward_kinematics, local_rotations
from solver.pca import Basis, build_basis, load_prepared, without_root_heading
from solver.problem import (
    build_problem,
    initial_heading_path,
    phase_bounds,
    split_unknowns,
    trajectory,
)
from solver.rotation import axis_rotation, heading_angle, without_heading
from solver.sketch import spec_from_clip
from solver.synthesis import sample_motion
from tests.specs import assert_turned_root_meets_its_poses

TURN_BASIS = ["91_46", "91_51"]  # jump turns of 98 and 92 degrees


@pytest.fixture(scope="module")
def db(mocap_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> MotionDatabase:
    return MotionDatabase(mocap_dir, cache_dir=tmp_path_factory.mktemp("cache"))


@pytest.fixture(scope="module")
def half_turn(db: MotionDatabase) -> JobSpec:
    """CMU 91_53, a 176 degree jump turn, sketched with a basis of the 92-98 degree turns
    and the heading taken out of it."""
    made = spec_from_clip(db.load("91_53"), db.get("91_53"), BasisChoice(clips=TURN_BASIS), "91_53")
    basis = made.basis.model_copy(update={"heading": "separate"})
    return made.model_copy(update={"basis": basis})


def test_a_rotation_is_its_heading_after_its_heading_free_part() -> None:
    R = torch.from_numpy(Rotation.random(200, random_state=7).as_matrix())
    free, h = without_heading(R)
    torch.testing.assert_close(axis_rotation("Y", h) @ free, R, rtol=0, atol=1e-12)
    torch.testing.assert_close(
        heading_angle(free), torch.zeros(200, dtype=R.dtype), atol=1e-12, rtol=0
    )
    torch.testing.assert_close(h, heading_angle(R))


def test_a_clip_without_its_root_heading_keeps_everything_else(db: MotionDatabase) -> None:
    """91_58 turns 265 degrees: without its heading the root faces +Z in every frame,
    the heading comes back unwrapped, the heading times the free rotation is the clip's
    root rotation, and no other channel changes."""
    (clip,) = load_prepared(db, ["91_58"], 30.0)
    free, heading, _ = without_root_heading(clip.motion)
    q, q_free = clip.motion.channels_tensor(), free.channels_tensor()
    R, R_free = (
        local_rotations(clip.motion.skeleton, q)[:, 0],
        local_rotations(free.skeleton, q_free)[:, 0],
    )
    assert float(heading_angle(R_free).abs().max()) < 1e-9
    turned = axis_rotation("Y", torch.from_numpy(heading)) @ R_free
    torch.testing.assert_close(turned, R, rtol=0, atol=1e-9)
    assert math.degrees(heading[-1] - heading[0]) == pytest.approx(265, abs=10)
    assert np.abs(np.diff(heading)).max() < 0.5  # unwrapped
    others = [
        i for i in range(q.shape[1]) if i not in clip.motion.skeleton.rotation_channel_indices(0)
    ]
    assert torch.equal(q[:, others], q_free[:, others])


def test_a_heading_free_basis_says_so_and_keeps_it_through_a_file(
    db: MotionDatabase, tmp_path: Path
) -> None:
    basis = build_basis(db, TURN_BASIS, dims=6, separate_heading=True)
    assert basis.separate_heading
    assert not build_basis(db, TURN_BASIS, dims=6).separate_heading
    basis.save(tmp_path / "b.npz")
    assert Basis.load(tmp_path / "b.npz").separate_heading


def test_spec_from_clip_unwraps_the_turn(db: MotionDatabase) -> None:
    made = spec_from_clip(db.load("91_58"), db.get("91_58"), BasisChoice(clips=TURN_BASIS), "91_58")
    assert made.controls.turn_deg == pytest.approx(265, abs=10)


def test_the_motion_turns_by_its_heading_spline(db: MotionDatabase, half_turn: JobSpec) -> None:
    """At the initial guess the root's heading from forward kinematics of the sampled
    motion is the heading spline at every sample, the motion turns the 176 degrees the
    basis (turns up to 98) could not hold, its first and last root rotations are the
    start and end poses' (so the heading rows of the pose constraints vanish), and a
    stack of the job with itself evaluates as the job does."""
    problem = build_problem(db, half_turn)
    # K control points each of d coefficients, the root, swivels, heel lifts, heading.
    assert problem.num_unknowns == problem.control_points * (problem.d + 3 + 2 + 2 + 1)
    x = problem.initial.clone()
    motion = trajectory(problem, x)
    R = forward_kinematics(problem.skeleton, motion.q[0]).rotation[:, 0]
    heading = np.unwrap(heading_angle(R).numpy())
    spline = (split_unknowns(problem, x).heading @ problem.spline.T)[0].numpy()
    np.testing.assert_allclose(heading - heading[0], spline - spline[0], atol=1e-3)
    assert math.degrees(spline[-1] - spline[0]) == pytest.approx(176, abs=3)
    assert_turned_root_meets_its_poses(db, problem, half_turn)


def test_a_full_turn_more_is_asked_by_the_turn_control(
    db: MotionDatabase, half_turn: JobSpec
) -> None:
    """The end pose faces the same way after 176 or 536 degrees: ``controls.turn_deg``
    says which, and the heading spline of the initial guess turns that far."""
    more = half_turn.model_copy(
        update={"controls": half_turn.controls.model_copy(update={"turn_deg": 536.0})}
    )
    problem = build_problem(db, more)
    spline = (split_unknowns(problem, problem.initial).heading @ problem.spline.T)[0].numpy()
    assert math.degrees(spline[-1] - spline[0]) == pytest.approx(536, abs=3)
    assert math.degrees(float(problem.headings[0, 1] - problem.headings[0, 0])) == pytest.approx(
        536, abs=3
    )


def test_the_initial_heading_turns_in_the_air(db: MotionDatabase, half_turn: JobSpec) -> None:
    """The initial guess turns across the flight, as the stances' targets face, not
    evenly over the standing before and after it."""
    times = np.linspace(0.0, float(phase_bounds(half_turn)[-1]), 400)
    path = initial_heading_path(half_turn, times, 0.0, math.radians(176.0))
    lift_off, touchdown = phase_bounds(half_turn)[1:3]
    in_air = np.interp(touchdown, times, path) - np.interp(lift_off, times, path)
    assert path[0] == 0.0 and path[-1] == pytest.approx(math.radians(176.0))
    assert in_air > 0.9 * math.radians(176.0)
    standing = path[times <= lift_off]
    assert float(np.ptp(standing)) < 0.05 * math.radians(176.0)


def test_the_360_example_turns_a_full_circle_in_its_bvh(db: MotionDatabase) -> None:
    """The example's initial guess, written out as BVH frames at 30 fps and read back,
    turns 360 degrees: the output path composes the heading as the solver's samples do."""
    example = Path(__file__).parent.parent / "examples" / "jump_turn_360.json"
    spec = JobSpec.model_validate_json(example.read_text(encoding="utf-8"))
    problem = build_problem(db, spec)
    assert problem.separate_heading and max(problem.basis.clips) == "91_53"
    motion = parse_bvh(format_bvh(sample_motion(problem, problem.initial[0], 30.0)))
    R = local_rotations(motion.skeleton, motion.channels_tensor())[:, 0]
    heading = np.unwrap(heading_angle(R).numpy())
    assert math.degrees(heading[-1] - heading[0]) == pytest.approx(360.0, abs=0.5)


def test_a_foot_down_through_phases_keeps_one_target(db: MotionDatabase) -> None:
    """91_58's landing foot pivots 9 degrees while down through two phases: the sketch
    gives it one place and facing for both, so the spec asks nothing impossible."""
    made = spec_from_clip(db.load("91_58"), db.get("91_58"), BasisChoice(clips=TURN_BASIS), "91_58")
    for before, after in zip(made.phases, made.phases[1:], strict=False):
        kept = {c.limb: c for c in before.contacts}
        for contact in after.contacts:
            if contact.limb in kept:
                assert contact.position == kept[contact.limb].position
                assert contact.facing_deg == kept[contact.limb].facing_deg
    assert problem_conflicts(build_problem(db, made)) == ()
