"""The objective G(M) of the paper's Section 4.4 (Equations 5-8), batched.

``G = wT GT + wA GA + wP GP`` with, integrated over the samples (trapezoid rule),

* ``GT = integral sum_j |tau_j|^2 dt`` (Equation 6), joint torques (not the root's
  residual) with the ground's reaction on the feet in stance (the Ko-Badler split of the
  root's residual wrench, as the dynamics issue has it), in units of body weight x 1 m,
  so that the weights mean the same for any body;
* ``GA = integral (|p''|^2 + sum_j |alpha_j|^2) dt`` (Equation 7), root acceleration in
  units of g, each joint's angular acceleration relative to its parent in units of
  g / 1 m. Equation 7 sums the DOFs' second derivatives ``q_i''``; for Euler angles away
  from gimbal lock the two differ by terms in the rates' products, but where a hip
  flexes to 90 degrees in the file's ZXY order its other two angles swing by pi in
  tens of milliseconds and their ``q''`` would dominate the objective;
* ``GP = integral sum_i A_i^2 / lambda_i dt`` (Equation 8), the PCA prior.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from solver.dynamics import (
    GRAVITY,
    InverseDynamicsResult,
    dynamics_layout,
    inverse_dynamics,
    momentum,
)
from solver.ground import FootWrenches, heel_lift_support, split_ground_wrench
from solver.problem import Problem, Trajectory, sample_weights

G = float(-GRAVITY[1])


@dataclass(frozen=True)
class ObjectiveTerms:
    """``(B,)`` each: GT, GA, GP and the weighted total G."""

    torque: Tensor
    acceleration: Tensor
    prior: Tensor
    total: Tensor


def evaluate_dynamics(problem: Problem, motion: Trajectory) -> InverseDynamicsResult:
    """Inverse dynamics at every sample: ``(B, S, ...)`` results."""
    return inverse_dynamics(problem.body, motion.q, motion.qd, motion.qdd, relative=motion.relative)


@dataclass(frozen=True)
class StanceGround:
    """The feet's world support centres ``(B, S, 2, 3)`` and the ground's action on each
    foot at every sample (``(B, S, 2, ...)``, :class:`solver.ground.FootWrenches`): the
    root's residual wrench split between the feet down (Ko and Badler), nothing where
    both are up; ``pitch (B, S, 2)`` the heels' lift it was made with. The objective,
    the constraints and the report share one."""

    centre: Tensor
    wrenches: FootWrenches
    pitch: Tensor


def stance_ground(
    problem: Problem, dynamics: InverseDynamicsResult, pitch: Tensor | None = None
) -> StanceGround:
    """:class:`StanceGround` of a batch of motions whose heels are lifted ``pitch
    (B, S, 2)`` radians (none: flat feet); a lifted heel moves the support centre toward
    the toe (:func:`solver.ground.heel_lift_support`)."""
    k = dynamics.kinematics
    if pitch is None:
        pitch = k.origin.new_zeros((*k.origin.shape[:2], 2))
    centres = []
    for side, foot in enumerate(problem.feet):
        row = k.joints.index(foot.joint)
        local, _ = heel_lift_support(foot, pitch[..., side], problem.contact_part[:, side])
        centres.append(
            k.origin[..., row, :] + (k.rotation[..., row, :, :] @ local[..., None])[..., 0]
        )
    centre = torch.stack(centres, dim=-2)
    wrenches = split_ground_wrench(
        dynamics.root_force,
        dynamics.root_torque,
        k.origin[..., 0, :],
        momentum(problem.body, k).com,
        centre,
        problem.down.expand(centre.shape[:-1]),
    )
    return StanceGround(centre, wrenches, pitch)


def actuated_torques(
    problem: Problem, dynamics: InverseDynamicsResult, wrenches: FootWrenches
) -> Tensor:
    """Joint torques ``(B, S, L, 3)`` N m of the layout's joints but the root, about their
    origins, with the ground's reaction on the feet: a joint whose subtree holds foot
    ``i`` needs ``(cop_i - o_j) x F_i + m_i e_y`` less (inverse dynamics is linear in
    the applied forces)."""
    k = dynamics.kinematics
    skeleton = problem.skeleton
    joints = list(dynamics_layout(problem.body).joints)[1:]
    holds = torch.zeros((len(joints), 2), dtype=k.origin.dtype)
    for side, foot in enumerate(problem.feet):
        j = foot.joint
        while j > 0:
            if j in joints:
                holds[joints.index(j), side] = 1.0
            j = skeleton.parents[j]
    origin = k.origin[..., [k.joints.index(j) for j in joints], :]  # (B, S, L, 3)
    arm = wrenches.cop[..., None, :, :] - origin[..., :, None, :]  # (B, S, L, 2, 3)
    force = wrenches.force[..., None, :, :].expand_as(arm)
    free = torch.zeros_like(wrenches.force)
    free[..., 1] = wrenches.moment
    moment = torch.linalg.cross(arm, force, dim=-1) + free[..., None, :, :]
    applied = (holds[:, :, None] * moment).sum(-2)
    actuated: Tensor = dynamics.joint_torque[..., joints, :] - applied
    return actuated


@dataclass(frozen=True)
class _Integrands:
    """What Equations 6-8 integrate, per sample: torques ``(B, S, L, 3)`` in body weight
    x 1 m, root acceleration ``(B, S, 3)`` in g, angular accelerations ``(B, S, R, 3)``
    in g per metre, the PCA coefficients ``(B, S, d)`` and the basis eigenvalues
    ``(d,)`` of the prior, and the samples' quadrature weights ``dt (B, S)`` seconds."""

    torque: Tensor
    root: Tensor
    angular: Tensor
    coefficients: Tensor
    variances: Tensor
    dt: Tensor


