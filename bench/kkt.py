"""How far a saved stage end is from a KKT point, with least-squares multipliers.

Run as ``python -m bench.kkt STAGE1.pt END.pt [--stage 1|2] [SPEC]`` on files that
``make bench-stage2`` writes (``--stage1``, ``--save``; SPEC defaults to the 2 s jump).
The optimizer's stationarity is the projected gradient of the Lagrangian with its
first-order multiplier estimates (``lambda + rho c`` after a subproblem); a subproblem
that L-BFGS leaves unsolved under a large penalty makes those estimates poor, and the
number then says little about the point itself. Here the multipliers are chosen to
make the gradient small: nonnegative least squares (``scipy.optimize.nnls``) over the
equality rows (free signs), the inequality rows within ``delta`` of active (>= 0) and
the unknowns at their bounds (>= 0), in the optimizer's scaled units (unknowns by
``unknown_scale``, the objective by ``1 / max(1, |grad|_inf)`` at the stage's start).
The constraints' Jacobian comes from one forward-mode pass over a batch of ``N`` copies
of the problem (one tangent per unknown). Prints both residuals for several ``delta``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch
import torch.autograd.forward_ad as fwad
from scipy.optimize import nnls
from torch import Tensor

from bench.common import single_thread_database
from bench.stage2 import DEFAULT_SPEC
from schemas.spec import JobSpec
from solver.problem import Problem, build_problem, lower_bounds, stack_problems, upper_bounds
from solver.synthesis import StageEvaluator, unknown_scale

DELTAS = (1e-6, 1e-5, 1e-4, 1e-3)


def objective_gradient(problem: Problem, stage: int, x: Tensor) -> Tensor:
    """``(N,)`` gradient of the stage's objective at ``x (1, N)``."""
    point = x.clone().requires_grad_(True)
    value = StageEvaluator(problem, stage).fun(point).sum()
    (grad,) = torch.autograd.grad(value, point)
    return grad[0]


def constraint_jacobians(
    problem: Problem, stage: int, x: Tensor
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Values ``(m_E,)``, ``(m_I,)`` and Jacobians ``(m_E, N)``, ``(m_I, N)`` at ``x``
    of the one-job ``problem``."""
    n = x.shape[1]
    copies = stack_problems([problem] * n)
    with fwad.dual_level():
        dual = fwad.make_dual(x.expand(n, n).clone(), torch.eye(n, dtype=x.dtype))
        evaluator = StageEvaluator(copies, stage)
        eq, ineq = fwad.unpack_dual(evaluator.eq(dual)), fwad.unpack_dual(evaluator.ineq(dual))
        return (
            eq.primal[0].detach(),
            ineq.primal[0].detach(),
            eq.tangent.detach().T,
            ineq.tangent.detach().T,
        )


def least_squares_residual(
    gradient: Tensor, j_eq: Tensor, j_active: Tensor, bound_columns: Tensor
) -> tuple[float, float]:
    """``(|r|_inf, largest inequality multiplier)`` of ``r = g + J_E^T l + J_A^T m + B v``
    at the least-squares ``l`` (free), ``m >= 0``, ``v >= 0``; all in one space."""
    a = torch.cat([j_eq.T, -j_eq.T, j_active.T, bound_columns], 1).numpy()
    y, _ = nnls(a, -gradient.numpy(), maxiter=50 * a.shape[1])
    residual = a @ y + gradient.numpy()
    k_eq, k_in = j_eq.shape[0], j_active.shape[0]
    mu = y[2 * k_eq : 2 * k_eq + k_in]
    return float(np.abs(residual).max()), float(mu.max()) if k_in else 0.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("stage1", type=Path, help="stage 1's end (the stage's start for 2)")
    parser.add_argument("end", type=Path, help="the stage end to measure")
    parser.add_argument("spec", nargs="?", type=Path, default=DEFAULT_SPEC)
    parser.add_argument("--stage", type=int, choices=(1, 2), default=2)
    args = parser.parse_args()
    db = single_thread_database()
    spec = JobSpec.model_validate_json(args.spec.read_text(encoding="utf-8"))
    problem = stack_problems([build_problem(db, spec)])
    scale = unknown_scale(problem)[0]
    first = torch.load(args.stage1, weights_only=False)
    end = torch.load(args.end, weights_only=False)
    start = first["x"] if args.stage == 2 else problem.initial
    x = end["x"]
    f_scale = 1.0 / max(
        1.0, float((objective_gradient(problem, args.stage, start) * scale).abs().max())
    )
    g = objective_gradient(problem, args.stage, x)
    started = time.perf_counter()
    c_eq, c_in, j_eq, j_in = constraint_jacobians(problem, args.stage, x)
    print(
        f"Jacobians {time.perf_counter() - started:.1f} s: {j_eq.shape[0]} equality and "
        f"{j_in.shape[0]} inequality rows; violation {float(c_eq.abs().max()):.3g} / "
        f"{float(c_in.clamp_min(0).max()):.3g}"
    )
    lower, upper = lower_bounds(problem).reshape(-1), upper_bounds(problem).reshape(-1)
    at_lower, at_upper = (x[0] - lower).abs() < 1e-9, (upper - x[0]).abs() < 1e-9
    warm = end["warm"]
    lam = torch.zeros_like(c_eq)
    lam[: warm.multipliers_eq.shape[1]] = warm.multipliers_eq[0]
    mu = torch.zeros_like(c_in)
    mu[: warm.multipliers_ineq.shape[1]] = warm.multipliers_ineq[0]
    first_order = (g + j_eq.T @ lam + j_in.T @ mu) * scale
    # At a lower bound a Lagrangian gradient pushing up is met by the bound, and so on.
    first_order[at_lower] = first_order[at_lower].clamp(max=0.0)
    first_order[at_upper] = first_order[at_upper].clamp(min=0.0)
    print(
        f"first-order multipliers: scaled |P r|_inf {f_scale * float(first_order.abs().max()):.4g}"
        f" (largest inequality multiplier {float(mu.max()):.4g})"
    )
    eye = torch.eye(x.shape[1], dtype=x.dtype)
    bounded = (at_lower | at_upper).nonzero()[:, 0]
    bound_columns = eye[:, bounded] * torch.where(at_lower[bounded], -1.0, 1.0)
    for delta in DELTAS:
        active = c_in >= -delta
        residual, largest = least_squares_residual(
            g * scale, j_eq * scale, j_in[active] * scale, bound_columns
        )
        print(
            f"least squares, rows within {delta:g} of active ({int(active.sum())} of them): "
            f"scaled |r|_inf {f_scale * residual:.4g} (largest inequality multiplier {largest:.4g})"
        )


if __name__ == "__main__":
    main()
