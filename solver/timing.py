"""Open phase durations (Section 4.3): a time warp of the nominal sample grid.

A phase whose duration the spec leaves open becomes an unknown. The problem is built
once on a *nominal* grid ``tau``, every open phase at its nominal duration (the middle
of its bounds); the durations then move the samples' physical times
``t(tau) = integral of r``, where the clock rate ``r(tau) > 0`` is piecewise linear
between the phases' nominal centres (constant before the first and after the last). A
phase then lasts ``d_j = integral over it of r``, linear in the rates at the centres:
``d = W r``, and ``W`` is diagonally dominant (each phase holds at least half the
weight of its own centre), so the rates and every sample's time are linear in the
durations: ``t_k = clock[k] @ d``, ``r(tau_k) = rate[k] @ d``, ``r'(tau_k) =
slope[k] @ d``. At the nominal durations ``r = 1`` and ``t = tau``.

Everything sampled (the splines, the contacts, the IK) stays a function of ``tau``:
which phase a sample is in never changes. What changes is time itself, through the
chain rule: ``dq/dt = q_tau / r`` and ``d2q/dt2 = q_tautau / r^2 - q_tau r' / r^3``,
the quadrature weights ``dt = r dtau``, and the flights' ballistic clocks. The rate is
continuous, so a motion smooth in ``tau`` stays smooth in ``t`` (a rate constant per
phase would put a velocity jump at every phase change).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from solver.spline import UniformBSpline

# The smallest clock rate allowed at a phase centre: a phase may at most shrink its
# sampling interval by this factor relative to the rest (rates stay positive).
MIN_RATE = 0.25


@dataclass(frozen=True)
class WarpMatrices:
    """Linear maps from the phase durations ``(P,)`` to the warp at samples ``tau (S,)``.

    clock, rate, slope: ``(S, P)``: the physical time, the rate ``dt/dtau`` and its
    derivative ``d2t/dtau2`` at each sample; node_rates: ``(P, P)`` the rates at the
    phases' nominal centres (``W^-1``)."""

    clock: np.ndarray
    rate: np.ndarray
    slope: np.ndarray
    node_rates: np.ndarray


def phase_centres(bounds: np.ndarray) -> np.ndarray:
    """``(P,)`` midpoints of the phases of nominal ``bounds (P + 1,)``."""
    centres: np.ndarray = 0.5 * (bounds[:-1] + bounds[1:])
    return centres


