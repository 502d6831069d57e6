"""Sequential quadratic programming: Fletcher's Sl1QP with a trust region, to finish a
solve the augmented Lagrangian brought close.

For one problem::

    minimize f(x)  subject to  c_E(x) = 0,  c_I(x) <= 0,  lower <= x <= upper

each iteration linearizes every constraint and solves the elastic quadratic program

    min_d  g^T d + d^T B d / 2 + nu (|c_E + J_E d|_1 + |max(0, c_I + J_I d)|_1)
    s.t.   lower <= x + d <= upper,  |d|_inf <= radius

(R. Fletcher, *Practical Methods of Optimization*, 2nd ed., Wiley 1987, Section 14.5;
J. Nocedal and S. Wright, *Numerical Optimization*, 2nd ed., Springer 2006, Section
18.5), which always has a solution, by PIQP's dense interior-point method. The step is
kept by the ratio of the l1 merit function's actual decrease ``phi = f + nu |c|_1`` to
the model's; a rejected step gets second-order corrections (the least-squares
projection of ``x + d`` back onto the rows the step holds, then the same program with
the constraints' values at ``x + d``; they meet the constraints' curvature along ``d``:
without them the trust region shrank to 2e-4 on the synthesis' stage 2, the Maratos
effect), then a smaller region. ``B`` is the Lagrangian's Hessian made positive
definite, anew at every point, or Powell's damped BFGS updates of it. The penalty
``nu`` grows when the least-squares multipliers of a step the region does not cut
exceed half of it, or when a 1000 times larger penalty would make the linearized
constraints much more feasible (a steering rule after Byrd, Nocedal and Waltz, 2008).

Why it exists: the augmented Lagrangian's L-BFGS subproblems do the global work well
(from a motion whose landing needs six times the ankles' torque limits to a feasible
one) but end far from stationary, because their curvature pairs cannot follow which of
thousands of inequality rows are active; with the rows linearized, an active set of
about 90 rows is found at once. From a 2000-iteration end of the synthesis' stage 2 on
the 2 s jump it converges in 28 iterations, the last three going 1e-2, 5e-4, 5e-8.

Arrays are NumPy float64: the quadratic programs are dense in ``n`` and solved on one
point at a time. Each constraint's Jacobian is needed at every iteration, so this suits
problems of a few hundred unknowns whose Jacobian is affordable.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
import piqp
import torch
from scipy.linalg import null_space
from scipy.optimize import brentq, lsq_linear
from torch import Tensor

from solver.optimizer import Status

# Trust-region steering: keep a step whose actual decrease is at least ACCEPT of the
# model's; grow the region after a step at its edge that got GROW of it.
ACCEPT, GROW = 0.1, 0.75
# The steering rule compares with a program whose penalty is this much larger.
STEERING_FACTOR = 1e3


@dataclass(frozen=True)
class Linearization:
    """Values and first derivatives at one point ``x (n,)``: ``fun``, ``grad (n,)``,
    ``c_eq (m_E,)``, ``c_ineq (m_I,)``, ``j_eq (m_E, n)``, ``j_ineq (m_I, n)``."""

    fun: float
    grad: np.ndarray
    c_eq: np.ndarray
    c_ineq: np.ndarray
    j_eq: np.ndarray
    j_ineq: np.ndarray

    def shifted(self, c_eq: np.ndarray, c_ineq: np.ndarray, d: np.ndarray) -> Linearization:
        """The same derivatives with the constraints' constants moved so that the
        linearization at ``d`` takes the values ``c_eq``, ``c_ineq`` (the second-order
        correction's program)."""
        return Linearization(
            self.fun,
            self.grad,
            c_eq - self.j_eq @ d,
            c_ineq - self.j_ineq @ d,
            self.j_eq,
            self.j_ineq,
        )


# One point to its linearization; one point to (f, c_E, c_I) without derivatives.
Linearize = Callable[[np.ndarray], Linearization]
Values = Callable[[np.ndarray], tuple[float, np.ndarray, np.ndarray]]
# (x, lam, mu) to the Lagrangian's Hessian (n, n).
LagrangianHessian = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]
# Eigenvalues of a convexified Hessian are at least this fraction of the largest.
EIGENVALUE_FLOOR = 1e-8
# A linearized row within this of zero at a step is active there.
ACTIVE_TOLERANCE = 1e-7
# A linearized row below -INACTIVE_SLACK at a step is inactive there, multiplier zero.
INACTIVE_SLACK = 1e-6


@dataclass(frozen=True)
class SQPOptions:
    """Convergence as :class:`solver.optimizer.OptimizerOptions`: largest violation,
    projected gradient of the Lagrangian ``|P(x - grad L) - x|_inf`` and complementarity
    ``|min(-c_I, mu)|_inf`` within the tolerances, with the step's multipliers or, at a
    feasible point, the point's own where those come nearer (:func:`_certified`).
    ``max_iterations`` counts linearizations; ``time_limit`` wall-clock seconds;
    ``curved_steps`` carries each program's step along its face by the exact Hessian
    (:func:`_curved_step`); ``merit`` "augmented" also keeps a step the augmented
    Lagrangian accepts (:func:`_augmented_ratio`); ``should_stop`` is asked before each
    linearization (True ends ``cancelled``)."""

    tolerance_stationarity: float = 1e-8
    tolerance_feasibility: float = 1e-8
    max_iterations: int = 100
    initial_radius: float = 0.1
    max_radius: float = 1e3
    initial_penalty: float = 100.0
    max_penalty: float = 1e10
    time_limit: float | None = None
    curved_steps: bool = True
    merit: Literal["l1", "augmented"] = "l1"
    should_stop: Callable[[], bool] | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        for name in (
            "tolerance_stationarity",
            "tolerance_feasibility",
            "initial_radius",
            "max_radius",
            "initial_penalty",
            "max_penalty",
        ):
            if not getattr(self, name) > 0:
                raise ValueError(f"options.{name} must be > 0, got {getattr(self, name)}")
        if self.max_iterations < 1:
            raise ValueError(f"options.max_iterations must be >= 1, got {self.max_iterations}")
        if self.merit not in ("l1", "augmented"):
            raise ValueError(f"options.merit must be 'l1' or 'augmented', got {self.merit!r}")
        if self.time_limit is not None and not self.time_limit > 0:
            raise ValueError(f"options.time_limit must be > 0 or None, got {self.time_limit}")


