"""Scale-out workers: Celery over RabbitMQ, the job table in PostgreSQL.

A message carries only a job id and means "there is work": the job table stays the
source of truth and the worker claims jobs from it by lease exactly as an embedded
worker does, so a duplicate or late message is harmless. Messages are acknowledged
after the task (``acks_late``) and put back when the worker process dies
(``reject_on_worker_lost``); prefetch 1 keeps long solves from queueing behind one
another on one worker. A redelivered message whose job still runs under a live lease
(its worker just died) retries once that lease can have expired; the job's attempt
cap (``LOWDIM_MAX_ATTEMPTS``) stops a poison job that kills every worker.

Run: ``celery -A service.celery_app worker --concurrency N`` (or ``lowdim worker
--celery``), with ``LOWDIM_BROKER_URL`` and ``LOWDIM_DATABASE_URL`` set.
"""

from __future__ import annotations

import logging
import os
import time
from functools import lru_cache
from typing import Any

import torch
from celery import Celery

from service.config import get_settings
from service.store import FINISHED, QUEUED, JobStore
from service.worker import Worker, open_database

log = logging.getLogger("lowdim.celery")

_settings = get_settings()
app = Celery("lowdim", broker=_settings.broker_url or "memory://")
app.conf.update(
    task_acks_late=True,
    task_reject_on_worker_lost=True,
    worker_prefetch_multiplier=1,
    task_serializer="json",
    accept_content=["json"],
    task_default_queue=_settings.celery_queue,
    broker_connection_retry_on_startup=True,
    task_ignore_result=True,
    worker_hijack_root_logger=False,
)


@lru_cache(maxsize=1)
def _worker() -> Worker:
    """One worker per pool process, opened on its first task (after the fork)."""
    settings = get_settings()
    torch.set_num_threads(settings.solver_threads)
    store = JobStore(settings.job_database_url)
    store.create_tables()
    return Worker(settings, store, open_database(settings), f"celery-{os.getpid()}")


@app.task(name="lowdim.solve_job", bind=True, max_retries=None)  # type: ignore[untyped-decorator]
def solve_job(self: Any, job_id: str) -> str:
    """Solve the job (with queued batch mates of its structure) if it still waits."""
    worker = _worker()
    store = worker.store
    store.reap_expired()
    row = store.get(job_id)
    if row is None or row.state in FINISHED:
        return "done"
    if row.state != QUEUED:
        # Running under someone's lease: look again once it can have expired (the
        # reaper then queues it again, or fails it after its last attempt).
        raise self.retry(countdown=worker.settings.lease_seconds + 1)
    batch = [
        j.id for j in store.list_queued(row.batch_key, worker.settings.batch_size) if j.id != job_id
    ]
    started = time.perf_counter()
    worker.run_once(job_ids=[job_id, *batch][: worker.settings.batch_size])
    log.info("job %s: batch of %d in %.1f s", job_id, 1 + len(batch), time.perf_counter() - started)
    return "solved"
