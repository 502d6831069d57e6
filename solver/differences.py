"""Finite-difference weights on uneven grids (the stencils of :mod:`solver.problem` and
of :mod:`solver.validity`)."""

from __future__ import annotations

import math

import numpy as np

# Two times closer than this (seconds) are one instant (a sample on a phase boundary).
TIME_EPS = 1e-9


def difference_weights(points: np.ndarray, at: float, order: int) -> np.ndarray:
    """Weights of the finite difference of ``order`` at ``at`` from values at ``points``
    (exact on polynomials of degree ``len(points) - 1``)."""
    h = points - at
    scale = max(float(np.abs(h).max()), TIME_EPS)
    vandermonde = np.vander(h / scale, increasing=True).T
    rhs = np.zeros(len(points))
    rhs[order] = math.factorial(order)
    return np.linalg.solve(vandermonde, rhs) / scale**order
