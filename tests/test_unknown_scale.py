"""The objective as a sum of squares, and the unknowns' typical magnitudes estimated from
its Gauss-Newton curvature (:func:`solver.synthesis.unknown_scale`)."""

from __future__ import annotations

import pytest
import torch
from torch.func import jvp

from schemas.spec import JobSpec
from solver.database import MotionDatabase
from solver.objective import evaluate_dynamics, objective_residuals, objective_terms
from solver.problem import Problem, build_problem, stack_problems, trajectory
from solver.synthesis import curvature_diagonal, unknown_scale
from tests.test_synthesis import _moved


def residuals(problem: Problem, x: torch.Tensor) -> torch.Tensor:
    motion = trajectory(problem, x)
    return objective_residuals(problem, motion, evaluate_dynamics(problem, motion))


def test_the_residuals_square_to_the_objective(db: MotionDatabase, jump_spec: JobSpec) -> None:
    problem = build_problem(db, jump_spec)
    generator = torch.Generator().manual_seed(4)
    x = problem.initial + 0.02 * torch.randn(problem.initial.shape, generator=generator)
    motion = trajectory(problem, x)
    dynamics = evaluate_dynamics(problem, motion)
    r = objective_residuals(problem, motion, dynamics)
    total = objective_terms(problem, motion, dynamics).total
    torch.testing.assert_close((r * r).sum(-1), total, rtol=1e-12, atol=0)


def test_the_curvature_estimate_matches_the_jacobians_columns(
    db: MotionDatabase, jump_spec: JobSpec
) -> None:
    """Against ``2 |J e_j|^2`` by forward-mode differentiation for three unknowns (a
    root control point at the start, a PCA coefficient, a knee swivel): within the
    estimator's spread at 64 probes (relative standard deviation at most sqrt(2/64):
    the bound is 3.4 of those)."""
    problem = build_problem(db, jump_spec)
    estimate = curvature_diagonal(problem, probes=64)[0]
    sizes = list(problem.sizes().items())
    offsets = {name: sum(n for _, n in sizes[:i]) for i, (name, _) in enumerate(sizes)}
    columns = [offsets["root"] + 1, offsets["coefficients"] + 20, offsets["swivel"] + 5]
    x0 = problem.initial
    for j in columns:
        tangent = torch.zeros_like(x0)
        tangent[0, j] = 1.0
        _, column = jvp(lambda x: residuals(problem, x), (x0,), (tangent,))
        exact = 2.0 * float((column * column).sum())
        assert float(estimate[j]) == pytest.approx(exact, rel=0.6)
    # the stiffest unknown is a root control point's height (the IK's knees)
    stiffest = int(estimate.argmax()) - offsets["root"]
    assert 0 <= stiffest < 3 * problem.control_points and stiffest % 3 == 1


def test_scales_shrink_the_stiff_unknowns_alone_and_batch_like_one_job(
    db: MotionDatabase, jump_spec: JobSpec
) -> None:
    other = _moved(jump_spec, 0.15)
    alone = [build_problem(db, s) for s in (jump_spec, other)]
    together = unknown_scale(stack_problems(alone))
    for job, problem in enumerate(alone):
        one = unknown_scale(problem)[0]
        torch.testing.assert_close(together[job], one, rtol=1e-12, atol=0)
        curvature = curvature_diagonal(problem)[0]
        stiff = curvature > curvature.median()
        assert bool((one[~stiff] == 1.0).all()) and bool((one[stiff] < 1.0).all())
        # the scaled curvatures of the stiff unknowns are the median's
        torch.testing.assert_close(
            curvature[stiff] * one[stiff] ** 2,
            curvature.median().expand(int(stiff.sum())),
            rtol=1e-12,
            atol=0,
        )
