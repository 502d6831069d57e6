"""How a queued job reaches a worker. Embedded workers poll the job table, so there is
nothing to send; with a broker (``LOWDIM_BROKER_URL``) the job's id goes to the Celery
workers as a message (the job table stays the source of truth, so a lost or duplicate
message is harmless: see :mod:`service.celery_app`)."""

from __future__ import annotations

from collections.abc import Callable

from service.config import Settings

Dispatcher = Callable[[str], None]


def make_dispatcher(settings: Settings) -> Dispatcher:
    if not settings.broker_url:
        return lambda _job_id: None

    def send(job_id: str) -> None:
        from service.celery_app import solve_job

        solve_job.delay(job_id)

    return send
