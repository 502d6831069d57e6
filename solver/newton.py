"""Batched truncated-Newton directions: preconditioned conjugate gradients on ``H d = -g``.

The line-search Newton-CG method of Nocedal & Wright (2006, Alg. 7.1), for ``B``
independent problems at once and restricted to each problem's free variables (those
that no bound holds, as in :func:`solver.lbfgs.projected_direction`). The Hessian is
never formed: ``hessian_product(v)`` gives ``H v`` for all rows (one reverse pass through
the gradient's graph, for instance); the preconditioner is the problem's L-BFGS inverse
Hessian, which the steps of earlier iterations build (Morales & Nocedal 2000, "Automatic
preconditioning by limited memory quasi-Newton updating", SIAM J. Optim. 10(4)).

CG stops per row when its residual falls below ``forcing |g|`` with the forcing term
``min(0.5, sqrt(|g|))`` (superlinear convergence, Nocedal & Wright Thm. 7.2), at its
iteration cap, or on a direction of non-positive curvature; every iterate of CG from
zero is a descent direction, so the one it stops with is too. A row that meets negative
curvature at once falls back to the preconditioned steepest descent.

Shapes: ``g, d: (B, n)``; ``free: (B, n)`` bool; per-row scalars ``(B,)``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

Operator = Callable[[Tensor], Tensor]


@dataclass(frozen=True)
class NewtonDirection:
    """d: ``(B, n)`` the direction (zero on bound variables); iterations: ``(B,)`` CG
    iterations used; negative_curvature: ``(B,)`` bool, CG met a direction of
    non-positive curvature (on the first iteration: ``d`` is the preconditioned steepest
    descent); converged: ``(B,)`` bool, the residual fell below its forcing bound."""

    d: Tensor
    iterations: Tensor
    negative_curvature: Tensor
    converged: Tensor


def _dot(a: Tensor, b: Tensor) -> Tensor:
    out: Tensor = torch.linalg.vecdot(a, b)
    return out


def forcing_tolerance(g: Tensor) -> Tensor:
    """``min(0.5, sqrt(|g|)) |g|``: the residual at which CG stops, ``(B,)``."""
    size: Tensor = torch.linalg.vector_norm(g, dim=-1)
    return torch.clamp(torch.sqrt(size), max=0.5) * size


def newton_direction(
    hessian_product: Operator,
    g: Tensor,
    free: Tensor,
    precondition: Operator,
    max_iterations: int,
    rows: Tensor | None = None,
) -> NewtonDirection:
    """An approximate solution of ``H d = -g`` on the free variables of every row in
    ``rows: (B,)`` bool (all rows when None); the other rows get ``d = 0``.

    hessian_product: ``(B, n) -> (B, n)``, ``H v`` row by row (rows must not mix);
    precondition: ``(B, n) -> (B, n)``, a symmetric positive definite approximation of
    ``H^-1``. The result is exactly zero on variables that are not ``free``.
    """
    B = g.shape[0]
    on = torch.ones(B, dtype=torch.bool) if rows is None else rows.clone()
    g = g * free
    on = on & (g != 0).any(-1)
    tolerance = forcing_tolerance(g)
    d = torch.zeros_like(g)
    r = -g
    y = precondition(r) * free
    p = y
    ry = _dot(r, y)
    iterations = torch.zeros(B, dtype=torch.int64)
    negative = torch.zeros(B, dtype=torch.bool)
    converged = torch.zeros(B, dtype=torch.bool)
    for k in range(max_iterations):
        if not bool(on.any()):
            break
        hp = hessian_product(p * on[:, None]) * free
        curvature = _dot(p, hp)
        # Relative to |p|^2 so that rounding of a flat direction does not count as positive.
        flat = on & ~(curvature > 1e-14 * _dot(p, p))
        if k == 0:
            d = torch.where(flat[:, None], p, d)
        negative = negative | flat
        on = on & ~flat
        alpha = torch.where(on, ry / torch.where(on, curvature, 1.0), 0.0)
        d = torch.addcmul(d, alpha[:, None], p)
        r = torch.addcmul(r, alpha[:, None], hp, value=-1.0)
        iterations = iterations + on.long()
        done = on & (torch.linalg.vector_norm(r, dim=-1) <= tolerance)
        converged = converged | done
        on = on & ~done
        if not bool(on.any()):
            break
        y = precondition(r) * free
        ry_next = _dot(r, y)
        beta = torch.where(on, ry_next / torch.where(on, ry, 1.0), 0.0)
        p = torch.where(on[:, None], y + beta[:, None] * p, p)
        ry = torch.where(on, ry_next, ry)
    return NewtonDirection(
        d=d, iterations=iterations, negative_curvature=negative, converged=converged
    )
