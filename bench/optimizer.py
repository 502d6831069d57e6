"""The batched augmented-Lagrangian optimizer on a problem the size of a motion job.

Run as ``python -m bench.optimizer`` (``make bench-optimizer``). Prints two tables and
writes ``bench/results/optimizer.json``:

1. batched against sequential: the first ``B`` of 32 random problems (B = 1, 4, 16, 32)
   solved in one batch, against the same problems solved one after another; the ratio of
   wall times (best of two runs each) is what batching buys. Batched twice: every problem
   evaluated to the end, and compacted (finished problems leave the batch through
   ``minimize``'s ``restrict``; the same results bit for bit, checked); for the L-BFGS
   and the truncated-Newton inner solvers.
2. against IPOPT (cyipopt, limited-memory Hessian, the same torch gradients and exact
   constraint Jacobians by ``torch.func.jacfwd`` with the problem's sparsity): wall time
   until an iterate is within 1e-6 (relative) of the best objective any solver found
   with a violation below 1e-6, read from each solver's per-iteration callback (the
   best of two runs each), for
   every inner solver of lowdim's (the Newton ones use exact Hessian-vector products of
   the augmented Lagrangian, which IPOPT's limited-memory mode does not have).

The problem (generic, not motion): ``x`` holds a cubic B-spline's 50 control points in
10 dimensions (500 unknowns), sampled at 100 frames ``q_t``. Nonlinear least squares
``1/2 sum |M q_t + 0.1 sin q_t - target_t|^2 + sum |q_{t+1} - 2 q_t + q_{t-1}|^2`` under
2 equalities and 8 inequalities per frame (1000 constraints), nonlinear in ``q_t``,
``-3 <= x <= 3``. Each problem of a batch draws its own data (seeded per problem, so the
first ``B`` problems are the same for every ``B``); a random spline is feasible with slack.
Times are wall-clock on this machine and vary with its load; the ratios are what to
compare across machines. Table 1 times every way of solving (one after another, one
batch, compacted) with one and with two torch threads and takes each way's faster
(the tensors of one problem are too small for a second thread, which slows the
sequential solves, while a batch of 32 gains from it on two cores); table 2 runs on one
thread.
"""

from __future__ import annotations

import json
import math
import os
import platform
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
from numpy.typing import NDArray
from scipy.interpolate import BSpline
from torch import Tensor

from solver import MinimizeResult, OptimizerOptions, Progress, minimize
from solver.optimizer import INNER_SOLVERS

RESULTS = Path(__file__).parent / "results"
Function = Callable[[Tensor], Tensor]
Array = NDArray[np.float64]
CONTROL_POINTS, DIMS, FRAMES = 50, 10, 100
EQ_PER_FRAME, INEQ_PER_FRAME = 2, 8
BATCHES = (1, 4, 16, 32)
BATCHED_SOLVERS = ("lbfgs", "newton-cg")
IPOPT_PROBLEMS = 3
REPEATS = 2
THREADS = (1, 2)
TOLERANCE = 1e-6
BOUND = 3.0


def spline_basis() -> Tensor:
    """``(FRAMES, CONTROL_POINTS)`` clamped uniform cubic B-spline design matrix."""
    degree = 3
    inner = np.linspace(0.0, 1.0, CONTROL_POINTS - degree + 1)
    knots = np.concatenate([[0.0] * degree, inner, [1.0] * degree])
    t = np.linspace(0.0, 1.0, FRAMES)
    return torch.tensor(BSpline.design_matrix(t, knots, degree).toarray())


