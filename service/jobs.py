"""Jobs as the API sees them: a spec checked against the limits and the database, the
batch it can share, and the resource a row of the job table becomes."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any

from schemas.jobs import (
    Job,
    JobError,
    JobLinks,
    JobProgressModel,
    TerminationModel,
    ValiditySummary,
)
from schemas.spec import JobSpec, PoseRef
from service.config import Settings
from service.store import SUCCEEDED, JobRow
from solver.database import ClipNotFoundError, MotionDatabase

# Unknown phase durations are bounded by max_duration: the longest the motion can be.
Location = tuple[str | int, ...]


def motion_seconds(spec: JobSpec) -> float:
    """The longest the motion can last: fixed durations, open ones at their maximum."""
    return sum(p.duration if p.duration is not None else p.max_duration for p in spec.phases)


def limit_errors(spec: JobSpec, settings: Settings) -> list[tuple[Location, str]]:
    """Where the spec goes beyond the service's limits."""
    errors: list[tuple[Location, str]] = []
    seconds = motion_seconds(spec)
    if seconds > settings.max_motion_seconds:
        errors.append(
            (
                ("phases",),
                f"the motion lasts up to {seconds:g} s; the limit is "
                f"{settings.max_motion_seconds:g} s",
            )
        )
    frames = round(seconds * spec.output_fps) + 1
    if frames > settings.max_output_frames:
        errors.append(
            (("output_fps",), f"{frames} output frames; the limit is {settings.max_output_frames}")
        )
    if spec.solver.max_iterations > settings.max_iterations:
        errors.append(
            (
                ("solver", "max_iterations"),
                f"{spec.solver.max_iterations} iterations; the limit is {settings.max_iterations}",
            )
        )
    return errors


def database_errors(spec: JobSpec, db: MotionDatabase) -> list[tuple[Location, str]]:
    """Clips the spec names that the database lacks, and frames past a clip's end."""
    errors: list[tuple[Location, str]] = []

    def clip_error(clip: str, where: Location) -> bool:
        try:
            db.get(clip)
        except ClipNotFoundError:
            errors.append((where, f"no clip {clip!r} in the motion database"))
            return True
        return False

    clip_error(spec.character.clip, ("character", "clip"))
    if isinstance(spec.basis.clips, list):
        for i, clip in enumerate(spec.basis.clips):
            clip_error(clip, ("basis", "clips", i))
    poses: list[tuple[PoseRef, Location]] = [
        (spec.start_pose, ("start_pose",)),
        (spec.end_pose, ("end_pose",)),
    ]
    poses += [(key, ("key_poses", i)) for i, key in enumerate(spec.key_poses)]
    for pose, where in poses:
        if pose.clip is None or clip_error(pose.clip, (*where, "clip")):
            continue
        frames = db.get(pose.clip).frames
        if pose.frame is not None and pose.frame >= frames:
            errors.append(((*where, "frame"), f"clip {pose.clip} has {frames} frames"))
    return errors


def capped(spec: JobSpec, settings: Settings) -> JobSpec:
    """The spec with its wall-clock limit within the service's."""
    limit = min(spec.solver.time_limit_s, settings.job_time_limit_s)
    return spec.model_copy(
        update={"solver": spec.solver.model_copy(update={"time_limit_s": limit})}
    )


def _time(value: float | None) -> datetime | None:
    return None if value is None else datetime.fromtimestamp(value, tz=UTC)


def job_resource(row: JobRow, base: str = "/v1/jobs") -> Job:
    """The API's view of a job row."""
    path = f"{base}/{row.id}"
    error = None
    if row.error_kind is not None:
        error = JobError(kind=row.error_kind, message=row.error_message or "")  # type: ignore[arg-type]
    return Job(
        id=row.id,
        name=row.name,
        state=row.state,  # type: ignore[arg-type]
        attempts=row.attempts,
        created_at=_time(row.created_at),  # type: ignore[arg-type]
        started_at=_time(row.started_at),
        finished_at=_time(row.finished_at),
        progress=_progress(row),
        termination=None if row.termination is None else TerminationModel(**row.termination),
        validity=None if row.validity is None else _validity(row.validity),
        error=error,
        cancel_requested=row.cancel_requested,
        links=JobLinks(
            self=path,
            result=f"{path}/result.bvh",
            report=f"{path}/report.json",
            events=f"{path}/events",
            cancel=f"{path}:cancel",
        ),
    )


def _progress(row: JobRow) -> JobProgressModel | None:
    if row.progress is None:
        return None
    done = {"fraction": 1.0} if row.state == SUCCEEDED else {}
    return JobProgressModel(**{**row.progress, **done})


def _validity(data: dict[str, Any]) -> ValiditySummary:
    return ValiditySummary(passed=bool(data["passed"]), failures=list(data["failures"]))
