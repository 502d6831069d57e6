"""The objective G(M) of the paper's Section 4.4 (Equations 5-8), batched.

``G = wT GT + wA GA + wP GP`` with, integrated over the samples (trapezoid rule),

* ``GT = integral sum_j |tau_j|^2 dt`` (Equation 6), joint torques (not the root's
  residual) in units of body weight x 1 m, so that the weights mean the same for any
  body;
* ``GA = integral (|p''|^2 + sum_i q_i''^2) dt`` (Equation 7), root acceleration in
  units of g, angular accelerations in units of g / 1 m;
* ``GP = integral sum_i A_i^2 / lambda_i dt`` (Equation 8), the PCA prior.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from solver.dynamics import GRAVITY, InverseDynamicsResult, dynamics_layout, inverse_dynamics
from solver.problem import Problem, Trajectory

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
    return inverse_dynamics(problem.body, motion.q, motion.qd, motion.qdd)


def objective_terms(
    problem: Problem, motion: Trajectory, dynamics: InverseDynamicsResult
) -> ObjectiveTerms:
    """Equations 5-8 for a batch of trajectories."""
    dt = problem.quadrature.to(motion.q.dtype)  # (S,) seconds per sample
    weight_metre = problem.body.total_mass * G
    rows = list(dynamics_layout(problem.body).joints)[1:]
    torque = dynamics.joint_torque[..., rows, :] / weight_metre
    GT = ((torque * torque).sum((-1, -2)) * dt).sum(-1)
    rotation = torch.tensor(problem.skeleton.is_rotation_channel)
    acc = motion.qdd / G
    GA = (((acc[..., ~rotation] ** 2).sum(-1) + (acc[..., rotation] ** 2).sum(-1)) * dt).sum(-1)
    variances = torch.tensor(problem.basis.eigenvalues[: problem.d], dtype=motion.q.dtype)
    GP = ((motion.coefficients**2 / variances).sum(-1) * dt).sum(-1)
    w = problem.spec.weights
    return ObjectiveTerms(GT, GA, GP, w.torque * GT + w.acceleration * GA + w.prior * GP)