@dataclass(frozen=True)
class SplineProblems:
    """A batch of problems: basis ``(T, K)``; per problem target ``(B, T, D)``, mix
    ``(B, D, D)``, equality rows ``(B, T, 2, D)`` and right-hand sides ``(B, T, 2)``,
    inequality rows ``(B, T, 8, D)`` and right-hand sides ``(B, T, 8)``."""

    basis: Tensor
    target: Tensor
    mix: Tensor
    eq_rows: Tensor
    eq_rhs: Tensor
    ineq_rows: Tensor
    ineq_rhs: Tensor

    def frames(self, x: Tensor) -> Tensor:
        """``x: (B, K * D) -> q: (B, T, D)``, the spline at the frames."""
        return self.basis @ x.reshape(x.shape[0], CONTROL_POINTS, DIMS)

    def eq_map(self, q: Tensor) -> Tensor:
        lin = torch.einsum("btjd,btd->btj", self.eq_rows, q)
        return (
            lin
            + 0.3 * torch.sin(lin)
            + 0.1 * q[..., :EQ_PER_FRAME] * q[..., EQ_PER_FRAME : 2 * EQ_PER_FRAME]
        )

    def ineq_map(self, q: Tensor) -> Tensor:
        lin = torch.einsum("btjd,btd->btj", self.ineq_rows, q)
        return lin + 0.2 * lin**2

    def objective(self, x: Tensor) -> Tensor:
        q = self.frames(x)
        residual = q @ self.mix.transpose(1, 2) + 0.1 * torch.sin(q) - self.target
        acceleration = q[:, 2:] - 2 * q[:, 1:-1] + q[:, :-2]
        return 0.5 * (residual**2).sum((1, 2)) + (acceleration**2).sum((1, 2))

    def eq(self, x: Tensor) -> Tensor:
        return (self.eq_map(self.frames(x)) - self.eq_rhs).flatten(1)

    def ineq(self, x: Tensor) -> Tensor:
        return (self.ineq_map(self.frames(x)) - self.ineq_rhs).flatten(1)

    def take(self, rows: slice | Tensor) -> SplineProblems:
        """The problems ``rows`` of the batch (a slice or an index tensor)."""
        return SplineProblems(
            self.basis,
            self.target[rows],
            self.mix[rows],
            self.eq_rows[rows],
            self.eq_rhs[rows],
            self.ineq_rows[rows],
            self.ineq_rhs[rows],
        )


def make_problems(batch: int, seed: int = 0) -> SplineProblems:
    """``batch`` problems, problem ``b`` drawn from seed ``seed + b``."""
    basis = spline_basis()
    parts: list[dict[str, Tensor]] = []
    for b in range(batch):
        g = torch.Generator().manual_seed(seed + b)

        def randn(*shape: int, g: torch.Generator = g) -> Tensor:
            return torch.randn(*shape, generator=g, dtype=torch.float64)

        q = basis @ (0.5 * randn(CONTROL_POINTS, DIMS))
        part = {
            "target": q + 0.3 * randn(FRAMES, DIMS),
            "mix": torch.eye(DIMS, dtype=torch.float64) + 0.2 * randn(DIMS, DIMS),
            "eq_rows": randn(FRAMES, EQ_PER_FRAME, DIMS) / math.sqrt(DIMS),
            "ineq_rows": randn(FRAMES, INEQ_PER_FRAME, DIMS) / math.sqrt(DIMS),
        }
        slack = 0.2 + 0.8 * torch.rand(FRAMES, INEQ_PER_FRAME, generator=g, dtype=torch.float64)
        blank = SplineProblems(
            basis,
            part["target"][None],
            part["mix"][None],
            part["eq_rows"][None],
            torch.zeros(1, FRAMES, EQ_PER_FRAME, dtype=torch.float64),
            part["ineq_rows"][None],
            torch.zeros(1, FRAMES, INEQ_PER_FRAME, dtype=torch.float64),
        )
        part["eq_rhs"] = blank.eq_map(q[None])[0]
        part["ineq_rhs"] = blank.ineq_map(q[None])[0] + slack
        parts.append(part)
    stacked = {k: torch.stack([p[k] for p in parts]) for k in parts[0]}
    return SplineProblems(basis=basis, **stacked)


