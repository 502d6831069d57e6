"""Sixteen different jumps solved as one batch against one after another.

Run as ``python -m bench.batch`` (``make bench-batch``). The jobs are the 2-second
forward jump of ``bench.synthesis`` with its landing moved forward or back (up to
+-15 cm, the end pose with it) and its requested peak height changed (up to +-4 cm):
sixteen different problems of one structure. Every job gets ``LOWDIM_BENCH_ITERATIONS``
(default 150) iterations per stage, so that both ways do the same work; the bench
prints both wall times, their ratio, and the largest difference between a job's
objective solved in the batch and alone. One torch thread; compare the two numbers of
one run, the machine's load varies. Writes ``bench/results/batch.json``.
"""

from __future__ import annotations

import os
import time

from bench.common import single_thread_database, single_thread_machine, write_results
from bench.synthesis import jump_spec
from schemas.spec import JobSpec
from solver.synthesis import SynthesisResult, synthesize

JOBS = 16


def variant(spec: JobSpec, i: int, iterations: int) -> JobSpec:
    """Job ``i``: landing moved by ``(i % 4 - 1.5) * 10`` cm, peak height by
    ``(i // 4 - 1.5) * 2.5`` cm."""
    shift = (i % 4 - 1.5) * 0.1
    rise = (i // 4 - 1.5) * 0.025
    data = spec.model_dump()
    landed = False
    for phase in data["phases"]:
        landed = landed or not phase["contacts"]
        if landed:
            for contact in phase["contacts"]:
                x, z = contact["position"]
                contact["position"] = (x, z + shift)
    data["end_pose"]["channels"][2] += shift
    controls = data["controls"]
    controls["jump_height_m"] += rise
    if controls.get("jump_length_m") is not None:
        controls["jump_length_m"] += shift
    data["solver"].update(max_iterations=iterations, time_limit_s=3600.0)
    data["name"] = f"jump {i}: landing {shift:+.2f} m, peak {rise:+.3f} m"
    return JobSpec.model_validate(data)


def final_objectives(results: list[SynthesisResult]) -> list[float]:
    return [r.stages[-1].objective for r in results]


def main() -> None:
    iterations = int(os.environ.get("LOWDIM_BENCH_ITERATIONS", "150"))
    db = single_thread_database()
    base = jump_spec(db, 3600.0)
    specs = [variant(base, i, iterations) for i in range(JOBS)]
    started = time.perf_counter()
    batched = synthesize(specs, db)
    batched_s = time.perf_counter() - started
    started = time.perf_counter()
    alone = [synthesize([spec], db)[0] for spec in specs]
    alone_s = time.perf_counter() - started
    gaps = [
        abs(a - b) / max(1.0, abs(b))
        for a, b in zip(final_objectives(batched), final_objectives(alone), strict=True)
    ]
    print(f"{JOBS} jumps, {iterations} iterations per stage each")
    print(f"  one batch:          {batched_s:7.1f} s")
    print(f"  one after another:  {alone_s:7.1f} s")
    print(f"  speed-up:           {alone_s / batched_s:7.2f}x")
    print(f"  largest relative objective difference batch vs alone: {max(gaps):.2e}")
    out = {
        "machine": single_thread_machine(),
        "jobs": JOBS,
        "iterations_per_stage": iterations,
        "batched_s": batched_s,
        "one_by_one_s": alone_s,
        "speedup": alone_s / batched_s,
        "objective_gap": max(gaps),
        "objectives": {
            "batched": final_objectives(batched),
            "one_by_one": final_objectives(alone),
        },
    }
    write_results("batch.json", out)


if __name__ == "__main__":
    main()
