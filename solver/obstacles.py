"""Obstacles: boxes standing on the ground that the body must stay out of.

A box stands on the plane ``y = 0`` (BVH Y up): its centre on the ground ``(x, z)``,
its footprint ``(width, depth)`` along its own x and z axes, its height, and its yaw
about +Y (the convention of a contact's ``facing_deg``: at 0 the box's axes are the
world's). Distances are the exact signed distance to the box (negative inside; the
formulation of Quilez's distance functions): smooth everywhere outside the box but on
the normals' changes at its edges and corners, which keeps a clearance constraint
differentiable where it is active (a point passing above the box, or beside it).

Body points kept out of the boxes (:func:`leg_points`): for each leg the knee, two
points on the shin, the ankle, and the sole's heel and toe; a stepping leg meets a box
with these. The thighs and the upper body are left out: they pass above any box a
leg can step over.

Shapes: boxes ``(O, ...)``; points ``(..., 3)``; distances ``(..., O)``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from schemas.spec import Obstacle
from solver.ground import FootGeometry
from solver.rotation import axis_rotation
from solver.skeleton import Skeleton

SHIN_FRACTIONS = (1.0 / 3.0, 2.0 / 3.0)  # points between knee (0) and ankle (1)


@dataclass(frozen=True)
class Boxes:
    """centre: ``(O, 3)`` metres, the boxes' centres (half their height up); half:
    ``(O, 3)`` half extents along the boxes' axes; rotation: ``(O, 3, 3)``, world from
    box axes (a yaw about +Y)."""

    centre: Tensor
    half: Tensor
    rotation: Tensor

    @property
    def count(self) -> int:
        return int(self.centre.shape[0])


def obstacle_boxes(obstacles: Sequence[Obstacle], dtype: torch.dtype = torch.float64) -> Boxes:
    """The spec's obstacles as :class:`Boxes` (zero boxes for none)."""
    centre = torch.tensor(
        [[o.center[0], 0.5 * o.height, o.center[1]] for o in obstacles], dtype=dtype
    ).reshape(-1, 3)
    half = torch.tensor(
        [[0.5 * o.size[0], 0.5 * o.height, 0.5 * o.size[1]] for o in obstacles], dtype=dtype
    ).reshape(-1, 3)
    yaw = torch.tensor([math.radians(o.yaw_deg) for o in obstacles], dtype=dtype)
    return Boxes(centre, half, axis_rotation("Y", yaw))


def signed_distance(points: Tensor, boxes: Boxes) -> Tensor:
    """Signed distance (metres) of every point to every box: ``(..., 3) -> (..., O)``,
    negative inside.

    In the box's frame ``q = |p| - half``; outside ``|max(q, 0)|``, inside
    ``max(q_x, q_y, q_z)``. The norm's gradient is taken as zero where ``max(q, 0)``
    vanishes (a point on or in the box), where the inside branch carries it.
    """
    local = torch.einsum(
        "oji,...oj->...oi", boxes.rotation, points[..., None, :] - boxes.centre
    )  # (..., O, 3)
    q = local.abs() - boxes.half
    outside_sq = q.clamp_min(0.0).square().sum(-1)
    positive = outside_sq > 0
    outside = torch.where(positive, torch.sqrt(torch.where(positive, outside_sq, 1.0)), 0.0)
    inside = q.amax(-1).clamp_max(0.0)
    return outside + inside


def leg_points(
    skeleton: Skeleton,
    feet: tuple[FootGeometry, FootGeometry],
    joints: tuple[int, ...],
    rotation: Tensor,
    origin: Tensor,
) -> Tensor:
    """World positions ``(..., 12, 3)`` of the points of both legs kept out of obstacles:
    per leg the knee, two shin points, the ankle, the heel and the toe.

    joints: the skeleton joint of each row of the kinematics ``rotation (..., J, 3, 3)``
    and ``origin (..., J, 3)``; the knee is the ankle joint's parent.
    """
    out = []
    for foot in feet:
        ankle_row = joints.index(foot.joint)
        knee_row = joints.index(skeleton.parents[foot.joint])
        knee, ankle = origin[..., knee_row, :], origin[..., ankle_row, :]
        out.append(knee)
        out.extend(knee + t * (ankle - knee) for t in SHIN_FRACTIONS)
        out.append(ankle)
        R = rotation[..., ankle_row, :, :]
        for point in (foot.heel, foot.toe):
            local = torch.as_tensor(point, dtype=origin.dtype)
            out.append(ankle + (R @ local[:, None])[..., 0])
    return torch.stack(out, dim=-2)


def penetration(points: Tensor, boxes: Boxes) -> Tensor:
    """How deep (metres, >= 0) the deepest of ``points (..., 3)`` is inside any box: a
    scalar tensor, 0 without boxes or points."""
    if boxes.count == 0 or points.numel() == 0:
        return points.new_zeros(())
    return (-signed_distance(points, boxes)).clamp_min(0.0).max()
