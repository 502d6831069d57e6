"""Motion synthesis: a batch of job specs in, motions and their solve reports out.

The paper's Section 4 as a whole: build each job's low-dimensional problem
(:mod:`solver.problem`), minimize Equation 5 (:mod:`solver.objective`) under the
constraints of Section 4.3 (:mod:`solver.constraints`) with the batched optimizer, in
two stages as the paper found best: first without the aggregate-force constraints,
then with them, started from stage 1's motion.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from schemas.spec import JobSpec
from solver.constraints import Constraints, constraints
from solver.database import MotionDatabase
from solver.dynamics import InverseDynamicsResult, dynamics_layout, momentum
from solver.motion import Motion
from solver.objective import (
    ObjectiveTerms,
    actuated_torques,
    evaluate_dynamics,
    objective_terms,
    stance_ground,
)
from solver.optimizer import MinimizeResult, OptimizerOptions, Progress, minimize
from solver.problem import (
    Problem,
    Trajectory,
    build_problem,
    trajectory,
    with_times,
)


@dataclass(frozen=True)
class StageReport:
    """One optimizer stage of one job."""

    stage: int
    status: str
    iterations: int
    objective: float
    max_violation: float
    wall_time: float
    worst_families: dict[str, float]


@dataclass(frozen=True)
class SynthesisResult:
    """A synthesized motion with how it was found."""

    spec: JobSpec
    motion: Motion
    stages: tuple[StageReport, ...]
    terms: dict[str, float]
    unknowns: Tensor
    series: MotionSeries

    @property
    def converged(self) -> bool:
        return all(s.status == "converged" for s in self.stages)


class _Evaluator:
    """Trajectory, dynamics, objective and constraints of one ``x``, computed once for
    the optimizer's three callbacks on the same point."""

    def __init__(self, problem: Problem, stage: int) -> None:
        self.problem = problem
        self.stage = stage
        self._key: tuple[int, int] | None = None
        self._value: (
            tuple[Trajectory, InverseDynamicsResult, ObjectiveTerms, Constraints] | None
        ) = None

    def evaluate(
        self, x: Tensor
    ) -> tuple[Trajectory, InverseDynamicsResult, ObjectiveTerms, Constraints]:
        key = (id(x), x._version)
        if key != self._key or self._value is None:
            motion = trajectory(self.problem, x)
            dynamics = evaluate_dynamics(self.problem, motion)
            ground = stance_ground(self.problem, dynamics)
            terms = objective_terms(self.problem, motion, dynamics, ground)
            cons = constraints(self.problem, x, motion, dynamics, self.stage, ground)
            self._key, self._value = key, (motion, dynamics, terms, cons)
        return self._value

    def fun(self, x: Tensor) -> Tensor:
        return self.evaluate(x)[2].total

    def eq(self, x: Tensor) -> Tensor:
        return self.evaluate(x)[3].eq

    def ineq(self, x: Tensor) -> Tensor:
        return self.evaluate(x)[3].ineq


def _worst_families(cons: Constraints) -> dict[str, float]:
    worst: dict[str, float] = {}
    for values, families, sign in (
        (cons.eq, cons.eq_families, "eq"),
        (cons.ineq, cons.ineq_families, "ineq"),
    ):
        violation = values.abs() if sign == "eq" else values.clamp_min(0.0)
        for j, family in enumerate(families):
            worst[family] = max(worst.get(family, 0.0), float(violation[0, j]))
    return worst


