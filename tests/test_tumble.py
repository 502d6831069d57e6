"""The root's tumble taken out of the PCA space with its heading (a back flip's full
circle, Section 4.1's remedy for large root rotations applied to the pitch): the split
of a rotation, a flip clip's angles without a wrap, and the motion that carries its
tumble as a spline of its own, checked against forward kinematics."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from pydantic import ValidationError
from scipy.spatial.transform import Rotation

from schemas.spec import BasisChoice, JobSpec
from solver.database import MotionDatabase
from solver.kinematics import forward_kinematics
from solver.pca import Basis, build_basis, without_root_heading
from solver.problem import build_problem, split_unknowns, trajectory
from solver.rotation import (
    axis_rotation,
    heading_angle,
    lateral_heading_angle,
    without_heading_and_tumble,
)
from solver.sketch import spec_from_clip
from tests.specs import assert_turned_root_meets_its_poses

FLIP = "88_01"  # CMU subject 8's back flip (ASF/AMC)


@pytest.fixture(scope="module")
def db(mocap_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> MotionDatabase:
    return MotionDatabase(mocap_dir, cache_dir=tmp_path_factory.mktemp("cache"))


@pytest.fixture(scope="module")
def back_flip(db: MotionDatabase) -> JobSpec:
    """88_01 sketched (its basis refused to hold it), then given a basis of the flip
    itself: a new back flip from its own clip, not a comparison with it."""
    made = spec_from_clip(db.load(FLIP), db.get(FLIP), BasisChoice(clips=["90_08"]), FLIP)
    basis = made.basis.model_copy(update={"clips": [FLIP], "exclude": []})
    return made.model_copy(update={"basis": basis})


def test_a_rotation_is_its_heading_its_tumble_and_what_is_left() -> None:
    R = torch.from_numpy(Rotation.random(300, random_state=11).as_matrix())
    free, h, p = without_heading_and_tumble(R)
    turned = axis_rotation("Y", h) @ axis_rotation("X", p) @ free
    torch.testing.assert_close(turned, R, rtol=0, atol=1e-12)
    g = torch.Generator().manual_seed(2)
    h0 = (torch.rand(300, generator=g, dtype=torch.float64) * 2 - 1) * math.pi
    p0 = (torch.rand(300, generator=g, dtype=torch.float64) * 2 - 1) * 0.999 * math.pi
    pure = axis_rotation("Y", h0) @ axis_rotation("X", p0)
    free, h, p = without_heading_and_tumble(pure)
    torch.testing.assert_close(h, h0, rtol=0, atol=1e-12)
    torch.testing.assert_close(p, p0, rtol=0, atol=1e-12)
    torch.testing.assert_close(
        free, torch.eye(3, dtype=R.dtype).expand_as(free), atol=1e-12, rtol=0
    )
    yaw = axis_rotation("Y", h0)
    torch.testing.assert_close(lateral_heading_angle(yaw), heading_angle(yaw), atol=1e-12, rtol=0)


def test_a_back_flip_without_its_tumble_wraps_no_angle(db: MotionDatabase) -> None:
    """88_01 turns a full circle backwards: with the heading alone taken out (read from
    the forward axis, which sweeps through the vertical) the root's angles jump by tens
    of degrees between frames; with the tumble out as well they stay within 10 degrees
    of upright, the tumble comes back unwrapped through -355 degrees and the lateral
    axis' heading moves by less than 20."""
    motion = db.load(FLIP)
    index = list(motion.skeleton.rotation_channel_indices(0))
    heading_only, _, no_tumble = without_root_heading(motion)
    assert not no_tumble.any()
    assert np.degrees(np.abs(np.diff(heading_only.channels[:, index], axis=0)).max()) > 45
    free, heading, tumble = without_root_heading(motion, tumble=True)
    angles = np.degrees(free.channels[:, index])
    assert np.abs(angles).max() < 10 and np.abs(np.diff(angles, axis=0)).max() < 5
    assert math.degrees(tumble[-1] - tumble[0]) == pytest.approx(-355, abs=5)
    assert np.degrees(np.ptp(heading)) < 20
    R = forward_kinematics(free.skeleton, free.channels_tensor()).rotation[:, 0]
    turned = axis_rotation("Y", torch.from_numpy(heading)) @ axis_rotation(
        "X", torch.from_numpy(tumble)
    )
    original = forward_kinematics(motion.skeleton, motion.channels_tensor()).rotation[:, 0]
    torch.testing.assert_close(turned @ R, original, rtol=0, atol=1e-9)


