"""How far a synthesized motion lies from the real clip it was sketched from.

The paper judged its motions against motion capture by eye; lowdim measures it. A spec
made by :func:`solver.sketch.spec_from_clip` covers the clip's whole duration in the
clip's own frame (facing +Z, ground ``y = 0``), so the result and the clip compare frame
by frame at the clip's rate:

- joint angles: the geodesic angle between the two local rotations of each joint
  (root orientation apart, since it is the whole body's), RMS over joints and frames;
- centre-of-mass path: the distance between the two bodies' centres of mass per frame,
  RMS and maximum.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from solver.body import Body
from solver.dynamics import center_of_mass
from solver.kinematics import local_rotations
from solver.motion import Motion


@dataclass(frozen=True)
class GroundTruthErrors:
    """Errors of a motion against the real clip, over ``frames`` common frames.

    joint_rmse_deg: RMS geodesic angle of the non-root joints' local rotations;
    root_rmse_deg: the same for the root's (world) orientation;
    com_rmse_cm, com_max_cm: centre-of-mass distance, RMS and largest.
    """

    frames: int
    joint_rmse_deg: float
    root_rmse_deg: float
    com_rmse_cm: float
    com_max_cm: float


def rotation_angle(Ra: Tensor, Rb: Tensor) -> Tensor:
    """Geodesic angle (radians) between rotations ``(..., 3, 3)`` -> ``(...)``.

    From both the sine and the cosine of the relative rotation, so that it stays
    accurate near 0 and near pi alike.
    """
    rel = Ra.transpose(-1, -2) @ Rb
    cos = (rel.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0
    skew = torch.stack(
        [
            rel[..., 2, 1] - rel[..., 1, 2],
            rel[..., 0, 2] - rel[..., 2, 0],
            rel[..., 1, 0] - rel[..., 0, 1],
        ],
        dim=-1,
    )
    sin = skew.norm(dim=-1) / 2.0
    return torch.atan2(sin, cos)


def _rms(values: Tensor) -> float:
    return float(values.square().mean().sqrt())


def ground_truth_errors(motion: Motion, clip: Motion, body: Body) -> GroundTruthErrors:
    """Errors of ``motion`` against ``clip`` (module doc), on the same skeleton and rate.

    Both motions are in the spec's frame; frames ``0 .. min(T_motion, T_clip) - 1``
    are compared. ``body``: the mass model of the skeleton (for the centres of mass).
    """
    if not motion.skeleton.same_structure(clip.skeleton):
        raise ValueError("the motion and the clip must share one skeleton")
    if not math.isclose(motion.frame_time, clip.frame_time, rel_tol=1e-6):
        raise ValueError(
            f"the motion ({motion.fps:g} fps) and the clip ({clip.fps:g} fps) must share a rate"
        )
    frames = min(motion.num_frames, clip.num_frames)
    if frames < 1:
        raise ValueError("no frames to compare")
    qa = motion.channels_tensor()[:frames]
    qb = clip.channels_tensor()[:frames]
    angles = rotation_angle(
        local_rotations(motion.skeleton, qa), local_rotations(clip.skeleton, qb)
    )  # (T, J)
    rotating = [
        j for j in range(1, motion.skeleton.num_joints) if motion.skeleton.rotation_order(j)
    ]
    com = (center_of_mass(body, qa) - center_of_mass(body, qb)).norm(dim=-1)
    return GroundTruthErrors(
        frames=frames,
        joint_rmse_deg=math.degrees(_rms(angles[:, rotating])) if rotating else 0.0,
        root_rmse_deg=math.degrees(_rms(angles[:, 0])),
        com_rmse_cm=100.0 * _rms(com),
        com_max_cm=100.0 * float(com.max()),
    )
