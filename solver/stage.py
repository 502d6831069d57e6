"""One stage of a job (Section 4.3) as functions of its unknowns: for the augmented
Lagrangian (:class:`StageEvaluator`, batched torch callbacks) and for the SQP finish
(:class:`StageLinearization`, one job's values and derivatives as NumPy arrays).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from solver.constraints import Constraints, constraints
from solver.dynamics import InverseDynamicsResult
from solver.objective import ObjectiveTerms, evaluate_dynamics, objective_terms, stance_ground
from solver.problem import (
    Problem,
    Trajectory,
    lower_bounds,
    stack_problems,
    trajectory,
    upper_bounds,
)
from solver.sqp import Linearization

# Forward-difference step of the Lagrangian's gradient, in the scaled unknowns (of
# order one): the Hessian to within about 1 % where the curvature changes fastest (the
# heel lifts), enough for a quadratic model.
HESSIAN_STEP = 1e-6

# Copies of a job evaluated in one reverse pass for the Hessian's gradients. All 224 of
# the 2 s jump at once took 1.25 times the CPU time of 32 at a time.
COPIES_PER_PASS = 32

# Tangents carried by one vectorized forward-mode pass for the Jacobians. On the 2 s
# jump's 224 unknowns, beside two solves: 10.7-10.9 s at 56 or 112, 13.7 s at 32,
# 14.9 s all at once.
TANGENTS_PER_PASS = 64


class StageEvaluator:
    """Trajectory, dynamics, objective and constraints of one ``x``, computed once for
    the optimizer's three callbacks on the same point."""

    def __init__(self, problem: Problem, stage: int) -> None:
        self.problem = problem
        self.stage = stage
        # The point itself, not its id(): a point freed while its graph lives on (``x``
        # computed from the optimizer's variables) can hand its id to the next point,
        # which then read the old point's values, with no gradient for the new one.
        self._point: tuple[Tensor, int] | None = None
        self._value: (
            tuple[Trajectory, InverseDynamicsResult, ObjectiveTerms, Constraints] | None
        ) = None

    def evaluate(
        self, x: Tensor
    ) -> tuple[Trajectory, InverseDynamicsResult, ObjectiveTerms, Constraints]:
        fresh = self._point is None or self._point[0] is not x or self._point[1] != x._version
        if fresh or self._value is None:
            motion = trajectory(self.problem, x, conserve_momentum=self.stage == 2)
            dynamics = evaluate_dynamics(self.problem, motion)
            ground = stance_ground(self.problem, dynamics, motion.pitch)
            terms = objective_terms(self.problem, motion, dynamics, ground)
            cons = constraints(self.problem, x, motion, dynamics, self.stage, ground)
            self._point, self._value = (x, x._version), (motion, dynamics, terms, cons)
        return self._value

    def fun(self, x: Tensor) -> Tensor:
        return self.evaluate(x)[2].total

    def eq(self, x: Tensor) -> Tensor:
        return self.evaluate(x)[3].eq

    def ineq(self, x: Tensor) -> Tensor:
        return self.evaluate(x)[3].ineq


