"""Settings of lowdim, read once from the environment (prefix ``LOWDIM_``)."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from solver.database import default_cache_dir

EXAMPLES_DIR = Path(__file__).resolve().parents[1] / "examples"
STUDIO_DIR = Path(__file__).resolve().parents[1] / "studio" / "dist"


class Settings(BaseSettings):
    """Where lowdim finds its data, keeps its jobs, and the limits it enforces."""

    model_config = SettingsConfigDict(env_prefix="LOWDIM_", extra="ignore")

    mocap_dir: Path = Field(
        default=Path("data/mocap"),
        description="the motion database folder (BVH clips, optional MANIFEST.tsv)",
    )
    cache_dir: Path = Field(default_factory=default_cache_dir, description="index caches")
    examples_dir: Path = Field(default=EXAMPLES_DIR, description="example job specs")
    studio_dir: Path = Field(default=STUDIO_DIR, description="the studio's built bundle")

    # Where jobs live.
    data_dir: Path = Field(default=Path("var"), description="job table and results")
    database_url: str | None = Field(
        default=None,
        description="job table: sqlite:///PATH or postgresql://...; "
        "default SQLite in data_dir/lowdim.db",
    )
    broker_url: str | None = Field(
        default=None,
        description="amqp://... to hand jobs to Celery workers instead of the embedded ones",
    )

    celery_queue: str = Field(default="lowdim", description="the broker queue of the jobs")

    # Workers.
    workers: int = Field(default=1, ge=0, le=64, description="worker processes of lowdim serve")
    batch_size: int = Field(default=4, ge=1, le=256, description="jobs a worker claims at once")
    lease_seconds: float = Field(
        default=30.0, gt=0, description="how long a silent worker keeps its jobs"
    )
    max_attempts: int = Field(default=3, ge=1, le=20, description="claims before worker_lost")
    poll_seconds: float = Field(default=0.5, gt=0, description="idle worker's queue poll")
    progress_seconds: float = Field(
        default=0.25, gt=0, description="least time between two progress writes of a job"
    )
    solver_threads: int = Field(default=1, ge=1, le=64, description="torch threads per worker")

    # Limits.
    max_body_bytes: int = Field(default=1_000_000, ge=1024, description="request body (413)")
    max_motion_seconds: float = Field(default=20.0, gt=0, description="motion duration")
    max_output_frames: int = Field(default=10_000, ge=1, description="frames of the result")
    max_iterations: int = Field(default=20_000, ge=1, description="solver iterations per stage")
    max_queued_per_key: int = Field(default=100, ge=1, description="queued jobs per key (429)")
    job_time_limit_s: float = Field(
        default=3600.0, gt=0, description="wall clock of one solve; the best iterate is kept"
    )

    @property
    def job_database_url(self) -> str:
        if self.database_url:
            return self.database_url
        return f"sqlite:///{self.data_dir / 'lowdim.db'}"

    @property
    def results_dir(self) -> Path:
        return self.data_dir / "results"


@lru_cache
def get_settings() -> Settings:
    return Settings()
