"""Forward kinematics of a :class:`~solver.skeleton.Skeleton`, batched over any leading shape.

A joint's local transform is its offset plus any position channels (as three.js's
BVHLoader and Blender read BVH) and the rotation of its Euler channels in its own order
(:mod:`solver.rotation`). World transforms compose from the root down in topological
order; every step is batched over all leading dimensions (batch, frames).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from solver.rotation import euler_to_matrix
from solver.skeleton import Skeleton


@dataclass(frozen=True)
class Pose:
    """World transforms of every joint.

    rotation: ``(..., J, 3, 3)`` joint frames in the world; position: ``(..., J, 3)``
    metres, joint origins in the world.
    """

    rotation: Tensor
    position: Tensor


def _as_tensor(channels: Tensor | object) -> Tensor:
    if isinstance(channels, Tensor):
        return channels
    return torch.as_tensor(channels, dtype=torch.float64)


def local_rotations(
    skeleton: Skeleton, channels: Tensor, joints: tuple[int, ...] | None = None
) -> Tensor:
    """Each joint's rotation relative to its parent.

    channels: ``(..., C)`` (radians for rotation channels) -> ``(..., J, 3, 3)``, or
    ``(..., len(joints), 3, 3)`` for those joints only. Joints sharing an Euler order are
    converted together.
    """
    wanted = tuple(range(skeleton.num_joints)) if joints is None else joints
    batch = channels.shape[:-1]
    eye = torch.eye(3, dtype=channels.dtype, device=channels.device)
    by_row: list[Tensor | None] = [None] * len(wanted)
    groups: dict[str, list[int]] = {}
    for row, j in enumerate(wanted):
        groups.setdefault(skeleton.rotation_order(j), []).append(row)
    for order, rows in groups.items():
        if not order:
            for row in rows:
                by_row[row] = eye.expand((*batch, 3, 3))
            continue
        index = torch.tensor(
            [skeleton.rotation_channel_indices(wanted[row]) for row in rows],
            device=channels.device,
        )
        R = euler_to_matrix(channels[..., index], order)  # (..., len(rows), 3, 3)
        # One unbind, not a select per joint: each select's backward fills a zero tensor
        # of all the joints (42 of them took half of a batch of 16 jumps' gradient).
        for row, rotation in zip(rows, R.unbind(-3), strict=True):
            by_row[row] = rotation
    return torch.stack([r for r in by_row if r is not None], dim=-3)


def local_translations(skeleton: Skeleton, channels: Tensor) -> Tensor:
    """Each joint's origin in its parent's frame: offset plus position channels.

    channels: ``(..., C)`` (metres for position channels) -> ``(..., J, 3)``.
    """
    offsets = torch.tensor(skeleton.offsets, dtype=channels.dtype, device=channels.device)
    t = offsets.expand((*channels.shape[:-1], skeleton.num_joints, 3))
    rows, cols, idx = [], [], []
    for j in range(skeleton.num_joints):
        for axis, i in skeleton.position_channel_indices(j).items():
            rows.append(j)
            cols.append("XYZ".index(axis))
            idx.append(i)
    if not idx:
        return t
    add = torch.zeros_like(t)
    add[..., rows, cols] = channels[..., idx]
    return t + add


def forward_kinematics(skeleton: Skeleton, channels: Tensor) -> Pose:
    """World rotation and position of every joint.

    channels: ``(..., C)`` float64, metres and radians -> :class:`Pose` with
    ``(..., J, 3, 3)`` and ``(..., J, 3)``.
    """
    channels = _as_tensor(channels)
    R_local = local_rotations(skeleton, channels)
    t_local = local_translations(skeleton, channels)
    R_world: list[Tensor] = [R_local[..., 0, :, :]]
    p_world: list[Tensor] = [t_local[..., 0, :]]
    for j in range(1, skeleton.num_joints):
        p = skeleton.parents[j]
        R_world.append(R_world[p] @ R_local[..., j, :, :])
        p_world.append(p_world[p] + (R_world[p] @ t_local[..., j, :, None])[..., 0])
    return Pose(rotation=torch.stack(R_world, dim=-3), position=torch.stack(p_world, dim=-2))


def points_in_world(pose: Pose, joints: Tensor | list[int], local: Tensor) -> Tensor:
    """World positions of points fixed in joint frames.

    joints: ``(P,)`` joint indices; local: ``(P, 3)`` metres in those frames
    -> ``(..., P, 3)``.
    """
    index = torch.as_tensor(joints, dtype=torch.long, device=pose.position.device)
    local = local.to(pose.position.dtype)
    R = pose.rotation[..., index, :, :]
    return pose.position[..., index, :] + (R @ local[..., None])[..., 0]


def end_site_positions(skeleton: Skeleton, pose: Pose) -> Tensor:
    """World positions of the skeleton's end sites: ``(..., S, 3)`` metres."""
    if not skeleton.end_sites:
        return pose.position[..., :0, :]
    joints = [s.parent for s in skeleton.end_sites]
    local = torch.tensor([s.offset for s in skeleton.end_sites], dtype=pose.position.dtype)
    return points_in_world(pose, joints, local)
