"""Preprocessing (Section 4.1): facing +Z, resampling, continuous Euler angles, spikes,
half-turn flips."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from solver.database import MotionDatabase
from solver.kinematics import forward_kinematics, local_rotations
from solver.motion import Motion
from solver.preprocess import (
    continue_half_turns,
    continuous_euler,
    face_positive_z,
    remove_rotation_spikes,
    resample,
    unwrap_channels,
)
from solver.rotation import euler_to_matrix, heading_angle, matrix_to_euler


@pytest.fixture(scope="module")
def db(mocap_dir, tmp_path_factory) -> MotionDatabase:
    return MotionDatabase(mocap_dir, cache_dir=tmp_path_factory.mktemp("cache"))


def world_positions(motion: Motion) -> torch.Tensor:
    return forward_kinematics(motion.skeleton, motion.channels_tensor()).position


@pytest.mark.parametrize("clip", ["91_58", "13_11", "07_01"])
def test_face_positive_z_is_a_rigid_turn_to_plus_z(db: MotionDatabase, clip: str) -> None:
    motion = db.load(clip)
    turned = face_positive_z(motion)
    R_root = forward_kinematics(turned.skeleton, turned.channels_tensor()).rotation[:, 0]
    assert abs(float(heading_angle(R_root[0]))) < 1e-9
    root = turned.root_position()
    assert np.allclose(root[0, [0, 2]], 0.0, atol=1e-12)
    assert root[0, 1] == pytest.approx(motion.root_position()[0, 1])
    before, after = world_positions(motion), world_positions(turned)
    # A turn about the vertical plus a shift: heights and every distance stay.
    assert torch.allclose(before[..., 1], after[..., 1], atol=1e-9)
    d_before = (before[:, :, None] - before[:, None]).norm(dim=-1)
    d_after = (after[:, :, None] - after[:, None]).norm(dim=-1)
    assert torch.allclose(d_before, d_after, atol=1e-9)
    across_before = (before[1:] - before[:1]).norm(dim=-1)
    across_after = (after[1:] - after[:1]).norm(dim=-1)
    assert torch.allclose(across_before, across_after, atol=1e-9)


def test_resample_keeps_the_poses_at_shared_instants(db: MotionDatabase) -> None:
    motion = db.load("16_01")  # 120 fps after the database's correction
    down = resample(motion, 30.0)
    assert down.fps == pytest.approx(30.0)
    assert down.num_frames == math.floor(motion.duration * 30.0 + 1e-9) + 1
    assert torch.allclose(world_positions(down), world_positions(motion)[::4], atol=1e-9)


def test_resample_interpolates_between_frames(db: MotionDatabase) -> None:
    motion = db.load("09_01").slice_frames(0, 40).replace(frame_time=1.0 / 120.0)
    up = resample(motion, 240.0)
    P, Q = world_positions(motion), world_positions(up)
    assert torch.allclose(Q[::2], P, atol=1e-9)
    midpoint = 0.5 * (P[:-1] + P[1:])
    half_chord = 0.5 * (P[1:] - P[:-1]).norm(dim=-1)
    # Each joint's midway position lies between its neighbouring frames' positions.
    gap = (Q[1::2] - midpoint).norm(dim=-1)
    assert bool((gap <= half_chord + 1e-6).all())
    assert float(gap.median()) < 1e-3


def test_resample_rejects_bad_rates(db: MotionDatabase) -> None:
    with pytest.raises(ValueError, match="fps"):
        resample(db.load("09_01"), 0.0)


def test_continuous_euler_removes_wraps_and_keeps_rotations() -> None:
    rng = np.random.default_rng(0)
    t = np.linspace(0.0, 4.0 * math.pi, 200)
    smooth = np.stack((t, 0.3 * np.sin(t), -1.5 * t), axis=1)
    wrapped = (smooth + math.pi) % (2.0 * math.pi) - math.pi
    flip = rng.random(200) < 0.3  # replace some frames by the equivalent triple
    wrapped[flip] = np.stack(
        (wrapped[flip, 0] + math.pi, math.pi - wrapped[flip, 1], wrapped[flip, 2] + math.pi), axis=1
    )
    fixed = continuous_euler(wrapped, "ZXY")
    assert np.abs(np.diff(fixed, axis=0)).max() < 0.2
    np.testing.assert_allclose(fixed - fixed[0] + smooth[0], smooth, atol=1e-9)
    R_in = euler_to_matrix(torch.from_numpy(wrapped), "ZXY")
    R_out = euler_to_matrix(torch.from_numpy(fixed), "ZXY")
    assert torch.allclose(R_in, R_out, atol=1e-12)


def test_unwrap_channels_keeps_every_rotation(db: MotionDatabase) -> None:
    motion = db.load("91_46")
    fixed = unwrap_channels(motion)
    assert torch.allclose(world_positions(motion), world_positions(fixed), atol=1e-9)


def test_remove_rotation_spikes_repairs_single_frame_flips(db: MotionDatabase) -> None:
    motion = db.load("09_01").slice_frames(0, 30)
    skeleton = motion.skeleton
    knee = skeleton.index("rShin")
    values = np.array(motion.channels, copy=True)
    idx = list(skeleton.rotation_channel_indices(knee))
    values[15, idx] += np.radians([0.0, 90.0, 0.0])
    spiky = motion.replace(channels=values)
    repaired = remove_rotation_spikes(spiky)
    R = local_rotations(skeleton, repaired.channels_tensor())[:, knee]
    R_ref = local_rotations(skeleton, motion.channels_tensor())[:, knee]
    assert float((R[15] - R_ref[15]).abs().max()) < 0.02
    untouched = [t for t in range(30) if t != 15]
    assert torch.equal(
        R[untouched], local_rotations(skeleton, spiky.channels_tensor())[untouched, knee]
    )


def _flipped(motion: Motion, joint: int, frames: slice, axis: np.ndarray) -> Motion:
    """``motion`` with ``joint``'s rotation turned half a turn about ``axis`` (its own
    frame) over ``frames``."""
    skeleton = motion.skeleton
    idx = list(skeleton.rotation_channel_indices(joint))
    order = skeleton.rotation_order(joint)
    R = local_rotations(skeleton, motion.channels_tensor())[:, joint]
    u = torch.tensor(axis / np.linalg.norm(axis))
    H = 2.0 * torch.outer(u, u) - torch.eye(3, dtype=torch.float64)  # pi about u
    values = np.array(motion.channels, copy=True)
    values[frames, idx] = matrix_to_euler(R[frames] @ H, order).numpy()
    return motion.replace(channels=values)


def _largest_turn(motion: Motion, joint: int) -> float:
    R = local_rotations(motion.skeleton, motion.channels_tensor())[:, joint]
    cosine = 0.5 * (torch.einsum("tij,tij->t", R[:-1], R[1:]) - 1.0)
    return float(torch.arccos(cosine.clamp(-1.0, 1.0)).max())


@pytest.mark.parametrize("comes_back", [False, True])
def test_continue_half_turns_undoes_a_twist_about_the_bone(
    db: MotionDatabase, comes_back: bool
) -> None:
    motion = db.load("13_11").slice_frames(0, 60)
    skeleton = motion.skeleton
    shin = skeleton.index("lShin")
    bone = skeleton.offsets[skeleton.children(shin)[0]]
    frames = slice(20, 35) if comes_back else slice(20, None)
    flipped = _flipped(motion, shin, frames, bone)
    assert _largest_turn(flipped, shin) > math.radians(170)
    repaired, flips = continue_half_turns(flipped)
    assert [(f.joint, f.frame) for f in flips] == [("lShin", 20)] + (
        [("lShin", 35)] if comes_back else []
    )
    R = local_rotations(skeleton, repaired.channels_tensor())
    R_true = local_rotations(skeleton, motion.channels_tensor())
    assert float((R - R_true).abs().max()) < 1e-9
    # The angles are continuous: no channel jumps by the half turn.
    idx = list(skeleton.rotation_channel_indices(shin))
    assert np.abs(np.diff(repaired.channels[:, idx], axis=0)).max() < math.radians(10)


def test_continue_half_turns_leaves_other_fast_turns_alone(db: MotionDatabase) -> None:
    motion = db.load("13_11").slice_frames(0, 60)
    skeleton = motion.skeleton
    shin = skeleton.index("lShin")
    bone = skeleton.offsets[skeleton.children(shin)[0]]
    across = np.cross(bone, [1.0, 0.0, 0.0])  # a half turn no twist of the bone explains
    turned = _flipped(motion, shin, slice(20, None), across)
    unchanged, flips = continue_half_turns(turned)
    assert flips == () and unchanged is turned
    clean, none = continue_half_turns(motion)
    assert none == () and clean is motion


def test_the_back_flips_left_foot_is_turned_back_at_load(db: MotionDatabase) -> None:
    """88_01's left foot flips 176 degrees about its bone at frame 75 and stays so."""
    record = db.get("88_01")
    assert any(
        note.startswith("lfoot flipped by 176 deg at frame 75") for note in record.corrections
    )
    motion = db.load("88_01")
    skeleton = motion.skeleton
    assert _largest_turn(motion, skeleton.index("lfoot")) < math.radians(40)
    # Both feet land flat: their world rotations differ after the landing as before it.
    R = forward_kinematics(skeleton, motion.channels_tensor()).rotation
    left, right = skeleton.index("lfoot"), skeleton.index("rfoot")
    relative = R[:, right].transpose(-1, -2) @ R[:, left]
    angle = torch.arccos(((relative.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1))
    assert float(angle[[10, 30]].max()) < math.radians(55)
    assert float(angle[[120, 150, 200]].max()) < math.radians(60)
    assert all("flipped" not in n for n in db.get("13_11").corrections)
