"""Batched projected L-BFGS pieces: curvature memory, two-loop recursion, strong-Wolfe search.

Every function works on ``B`` independent problems at once with no Python loop over the
batch. Each problem keeps its own curvature pairs, step and line-search state: sharing one
history across independent problems mixes their curvature and makes most of a batch fail.

Bounds ``lower <= z <= upper`` are kept by projection, in the style of the projected
quasi-Newton method of Kim, Sra and Dhillon (2010, "Tackling box-constrained optimization
via a new projected quasi-Newton approach", SIAM J. Sci. Comput. 32(6)): variables held at
a bound by the gradient (the binding set) are frozen, the L-BFGS direction is taken on the
others, and the line search runs along the projection arc ``P(z + a d)``. Every trial point
lies inside the bounds.

Shapes: ``z, g, d: (B, n)``; memory ``s, y: (m, B, n)``; per-problem scalars ``(B,)``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import torch
from torch import Tensor


@dataclass(frozen=True)
class CurvatureMemory:
    """The last ``m`` curvature pairs of every problem, oldest first, newest in slot ``m - 1``.

    s: ``(m, B, n)`` steps; y: ``(m, B, n)`` gradient changes; rho: ``(m, B)``, ``1 / y.s``
    for stored pairs and 0 for empty slots (which makes them drop out of the recursion).
    The memory index comes first so that one slot of all problems is contiguous.
    """

    s: Tensor
    y: Tensor
    rho: Tensor

    @property
    def has_pairs(self) -> Tensor:
        """``(B,)`` bool: whether a problem has at least one stored pair."""
        return self.rho[-1] > 0


def empty_memory(batch: int, n: int, m: int, dtype: torch.dtype) -> CurvatureMemory:
    """Memory of ``m`` empty slots for ``batch`` problems of ``n`` variables."""
    return CurvatureMemory(
        s=torch.zeros(m, batch, n, dtype=dtype),
        y=torch.zeros(m, batch, n, dtype=dtype),
        rho=torch.zeros(m, batch, dtype=dtype),
    )


def select_rows(mask: Tensor, a: Tensor, b: Tensor) -> Tensor:
    """Rows of ``a`` where ``mask: (B,)`` holds, rows of ``b`` elsewhere (``(B, ...)``)."""
    return torch.where(mask.view(-1, *([1] * (a.dim() - 1))), a, b)


def forget(memory: CurvatureMemory, mask: Tensor) -> CurvatureMemory:
    """Empty the memory of the problems where ``mask: (B,)`` is true."""
    if not bool(mask.any()):
        return memory
    keep = ~mask
    return CurvatureMemory(
        s=memory.s * keep[:, None],
        y=memory.y * keep[:, None],
        rho=memory.rho * keep,
    )


def remember(memory: CurvatureMemory, s: Tensor, y: Tensor, mask: Tensor) -> CurvatureMemory:
    """Store the pair ``(s, y)`` (each ``(B, n)``) as newest where ``mask`` holds and the
    curvature ``s.y`` is safely positive; elsewhere the memory is unchanged.

    A pair with ``s.y <= 1e-10 |s| |y|`` would make the inverse-Hessian estimate
    indefinite or huge, so it is skipped (Nocedal & Wright 2006, Sec. 7.2 and 6.1).
    """
    sy = (s * y).sum(-1)
    safe = sy > 1e-10 * torch.linalg.vector_norm(s, dim=-1) * torch.linalg.vector_norm(y, dim=-1)
    take = mask & safe & torch.isfinite(sy)
    rho_new = torch.where(take, 1.0 / torch.where(take, sy, 1.0), 0.0)
    rolled_s = torch.cat([memory.s[1:], s[None]])
    rolled_y = torch.cat([memory.y[1:], y[None]])
    rolled_rho = torch.cat([memory.rho[1:], rho_new[None]])
    if bool(take.all()):
        return CurvatureMemory(rolled_s, rolled_y, rolled_rho)
    if not bool(take.any()):
        return memory
    # The rolled tensors are new: putting the rows that keep their memory back in place
    # copies those rows alone (a select over the whole memory read it twice).
    keep = (~take).nonzero().flatten()
    rolled_s[:, keep] = memory.s[:, keep]
    rolled_y[:, keep] = memory.y[:, keep]
    rolled_rho[:, keep] = memory.rho[:, keep]
    return CurvatureMemory(rolled_s, rolled_y, rolled_rho)


def initial_scaling(memory: CurvatureMemory) -> Tensor:
    """``gamma = s.y / y.y`` of each problem's newest pair (Nocedal & Wright eq. 7.20), 1
    without pairs: ``(B,)``."""
    y_new, s_new = memory.y[-1], memory.s[-1]
    yy = (y_new * y_new).sum(-1)
    return torch.where(memory.has_pairs, (s_new * y_new).sum(-1) / yy.clamp_min(1e-300), 1.0)


def inverse_hessian(
    memory: CurvatureMemory, free: Tensor | None = None
) -> Callable[[Tensor], Tensor]:
    """``q -> H q`` for every problem by the L-BFGS two-loop recursion (Nocedal & Wright,
    Alg. 7.4), with ``H_0 = gamma I`` and ``gamma = s.y / y.y`` of the newest pair (eq. 7.20).

    q: ``(B, n)`` -> ``(B, n)``. Problems without pairs get ``H = I``. With ``free: (B, n)``
    bool, the pairs are restricted to the free variables (the reduced quasi-Newton matrix
    of the face the iterate is on; pairs without positive curvature there drop out), once
    for all the products of the returned operator.
    """
    s, y, rho, gamma = _restricted(memory, free)

    def product(q: Tensor) -> Tensor:
        m = rho.shape[0]
        alphas: list[Tensor] = [q.new_zeros(q.shape[0])] * m
        for i in reversed(range(m)):
            alphas[i] = rho[i] * torch.linalg.vecdot(s[i], q)
            q = torch.addcmul(q, alphas[i][:, None], y[i], value=-1.0)
        r = gamma[:, None] * q
        for i in range(m):
            beta = rho[i] * torch.linalg.vecdot(y[i], r)
            r = torch.addcmul(r, (alphas[i] - beta)[:, None], s[i])
        return r

    return product


def compact_inverse_hessian(
    memory: CurvatureMemory, free: Tensor | None = None
) -> Callable[[Tensor], Tensor]:
    """The operator of :func:`inverse_hessian` in its compact form (Byrd, Nocedal &
    Schnabel 1994, "Representations of quasi-Newton matrices and their use in limited
    memory methods", Math. Prog. 63, eq. 2.6):
    ``H = gamma I + W M W^T`` with ``W = [S, gamma Y]`` ``(B, n, 2m)`` and
    ``M = [[R^-T (D + gamma Y^T Y) R^-1, -R^-T], [-R^-1, 0]]`` ``(B, 2m, 2m)``, ``R`` the
    upper triangle of ``S^T Y`` and ``D`` its diagonal. Forming ``M`` costs a few small
    matrix products once; each product is then two reductions instead of the recursion's
    ``4m`` vector operations, which pays where one matrix serves many products (a
    conjugate-gradient solve). Empty or dropped slots have ``s = y = 0`` and
    a unit diagonal in ``R``, which leaves them out exactly.

    q: ``(B, n)`` -> ``(B, n)``; the same matrix as :func:`inverse_hessian` up to rounding.
    """
    s, y, rho, gamma = _restricted(memory, free)
    stored = (rho > 0).T  # (B, m)
    S = (s.transpose(0, 1) * stored[..., None]).contiguous()  # (B, m, n)
    Y = (y.transpose(0, 1) * stored[..., None]).contiguous()
    sy = _gram(S, Y)  # (B, m, m): s_i . y_j
    R = torch.triu(sy) + torch.diag_embed((~stored).to(sy.dtype))
    R_inv = _upper_inverse(R)
    g = gamma[:, None, None]
    middle = torch.diag_embed(torch.diagonal(sy, dim1=-2, dim2=-1)) + g * _gram(Y, Y)
    top_left = _matmul(_matmul(R_inv.transpose(1, 2), middle), R_inv)
    M = torch.cat(
        [
            torch.cat([top_left, -R_inv.transpose(1, 2)], dim=2),
            torch.cat([-R_inv, torch.zeros_like(R_inv)], dim=2),
        ],
        dim=1,
    )
    W = torch.cat([S, g * Y], dim=1)  # (B, 2m, n): W^T
    WM = _matmul(W.transpose(1, 2), M).contiguous()  # (B, n, 2m)

    def product(q: Tensor) -> Tensor:
        inner = torch.linalg.vecdot(W, q[:, None, :])  # (B, 2m)
        return torch.addcmul(torch.linalg.vecdot(WM, inner[:, None, :]), gamma[:, None], q)

    return product


# The compact form's products are reductions over the last, contiguous dimension only
# (no batched matrix multiplication, whose kernels may round differently for different
# batch sizes), so a problem computes the same alone or in any batch, bit for bit.
def _gram(a: Tensor, b: Tensor) -> Tensor:
    """``a_i . b_j`` of the rows of ``a (B, m, n)`` and ``b (B, k, n)``: ``(B, m, k)``."""
    out: Tensor = torch.linalg.vecdot(a[:, :, None, :], b[:, None, :, :])
    return out


def _matmul(a: Tensor, b: Tensor) -> Tensor:
    """``a @ b`` for ``a (B, m, k)``, ``b (B, k, l)``: ``(B, m, l)``."""
    return _gram(a, b.transpose(1, 2).contiguous())


def _upper_inverse(r: Tensor) -> Tensor:
    """The inverse of the upper-triangular ``r (B, m, m)`` by back substitution, row by
    row of the result."""
    m = r.shape[-1]
    eye = torch.eye(m, dtype=r.dtype).expand(r.shape[0], m, m)
    rows: list[Tensor] = [eye[:, 0]] * m
    for i in reversed(range(m)):
        row = eye[:, i]
        for j in range(i + 1, m):
            row = row - r[:, i, j, None] * rows[j]
        rows[i] = row / r[:, i, i, None]
    return torch.stack(rows, dim=1)


def _restricted(
    memory: CurvatureMemory, free: Tensor | None
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The pairs ``s, y (m, B, n)``, ``rho (m, B)`` and ``gamma (B,)`` of the quasi-Newton
    matrix on the ``free: (B, n)`` variables (all of them when None)."""
    s, y, rho = memory.s, memory.y, memory.rho
    gamma = initial_scaling(memory)
    if free is not None and not bool(free.all()):
        # Rows with every variable free keep their stored pairs bit for bit, so a problem
        # computes the same whatever the other problems of the batch do.
        on_face = ~free.all(-1)
        s, y = s * free, y * free
        sy = torch.linalg.vecdot(s, y)
        size = torch.linalg.vector_norm(s, dim=-1) * torch.linalg.vector_norm(y, dim=-1)
        curved = (rho > 0) & (sy > 1e-10 * size)
        reduced = torch.where(curved, 1.0 / torch.where(curved, sy, 1.0), 0.0)
        rho = torch.where(on_face, reduced, rho)
        gamma = torch.where(on_face, _newest_scaling(y, rho), gamma)
    return s, y, rho, gamma


def inverse_hessian_product(
    memory: CurvatureMemory, q: Tensor, free: Tensor | None = None
) -> Tensor:
    """``H q`` of :func:`inverse_hessian` for one ``q: (B, n)``."""
    return inverse_hessian(memory, free)(q)


def _newest_scaling(y: Tensor, rho: Tensor) -> Tensor:
    """``gamma = s.y / y.y`` of each problem's newest pair with ``rho > 0``, 1 without one:
    ``(B,)``. Pairs restricted to a face can lose their curvature, so the newest slot may
    not hold one."""
    gamma = torch.ones_like(rho[0])
    for i in range(rho.shape[0]):
        yy = torch.linalg.vecdot(y[i], y[i]).clamp_min(1e-300)
        gamma = torch.where(rho[i] > 0, 1.0 / (rho[i] * yy), gamma)
    return gamma


def project(z: Tensor, lower: Tensor, upper: Tensor) -> Tensor:
    """The point of the box ``[lower, upper]`` nearest to ``z`` (all ``(B, n)``)."""
    return torch.minimum(torch.maximum(z, lower), upper)


def binding(z: Tensor, g: Tensor, lower: Tensor, upper: Tensor) -> Tensor:
    """``(B, n)`` bool: variables at a bound whose gradient pushes them out of the box."""
    return ((z <= lower) & (g > 0)) | ((z >= upper) & (g < 0))


def projected_gradient_norm(z: Tensor, g: Tensor, lower: Tensor, upper: Tensor) -> Tensor:
    """Stationarity of a box-constrained problem, ``|P(z - g) - z|_inf``: ``(B,)``.

    It is zero exactly at first-order (KKT) points of ``min phi(z), lower <= z <= upper``.
    """
    return (project(z - g, lower, upper) - z).abs().amax(dim=-1)


def projected_direction(
    memory: CurvatureMemory, z: Tensor, g: Tensor, lower: Tensor, upper: Tensor
) -> tuple[Tensor, Tensor]:
    """A descent direction along the projection arc for every problem.

    Returns ``d: (B, n)`` and ``restarted: (B,)`` bool. ``d = -H g`` on the free variables
    (binding ones frozen), kept in the box by :func:`descent_in_box`.
    """
    free = ~binding(z, g, lower, upper)
    d = -inverse_hessian_product(memory, g * free, free) * free
    return descent_in_box(memory, d, z, g, free, lower, upper)


def descent_in_box(
    memory: CurvatureMemory,
    d: Tensor,
    z: Tensor,
    g: Tensor,
    free: Tensor,
    lower: Tensor,
    upper: Tensor,
) -> tuple[Tensor, Tensor]:
    """``d: (B, n)`` with components that would leave the box at once set to zero, and
    ``restarted: (B,)``: where that is not a descent direction (a masked quasi-Newton or
    truncated-Newton direction can lose it), the scaled steepest descent ``-H_0 g`` on
    the ``free`` variables instead; the problem's memory should then be forgotten."""
    leaving = ((z <= lower) & (d < 0)) | ((z >= upper) & (d > 0))
    d = torch.where(leaving, 0.0, d)
    g_free = g * free
    slope = (g * d).sum(-1)
    size = torch.linalg.vector_norm(g_free, dim=-1) * torch.linalg.vector_norm(d, dim=-1)
    restarted = ~(slope < -1e-12 * size)
    d = torch.where(restarted[:, None], -initial_scaling(memory)[:, None] * g_free, d)
    return d, restarted


@dataclass(frozen=True)
class Evaluation:
    """What one batched evaluation returns.

    value: ``(B,)`` the function minimized; grad: ``(B, n)`` its gradient; extras: any
    per-problem tensors (leading dimension ``B``) the caller wants carried along with the
    accepted point, such as the objective and constraint values.
    """

    value: Tensor
    grad: Tensor
    extras: tuple[Tensor, ...] = ()

    def where(self, mask: Tensor, other: Evaluation) -> Evaluation:
        """Rows of ``self`` where ``mask: (B,)`` is true, rows of ``other`` elsewhere."""
        if bool(mask.all()):
            return self
        if not bool(mask.any()):
            return other
        return Evaluation(
            value=select_rows(mask, self.value, other.value),
            grad=select_rows(mask, self.grad, other.grad),
            extras=tuple(
                select_rows(mask, a, b) for a, b in zip(self.extras, other.extras, strict=True)
            ),
        )


def cubic_minimizer(
    a: Tensor, fa: Tensor, ga: Tensor, b: Tensor, fb: Tensor, gb: Tensor
) -> tuple[Tensor, Tensor]:
    """Minimizer of the cubic through ``(a, fa, ga)`` and ``(b, fb, gb)`` (Nocedal & Wright
    eq. 3.59), elementwise ``(B,)``; the second tensor says where it exists and is finite."""
    d1 = ga + gb - 3.0 * (fa - fb) / (a - b)
    disc = d1 * d1 - ga * gb
    d2 = torch.sign(b - a) * torch.sqrt(disc.clamp_min(0.0))
    t = b - (b - a) * (gb + d2 - d1) / (gb - ga + 2.0 * d2)
    return t, (disc >= 0) & torch.isfinite(t)


def _zoom_trial(
    a_lo: Tensor, f_lo: Tensor, g_lo: Tensor, a_hi: Tensor, f_hi: Tensor, g_hi: Tensor
) -> Tensor:
    """Next trial inside a bracket: the cubic minimizer, else the minimizer of the
    quadratic through ``(a_lo, f_lo, g_lo)`` and ``f_hi`` (Nocedal & Wright eq. 3.57), kept
    at least 10 % of the bracket away from its ends; bisection where neither exists (as
    when ``f_hi`` is not finite). Shrinking the bracket by up to 10x per trial matters when
    the first trial is orders of magnitude too long."""
    left, right = torch.minimum(a_lo, a_hi), torch.maximum(a_lo, a_hi)
    width = right - left
    t, ok = cubic_minimizer(a_lo, f_lo, g_lo, a_hi, f_hi, g_hi)
    step = a_hi - a_lo
    curvature = f_hi - f_lo - g_lo * step
    t_quadratic = a_lo - 0.5 * g_lo * step * step / curvature
    ok_quadratic = (curvature > 0) & torch.isfinite(t_quadratic)
    t = torch.where(ok, t, torch.where(ok_quadratic, t_quadratic, 0.5 * (a_lo + a_hi)))
    return torch.minimum(torch.maximum(t, left + 0.1 * width), right - 0.1 * width)


def _extrapolation_trial(
    a_prev: Tensor, f_prev: Tensor, g_prev: Tensor, a: Tensor, f: Tensor, g: Tensor
) -> Tensor:
    """Next, longer trial while still descending: the cubic minimizer kept in
    ``[1.1 a, 10 a]``, or ``4 a`` where the cubic has none."""
    t, ok = cubic_minimizer(a_prev, f_prev, g_prev, a, f, g)
    return torch.minimum(torch.maximum(torch.where(ok, t, 4.0 * a), 1.1 * a), 10.0 * a)


def sufficient_decrease(
    phi: Tensor, slope: Tensor, a: Tensor, phi0: Tensor, slope0: Tensor, noise: Tensor, c1: float
) -> Tensor:
    """The Armijo condition ``phi(a) <= phi(0) + c1 a phi'(0)`` (Nocedal & Wright eq. 3.6a),
    or, where values differ by rounding only (within ``noise``), its form for a quadratic
    ``phi'(a) <= (2 c1 - 1) phi'(0)``: the approximate Wolfe condition of Hager & Zhang
    (2005, SIAM J. Optim. 16(1), eq. 4.1). Near a solution with a large penalty, decreases
    fall below the rounding of ``phi``; slopes still show them. ``(B,)`` bool."""
    armijo = phi <= phi0 + c1 * a * slope0
    approximate = (phi <= phi0 + noise) & (slope <= (2.0 * c1 - 1.0) * slope0)
    return armijo | approximate


def arc_slope(
    grad: Tensor, d: Tensor, z_unprojected: Tensor, lower: Tensor, upper: Tensor
) -> Tensor:
    """Derivative of ``phi(a) = f(P(z + a d))`` in ``a``: ``(B,)``; clamped components of the
    trial point do not move with ``a`` and drop out."""
    moving = (z_unprojected > lower) & (z_unprojected < upper)
    return (grad * d * moving).sum(-1)


@dataclass(frozen=True)
class WolfeOptions:
    """Strong Wolfe constants ``0 < c1 < c2 < 1`` (Nocedal & Wright eq. 3.7) and the most
    evaluations one search may use."""

    c1: float = 1e-4
    c2: float = 0.9
    max_evaluations: int = 20


@dataclass(frozen=True)
class LineSearch:
    """Every problem's strong-Wolfe search along ``P(z + a d)``, advanced one batched
    evaluation at a time so that each problem spends only the evaluations it needs.

    d: ``(B, n)``; phi0, slope0: ``(B,)`` value and slope at ``a = 0``; a: ``(B,)`` the next
    trial; lo (``a_lo, f_lo, g_lo``, point ``z_lo`` and its evaluation): the best trial so
    far with sufficient decrease (``a_lo = 0`` until one is found); hi: the other end of
    the bracket once ``zooming``; searching: ``(B,)`` needs more evaluations; evaluations:
    ``(B,)`` used so far; met_nonfinite: some trial gave NaN or Inf; noise: ``(B,)`` the
    rounding level of ``phi``; tiny: ``(B,)`` the shortest step that moves ``z``.
    """

    d: Tensor
    phi0: Tensor
    slope0: Tensor
    a: Tensor
    a_lo: Tensor
    f_lo: Tensor
    g_lo: Tensor
    z_lo: Tensor
    ev_lo: Evaluation
    a_hi: Tensor
    f_hi: Tensor
    g_hi: Tensor
    zooming: Tensor
    searching: Tensor
    evaluations: Tensor
    met_nonfinite: Tensor
    noise: Tensor
    tiny: Tensor

    @property
    def success(self) -> Tensor:
        """``(B,)`` bool: a step with sufficient decrease was found."""
        return self.a_lo > 0

    def where(self, mask: Tensor, other: LineSearch) -> LineSearch:
        """Rows of ``self`` where ``mask: (B,)`` holds, rows of ``other`` elsewhere."""
        if bool(mask.all()):
            return self
        if not bool(mask.any()):
            return other
        picked: dict[str, Any] = {}
        for name in self.__dataclass_fields__:
            mine, theirs = getattr(self, name), getattr(other, name)
            if isinstance(mine, Evaluation):
                picked[name] = mine.where(mask, theirs)
            else:
                picked[name] = select_rows(mask, mine, theirs)
        return LineSearch(**picked)


def start_line_search(
    z: Tensor, d: Tensor, start: Evaluation, first_step: Tensor, searching: Tensor
) -> LineSearch:
    """A search from ``z`` (evaluated in ``start``) along ``d`` for the rows in
    ``searching: (B,)`` with a descent direction; first trial ``first_step: (B,)``."""
    phi0, slope0 = start.value, (start.grad * d).sum(-1)
    searching = searching & (slope0 < 0)
    zero = torch.zeros_like(phi0)
    eps = torch.finfo(z.dtype).eps
    return LineSearch(
        d=d,
        phi0=phi0,
        slope0=slope0,
        a=torch.where(searching, first_step, 0.0),
        a_lo=zero,
        f_lo=phi0,
        g_lo=slope0,
        z_lo=z,
        ev_lo=start,
        a_hi=zero,
        f_hi=phi0,
        g_hi=slope0,
        zooming=torch.zeros_like(searching),
        searching=searching,
        evaluations=torch.zeros_like(phi0, dtype=torch.int64),
        met_nonfinite=torch.zeros_like(searching),
        noise=1e3 * eps * (1.0 + phi0.abs()),
        tiny=eps * (1.0 + z.abs().amax(-1)) / d.abs().amax(-1).clamp_min(1e-300),
    )


def trial_points(search: LineSearch, z: Tensor, lower: Tensor, upper: Tensor) -> Tensor:
    """Where to evaluate next: ``P(z + a d)`` for searching rows, ``z_lo`` for the others."""
    moved = project(z + search.a[:, None] * search.d, lower, upper)
    return torch.where(search.searching[:, None], moved, search.z_lo)


def advance_line_search(
    search: LineSearch,
    z: Tensor,
    trial: Tensor,
    ev: Evaluation,
    lower: Tensor,
    upper: Tensor,
    options: WolfeOptions,
) -> LineSearch:
    """One step of Nocedal & Wright Alg. 3.5 (bracketing) / 3.6 (zoom) for every searching
    row, given the evaluation ``ev`` at ``trial = trial_points(search, ...)``.

    ``lo`` is always the best trial with sufficient decrease, so bracketing's "previous
    point" is ``lo`` too and one update serves both phases. A non-finite trial counts as
    too long. A search ends on the strong Wolfe conditions, a vanishing bracket or its
    evaluation budget; rows not searching are returned unchanged.
    """
    s = search
    on = s.searching
    a = s.a
    moved = z + a[:, None] * s.d
    phi, slope = ev.value, arc_slope(ev.grad, s.d, moved, lower, upper)
    finite = torch.isfinite(phi) & torch.isfinite(slope) & torch.isfinite(ev.grad).all(-1)
    decrease = sufficient_decrease(phi, slope, a, s.phi0, s.slope0, s.noise, options.c1)
    improves = (phi < s.f_lo) | ((phi <= s.f_lo + s.noise) & ((a - s.a_lo) * (s.g_lo + slope) < 0))
    too_long = on & ~(finite & decrease & improves)
    better = on & ~too_long
    accept = better & (slope.abs() <= -options.c2 * s.slope0)
    flip = better & ~accept & torch.where(s.zooming, slope * (s.a_hi - s.a_lo) >= 0, slope >= 0)
    extrapolate = better & ~accept & ~flip & ~s.zooming
    a_next = a
    if bool(extrapolate.any()):
        longer = _extrapolation_trial(s.a_lo, s.f_lo, s.g_lo, a, phi, slope)
        a_next = torch.where(extrapolate, longer, a_next)
    # Alg. 3.6: a too long trial becomes hi; a flipped bracket makes the old lo hi.
    a_hi = torch.where(too_long, a, torch.where(flip, s.a_lo, s.a_hi))
    f_hi = torch.where(too_long, phi, torch.where(flip, s.f_lo, s.f_hi))
    g_hi = torch.where(too_long, slope, torch.where(flip, s.g_lo, s.g_hi))
    a_lo = torch.where(better, a, s.a_lo)
    f_lo = torch.where(better, phi, s.f_lo)
    g_lo = torch.where(better, slope, s.g_lo)
    zooming = s.zooming | too_long | flip
    evaluations = s.evaluations + on.long()
    bracket_gone = zooming & ((a_hi - a_lo).abs() <= s.tiny)
    searching = on & ~accept & ~bracket_gone & (evaluations < options.max_evaluations)
    if bool((searching & zooming).any()):
        inside = _zoom_trial(a_lo, f_lo, g_lo, a_hi, f_hi, g_hi)
        a_next = torch.where(zooming, inside, a_next)
    return replace(
        s,
        a=a_next,
        a_lo=a_lo,
        f_lo=f_lo,
        g_lo=g_lo,
        z_lo=torch.where(better[:, None], trial, s.z_lo),
        ev_lo=ev.where(better, s.ev_lo),
        a_hi=a_hi,
        f_hi=f_hi,
        g_hi=g_hi,
        zooming=zooming,
        searching=searching,
        evaluations=evaluations,
        met_nonfinite=s.met_nonfinite | (on & ~finite),
    )
