"""The Sl1QP finish (solver.sqp) against IPOPT on the Hock-Schittkowski problems, its
KKT points checked by autograd, and its edges: infeasible problems, the Maratos effect,
limits, bad input."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace

import numpy as np
import pytest
import torch
from torch import Tensor

from solver.optimizer import Status
from solver.sqp import (
    Linearize,
    SQPIterate,
    SQPOptions,
    SQPResult,
    Values,
    damped_bfgs,
    kkt_multipliers,
    linearization_of,
    sl1qp,
    trust_region_subproblem,
)
from tests.hock_schittkowski import PROBLEMS, HSProblem
from tests.test_optimizer import reference_solutions_of

REGULAR = [name for name in PROBLEMS if name != "hs13"]


def solve(problem: HSProblem, exact: bool = False, **options: object) -> SQPResult:
    """``exact``: the quadratic model from the Lagrangian's Hessian by autograd, made
    positive definite at every point, instead of BFGS updates."""
    linearize, values = linearization_of(problem.fun, problem.eq, problem.ineq)
    lower, upper = np.array(problem.lower), np.array(problem.upper)
    x0 = np.clip(np.array(problem.x0), lower, upper)
    return sl1qp(
        linearize,
        values,
        x0,
        lower,
        upper,
        SQPOptions(**options),  # type: ignore[arg-type]
        lagrangian_hessian=lagrangian_hessian_of(problem) if exact else None,
    )


def lagrangian_hessian_of(
    problem: HSProblem,
) -> Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]:
    def hessian(x: np.ndarray, lam: np.ndarray, mu: np.ndarray) -> np.ndarray:
        def lagrangian(point: Tensor) -> Tensor:
            value = problem.fun(point[None])[0]
            if problem.eq is not None:
                value = value + problem.eq(point[None])[0] @ torch.from_numpy(lam)
            if problem.ineq is not None:
                value = value + problem.ineq(point[None])[0] @ torch.from_numpy(mu)
            return value

        H: Tensor = torch.autograd.functional.hessian(lagrangian, torch.from_numpy(x))  # type: ignore[no-untyped-call]
        return H.numpy()

    return hessian


@pytest.mark.parametrize("exact", [False, True], ids=["bfgs", "exact"])
@pytest.mark.parametrize("name", REGULAR)
def test_reaches_ipopts_optimum(name: str, exact: bool) -> None:
    result = solve(PROBLEMS[name], exact, max_iterations=200)
    assert result.status is Status.CONVERGED
    reference = reference_solutions_of(name)["ipopt"]
    assert abs(result.fun - reference) <= 1e-6 * max(1.0, abs(reference))


def lagrangian_gradient(problem: HSProblem, result: SQPResult) -> Tensor:
    """``grad f + J_E^T l + J_I^T m`` at the result, by autograd on the problem's own
    functions (not the solver's linearization)."""
    x = torch.tensor(result.x[None], requires_grad=True)
    lagrangian = problem.fun(x).sum()
    if problem.eq is not None:
        lagrangian = lagrangian + (problem.eq(x)[0] * torch.from_numpy(result.multipliers_eq)).sum()
    if problem.ineq is not None:
        lagrangian = (
            lagrangian + (problem.ineq(x)[0] * torch.from_numpy(result.multipliers_ineq)).sum()
        )
    (grad,) = torch.autograd.grad(lagrangian, x)
    return grad[0]


@pytest.mark.parametrize("exact", [False, True], ids=["bfgs", "exact"])
@pytest.mark.parametrize("name", REGULAR)
def test_the_end_is_a_kkt_point(name: str, exact: bool) -> None:
    """With the exact Hessian the multipliers come back from ``H + sigma A^T A``'s
    program, corrected by ``sigma A d``; the KKT conditions check them."""
    problem = PROBLEMS[name]
    result = solve(problem, exact, max_iterations=200)
    grad = lagrangian_gradient(problem, result).numpy()
    lower, upper = np.array(problem.lower), np.array(problem.upper)
    projected = np.clip(result.x - grad, lower, upper) - result.x
    assert np.abs(projected).max() <= 1e-7
    assert (result.multipliers_ineq >= -1e-9).all()
    if problem.ineq is not None:
        with torch.no_grad():
            c = problem.ineq(torch.tensor(result.x[None]))[0].numpy()
        assert (c <= 1e-8).all()
        assert np.abs(np.minimum(-c, result.multipliers_ineq)).max() <= 1e-7


def test_hs13_degenerate_optimum_ends_near_it() -> None:
    """HS 13's optimum sits on a cusp where no multiplier exists: no KKT point to
    converge to, but the iterates approach it and the solve ends cleanly."""
    result = solve(PROBLEMS["hs13"], max_iterations=100)
    assert result.status is Status.MAX_ITERATIONS
    assert abs(result.fun - 1.0) < 1e-3
    assert result.max_violation < 1e-8


def circle() -> tuple[object, object]:
    """Powell's example of the Maratos effect (Nocedal & Wright, Example 15.4):
    ``min 2 (x1^2 + x2^2 - 1) - x1`` on the unit circle, solution ``(1, 0)``."""

    def fun(x: Tensor) -> Tensor:
        return 2 * (x[:, 0] ** 2 + x[:, 1] ** 2 - 1) - x[:, 0]

    def eq(x: Tensor) -> Tensor:
        return (x[:, 0] ** 2 + x[:, 1] ** 2 - 1)[:, None]

    return linearization_of(fun, eq)


def test_second_order_correction_overcomes_the_maratos_effect() -> None:
    linearize, values = circle()
    x0 = np.array([math.cos(0.3), math.sin(0.3)])
    bound = np.full(2, math.inf)
    # The Lagrangian's Hessian at the solution (multiplier -3/2) is the identity.
    result = sl1qp(linearize, values, x0, -bound, bound, SQPOptions(initial_radius=1.0))  # type: ignore[arg-type]
    assert result.status is Status.CONVERGED
    assert np.allclose(result.x, [1.0, 0.0], atol=1e-8)
    assert result.iterations <= 10
    assert result.multipliers_eq[0] == pytest.approx(-1.5, abs=1e-7)


@pytest.mark.parametrize("name", REGULAR)
def test_the_augmented_merit_reaches_ipopts_optimum(name: str) -> None:
    result = solve(PROBLEMS[name], True, max_iterations=200, merit="augmented")
    assert result.status is Status.CONVERGED
    reference = reference_solutions_of(name)["ipopt"]
    assert abs(result.fun - reference) <= 1e-6 * max(1.0, abs(reference))
    grad = lagrangian_gradient(PROBLEMS[name], result).numpy()
    lower, upper = np.array(PROBLEMS[name].lower), np.array(PROBLEMS[name].upper)
    assert np.abs(np.clip(result.x - grad, lower, upper) - result.x).max() <= 1e-7


def test_an_infeasible_problem_ends_infeasible() -> None:
    """``x1^2 + x2^2 <= -1`` has no solution; the iterates reach the minimum of the
    infeasibility (the origin) and stop there."""
    linearize, values = linearization_of(
        lambda x: (x * x).sum(-1) + x[:, 0],
        ineq=lambda x: ((x * x).sum(-1) + 1.0)[:, None],
    )
    bound = np.full(2, 10.0)
    result = sl1qp(
        linearize, values, np.array([1.0, 2.0]), -bound, bound, SQPOptions(max_iterations=200)
    )
    assert result.status is Status.INFEASIBLE
    assert result.max_violation == pytest.approx(1.0, abs=1e-6)


def test_dependent_active_rows_keep_the_penalty_near_the_least_squares_multipliers() -> None:
    """An equality written as two opposite inequalities, ``x1 + x2 >= 1`` and ``x1 + x2
    <= 1``, with ``min x1^2 + x2^2`` (multiplier 1 at the optimum ``(1/2, 1/2)``): the
    rows' multipliers ``y1 - y2 = 1`` are not unique, and any pair with both large
    solves the program. The penalty follows the minimum-norm pair (1/2 each), not the
    pair the program's interior-point method returns."""
    linearize, values = linearization_of(
        lambda x: (x * x).sum(-1),
        ineq=lambda x: torch.stack([1.0 - x.sum(-1), x.sum(-1) - 1.0], -1),
    )
    bound = np.full(2, 10.0)
    options = SQPOptions(initial_penalty=1.0, initial_radius=10.0)
    result = sl1qp(linearize, values, np.array([-2.0, 0.5]), -bound, bound, options)
    assert result.status is Status.CONVERGED
    assert np.allclose(result.x, [0.5, 0.5], atol=1e-8)
    assert result.penalty <= 2.0


def _dependent_rows() -> tuple[Linearize, Values, np.ndarray, np.ndarray]:
    """``min |x - (2, 2, -1)|^2`` over ``x1 + x2 <= 1`` written twice (dependent rows),
    one equality ``x1 - x2 = 0`` and ``x3 >= 0`` as a bound: linearize, values and the
    bounds. The optimum ``(1/2, 1/2, 0)``: the rows' multipliers sum to 3, the
    equality's is 0 and the bound's is 2."""
    linearize, values = linearization_of(
        lambda x: ((x - torch.tensor([2.0, 2.0, -1.0], dtype=x.dtype)) ** 2).sum(-1),
        eq=lambda x: (x[..., 0] - x[..., 1])[..., None],
        ineq=lambda x: torch.stack([x[..., 0] + x[..., 1] - 1.0] * 2, -1),
    )
    return linearize, values, np.array([-5.0, -5.0, 0.0]), np.full(3, 5.0)


def test_the_points_own_multipliers_show_a_kkt_point_stationary() -> None:
    linearize, _, lower, upper = _dependent_rows()
    point = np.array([0.5, 0.5, 0.0])
    lin = linearize(point)
    lam, mu = kkt_multipliers(lin, point, lower, upper, nu=100.0)
    gradient = lin.grad + lin.j_eq.T @ lam + lin.j_ineq.T @ mu
    assert np.all(mu >= 0)
    assert mu.sum() == pytest.approx(3.0, abs=1e-12)
    assert lam == pytest.approx([0.0], abs=1e-12)
    # What is left is the bound's: x3 sits on its lower bound, pushed down by 2.
    assert gradient == pytest.approx([0.0, 0.0, 2.0], abs=1e-12)


def test_an_unknown_within_rounding_of_its_bound_takes_a_bound_multiplier() -> None:
    """``min (x1 - 2)^2 + (x2 + 1)^2`` over ``x1 + x2 <= 1``, ``x2 >= 0``, at ``(1,
    1e-13)`` (a step clipped to the bound lands within an ulp of it): the row's
    multiplier 2 and the bound's 4 make it stationary; without the bound the row's
    least-squares multiplier is 0 and the measure 2."""
    linearize, _ = linearization_of(
        lambda x: (x[..., 0] - 2.0) ** 2 + (x[..., 1] + 1.0) ** 2,
        ineq=lambda x: (x[..., 0] + x[..., 1] - 1.0)[..., None],
    )
    lower, upper = np.array([-5.0, 0.0]), np.full(2, 5.0)
    point = np.array([1.0, 1e-13])
    lin = linearize(point)
    lam, mu = kkt_multipliers(lin, point, lower, upper, nu=100.0)
    gradient = lin.grad + lin.j_eq.T @ lam + lin.j_ineq.T @ mu
    projected = np.clip(point - gradient, lower, upper) - point
    assert mu == pytest.approx([2.0], abs=1e-9)
    assert float(np.abs(projected).max()) < 1e-9


def test_the_points_own_multipliers_do_not_show_a_non_kkt_point_stationary() -> None:
    """Off the optimum along the rows' face no multipliers of the right sign cancel
    the gradient: the measure stays away from zero."""
    linearize, _, lower, upper = _dependent_rows()
    point = np.array([0.3, 0.3, 0.0])
    lin = linearize(point)
    lam, mu = kkt_multipliers(lin, point, lower, upper, nu=100.0)
    gradient = lin.grad + lin.j_eq.T @ lam + lin.j_ineq.T @ mu
    projected = np.clip(point - gradient, lower, upper) - point
    assert float(np.abs(projected).max()) > 1.0


def test_a_start_at_a_kkt_point_ends_converged_at_once() -> None:
    """From the optimum itself with no multipliers given, the point's own show it
    converged at the first linearization (the model saw nothing to gain there, and the
    solve used to end at its iteration limit)."""
    linearize, values, lower, upper = _dependent_rows()
    result = sl1qp(linearize, values, np.array([0.5, 0.5, 0.0]), lower, upper)
    assert result.status is Status.CONVERGED
    assert result.iterations == 1
    assert result.multipliers_ineq.sum() == pytest.approx(3.0, abs=1e-9)


def test_bounds_hold_and_a_bound_constrained_optimum_is_found() -> None:
    linearize, values = linearization_of(lambda x: ((x - 3.0) ** 2).sum(-1))
    lower, upper = np.array([-1.0, -1.0]), np.array([1.0, 5.0])
    result = sl1qp(linearize, values, np.zeros(2), lower, upper)
    assert result.status is Status.CONVERGED
    assert np.allclose(result.x, [1.0, 3.0], atol=1e-8)


def test_cancellation_and_iteration_limit() -> None:
    problem = PROBLEMS["hs71"]
    assert solve(problem, should_stop=lambda: True).status is Status.CANCELLED
    limited = solve(problem, max_iterations=2)
    assert limited.status is Status.MAX_ITERATIONS
    assert limited.iterations == 2


def test_the_callback_counts_the_programs_a_rejected_step_took() -> None:
    """``min x^4 / 4`` from 3 with ``B = 1`` and a region of 100: the first program's
    step to -24 and the next (region 6.75) to -3.75 raise ``f``; the third (region
    27 / 16) reaches 1.31, accepted. Later steps are reported one by one."""
    linearize, values = linearization_of(lambda x: x[:, 0] ** 4 / 4)
    bound = np.full(1, math.inf)
    seen: list[SQPIterate] = []
    result = sl1qp(
        linearize,
        values,
        np.array([3.0]),
        -bound,
        bound,
        SQPOptions(initial_radius=100.0, max_iterations=5),
        callback=seen.append,
    )
    assert [it.iteration for it in seen] == list(range(2, result.iterations + 1))
    assert seen[0].programs == 3
    assert seen[0].step == pytest.approx(27 / 16)
    assert seen[0].objective == pytest.approx((3 - 27 / 16) ** 4 / 4)
    assert all(it.programs >= 1 and it.sigma == 0.0 for it in seen)
    # f falls from 20.25 to 0.74 where the model f - g d + d^2 / 2 predicted 44.2.
    assert seen[0].ratio == pytest.approx(
        (81 / 4 - (3 - 27 / 16) ** 4 / 4) / (27 * 27 / 16 - (27 / 16) ** 2 / 2)
    )


def _double_wells(x: Tensor) -> Tensor:
    """``sum(x^4 / 4 - x^2) + 0.3 sum(x_i x_i+1)`` of ``x (B, 8)``: concave near 0."""
    return (x**4 / 4 - x**2).sum(1) + 0.3 * (x[:, 1:] * x[:, :-1]).sum(1)


DOUBLE_WELLS = HSProblem(
    name="double wells",
    fun=_double_wells,
    eq=lambda x: (x.sum(1) - 1.0)[:, None],
    ineq=lambda x: torch.stack([x[:, 0] - 1.5, -x[:, 1] - 1.5], 1),
    x0=(0.0,) * 8,
    lower=(-math.inf,) * 8,
    upper=(math.inf,) * 8,
    x_star=(),
    f_star=math.nan,
)


def _solve_double_wells(seed: int, **options: object) -> SQPResult:
    problem = replace(
        DOUBLE_WELLS, x0=tuple(np.random.default_rng(seed).normal(scale=0.01, size=8))
    )
    return solve(problem, exact=True, **options)


def test_curved_steps_leave_an_indefinite_region_in_fewer_iterations() -> None:
    """From ten starts near a saddle of eight coupled double wells under one equality
    (the Hessian indefinite on the constraint's tangent space until the end), the steps
    carried along the face by the true Hessian reach a KKT point in fewer iterations
    than the convexified program's steps alone (measured: 11-13 against 15-34)."""
    curved = [_solve_double_wells(seed, tolerance_stationarity=1e-6) for seed in range(10)]
    flat = [
        _solve_double_wells(seed, tolerance_stationarity=1e-6, curved_steps=False)
        for seed in range(10)
    ]
    assert all(r.status is Status.CONVERGED for r in curved + flat)
    for result in curved:
        linearize, _ = linearization_of(DOUBLE_WELLS.fun, DOUBLE_WELLS.eq, DOUBLE_WELLS.ineq)
        assert result.stationarity <= 1e-6
        lin = linearize(result.x)
        gradient = lin.grad + lin.j_eq.T @ result.multipliers_eq
        gradient += lin.j_ineq.T @ result.multipliers_ineq
        assert np.abs(gradient).max() <= 1e-6
    mean = np.mean([r.iterations for r in curved])
    assert mean <= 0.75 * np.mean([r.iterations for r in flat])


def test_a_multiplier_left_on_an_inactive_row_does_not_keep_the_solve_going() -> None:
    """The interior point left 5e-8 on a row 1e-2 inside, above the complementarity
    tolerance of 1e-8: the solve ran to its iteration limit at a KKT point."""
    result = _solve_double_wells(0, max_iterations=60)
    assert result.status is Status.CONVERGED
    assert result.complementarity <= 1e-8


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("radius", [0.1, 1.0, 10.0])
def test_the_trust_region_step_meets_more_and_sorensens_conditions(
    seed: int, radius: float
) -> None:
    """The global minimizer of an indefinite (or definite) quadratic in a ball, by the
    conditions that characterize it: ``(M + lam I) u = -g``, ``M + lam I`` positive
    semidefinite, ``lam >= 0`` and ``lam (radius - |u|) = 0``; and no sampled point of
    the ball lies lower. Seeds 4 and 5 are the hard case (``g`` orthogonal to the
    lowest eigenvector of an indefinite ``M``)."""
    rng = np.random.default_rng(seed)
    Q = np.linalg.qr(rng.normal(size=(6, 6)))[0]
    w = rng.normal(size=6) * 3
    if seed >= 4:
        w[0] = -abs(w).max() - 1.0
    M = (Q * w) @ Q.T
    g = rng.normal(size=6)
    if seed >= 4:
        g -= (Q[:, np.argmin(w)] @ g) * Q[:, np.argmin(w)]
    u = trust_region_subproblem(g, M, radius)
    norm = float(np.linalg.norm(u))
    assert norm <= radius * (1 + 1e-10)
    inside = norm < radius * (1 - 1e-8)
    lam = 0.0 if inside else -float(u @ (M @ u + g)) / norm**2
    assert lam >= -1e-9
    assert np.abs((M + lam * np.eye(6)) @ u + g).max() <= 1e-8 * (1 + abs(lam))
    assert np.linalg.eigvalsh(M + lam * np.eye(6))[0] >= -1e-8 * (1 + abs(w).max())

    def model(v: np.ndarray) -> np.ndarray:
        return v @ g + 0.5 * np.einsum("...i,ij,...j->...", v, M, v)

    samples = rng.normal(size=(20000, 6))
    samples *= (
        radius
        * rng.uniform(size=(20000, 1)) ** (1 / 6)
        / np.linalg.norm(samples, axis=1, keepdims=True)
    )
    assert model(samples).min() >= float(model(u)) - 1e-12 * (1 + radius**2)


def test_damped_bfgs_stays_positive_definite() -> None:
    """Along an indefinite Hessian's steps (half of them negative curvature) the
    update keeps ``B`` symmetric positive definite."""
    rng = np.random.default_rng(0)
    hessian = np.diag([3.0, 1.0, -1.0, -2.0])
    B = np.eye(4)
    for _ in range(20):
        s = rng.normal(size=4)
        B = damped_bfgs(B, s, hessian @ s)
        assert np.allclose(B, B.T)
        eigenvalues = np.linalg.eigvalsh(B)
        assert eigenvalues.min() > 1e-12 * eigenvalues.max()


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("max_iterations", 0),
        ("initial_radius", 0.0),
        ("tolerance_stationarity", -1.0),
        ("time_limit", 0.0),
        ("merit", "l2"),
    ],
)
def test_invalid_options(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        SQPOptions(**{field: value})  # type: ignore[arg-type]


def test_a_start_outside_the_bounds_is_refused() -> None:
    linearize, values = linearization_of(lambda x: (x * x).sum(-1))
    with pytest.raises(ValueError, match="bounds"):
        sl1qp(linearize, values, np.array([2.0]), np.array([-1.0]), np.array([1.0]))
