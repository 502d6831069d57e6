"""The job table, the source of truth of the service: SQLite (WAL) embedded, or
PostgreSQL when workers run on several machines.

Workers claim jobs by lease: a claim writes a fresh ``lease_token`` and an expiry, a
heartbeat pushes the expiry on, and every write of a worker names its token, so the
late write of a worker whose lease expired (and whose job another worker took) changes
nothing. A job whose lease expired goes back to the queue with one more attempt, or
ends ``failed: worker_lost`` after ``max_attempts``.

Timestamps are float seconds since the epoch (portable between the two databases).
"""

from __future__ import annotations

import hashlib
import hmac
import json
import secrets
import time
import uuid
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import sqlalchemy as sa
from sqlalchemy.engine import Connection, Engine

metadata = sa.MetaData()

api_keys = sa.Table(
    "api_keys",
    metadata,
    sa.Column("id", sa.String(32), primary_key=True),
    sa.Column("name", sa.String(200), nullable=False),
    sa.Column("secret_sha256", sa.String(64), nullable=False),
    sa.Column("admin", sa.Boolean, nullable=False, default=False),
    sa.Column("created_at", sa.Float, nullable=False),
)

jobs = sa.Table(
    "jobs",
    metadata,
    sa.Column("id", sa.String(32), primary_key=True),
    sa.Column("owner", sa.String(32), nullable=False, index=True),
    sa.Column("name", sa.String(200), nullable=False),
    sa.Column("state", sa.String(16), nullable=False, index=True),
    sa.Column("spec", sa.Text, nullable=False),
    sa.Column("spec_sha256", sa.String(64), nullable=False),
    sa.Column("idempotency_key", sa.String(200)),
    sa.Column("batch_key", sa.String(64), nullable=False),
    sa.Column("attempts", sa.Integer, nullable=False, default=0),
    sa.Column("max_attempts", sa.Integer, nullable=False),
    sa.Column("lease_token", sa.String(32)),
    sa.Column("lease_expires", sa.Float),
    sa.Column("worker", sa.String(200)),
    sa.Column("cancel_requested", sa.Boolean, nullable=False, default=False),
    sa.Column("version", sa.Integer, nullable=False, default=1),
    sa.Column("created_at", sa.Float, nullable=False, index=True),
    sa.Column("started_at", sa.Float),
    sa.Column("finished_at", sa.Float),
    sa.Column("progress", sa.Text),
    sa.Column("termination", sa.Text),
    sa.Column("validity", sa.Text),
    sa.Column("error_kind", sa.String(32)),
    sa.Column("error_message", sa.Text),
    sa.Column("result_dir", sa.Text),
    sa.Column("solve_seconds", sa.Float),
    sa.Column("batch_size", sa.Integer),
    sa.UniqueConstraint("owner", "idempotency_key", name="uq_jobs_owner_idempotency"),
)

events = sa.Table(
    "job_events",
    metadata,
    sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
    sa.Column("job_id", sa.String(32), nullable=False, index=True),
    sa.Column("kind", sa.String(16), nullable=False),
    sa.Column("data", sa.Text, nullable=False),
    sa.Column("created_at", sa.Float, nullable=False),
)

QUEUED, RUNNING, SUCCEEDED, FAILED, CANCELLED = (
    "queued",
    "running",
    "succeeded",
    "failed",
    "cancelled",
)
FINISHED = (SUCCEEDED, FAILED, CANCELLED)


class IdempotencyConflictError(ValueError):
    """The idempotency key was used before with another body."""


def make_engine(url: str) -> Engine:
    """An engine for ``sqlite:///PATH`` (WAL, waits on locks) or ``postgresql://...``."""
    if url.startswith("postgresql://"):
        url = "postgresql+psycopg://" + url.removeprefix("postgresql://")
    if not url.startswith("sqlite"):
        return sa.create_engine(url, pool_pre_ping=True)
    engine = sa.create_engine(url, connect_args={"timeout": 30})

    @sa.event.listens_for(engine, "connect")
    def _sqlite_pragmas(dbapi_connection: Any, _record: Any) -> None:
        cursor = dbapi_connection.cursor()
        cursor.execute("PRAGMA journal_mode=WAL")
        cursor.execute("PRAGMA synchronous=NORMAL")
        cursor.execute("PRAGMA busy_timeout=30000")
        cursor.close()

    return engine