def solve(
    problems: SplineProblems,
    options: OptimizerOptions,
    callback: Callable[[Progress], None] | None = None,
    compact: bool = False,
) -> MinimizeResult:
    """Every problem of the batch from ``x = 0``; with ``compact``, finished problems
    leave the batch (``minimize``'s ``restrict``)."""
    B = problems.target.shape[0]

    def restrict(rows: Tensor) -> tuple[Function, Function | None, Function | None]:
        part = problems.take(rows)
        return part.objective, part.eq, part.ineq

    return minimize(
        problems.objective,
        torch.zeros(B, CONTROL_POINTS * DIMS, dtype=torch.float64),
        eq=problems.eq,
        ineq=problems.ineq,
        lower=-BOUND,
        upper=BOUND,
        options=options,
        callback=callback,
        restrict=restrict if compact else None,
    )


def timed(
    problems: SplineProblems, options: OptimizerOptions, compact: bool = False
) -> tuple[MinimizeResult, float]:
    """The solve and its best wall time of ``REPEATS`` (solves are deterministic, so the
    repeats differ only in the machine's load)."""
    best = math.inf
    for _ in range(REPEATS):
        start = time.perf_counter()
        result = solve(problems, options, compact=compact)
        best = min(best, time.perf_counter() - start)
    return result, best


@dataclass(frozen=True)
class BatchRow:
    """The first ``B`` problems batched against the same solved one after another, by
    one inner solver."""

    inner_solver: str
    B: int
    sequential_s: float
    batched_s: float
    speedup: float
    compacted_s: float
    compacted_speedup: float
    sequential_threads: int
    batched_threads: int
    compacted_threads: int
    compacted_same_as_batched: bool
    batched_evaluations: int
    sequential_evaluations: int
    iterations_mean: float
    iterations_max: int
    converged: int
    max_abs_x_difference_vs_sequential: float
    same_statuses: bool


def bench_options(tolerance: float) -> OptimizerOptions:
    """The benchmark's settings. Its constraint rows are normalized already, and scaling
    them costs one reverse pass per constraint (3 s for a batch of 32 here), so it is off
    for every solver run of this file."""
    return OptimizerOptions(
        tolerance_feasibility=tolerance, tolerance_stationarity=tolerance, scale_constraints=False
    )


@contextmanager
def torch_threads(count: int) -> Iterator[None]:
    """Run the block with ``count`` intra-op threads, then restore the previous count."""
    previous = torch.get_num_threads()
    torch.set_num_threads(count)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


@dataclass(frozen=True)
class ThreadRun:
    """One thread count's solves: each single problem's result and best wall time, and
    the batched and compacted solves of the first ``B`` problems for every ``B``."""

    threads: int
    singles: list[MinimizeResult]
    single_s: list[float]
    batched: dict[int, tuple[MinimizeResult, float]]
    compacted: dict[int, tuple[MinimizeResult, float]]


def thread_run(problems: SplineProblems, settings: OptimizerOptions, threads: int) -> ThreadRun:
    with torch_threads(threads):
        singles, single_s = [], []
        for b in range(max(BATCHES)):
            result, wall = timed(problems.take(slice(b, b + 1)), settings)
            singles.append(result)
            single_s.append(wall)
        batched = {B: timed(problems.take(slice(0, B)), settings) for B in BATCHES}
        compacted = {B: timed(problems.take(slice(0, B)), settings, compact=True) for B in BATCHES}
    return ThreadRun(threads, singles, single_s, batched, compacted)


