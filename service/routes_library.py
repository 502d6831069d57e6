"""``/v1/motions`` (the motion database) and ``/v1/examples`` (example job specs)."""

from __future__ import annotations

import json
from typing import Annotated, Any

from fastapi import APIRouter, Query, Request
from fastapi.responses import FileResponse

from schemas.clips import ClipSummary
from schemas.jobs import ProblemDetails
from schemas.spec import JobSpec
from service.api import ProblemError, database
from service.cli_common import summary
from service.deps import AppSettings, Caller
from solver.database import ClipNotFoundError, ClipRecord

router = APIRouter(prefix="/v1", tags=["library"])
_errors: dict[int | str, dict[str, Any]] = {
    401: {"model": ProblemDetails, "description": "missing or unknown API key"},
    404: {"model": ProblemDetails, "description": "no such clip"},
}


def _record(request: Request, clip: str) -> ClipRecord:
    try:
        record: ClipRecord = database(request).get(clip)
    except ClipNotFoundError:
        raise ProblemError(404, "Not Found", f"no clip {clip!r} in the motion database") from None
    return record


@router.get("/motions", response_model=list[ClipSummary], responses=_errors)
def list_motions(
    request: Request,
    _caller: Caller,
    behavior: Annotated[str | None, Query(max_length=100)] = None,
) -> list[ClipSummary]:
    """Every clip of the database with its behavior label and contact phases."""
    records = database(request).index()
    return [summary(r) for r in records if behavior is None or r.behavior == behavior]


@router.get(
    "/motions/{clip}.bvh",
    response_class=FileResponse,
    responses={**_errors, 200: {"content": {"text/plain": {}}}},
)
def download_motion(clip: str, request: Request, _caller: Caller) -> Any:
    """The clip's BVH file as the database holds it (see its corrections)."""
    record = _record(request, clip)
    path = database(request).safe_path(record.path)
    return FileResponse(path, media_type="text/plain; charset=utf-8", filename=f"{clip}.bvh")


@router.get("/motions/{clip}", response_model=ClipSummary, responses=_errors)
def get_motion(clip: str, request: Request, _caller: Caller) -> ClipSummary:
    """One clip: behavior, skeleton convention, frames, true frame rate, contact phases."""
    return summary(_record(request, clip))


@router.get("/examples", response_model=dict[str, JobSpec], responses=_errors)
def list_examples(settings: AppSettings, _caller: Caller) -> dict[str, JobSpec]:
    """The example job specs by file name (without ``.json``)."""
    folder = settings.examples_dir
    files = sorted(folder.glob("*.json")) if folder.is_dir() else []
    return {f.stem: JobSpec.model_validate(json.loads(f.read_text())) for f in files}
