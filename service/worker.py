"""Workers: claim a batch of queued jobs, solve them, write each job's result.

Every job of a batch keeps its own progress, cancellation, time limit and result; a
job that fails (bad spec at run time, a crash) does not fail its batch mates. A worker
whose lease is lost (it was too slow to heartbeat and another worker took the job)
stops that job and writes nothing. Results are written to a temporary file and
renamed into ``results/<job>/<lease>/``, so a reader never sees half a file and a
stale worker never overwrites the result of the attempt that won.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import signal
import tempfile
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
from pydantic import ValidationError

from schemas.spec import JobSpec
from service.config import Settings
from service.jobs import capped
from service.reports import synthesis_report
from service.store import CANCELLED, FAILED, SUCCEEDED, Claim, JobRow, JobStore
from solver.bvh import BVHError, format_bvh
from solver.database import MotionDatabase
from solver.problem import Problem, build_problem, structure_key
from solver.synthesis import JobProgress, SynthesisResult, solve_batch

log = logging.getLogger("lowdim.worker")


def write_atomically(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, temp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(temp, path)
    except BaseException:
        Path(temp).unlink(missing_ok=True)
        raise


@dataclass
class _JobState:
    """What a running job's callbacks share."""

    row: JobRow
    spec: JobSpec
    started: float
    last_write: float = 0.0
    problem: Problem | None = None
    cancelled: bool = False
    lost: bool = False
    done: bool = False
    progress: dict[str, Any] = field(default_factory=dict)


class Worker:
    """One worker: a loop of claims over a job store and a motion database."""

    def __init__(self, settings: Settings, store: JobStore, db: MotionDatabase, name: str) -> None:
        self.settings = settings
        self.store = store
        self.db = db
        self.name = name
        self.shutting_down = threading.Event()

    # -- the loop ---------------------------------------------------------------------

    def run(self, keep_going: Callable[[], bool] = lambda: True) -> None:
        """Claim and solve until ``keep_going()`` is False or a shutdown is asked."""
        while keep_going() and not self.shutting_down.is_set():
            if not self.run_once():
                self.shutting_down.wait(self.settings.poll_seconds)

    def run_once(self, job_ids: list[str] | None = None) -> bool:
        """Claim one batch (of ``job_ids`` when given) and solve it; False when there
        was nothing to claim."""
        claim = self.store.claim(
            self.name, self.settings.batch_size, self.settings.lease_seconds, job_ids
        )
        if claim is None:
            return False
        self.solve_claim(claim)
        return True

    def solve_claim(self, claim: Claim) -> None:
        states = [s for row in claim.jobs if (s := self._start(row)) is not None]
        stop = threading.Event()
        beat = threading.Thread(
            target=self._heartbeat, args=(claim.token, states, stop), daemon=True
        )
        beat.start()
        try:
            self._solve(claim.token, [s for s in states if self._build(claim.token, s)])
        finally:
            stop.set()
            beat.join()
        if self.shutting_down.is_set():
            self.store.release(claim.token)

    def _start(self, row: JobRow) -> _JobState | None:
        try:
            spec = capped(JobSpec.model_validate_json(row.spec), self.settings)
        except ValidationError as exc:
            # Validated at submission; a schema change since then can still break it.
            self.store.finish(
                row.id, row.lease_token or "", FAILED, error=("invalid_spec", str(exc))
            )
            return None
        return _JobState(row=row, spec=spec, started=time.time())

    def _heartbeat(self, token: str, states: list[_JobState], stop: threading.Event) -> None:
        while not stop.wait(self.settings.lease_seconds / 3):
            try:
                held = self.store.heartbeat(token, self.settings.lease_seconds)
            except Exception:  # a database hiccup: the next beat tries again
                log.exception("heartbeat failed")
                continue
            for state in states:
                if state.row.id not in held and not state.done:
                    state.lost = True

    # -- one job ----------------------------------------------------------------------

    def _build(self, token: str, state: _JobState) -> bool:
        """The job's problem; a spec the database cannot serve fails the job alone."""
        try:
            state.problem = build_problem(self.db, state.spec)
        except (ValueError, BVHError, KeyError) as exc:
            self._fail(token, state, ("invalid_spec", f"the spec cannot be solved: {exc}"))
            return False
        return True

    def _solve(self, token: str, states: list[_JobState]) -> None:
        """The claimed jobs in one batched solve per structure; should a batch crash,
        its jobs are solved alone so that only the job at fault fails."""
        groups: dict[str, list[_JobState]] = {}
        for state in states:
            groups.setdefault(structure_key(state.spec), []).append(state)
        for group in groups.values():
            try:
                self._solve_group(token, group, len(states))
            except Exception:
                log.error("a batch of %d crashed:\n%s", len(group), traceback.format_exc())
                for state in group:
                    if not state.done:
                        self._solve_alone(token, state, len(states))

    def _solve_alone(self, token: str, state: _JobState, batch_size: int) -> None:
        try:
            self._solve_group(token, [state], batch_size)
        except Exception as exc:
            log.error("job %s crashed:\n%s", state.row.id, traceback.format_exc())
            self._fail(token, state, ("crash", f"{type(exc).__name__}: {exc}"))

    def _solve_group(self, token: str, group: list[_JobState], batch_size: int) -> None:
        started = time.perf_counter()
        results = solve_batch(
            [s.problem for s in group if s.problem is not None],
            callback=lambda p: self._progress(token, group[p.job], p),
            should_stop=lambda job: (
                group[job].cancelled or group[job].lost or self.shutting_down.is_set()
            ),
        )
        seconds = time.perf_counter() - started
        for state, result in zip(group, results, strict=True):
            if state.lost or self.shutting_down.is_set():
                continue
            self._succeed(token, state, result, seconds, batch_size)

    def _fail(self, token: str, state: _JobState, error: tuple[str, str]) -> None:
        state.done = True
        if not state.lost:
            self.store.finish(state.row.id, token, FAILED, error=error)

    def _succeed(
        self,
        token: str,
        state: _JobState,
        result: SynthesisResult,
        seconds: float,
        batch_size: int,
    ) -> None:
        row = state.row
        state.done = True
        report = synthesis_report(result, self.db)
        folder = self.settings.results_dir / row.id / token
        write_atomically(folder / "result.bvh", format_bvh(result.motion).encode())
        write_atomically(folder / "report.json", (json.dumps(report, indent=1) + "\n").encode())
        last = result.stages[-1]
        termination = {
            "status": last.status,
            "converged": result.converged,
            "stages": [asdict(s) for s in result.stages],
            "conflicts": [c.message for c in result.conflicts],
        }
        final = CANCELLED if last.status == "cancelled" else SUCCEEDED
        done = self.store.finish(
            row.id,
            token,
            final,
            termination=termination,
            validity={k: report["validity"][k] for k in ("passed", "failures")},
            result_dir=f"{row.id}/{token}",
            solve_seconds=seconds,
            batch_size=batch_size,
        )
        if not done:  # the lease was lost while the result was written
            shutil.rmtree(folder, ignore_errors=True)

    def _progress(self, token: str, state: _JobState, update: JobProgress) -> None:
        p, stage = update.progress, update.stage
        now = time.perf_counter()
        if now - state.last_write < self.settings.progress_seconds:
            return
        state.last_write = now
        spec, stages = state.spec, update.stages
        done_stages = stage - 1 if stages == 2 else 0
        by_iterations = (done_stages + p.iteration / spec.solver.max_iterations) / stages
        by_time = (time.time() - state.started) / spec.solver.time_limit_s
        progress = {
            "stage": stage,
            "stages": stages,
            "iteration": p.iteration,
            "objective": _finite(p.objective),
            "max_violation": _finite(p.max_violation),
            "fraction": round(min(0.99, max(by_iterations, by_time)), 4),
        }
        answer = self.store.report_progress(state.row.id, token, progress)
        if answer is None:
            state.lost = True
        else:
            state.cancelled = answer


