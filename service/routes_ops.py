"""Health, readiness and Prometheus metrics."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import sqlalchemy as sa
from fastapi import APIRouter, Request, Response
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, generate_latest
from prometheus_client.core import GaugeMetricFamily, HistogramMetricFamily
from prometheus_client.registry import Collector

from service.api import ProblemError
from service.deps import Store
from service.store import JobStore

router = APIRouter(tags=["operations"])

SOLVE_BUCKETS = (1.0, 5.0, 15.0, 30.0, 60.0, 120.0, 300.0, 600.0, 1800.0)
BATCH_BUCKETS = (1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0)


@router.get("/healthz")
def healthz() -> dict[str, str]:
    """The process answers."""
    return {"status": "ok"}


@router.get("/readyz", responses={503: {"description": "the job table cannot be reached"}})
def readyz(store: Store) -> dict[str, str]:
    """The job table answers."""
    try:
        with store.engine.connect() as conn:
            conn.execute(sa.text("SELECT 1"))
    except sa.exc.SQLAlchemyError as exc:
        raise ProblemError(503, "Service Unavailable", f"job table: {exc}") from None
    return {"status": "ready"}


def _histogram(
    name: str, doc: str, values: list[float], buckets: tuple[float, ...]
) -> HistogramMetricFamily:
    cumulative = [(str(b), float(sum(v <= b for v in values))) for b in buckets]
    cumulative.append(("+Inf", float(len(values))))
    return HistogramMetricFamily(name, doc, buckets=cumulative, sum_value=float(sum(values)))


class JobTableCollector(Collector):
    """Metrics read from the job table at scrape time, so that they count the work of
    every worker process (and every machine, with PostgreSQL)."""

    def __init__(self, store: JobStore) -> None:
        self.store = store

    def collect(self) -> Iterator[Any]:
        counts = self.store.counts_by_state()
        depth = GaugeMetricFamily("lowdim_queue_depth", "jobs waiting for a worker")
        depth.add_metric([], counts["queued"])
        yield depth
        states = GaugeMetricFamily("lowdim_jobs", "jobs by state", labels=["state"])
        for state, n in counts.items():
            states.add_metric([state], n)
        yield states
        seconds, batches = self.store.finished_measures()
        yield _histogram(
            "lowdim_solve_seconds", "wall time of finished solves", seconds, SOLVE_BUCKETS
        )
        yield _histogram(
            "lowdim_batch_size",
            "jobs claimed together, per finished job",
            [float(b) for b in batches],
            BATCH_BUCKETS,
        )


@router.get("/metrics", response_class=Response)
def metrics(request: Request, store: Store) -> Response:
    """Prometheus text: queue depth, jobs by state, solve seconds, batch sizes."""
    registry = getattr(request.app.state, "registry", None)
    if registry is None:
        registry = CollectorRegistry()
        registry.register(JobTableCollector(store))
        request.app.state.registry = registry
    return Response(generate_latest(registry), media_type=CONTENT_TYPE_LATEST)
