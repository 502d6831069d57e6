"""Preprocessing of clips before PCA (the paper's Section 4.1).

Because the root orientation is part of the PCA basis, every clip is first turned so
the character starts facing +Z with its root above the origin; clips are brought to one
frame rate; Euler angles are made continuous in time so that no channel jumps by 2*pi
(or flips to the equivalent triple) between frames, which PCA and splines would read as
motion.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from solver.kinematics import local_rotations
from solver.motion import Motion
from solver.rotation import (
    axis_rotation,
    euler_alternative,
    heading_angle,
    matrix_to_euler,
    matrix_to_quaternion,
    quaternion_slerp,
    quaternion_to_matrix,
)
from solver.skeleton import FloatArray, Skeleton

TWO_PI = 2.0 * math.pi
# Radians between two frames beyond which a joint has flipped (continue_half_turns):
# half a turn less a frame's real motion. Outside such flips the database's fastest
# turns in a frame are 127-131 degrees, the toes and feet of the two acrobatic takes,
# glitches too but ones that come back over several frames, which this leaves alone.
HALF_TURN_THRESHOLD = math.radians(150.0)


def _nearest_equivalent(angles: FloatArray, reference: FloatArray) -> FloatArray:
    """Shift each angle by a multiple of 2*pi to be nearest ``reference`` (same shapes)."""
    return angles + TWO_PI * np.round((reference - angles) / TWO_PI)


def closest_euler(angles: FloatArray, reference: FloatArray, order: str) -> FloatArray:
    """The Euler triple of each rotation nearest (L1) to ``reference``.

    angles, reference: ``(..., 3)`` radians of one three-axis ``order``. Of the two
    equivalent triples (:func:`solver.rotation.euler_alternative`), each shifted by
    multiples of 2*pi towards ``reference``, the nearer one is returned; rotations are
    unchanged.
    """
    angles = np.asarray(angles, dtype=np.float64)
    a = _nearest_equivalent(angles, reference)
    alternative = euler_alternative(torch.from_numpy(angles.copy()), order).numpy()
    b = _nearest_equivalent(alternative, reference)
    closer_b = np.abs(b - reference).sum(-1, keepdims=True) < np.abs(a - reference).sum(
        -1, keepdims=True
    )
    return np.where(closer_b, b, a)


def continuous_euler(angles: FloatArray, order: str) -> FloatArray:
    """Make Euler triples continuous in time: each frame takes the triple nearest the
    previous frame's (:func:`closest_euler`).

    angles: ``(T, ..., 3)`` radians of one three-axis ``order``.
    """
    out = np.array(angles, dtype=np.float64, copy=True)
    for t in range(1, out.shape[0]):
        out[t] = closest_euler(out[t], out[t - 1], order)
    return out


def unwrap_channels(motion: Motion) -> Motion:
    """Continuous rotation channels for every joint (see :func:`continuous_euler`).

    Joints with fewer than three rotation channels are unwrapped by 2*pi only.
    """
    values = np.array(motion.channels, copy=True)
    skeleton = motion.skeleton
    groups: dict[str, list[tuple[int, ...]]] = {}
    for j in range(skeleton.num_joints):
        idx = skeleton.rotation_channel_indices(j)
        if len(idx) == 3:
            groups.setdefault(skeleton.rotation_order(j), []).append(idx)
        elif idx:
            values[:, list(idx)] = np.unwrap(values[:, list(idx)], axis=0)
    # Joints sharing an order are made continuous together: (T, joints, 3) at once.
    for order, joints in groups.items():
        index = np.array(joints)
        values[:, index] = continuous_euler(values[:, index], order)
    return motion.replace(channels=values)


def _set_rotation(skeleton: Skeleton, joint: int, values: FloatArray, R: torch.Tensor) -> None:
    """Write rotations ``(T, 3, 3)`` of ``joint`` into ``values`` ``(T, C)`` in the joint's
    order, choosing the Euler triples nearest the angles they replace."""
    order = skeleton.rotation_order(joint)
    if len(order) != 3:
        raise ValueError(
            f"joint {skeleton.names[joint]} needs three rotation channels, has {order!r}"
        )
    idx = list(skeleton.rotation_channel_indices(joint))
    values[:, idx] = closest_euler(matrix_to_euler(R, order).numpy(), values[:, idx], order)


def _root_translation_indices(skeleton: Skeleton) -> list[int]:
    idx = skeleton.position_channel_indices(0)
    if sorted(idx) != ["X", "Y", "Z"]:
        raise ValueError("the root needs Xposition, Yposition and Zposition channels")
    return [idx["X"], idx["Y"], idx["Z"]]


def face_positive_z(motion: Motion) -> Motion:
    """Turn and shift the clip about the vertical so that at frame 0 the root's forward
    axis (its local +Z) points along world +Z and the root is above the origin.

    Heights are kept. Returns a motion with continuous angles.
    """
    if motion.num_frames == 0:
        return motion
    skeleton = motion.skeleton
    channels = motion.channels_tensor()
    R_root = local_rotations(skeleton, channels)[:, 0]
    yaw = heading_angle(R_root[0])
    turn = axis_rotation("Y", -yaw)
    values = np.array(motion.channels, copy=True)
    pos_idx = _root_translation_indices(skeleton)
    p = torch.from_numpy(values[:, pos_idx].copy())
    p0 = p[0].clone()
    p0[1] = 0.0
    values[:, pos_idx] = ((p - p0) @ turn.T).numpy()
    _set_rotation(skeleton, 0, values, turn @ R_root)
    return unwrap_channels(motion.replace(channels=values))


def resample(motion: Motion, fps: float) -> Motion:
    """The clip at a new frame rate over the same time span.

    Positions are interpolated linearly; rotations of three-channel joints by quaternion
    slerp (then back to Euler in each joint's own order, made continuous); joints with
    one or two rotation channels interpolate their angles linearly.
    """
    if not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be positive, got {fps}")
    if motion.num_frames < 2:
        return motion.replace(frame_time=1.0 / fps)
    source = unwrap_channels(motion)
    count = math.floor(source.duration * fps + 1e-9) + 1
    position = np.arange(count) / fps / source.frame_time
    lo = np.minimum(np.floor(position).astype(np.int64), source.num_frames - 2)
    frac = position - lo
    values = source.channels[lo] * (1.0 - frac[:, None]) + source.channels[lo + 1] * frac[:, None]
    skeleton = source.skeleton
    R = local_rotations(skeleton, source.channels_tensor())
    q = matrix_to_quaternion(R)
    t = torch.from_numpy(frac)[:, None].expand(-1, skeleton.num_joints)
    R_new = quaternion_to_matrix(quaternion_slerp(q[lo], q[lo + 1], t))
    for j in range(skeleton.num_joints):
        if len(skeleton.rotation_channel_indices(j)) == 3:
            _set_rotation(skeleton, j, values, R_new[:, j])
    return unwrap_channels(source.replace(channels=values, frame_time=1.0 / fps))


def _rotation_angle_between(q0: torch.Tensor, q1: torch.Tensor) -> torch.Tensor:
    """Angle in radians of the relative rotation of unit quaternions ``(..., 4)``."""
    dot = (q0 * q1).sum(-1).abs().clamp(max=1.0)
    return 2.0 * torch.acos(dot)


@dataclass(frozen=True)
class Flip:
    """A joint's frame that turned half a turn about its own bone between two frames:
    joint name, the first frame after the turn, and the turn's angle in radians."""

    joint: str
    frame: int
    angle: float


def _half_turn(axis: FloatArray) -> torch.Tensor:
    """``(3, 3)`` rotation by pi about the unit vector along ``axis``: ``2 u u^T - I``."""
    u = torch.tensor(axis, dtype=torch.float64)
    u = u / u.norm()
    return 2.0 * torch.outer(u, u) - torch.eye(3, dtype=torch.float64)


def _bone_axes(skeleton: Skeleton, joint: int) -> list[FloatArray]:
    """Directions, in the joint's frame, of the bones it carries (to each child joint
    and end site) that have a length."""
    offsets = [skeleton.offsets[c] for c in skeleton.children(joint)]
    offsets += [np.asarray(e.offset) for e in skeleton.end_sites_of(joint)]
    return [np.asarray(o, dtype=np.float64) for o in offsets if np.linalg.norm(o) > 1e-9]


def _untwisted(
    R: torch.Tensor, axes: list[FloatArray], frames: list[int], threshold: float
) -> tuple[torch.Tensor, list[tuple[int, float]]]:
    """Per frame the joint's corrections ``X_t (T, 3, 3)``, identity or a half turn about
    one of ``axes``, and the flips found ``(frame, angle)``. R: ``(T, 3, 3)`` the joint's
    local rotations; frames: those that turn more than ``threshold`` from the frame
    before (elsewhere a correction held constant leaves each turn as it was, so only
    these can need a new one)."""
    identity = torch.eye(3, dtype=R.dtype)
    candidates = [identity, *(_half_turn(a) for a in axes)]
    X = identity.expand(R.shape[0], 3, 3).clone()
    flips: list[tuple[int, float]] = []
    current = identity
    for t in frames:
        previous = R[t - 1] @ current
        turns = [_matrix_angle(previous, R[t] @ c) for c in candidates]
        best = int(np.argmin(turns))
        if turns[best] < math.pi - threshold:
            flips.append((t, _matrix_angle(R[t - 1], R[t])))
            current = candidates[best]
            X[t:] = current
    return X, flips


def _matrix_angle(A: torch.Tensor, B: torch.Tensor) -> float:
    """Angle in radians of the rotation between ``(3, 3)`` rotations ``A`` and ``B``."""
    cosine = 0.5 * (float(torch.trace(A.transpose(-1, -2) @ B)) - 1.0)
    return math.acos(min(1.0, max(-1.0, cosine)))


def continue_half_turns(
    motion: Motion, threshold: float = HALF_TURN_THRESHOLD
) -> tuple[Motion, tuple[Flip, ...]]:
    """Undo the half turns of joints' frames about their own bones.

    Markers along a bone do not tell its twist from the twist half a turn away, and the
    solver that turned the CMU acrobatics' markers into angles sometimes took the other
    one and kept it: 88_01's left foot turns 176 degrees about its bone in one frame and
    stays so for the take's last 126 frames, upside down, its toes where they were. No
    segment turns that far in a frame, so where a joint's local rotation turns more than
    ``threshold`` radians between frames and a half turn about one of its bones (to a
    child or end site) brings the turn under ``pi - threshold``, that half turn is taken
    back from there on, up to the next such flip. The children keep their local
    rotations, so they turn with it (88_01's toes, which the foot's flip did not carry,
    come back by themselves over a few frames; a wrist's flip of the side flip 90_08 did
    carry its hand). A flip that comes back ends the correction. Other fast turns are
    left alone. Returns the repaired motion and the flips found (the motion itself when
    there are none).
    """
    skeleton = motion.skeleton
    if motion.num_frames < 2:
        return motion, ()
    R = local_rotations(skeleton, motion.channels_tensor())  # (T, J, 3, 3)
    turn = _rotation_angle_between(matrix_to_quaternion(R[:-1]), matrix_to_quaternion(R[1:]))
    values = np.array(motion.channels, copy=True)
    flips: list[Flip] = []
    for j in torch.nonzero((turn > threshold).any(0)).flatten().tolist():
        if len(skeleton.rotation_channel_indices(j)) != 3:
            continue
        frames = (torch.nonzero(turn[:, j] > threshold).flatten() + 1).tolist()
        X, found = _untwisted(R[:, j], _bone_axes(skeleton, j), frames, threshold)
        if found:
            flips.extend(Flip(skeleton.names[j], t, angle) for t, angle in found)
            moved = ~torch.isclose(X, torch.eye(3, dtype=X.dtype)).flatten(1).all(-1)
            _write_rotations(skeleton, j, values, R[:, j] @ X, moved)
    if not flips:
        return motion, ()
    return motion.replace(channels=values), tuple(flips)


def _write_rotations(
    skeleton: Skeleton, joint: int, values: FloatArray, R: torch.Tensor, frames: torch.Tensor
) -> None:
    """Write rotations ``R (T, 3, 3)`` of ``joint`` into ``values (T, C)`` at the
    ``frames (T,)`` where they changed, each frame's Euler triple the nearest to the
    frame before it."""
    idx = list(skeleton.rotation_channel_indices(joint))
    order = skeleton.rotation_order(joint)
    angles = matrix_to_euler(R, order).numpy()
    for t in torch.nonzero(frames).flatten().tolist():
        reference = values[t - 1, idx] if t > 0 else values[t, idx]
        values[t, idx] = closest_euler(angles[t], reference, order)


def remove_rotation_spikes(motion: Motion, threshold: float = math.radians(30.0)) -> Motion:
    """Replace single-frame rotation spikes by the slerp midpoint of their neighbours.

    A joint's frame ``t`` is a spike when it is more than ``threshold`` radians from both
    neighbours while the neighbours are within ``threshold / 2`` of each other: no body
    segment turns that far and back within two frames, but Euler converters near gimbal
    lock emit such frames (the CMU 31-joint files show them in arms and thumbs).
    """
    if motion.num_frames < 3:
        return motion
    skeleton = motion.skeleton
    R = local_rotations(skeleton, motion.channels_tensor())
    q = matrix_to_quaternion(R)
    prev, here, nxt = q[:-2], q[1:-1], q[2:]
    spike = (
        (_rotation_angle_between(prev, here) > threshold)
        & (_rotation_angle_between(here, nxt) > threshold)
        & (_rotation_angle_between(prev, nxt) < threshold / 2)
    )
    if not bool(spike.any()):
        return motion
    half = torch.full(spike.shape, 0.5, dtype=q.dtype)
    mid = quaternion_to_matrix(quaternion_slerp(prev, nxt, half))
    values = np.array(motion.channels, copy=True)
    for j in range(skeleton.num_joints):
        idx = list(skeleton.rotation_channel_indices(j))
        frames = torch.nonzero(spike[:, j]).flatten() + 1
        if len(idx) != 3 or frames.numel() == 0:
            continue
        f = frames.numpy()
        reference = 0.5 * (values[f - 1][:, idx] + values[f + 1][:, idx])
        angles = matrix_to_euler(mid[frames - 1, j], skeleton.rotation_order(j)).numpy()
        values[np.ix_(f, np.asarray(idx))] = closest_euler(
            angles, reference, skeleton.rotation_order(j)
        )
    return motion.replace(channels=values)