def batching_table(problems: SplineProblems, inner_solver: str) -> list[BatchRow]:
    """Sequential and batched wall times for the first B problems, each way with the
    torch thread count of ``THREADS`` that served it best; the results are compared with
    the single solves of the same thread count."""
    settings = replace(bench_options(TOLERANCE), inner_solver=inner_solver)
    runs = [thread_run(problems, settings, threads) for threads in THREADS]
    rows = []
    for B in BATCHES:
        seq_run = min(runs, key=lambda run: sum(run.single_s[:B]))
        bat_run = min(runs, key=lambda run: run.batched[B][1])
        com_run = min(runs, key=lambda run: run.compacted[B][1])
        sequential = sum(seq_run.single_s[:B])
        wall, wall_compacted = bat_run.batched[B][1], com_run.compacted[B][1]
        reference = runs[0]
        batched = reference.batched[B][0]
        rows.append(
            BatchRow(
                inner_solver=inner_solver,
                B=B,
                sequential_s=sequential,
                batched_s=wall,
                speedup=sequential / wall,
                compacted_s=wall_compacted,
                compacted_speedup=sequential / wall_compacted,
                sequential_threads=seq_run.threads,
                batched_threads=bat_run.threads,
                compacted_threads=com_run.threads,
                compacted_same_as_batched=all(
                    bool(torch.equal(run.compacted[B][0].x, run.batched[B][0].x))
                    and run.compacted[B][0].status == run.batched[B][0].status
                    for run in runs
                ),
                batched_evaluations=batched.evaluations,
                sequential_evaluations=sum(r.evaluations for r in reference.singles[:B]),
                iterations_mean=float(batched.iterations.double().mean()),
                iterations_max=int(batched.iterations.max()),
                converged=sum(s == "converged" for s in batched.status),
                max_abs_x_difference_vs_sequential=max(
                    float(
                        (run.batched[B][0].x - torch.cat([r.x for r in run.singles[:B]]))
                        .abs()
                        .max()
                    )
                    for run in runs
                ),
                same_statuses=all(
                    list(run.batched[B][0].status) == [r.status[0] for r in run.singles[:B]]
                    for run in runs
                ),
            )
        )
    return rows


@dataclass(frozen=True)
class Trace:
    """Per iteration: wall seconds since the solve began, objective, max violation."""

    seconds: list[float]
    objective: list[float]
    violation: list[float]


def lowdim_trace(problem: SplineProblems, inner_solver: str) -> tuple[Trace, MinimizeResult]:
    seconds: list[float] = []
    objective: list[float] = []
    violation: list[float] = []
    start = time.perf_counter()

    def record(p: Progress) -> None:
        seconds.append(time.perf_counter() - start)
        objective.append(p.objective)
        violation.append(p.max_violation)

    options = replace(bench_options(1e-9), inner_solver=inner_solver)
    result = solve(problem, options, callback=record)
    return Trace(seconds, objective, violation), result