def _sha256(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


@dataclass(frozen=True)
class ApiKey:
    id: str
    name: str
    admin: bool


@dataclass(frozen=True)
class JobRow:
    """One row of the job table with its JSON columns decoded."""

    id: str
    owner: str
    name: str
    state: str
    spec: str
    batch_key: str
    attempts: int
    max_attempts: int
    lease_token: str | None
    cancel_requested: bool
    version: int
    created_at: float
    started_at: float | None
    finished_at: float | None
    progress: dict[str, Any] | None
    termination: dict[str, Any] | None
    validity: dict[str, Any] | None
    error_kind: str | None
    error_message: str | None
    result_dir: str | None

    @property
    def finished(self) -> bool:
        return self.state in FINISHED


def _decode(row: sa.Row[Any]) -> JobRow:
    m = row._mapping

    def loads(name: str) -> dict[str, Any] | None:
        value = m[name]
        return None if value is None else dict(json.loads(value))

    return JobRow(
        id=m["id"],
        owner=m["owner"],
        name=m["name"],
        state=m["state"],
        spec=m["spec"],
        batch_key=m["batch_key"],
        attempts=m["attempts"],
        max_attempts=m["max_attempts"],
        lease_token=m["lease_token"],
        cancel_requested=bool(m["cancel_requested"]),
        version=m["version"],
        created_at=m["created_at"],
        started_at=m["started_at"],
        finished_at=m["finished_at"],
        progress=loads("progress"),
        termination=loads("termination"),
        validity=loads("validity"),
        error_kind=m["error_kind"],
        error_message=m["error_message"],
        result_dir=m["result_dir"],
    )


@dataclass(frozen=True)
class Claim:
    """Jobs a worker holds under one lease."""

    token: str
    jobs: tuple[JobRow, ...]


class JobStore:
    """Every read and write of the job, key and event tables."""

    def __init__(self, url: str) -> None:
        self.url = url
        self.engine = make_engine(url)

    def create_tables(self) -> None:
        metadata.create_all(self.engine)

    def close(self) -> None:
        self.engine.dispose()

    def _begin(self) -> Any:
        return self.engine.begin()

    # -- API keys ---------------------------------------------------------------------

    def create_key(self, name: str, admin: bool = False) -> tuple[ApiKey, str]:
        """A new key and its bearer token ``ldk_<id>.<secret>``; only the secret's
        SHA-256 is kept (the secret is 256 random bits, so no slow hash is needed)."""
        key_id = secrets.token_hex(8)
        secret = secrets.token_urlsafe(32)
        with self._begin() as conn:
            conn.execute(
                api_keys.insert().values(
                    id=key_id,
                    name=name,
                    secret_sha256=_sha256(secret),
                    admin=admin,
                    created_at=time.time(),
                )
            )
        return ApiKey(key_id, name, admin), f"ldk_{key_id}.{secret}"

    def count_keys(self) -> int:
        with self.engine.connect() as conn:
            return int(conn.execute(sa.select(sa.func.count()).select_from(api_keys)).scalar_one())

    def authenticate(self, token: str) -> ApiKey | None:
        """The key of a bearer token, or None; the secret is compared in constant time."""
        key_id, _, secret = token.removeprefix("ldk_").partition(".")
        if not token.startswith("ldk_") or not secret:
            return None
        with self.engine.connect() as conn:
            row = conn.execute(sa.select(api_keys).where(api_keys.c.id == key_id)).first()
        expected = row._mapping["secret_sha256"] if row is not None else "0" * 64
        ok = hmac.compare_digest(_sha256(secret), expected)
        if row is None or not ok:
            return None
        return ApiKey(row._mapping["id"], row._mapping["name"], bool(row._mapping["admin"]))

    # -- submitting and reading ------------------------------------------------------

    def submit(
        self,
        owner: str,
        name: str,
        spec_json: str,
        batch_key: str,
        max_attempts: int,
        idempotency_key: str | None = None,
    ) -> tuple[JobRow, bool]:
        """Queue a job; returns it and whether it is new. With an idempotency key used
        before by the same owner: the earlier job when the spec is the same, else
        :class:`IdempotencyConflictError`."""
        digest = _sha256(spec_json)
        if idempotency_key is not None:
            earlier = self._by_idempotency_key(owner, idempotency_key)
            if earlier is not None:
                return self._replay(earlier, digest), False
        job_id = uuid.uuid4().hex
        now = time.time()
        try:
            with self._begin() as conn:
                conn.execute(
                    jobs.insert().values(
                        id=job_id,
                        owner=owner,
                        name=name,
                        state=QUEUED,
                        spec=spec_json,
                        spec_sha256=digest,
                        idempotency_key=idempotency_key,
                        batch_key=batch_key,
                        attempts=0,
                        max_attempts=max_attempts,
                        cancel_requested=False,
                        version=1,
                        created_at=now,
                    )
                )
                self._event(conn, job_id, "state", {"state": QUEUED})
        except sa.exc.IntegrityError:
            # Two submissions with one key raced; the other one won.
            earlier = self._by_idempotency_key(owner, idempotency_key or "")
            if earlier is None:
                raise
            return self._replay(earlier, digest), False
        job = self.get(job_id)
        assert job is not None
        return job, True

    def _replay(self, earlier: tuple[JobRow, str], digest: str) -> JobRow:
        job, earlier_digest = earlier
        if earlier_digest != digest:
            raise IdempotencyConflictError("this Idempotency-Key was used before with another body")
        return job

    def _by_idempotency_key(self, owner: str, key: str) -> tuple[JobRow, str] | None:
        with self.engine.connect() as conn:
            row = conn.execute(
                sa.select(jobs).where(jobs.c.owner == owner, jobs.c.idempotency_key == key)
            ).first()
        return None if row is None else (_decode(row), row._mapping["spec_sha256"])

    def get(self, job_id: str, owner: str | None = None) -> JobRow | None:
        """The job, or None (also when ``owner`` is given and is not the job's)."""
        query = sa.select(jobs).where(jobs.c.id == job_id)
        if owner is not None:
            query = query.where(jobs.c.owner == owner)
        with self.engine.connect() as conn:
            row = conn.execute(query).first()
        return None if row is None else _decode(row)

    def list_jobs(
        self, owner: str | None, limit: int, after: tuple[float, str] | None = None
    ) -> list[JobRow]:
        """Jobs newest first (of ``owner``, or all), after the ``(created_at, id)`` of
        the previous page's last job."""
        query = sa.select(jobs).order_by(jobs.c.created_at.desc(), jobs.c.id.desc()).limit(limit)
        if owner is not None:
            query = query.where(jobs.c.owner == owner)
        if after is not None:
            created, last_id = after
            query = query.where(
                sa.or_(
                    jobs.c.created_at < created,
                    sa.and_(jobs.c.created_at == created, jobs.c.id < last_id),
                )
            )
        with self.engine.connect() as conn:
            return [_decode(r) for r in conn.execute(query)]

    def list_queued(self, batch_key: str, limit: int) -> list[JobRow]:
        """The oldest queued jobs of one batch key."""
        query = (
            sa.select(jobs)
            .where(jobs.c.state == QUEUED, jobs.c.batch_key == batch_key)
            .order_by(jobs.c.created_at, jobs.c.id)
            .limit(limit)
        )
        with self.engine.connect() as conn:
            return [_decode(r) for r in conn.execute(query)]

    def queued_count(self, owner: str | None = None) -> int:
        query = sa.select(sa.func.count()).select_from(jobs).where(jobs.c.state == QUEUED)
        if owner is not None:
            query = query.where(jobs.c.owner == owner)
        with self.engine.connect() as conn:
            return int(conn.execute(query).scalar_one())

    def queue_position(self, job: JobRow) -> int:
        """Jobs queued before this one (0: next)."""
        query = (
            sa.select(sa.func.count())
            .select_from(jobs)
            .where(jobs.c.state == QUEUED, jobs.c.created_at < job.created_at)
        )
        with self.engine.connect() as conn:
            return int(conn.execute(query).scalar_one())

    def counts_by_state(self) -> dict[str, int]:
        query = sa.select(jobs.c.state, sa.func.count()).group_by(jobs.c.state)
        with self.engine.connect() as conn:
            found = {state: int(n) for state, n in conn.execute(query)}
        return {s: found.get(s, 0) for s in (QUEUED, RUNNING, *FINISHED)}

    def finished_measures(self) -> tuple[list[float], list[int]]:
        """Solve seconds and batch sizes of the finished jobs, for the metrics."""
        query = sa.select(jobs.c.solve_seconds, jobs.c.batch_size).where(
            jobs.c.solve_seconds.is_not(None)
        )
        with self.engine.connect() as conn:
            rows = list(conn.execute(query))
        return [float(r[0]) for r in rows], [int(r[1] or 1) for r in rows]

    def events_after(self, job_id: str, after: int) -> list[tuple[int, str, dict[str, Any]]]:
        query = (
            sa.select(events.c.id, events.c.kind, events.c.data)
            .where(events.c.job_id == job_id, events.c.id > after)
            .order_by(events.c.id)
        )
        with self.engine.connect() as conn:
            return [(int(i), k, json.loads(d)) for i, k, d in conn.execute(query)]

    def _event(self, conn: Connection, job_id: str, kind: str, data: dict[str, Any]) -> None:
        conn.execute(
            events.insert().values(
                job_id=job_id, kind=kind, data=json.dumps(data), created_at=time.time()
            )
        )

    # -- cancelling -------------------------------------------------------------------

    def cancel(self, job_id: str) -> JobRow | None:
        """A queued job ends ``cancelled`` at once; a running one is asked to stop."""
        now = time.time()
        with self._begin() as conn:
            done = conn.execute(
                jobs.update()
                .where(jobs.c.id == job_id, jobs.c.state == QUEUED)
                .values(
                    state=CANCELLED,
                    finished_at=now,
                    cancel_requested=True,
                    version=jobs.c.version + 1,
                )
            ).rowcount
            if done:
                self._event(conn, job_id, "state", {"state": CANCELLED})
            else:
                conn.execute(
                    jobs.update()
                    .where(jobs.c.id == job_id, jobs.c.state == RUNNING)
                    .values(cancel_requested=True, version=jobs.c.version + 1)
                )
        return self.get(job_id)

    # -- workers ----------------------------------------------------------------------

    def reap_expired(self, now: float | None = None) -> int:
        """Put jobs whose lease expired back in the queue, or fail them after their
        last attempt; returns how many."""
        now = time.time() if now is None else now
        expired = sa.and_(jobs.c.state == RUNNING, jobs.c.lease_expires < now)
        with self._begin() as conn:
            lost = [
                r[0]
                for r in conn.execute(
                    sa.select(jobs.c.id).where(expired, jobs.c.attempts >= jobs.c.max_attempts)
                )
            ]
            retried = [
                r[0]
                for r in conn.execute(
                    sa.select(jobs.c.id).where(expired, jobs.c.attempts < jobs.c.max_attempts)
                )
            ]
            if lost:
                conn.execute(
                    jobs.update()
                    .where(jobs.c.id.in_(lost), expired)
                    .values(
                        state=FAILED,
                        finished_at=now,
                        lease_token=None,
                        error_kind="worker_lost",
                        error_message="the worker stopped answering on every attempt",
                        version=jobs.c.version + 1,
                    )
                )
                for job_id in lost:
                    self._event(conn, job_id, "state", {"state": FAILED})
            if retried:
                conn.execute(
                    jobs.update()
                    .where(jobs.c.id.in_(retried), expired)
                    .values(
                        state=QUEUED, lease_token=None, progress=None, version=jobs.c.version + 1
                    )
                )
                for job_id in retried:
                    self._event(conn, job_id, "state", {"state": QUEUED, "retry": True})
        return len(lost) + len(retried)

    def claim(
        self,
        worker: str,
        batch_size: int,
        lease_seconds: float,
        job_ids: Sequence[str] | None = None,
    ) -> Claim | None:
        """Take up to ``batch_size`` queued jobs that share the oldest queued job's batch
        key (or, given ``job_ids``, those of them still queued) under a new lease."""
        self.reap_expired()
        token = uuid.uuid4().hex
        now = time.time()
        queued = jobs.c.state == QUEUED
        if job_ids is None:
            oldest = (
                sa.select(jobs.c.batch_key)
                .where(queued)
                .order_by(jobs.c.created_at, jobs.c.id)
                .limit(1)
                .scalar_subquery()
            )
            chosen = sa.and_(queued, jobs.c.batch_key == oldest)
        else:
            chosen = sa.and_(queued, jobs.c.id.in_(list(job_ids)))
        # A CTE, materialized once: PostgreSQL may re-run an IN (subquery ... LIMIT)
        # per row and take more than batch_size jobs.
        pick = (
            sa.select(jobs.c.id)
            .where(chosen)
            .order_by(jobs.c.created_at, jobs.c.id)
            .limit(batch_size)
            .with_for_update(skip_locked=True)
            .cte("picked")
        )
        with self._begin() as conn:
            conn.execute(
                jobs.update()
                .where(jobs.c.id == pick.c.id, queued)
                .values(
                    state=RUNNING,
                    lease_token=token,
                    lease_expires=now + lease_seconds,
                    worker=worker,
                    attempts=jobs.c.attempts + 1,
                    started_at=now,
                    version=jobs.c.version + 1,
                )
            )
            rows = [
                _decode(r)
                for r in conn.execute(
                    sa.select(jobs).where(jobs.c.lease_token == token).order_by(jobs.c.created_at)
                )
            ]
            for row in rows:
                self._event(conn, row.id, "state", {"state": RUNNING, "attempt": row.attempts})
        # (rowcount is no guide: SQLite's UPDATE ... FROM reports rows that matched none.)
        return Claim(token, tuple(rows)) if rows else None

    def release(self, token: str) -> int:
        """Put the jobs still held under a lease back in the queue, this attempt not
        counted (a worker shutting down on purpose); returns how many."""
        with self._begin() as conn:
            ids = self._held_ids(conn, token)
            if ids:
                conn.execute(
                    jobs.update()
                    .where(jobs.c.id.in_(ids), jobs.c.lease_token == token)
                    .values(
                        state=QUEUED,
                        lease_token=None,
                        progress=None,
                        attempts=jobs.c.attempts - 1,
                        version=jobs.c.version + 1,
                    )
                )
                for job_id in ids:
                    self._event(conn, job_id, "state", {"state": QUEUED, "released": True})
        return len(ids)

    @staticmethod
    def _under_lease(token: str) -> Any:
        """The rows still running under lease ``token``."""
        return sa.and_(jobs.c.lease_token == token, jobs.c.state == RUNNING)

    def _held(self, job_id: str, token: str) -> Any:
        return sa.and_(jobs.c.id == job_id, self._under_lease(token))

    def _held_ids(self, conn: Connection, token: str) -> list[str]:
        return [r[0] for r in conn.execute(sa.select(jobs.c.id).where(self._under_lease(token)))]

    def heartbeat(self, token: str, lease_seconds: float) -> set[str]:
        """Extend the lease; returns the ids still held under it."""
        with self._begin() as conn:
            conn.execute(
                jobs.update()
                .where(self._under_lease(token))
                .values(lease_expires=time.time() + lease_seconds)
            )
            return set(self._held_ids(conn, token))

    def report_progress(self, job_id: str, token: str, progress: dict[str, Any]) -> bool | None:
        """Record a progress update; returns whether cancellation was asked, or None
        when the lease is no longer held (stop: the job is someone else's now)."""
        with self._begin() as conn:
            held = conn.execute(
                jobs.update()
                .where(self._held(job_id, token))
                .values(progress=json.dumps(progress), version=jobs.c.version + 1)
            ).rowcount
            if not held:
                return None
            self._event(conn, job_id, "progress", progress)
            cancel = conn.execute(
                sa.select(jobs.c.cancel_requested).where(jobs.c.id == job_id)
            ).scalar_one()
        return bool(cancel)

    def finish(
        self,
        job_id: str,
        token: str,
        state: str,
        *,
        termination: dict[str, Any] | None = None,
        validity: dict[str, Any] | None = None,
        error: tuple[str, str] | None = None,
        result_dir: str | None = None,
        solve_seconds: float | None = None,
        batch_size: int | None = None,
    ) -> bool:
        """End a held job; False (nothing written) when the lease was lost."""
        if state not in FINISHED:
            raise ValueError(f"a job finishes succeeded, failed or cancelled, not {state!r}")
        with self._begin() as conn:
            done = conn.execute(
                jobs.update()
                .where(self._held(job_id, token))
                .values(
                    state=state,
                    finished_at=time.time(),
                    lease_token=None,
                    termination=None if termination is None else json.dumps(termination),
                    validity=None if validity is None else json.dumps(validity),
                    error_kind=None if error is None else error[0],
                    error_message=None if error is None else error[1],
                    result_dir=result_dir,
                    solve_seconds=solve_seconds,
                    batch_size=batch_size,
                    version=jobs.c.version + 1,
                )
            ).rowcount
            if done:
                final: dict[str, Any] = {"state": state}
                if error is not None:
                    final["error"] = {"kind": error[0], "message": error[1]}
                if termination is not None:
                    final["termination"] = termination.get("status")
                self._event(conn, job_id, "state", final)
        return bool(done)