def _hats(centres: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``(len(points), P)`` piecewise-linear hat functions with nodes at ``centres``,
    constant beyond the first and last node (a partition of unity)."""
    P = len(centres)
    if P == 1:
        return np.ones((len(points), 1))
    eye = np.eye(P)
    return np.stack([np.interp(points, centres, eye[i]) for i in range(P)], axis=1)


def _hat_slopes(centres: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``(len(points), P)`` derivatives of the hats: constant between nodes, zero beyond
    the ends, the mean of both sides at a node."""
    P = len(centres)
    slopes = np.zeros((len(points), P))
    for side in ("left", "right"):
        segment = np.searchsorted(centres, points, side=side) - 1  # node to the left
        inside = (segment >= 0) & (segment < P - 1)
        rows, left = np.nonzero(inside)[0], segment[inside]
        width = centres[left + 1] - centres[left]
        slopes[rows, left] -= 0.5 / width
        slopes[rows, left + 1] += 0.5 / width
    return slopes


def _integrated_hats(centres: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``(len(points), P)`` integrals of the hats from 0 to each of ``points >= 0``: the
    trapezoid rule on a grid holding every node is exact for piecewise-linear hats."""
    grid = np.unique(np.concatenate(([0.0], centres[centres > 0], points)))
    values = _hats(centres, grid)
    steps = np.diff(grid)[:, None]
    integral = np.concatenate(
        (np.zeros((1, len(centres))), np.cumsum(0.5 * steps * (values[1:] + values[:-1]), axis=0))
    )
    return integral[np.searchsorted(grid, points)]


def warp_matrices(bounds: np.ndarray, tau: np.ndarray) -> WarpMatrices:
    """The warp of nominal phase ``bounds (P + 1,)`` (seconds, from 0) at samples
    ``tau (S,)`` in ``[0, bounds[-1]]`` (module doc)."""
    centres = phase_centres(bounds)
    at_bounds = _integrated_hats(centres, bounds)
    W = at_bounds[1:] - at_bounds[:-1]  # W[j, i]: phase j's duration per unit rate at node i
    inverse = np.linalg.inv(W)
    return WarpMatrices(
        clock=_integrated_hats(centres, tau) @ inverse,
        rate=_hats(centres, tau) @ inverse,
        slope=_hat_slopes(centres, tau) @ inverse,
        node_rates=inverse,
    )


@dataclass(frozen=True)
class Timing:
    """Physical time at a batch's samples: times, rate ``dt/dtau`` and its derivative
    ``d2t/dtau2``, each ``(B, S)``; warped: False when every duration is fixed (then
    ``times`` are the nominal ones and the rates are exactly 1)."""

    times: Tensor
    rate: Tensor
    slope: Tensor
    warped: bool

    def derivatives(self, d1: Tensor, d2: Tensor) -> tuple[Tensor, Tensor]:
        """Time derivatives from the nominal grid's differences ``d1, d2 (B, S, ...)``:
        the chain rule of the module doc."""
        if not self.warped:
            return d1, d2
        shape = self.rate.shape + (1,) * (d1.dim() - 2)
        r, s = self.rate.reshape(shape), self.slope.reshape(shape)
        return d1 / r, d2 / (r * r) - d1 * s / (r * r * r)


def nominal_timing(tau: Tensor, batch: int) -> Timing:
    """The timing of a problem without open durations: ``t = tau``, rate 1."""
    times = tau.expand(batch, -1)
    return Timing(times, torch.ones_like(times), torch.zeros_like(times), warped=False)


def warped_timing(clock: Tensor, rate: Tensor, slope: Tensor, durations: Tensor) -> Timing:
    """The timing of ``durations (B, P)`` seconds through the warp's matrices
    ``(S, P)`` (:class:`WarpMatrices`)."""
    dtype = durations.dtype
    return Timing(
        durations @ clock.to(dtype).T,
        durations @ rate.to(dtype).T,
        durations @ slope.to(dtype).T,
        warped=True,
    )


def nominal_times(physical: np.ndarray, bounds: np.ndarray, durations: np.ndarray) -> np.ndarray:
    """The nominal ``tau`` of physical times ``(T,)`` under the warp of ``durations
    (P,)``: the monotone clock inverted by linear interpolation on a grid of 20001
    nominal times (the clock is piecewise quadratic: its error there is below 1e-8 s)."""
    grid = np.unique(np.concatenate((np.linspace(0.0, bounds[-1], 20001), bounds)))
    clock = warp_matrices(bounds, grid).clock @ durations
    tau: np.ndarray = np.interp(physical, clock, grid)
    return tau


def key_rows(
    spline: UniformBSpline, bounds: np.ndarray, key_times: np.ndarray, durations: Tensor
) -> tuple[Tensor, Tensor]:
    """The spline's evaluation rows ``(B, P, K)`` at the nominal times of physical
    ``key_times (P,)`` under ``durations (B, P_phases)``, and those nominal times
    ``(B, P)``, both differentiable in the durations.

    The nominal time ``tau*`` solves ``clock(tau*) @ d = t`` (found numerically); the
    rows are ``N(tau*) + N'(tau*) (tau - tau*)`` with ``tau`` one Newton step from
    ``tau*``, ``tau* - (clock(tau*) @ d - t) / r(tau*)``: equal to ``tau*`` in value, its
    derivative the implicit function's ``-clock(tau*) / r(tau*)``, so the rows are exact
    to first order (all the optimizer uses)."""
    dtype = durations.dtype
    B, P = durations.shape[0], len(key_times)
    rows, taus = [], []
    for b in range(B):
        # Not .numpy(): under torch.func's transforms no tensor hands out its storage.
        d = np.asarray(durations[b].detach().tolist())
        star = np.clip(nominal_times(key_times, bounds, d), 0.0, bounds[-1])
        warp = warp_matrices(bounds, star)
        clock = torch.tensor(warp.clock, dtype=dtype)  # (P, phases)
        rate = torch.tensor(warp.rate, dtype=dtype) @ durations[b]  # (P,)
        times = torch.tensor(key_times, dtype=dtype)
        tau_star = torch.tensor(star, dtype=dtype)
        tau = tau_star - (clock @ durations[b] - times) / rate
        step = (tau - tau.detach())[:, None]
        value = torch.tensor(spline.basis(star, 0), dtype=dtype)
        slope = torch.tensor(spline.basis(star, 1), dtype=dtype)
        rows.append(value + slope * step)
        taus.append(tau)
    if B == 0 or P == 0:
        return durations.new_zeros((B, P, spline.K)), durations.new_zeros((B, P))
    return torch.stack(rows), torch.stack(taus)
