"""``/v1/motions`` (the motion database) and ``/v1/examples`` (example job specs)."""

from __future__ import annotations

import json
from typing import Annotated, Any

from fastapi import APIRouter, Query, Request
from fastapi.responses import FileResponse
from pydantic import BaseModel, Field

from schemas.clips import ClipSummary
from schemas.jobs import ProblemDetails
from schemas.spec import BasisChoice, JobSpec
from service.api import ProblemError, database
from service.cli_common import summary
from service.deps import AppSettings, Caller
from solver.database import ClipNotFoundError, ClipRecord
from solver.pca import build_basis
from solver.sketch import default_basis, spec_from_clip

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


class BasisRequest(BaseModel):
    """Clips to span a space with (one skeleton convention)."""

    clips: list[str] = Field(min_length=1, max_length=32)
    energy: float = Field(default=0.9, gt=0, le=1)


class BasisEnergy(BaseModel):
    """Equation 2 for a selection: retained energy of the first k components."""

    clips: list[str]
    energy: list[float] = Field(description="retained energy of k = 1, 2, ... components")
    d: int = Field(description="the smallest d that retains the requested energy")


@router.post("/bases:energy", response_model=BasisEnergy, responses=_errors)
def basis_energy(body: BasisRequest, request: Request, _caller: Caller) -> BasisEnergy:
    """The energy-vs-d curve (Equation 2) of a basis over the given clips."""
    db = database(request)
    for clip in body.clips:
        _record(request, clip)
    try:
        basis = build_basis(db, body.clips, energy=body.energy)
    except ValueError as exc:
        raise ProblemError(422, "Unprocessable Content", str(exc)) from None
    return BasisEnergy(clips=body.clips, energy=[float(e) for e in basis.energy], d=basis.d)


class FromClipRequest(BaseModel):
    """A database clip to sketch a job spec from."""

    clip: str = Field(max_length=100)
    basis: list[str] | None = Field(
        default=None, description="basis clips [default: the clip's behaviour, without it]"
    )


@router.post("/specs:from-clip", response_model=JobSpec, responses=_errors)
def spec_from_database_clip(body: FromClipRequest, request: Request, _caller: Caller) -> JobSpec:
    """The job spec an animator would sketch for a real clip (`lowdim spec-from-clip`)."""
    db = database(request)
    record = _record(request, body.clip)
    clips = body.basis or default_basis(db, record)
    if not clips:
        raise ProblemError(
            422, "Unprocessable Content", f"no other clip of behaviour {record.behavior!r}"
        )
    try:
        return spec_from_clip(db.load(record.id), record, BasisChoice(clips=clips), record.id)
    except ValueError as exc:
        raise ProblemError(422, "Unprocessable Content", str(exc)) from None
