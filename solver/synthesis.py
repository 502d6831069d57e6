"""Motion synthesis: a batch of job specs in, motions and their solve reports out.

The paper's Section 4 as a whole: build each job's low-dimensional problem
(:mod:`solver.problem`), minimize Equation 5 (:mod:`solver.objective`) under the
constraints of Section 4.3 (:mod:`solver.constraints`) with the batched optimizer, in
two stages as the paper found best: first without the aggregate-force constraints,
then with them, started from stage 1's motion. The optimizer works on the unknowns
divided by typical magnitudes from their curvature at the initial guess
(:func:`unknown_scale`), since the IK makes a few of them far stiffer than the rest.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
import torch
from torch import Tensor

from schemas.spec import JobSpec
from solver.constraints import Constraints
from solver.database import MotionDatabase
from solver.dynamics import dynamics_layout, momentum
from solver.feasibility import Conflict, problem_conflicts
from solver.motion import Motion
from solver.objective import (
    actuated_torques,
    evaluate_dynamics,
    objective_residuals,
    stance_ground,
)
from solver.optimizer import (
    BatchFunction,
    MinimizeResult,
    OptimizerOptions,
    Progress,
    Restriction,
    Status,
    WarmStart,
    minimize,
)
from solver.problem import (
    Problem,
    build_problem,
    lower_bounds,
    phase_bounds,
    split_unknowns,
    stack_problems,
    structure_key,
    trajectory,
    upper_bounds,
    with_times,
)
from solver.sqp import SQPIterate, SQPOptions, SQPResult, sl1qp
from solver.stage import StageEvaluator, StageLinearization
from solver.timing import nominal_times

# The augmented Lagrangian's first penalty on the (objective-scaled) problem. At the
# optimizer's default of 10 the multipliers of the lift-off constraints (reach, jump
# height) grow by too little per subproblem: stage 1 of the 2 s jump stalled at 3e-2
# violation after 2000 iterations; from 1e3 it was at 5e-4, from 1e4 feasible (5e-5)
# after 3000 but at a higher objective.
INITIAL_PENALTY = 1e3
# Reverse passes that estimate the curvature of each unknown (curvature_diagonal).
CURVATURE_PROBES = 16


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
    # The optimizer's first-order measure at its last subproblem's end (None: not run),
    # or the SQP finish's at its end.
    stationarity: float | None = None
    # Iterations of the SQP finish (solver.sqp) after the augmented Lagrangian's.
    sqp_iterations: int = 0


@dataclass(frozen=True)
class SynthesisResult:
    """A synthesized motion with how it was found."""

    spec: JobSpec
    motion: Motion
    stages: tuple[StageReport, ...]
    terms: dict[str, float]
    unknowns: Tensor
    series: MotionSeries
    conflicts: tuple[Conflict, ...] = ()
    basis_clips: tuple[str, ...] = ()
    basis_dims: int = 0
    durations: tuple[float, ...] = ()

    @property
    def converged(self) -> bool:
        return all(s.status == "converged" for s in self.stages)

    @property
    def solved_spec(self) -> JobSpec:
        """The spec with every phase's duration as solved (an open one's chosen value, to
        the microsecond): what the motion's contacts follow, for ``lowdim check``."""
        if not self.durations:
            return self.spec
        phases = [
            p.model_copy(update={"duration": round(d, 6)} if p.duration is None else {})
            for p, d in zip(self.spec.phases, self.durations, strict=True)
        ]
        return self.spec.model_copy(update={"phases": phases})


def worst_families(cons: Constraints, job: int = 0) -> dict[str, float]:
    """The largest violation of each constraint family of job ``job``."""
    worst: dict[str, float] = {}
    for values, families, sign in (
        (cons.eq, cons.eq_families, "eq"),
        (cons.ineq, cons.ineq_families, "ineq"),
    ):
        violation = values.abs() if sign == "eq" else values.clamp_min(0.0)
        for j, family in enumerate(families):
            worst[family] = max(worst.get(family, 0.0), float(violation[job, j]))
    return worst


