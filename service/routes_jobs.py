"""``/v1/jobs``: submit, read, list, cancel, follow and download jobs."""

from __future__ import annotations

import asyncio
import base64
import binascii
import json
from collections.abc import AsyncIterator
from typing import Annotated, Any

import anyio
from fastapi import APIRouter, Header, Query, Request, Response
from fastapi.responses import FileResponse
from sse_starlette import EventSourceResponse, ServerSentEvent

from schemas.jobs import Job, JobPage, ProblemDetails
from schemas.spec import JobSpec
from service.api import ProblemError, database
from service.deps import AppSettings, Caller, Store
from service.jobs import database_errors, job_resource, limit_errors
from service.store import FAILED, FINISHED, QUEUED, ApiKey, IdempotencyConflictError, JobRow
from solver.problem import structure_key

router = APIRouter(prefix="/v1/jobs", tags=["jobs"])
_errors: dict[int | str, dict[str, Any]] = {
    code: {"model": ProblemDetails, "description": text}
    for code, text in (
        (401, "missing or unknown API key"),
        (404, "no such job for this key"),
        (422, "invalid request"),
    )
}
RETRY_SECONDS = 2  # what Retry-After says while a job is not finished


def _owned(store: Store, job_id: str, caller: ApiKey) -> JobRow:
    row = store.get(job_id, owner=None if caller.admin else caller.id)
    if row is None:
        raise ProblemError(404, "Not Found", f"no job {job_id}")
    return row


def _resource(store: Store, row: JobRow) -> Job:
    job = job_resource(row)
    if row.state == QUEUED:
        job = job.model_copy(update={"queue_position": store.queue_position(row)})
    return job


def _spec_problem(errors: list[tuple[tuple[str | int, ...], str]]) -> ProblemError:
    listed = [
        {"location": ["body", *map(str, where)], "message": text, "type": "value_error"}
        for where, text in errors
    ]
    first = listed[0]
    return ProblemError(
        422,
        "Unprocessable Content",
        f"{'.'.join(first['location'])}: {first['message']}",
        errors=listed,
    )


@router.post(
    "",
    status_code=202,
    response_model=Job,
    responses={**_errors, 413: {"model": ProblemDetails}, 429: {"model": ProblemDetails}},
)
def submit_job(
    spec: JobSpec,
    request: Request,
    response: Response,
    store: Store,
    settings: AppSettings,
    caller: Caller,
    idempotency_key: Annotated[
        str | None, Header(max_length=200, description="replays return the same job")
    ] = None,
) -> Job:
    """Queue a job spec. It is checked against the service's limits and the motion
    database first; a replay with the same ``Idempotency-Key`` returns the same job."""
    errors = limit_errors(spec, settings) + database_errors(spec, database(request))
    if errors:
        raise _spec_problem(errors)
    if store.queued_count(caller.id) >= settings.max_queued_per_key:
        raise ProblemError(
            429,
            "Too Many Requests",
            f"this key has {settings.max_queued_per_key} jobs queued already",
            {"Retry-After": "30"},
        )
    try:
        row, created = store.submit(
            caller.id,
            spec.name,
            spec.model_dump_json(),
            structure_key(spec),
            settings.max_attempts,
            idempotency_key,
        )
    except IdempotencyConflictError as exc:
        raise ProblemError(422, "Unprocessable Content", str(exc)) from None
    if created:
        request.app.state.dispatch(row.id)
    response.headers["Location"] = f"/v1/jobs/{row.id}"
    return _resource(store, row)


def _page_token(row: JobRow) -> str:
    raw = json.dumps([row.created_at, row.id]).encode()
    return base64.urlsafe_b64encode(raw).decode().rstrip("=")


def _after(token: str) -> tuple[float, str]:
    try:
        created, last = json.loads(base64.urlsafe_b64decode(token + "=" * (-len(token) % 4)))
        return float(created), str(last)
    except (ValueError, TypeError, binascii.Error):
        raise ProblemError(400, "Bad Request", "page_token is not one this server gave") from None


@router.get("", response_model=JobPage, responses=_errors)
def list_jobs(
    store: Store,
    caller: Caller,
    page_size: Annotated[int, Query(ge=1, le=100)] = 20,
    page_token: Annotated[str | None, Query(max_length=200)] = None,
) -> JobPage:
    """The caller's jobs (an admin key: everyone's), newest first."""
    after = None if page_token is None else _after(page_token)
    rows = store.list_jobs(None if caller.admin else caller.id, page_size + 1, after)
    more = len(rows) > page_size
    rows = rows[:page_size]
    return JobPage(
        jobs=[job_resource(r) for r in rows],
        next_page_token=_page_token(rows[-1]) if more and rows else None,
    )


