"""The SQP finish from a saved stage end: how far it takes a point the augmented
Lagrangian left.

Run as ``python -m bench.sqp STAGE1.pt [END.pt] [--stage 1|2] [--iterations N]
[--hessian exact|bfgs] [--flat] [--merit l1|augmented] [SPEC]`` (``--flat``: without
the steps carried along the face by the true Hessian; ``--merit``: how steps are kept,
``SQPOptions.merit``; files from ``make bench-stage2``'s ``--stage1`` and
``--save``; without END, stage 2 starts at stage 1's end and stage 1 at stage 1's end
too). Runs :func:`solver.synthesis.finish_stage` (Sl1QP, :mod:`solver.sqp`) with the
saved multipliers and prints one line per iteration: objective (unscaled), largest
violation, stationarity, step, trust radius, penalty, the Hessian's added ``sigma``,
the programs the step solved, its decrease ratio (and ``curved`` where the step was
carried along its face), seconds. One torch thread.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from bench.common import single_thread_database
from bench.stage2 import DEFAULT_SPEC
from schemas.spec import JobSpec
from solver.problem import build_problem, stack_problems
from solver.sqp import SQPIterate, SQPOptions
from solver.synthesis import finish_stage, unknown_scale


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("stage1", type=Path, help="stage 1's end")
    parser.add_argument("end", nargs="?", type=Path, default=None, help="the end to finish")
    parser.add_argument("spec", nargs="?", type=Path, default=DEFAULT_SPEC)
    parser.add_argument("--stage", type=int, choices=(1, 2), default=2)
    parser.add_argument("--iterations", type=int, default=60)
    parser.add_argument("--hessian", choices=("exact", "bfgs"), default="exact")
    parser.add_argument(
        "--flat", action="store_true", help="without the steps carried by the true Hessian"
    )
    parser.add_argument(
        "--merit", choices=("l1", "augmented"), default=None, help="default: the spec's sqp_merit"
    )
    args = parser.parse_args()
    db = single_thread_database()
    spec = JobSpec.model_validate_json(args.spec.read_text(encoding="utf-8"))
    spec = spec.model_copy(
        update={"solver": spec.solver.model_copy(update={"sqp_hessian": args.hessian})}
    )
    problem = stack_problems([build_problem(db, spec)])
    saved = torch.load(args.end or args.stage1, weights_only=False)
    warm = saved["warm"]
    # The optimizer keeps its penalty scaled and the warm start's unscaled: their ratio
    # is its objective scale.
    f_scale = float(saved["summary"]["penalty"] / warm.penalty[0])
    started = time.perf_counter()

    def report(it: SQPIterate) -> None:
        print(
            f"{it.iteration:3d} objective {it.objective / f_scale:10.4f} violation "
            f"{it.max_violation:9.3g} stationarity {it.stationarity:9.3g} step {it.step:8.3g} "
            f"radius {it.radius:8.3g} penalty {it.penalty:8.3g} sigma {it.sigma:8.3g} "
            f"programs {it.programs:2d} ratio {it.ratio:6.3f}{' curved' if it.curved else ''} "
            f"{time.perf_counter() - started:6.0f} s",
            flush=True,
        )

    result = finish_stage(
        problem,
        args.stage,
        saved["x"][0],
        unknown_scale(problem)[0],
        f_scale,
        (warm.multipliers_eq[0], warm.multipliers_ineq[0]),
        SQPOptions(
            tolerance_stationarity=spec.solver.optimality_tolerance,
            tolerance_feasibility=spec.solver.feasibility_tolerance,
            max_iterations=args.iterations,
            curved_steps=not args.flat,
            merit=args.merit or spec.solver.sqp_merit,
        ),
        report,
    )
    print(
        f"{result.status}: {result.iterations} iterations, {result.wall_time:.0f} s, "
        f"objective {result.fun / f_scale:.6g}, violation {result.max_violation:.3g}, "
        f"stationarity {result.stationarity:.3g}"
    )


if __name__ == "__main__":
    main()
