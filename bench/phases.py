"""How the cost of a solve grows with the number of phases: walks of 2, 4, 8 and 16 steps.

Run as ``python -m bench.phases`` (``make bench-phases``); prints a table and writes
``bench/results/phases.json``.

Each walk repeats the average step of CMU 07_02 (its ``spec-from-clip`` sketch: 0.69 m,
0.12 s of double support and 0.41 s of single support), starting and ending in single
support on the left foot at 07_02's first pose (the end pose moved forward by the
walk's length), in the space of 07_03 and 07_06, with the spline's control points
growing with the duration (8 per second, as the 2 s jump's 16). Per walk: the samples,
unknowns and constraints, the time of one stage-2 evaluation with its gradient (best of
five), and of 20 inner iterations of the stage-2 optimizer (per iteration), one torch
thread. Linear growth means the time per sample stays flat.
"""

from __future__ import annotations

import time

import torch

from bench.common import single_thread_database, single_thread_machine, write_results
from schemas.spec import ContactTarget, JobSpec, Phase, PoseRef
from solver.database import MotionDatabase
from solver.optimizer import OptimizerOptions, minimize
from solver.problem import build_problem, lower_bounds
from solver.sketch import pose_channels, sketch_clip
from solver.synthesis import INITIAL_PENALTY, StageEvaluator

STEPS = (2, 4, 8, 16)
STEP_M, DOUBLE_S, SINGLE_S, FIRST_S = 0.69, 0.12, 0.41, 0.2
LEFT_X, RIGHT_X, LEFT_Z0 = 0.0, -0.12, -0.15
CONTROL_POINTS_PER_S = 8
ITERATIONS = 20


def walk_spec(db: MotionDatabase, steps: int) -> JobSpec:
    """A walk of ``steps`` steps (even: it ends on the left foot, as it starts)."""
    motion = sketch_clip(db.load("07_02")).motion
    start = pose_channels(motion, 0)
    end = list(start)
    end[motion.skeleton.position_channel_indices(0)["Z"]] += steps * STEP_M

    def foot(side: str, index: int) -> ContactTarget:
        x = LEFT_X if side == "left_foot" else RIGHT_X
        return ContactTarget(limb=side, position=(x, LEFT_Z0 + index * STEP_M), facing_deg=0.0)

    phases = [Phase(contacts=[foot("left_foot", 0)], duration=FIRST_S)]
    for k in range(1, steps + 1):
        side, other = ("right_foot", "left_foot") if k % 2 else ("left_foot", "right_foot")
        previous = foot(other, k - 1)
        phases.append(Phase(contacts=[previous, foot(side, k)], duration=DOUBLE_S))
        phases.append(Phase(contacts=[foot(side, k)], duration=SINGLE_S))
    duration = FIRST_S + steps * (DOUBLE_S + SINGLE_S)
    return JobSpec.model_validate(
        {
            "name": f"walk of {steps} steps",
            "character": {"clip": "07_02"},
            "basis": {"clips": ["07_03", "07_06"]},
            "phases": [p.model_dump(exclude_none=True) for p in phases],
            "start_pose": PoseRef(channels=start).model_dump(exclude_none=True),
            "end_pose": PoseRef(channels=end).model_dump(exclude_none=True),
            "solver": {"control_points": round(CONTROL_POINTS_PER_S * duration)},
        }
    )


def measure(db: MotionDatabase, steps: int) -> dict[str, float | int]:
    spec = walk_spec(db, steps)
    problem = build_problem(db, spec)
    evaluator = StageEvaluator(problem, 2)
    best = float("inf")
    for _ in range(5):
        x = problem.initial.clone().requires_grad_(True)
        started = time.perf_counter()
        _, _, terms, cons = StageEvaluator(problem, 2).evaluate(x)
        value = terms.total.sum() + cons.eq.square().sum() + cons.ineq.clamp_min(0).square().sum()
        torch.autograd.grad(value, x)
        best = min(best, time.perf_counter() - started)
    options = OptimizerOptions(
        max_iterations=ITERATIONS, scale_constraints=False, initial_penalty=INITIAL_PENALTY
    )
    started = time.perf_counter()
    result = minimize(
        evaluator.fun,
        problem.initial.clone(),
        lower=lower_bounds(problem),
        eq=evaluator.eq,
        ineq=evaluator.ineq,
        options=options,
    )
    per_iteration = (time.perf_counter() - started) / max(int(result.iterations[0]), 1)
    with torch.no_grad():
        cons = StageEvaluator(problem, 2).evaluate(problem.initial)[3]
    return {
        "steps": steps,
        "phases": len(spec.phases),
        "seconds_of_motion": round(sum(p.duration or 0.0 for p in spec.phases), 3),
        "samples": problem.samples,
        "unknowns": problem.num_unknowns,
        "constraints": int(cons.eq.shape[1] + cons.ineq.shape[1]),
        "evaluation_s": best,
        "evaluation_ms_per_sample": 1e3 * best / problem.samples,
        "iteration_s": per_iteration,
        "iterations": int(result.iterations[0]),
    }


def main() -> None:
    db = single_thread_database()
    rows = [measure(db, steps) for steps in STEPS]
    header = (
        "steps",
        "phases",
        "samples",
        "unknowns",
        "constraints",
        "eval s",
        "ms/sample",
        "iter s",
    )
    print("".join(f"{h:>12}" for h in header))
    for r in rows:
        cells = (
            r["steps"],
            r["phases"],
            r["samples"],
            r["unknowns"],
            r["constraints"],
            f"{r['evaluation_s']:.3f}",
            f"{r['evaluation_ms_per_sample']:.3f}",
            f"{r['iteration_s']:.3f}",
        )
        print("".join(f"{c!s:>12}" for c in cells))
    first, last = rows[0], rows[-1]
    growth = float(last["evaluation_s"]) / float(first["evaluation_s"])
    samples = int(last["samples"]) / int(first["samples"])
    print(
        f"\n{last['steps']} steps against {first['steps']}: {samples:.1f}x the samples, "
        f"{growth:.1f}x the evaluation time, "
        f"{float(last['iteration_s']) / float(first['iteration_s']):.1f}x the iteration time"
    )
    write_results("phases.json", {"machine": single_thread_machine(), "rows": rows})


if __name__ == "__main__":
    main()
