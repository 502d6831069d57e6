"""Stage 2 of a job alone, from a saved stage 1: the stage that does not converge yet.

Run as ``python -m bench.stage2 [SPEC] [--stage1 FILE] [--iterations N] [--inner N]``
(``make bench-stage2``; SPEC defaults to ``examples/jump_forward_2s.json``). Stage 1 is
solved as ``lowdim synth`` solves it and saved to ``--stage1`` (default
``bench/results/stage1.pt``: its unknowns, multipliers and penalties; with ``--finish``
after its SQP finish, as ``lowdim synth`` leaves it), or read from there when the file
exists, so that two versions of stage 2 start from one point;
``--save FILE`` keeps stage 2's end the same way.
Prints and writes ``bench/results/stage2.json``: per stage status, iterations,
objective, largest violation, stationarity, wall time, the subproblems' ends and the
worst violation of every constraint family. One torch thread; times are wall-clock and vary with the
machine's load, iteration counts and values do not.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import asdict, replace
from pathlib import Path

import torch

from bench.common import RESULTS, single_thread_database, single_thread_machine, write_results
from schemas.spec import JobSpec
from solver.optimizer import MinimizeResult, OptimizerOptions, WarmStart
from solver.problem import Problem, build_problem, stack_problems
from solver.sqp import SQPOptions
from solver.stage import StageEvaluator
from solver.synthesis import (
    finish_job,
    solve_stage,
    stage_options,
    unknown_scale,
    worst_families,
)

DEFAULT_SPEC = Path(__file__).parent.parent / "examples" / "jump_forward_2s.json"


def summary(problem: Problem, stage: int, result: MinimizeResult, wall: float) -> dict[str, object]:
    """What one stage ended with, as JSON."""
    with torch.no_grad():
        cons = StageEvaluator(problem, stage).evaluate(result.x)[3]
    history = result.history[0] if result.history else ()
    return {
        "status": str(result.status[0]),
        "iterations": int(result.iterations[0]),
        "objective": float(result.fun[0]),
        "max_violation": float(result.max_violation[0]),
        "stationarity": float(result.stationarity[0]),
        "penalty": float(result.penalty[0]),
        "wall_s": round(wall, 1),
        "subproblems": [asdict(h) for h in history],
        "worst_families": worst_families(cons),
    }


def save_end(path: Path, report: dict[str, object], result: MinimizeResult) -> None:
    """A stage's end as ``{"summary", "x", "warm"}``: what :func:`stage_one` reads back
    and ``bench.kkt`` measures."""
    torch.save({"summary": report, "x": result.x.detach(), "warm": result.warm_start()}, path)


def stage_one(
    problem: Problem, path: Path, options: OptimizerOptions, finish: bool = False
) -> tuple[dict[str, object], torch.Tensor, WarmStart]:
    """Stage 1's end: read from ``path``, or solved (with ``finish``, then its SQP
    finish, taken where :func:`solver.synthesis.finish_job` says so) and saved there."""
    if path.exists():
        saved = torch.load(path, weights_only=False)
        return saved["summary"], saved["x"], saved["warm"]
    started = time.perf_counter()
    result = solve_stage(problem, 1, problem.initial.clone(), options)
    if finish:
        result = finished(problem, result, options)
    report = summary(problem, 1, result, time.perf_counter() - started)
    save_end(path, report, result)
    return report, result.x.detach(), result.warm_start()


def finished(problem: Problem, result: MinimizeResult, options: OptimizerOptions) -> MinimizeResult:
    """``result`` with stage 1's SQP finish in place of its unknowns where the finish's
    end is better; the multipliers stay the augmented Lagrangian's, as stage 2 gets
    them in :func:`solver.synthesis.solve_batch`."""
    scale = options.variable_scale
    solver = problem.spec.solver
    finish, end = finish_job(
        problem,
        1,
        result,
        0,
        scale if isinstance(scale, torch.Tensor) else None,
        SQPOptions(
            tolerance_stationarity=solver.optimality_tolerance,
            tolerance_feasibility=solver.feasibility_tolerance,
            max_iterations=solver.sqp_iterations,
            merit=solver.sqp_merit,
        ),
    )
    print(
        f"stage 1 finish: {finish.status} after {finish.iterations} iterations, "
        f"{finish.wall_time:.0f} s, stationarity {finish.stationarity:.3g}"
    )
    if end is None:
        return result

    def one(value: float) -> torch.Tensor:
        return torch.tensor([value], dtype=torch.float64)

    return replace(
        result,
        x=end[None],
        fun=one(finish.fun / float(result.objective_scale[0])),
        max_violation=one(finish.max_violation),
        stationarity=one(finish.stationarity),
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("spec", nargs="?", type=Path, default=DEFAULT_SPEC)
    parser.add_argument("--stage1", type=Path, default=RESULTS / "stage1.pt")
    parser.add_argument("--iterations", type=int, default=3000, help="stage 2's limit")
    parser.add_argument("--inner", type=int, default=None, help="iterations per subproblem")
    parser.add_argument("--save", type=Path, default=None, help="stage 2's end to this file")
    parser.add_argument(
        "--finish", action="store_true", help="stage 1 with its SQP finish, as lowdim synth"
    )
    args = parser.parse_args()
    db = single_thread_database()
    spec = JobSpec.model_validate_json(args.spec.read_text(encoding="utf-8"))
    problem = stack_problems([build_problem(db, spec)])
    scale = unknown_scale(problem) if spec.solver.scale_unknowns else None
    options = replace(stage_options(problem), variable_scale=scale, record_history=True)
    first, x, warm = stage_one(problem, args.stage1, options, args.finish)
    second_options = replace(
        options,
        max_iterations=args.iterations,
        max_inner_iterations=args.inner or options.max_inner_iterations,
    )
    started = time.perf_counter()
    result = solve_stage(problem, 2, x, second_options, warm)
    second = summary(problem, 2, result, time.perf_counter() - started)
    if args.save is not None:
        save_end(args.save, second, result)
    for stage, report in ((1, first), (2, second)):
        print(
            f"stage {stage}: {report['status']} after {report['iterations']} iterations, "
            f"{report['wall_s']} s, objective {report['objective']:.6g}, violation "
            f"{report['max_violation']:.3g}, stationarity {report['stationarity']:.3g}"
        )
    write_results(
        "stage2.json",
        {
            "spec": str(args.spec),
            "machine": single_thread_machine(),
            "stage1": first,
            "stage2": second,
            "options": {
                "iterations": args.iterations,
                "inner": second_options.max_inner_iterations,
            },
        },
    )


if __name__ == "__main__":
    main()