@router.get("/{job_id}", response_model=Job, responses={**_errors, 304: {"description": "same"}})
def get_job(
    job_id: str,
    response: Response,
    store: Store,
    caller: Caller,
    if_none_match: Annotated[str | None, Header()] = None,
) -> Job | Response:
    """A job's state, progress, termination and validity summary."""
    row = _owned(store, job_id, caller)
    etag = f'W/"{row.id}-{row.version}"'
    headers = {"ETag": etag}
    if row.state not in FINISHED:
        headers["Retry-After"] = str(RETRY_SECONDS)
    if if_none_match is not None and etag in [t.strip() for t in if_none_match.split(",")]:
        return Response(status_code=304, headers=headers)
    response.headers.update(headers)
    return _resource(store, row)


@router.post("/{job_id}:cancel", response_model=Job, responses={**_errors, 409: {}})
def cancel_job(job_id: str, store: Store, caller: Caller) -> Job:
    """Cancel a job: a queued one at once, a running one at its next iteration (it
    ends ``cancelled`` with its best motion so far)."""
    row = _owned(store, job_id, caller)
    if row.finished:
        raise ProblemError(409, "Conflict", f"job {job_id} is {row.state} already")
    updated = store.cancel(job_id)
    assert updated is not None
    return _resource(store, updated)


def _result_file(settings: AppSettings, row: JobRow, name: str) -> Any:
    if row.state == FAILED:
        raise ProblemError(409, "Conflict", f"job {row.id} failed and has no result")
    if row.result_dir is None:
        raise ProblemError(
            404,
            "Not Found",
            f"job {row.id} is {row.state}; no result yet",
            {"Retry-After": str(RETRY_SECONDS)},
        )
    path = settings.results_dir / row.result_dir / name
    if not path.is_file():
        raise ProblemError(404, "Not Found", f"the result of job {row.id} is gone from the disk")
    return path


@router.get(
    "/{job_id}/result.bvh",
    response_class=FileResponse,
    responses={**_errors, 409: {"model": ProblemDetails}, 200: {"content": {"text/plain": {}}}},
)
def download_result(job_id: str, store: Store, settings: AppSettings, caller: Caller) -> Any:
    """The motion as BVH on the character's skeleton (its best iterate, whatever the
    termination)."""
    row = _owned(store, job_id, caller)
    path = _result_file(settings, row, "result.bvh")
    return FileResponse(path, media_type="text/plain; charset=utf-8", filename=f"{row.id}.bvh")


@router.get(
    "/{job_id}/report.json",
    response_class=FileResponse,
    responses={
        **_errors,
        409: {"model": ProblemDetails},
        200: {"content": {"application/json": {}}},
    },
)
def download_report(job_id: str, store: Store, settings: AppSettings, caller: Caller) -> Any:
    """Stages, objective terms, validity metrics and time series of the solve."""
    row = _owned(store, job_id, caller)
    return FileResponse(_result_file(settings, row, "report.json"), media_type="application/json")


@router.get(
    "/{job_id}/events",
    response_class=EventSourceResponse,
    responses={**_errors, 200: {"content": {"text/event-stream": {}}}},
)
async def follow_job(
    job_id: str,
    request: Request,
    store: Store,
    caller: Caller,
    last_event_id: Annotated[str | None, Header()] = None,
) -> EventSourceResponse:
    """Server-sent events: ``progress`` (stage, iteration, objective, max violation,
    fraction) and ``state`` (every change, the last one final); resumes after
    ``Last-Event-ID``."""
    await anyio.to_thread.run_sync(_owned, store, job_id, caller)
    after = int(last_event_id) if last_event_id and last_event_id.isdigit() else 0
    return EventSourceResponse(_events(request, store, job_id, after), ping=15)


async def _events(
    request: Request, store: Store, job_id: str, after: int
) -> AsyncIterator[ServerSentEvent]:
    while not await request.is_disconnected():
        found = await anyio.to_thread.run_sync(store.events_after, job_id, after)
        for event_id, kind, data in found:
            after = event_id
            yield ServerSentEvent(data=json.dumps(data), event=kind, id=str(event_id))
            if kind == "state" and data.get("state") in FINISHED:
                return
        if not found:
            row = await anyio.to_thread.run_sync(store.get, job_id)
            if row is None:
                return
        await asyncio.sleep(0.25)
