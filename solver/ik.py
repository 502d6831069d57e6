"""Analytic inverse kinematics of limbs in contact (the paper's Section 4.2).

A leg in contact is a seven-DOF chain: a ball joint at the hip, a hinge at the knee and
a ball joint at the ankle. With the hip position and the foot's position and orientation
fixed by the contact, one degree of freedom remains: the swivel of the knee about the
hip-ankle axis (Korein and Badler 1982; Tolani, Goswami and Badler 2000). The paper
makes that swivel ``P`` an unknown of the optimization, so that contacts are met
exactly while the rest of the body stays in the PCA space.

Conventions: world-frame rotations act on column vectors (:mod:`solver.rotation`).
A zero swivel is the thigh orientation reached from the parent's frame by the smallest
rotation, so ``P`` measures how far the knee turns out of that natural plane.
The knee hinge axis is a constant of the skeleton in the knee's frame: local X for the
DAZ-style figures; for CMU skeletons it is tilted and is best estimated from clips
(:func:`estimate_hinge_axis`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from solver.contacts import foot_models
from solver.kinematics import local_rotations
from solver.motion import Motion
from solver.rotation import matrix_to_quaternion
from solver.skeleton import Skeleton

_EPS = 1e-9


@dataclass(frozen=True)
class LegChain:
    """Hip, knee and ankle joints of one leg with their constant geometry.

    hip, knee, ankle: joint indices; thigh: ``(3,)`` metres, the knee's offset in the
    hip frame; shank: ``(3,)`` metres, the ankle's offset in the knee frame; knee_axis:
    ``(3,)`` unit hinge axis in the knee frame.
    """

    side: str
    hip: int
    knee: int
    ankle: int
    thigh: tuple[float, float, float]
    shank: tuple[float, float, float]
    knee_axis: tuple[float, float, float]

    @property
    def knee_channel(self) -> str | None:
        """``"X"``, ``"Y"`` or ``"Z"`` when the hinge is a coordinate axis of the knee
        frame (then the flexion is that one Euler channel), else None."""
        for axis, unit in zip("XYZ", np.eye(3), strict=True):
            if np.allclose(self.knee_axis, unit, atol=1e-12):
                return axis
        return None

    @property
    def reach(self) -> float:
        """Longest hip-ankle distance, metres (knee straight along the hinge geometry)."""
        return self.distance_at(0.0)

    def distance_at(self, flexion: float) -> float:
        """Hip-ankle distance, metres, with the knee ``flexion`` radians from straight."""
        t1, t2 = np.array(self.thigh), np.array(self.shank)
        k = np.array(self.knee_axis)
        a = t1 @ t2 - (k @ t1) * (k @ t2)
        b = t1 @ np.cross(k, t2)
        c = (k @ t1) * (k @ t2)
        return float(np.sqrt(t1 @ t1 + t2 @ t2 + 2 * (np.hypot(a, b) * np.cos(flexion) + c)))


def leg_chain(
    skeleton: Skeleton, side: str, knee_axis: tuple[float, float, float] = (1.0, 0.0, 0.0)
) -> LegChain:
    """The :class:`LegChain` of the ``"left"`` or ``"right"`` leg, found from the foot."""
    feet = {f.side: f for f in foot_models(skeleton)}
    if side not in feet:
        raise ValueError(f"side must be 'left' or 'right', got {side!r}")
    ankle = feet[side].heel_joint
    knee = skeleton.parents[ankle]
    hip = skeleton.parents[knee]
    if hip <= 0:
        raise ValueError(f"the {side} leg needs hip, knee and ankle joints below the root")
    axis = np.asarray(knee_axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    return LegChain(
        side=side,
        hip=hip,
        knee=knee,
        ankle=ankle,
        thigh=tuple(float(v) for v in skeleton.offsets[knee]),  # type: ignore[arg-type]
        shank=tuple(float(v) for v in skeleton.offsets[ankle]),  # type: ignore[arg-type]
        knee_axis=tuple(float(v) for v in axis),  # type: ignore[arg-type]
    )


def snap_axis(
    axis: tuple[float, float, float], tolerance_deg: float = 10.0
) -> tuple[float, float, float]:
    """The nearest coordinate axis when ``axis`` is within ``tolerance_deg`` of it, else
    ``axis``: a knee whose hinge is a channel axis flexes on one Euler channel, which
    stays smooth where a decomposed tilted hinge would swing through gimbal lock (a
    ZXY knee at 90 degrees of flexion)."""
    a = np.asarray(axis, dtype=np.float64)
    i = int(np.abs(a).argmax())
    if abs(a[i]) >= np.cos(np.radians(tolerance_deg)):
        unit = np.zeros(3)
        unit[i] = np.sign(a[i])
        return (float(unit[0]), float(unit[1]), float(unit[2]))
    return axis


def estimate_hinge_axis(motions: list[Motion], joint: int) -> tuple[float, float, float]:
    """The hinge axis of ``joint`` (in its own frame) that best explains the clips: the
    angle-weighted principal direction of its rotation axes, signed so that the mean
    flexion angle is positive."""
    axes = []
    for motion in motions:
        R = local_rotations(motion.skeleton, motion.channels_tensor())[:, joint]
        q = matrix_to_quaternion(R)
        axes.append((q[:, 1:] * torch.sign(q[:, :1])).numpy())  # sin(angle/2) * axis
    stacked = np.concatenate(axes)
    _, _, vt = np.linalg.svd(stacked, full_matrices=False)
    axis = vt[0]
    if (stacked @ axis).mean() < 0:
        axis = -axis
    return (float(axis[0]), float(axis[1]), float(axis[2]))


def rodrigues(axis: Tensor, angle: Tensor) -> Tensor:
    """Rotation about unit ``axis (..., 3)`` by ``angle (...)``: ``(..., 3, 3)``."""
    K = _skew(axis)
    s, c = torch.sin(angle)[..., None, None], torch.cos(angle)[..., None, None]
    eye = torch.eye(3, dtype=axis.dtype, device=axis.device)
    return eye + s * K + (1.0 - c) * (K @ K)


def _skew(v: Tensor) -> Tensor:
    x, y, z = v.unbind(-1)
    zero = torch.zeros_like(x)
    return torch.stack((zero, -z, y, z, zero, -x, -y, x, zero), dim=-1).reshape(
        (*v.shape[:-1], 3, 3)
    )


def _align(a: Tensor, b: Tensor) -> Tensor:
    """The smallest rotation taking unit ``a`` to unit ``b`` (``(..., 3)`` each):
    ``I + [c] + [c]^2 / (1 + a.b)`` with ``c = a x b``; smooth except at ``a = -b``."""
    c = torch.linalg.cross(a, b, dim=-1)
    K = _skew(c)
    denom = (1.0 + (a * b).sum(-1)).clamp_min(_EPS)[..., None, None]
    eye = torch.eye(3, dtype=a.dtype, device=a.device)
    return eye + K + (K @ K) / denom


def _unit(v: Tensor) -> Tensor:
    return torch.div(v, v.norm(dim=-1, keepdim=True).clamp_min(_EPS))


@dataclass(frozen=True)
class ReachLimit:
    """How far a leg may stretch: the knee keeps ``min_flexion`` radians from straight,
    and within ``softness`` metres of that the distance saturates smoothly (a smooth
    minimum), so the knee angle's derivative stays bounded near a straight leg (``acos``
    has an infinite slope there, which stalls gradient-based solvers). The reach
    violation counts from ``4 softness`` short of the limit, where the smoothing moves
    the ankle by under ``0.02 softness``."""

    min_flexion: float = 0.0
    softness: float = 0.0


def knee_angle(
    chain: LegChain, distance: Tensor, limit: ReachLimit | None = None
) -> tuple[Tensor, Tensor]:
    """Knee flexion that puts the ankle ``distance (...)`` metres from the hip, and the
    reach excess, both ``(...)``: ``distance - reach`` by default, or as
    :class:`ReachLimit` says; positive where the ankle cannot get there. (Signed, not
    clamped at zero: as a constraint ``<= 0`` it is smooth, a hinge would put a kink
    into an augmented Lagrangian.)

    With ``R(theta)`` the hinge rotation, ``|t1 + R t2|^2 = d^2`` reduces to
    ``a cos(theta) + b sin(theta) = e``; the flexed branch is
    ``theta = atan2(b, a) + acos(e / hypot(a, b))``.
    """
    if limit is not None and (limit.min_flexion > 0 or limit.softness > 0):
        longest = chain.distance_at(limit.min_flexion)
        if limit.softness > 0:
            s = limit.softness
            reached = longest - s * torch.nn.functional.softplus((longest - distance) / s)
            longest -= 4 * s
        else:
            reached = torch.minimum(distance, torch.tensor(longest, dtype=distance.dtype))
        theta, _ = knee_angle(chain, reached)
        return theta, distance - longest
    dtype = distance.dtype
    t1 = torch.tensor(chain.thigh, dtype=dtype)
    t2 = torch.tensor(chain.shank, dtype=dtype)
    k = torch.tensor(chain.knee_axis, dtype=dtype)
    a = t1 @ t2 - (k @ t1) * (k @ t2)
    b = t1 @ torch.linalg.cross(k, t2, dim=0)
    c = (k @ t1) * (k @ t2)
    e = 0.5 * (distance * distance - t1 @ t1 - t2 @ t2) - c
    r = torch.hypot(a, b)
    ratio = (e / r).clamp(-1.0 + 1e-12, 1.0 - 1e-12)
    theta = torch.atan2(b, a) + torch.acos(ratio)
    return theta, distance - chain.reach


@dataclass(frozen=True)
class LegSolution:
    """Local rotations of hip, knee and ankle ``(..., 3, 3)``, the knee flexion and the
    reach excess ``(...)`` (metres beyond the reach, :func:`knee_angle`)."""

    hip: Tensor
    knee: Tensor
    ankle: Tensor
    flexion: Tensor
    reach_excess: Tensor

    @property
    def reach_violation(self) -> Tensor:
        """``(...)`` metres the target is out of reach, zero when reachable."""
        return self.reach_excess.clamp_min(0.0)


def solve_leg(
    chain: LegChain,
    hip_position: Tensor,
    parent_rotation: Tensor,
    ankle_target: Tensor,
    foot_rotation: Tensor,
    swivel: Tensor,
    limit: ReachLimit | None = None,
) -> LegSolution:
    """Leg angles that put the ankle at ``ankle_target`` with the foot frame at
    ``foot_rotation``.

    hip_position, ankle_target: ``(..., 3)`` world metres; parent_rotation: ``(..., 3, 3)``
    world rotation of the hip joint's parent; foot_rotation: ``(..., 3, 3)`` target world
    rotation of the ankle joint's frame; swivel: ``(...)`` radians about the hip-ankle axis;
    limit: how far the leg may stretch (:func:`knee_angle`).
    """
    dtype = hip_position.dtype
    w = ankle_target - hip_position
    theta, excess = knee_angle(chain, w.norm(dim=-1), limit)
    k = torch.tensor(chain.knee_axis, dtype=dtype).expand_as(w)
    R_knee = rodrigues(k, theta)
    t1 = torch.tensor(chain.thigh, dtype=dtype)
    t2 = torch.tensor(chain.shank, dtype=dtype)
    v = t1 + (R_knee @ t2[:, None])[..., 0]  # hip to ankle, hip frame
    v_world = (parent_rotation @ v[..., None])[..., 0]
    w_hat = _unit(w)
    R_hip_world = rodrigues(w_hat, swivel) @ _align(_unit(v_world), w_hat) @ parent_rotation
    R_shank_world = R_hip_world @ R_knee
    return LegSolution(
        hip=parent_rotation.transpose(-1, -2) @ R_hip_world,
        knee=R_knee,
        ankle=R_shank_world.transpose(-1, -2) @ foot_rotation,
        flexion=theta,
        reach_excess=excess,
    )


def leg_swivel(
    chain: LegChain,
    hip_position: Tensor,
    parent_rotation: Tensor,
    knee_position: Tensor,
    ankle_position: Tensor,
) -> Tensor:
    """The swivel ``(...)`` radians of an existing leg pose (inverse of :func:`solve_leg`
    in its free parameter): the signed angle about the hip-ankle axis from the
    zero-swivel knee to the actual knee."""
    dtype = hip_position.dtype
    w = ankle_position - hip_position
    w_hat = _unit(w)
    theta, _ = knee_angle(chain, w.norm(dim=-1))
    k = torch.tensor(chain.knee_axis, dtype=dtype).expand_as(w)
    R_knee = rodrigues(k, theta)
    t1 = torch.tensor(chain.thigh, dtype=dtype)
    t2 = torch.tensor(chain.shank, dtype=dtype)
    v_world = (parent_rotation @ (t1 + (R_knee @ t2[:, None])[..., 0])[..., None])[..., 0]
    R0 = _align(_unit(v_world), w_hat) @ parent_rotation
    knee0 = (R0 @ t1[:, None])[..., 0]
    knee1 = knee_position - hip_position

    def perpendicular(x: Tensor) -> Tensor:
        return x - (x * w_hat).sum(-1, keepdim=True) * w_hat

    a, b = perpendicular(knee0), perpendicular(knee1)
    return torch.atan2((torch.linalg.cross(a, b, dim=-1) * w_hat).sum(-1), (a * b).sum(-1))