@dataclass(frozen=True)
class SQPIterate:
    """One iteration, as given to the callback: the linearizations so far, ``f``, the
    largest violation, the stationarity, the step's ``|d|_inf``, the trust radius, the
    penalty ``nu``, the ``sigma`` the step's model added across the constraints
    (:func:`convexified`: 0 where it flipped eigenvalues instead, or without an exact
    Hessian), how many programs the step solved for penalties and regions (1: the first
    was accepted) and its ratio of the merit function's actual decrease to the model's
    (nan where the model saw nothing to gain), and whether the step was carried along
    its face by the true Hessian (:func:`_curved_step`)."""

    iteration: int
    objective: float
    max_violation: float
    stationarity: float
    step: float
    radius: float
    penalty: float
    sigma: float = 0.0
    programs: int = 1
    ratio: float = math.nan
    curved: bool = False


@dataclass(frozen=True)
class SQPResult:
    """How the solve ended: ``x (n,)`` the last accepted point, ``fun``, ``status``,
    ``iterations`` (linearizations), ``max_violation``, ``stationarity`` and
    ``complementarity`` at ``x`` with the multipliers ``multipliers_eq (m_E,)``,
    ``multipliers_ineq (m_I,)`` (``grad f + J_E^T l_E + J_I^T l_I`` stationary), the
    final ``penalty`` and ``wall_time`` seconds."""

    x: np.ndarray
    fun: float
    status: Status
    iterations: int
    max_violation: float
    stationarity: float
    complementarity: float
    multipliers_eq: np.ndarray
    multipliers_ineq: np.ndarray
    penalty: float
    wall_time: float


@dataclass(frozen=True)
class _Step:
    """A solved program: the step ``d (n,)``, multipliers ``lam (m_E,)``, ``mu (m_I,)``,
    the model's predicted decrease of the merit function, the largest least-squares
    multiplier of the rows the step meets and the linearized l1 infeasibility at
    ``d``."""

    d: np.ndarray
    lam: np.ndarray
    mu: np.ndarray
    predicted: float
    largest: float
    infeasibility: float


def l1_infeasibility(c_eq: np.ndarray, c_ineq: np.ndarray) -> float:
    """``|c_E|_1 + |max(0, c_I)|_1``."""
    return float(np.abs(c_eq).sum() + np.maximum(c_ineq, 0.0).sum())


def max_violation(c_eq: np.ndarray, c_ineq: np.ndarray) -> float:
    return float(max(np.abs(c_eq).max(initial=0.0), np.maximum(c_ineq, 0.0).max(initial=0.0)))


def complementarity(c_ineq: np.ndarray, mu: np.ndarray) -> float:
    return float(np.abs(np.minimum(-c_ineq, mu)).max(initial=0.0))


@dataclass(frozen=True)
class _Program:
    """PIQP's dense ``min v^T P v / 2 + c^T v, G v <= h, lower <= v <= upper`` for the
    elastic program over ``v = (d, t)``: one elastic ``t >= 0`` per equality row and per
    inequality row ``violated`` at ``d = 0``; the rows ``met`` there stay hard (``d = 0``
    meets them, so the program is feasible)."""

    P: np.ndarray
    c: np.ndarray
    G: np.ndarray
    h: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    violated: np.ndarray
    met: np.ndarray


def _program(
    lin: Linearization,
    B: np.ndarray,
    rows: np.ndarray,
    step_lo: np.ndarray,
    step_hi: np.ndarray,
    nu: float,
) -> _Program:
    """The elastic program of the inequality ``rows`` (indices) and every equality row,
    within the step's bounds ``(n,)``."""
    n = lin.grad.shape[0]
    violated, met = rows[lin.c_ineq[rows] > 0], rows[lin.c_ineq[rows] <= 0]
    m_e, m_v = lin.c_eq.shape[0], violated.shape[0]
    m_t = m_e + m_v
    P = np.zeros((n + m_t, n + m_t))
    P[:n, :n] = B
    G = np.zeros((2 * m_e + m_v + met.shape[0], n + m_t))
    # |c_E + J_E d| <= t_E as two rows, c_I + J_I d <= t_I on the violated rows.
    G[:m_e, :n], G[m_e : 2 * m_e, :n] = lin.j_eq, -lin.j_eq
    G[:m_e, n : n + m_e] = G[m_e : 2 * m_e, n : n + m_e] = -np.eye(m_e)
    G[2 * m_e : 2 * m_e + m_v, :n] = lin.j_ineq[violated]
    G[2 * m_e : 2 * m_e + m_v, n + m_e :] = -np.eye(m_v)
    G[2 * m_e + m_v :, :n] = lin.j_ineq[met]
    h = np.concatenate([-lin.c_eq, lin.c_eq, -lin.c_ineq[violated], -lin.c_ineq[met]])
    return _Program(
        P,
        np.concatenate([lin.grad, np.full(m_t, nu)]),
        G,
        h,
        np.concatenate([step_lo, np.zeros(m_t)]),
        np.concatenate([step_hi, np.full(m_t, np.inf)]),
        violated,
        met,
    )


def _solved(program: _Program) -> tuple[np.ndarray, np.ndarray]:
    """The program's solution ``v`` and the multipliers of its rows ``G v <= h``, by
    PIQP's dense interior-point method. Its dense factorizations suit the synthesis'
    programs (224 unknowns, up to 8000 rows, every row dense in the unknowns): 1.4 s
    where Clarabel's sparse ones took 8.5 s to the same solution."""
    solver = piqp.DenseSolver()
    # Tighter than the default 1e-8: the multipliers decide convergence at 1e-8.
    solver.settings.eps_abs, solver.settings.eps_rel = 1e-10, 1e-11
    solver.setup(
        program.P,
        program.c,
        None,
        None,
        program.G,
        np.full(program.h.shape[0], -np.inf),
        program.h,
        program.lower,
        program.upper,
    )
    solver.solve()
    return np.asarray(solver.result.x), np.asarray(solver.result.z_u)


