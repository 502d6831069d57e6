"""One stage of a job (Section 4.3) as functions of its unknowns: for the augmented
Lagrangian (:class:`StageEvaluator`, batched torch callbacks) and for the SQP finish
(:class:`StageLinearization`, one job's values and derivatives as NumPy arrays).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.autograd.forward_ad as fwad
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

    Derivatives come from batches of ``N + 1`` copies of the job through the problem's
    own batch dimension: the Jacobians from one forward-mode pass (copy ``i`` carries
    the tangent of unknown ``i``), the Lagrangian's Hessian from one reverse pass over
    the copies moved by ``HESSIAN_STEP`` along each unknown (forward differences of the
    gradient). Either costs about ``N`` evaluations batched: 10-20 s for the 2 s jump's
    224 unknowns on one thread.
    """

    def __init__(self, problem: Problem, stage: int, scale: Tensor, f_scale: float) -> None:
        if problem.jobs != 1:
            raise ValueError(f"StageLinearization takes one job, got {problem.jobs}")
        self.problem, self.stage, self.f_scale = problem, stage, f_scale
        self.scale = scale.reshape(-1).to(torch.float64)
        n = self.scale.shape[0]
        self.copies = stack_problems([problem] * (n + 1))
        self.lower = (lower_bounds(problem).reshape(-1) / self.scale).numpy()
        self.upper = (upper_bounds(problem).reshape(-1) / self.scale).numpy()

    def to_x(self, z: np.ndarray) -> Tensor:
        """``(1, N)`` unknowns of the scaled ``z (N,)``."""
        return torch.from_numpy(np.asarray(z, dtype=np.float64))[None] * self.scale

    def values(self, z: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        """``(f, c_E (m_E,), c_I (m_I,))`` at ``z``."""
        x = self.to_x(z)
        with torch.no_grad():
            _, _, terms, cons = StageEvaluator(self.problem, self.stage).evaluate(x)
        return float(terms.total[0]) * self.f_scale, cons.eq[0].numpy(), cons.ineq[0].numpy()

    def linearize(self, z: np.ndarray) -> Linearization:
        """Values, gradient and Jacobians at ``z`` (copy 0 carries no tangent)."""
        n = self.scale.shape[0]
        x = self.to_x(z).expand(n + 1, n).clone()
        tangents = torch.cat([torch.zeros(1, n, dtype=x.dtype), torch.diag(self.scale)])
        with fwad.dual_level():
            evaluator = StageEvaluator(self.copies, self.stage)
            dual = fwad.make_dual(x, tangents)  # type: ignore[no-untyped-call]
            _, _, terms, cons = evaluator.evaluate(dual)
            total, eq, ineq = (
                fwad.unpack_dual(v)  # type: ignore[no-untyped-call]
                for v in (terms.total, cons.eq, cons.ineq)
            )
            return Linearization(
                fun=float(total.primal[0]) * self.f_scale,
                grad=total.tangent[1:].detach().numpy() * self.f_scale,
                c_eq=eq.primal[0].detach().numpy(),
                c_ineq=ineq.primal[0].detach().numpy(),
                j_eq=eq.tangent[1:].detach().T.numpy().copy(),
                j_ineq=ineq.tangent[1:].detach().T.numpy().copy(),
            )

    def lagrangian_hessian(self, z: np.ndarray, lam: np.ndarray, mu: np.ndarray) -> np.ndarray:
        """``(N, N)`` Hessian of ``f_scale f + lam c_E + mu c_I`` in ``z``, symmetrized."""
        n = self.scale.shape[0]
        points = np.vstack([z[None], z[None] + HESSIAN_STEP * np.eye(n)])
        x = (torch.from_numpy(points) * self.scale).requires_grad_(True)
        _, _, terms, cons = StageEvaluator(self.copies, self.stage).evaluate(x)
        lagrangian = (
            terms.total * self.f_scale
            + cons.eq @ torch.from_numpy(lam)
            + cons.ineq @ torch.from_numpy(mu)
        ).sum()
        (grad,) = torch.autograd.grad(lagrangian, x)
        grad_z = (grad * self.scale).numpy()
        H = (grad_z[1:] - grad_z[0][None]) / HESSIAN_STEP
        symmetric: np.ndarray = 0.5 * (H + H.T)
        return symmetric
