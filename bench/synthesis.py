"""Motion synthesis on a 2-second forward jump in a 7-D space, measured.

Run as ``python -m bench.synthesis`` (``make bench-synthesis``). Prints what it measured
and writes ``bench/results/synthesis.json``:

1. the cost of one evaluation of the problem (unknowns -> trajectory with IK -> inverse
   dynamics -> objective and constraints) and of its gradient, split by step (best of
   several runs), which is what every optimizer iteration pays about once;
2. one solve, both stages, as ``lowdim synth`` solves the spec (the augmented
   Lagrangian, then the SQP finish of each stage), within the spec's ``time_limit_s``
   (``LOWDIM_BENCH_SECONDS`` replaces it; it bounds the whole solve, stage 2 gets what
   stage 1 leaves): status, iterations, objective, largest violation and its constraint
   family per stage, and then ``lowdim check``'s metrics of the output motion.

The jump: ``examples/jump_forward_2s.json``, CMU 13_11 (subject 13's forward jump, a
cgspeed-daz BVH) sketched by ``spec-from-clip`` with a basis of the other forward jumps
of the subject (13_13, 13_39, 13_40) at d = 7, and its first stance shortened so that
the whole motion lasts 2 s (:func:`jump_spec` makes it again from the clip). Times are
wall-clock on this machine and vary with its load.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

import torch

from bench.common import single_thread_database, single_thread_machine, write_results
from schemas.spec import BasisChoice, JobSpec
from solver.body import build_body
from solver.check import check_motion
from solver.constraints import constraints
from solver.database import MotionDatabase
from solver.objective import evaluate_dynamics, objective_terms, stance_ground
from solver.problem import build_problem, trajectory
from solver.sketch import spec_from_clip
from solver.synthesis import StageReport, synthesize

CLIP, BASIS, DIMS, DURATION = "13_11", ["13_13", "13_39", "13_40"], 7, 2.0
REPEATS = 5
EXAMPLE = Path(__file__).parent.parent / "examples" / "jump_forward_2s.json"


def jump_spec(db: MotionDatabase, seconds: float) -> JobSpec:
    """The 2-second jump (module doc) sketched again from its clip, with the solver's
    defaults and a time limit of ``seconds``."""
    made = spec_from_clip(db.load(CLIP), db.get(CLIP), BasisChoice(clips=BASIS, dims=DIMS), CLIP)
    phases = list(made.phases)
    rest = sum(float(p.duration or 0.0) for p in phases[1:])
    first = phases[0].model_copy(update={"duration": max(DURATION - rest, 0.2)})
    return made.model_copy(
        update={
            "name": "forward jump, 2 s, 7-D",
            "phases": [first, *phases[1:]],
            "solver": made.solver.model_copy(update={"time_limit_s": seconds}),
        }
    )


def print_stage(s: StageReport, prefix: str = "") -> None:
    """One line: the stage's status, iterations, time, objective and worst violation."""
    worst = max(s.worst_families.items(), key=lambda kv: kv[1], default=("-", 0.0))
    station = "-" if s.stationarity is None else f"{s.stationarity:.2e}"
    print(
        f"{prefix}stage {s.stage}: {s.status[:40]:14s} {s.iterations:5d} iterations "
        f"+ {s.sqp_iterations:3d} SQP {s.wall_time:7.1f} s  objective {s.objective:9.4g}  "
        f"max violation {s.max_violation:.2e} ({worst[0]})  stationarity {station}"
    )


def best_of(fn: Callable[[], object]) -> float:
    times = []
    for _ in range(REPEATS):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def evaluation_profile(db: MotionDatabase, spec: JobSpec) -> dict[str, float]:
    """Seconds per step of one evaluation, and of one evaluation with its gradient."""
    problem = build_problem(db, spec)
    x = problem.initial.clone()
    with torch.no_grad():
        motion = trajectory(problem, x, conserve_momentum=True)
        dynamics = evaluate_dynamics(problem, motion)

        def run_objective() -> None:
            ground = stance_ground(problem, dynamics, motion.pitch)
            objective_terms(problem, motion, dynamics, ground)
            constraints(problem, x, motion, dynamics, 2, ground)

        steps = {
            "trajectory_and_ik_s": best_of(lambda: trajectory(problem, x, conserve_momentum=True)),
            "inverse_dynamics_s": best_of(lambda: evaluate_dynamics(problem, motion)),
            "objective_and_constraints_s": best_of(run_objective),
        }

    def with_gradient() -> None:
        point = x.clone().requires_grad_(True)
        m = trajectory(problem, point, conserve_momentum=True)
        d = evaluate_dynamics(problem, m)
        ground = stance_ground(problem, d, m.pitch)
        terms = objective_terms(problem, m, d, ground)
        c = constraints(problem, point, m, d, 2, ground)
        (terms.total.sum() + c.eq.sum() + c.ineq.sum()).backward()

    steps["evaluation_with_gradient_s"] = best_of(with_gradient)
    steps["unknowns"] = float(problem.num_unknowns)
    steps["samples"] = float(problem.samples)
    return steps


def main() -> None:
    db = single_thread_database()
    spec = JobSpec.model_validate_json(EXAMPLE.read_text(encoding="utf-8"))
    if "LOWDIM_BENCH_SECONDS" in os.environ:
        seconds = float(os.environ["LOWDIM_BENCH_SECONDS"])
        spec = spec.model_copy(
            update={"solver": spec.solver.model_copy(update={"time_limit_s": seconds})}
        )
    profile = evaluation_profile(db, spec)
    print(f"{spec.name}: {int(profile['unknowns'])} unknowns, {int(profile['samples'])} samples")
    for key, value in profile.items():
        if key.endswith("_s"):
            print(f"  {key[:-2]:32s} {value * 1000:8.1f} ms")
    started = time.perf_counter()
    result = synthesize([spec], db)[0]
    wall = time.perf_counter() - started
    record = db.get(spec.character.clip)
    body = build_body(result.motion.skeleton, record.convention, spec.character.mass_kg)
    check = check_motion(result.motion, spec, body, db=db)
    stages = [asdict(s) for s in result.stages]
    for s in result.stages:
        print_stage(s)
    print(f"total {wall:.1f} s, converged: {result.converged}")
    rows = [
        {"metric": r.metric, "value": r.value, "limit": r.limit, "unit": r.unit}
        for r in check.rows()
    ]
    for row in rows:
        print(
            f"  {row['metric']:28s} {row['value']:10.4g}  (limit {row['limit']:.4g} {row['unit']})"
        )
    print(f"check passed: {check.passed}")
    out = {
        "machine": single_thread_machine(),
        "spec": spec.name,
        "time_limit_s": spec.solver.time_limit_s,
        "evaluation": profile,
        "stages": stages,
        "total_wall_s": wall,
        "converged": result.converged,
        "objective_terms": result.terms,
        "check": {"passed": check.passed, "rows": rows, "failures": list(check.failures)},
    }
    write_results("synthesis.json", out)


if __name__ == "__main__":
    main()
