"""Truncated-Newton directions (preconditioned CG on Hessian-vector products) against
dense linear algebra: the forcing bound, free variables, negative curvature, the
preconditioner, and batched rows equal to rows one by one."""

from __future__ import annotations

import torch
from torch import Tensor

from solver.newton import forcing_tolerance, newton_direction


def spd(batch: int, n: int, seed: int, condition: float = 100.0) -> Tensor:
    """``(batch, n, n)`` symmetric positive definite matrices of the given condition."""
    g = torch.Generator().manual_seed(seed)
    q, _ = torch.linalg.qr(torch.randn(batch, n, n, generator=g, dtype=torch.float64))
    eigenvalues = torch.logspace(0, torch.log10(torch.tensor(condition)).item(), n)
    return q @ torch.diag_embed(eigenvalues.expand(batch, n).to(torch.float64)) @ q.mT


def operator(h: Tensor):  # type: ignore[no-untyped-def]
    return lambda v: (h @ v[..., None])[..., 0]


def identity(v: Tensor) -> Tensor:
    return v


def gradients(batch: int, n: int, seed: int, size: float) -> Tensor:
    g = torch.randn(batch, n, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    return size * g / torch.linalg.vector_norm(g, dim=-1, keepdim=True)


def test_residual_within_the_forcing_bound_and_descent() -> None:
    h = spd(4, 30, seed=0)
    for size in (1.0, 1e-2, 1e-6):
        g = gradients(4, 30, seed=1, size=size)
        free = torch.ones_like(g, dtype=torch.bool)
        result = newton_direction(operator(h), g, free, identity, max_iterations=200)
        residual = torch.linalg.vector_norm(operator(h)(result.d) + g, dim=-1)
        assert result.converged.all()
        assert (residual <= forcing_tolerance(g) * (1 + 1e-12)).all()
        assert ((g * result.d).sum(-1) < 0).all()
    # A small gradient means an accurate step: |g| = 1e-6 leaves a residual of 1e-9.
    exact = torch.linalg.solve(h, -g)
    assert torch.allclose(result.d, exact, rtol=0, atol=1e-3 * float(exact.abs().max()))


def test_conjugate_gradients_end_in_n_steps_on_exact_arithmetic_scale() -> None:
    h = spd(2, 8, seed=2, condition=10.0)
    g = gradients(2, 8, seed=3, size=1e-10)
    free = torch.ones_like(g, dtype=torch.bool)
    result = newton_direction(operator(h), g, free, identity, max_iterations=50)
    assert (result.iterations <= 8).all()
    torch.testing.assert_close(result.d, torch.linalg.solve(h, -g), rtol=1e-4, atol=0)


def test_only_free_variables_move_and_they_solve_the_reduced_system() -> None:
    h = spd(3, 12, seed=4)
    g = gradients(3, 12, seed=5, size=1e-8)
    free = torch.rand(3, 12, generator=torch.Generator().manual_seed(6)) > 0.3
    result = newton_direction(operator(h), g, free, identity, max_iterations=100)
    assert (result.d[~free] == 0).all()
    for b in range(3):
        idx = free[b].nonzero().flatten()
        reduced = h[b][idx][:, idx]
        expected = torch.linalg.solve(reduced, -g[b, idx])
        torch.testing.assert_close(result.d[b, idx], expected, rtol=1e-3, atol=0)


def test_an_exact_preconditioner_takes_one_step() -> None:
    h = spd(2, 20, seed=7, condition=1e6)
    g = gradients(2, 20, seed=8, size=1.0)
    inverse = torch.linalg.inv(h)
    free = torch.ones_like(g, dtype=torch.bool)
    result = newton_direction(operator(h), g, free, operator(inverse), max_iterations=50)
    assert result.iterations.tolist() == [1, 1]
    torch.testing.assert_close(result.d, torch.linalg.solve(h, -g), rtol=1e-8, atol=0)
    plain = newton_direction(operator(h), g, free, identity, max_iterations=50)
    assert (plain.iterations > 1).all()


def test_negative_curvature_at_once_falls_back_to_preconditioned_steepest_descent() -> None:
    h = -spd(1, 6, seed=9)
    g = gradients(1, 6, seed=10, size=1.0)
    free = torch.ones_like(g, dtype=torch.bool)
    result = newton_direction(operator(h), g, free, lambda v: 2.0 * v, max_iterations=10)
    assert result.negative_curvature.all() and not result.converged.any()
    torch.testing.assert_close(result.d, -2.0 * g)


def test_negative_curvature_later_stops_with_a_descent_direction() -> None:
    # Positive curvature along g, negative along a direction CG meets later.
    n = 10
    spectrum = torch.cat([torch.linspace(1.0, 10.0, n - 1), torch.tensor([-1.0])])
    h = torch.diag(spectrum).to(torch.float64)[None]
    g = torch.full((1, n), 1e-8, dtype=torch.float64)
    free = torch.ones_like(g, dtype=torch.bool)
    result = newton_direction(operator(h), g, free, identity, max_iterations=10)
    assert result.negative_curvature.all() and int(result.iterations[0]) >= 1
    assert float((g * result.d).sum()) < 0


def test_batched_rows_equal_rows_one_by_one_and_unselected_rows_get_zero() -> None:
    h = spd(5, 16, seed=11, condition=1e3)
    g = gradients(5, 16, seed=12, size=0.3)
    free = torch.rand(5, 16, generator=torch.Generator().manual_seed(13)) > 0.2
    rows = torch.tensor([True, True, False, True, True])
    batched = newton_direction(operator(h), g, free, identity, max_iterations=30, rows=rows)
    assert (batched.d[2] == 0).all() and int(batched.iterations[2]) == 0
    for b in (0, 1, 3, 4):
        single = newton_direction(
            operator(h[b : b + 1]), g[b : b + 1], free[b : b + 1], identity, max_iterations=30
        )
        assert torch.equal(single.d, batched.d[b : b + 1])
        assert int(single.iterations[0]) == int(batched.iterations[b])