def solve_stage(
    problem: Problem,
    x0: Tensor,
    stage: int,
    options: OptimizerOptions,
    callback: Callable[[Progress], None] | None = None,
) -> tuple[MinimizeResult, StageReport]:
    """Run one stage for a batch of unknowns ``x0 (B, N)`` of one problem structure."""
    evaluator = _Evaluator(problem, stage)
    started = time.perf_counter()
    result = minimize(
        evaluator.fun,
        x0,
        eq=evaluator.eq,
        ineq=evaluator.ineq,
        options=options,
        callback=callback,
    )
    with torch.no_grad():
        cons = _Evaluator(problem, stage).evaluate(result.x)[3]
    report = StageReport(
        stage=stage,
        status=str(
            result.status[0].value if hasattr(result.status[0], "value") else result.status[0]
        ),
        iterations=int(result.iterations[0]),
        objective=float(result.fun[0]),
        max_violation=float(result.max_violation[0]),
        wall_time=time.perf_counter() - started,
        worst_families=_worst_families(cons),
    )
    return result, report


def sample_motion(problem: Problem, x: Tensor, fps: float) -> Motion:
    """The solved motion at ``fps``: splines and IK evaluated at the output frames."""
    total = float(problem.times[-1])
    count = round(total * fps) + 1
    frames = np.linspace(0.0, total, count)
    # Lift-off and touchdown are sampled too: the flights' parabolas start from them.
    times, index = np.unique(
        np.concatenate((frames, problem.flight_window.flatten().numpy())), return_inverse=True
    )
    output = with_times(problem, times)
    with torch.no_grad():
        q = trajectory(output, x[None]).q[0, torch.from_numpy(index[:count])]
    return Motion(skeleton=problem.skeleton, channels=q.numpy(), frame_time=total / (count - 1))


@dataclass(frozen=True)
class MotionSeries:
    """Time series of a solved motion on its sample grid, SI units, world frame.

    times: ``(S,)`` s; com: ``(S, 3)`` m; joint_torques: per joint with mass below it,
    ``(S, 3)`` N m about the joint, with the ground's reaction on the feet (Equation 6's);
    foot_forces, cops: ``(S, 2, 3)`` N and m, the ground on the left and right foot after
    the Ko-Badler split (zero force and the support centre where a foot is up); down:
    ``(S, 2)``; flight_residual: ``(S, 6)`` the root's residual force and torque about the
    centre of mass where no foot is down (N, N m).
    """

    times: np.ndarray
    com: np.ndarray
    joint_torques: dict[str, np.ndarray]
    foot_forces: np.ndarray
    cops: np.ndarray
    down: np.ndarray
    flight_residual: np.ndarray

    def to_json(self) -> dict[str, object]:
        """Nested lists, rounded to 1e-6."""

        def rounded(a: np.ndarray) -> object:
            return np.round(a, 6).tolist()

        return {
            "times_s": rounded(self.times),
            "com_m": rounded(self.com),
            "joint_torques_nm": {k: rounded(v) for k, v in self.joint_torques.items()},
            "foot_forces_n": rounded(self.foot_forces),
            "cop_m": rounded(self.cops),
            "feet_down": self.down.tolist(),
            "flight_residual_n_nm": rounded(self.flight_residual),
        }


def motion_series(problem: Problem, x: Tensor) -> MotionSeries:
    """The series of unknowns ``x (N,)`` on the problem's samples (:class:`MotionSeries`)."""
    with torch.no_grad():
        motion = trajectory(problem, x[None])
        dynamics = evaluate_dynamics(problem, motion)
        k = dynamics.kinematics
        com = momentum(problem.body, k).com
        split = stance_ground(problem, dynamics).wrenches
        torques = actuated_torques(problem, dynamics, split)[0]
        about_com = dynamics.root_torque - torch.linalg.cross(
            com - k.origin[..., 0, :], dynamics.root_force, dim=-1
        )
        flight = problem.flight[None, :, None]
        residual = torch.where(
            flight,
            torch.cat((dynamics.root_force, about_com), -1),
            torch.zeros((), dtype=about_com.dtype),
        )
    names = problem.skeleton.names
    joints = list(dynamics_layout(problem.body).joints)[1:]
    return MotionSeries(
        times=problem.times.numpy(),
        com=com[0].numpy(),
        joint_torques={names[j]: torques[:, i].numpy() for i, j in enumerate(joints)},
        foot_forces=split.force[0].numpy(),
        cops=split.cop[0].numpy(),
        down=problem.down.numpy(),
        flight_residual=residual[0].numpy(),
    )