def _integrands(
    problem: Problem,
    motion: Trajectory,
    dynamics: InverseDynamicsResult,
    ground: StanceGround | None,
) -> _Integrands:
    if ground is None:
        ground = stance_ground(problem, dynamics, motion.pitch)
    weight_metre = problem.body.total_mass * G
    variances = torch.tensor(problem.basis.eigenvalues[: problem.d], dtype=motion.q.dtype)
    return _Integrands(
        torque=actuated_torques(problem, dynamics, ground.wrenches) / weight_metre,
        root=motion.qdd[..., :3] / G,
        angular=motion.relative.alpha / G,
        coefficients=motion.coefficients,
        variances=variances,
        dt=sample_weights(problem, motion.timing),
    )


def objective_terms(
    problem: Problem,
    motion: Trajectory,
    dynamics: InverseDynamicsResult,
    ground: StanceGround | None = None,
) -> ObjectiveTerms:
    """Equations 5-8 for a batch of trajectories (``ground``: :func:`stance_ground` of
    them, when already computed)."""
    f = _integrands(problem, motion, dynamics, ground)
    GT = ((f.torque * f.torque).sum((-1, -2)) * f.dt).sum(-1)
    GA = (((f.root**2).sum(-1) + (f.angular**2).sum((-1, -2))) * f.dt).sum(-1)
    GP = ((f.coefficients**2 / f.variances).sum(-1) * f.dt).sum(-1)
    w = problem.spec.weights
    return ObjectiveTerms(GT, GA, GP, w.torque * GT + w.acceleration * GA + w.prior * GP)


def objective_residuals(
    problem: Problem,
    motion: Trajectory,
    dynamics: InverseDynamicsResult,
    ground: StanceGround | None = None,
) -> Tensor:
    """``r (B, R)`` with ``G = sum r^2`` (:func:`objective_terms`' total): each torque,
    acceleration and prior entry times the square root of its weight and its sample's
    quadrature weight. The objective is a sum of squares, so ``2 J^T J`` of these is
    its Gauss-Newton Hessian."""
    f = _integrands(problem, motion, dynamics, ground)
    w = problem.spec.weights
    parts = [
        (f.torque, w.torque),
        (f.root, w.acceleration),
        (f.angular, w.acceleration),
        (f.coefficients / f.variances.sqrt(), w.prior),
    ]
    scaled = [
        (value * (weight * f.dt).sqrt().reshape(*f.dt.shape, *[1] * (value.dim() - 2))).flatten(1)
        for value, weight in parts
        if weight > 0  # (the square root of a zero weight has no derivative)
    ]
    return torch.cat(scaled, dim=1) if scaled else f.dt[:, :0]