def _finite(value: float) -> float:
    """JSON has no NaN or Inf; a non-finite value reads as the largest float."""
    value = float(value)
    return value if value == value and abs(value) != float("inf") else 1.7976931348623157e308


def open_database(settings: Settings) -> MotionDatabase:
    return MotionDatabase(settings.mocap_dir, cache_dir=settings.cache_dir)


def worker_main(settings_json: str, name: str, parent: int | None = None) -> None:
    """A worker process: solve until SIGTERM/SIGINT or until ``parent`` is gone (so
    that killing ``lowdim serve`` leaves no orphan solving)."""
    settings = Settings.model_validate_json(settings_json)
    torch.set_num_threads(settings.solver_threads)
    logging.basicConfig(level=logging.INFO, format=f"%(asctime)s {name} %(message)s")
    store = JobStore(settings.job_database_url)
    worker = Worker(settings, store, open_database(settings), name)

    def shut_down(_signum: int, _frame: object) -> None:
        worker.shutting_down.set()

    signal.signal(signal.SIGTERM, shut_down)
    signal.signal(signal.SIGINT, shut_down)
    if parent is not None:
        threading.Thread(target=_watch_parent, args=(parent, worker), daemon=True).start()
    worker.run()
    store.close()


def _watch_parent(parent: int, worker: Worker) -> None:
    """Shut the worker down (its jobs back to the queue) once its parent is gone."""
    while not worker.shutting_down.wait(1.0):
        if os.getppid() != parent:
            worker.shutting_down.set()
