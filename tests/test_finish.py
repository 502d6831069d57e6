"""The SQP finish of a synthesis stage (solver.stage.StageLinearization and
solver.synthesis.finish_stage): its derivatives against central differences, and its
end on a small jump checked by reverse-mode autograd on the stage's own functions."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import Tensor

from schemas.spec import JobSpec
from solver.database import MotionDatabase
from solver.optimizer import Status
from solver.problem import Problem, build_problem
from solver.sqp import Linearization, SQPOptions
from solver.stage import StageEvaluator, StageLinearization
from solver.synthesis import finish_stage, solve_stage, stage_options, unknown_scale


@pytest.fixture(scope="module")
def problem(db: MotionDatabase, jump_spec: JobSpec) -> Problem:
    return build_problem(db, jump_spec)


@pytest.fixture(scope="module")
def linearization(problem: Problem) -> StageLinearization:
    return StageLinearization(problem, 2, unknown_scale(problem)[0], 0.01)


def into_the_box(d: np.ndarray, z: np.ndarray, linearization: StageLinearization) -> np.ndarray:
    """``d`` pointing into the box where an unknown sits on a bound (heel lifts start at
    zero, where the support's share of the foot has a kink just outside the box)."""
    d = np.where(z <= linearization.lower, np.abs(d), d)
    return np.where(z >= linearization.upper, -np.abs(d), d)


def test_derivatives_match_reverse_mode(
    problem: Problem, linearization: StageLinearization
) -> None:
    """The forward-mode gradient and Jacobians against reverse mode: ``u^T (J d)``
    against ``(J^T u)^T d``, exact to rounding of the terms summed: they add to about
    0.4 from 1400-2800 in absolute value, and a few rows' derivatives (entries of 0.03)
    move by 3e-12 when the same products are only grouped otherwise (measured: 2e-14
    to 4e-14 of the terms)."""
    rng = np.random.default_rng(0)
    z = (problem.initial[0] / linearization.scale).numpy()
    lin = linearization.linearize(z)
    f, c_eq, c_in = linearization.values(z)
    assert lin.fun == pytest.approx(f, rel=1e-12)
    np.testing.assert_allclose(lin.c_eq, c_eq, rtol=0, atol=1e-12)
    np.testing.assert_allclose(lin.c_ineq, c_in, rtol=0, atol=1e-12)
    x = linearization.to_x(z).requires_grad_(True)
    _, _, terms, cons = StageEvaluator(problem, 2).evaluate(x)
    u_eq = torch.from_numpy(rng.normal(size=c_eq.shape))
    u_in = torch.from_numpy(rng.normal(size=c_in.shape))
    objective = terms.total[0] * linearization.f_scale
    (reverse,) = torch.autograd.grad(objective + cons.eq[0] @ u_eq + cons.ineq[0] @ u_in, x)
    for _ in range(3):
        d = rng.normal(size=z.shape)
        terms = np.concatenate(
            [[lin.grad @ d], u_eq.numpy() * (lin.j_eq @ d), u_in.numpy() * (lin.j_ineq @ d)]
        )
        backward = float((reverse[0] * linearization.scale) @ torch.from_numpy(d))
        assert terms.sum() == pytest.approx(backward, rel=0, abs=1e-13 * np.abs(terms).sum())


def test_derivatives_match_central_differences(
    problem: Problem, linearization: StageLinearization
) -> None:
    """Gradient, Jacobians and the Lagrangian's Hessian against central differences
    along a direction, about a point off the bounds."""
    rng = np.random.default_rng(1)
    z = (problem.initial[0] / linearization.scale).numpy()
    d = rng.normal(size=z.shape)
    d = into_the_box(d / np.abs(d).max(), z, linearization)
    inside = z + 0.01 * d
    lin = linearization.linearize(inside)
    # The values carry rounding noise near 1e-11 (second differences in time): steps
    # of 1e-4 for the objective, 1e-5 for the more curved constraints.
    plus, minus = linearization.values(inside + 1e-4 * d), linearization.values(inside - 1e-4 * d)
    assert lin.grad @ d == pytest.approx(
        (plus[0] - minus[0]) / 2e-4, abs=1e-6 * np.abs(lin.grad).sum()
    )
    plus, minus = linearization.values(inside + 1e-5 * d), linearization.values(inside - 1e-5 * d)
    for j, k in ((lin.j_eq, 1), (lin.j_ineq, 2)):
        difference = (plus[k] - minus[k]) / 2e-5
        np.testing.assert_allclose(j @ d, difference, rtol=0, atol=1e-5 * np.abs(difference).max())
    lam, mu = rng.normal(size=lin.c_eq.shape), rng.uniform(size=lin.c_ineq.shape)
    hessian = linearization.lagrangian_hessian(inside, lam, mu)
    up, down = (
        linearization.linearize(inside + 1e-4 * d),
        linearization.linearize(inside - 1e-4 * d),
    )

    def gradient(at: Linearization) -> np.ndarray:
        return at.grad + at.j_eq.T @ lam + at.j_ineq.T @ mu

    expected = (gradient(up) - gradient(down)) / 2e-4
    # Forward differences of a gradient whose curvature changes fast (the heel lifts):
    # to within 1 % (0.4 % off in two entries here), enough for a quadratic model.
    np.testing.assert_allclose(hessian @ d, expected, rtol=0, atol=1e-2 * np.abs(expected).max())


def test_passes_of_a_few_copies_give_the_one_pass_derivatives(
    problem: Problem, linearization: StageLinearization, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Derivatives taken 9 tangents or copies to a pass (the last pass shorter) equal
    those of one pass over every unknown."""
    import solver.stage

    rng = np.random.default_rng(2)
    z = (problem.initial[0] / linearization.scale).numpy()
    n = z.shape[0]
    _, c_eq, c_in = linearization.values(z)
    lam, mu = rng.normal(size=c_eq.shape), rng.uniform(size=c_in.shape)
    monkeypatch.setattr(solver.stage, "COPIES_PER_PASS", n)
    monkeypatch.setattr(solver.stage, "TANGENTS_PER_PASS", n)
    whole = StageLinearization(problem, 2, linearization.scale, linearization.f_scale)
    one = whole.linearize(z), whole.lagrangian_hessian(z, lam, mu)
    monkeypatch.setattr(solver.stage, "COPIES_PER_PASS", 9)
    monkeypatch.setattr(solver.stage, "TANGENTS_PER_PASS", 9)
    assert n % 9 != 0
    few = StageLinearization(problem, 2, linearization.scale, linearization.f_scale)
    several = few.linearize(z), few.lagrangian_hessian(z, lam, mu)
    for field in ("grad", "c_eq", "c_ineq", "j_eq", "j_ineq"):
        np.testing.assert_allclose(
            getattr(several[0], field), getattr(one[0], field), rtol=0, atol=1e-12
        )
    # Forward differences at a step of 1e-6 amplify the passes' rounding a millionfold.
    np.testing.assert_allclose(several[1], one[1], rtol=0, atol=1e-8 * np.abs(one[1]).max())


def test_one_job_only(db: MotionDatabase, problem: Problem) -> None:
    from solver.problem import stack_problems

    with pytest.raises(ValueError, match="one job"):
        StageLinearization(stack_problems([problem, problem]), 2, torch.ones(3), 1.0)


def test_the_finish_improves_the_end_and_measures_it_truly(problem: Problem) -> None:
    """A short augmented-Lagrangian stage 1, then three finish iterations: the l1 merit
    function falls, and the stationarity the finish reports is the Lagrangian's
    projected gradient recomputed by reverse mode through the stage's own functions
    with the finish's multipliers."""
    scale = unknown_scale(problem)
    options = replace(stage_options(problem), variable_scale=scale, max_iterations=300)
    start = solve_stage(problem, 1, problem.initial.clone(), options)
    assert start.status[0] is Status.MAX_ITERATIONS
    f_scale = float(start.objective_scale[0])
    finish = finish_stage(
        problem,
        1,
        start.x[0],
        scale[0],
        f_scale,
        (start.multipliers_eq[0], start.multipliers_ineq[0]),
        SQPOptions(
            tolerance_stationarity=problem.spec.solver.optimality_tolerance,
            tolerance_feasibility=problem.spec.solver.feasibility_tolerance,
            max_iterations=4,
        ),
    )
    assert finish.iterations == 4

    def merit(fun: float, violation: Tensor) -> float:
        return fun + finish.penalty * float(violation)

    with torch.no_grad():
        before = StageEvaluator(problem, 1).evaluate(start.x)[3]
    x = (torch.from_numpy(finish.x) * scale[0])[None].requires_grad_(True)
    _, _, terms, cons = StageEvaluator(problem, 1).evaluate(x)
    l1_before = before.eq.abs().sum() + before.ineq.clamp_min(0).sum()
    l1_after = cons.eq.abs().sum() + cons.ineq.clamp_min(0).sum()
    assert merit(finish.fun, l1_after.detach()) < merit(f_scale * float(start.fun[0]), l1_before)
    lagrangian = (
        f_scale * terms.total.sum()
        + (cons.eq[0] * torch.from_numpy(finish.multipliers_eq)).sum()
        + (cons.ineq[0] * torch.from_numpy(finish.multipliers_ineq)).sum()
    )
    (grad,) = torch.autograd.grad(lagrangian, x)
    z = torch.from_numpy(finish.x)
    lin = StageLinearization(problem, 1, scale[0], f_scale)
    lower, upper = torch.from_numpy(lin.lower), torch.from_numpy(lin.upper)
    projected = torch.minimum(torch.maximum(z - grad[0] * scale[0], lower), upper) - z
    assert float(projected.abs().max()) == pytest.approx(finish.stationarity, rel=1e-8)
    assert (finish.multipliers_ineq >= -1e-9).all()


def test_jacobians_with_open_durations_and_a_key_pose_match_reverse_mode(
    db: MotionDatabase,
) -> None:
    """The straight-legged back flip with its flight's duration left open: the key
    pose's time then moves with the durations (``solver.timing``'s rows, which read
    the durations' values inside the Jacobians' ``vmap``); forward mode against reverse
    mode, exact to rounding."""
    path = Path(__file__).parent.parent / "examples" / "back_flip_88_01_straight_legs.json"
    spec = JobSpec.model_validate_json(path.read_text(encoding="utf-8"))
    phases = list(spec.phases)
    phases[1] = phases[1].model_copy(update={"duration": None})
    spec = spec.model_copy(update={"phases": phases})
    problem = build_problem(db, spec)
    linearization = StageLinearization(problem, 2, unknown_scale(problem)[0], 0.01)
    z = np.clip(
        (problem.initial[0] / linearization.scale).numpy(),
        linearization.lower,
        linearization.upper,
    )
    lin = linearization.linearize(z)
    rng = np.random.default_rng(5)
    x = linearization.to_x(z).requires_grad_(True)
    _, _, terms, cons = StageEvaluator(problem, 2).evaluate(x)
    u_eq = torch.from_numpy(rng.normal(size=lin.c_eq.shape))
    u_in = torch.from_numpy(rng.normal(size=lin.c_ineq.shape))
    objective = terms.total[0] * linearization.f_scale
    (reverse,) = torch.autograd.grad(objective + cons.eq[0] @ u_eq + cons.ineq[0] @ u_in, x)
    d = rng.normal(size=z.shape)
    forward = lin.grad @ d + u_eq.numpy() @ (lin.j_eq @ d) + u_in.numpy() @ (lin.j_ineq @ d)
    backward = float((reverse[0] * linearization.scale) @ torch.from_numpy(d))
    assert forward == pytest.approx(backward, rel=1e-10)