@dataclass(frozen=True)
class JobProgress:
    """One inner iteration of one job's solve: which job of the list, which stage (1 or
    2, of ``stages``), and the optimizer's :class:`~solver.optimizer.Progress`."""

    job: int
    stage: int
    stages: int
    progress: Progress


def synthesize_one(
    spec: JobSpec,
    db: MotionDatabase,
    callback: Callable[[Progress, int], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> SynthesisResult:
    """Solve one job: its problem, the two stages of Section 4.3, the motion at the
    spec's output rate. ``callback(progress, stage)`` after every inner iteration;
    ``should_stop()`` before every evaluation ends the solve ``cancelled``.

    ``spec.solver.time_limit_s`` bounds the whole solve: stage 2 gets what stage 1 left
    (at least one evaluation, so that it reports ``time_limit`` with its best iterate).
    """
    problem = build_problem(db, spec)
    x = problem.initial[None].clone()
    stages = []
    deadline = time.perf_counter() + spec.solver.time_limit_s
    for stage in (1, 2) if spec.solver.two_stages else (2,):
        options = OptimizerOptions(
            max_iterations=spec.solver.max_iterations,
            time_limit=max(deadline - time.perf_counter(), 1e-3),
            tolerance_feasibility=spec.solver.feasibility_tolerance,
            tolerance_stationarity=spec.solver.optimality_tolerance,
            scale_constraints=False,
            should_stop=should_stop,
        )
        report_stage = None if callback is None else _stage_callback(callback, stage)
        # Stage 2 starts cold: stage 1's penalty, put on the new physics constraints
        # at once, made it diverge (declared infeasible in 31 s on a 3.5 s jump, where
        # a cold start reached 9.3e-4).
        result, report = solve_stage(problem, x, stage, options, report_stage)
        x = result.x.detach().clone()
        stages.append(report)
        if report.status == "cancelled":
            break
    with torch.no_grad():
        _, _, terms, _ = _Evaluator(problem, 2).evaluate(x)
    return SynthesisResult(
        spec=spec,
        motion=sample_motion(problem, x[0], spec.output_fps),
        stages=tuple(stages),
        terms={
            "torque": float(terms.torque[0]),
            "acceleration": float(terms.acceleration[0]),
            "prior": float(terms.prior[0]),
            "total": float(terms.total[0]),
        },
        unknowns=x[0],
        series=motion_series(problem, x[0]),
    )


def _stage_callback(
    callback: Callable[[Progress, int], None], stage: int
) -> Callable[[Progress], None]:
    return lambda progress: callback(progress, stage)


def synthesize(
    specs: list[JobSpec],
    db: MotionDatabase,
    callback: Callable[[JobProgress], None] | None = None,
    should_stop: Callable[[int], bool] | None = None,
) -> list[SynthesisResult]:
    """Solve the jobs, in order (each on its own structure for now; jobs of equal
    structure could share one batched solve, which the optimizer supports).

    ``callback`` gets a :class:`JobProgress` after every inner iteration of any job;
    ``should_stop(job)`` cancels that job's solve. A spec the database cannot serve
    raises ``ValueError`` (or :class:`~solver.bvh.BVHError`).
    """
    results = []
    for index, spec in enumerate(specs):
        stages = 2 if spec.solver.two_stages else 1
        on_progress = None if callback is None else _job_callback(callback, index, stages)
        stop = None if should_stop is None else _job_stop(should_stop, index)
        results.append(synthesize_one(spec, db, on_progress, stop))
    return results


def _job_callback(
    callback: Callable[[JobProgress], None], job: int, stages: int
) -> Callable[[Progress, int], None]:
    return lambda progress, stage: callback(JobProgress(job, stage, stages, progress))


def _job_stop(should_stop: Callable[[int], bool], job: int) -> Callable[[], bool]:
    return lambda: should_stop(job)