def sample_motion(problem: Problem, x: Tensor, fps: float) -> Motion:
    """The solved motion at ``fps``: splines and IK evaluated at the output frames (at
    the nominal times whose physical times they are, under open durations)."""
    durations = solved_durations(problem, x)
    total = float(durations.sum())
    count = round(total * fps) + 1
    frames = np.linspace(0.0, total, count)
    if problem.open_phases:
        frames = nominal_times(frames, phase_bounds(problem.spec), durations)
    # Lift-off and touchdown are sampled too: the flights' parabolas start from them.
    times, index = np.unique(
        np.concatenate((frames, problem.flight_window.flatten().numpy())), return_inverse=True
    )
    output = with_times(problem, times)
    with torch.no_grad():
        q = trajectory(output, x[None], conserve_momentum=True).q[
            0, torch.from_numpy(index[:count])
        ]
    return Motion(skeleton=problem.skeleton, channels=q.numpy(), frame_time=total / (count - 1))


def solved_durations(problem: Problem, x: Tensor) -> np.ndarray:
    """``(P,)`` seconds of every phase under unknowns ``x (N,)``."""
    with torch.no_grad():
        return split_unknowns(problem, x[None]).durations[0].numpy()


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
        motion = trajectory(problem, x[None], conserve_momentum=True)
        dynamics = evaluate_dynamics(problem, motion)
        times = motion.timing.times[0]
        k = dynamics.kinematics
        com = momentum(problem.body, k).com
        split = stance_ground(problem, dynamics, motion.pitch).wrenches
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
        times=times.numpy(),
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
    2; ``stages`` is how many the solve has), and the optimizer's
    :class:`~solver.optimizer.Progress`."""

    job: int
    stage: int
    stages: int
    progress: Progress


def _finite_or_none(value: float) -> float | None:
    """JSON has no infinity: a stage that ended no subproblem has no stationarity."""
    return value if math.isfinite(value) else None


def _status_name(code: object) -> str:
    return str(code.value if hasattr(code, "value") else code)


class _Stops:
    """The optimizer's ``should_stop`` for a batch: each job's own cancellation and
    wall-clock deadline; remembers which jobs were cancelled (the others that stopped
    ran out of time)."""

    def __init__(self, problems: list[Problem], should_stop: Callable[[int], bool] | None) -> None:
        started = time.perf_counter()
        self.deadlines = [started + p.spec.solver.time_limit_s for p in problems]
        self.should_stop = should_stop
        self.cancelled = [False] * len(problems)

    def __call__(self) -> Tensor:
        now = time.perf_counter()
        for job in range(len(self.cancelled)):
            if not self.cancelled[job] and self.should_stop is not None:
                self.cancelled[job] = bool(self.should_stop(job))
        return torch.tensor(
            [c or now >= d for c, d in zip(self.cancelled, self.deadlines, strict=True)]
        )

    def status(self, job: int, status: str) -> str:
        """``cancelled`` by the optimizer means out of time unless the job was cancelled."""
        return "time_limit" if status == "cancelled" and not self.cancelled[job] else status


def curvature_diagonal(problem: Problem, probes: int = CURVATURE_PROBES) -> Tensor:
    """``(B', N)``: the diagonal of the objective's Gauss-Newton Hessian ``2 J^T J`` at
    the initial guess (``J``: the Jacobian of :func:`solver.objective.objective_residuals`),
    estimated from ``probes`` reverse passes: for a random sign vector ``u``,
    ``E[(J^T u)_j^2] = sum_i J_ij^2`` (Bekas, Kokiopoulou & Saad 2007). The draws are the
    same for every job, so a job gets the same estimate alone and in a batch."""
    x = problem.initial.clone().requires_grad_(True)
    motion = trajectory(problem, x)
    residuals = objective_residuals(problem, motion, evaluate_dynamics(problem, motion))
    generator = torch.Generator().manual_seed(0)
    total = torch.zeros_like(x)
    for k in range(probes):
        signs = torch.randint(0, 2, (residuals.shape[1],), generator=generator) * 2 - 1
        cotangent = signs.to(residuals.dtype).expand_as(residuals)
        (column,) = torch.autograd.grad(residuals, x, cotangent, retain_graph=k + 1 < probes)
        total = total + column * column
    return 2.0 * total.detach() / probes


def unknown_scale(problem: Problem) -> Tensor:
    """``(B', N)`` typical magnitudes of the unknowns for the optimizer
    (``OptimizerOptions.variable_scale``): ``sqrt(median c / c_j)`` for the unknowns
    whose curvature ``c_j`` (:func:`curvature_diagonal`) is above the job's median, 1
    for the rest, so that no unknown is much stiffer than the typical one.

    Why: through the legs' IK the root's control points near a stance on nearly straight
    knees move the knee angles 17 rad per metre, and the squared accelerations make
    them the stiffest unknowns by far: on the 2 s jump the stage-1 Hessian's largest
    eigenvalue, 1.5e5 (the shins' accelerations at the start), is 1e4 times its median
    |eigenvalue|; with these scales (the exact diagonal there) 19 times.
    """
    curvature = curvature_diagonal(problem).clamp_min(1e-300)
    reference = curvature.median(dim=1, keepdim=True).values
    return (reference / curvature).sqrt().clamp(max=1.0)


def quasi_newton_memory(problem: Problem) -> int:
    """The curvature pairs the optimizer keeps: the spec's ``solver.memory``, or by
    default one per unknown for L-BFGS (the optimizer's 10 for the Newton solvers).

    The subproblems are stiff (the objective's Gauss-Newton Hessian spans seven orders
    of magnitude at a 2 s jump's initial guess), and ten pairs model too little of that
    curvature: the 2 s jump's stage 1 ended its 3000 iterations at a projected gradient
    of 0.19 with 10 pairs and converged (6.5e-5) after 2869 with 300 (224 unknowns)."""
    solver = problem.spec.solver
    if solver.memory is not None:
        return solver.memory
    if solver.inner_solver != "lbfgs":
        # The Newton solvers' preconditioner is formed in compact form, whose
        # triangular inverse takes m^2 / 2 small steps per Newton step.
        return OptimizerOptions().memory
    return problem.num_unknowns


def stage_options(problem: Problem) -> OptimizerOptions:
    """The optimizer's options for either stage of ``problem``'s jobs, from its spec's
    solver options (shared by the batch: they are part of the structure key)."""
    solver = problem.spec.solver
    return OptimizerOptions(
        max_iterations=solver.max_iterations,
        tolerance_feasibility=solver.feasibility_tolerance,
        tolerance_stationarity=solver.optimality_tolerance,
        scale_constraints=False,
        initial_penalty=INITIAL_PENALTY,
        inner_solver=solver.inner_solver,
        max_cg_iterations=solver.max_cg_iterations,
        memory=quasi_newton_memory(problem),
        penalty_per_row=solver.penalty_per_row,
    )


def solve_stage(
    problem: Problem,
    stage: int,
    x: Tensor,
    options: OptimizerOptions,
    warm: WarmStart | None = None,
    callback: Callable[[Progress], None] | None = None,
    restrict: Restriction | None = None,
) -> MinimizeResult:
    """One stage (1 or 2) of ``problem``'s jobs from unknowns ``x (B, N)``: the
    optimizer on the stage's objective and constraints within the unknowns' bounds."""
    evaluator = StageEvaluator(problem, stage)
    return minimize(
        evaluator.fun,
        x,
        lower=lower_bounds(problem),
        upper=upper_bounds(problem),
        eq=evaluator.eq,
        ineq=evaluator.ineq,
        options=options,
        callback=callback,
        warm_start=warm,
        restrict=restrict,
    )


def solve_batch(
    problems: list[Problem],
    callback: Callable[[JobProgress], None] | None = None,
    should_stop: Callable[[int], bool] | None = None,
) -> list[SynthesisResult]:
    """Solve jobs of one structure (:func:`~solver.problem.structure_key`) as one
    batch: one optimizer run per stage over ``x (B, N)``, each job with its own
    multipliers, penalty, line search, status, deadline (its spec's ``time_limit_s``
    for the whole solve) and cancellation (``should_stop(job)``).

    Two stages as Section 4.3, the second started from the first's motion, multipliers
    and penalty. ``callback`` gets a :class:`JobProgress` after every inner
    iteration of every job.
    """
    stack = stack_problems(problems)
    solver = problems[0].spec.solver
    stages = (1, 2) if solver.two_stages else (2,)
    stops = _Stops(problems, should_stop)
    x = stack.initial.clone()
    scale = unknown_scale(stack) if solver.scale_unknowns else None
    warm: WarmStart | None = None
    reports: list[list[StageReport]] = [[] for _ in problems]
    for stage in stages:
        options = replace(stage_options(stack), variable_scale=scale, should_stop=stops)
        on_progress = None if callback is None else _progress_callback(callback, stage, stages)
        started = time.perf_counter()
        # Stage 2 starts from stage 1's multipliers and penalty (its constraints come
        # first in stage 2's): on the 2 s jump, 3000 iterations reached 2.3e-3 so and
        # 2.7e-2 from a cold start. (Before the heel lift, stage 1 ended far from
        # feasible and this warm start diverged.)
        result = solve_stage(
            stack, stage, x, options, warm, on_progress, _restriction(problems, stage)
        )
        warm = result.warm_start()
        x = result.x.detach().clone()
        # Every stage: on the 2 s jump, stage 1's finish converged in 2 iterations (26 s)
        # from the end of its 3000 augmented-Lagrangian iterations (stationarity 1.6e-4).
        finishes = _finish_stage(problems, stage, result, x, scale, stops, on_progress)
        wall = time.perf_counter() - started
        with torch.no_grad():
            _, _, terms, cons = StageEvaluator(stack, stage).evaluate(x)
        for job, report in enumerate(reports):
            if report and report[-1].status == "cancelled":
                continue  # cancelled in stage 1: no stage 2 to report
            status = stops.status(job, _status_name(result.status[job]))
            stationarity = _finite_or_none(float(result.stationarity[job]))
            sqp_iterations = 0
            if job in finishes:
                finish, taken = finishes[job]
                sqp_iterations = finish.iterations
                if taken:
                    status = stops.status(job, _status_name(finish.status))
                    stationarity = finish.stationarity
            worst = worst_families(cons, job)
            report.append(
                StageReport(
                    stage=stage,
                    status=status,
                    iterations=int(result.iterations[job]),
                    objective=float(terms.total[job]),
                    max_violation=max(worst.values(), default=0.0),
                    wall_time=wall,
                    worst_families=worst,
                    stationarity=stationarity,
                    sqp_iterations=sqp_iterations,
                )
            )
        if all(stops.cancelled):
            break
    return [
        job_result(problem, x[job], tuple(reports[job])) for job, problem in enumerate(problems)
    ]


def _finish_stage(
    problems: list[Problem],
    stage: int,
    result: MinimizeResult,
    x: Tensor,
    scale: Tensor | None,
    stops: _Stops,
    on_progress: Callable[[Progress], None] | None,
) -> dict[int, tuple[SQPResult, bool]]:
    """The SQP finish (:func:`solver.sqp.sl1qp`) of every job the augmented Lagrangian
    left at its iteration limit within its spec's ``sqp_start_violation`` (not out of
    time: the finish has the job's deadline too), one job at a time;
    each job's end replaces its row of ``x (B, N)`` when it is better (feasible before
    infeasible, then the lower objective). Returns, per job it ran for, its result and
    whether it was taken."""
    finishes: dict[int, tuple[SQPResult, bool]] = {}
    for job, problem in enumerate(problems):
        solver = problem.spec.solver
        if (
            solver.sqp_iterations == 0
            or result.status[job] is not Status.MAX_ITERATIONS
            or float(result.max_violation[job]) > solver.sqp_start_violation
            or bool(stops()[job])
        ):
            continue
        finish, end = finish_job(
            problem,
            stage,
            result,
            job,
            scale,
            _job_options(problem, stops, job),
            None if on_progress is None else _sqp_progress(on_progress, job, result),
        )
        taken = end is not None
        if end is not None:
            x[job] = end
        finishes[job] = (finish, taken)
    return finishes


def finish_job(
    problem: Problem,
    stage: int,
    result: MinimizeResult,
    job: int,
    scale: Tensor | None,
    options: SQPOptions,
    callback: Callable[[SQPIterate], None] | None = None,
) -> tuple[SQPResult, Tensor | None]:
    """The SQP finish of job ``job`` of an augmented-Lagrangian ``result`` (its unknowns,
    multipliers and objective scale; ``scale (B, N)`` the optimizer's variable scale, or
    None), and its end as unknowns ``(N,)`` where :func:`_better_end` says it beats the
    augmented Lagrangian's, else None."""
    x = result.x[job].detach()
    job_scale = torch.ones_like(x) if scale is None else scale[job % scale.shape[0]]
    finish = finish_stage(
        problem,
        stage,
        x,
        job_scale,
        float(result.objective_scale[job]),
        (result.multipliers_eq[job], result.multipliers_ineq[job]),
        options,
        callback,
    )
    better = _better_end(
        finish,
        float(result.fun[job]),
        float(result.max_violation[job]),
        problem.spec.solver.feasibility_tolerance,
        float(result.objective_scale[job]),
    )
    return finish, torch.from_numpy(finish.x * job_scale.numpy()) if better else None


def _job_options(problem: Problem, stops: _Stops, job: int) -> SQPOptions:
    solver = problem.spec.solver
    return SQPOptions(
        tolerance_stationarity=solver.optimality_tolerance,
        tolerance_feasibility=solver.feasibility_tolerance,
        max_iterations=solver.sqp_iterations,
        time_limit=max(stops.deadlines[job] - time.perf_counter(), 1e-3),
        should_stop=lambda: bool(stops()[job]),
        merit=solver.sqp_merit,
    )


def _better_end(
    finish: SQPResult, fun: float, violation: float, tolerance: float, f_scale: float
) -> bool:
    """Whether the SQP's end beats the augmented Lagrangian's (``fun``, ``violation``):
    converged, or feasible where that was not, or as feasible with a lower objective."""
    if finish.status is Status.CONVERGED:
        return True
    feasible, was_feasible = finish.max_violation <= tolerance, violation <= tolerance
    if feasible != was_feasible:
        return feasible
    if feasible:
        return finish.fun / f_scale < fun
    return finish.max_violation < violation


def _sqp_progress(
    on_progress: Callable[[Progress], None], job: int, result: MinimizeResult
) -> Callable[[SQPIterate], None]:
    """The optimizer's progress events for the SQP's iterations, counted on from its
    inner iterations."""
    done = int(result.iterations[job])
    outer = int(result.outer_iterations[job]) + 1
    f_scale = float(result.objective_scale[job])

    def report(it: SQPIterate) -> None:
        on_progress(
            Progress(
                job,
                outer,
                it.iteration,
                done + it.iteration,
                it.objective / f_scale,
                it.max_violation,
                it.step,
            )
        )

    return report


def finish_stage(
    problem: Problem,
    stage: int,
    x: Tensor,
    scale: Tensor,
    f_scale: float,
    multipliers: tuple[Tensor, Tensor],
    options: SQPOptions,
    callback: Callable[[SQPIterate], None] | None = None,
) -> SQPResult:
    """The SQP finish of one job's stage from its unknowns ``x (N,)``, in the
    optimizer's units (``scale (N,)`` its variable scale, ``f_scale`` its objective
    scale; ``multipliers``: its estimates ``(m_E,)``, ``(m_I,)`` for the unscaled
    objective, which give the first quadratic model the Lagrangian's Hessian there).
    The result's ``x`` is in the scaled unknowns ``z = x / scale``."""
    linearization = StageLinearization(problem, stage, scale, f_scale)
    z = np.clip((x / scale).detach().numpy(), linearization.lower, linearization.upper)
    lam, mu = (m.detach().numpy() * f_scale for m in multipliers)
    return sl1qp(
        linearization.linearize,
        linearization.values,
        z,
        linearization.lower,
        linearization.upper,
        options,
        lagrangian_hessian=linearization.lagrangian_hessian,
        multipliers=(lam, mu),
        hessian_update=problem.spec.solver.sqp_hessian,
        callback=callback,
    )


def _restriction(problems: list[Problem], stage: int) -> Restriction:
    """The stage's functions for some of the jobs, so that jobs that finished leave the
    batch (:func:`solver.optimizer.minimize`'s ``restrict``)."""

    def restrict(rows: Tensor) -> tuple[BatchFunction, BatchFunction, BatchFunction]:
        evaluator = StageEvaluator(stack_problems([problems[i] for i in rows.tolist()]), stage)
        return evaluator.fun, evaluator.eq, evaluator.ineq

    return restrict


def _progress_callback(
    callback: Callable[[JobProgress], None], stage: int, stages: tuple[int, ...]
) -> Callable[[Progress], None]:
    return lambda p: callback(JobProgress(p.problem, stage, len(stages), p))


def unsolved_result(problem: Problem, conflicts: tuple[Conflict, ...]) -> SynthesisResult:
    """The result of a job not optimized for its ``conflicts``: every stage
    ``infeasible`` after 0 iterations, the motion of the initial guess."""
    x = problem.initial[0]
    stages = []
    for stage in (1, 2) if problem.spec.solver.two_stages else (2,):
        with torch.no_grad():
            _, _, terms, cons = StageEvaluator(problem, stage).evaluate(x[None])
        worst = worst_families(cons)
        stages.append(
            StageReport(
                stage=stage,
                status="infeasible",
                iterations=0,
                objective=float(terms.total[0]),
                max_violation=max(worst.values(), default=0.0),
                wall_time=0.0,
                worst_families=worst,
            )
        )
    return replace(job_result(problem, x, tuple(stages)), conflicts=conflicts)


def job_result(problem: Problem, x: Tensor, stages: tuple[StageReport, ...]) -> SynthesisResult:
    """A job's result from its own problem and its unknowns ``(N,)``."""
    with torch.no_grad():
        _, _, terms, _ = StageEvaluator(problem, 2).evaluate(x[None])
    return SynthesisResult(
        spec=problem.spec,
        motion=sample_motion(problem, x, problem.spec.output_fps),
        stages=stages,
        terms={
            "torque": float(terms.torque[0]),
            "acceleration": float(terms.acceleration[0]),
            "prior": float(terms.prior[0]),
            "total": float(terms.total[0]),
        },
        unknowns=x,
        series=motion_series(problem, x),
        basis_clips=tuple(problem.basis.clips),
        basis_dims=problem.basis.d,
        durations=tuple(float(d) for d in solved_durations(problem, x)),
    )


def synthesize(
    specs: list[JobSpec],
    db: MotionDatabase,
    callback: Callable[[JobProgress], None] | None = None,
    should_stop: Callable[[int], bool] | None = None,
) -> list[SynthesisResult]:
    """Solve the jobs: those of one structure (:func:`~solver.problem.structure_key`)
    together in one batch (:func:`solve_batch`), the groups one after another.

    ``callback`` gets a :class:`JobProgress` (``job``: the index in ``specs``) after
    every inner iteration; ``should_stop(job)`` cancels that job. A spec the database
    cannot serve raises ``ValueError`` (or :class:`~solver.bvh.BVHError`); one that asks
    what no body can do (:mod:`solver.feasibility`) is not optimized: its stages end
    ``infeasible`` at the initial guess, with its conflicts.
    """
    problems = [build_problem(db, spec) for spec in specs]
    results: dict[int, SynthesisResult] = {}
    groups: dict[str, list[int]] = {}
    for index, spec in enumerate(specs):
        conflicts = problem_conflicts(problems[index])
        if conflicts:
            results[index] = unsolved_result(problems[index], conflicts)
        else:
            groups.setdefault(structure_key(spec), []).append(index)
    for indices in groups.values():
        solved = solve_batch(
            [problems[i] for i in indices],
            None if callback is None else _renumbered(callback, indices),
            None if should_stop is None else _renumbered_stop(should_stop, indices),
        )
        results.update(zip(indices, solved, strict=True))
    return [results[i] for i in range(len(specs))]


def _renumbered_stop(
    should_stop: Callable[[int], bool], indices: list[int]
) -> Callable[[int], bool]:
    return lambda job: should_stop(indices[job])


def _renumbered(
    callback: Callable[[JobProgress], None], indices: list[int]
) -> Callable[[JobProgress], None]:
    return lambda p: callback(replace(p, job=indices[p.job]))