def test_spec_from_a_flip_takes_its_tumble_out(back_flip: JobSpec) -> None:
    assert back_flip.basis.heading == back_flip.basis.tumble == "separate"
    assert back_flip.controls.tumble_deg == pytest.approx(-355, abs=5)
    assert abs(back_flip.controls.turn_deg or 0.0) < 20  # the lateral axis' heading
    with pytest.raises(ValidationError, match=r"needs basis\.heading"):
        BasisChoice(clips=[FLIP], tumble="separate")
    in_basis = back_flip.basis.model_copy(update={"heading": "in_basis", "tumble": "in_basis"})
    with pytest.raises(ValidationError, match=r"tumble_deg needs basis\.tumble"):
        JobSpec.model_validate({**back_flip.model_dump(), "basis": in_basis.model_dump()})


def test_a_tumble_free_basis_says_so_through_a_file(db: MotionDatabase, tmp_path: Path) -> None:
    basis = build_basis(db, [FLIP], dims=6, separate_tumble=True)
    assert basis.separate_heading and basis.separate_tumble
    basis.save(tmp_path / "b.npz")
    assert Basis.load(tmp_path / "b.npz").separate_tumble


def test_the_motion_tumbles_by_its_tumble_spline(db: MotionDatabase, back_flip: JobSpec) -> None:
    """The initial guess of the flip: K more unknowns for the tumble, the root's tumble
    in forward kinematics is the spline's at every sample, it turns the clip's -352
    degrees (from 2.8 to -352.1, the end pose's tumble unwrapped by the control), the
    first and last root rotations are the start and end poses' (the pose constraints'
    rows vanish) and a stack of the job with itself evaluates as the job does."""
    problem = build_problem(db, back_flip)
    K = problem.control_points
    assert problem.sizes()["tumble"] == K
    assert problem.num_unknowns == K * (problem.d + 3 + 2 + 2 + 1 + 1)
    x = problem.initial.clone()
    motion = trajectory(problem, x)
    R = forward_kinematics(problem.skeleton, motion.q[0]).rotation[:, 0]
    _, _, tumble = without_heading_and_tumble(R)
    spline = (split_unknowns(problem, x).tumble @ problem.spline.T)[0].numpy()
    np.testing.assert_allclose(np.unwrap(tumble.numpy()), spline, atol=0.1)
    assert math.degrees(spline[-1] - spline[0]) == pytest.approx(-354.9, abs=0.5)
    assert_turned_root_meets_its_poses(db, problem, back_flip)


SIDE_FLIP = "90_08"  # CMU subject 90's side flip: a full turn about the forward axis


@pytest.fixture(scope="module")
def side_flip(db: MotionDatabase) -> JobSpec:
    """90_08 sketched, in a space of the flip itself."""
    made = spec_from_clip(db.load(SIDE_FLIP), db.get(SIDE_FLIP), BasisChoice(clips=[FLIP]), FLIP)
    basis = made.basis.model_copy(update={"clips": [SIDE_FLIP], "exclude": []})
    return made.model_copy(update={"basis": basis})