def ipopt_trace(problem: SplineProblems) -> tuple[Trace, float, float, int]:
    """IPOPT with the limited-memory Hessian; returns the trace, final objective, final
    violation and IPOPT's status."""
    import cyipopt

    n = CONTROL_POINTS * DIMS
    m_eq, m_ineq = FRAMES * EQ_PER_FRAME, FRAMES * INEQ_PER_FRAME

    def constraints(x: Tensor) -> Tensor:
        return torch.cat([problem.eq(x[None]), problem.ineq(x[None])], 1)[0]

    jacobian = torch.func.jacfwd(constraints)
    # Constraint (t, j) depends on the control points whose basis function is nonzero at t.
    support = problem.basis != 0
    rows_list, cols_list = [], []
    for offset, per_frame in ((0, EQ_PER_FRAME), (m_eq, INEQ_PER_FRAME)):
        for t in range(FRAMES):
            for k in support[t].nonzero().flatten().tolist():
                for j in range(per_frame):
                    for d in range(DIMS):
                        rows_list.append(offset + t * per_frame + j)
                        cols_list.append(k * DIMS + d)
    rows, cols = np.array(rows_list), np.array(cols_list)
    seconds: list[float] = []
    objective: list[float] = []
    violation: list[float] = []
    start = time.perf_counter()

    class Callbacks:
        def objective(self, x: Array) -> float:
            return float(problem.objective(torch.from_numpy(x)[None]))

        def gradient(self, x: Array) -> Array:
            t = torch.from_numpy(x.copy())[None].requires_grad_(True)
            (g,) = torch.autograd.grad(problem.objective(t).sum(), t)
            return g[0].numpy()

        def constraints(self, x: Array) -> Array:
            return constraints(torch.from_numpy(x)).numpy()

        def jacobianstructure(self) -> tuple[Array, Array]:
            return rows, cols

        def jacobian(self, x: Array) -> Array:
            values: Tensor = jacobian(torch.from_numpy(x.copy()))
            return values[rows, cols].numpy()

        def intermediate(
            self, _mode: int, _k: int, obj_value: float, inf_pr: float, *_: float
        ) -> bool:
            seconds.append(time.perf_counter() - start)
            objective.append(float(obj_value))
            violation.append(float(inf_pr))
            return True

    lower_c = np.concatenate([np.zeros(m_eq), np.full(m_ineq, -1e20)])
    nlp = cyipopt.Problem(
        n=n,
        m=m_eq + m_ineq,
        problem_obj=Callbacks(),
        lb=np.full(n, -BOUND),
        ub=np.full(n, BOUND),
        cl=lower_c,
        cu=np.zeros(m_eq + m_ineq),
    )
    for key, value in (
        ("hessian_approximation", "limited-memory"),
        ("tol", 1e-9),
        ("constr_viol_tol", 1e-9),
        ("print_level", 0),
        ("sb", "yes"),
    ):
        nlp.add_option(key, value)
    start = time.perf_counter()
    x, info = nlp.solve(np.zeros(n))
    xt = torch.from_numpy(x)[None]
    final_violation = max(
        float(problem.eq(xt).abs().max()), float(problem.ineq(xt).clamp_min(0).max())
    )
    return (
        Trace(seconds, objective, violation),
        float(info["obj_val"]),
        final_violation,
        int(info["status"]),
    )


def time_to_target(trace: Trace, best: float) -> float | None:
    """First time an iterate is within ``TOLERANCE`` (relative) of ``best`` with violation
    at most ``TOLERANCE``; None if never."""
    for t, f, v in zip(trace.seconds, trace.objective, trace.violation, strict=True):
        if v <= TOLERANCE and abs(f - best) <= TOLERANCE * max(1.0, abs(best)):
            return t
    return None


@dataclass(frozen=True)
class IpoptRow:
    """Time to the common target (None: never reached) for one problem and one inner
    solver of lowdim's."""

    problem: int
    inner_solver: str
    best_objective: float
    lowdim_final_objective: float
    ipopt_final_objective: float
    ipopt_status: int
    lowdim_iterations: int
    ipopt_iterations: int
    lowdim_s: float | None
    ipopt_s: float | None
    ratio: float | None


def best_time_to_target(traces: list[Trace], best: float) -> float | None:
    """The shortest time to the target over repeated runs of one deterministic solve
    (the runs differ only in the machine's load)."""
    times = [t for t in (time_to_target(trace, best) for trace in traces) if t is not None]
    return min(times) if times else None


def ipopt_table(problems: SplineProblems) -> list[IpoptRow]:
    """Each problem by IPOPT and by lowdim with each inner solver, ``REPEATS`` runs of
    each; the target is the best objective any of them reached feasibly."""
    rows = []
    for b in range(IPOPT_PROBLEMS):
        problem = problems.take(slice(b, b + 1))
        ours = {
            inner: [lowdim_trace(problem, inner) for _ in range(REPEATS)] for inner in INNER_SOLVERS
        }
        ipopt_runs = [ipopt_trace(problem) for _ in range(REPEATS)]
        _, f_ipopt, v_ipopt, status = ipopt_runs[0]
        candidates = [
            (float(runs[0][1].fun[0]), float(runs[0][1].max_violation[0])) for runs in ours.values()
        ] + [(f_ipopt, v_ipopt)]
        best = min(f for f, v in candidates if v <= TOLERANCE)
        t_theirs = best_time_to_target([run[0] for run in ipopt_runs], best)
        for inner, runs in ours.items():
            t_ours = best_time_to_target([trace for trace, _ in runs], best)
            trace, result = runs[0]
            rows.append(
                IpoptRow(
                    problem=b,
                    inner_solver=inner,
                    best_objective=best,
                    lowdim_final_objective=float(result.fun[0]),
                    ipopt_final_objective=f_ipopt,
                    ipopt_status=status,
                    lowdim_iterations=len(trace.seconds),
                    ipopt_iterations=len(ipopt_runs[0][0].seconds),
                    lowdim_s=t_ours,
                    ipopt_s=t_theirs,
                    ratio=None if t_ours is None or t_theirs is None else t_ours / t_theirs,
                )
            )
    return rows


