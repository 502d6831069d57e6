"""The job resource of the HTTP API (``/v1/jobs``) and its pieces."""

from __future__ import annotations

from datetime import datetime
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

JobState = Literal["queued", "running", "succeeded", "failed", "cancelled"]
FINISHED_STATES: frozenset[str] = frozenset({"succeeded", "failed", "cancelled"})


class _Model(BaseModel):
    model_config = ConfigDict(frozen=True)


class JobProgressModel(_Model):
    """The latest inner iteration of a running solve."""

    stage: int = Field(description="1 (without the physics constraints) or 2")
    stages: int = Field(description="how many stages the solve has")
    iteration: int = Field(description="inner iterations so far in this stage")
    objective: float
    max_violation: float
    fraction: float = Field(ge=0, le=1, description="rough fraction of the solve done")


class StageModel(_Model):
    """How one optimizer stage ended."""

    stage: int
    status: str = Field(
        description="converged, infeasible, max_iterations, time_limit, numerical_error "
        "or cancelled"
    )
    iterations: int
    objective: float
    max_violation: float
    wall_time: float = Field(description="seconds")
    worst_families: dict[str, float] = Field(
        description="largest violation of each constraint family"
    )
    stationarity: float | None = Field(
        default=None,
        description="projected gradient of the scaled Lagrangian at the last subproblem's "
        "end (the optimizer's first-order measure; converged needs it below the spec's "
        "optimality_tolerance)",
    )
    sqp_iterations: int = Field(
        default=0,
        description="iterations of the SQP finish after the augmented Lagrangian's "
        "(each one linearizes every constraint)",
    )


class TerminationModel(_Model):
    """How the solve ended: ``status`` is its last stage's."""

    status: str
    converged: bool
    stages: list[StageModel]
    conflicts: list[str] = Field(
        default_factory=list, description="what the spec asks that no body can do (not solved)"
    )


class ValiditySummary(_Model):
    """`lowdim check` of the result against its spec."""

    passed: bool
    failures: list[str]


class JobError(_Model):
    """Why a job produced no result."""

    kind: Literal["worker_lost", "invalid_spec", "crash"]
    message: str


class JobLinks(_Model):
    self: str
    result: str
    report: str
    events: str
    cancel: str


class Job(_Model):
    """A motion synthesis job."""

    id: str
    name: str
    state: JobState
    attempts: int = Field(description="times a worker took it")
    created_at: datetime
    started_at: datetime | None = None
    finished_at: datetime | None = None
    progress: JobProgressModel | None = None
    termination: TerminationModel | None = None
    validity: ValiditySummary | None = None
    error: JobError | None = None
    queue_position: int | None = Field(
        default=None, description="jobs queued ahead of this one while it is queued"
    )
    cancel_requested: bool = False
    links: JobLinks


class JobPage(_Model):
    """One page of the caller's jobs, newest first."""

    jobs: list[Job]
    next_page_token: str | None = Field(
        default=None, description="pass as page_token for the next page; null on the last"
    )


class ProblemDetails(_Model):
    """RFC 9457 problem details, the body of every error response."""

    type: str = "about:blank"
    title: str
    status: int
    detail: str | None = None
    instance: str | None = None
    errors: list[dict[str, object]] | None = Field(
        default=None, description="validation errors: location, message, type"
    )