class StageLinearization:
    """One job's stage as :func:`solver.sqp.sl1qp` sees it, in the optimizer's units:
    functions of ``z = x / scale`` (``scale (N,)``, the optimizer's variable scale), the
    objective times ``f_scale`` (its objective scale), the constraints in their own units,
    so that the tolerances mean what they mean to :func:`solver.optimizer.minimize`.

    The Jacobians come from ``torch.func.jvp`` vectorized by ``torch.func.vmap`` over the
    unknowns' tangents, ``TANGENTS_PER_PASS`` to a pass: the values are computed once a
    pass and only the tangents are batched. (Forward-mode passes over copies of the job,
    one tangent a copy, recomputed the values in every copy and carried a zero tangent for
    every constant of the problem: 1148 of the 51,562 operations of a 32-copy pass went to
    products with such tangents, whose shapes torch works out by Python meta kernels;
    16.7 s against 10.8 s for the 2 s jump, beside two solves.) The Lagrangian's Hessian
    comes from reverse passes over ``COPIES_PER_PASS`` copies of the job (its own batch
    dimension), moved by ``HESSIAN_STEP`` along each unknown: forward differences of the
    gradient, 9-12 s for the 2 s jump's 224 unknowns on one thread. (The exact Hessian by
    ``torch.func.jacfwd`` of ``torch.func.grad`` took 47 s against 12.6 s.)
    """

    def __init__(self, problem: Problem, stage: int, scale: Tensor, f_scale: float) -> None:
        if problem.jobs != 1:
            raise ValueError(f"StageLinearization takes one job, got {problem.jobs}")
        self.problem, self.stage, self.f_scale = problem, stage, f_scale
        self.scale = scale.reshape(-1).to(torch.float64)
        n = self.scale.shape[0]
        self.copies = stack_problems([problem] * min(n, COPIES_PER_PASS))
        self.lower = (lower_bounds(problem).reshape(-1) / self.scale).numpy()
        self.upper = (upper_bounds(problem).reshape(-1) / self.scale).numpy()

    def to_x(self, z: np.ndarray) -> Tensor:
        """``(1, N)`` unknowns of the scaled ``z (N,)``."""
        return torch.from_numpy(np.asarray(z, dtype=np.float64))[None] * self.scale

    def values(self, z: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        """``(f, c_E (m_E,), c_I (m_I,))`` at ``z``."""
        with torch.no_grad():
            total, eq, ineq = self._stage_values(torch.from_numpy(np.asarray(z, np.float64)))
        return float(total) * self.f_scale, eq.numpy(), ineq.numpy()

    def linearize(self, z: np.ndarray) -> Linearization:
        """Values, gradient and Jacobians at ``z``."""
        point = torch.from_numpy(np.asarray(z, dtype=np.float64))

        def along(tangent: Tensor) -> tuple[tuple[Tensor, ...], tuple[Tensor, ...]]:
            pushed = torch.func.jvp(self._stage_values, (point,), (tangent,))
            return pushed[0], pushed[1]

        tangents = torch.eye(point.shape[0], dtype=torch.float64)
        values, derivatives = torch.func.vmap(along, chunk_size=TANGENTS_PER_PASS)(tangents)
        total, eq, ineq = (v[0] for v in values)
        grad, j_eq, j_ineq = derivatives
        return Linearization(
            fun=float(total) * self.f_scale,
            grad=grad.numpy() * self.f_scale,
            c_eq=eq.numpy(),
            c_ineq=ineq.numpy(),
            j_eq=j_eq.T.numpy().copy(),
            j_ineq=j_ineq.T.numpy().copy(),
        )

    def lagrangian_hessian(self, z: np.ndarray, lam: np.ndarray, mu: np.ndarray) -> np.ndarray:
        """``(N, N)`` Hessian of ``f_scale f + lam c_E + mu c_I`` in ``z``, symmetrized."""
        n = self.scale.shape[0]
        at = self._lagrangian_gradients(z[None], lam, mu)
        moved = z[None] + HESSIAN_STEP * np.eye(n)
        H = np.vstack([self._lagrangian_gradients(moved[c], lam, mu) for c in self._chunks()])
        H = (H - at) / HESSIAN_STEP
        symmetric: np.ndarray = 0.5 * (H + H.T)
        return symmetric

    def _chunks(self) -> list[slice]:
        """The unknowns' indices, ``COPIES_PER_PASS`` to a pass."""
        n = self.scale.shape[0]
        return [slice(i, min(i + COPIES_PER_PASS, n)) for i in range(0, n, COPIES_PER_PASS)]

    def _batch(self, size: int) -> Problem:
        return self.copies if size == self.copies.jobs else stack_problems([self.problem] * size)

    def _stage_values(self, z: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``(f, c_E (m_E,), c_I (m_I,))`` at ``z (N,)``, differentiable."""
        x = (z * self.scale)[None]
        _, _, terms, cons = StageEvaluator(self.problem, self.stage).evaluate(x)
        return terms.total[0], cons.eq[0], cons.ineq[0]

    def _lagrangian_gradients(
        self, points: np.ndarray, lam: np.ndarray, mu: np.ndarray
    ) -> np.ndarray:
        """``(k, N)`` gradients in ``z`` of the Lagrangian at ``points (k, N)``, by one
        reverse pass over ``k`` copies."""
        x = (torch.from_numpy(np.ascontiguousarray(points)) * self.scale).requires_grad_(True)
        _, _, terms, cons = StageEvaluator(self._batch(x.shape[0]), self.stage).evaluate(x)
        lagrangian = (
            terms.total * self.f_scale
            + cons.eq @ torch.from_numpy(lam)
            + cons.ineq @ torch.from_numpy(mu)
        ).sum()
        (grad,) = torch.autograd.grad(lagrangian, x)
        gradients: np.ndarray = (grad * self.scale).numpy()
        return gradients