def test_a_rotation_is_its_heading_its_roll_and_what_is_left() -> None:
    R = torch.from_numpy(Rotation.random(300, random_state=12).as_matrix())
    free, h, p = without_heading_and_tumble(R, "forward")
    turned = axis_rotation("Y", h) @ axis_rotation("Z", p) @ free
    torch.testing.assert_close(turned, R, rtol=0, atol=1e-12)
    g = torch.Generator().manual_seed(3)
    h0 = (torch.rand(300, generator=g, dtype=torch.float64) * 2 - 1) * math.pi
    p0 = (torch.rand(300, generator=g, dtype=torch.float64) * 2 - 1) * 0.999 * math.pi
    free, h, p = without_heading_and_tumble(
        axis_rotation("Y", h0) @ axis_rotation("Z", p0), "forward"
    )
    torch.testing.assert_close(h, h0, rtol=0, atol=1e-12)
    torch.testing.assert_close(p, p0, rtol=0, atol=1e-12)
    torch.testing.assert_close(
        free, torch.eye(3, dtype=R.dtype).expand_as(free), atol=1e-12, rtol=0
    )
    with pytest.raises(ValueError, match="tumble axis"):
        without_heading_and_tumble(R, "vertical")


def test_a_side_flip_without_its_roll_wraps_no_angle(db: MotionDatabase) -> None:
    """90_08 turns a full circle about its forward axis: taken out about the lateral
    axis its remainder swings through tens of degrees a frame (the lateral axis' heading
    sweeps 335 degrees); about the forward axis the roll comes back unwrapped through
    -360 degrees, the forward axis' heading moves by 67 and what is left stays within
    40 degrees of upright (the take is no pure side flip)."""
    motion = db.load(SIDE_FLIP)
    index = list(motion.skeleton.rotation_channel_indices(0))
    lateral, lateral_heading, _ = without_root_heading(motion, tumble=True)
    assert math.degrees(np.ptp(lateral_heading)) > 180
    free, heading, roll = without_root_heading(motion, tumble=True, tumble_axis="forward")
    assert math.degrees(roll[-1] - roll[0]) == pytest.approx(-360, abs=5)
    assert math.degrees(np.ptp(heading)) < 90
    steps = np.degrees(np.abs(np.diff(free.channels[:, index], axis=0))).max()
    assert steps < 15 < np.degrees(np.abs(np.diff(lateral.channels[:, index], axis=0))).max()
    R = forward_kinematics(free.skeleton, free.channels_tensor()).rotation[:, 0]
    upright = torch.rad2deg(torch.arccos(R[:, 1, 1].clamp(-1, 1)))
    assert float(upright.max()) < 40
    turned = axis_rotation("Y", torch.from_numpy(heading)) @ axis_rotation(
        "Z", torch.from_numpy(roll)
    )
    original = forward_kinematics(motion.skeleton, motion.channels_tensor()).rotation[:, 0]
    torch.testing.assert_close(turned @ R, original, rtol=0, atol=1e-9)


def test_spec_from_a_side_flip_takes_its_roll_out(side_flip: JobSpec, back_flip: JobSpec) -> None:
    assert side_flip.basis.tumble == "separate" and side_flip.basis.tumble_axis == "forward"
    assert side_flip.controls.tumble_deg == pytest.approx(-360, abs=5)
    assert back_flip.basis.tumble_axis == "lateral"


def test_the_side_flip_rolls_by_its_tumble_spline(db: MotionDatabase, side_flip: JobSpec) -> None:
    """The initial guess of the side flip rolls about the forward axis by the spline at
    every sample, through the clip's full turn, from the start pose's root rotation to
    the end pose's."""
    problem = build_problem(db, side_flip)
    assert problem.basis.tumble_axis == "forward"
    x = problem.initial.clone()
    motion = trajectory(problem, x)
    R = forward_kinematics(problem.skeleton, motion.q[0]).rotation[:, 0]
    _, _, roll = without_heading_and_tumble(R, "forward")
    spline = (split_unknowns(problem, x).tumble @ problem.spline.T)[0].numpy()
    np.testing.assert_allclose(np.unwrap(roll.numpy()), spline, atol=0.1)
    assert math.degrees(spline[-1] - spline[0]) == pytest.approx(-360, abs=5)
    assert_turned_root_meets_its_poses(db, problem, side_flip)