def seconds(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f}"


def print_tables(batching: list[BatchRow], against: list[IpoptRow]) -> None:
    header = (
        "inner",
        "B",
        "sequential s",
        "batched s",
        "speed-up",
        "compacted s",
        "speed-up",
        "threads",
        "evals",
        "converged",
        "max |dx|",
    )
    print("".join(f"{h:>16}" for h in header))
    for row in batching:
        cells = (
            row.inner_solver,
            str(row.B),
            seconds(row.sequential_s),
            seconds(row.batched_s),
            f"{row.speedup:.1f}x",
            seconds(row.compacted_s),
            f"{row.compacted_speedup:.1f}x" + ("" if row.compacted_same_as_batched else " (!)"),
            f"{row.sequential_threads}/{row.batched_threads}/{row.compacted_threads}",
            str(row.batched_evaluations),
            f"{row.converged}/{row.B}",
            f"{row.max_abs_x_difference_vs_sequential:.1e}",
        )
        print("".join(f"{c:>16}" for c in cells))
    columns = (
        "problem",
        "inner",
        "lowdim s",
        "IPOPT s",
        "ratio",
        "lowdim its",
        "IPOPT its",
        "best f",
    )
    print("\n" + "".join(f"{h:>16}" for h in columns))
    for r in against:
        values = (
            str(r.problem),
            r.inner_solver,
            seconds(r.lowdim_s),
            seconds(r.ipopt_s),
            "-" if r.ratio is None else f"{r.ratio:.2f}",
            str(r.lowdim_iterations),
            str(r.ipopt_iterations),
            f"{r.best_objective:.6f}",
        )
        print("".join(f"{c:>16}" for c in values))
    largest = max(batching, key=lambda row: (row.B, row.inner_solver == "lbfgs"))
    per_problem = {r.problem: r.ipopt_s for r in against}
    ipopt_times = [t for t in per_problem.values() if t is not None]
    print(
        f"\nlowdim batched (B = {largest.B}, {largest.inner_solver}, own 1e-6 tolerances): "
        f"{largest.batched_s / largest.B:.2f} s per problem; IPOPT to the target: "
        f"{sum(ipopt_times) / max(1, len(ipopt_times)):.2f} s per problem (mean of the above)"
    )


def main() -> None:
    torch.set_num_threads(1)
    problems = make_problems(max(BATCHES))
    solve(problems.take(slice(0, 1)), OptimizerOptions(max_iterations=5))  # warm-up imports
    batching = [row for inner in BATCHED_SOLVERS for row in batching_table(problems, inner)]
    against = ipopt_table(problems)
    print_tables(batching, against)
    result = {
        "problem": {
            "unknowns": CONTROL_POINTS * DIMS,
            "equalities": FRAMES * EQ_PER_FRAME,
            "inequalities": FRAMES * INEQ_PER_FRAME,
            "tolerance": TOLERANCE,
        },
        "batched_vs_sequential": [asdict(row) for row in batching],
        "against_ipopt": [asdict(row) for row in against],
        "torch_threads": {"batched_vs_sequential": list(THREADS), "against_ipopt": 1},
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "torch": torch.__version__,
    }
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "optimizer.json").write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