@dataclass(frozen=True)
class _Model:
    """The quadratic model at the current point ``x (n,)``: its linearization, ``B (n,
    n)`` and the bounds ``(n,)``; where ``B = H + sigma A^T A`` (:func:`convexified`),
    ``sigma`` and which rows make ``A``: every equality, the inequalities ``held
    (m_I,)`` and the unknowns ``on_bound (n,)``; ``hessian (n, n)`` the Lagrangian's
    Hessian itself where the model was made from it (for :func:`_curved_step`)."""

    lin: Linearization
    B: np.ndarray
    x: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    sigma: float = 0.0
    held: np.ndarray | None = None
    on_bound: np.ndarray | None = None
    hessian: np.ndarray | None = None

    def hessian_times(self, d: np.ndarray) -> np.ndarray:
        """``H d``: ``B d`` without ``sigma A^T A d``."""
        product: np.ndarray = self.B @ d
        if self.sigma > 0 and self.held is not None and self.on_bound is not None:
            A = _stiffened_rows(self.lin, self.held, self.on_bound)
            product = product - self.sigma * (A.T @ (A @ d))
        return product

    def multipliers(
        self, lam: np.ndarray, mu: np.ndarray, d: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The Lagrangian's multipliers from the program's ``lam``, ``mu`` at ``d``: the
        program's stationarity ``g + B d + J^T y = 0`` is the Lagrangian's ``g + H d +
        J^T (y + sigma A d) = 0``. (Uncorrected, the stationarity measured with them
        jumped to 40-50 wherever the steps met rows violated by 1e-7, whose ``A d``
        times ``sigma`` of 1e5 moved the multipliers.) A held row the step leaves
        (``y + sigma A d < 0``) gets 0."""
        if self.sigma <= 0 or self.held is None:
            return lam, mu
        mu = mu.copy()
        mu[self.held] = np.maximum(
            mu[self.held] + self.sigma * (self.lin.j_ineq[self.held] @ d), 0.0
        )
        return lam + self.sigma * (self.lin.j_eq @ d), mu


def _solve_program(model: _Model, radius: float, nu: float) -> _Step:
    """The elastic program's step within the bounds and the trust region (only the
    inequality rows that can reach zero within it enter: ``c + |J|_1 radius >= 0``)."""
    lin, B, x, lower, upper = model.lin, model.B, model.x, model.lower, model.upper
    n = x.shape[0]
    reach = np.abs(lin.j_ineq).sum(1) * radius
    rows = np.nonzero(lin.c_ineq + reach >= 0)[0]
    step_lo = np.minimum(np.maximum(lower - x, -radius), 0.0)
    step_hi = np.maximum(np.minimum(upper - x, radius), 0.0)
    program = _program(lin, B, rows, step_lo, step_hi, nu)
    v, y = _solved(program)
    violated, met = program.violated, program.met
    d = np.clip(v[:n], step_lo, step_hi)
    m_e, m_v = lin.c_eq.shape[0], violated.shape[0]
    lam = y[:m_e] - y[m_e : 2 * m_e]
    mu = np.zeros_like(lin.c_ineq)
    mu[violated] = y[2 * m_e : 2 * m_e + m_v]
    mu[met] = y[2 * m_e + m_v : 2 * m_e + m_v + met.shape[0]]
    linear_eq = lin.c_eq + lin.j_eq @ d
    linear_in = lin.c_ineq[rows] + lin.j_ineq[rows] @ d
    # The interior point leaves multipliers of about its tolerance over the slack on
    # rows the step clearly leaves inactive (5e-8 at a slack of 1e-2 on a test problem,
    # above the complementarity tolerance, so the solve never ended); an exact
    # program's are zero there.
    mu[rows[linear_in < -INACTIVE_SLACK]] = 0.0
    lam, mu = model.multipliers(lam, mu, d)
    infeasibility = l1_infeasibility(linear_eq, linear_in)
    at_step = float(lin.grad @ d + 0.5 * d @ B @ d) + nu * infeasibility
    predicted = nu * l1_infeasibility(lin.c_eq, lin.c_ineq) - at_step
    free = _off_step_bounds(d, step_lo, step_hi)
    largest = _largest_least_squares_multiplier(model, d, rows, linear_eq, linear_in, free, nu)
    return _Step(d, lam, mu, predicted, largest, infeasibility)


def _curved_step(model: _Model, step: _Step, radius: float, nu: float) -> _Step | None:
    """The program's step ``step.d`` carried on along the face it ends on, by the
    Lagrangian's own Hessian: the second phase of an SLQP method (R. H. Byrd, N. I. M.
    Gould, J. Nocedal and R. A. Waltz, "An algorithm for nonlinear optimization using
    linear programming and equality constrained subproblems", Math. Programming 100,
    2004). None without the Hessian, without a face to move along, or where the
    model does not fall along it.

    The face: every equality and every inequality row active or violated in the
    linearization at ``d`` keep their linearized values (so the l1 infeasibility stays
    that of ``d``), and the unknowns ``d`` takes to their bounds stay there. On it the
    quadratic ``g^T p + p^T H p / 2`` is minimized over the face's null space ``Z``
    within a ball (exactly, by :func:`trust_region_subproblem`) as wide as ``d``'s own
    part along the face, or the region's radius where that is more; then the step goes
    from ``d`` toward that minimizer as far as the bounds and the rows off the face
    allow. The trust region's box is the program's alone, as an SLQP method's
    equality-constrained step has its own region (its ratio decides).

    Why: where ``H`` is indefinite on the active rows' tangent space no ``sigma`` makes
    the program convex, :func:`convexified` flips the negative eigenvalues, and the
    program's step follows ``|H|``. Where the program's model is ``H`` on the face
    (``sigma > 0``), ``d`` already minimizes it there and the carried step is ``d``
    itself. Measured: eight coupled double wells from near a saddle converge in 11-13
    iterations against 15-34, HS 71 in 8 against 14; on the 2 s jump's stage 2 the l1
    merit never keeps it (the constraints' curvature along it), the augmented one does.
    """
    H = model.hessian
    if H is None:
        return None
    lin, d = model.lin, step.d
    room_lo, room_hi = model.lower - model.x, model.upper - model.x
    free = _off_step_bounds(d, room_lo, room_hi)
    if not free.any():
        return None
    linear_in = lin.c_ineq + lin.j_ineq @ d
    on_face = linear_in >= -ACTIVE_TOLERANCE
    face = np.vstack([lin.j_eq, lin.j_ineq[on_face]])[:, free]
    Z = _null_space(face, int(free.sum()))
    if Z.shape[1] == 0:
        return None
    along = Z.T @ d[free]
    base = d.copy()
    base[free] = d[free] - Z @ along
    H_free = H[np.ix_(free, free)]
    gradient = (lin.grad + H @ base)[free]
    width = max(float(np.linalg.norm(along)), radius)
    u = trust_region_subproblem(Z.T @ gradient, Z.T @ H_free @ Z, width)
    direction = np.zeros_like(d)
    direction[free] = Z @ (u - along)
    alpha = _longest_fraction(
        direction, d, room_lo, room_hi, lin.j_ineq[~on_face], linear_in[~on_face]
    )
    if alpha <= 0:
        return None
    carried = d + alpha * direction
    model_at = float(lin.grad @ carried + 0.5 * carried @ H @ carried)
    if model_at >= float(lin.grad @ d + 0.5 * d @ H @ d):
        return None
    predicted = nu * l1_infeasibility(lin.c_eq, lin.c_ineq) - model_at - nu * step.infeasibility
    if not predicted > 0:
        return None
    # The program's multipliers belong to d: those of the face at the carried step
    # are the least-squares ones (the next model's Hessian and the stationarity
    # measure take them; with the program's, HS 76 stopped short of converging at its
    # optimum, stationarity 8e-2).
    y = np.linalg.lstsq(face.T, -(lin.grad + H @ carried)[free], rcond=1e-6)[0]
    m_e = lin.c_eq.shape[0]
    mu = np.zeros_like(lin.c_ineq)
    mu[on_face] = np.maximum(y[m_e:], 0.0)
    return replace(step, d=carried, lam=y[:m_e], mu=mu, predicted=predicted)


def _null_space(rows: np.ndarray, n: int) -> np.ndarray:
    """An orthonormal basis ``(n, n - rank)`` of the null space of ``rows (k, n)``;
    singular values below 1e-10 of the largest count as zero (dependent active rows
    are common at a landing)."""
    if rows.shape[0] == 0:
        return np.eye(n)
    basis: np.ndarray = null_space(rows, rcond=1e-10)
    return basis


def _longest_fraction(
    direction: np.ndarray,
    d: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    j_off: np.ndarray,
    linear_off: np.ndarray,
) -> float:
    """The largest ``alpha`` in [0, 1] that keeps ``d + alpha direction`` (``(n,)``)
    within ``lo``, ``hi`` (``(n,)``) and the rows off the face (``j_off (k, n)``, their
    linearized values ``linear_off (k,)`` at ``d``, all negative) at or below zero."""
    alpha = 1.0
    with np.errstate(divide="ignore", invalid="ignore"):
        up, down = direction > 0, direction < 0
        if up.any():
            alpha = min(alpha, float(((hi - d)[up] / direction[up]).min()))
        if down.any():
            alpha = min(alpha, float(((lo - d)[down] / direction[down]).min()))
        rates = j_off @ direction
        rising = rates > 0
        if rising.any():
            alpha = min(alpha, float((-linear_off[rising] / rates[rising]).min()))
    return max(alpha, 0.0)


def trust_region_subproblem(g: np.ndarray, M: np.ndarray, radius: float) -> np.ndarray:
    """The global minimizer ``u (k,)`` of ``g^T u + u^T M u / 2`` over ``|u|_2 <=
    radius`` for a symmetric ``M (k, k)`` of any inertia (J. J. More and D. C.
    Sorensen, "Computing a trust region step", SIAM J. Sci. Stat. Comput. 4, 1983),
    by ``M``'s eigendecomposition: ``u = -(M + lam I)^-1 g`` for the least ``lam >=
    max(0, -lambda_min)`` that puts it inside, and in the hard case (``g`` without
    a component along the lowest eigenvectors) that step plus the lowest eigenvector
    to the boundary."""
    w, V = np.linalg.eigh(0.5 * (M + M.T))
    a = V.T @ g
    scale = max(float(np.abs(w).max(initial=0.0)), 1e-300)
    if w[0] > 1e-12 * scale:
        newton = -a / w
        if float(np.linalg.norm(newton)) <= radius:
            result: np.ndarray = V @ newton
            return result

    def excess(lam: float) -> float:
        return float(np.linalg.norm(a / (w + lam))) - radius

    low = max(0.0, -float(w[0]))
    start = low + 1e-14 * max(scale, 1.0)
    if excess(start) > 0:
        high = float(np.linalg.norm(a)) / radius + low + 1.0
        lam = brentq(excess, start, high, xtol=1e-14, rtol=1e-12)
        boundary: np.ndarray = V @ (-a / (w + lam))
        # Near a pole the root's rounding leaves |u| a few 1e-10 off the radius.
        boundary *= radius / max(float(np.linalg.norm(boundary)), 1e-300)
        return boundary
    # Inside the ball at the least admissible shift: the components along the lowest
    # eigenvectors are (nearly) absent from g, and where lambda_min < 0 the step goes
    # along the lowest one to the boundary (the hard case).
    lowest = w <= w[0] + 1e-12 * scale
    inside = np.where(lowest, 0.0, -a / np.where(lowest, 1.0, w + low))
    if low > 0:
        inside[0] = math.sqrt(max(radius**2 - float(inside @ inside), 0.0))
    result_inside: np.ndarray = V @ inside
    return result_inside


def _off_step_bounds(d: np.ndarray, step_lo: np.ndarray, step_hi: np.ndarray) -> np.ndarray:
    """Which entries of the step ``d (n,)`` are off its bounds (the unknowns' and the
    trust region's)."""
    slack = 1e-9 * np.maximum(1.0, np.abs(d))
    free: np.ndarray = (d > step_lo + slack) & (d < step_hi - slack)
    return free


def _largest_least_squares_multiplier(
    model: _Model,
    d: np.ndarray,
    rows: np.ndarray,
    linear_eq: np.ndarray,
    linear_in: np.ndarray,
    free: np.ndarray,
    nu: float,
) -> float:
    """The largest magnitude of the minimum-norm multipliers that make the program's
    Lagrangian stationary at ``d (n,)`` over the unknowns ``free (n,)``: of the
    linearized equalities ``linear_eq (m_E,)`` and inequality ``rows`` ``linear_in``
    there, those the step meets within ``ACTIVE_TOLERANCE`` enter as unknowns, those it
    leaves violated with their elastic multiplier ``nu``.

    Why not the program's own multipliers: where active rows are linearly dependent
    (the synthesis' COP, friction and torque rows at a landing) their multipliers are
    not unique, and the interior-point method returns the centre of the set they span,
    which grows with ``nu`` (0.6 ``nu``). The penalty rule fed by them raised ``nu`` to
    1.3e4 against least-squares multipliers below 200, and the merit's ``nu |c|_1``
    on rows violated by 1e-7 at a trial point then rejected steps the model predicted
    well."""
    lin = model.lin
    unmet_eq = np.abs(linear_eq) > ACTIVE_TOLERANCE
    unmet_in = linear_in > ACTIVE_TOLERANCE
    gradient = (
        lin.grad
        + model.hessian_times(d)
        + nu * (lin.j_eq[unmet_eq].T @ np.sign(linear_eq[unmet_eq]))
        + nu * lin.j_ineq[rows[unmet_in]].sum(0)
    )
    active = np.vstack(
        [lin.j_eq[~unmet_eq], lin.j_ineq[rows[np.abs(linear_in) <= ACTIVE_TOLERANCE]]]
    )
    if active.shape[0] == 0 or not free.any():
        return 0.0
    # Directions of nearly dependent rows (singular values below 1e-6 of the largest)
    # are left out: their multipliers are not determined and reached 7e4 on stage 2.
    y = np.linalg.lstsq(active[:, free].T, -gradient[free], rcond=1e-6)[0]
    return float(np.abs(y).max(initial=0.0))


def damped_bfgs(B: np.ndarray, s: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Powell's damped BFGS update of ``B (n, n)`` by the step ``s`` and the gradient
    change ``y``: positive definite whatever ``s^T y`` is (Nocedal & Wright, Procedure
    18.2)."""
    bs = B @ s
    sbs = float(s @ bs)
    if not sbs > 0:
        return B
    sy = float(s @ y)
    theta = 1.0 if sy >= 0.2 * sbs else 0.8 * sbs / (sbs - sy)
    r = theta * y + (1.0 - theta) * bs
    updated: np.ndarray = B - np.outer(bs, bs) / sbs + np.outer(r, r) / float(s @ r)
    symmetric: np.ndarray = 0.5 * (updated + updated.T)
    return symmetric


def convexified(
    H: np.ndarray, active: np.ndarray | None = None, floor: float = EIGENVALUE_FLOOR
) -> tuple[np.ndarray, float]:
    """A positive definite stand-in for the symmetric Lagrangian Hessian ``H (n, n)``,
    and the ``sigma`` it adds (0 where it is not ``H + sigma active^T active``).

    With the active constraints' Jacobian ``active (k, n)``: ``H + sigma active^T
    active`` for the smallest ``sigma`` (in powers of ten from ``|H| / |A^T A|``) that
    makes it positive definite: its smallest eigenvalue above ``floor`` times the
    largest magnitude of ``H``'s. Where the Hessian is positive definite on the active
    constraints' tangent space (a strict local minimum), that adds curvature only
    across it, where the linearized constraints fix the step anyway, and keeps the
    Newton step along it (as the augmented Lagrangian's Hessian does). Otherwise, or
    without constraints, each eigenvalue is replaced by its magnitude, at least
    ``floor`` times the largest (a modified Newton step, Nocedal & Wright Section 3.4).
    Flipping the sign of negative eigenvalues alone stalled the synthesis' stage 2
    at stationarity 5e-3: across the constraints the true Hessian has 20 negative
    eigenvalues there, and flipping them also stiffened the directions along them.
    (Measured against ``B``'s own largest eigenvalue, which grows with ``sigma``, the
    test failed at every ``sigma`` on that stage 2, even where the tangent space's
    Hessian was positive definite, and the steps converged only linearly.)"""
    H = 0.5 * (H + H.T)
    w, V = np.linalg.eigh(H)
    top = float(np.abs(w).max(initial=0.0))
    if active is not None and active.shape[0] and top > 0:
        gram = active.T @ active
        base = top / max(float(np.abs(gram).max()), 1e-300)
        for power in range(9):
            sigma = base * 10.0**power
            B: np.ndarray = H + sigma * gram
            if np.linalg.eigvalsh(B)[0] > floor * top:
                return B, sigma
    magnitudes = np.maximum(np.abs(w), floor * top if top > 0 else 1.0)
    result: np.ndarray = (V * magnitudes) @ V.T
    return result, 0.0


def _held_rows(lin: Linearization, mu: np.ndarray, tolerance: float) -> np.ndarray:
    """Which inequalities ``(m_I,)`` have a positive multiplier ``mu`` (without any,
    which are within ``tolerance`` of active).

    Only the rows the multipliers hold: a row near active but free to move, stiffened
    by ``sigma``, shortens the step along it."""
    largest = float(mu.max(initial=0.0))
    held: np.ndarray = mu > 1e-6 * largest if largest > 0 else np.abs(lin.c_ineq) <= tolerance
    return held


def _stiffened_rows(lin: Linearization, held: np.ndarray, bounded: np.ndarray) -> np.ndarray:
    """``A (k, n)``, the rows :func:`convexified` stiffens: every equality, the ``held``
    inequalities ``(m_I,)`` and the bounds of the unknowns ``bounded (n,)`` on one.

    The bounds count: on the synthesis' stage 2 near its end the Hessian had a negative
    eigenvalue (-0.3) on the tangent space of the constraints alone, along 13 unknowns
    at their bounds, and none (smallest 0.019) with those unknowns fixed."""
    rows: np.ndarray = np.vstack([lin.j_eq, lin.j_ineq[held], np.eye(lin.grad.shape[0])[bounded]])
    return rows


def _on_bound(x: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """Which unknowns of ``x (n,)`` lie on a bound, to rounding."""
    on_lower, on_upper = _on_bounds(x, lower, upper)
    result: np.ndarray = on_lower | on_upper
    return result


def _on_bounds(
    x: np.ndarray, lower: np.ndarray, upper: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Which unknowns of ``x (n,)`` lie on their lower and on their upper bound, to
    rounding (a step clipped to a bound lands within an ulp of it, either side)."""
    room = 1e-10 * (1.0 + np.abs(x))
    with np.errstate(invalid="ignore"):  # infinite bounds compare False
        return x - lower <= room, upper - x <= room


def _lagrangian_gradient(lin: Linearization, lam: np.ndarray, mu: np.ndarray) -> np.ndarray:
    grad: np.ndarray = lin.grad + lin.j_eq.T @ lam + lin.j_ineq.T @ mu
    return grad


class _Clock:
    def __init__(self, options: SQPOptions) -> None:
        self.started = time.perf_counter()
        self.options = options

    def elapsed(self) -> float:
        return time.perf_counter() - self.started

    def stop(self) -> Status | None:
        if self.options.should_stop is not None and self.options.should_stop():
            return Status.CANCELLED
        limit = self.options.time_limit
        if limit is not None and self.elapsed() >= limit:
            return Status.TIME_LIMIT
        return None


def sl1qp(
    linearize: Linearize,
    values: Values,
    x0: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    options: SQPOptions | None = None,
    hessian: np.ndarray | None = None,
    lagrangian_hessian: LagrangianHessian | None = None,
    multipliers: tuple[np.ndarray, np.ndarray] | None = None,
    hessian_update: Literal["exact", "bfgs"] = "exact",
    callback: Callable[[SQPIterate], None] | None = None,
) -> SQPResult:
    """Minimize from ``x0 (n,)`` within ``lower``, ``upper`` (``(n,)``, may be infinite).

    The quadratic model: ``hessian (n, n)`` the first ``B`` (positive definite; default
    the identity); ``lagrangian_hessian(x, lam, mu)``, the Lagrangian's Hessian ``(n,
    n)``, replaces it (:func:`convexified`) at ``x0`` when ``multipliers`` (estimates
    ``(m_E,)``, ``(m_I,)`` there) are given, and after every step with
    ``hessian_update`` "exact"; with "bfgs", or without ``lagrangian_hessian``, the
    steps update ``B`` by damped BFGS.
    ``ValueError`` for a start outside the bounds or a non-finite first point."""
    options = options or SQPOptions()
    x = np.asarray(x0, dtype=np.float64).copy()
    n = x.shape[0]
    if lower.shape != (n,) or upper.shape != (n,):
        raise ValueError(f"lower and upper must have shape ({n},)")
    if np.any(x < lower) or np.any(x > upper):
        raise ValueError("x0 must lie within the bounds")
    clock = _Clock(options)
    lin = linearize(x)
    if not (math.isfinite(lin.fun) and np.isfinite(lin.grad).all()):
        raise ValueError("the objective or its gradient is not finite at x0")
    B = np.eye(n) if hessian is None else np.array(hessian, dtype=np.float64)
    exact = lagrangian_hessian is not None and hessian_update == "exact"
    # The multipliers the model's next exact Hessian takes, formed only when a step
    # follows (a Hessian costs about as much as a linearization).
    pending = multipliers if lagrangian_hessian is not None else None
    radius, nu = options.initial_radius, options.initial_penalty
    lam, mu = multipliers or (np.zeros_like(lin.c_eq), np.zeros_like(lin.c_ineq))
    status: Status | None = None
    iterations = 1
    lam, mu, measures = _certified(x, lin, lam, mu, lower, upper, nu, options)
    while True:
        if _converged(measures, options):
            status = Status.CONVERGED
            break
        status = clock.stop()
        if status is not None:
            break
        if iterations >= options.max_iterations:
            status = Status.MAX_ITERATIONS
            break
        if lagrangian_hessian is not None and pending is not None:
            held = _held_rows(lin, pending[1], options.tolerance_feasibility)
            bounded = _on_bound(x, lower, upper)
            H = lagrangian_hessian(x, *pending)
            B, sigma = convexified(H, _stiffened_rows(lin, held, bounded))
            model = _Model(lin, B, x, lower, upper, sigma, held, bounded, 0.5 * (H + H.T))
        else:
            model = _Model(lin, B, x, lower, upper)
        outcome = _trust_region_step(model, values, radius, nu, options)
        if outcome is None:
            # The region collapsed: no step the model trusts lowers the merit function.
            status = (
                Status.INFEASIBLE
                if measures[0] > options.tolerance_feasibility
                else Status.MAX_ITERATIONS
            )
            break
        step, radius, nu, infeasible, programs, ratio, curved = outcome
        if infeasible:
            status = Status.INFEASIBLE
            break
        new = linearize(x + step.d)
        iterations += 1
        if not (math.isfinite(new.fun) and np.isfinite(new.grad).all()):
            status = Status.NUMERICAL_ERROR
            break
        if exact:
            pending = (step.lam, step.mu)
        else:
            pending = None
            y = _lagrangian_gradient(new, step.lam, step.mu) - _lagrangian_gradient(
                lin, step.lam, step.mu
            )
            B = damped_bfgs(B, step.d, y)
        x, lin = x + step.d, new
        lam, mu, measures = _certified(x, lin, step.lam, step.mu, lower, upper, nu, options)
        if callback is not None:
            callback(
                SQPIterate(
                    iterations,
                    lin.fun,
                    measures[0],
                    measures[1],
                    float(np.abs(step.d).max(initial=0.0)),
                    radius,
                    nu,
                    model.sigma,
                    programs,
                    ratio,
                    curved,
                )
            )
    return SQPResult(
        x=x,
        fun=lin.fun,
        status=status,
        iterations=iterations,
        max_violation=measures[0],
        stationarity=measures[1],
        complementarity=measures[2],
        multipliers_eq=lam,
        multipliers_ineq=mu,
        penalty=nu,
        wall_time=clock.elapsed(),
    )


def _measures(
    x: np.ndarray,
    lin: Linearization,
    lam: np.ndarray,
    mu: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
) -> tuple[float, float, float]:
    """Violation, stationarity (``|P(x - grad L) - x|_inf`` over the bound box, ``L = f +
    lam c_E + mu c_I``) and complementarity at ``x`` with ``(lam, mu)``."""
    projected = np.clip(x - _lagrangian_gradient(lin, lam, mu), lower, upper) - x
    return (
        max_violation(lin.c_eq, lin.c_ineq),
        float(np.abs(projected).max(initial=0.0)),
        complementarity(lin.c_ineq, mu),
    )


def _certified(
    x: np.ndarray,
    lin: Linearization,
    lam: np.ndarray,
    mu: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    nu: float,
    options: SQPOptions,
) -> tuple[np.ndarray, np.ndarray, tuple[float, float, float]]:
    """The multipliers the point ``x (n,)`` is measured with, and its measures: the
    step's ``lam (m_E,)``, ``mu (m_I,)``, or at a feasible point that they do not show
    stationary, the point's own :func:`kkt_multipliers` where those come closer to
    convergence. The next model's Hessian keeps the step's (the path does not change;
    only the test sees the point better).

    Why: the multipliers a step carries belong to the model's point, not the new one.
    On the 2 s jump's stage 2 the carried steps' least-squares multipliers measured a
    stationarity of 1.97 for six iterations at the optimum (objective 294.47, violation
    1e-7) until a program's step measured 4e-8; the end-to-end solve ran to its
    iteration limit there."""
    measures = _measures(x, lin, lam, mu, lower, upper)
    if _converged(measures, options) or measures[0] > options.tolerance_feasibility:
        return lam, mu, measures
    own_lam, own_mu = kkt_multipliers(lin, x, lower, upper, nu, options.tolerance_feasibility)
    own = _measures(x, lin, own_lam, own_mu, lower, upper)
    if max(own[1], own[2]) < max(measures[1], measures[2]):
        return own_lam, own_mu, own
    return lam, mu, measures


def kkt_multipliers(
    lin: Linearization,
    x: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    nu: float,
    slack: float = INACTIVE_SLACK,
) -> tuple[np.ndarray, np.ndarray]:
    """The point's own first-order multipliers ``(m_E,)``, ``(m_I,)``: those that make
    the Lagrangian's gradient least in the 2-norm, with the inequality rows within
    ``slack`` of zero and the unknowns of ``x (n,)`` on their bounds taking multipliers
    of the right sign, and every row's at most the penalty ``nu`` in magnitude (a
    bounded least-squares problem, by SciPy's BVLS); the other rows take zero. At a KKT
    point of the l1 merit with penalty ``nu`` the least gradient is zero whatever the
    active rows' dependence, so the measure is then the point's and not a step's.

    Why the bound: the merit's stationary points have their multipliers within it,
    and without it HS 13's cusp, where no multiplier exists, ended `converged` 1.6e-3
    short of its optimum, its row's gradient of 8e-6 times a multiplier of 2.6e5
    cancelling the objective's."""
    near = np.nonzero(lin.c_ineq >= -slack)[0]
    at_lower, at_upper = (np.nonzero(on)[0] for on in _on_bounds(x, lower, upper))
    n, m_e = x.shape[0], lin.c_eq.shape[0]
    columns = np.hstack(
        [
            lin.j_eq.T,
            lin.j_ineq[near].T,
            -np.eye(n)[:, at_lower],
            np.eye(n)[:, at_upper],
        ]
    )
    if columns.shape[1] == 0:
        return np.zeros_like(lin.c_eq), np.zeros_like(lin.c_ineq)
    k, rows = columns.shape[1], m_e + near.shape[0]
    floor = np.concatenate([np.full(m_e, -nu), np.zeros(k - m_e)])
    ceiling = np.concatenate([np.full(rows, nu), np.full(k - rows, np.inf)])
    solution = lsq_linear(columns, -lin.grad, bounds=(floor, ceiling), method="bvls")
    mu = np.zeros_like(lin.c_ineq)
    mu[near] = solution.x[m_e : m_e + near.shape[0]]
    return solution.x[:m_e], mu


def _converged(measures: tuple[float, float, float], options: SQPOptions) -> bool:
    violation, station, complement = measures
    return (
        violation <= options.tolerance_feasibility
        and station <= options.tolerance_stationarity
        and complement <= options.tolerance_feasibility
    )


def _penalty_too_small(
    model: _Model, radius: float, nu: float, step: _Step, options: SQPOptions
) -> tuple[bool, bool]:
    """Whether ``nu`` must grow, and whether the point is a stationary point of the
    infeasibility (no step, whatever the penalty, makes the linearization more
    feasible: the problem is locally infeasible)."""
    # Steering alone went slower on the synthesis' stage 2 than with this multiplier
    # rule beside it (objective 296.8 against 294.5 after 17 iterations).
    if float(np.abs(step.d).max(initial=0.0)) < 0.9 * radius and step.largest > 0.5 * nu:
        return True, False
    if step.infeasibility <= options.tolerance_feasibility:
        return False, False
    lin = model.lin
    base = l1_infeasibility(lin.c_eq, lin.c_ineq)
    best = _solve_program(model, radius, STEERING_FACTOR * nu).infeasibility
    if base - best <= 1e-8 * max(1.0, base):
        # No step in the region makes the linearization more feasible: a stationary
        # point of the infeasibility.
        return False, max_violation(lin.c_eq, lin.c_ineq) > options.tolerance_feasibility
    if nu >= options.max_penalty:
        return False, False
    return base - step.infeasibility < 0.5 * (base - best), False


def _trust_region_step(
    model: _Model, values: Values, radius: float, nu: float, options: SQPOptions
) -> tuple[_Step, float, float, bool, int, float, bool] | None:
    """An accepted step with the next radius and penalty, whether the point is locally
    infeasible, how many programs it took, its decrease ratio and whether it is a
    curved step; None when the region shrank to nothing or no step lowers the merit
    function."""
    lin, x = model.lin, model.x
    programs = 0
    while radius > 1e-12 * max(1.0, float(np.abs(x).max(initial=0.0))):
        step = _solve_program(model, radius, nu)
        programs += 1
        grow, infeasible = _penalty_too_small(model, radius, nu, step, options)
        if infeasible:
            return step, radius, nu, True, programs, math.nan, False
        if grow and nu < options.max_penalty:
            nu = min(max(2.0 * step.largest, 2.0 * nu), options.max_penalty)
            continue
        phi = lin.fun + nu * l1_infeasibility(lin.c_eq, lin.c_ineq)
        length = float(np.abs(step.d).max(initial=0.0))
        if step.predicted <= 1e-14 * max(1.0, abs(phi)):
            # The model sees nothing left to gain: keep the step only if it does not
            # raise the merit function beyond rounding (a program solved inexactly, at
            # a penalty of 1e10, once took HS 13 from f = 1 + 3e-7 to 1.96).
            if _merit(values(x + step.d), nu) <= phi + 1e-12 * max(1.0, abs(phi)):
                return step, radius, nu, False, programs, math.nan, False
            return None
        curved = _curved_step(model, step, radius, nu) if options.curved_steps else None
        if curved is not None:
            curved_ratio, _, _, trial = _ratio(values, x, curved.d, curved.predicted, phi, nu)
            curved_ratio = _judged(model, curved, curved_ratio, trial, nu, options)
            if curved_ratio >= ACCEPT:
                radius = _next_radius(radius, curved_ratio, curved.d, options)
                return curved, radius, nu, False, programs, curved_ratio, True
        ratio, c_eq_d, c_in_d, trial = _ratio(values, x, step.d, step.predicted, phi, nu)
        ratio = _judged(model, step, ratio, trial, nu, options)
        if ratio < ACCEPT and np.isfinite(c_eq_d).all() and np.isfinite(c_in_d).all():
            # Two second-order corrections, each judged against the first program's
            # model (they only move the step onto the constraints' curvature): the
            # least-squares projection back onto the rows the step holds, then the
            # program again with the constraints' values at the trial point.
            projected = _projected_step(model, step.d, c_eq_d, c_in_d)
            projected_ratio = _ratio(values, x, projected, step.predicted, phi, nu)[0]
            if projected_ratio >= ACCEPT:
                step, ratio = replace(step, d=projected), projected_ratio
            else:
                shifted = replace(model, lin=lin.shifted(c_eq_d, c_in_d, step.d))
                corrected = _solve_program(shifted, radius, nu)
                corrected_ratio = _ratio(values, x, corrected.d, step.predicted, phi, nu)[0]
                if corrected_ratio >= ACCEPT:
                    step, ratio = replace(corrected, predicted=step.predicted), corrected_ratio
        if ratio >= ACCEPT:
            radius = _next_radius(radius, ratio, step.d, options)
            return step, radius, nu, False, programs, ratio, False
        radius = 0.25 * length
    return None


def _next_radius(radius: float, ratio: float, d: np.ndarray, options: SQPOptions) -> float:
    """The region after an accepted step ``d (n,)``: doubled after a step at its edge
    whose ``ratio`` exceeds GROW."""
    if ratio > GROW and float(np.abs(d).max(initial=0.0)) >= 0.9 * radius:
        return min(2.0 * radius, options.max_radius)
    return radius


def _projected_step(
    model: _Model, d: np.ndarray, c_eq_d: np.ndarray, c_in_d: np.ndarray
) -> np.ndarray:
    """``d (n,)`` plus the minimum-norm correction that brings the rows the step holds
    (the equalities, the inequalities active in the linearization at ``d``) and those it
    violates back to zero to first order, ``c(x + d) + J s = 0`` (Nocedal & Wright,
    Section 15.5), over the unknowns off their bounds, within the bounds.

    Why besides the program's correction: near the end of the synthesis' stage 2 the
    trial steps violated 17-35 rows by up to 1e-6 through their curvature, and the
    program solved again moved the step elsewhere along its many dependent rows,
    violating others (7 rows, up to 4e-6); the steps were rejected down to a region of
    1.2e-4."""
    lin = model.lin
    held = (lin.c_ineq + lin.j_ineq @ d >= -ACTIVE_TOLERANCE) | (c_in_d > 0)
    rows = np.vstack([lin.j_eq, lin.j_ineq[held]])
    target = -np.concatenate([c_eq_d, np.maximum(c_in_d[held], 0.0)])
    point = model.x + d
    free = ~_on_bound(point, model.lower, model.upper)
    if rows.shape[0] == 0 or not free.any():
        return d
    correction = np.zeros_like(d)
    correction[free] = np.linalg.lstsq(rows[:, free], target, rcond=1e-6)[0]
    moved: np.ndarray = np.clip(point + correction, model.lower, model.upper) - model.x
    return moved


# The trial point's objective and constraints.
Trial = tuple[float, np.ndarray, np.ndarray]


def _ratio(
    values: Values, x: np.ndarray, d: np.ndarray, predicted: float, phi: float, nu: float
) -> tuple[float, np.ndarray, np.ndarray, Trial]:
    """The merit function's actual decrease over the model's ``predicted`` (-inf where
    the trial point is not finite), the constraints there, and the trial's values."""
    trial = values(x + d)
    _, c_eq, c_ineq = trial
    merit = _merit(trial, nu)
    if not math.isfinite(merit):
        return -math.inf, c_eq, c_ineq, trial
    return (phi - merit) / predicted, c_eq, c_ineq, trial


def _merit(trial: Trial, nu: float) -> float:
    """The l1 merit function ``f + nu |c|_1`` of a point's values."""
    f, c_eq, c_ineq = trial
    return f + nu * l1_infeasibility(c_eq, c_ineq)


def _augmented(
    f: float, c_eq: np.ndarray, c_ineq: np.ndarray, lam: np.ndarray, mu: np.ndarray, rho: float
) -> float:
    """The augmented Lagrangian ``f + lam c_E + rho |c_E|^2 / 2 + sum psi(c_I, mu)``
    (Rockafellar's form for the inequalities, Nocedal & Wright (17.65))."""
    bent = c_ineq >= -mu / rho
    psi = np.where(bent, mu * c_ineq + 0.5 * rho * c_ineq**2, -(mu**2) / (2 * rho))
    return float(f + lam @ c_eq + 0.5 * rho * c_eq @ c_eq + psi.sum())


def _augmented_ratio(model: _Model, step: _Step, trial: Trial, nu: float) -> float:
    """The step's ratio of actual to predicted decrease of the augmented Lagrangian with
    the step's multipliers and ``rho = nu``, the model's quadratic (the Lagrangian's
    Hessian where the model has it) over the linearized constraints; -inf where the
    model predicts no decrease or the trial is not finite.

    Why: the l1 merit counts the constraints' curvature along a step in full; in the
    augmented Lagrangian the multipliers' share of it cancels (the Maratos effect,
    which a Lagrangian-based merit does not have). On the 2 s jump's stage 2 the
    program's steps of 0.1-0.2 had l1 ratios of -0.43 and -6.95 and augmented ratios of
    0.97-1.01 at rho of 10-1000."""
    lin, d = model.lin, step.d
    f, c_eq, c_ineq = trial
    H = model.hessian if model.hessian is not None else model.B
    at_x = _augmented(lin.fun, lin.c_eq, lin.c_ineq, step.lam, step.mu, nu)
    at_trial = _augmented(f, c_eq, c_ineq, step.lam, step.mu, nu)
    quadratic = lin.fun + float(lin.grad @ d + 0.5 * d @ H @ d)
    linear_eq, linear_in = lin.c_eq + lin.j_eq @ d, lin.c_ineq + lin.j_ineq @ d
    predicted = at_x - _augmented(quadratic, linear_eq, linear_in, step.lam, step.mu, nu)
    if not (predicted > 0 and math.isfinite(at_trial)):
        return -math.inf
    return (at_x - at_trial) / predicted


def _judged(
    model: _Model, step: _Step, l1_ratio: float, trial: Trial, nu: float, options: SQPOptions
) -> float:
    """The ratio a step is kept by: the l1 merit's, or with ``options.merit``
    "augmented" the augmented Lagrangian's where that is better."""
    if options.merit != "augmented" or l1_ratio >= GROW:
        return l1_ratio
    return max(l1_ratio, _augmented_ratio(model, step, trial, nu))


def linearization_of(
    fun: Callable[[Tensor], Tensor],
    eq: Callable[[Tensor], Tensor] | None = None,
    ineq: Callable[[Tensor], Tensor] | None = None,
) -> tuple[Linearize, Values]:
    """:func:`sl1qp`'s callbacks for batched torch functions of ``x (B, n)`` (the
    optimizer's ``fun``, ``eq``, ``ineq``), on one point at a time: gradients and
    Jacobians by torch autograd."""

    def evaluate(x: np.ndarray) -> tuple[Tensor, Tensor, Tensor]:
        point = torch.as_tensor(x, dtype=torch.float64)[None]
        none = point.new_zeros(1, 0)
        return (
            fun(point)[0],
            (eq(point) if eq is not None else none)[0],
            (ineq(point) if ineq is not None else none)[0],
        )

    def values(x: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        with torch.no_grad():
            f, c_eq, c_ineq = evaluate(x)
        return float(f), c_eq.numpy(), c_ineq.numpy()

    def linearize(x: np.ndarray) -> Linearization:
        f, c_eq, c_ineq = evaluate(x)
        point = torch.as_tensor(x, dtype=torch.float64)
        return Linearization(
            fun=float(f),
            grad=_jacobian(fun, point).reshape(-1),
            c_eq=c_eq.detach().numpy(),
            c_ineq=c_ineq.detach().numpy(),
            j_eq=_jacobian(eq, point) if eq is not None else np.zeros((0, x.shape[0])),
            j_ineq=_jacobian(ineq, point) if ineq is not None else np.zeros((0, x.shape[0])),
        )

    return linearize, values


def _jacobian(function: Callable[[Tensor], Tensor], point: Tensor) -> np.ndarray:
    """``(m, n)`` Jacobian of a batched function at one point ``(n,)``, by reverse mode
    (one pass per row)."""
    x = point.detach().clone().requires_grad_(True)
    rows = function(x[None])[0].reshape(-1)
    if rows.numel() == 0:
        return np.zeros((0, point.shape[0]))
    grads = [
        torch.autograd.grad(row, x, retain_graph=True, allow_unused=True)[0]
        for row in rows.unbind()
    ]
    return np.stack([np.zeros(point.shape[0]) if g is None else g.detach().numpy() for g in grads])
