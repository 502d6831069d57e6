"""The service's workers on a queue of 16 jobs: claimed in batches against one by one.

Run as ``python -m bench.service`` (``make bench-service``). Queues 16 copies of one
forward-jump job (CMU 13_11 sketched by ``spec-from-clip``, basis 13_13/13_39/13_40,
15 samples/s, K = 10, 40 iterations per stage so that every job does the same work)
in a fresh SQLite job table, then runs one embedded worker over it twice: claiming up
to 16 jobs at once, and one at a time. Prints both wall times with their ratio and
writes ``bench/results/service.json``. One process, one torch thread; times vary with
the machine's load, so compare the two numbers of one run.
"""

from __future__ import annotations

import json
import os
import platform
import tempfile
import time
from pathlib import Path

import torch

from schemas.spec import BasisChoice, JobSpec
from service.config import Settings
from service.store import SUCCEEDED, JobStore
from service.worker import Worker
from solver.database import MotionDatabase
from solver.problem import structure_key
from solver.sketch import spec_from_clip

RESULTS = Path(__file__).parent / "results"
JOBS, ITERATIONS = 16, 40


def job_spec(db: MotionDatabase) -> JobSpec:
    made = spec_from_clip(
        db.load("13_11"), db.get("13_11"), BasisChoice(clips=["13_13", "13_39", "13_40"]), "13_11"
    )
    solver = made.solver.model_copy(
        update={
            "sample_fps": 15.0,
            "control_points": 10,
            "max_iterations": ITERATIONS,
            "time_limit_s": 3600.0,
        }
    )
    return made.model_copy(update={"solver": solver, "output_fps": 30.0})


def run_queue(
    settings: Settings, db: MotionDatabase, spec: JobSpec, batch: int
) -> dict[str, float]:
    """Queue the jobs, drain them with one worker claiming ``batch`` at a time."""
    folder = Path(tempfile.mkdtemp(prefix=f"lowdim-bench-{batch}-"))
    local = settings.model_copy(update={"data_dir": folder, "batch_size": batch})
    store = JobStore(local.job_database_url)
    store.create_tables()
    for i in range(JOBS):
        job = spec.model_copy(update={"name": f"job {i}"})
        store.submit("bench", job.name, job.model_dump_json(), structure_key(job), 1)
    worker = Worker(local, store, db, f"bench-{batch}")
    claims = 0
    started = time.perf_counter()
    while worker.run_once():
        claims += 1
    seconds = time.perf_counter() - started
    done = store.counts_by_state()[SUCCEEDED]
    store.close()
    return {"batch_size": batch, "claims": claims, "seconds": seconds, "succeeded": done}


def main() -> None:
    torch.set_num_threads(1)
    settings = Settings()
    db = MotionDatabase(settings.mocap_dir, cache_dir=settings.cache_dir)
    spec = job_spec(db)
    batched = run_queue(settings, db, spec, JOBS)
    single = run_queue(settings, db, spec, 1)
    ratio = batched["seconds"] / single["seconds"]
    for row in (batched, single):
        print(
            f"batch size {row['batch_size']:>2}: {row['claims']:>2} claims, "
            f"{int(row['succeeded'])}/{JOBS} succeeded, {row['seconds']:.1f} s"
        )
    print(f"batched / one by one: {ratio:.2f}")
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "service.json").write_text(
        json.dumps(
            {
                "machine": platform.processor() or platform.machine(),
                "cpus": os.cpu_count(),
                "jobs": JOBS,
                "iterations_per_stage": ITERATIONS,
                "batched": batched,
                "one_by_one": single,
                "ratio": ratio,
            },
            indent=2,
        )
        + "\n"
    )


if __name__ == "__main__":
    main()
