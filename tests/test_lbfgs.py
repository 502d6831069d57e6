"""The L-BFGS curvature memory against the dense BFGS inverse-Hessian update, in both
forms of its inverse Hessian (the two-loop recursion and the compact representation)."""

from __future__ import annotations

from collections.abc import Callable

import pytest
import torch
from torch import Tensor

from solver.lbfgs import (
    CurvatureMemory,
    compact_inverse_hessian,
    empty_memory,
    forget,
    inverse_hessian,
    remember,
)

M, B, N = 4, 3, 6
Form = Callable[[CurvatureMemory, Tensor | None], Callable[[Tensor], Tensor]]
FORMS = pytest.mark.parametrize(
    "form", [inverse_hessian, compact_inverse_hessian], ids=["two-loop", "compact"]
)


def dense_inverse_hessian(pairs: list[tuple[Tensor, Tensor]]) -> Tensor:
    """``H`` of the last ``M`` pairs by the BFGS update (Nocedal & Wright eq. 6.17),
    oldest first, from ``H_0 = gamma I`` with ``gamma`` of the newest pair (eq. 7.20)."""
    eye = torch.eye(N, dtype=torch.float64)
    if not pairs:
        return eye
    kept = pairs[-M:]
    s_new, y_new = kept[-1]
    h = float(s_new @ y_new / (y_new @ y_new)) * eye
    for s, y in kept:
        rho = 1.0 / float(s @ y)
        h = (eye - rho * torch.outer(s, y)) @ h @ (eye - rho * torch.outer(y, s))
        h = h + rho * torch.outer(s, s)
    return h


@FORMS
def test_memory_equals_dense_bfgs_through_skips_forgets_and_wraparound(form: Form) -> None:
    """Each problem stores on its own schedule (masks), a pair without positive
    curvature is skipped, a forgotten problem starts over, and the ring wraps around
    several times: ``H q`` always equals the dense update of that problem's own pairs."""
    g = torch.Generator().manual_seed(3)
    root = torch.randn(B, N, N, generator=g, dtype=torch.float64)
    hessians = root @ root.transpose(1, 2) + N * torch.eye(N, dtype=torch.float64)
    memory = empty_memory(B, N, M, torch.float64)
    stored: list[list[tuple[Tensor, Tensor]]] = [[] for _ in range(B)]
    for step in range(15):
        s = torch.randn(B, N, generator=g, dtype=torch.float64)
        y = torch.einsum("bij,bj->bi", hessians, s)
        if step == 5:
            y[1] = -s[1]  # no positive curvature: not stored
        mask = torch.tensor([True, step % 3 != 0, step % 2 == 0])
        memory = remember(memory, s, y, mask)
        for b in range(B):
            if bool(mask[b]) and not (step == 5 and b == 1):
                stored[b].append((s[b], y[b]))
        if step == 9:
            memory = forget(memory, torch.tensor([False, False, True]))
            stored[2] = []
        q = torch.randn(B, N, generator=g, dtype=torch.float64)
        got = form(memory, None)(q)
        for b in range(B):
            want = dense_inverse_hessian(stored[b]) @ q[b]
            torch.testing.assert_close(got[b], want, rtol=1e-10, atol=1e-12)
        assert memory.has_pairs.tolist() == [bool(p) for p in stored]


@FORMS
def test_one_problem_alone_computes_what_it_computes_in_a_batch(form: Form) -> None:
    g = torch.Generator().manual_seed(4)
    batch = empty_memory(B, N, M, torch.float64)
    alone = [empty_memory(1, N, M, torch.float64) for _ in range(B)]
    for step in range(7):
        s = torch.randn(B, N, generator=g, dtype=torch.float64)
        y = s + 0.1 * torch.randn(B, N, generator=g, dtype=torch.float64)
        mask = torch.tensor([True, step % 2 == 0, step % 3 == 0])
        batch = remember(batch, s, y, mask)
        alone = [
            remember(a, s[b : b + 1], y[b : b + 1], mask[b : b + 1]) for b, a in enumerate(alone)
        ]
    q = torch.randn(B, N, generator=g, dtype=torch.float64)
    got = form(batch, None)(q)
    for b in range(B):
        assert torch.equal(got[b : b + 1], form(alone[b], None)(q[b : b + 1]))


def test_compact_form_equals_the_recursion_on_faces_where_pairs_drop_out() -> None:
    """Restricted to free variables, some pairs lose their curvature and leave the
    recursion from the middle of the memory; the compact form leaves out the same ones."""
    g = torch.Generator().manual_seed(5)
    memory = empty_memory(B, N, M, torch.float64)
    for _ in range(M):
        s = torch.randn(B, N, generator=g, dtype=torch.float64)
        y = s + 0.1 * torch.randn(B, N, generator=g, dtype=torch.float64)
        memory = remember(memory, s, y, torch.ones(B, dtype=torch.bool))
    # Problem 1's third pair curves only through its first two variables, bound here.
    memory.s[2, 1] = torch.tensor([1.0, 1.0, 1.0, 0.0, 0.0, 0.0], dtype=torch.float64)
    memory.y[2, 1] = torch.tensor([3.0, 3.0, -1.0, 0.0, 0.0, 0.0], dtype=torch.float64)
    memory.rho[2, 1] = 1.0 / 5.0
    free = torch.ones(B, N, dtype=torch.bool)
    free[1, :2] = False
    free[2, 4] = False
    q = torch.randn(B, N, generator=g, dtype=torch.float64)
    want = inverse_hessian(memory, free)(q)
    torch.testing.assert_close(
        compact_inverse_hessian(memory, free)(q), want, rtol=1e-12, atol=1e-14
    )
    on_face = q * free
    one_pair_less = CurvatureMemory(memory.s[[0, 1, 3]], memory.y[[0, 1, 3]], memory.rho[[0, 1, 3]])
    torch.testing.assert_close(
        inverse_hessian(memory, free)(on_face)[1],
        inverse_hessian(one_pair_less, free)(on_face)[1],
        rtol=1e-12,
        atol=1e-14,
    )
