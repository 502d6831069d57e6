"""The job table on SQLite and on PostgreSQL (the local server, for real): keys,
idempotent submission, batched claims by lease, expiry, stale writes, cancellation,
pagination."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import pytest

from service.store import (
    CANCELLED,
    FAILED,
    QUEUED,
    RUNNING,
    SUCCEEDED,
    IdempotencyConflictError,
    JobStore,
)
from tests.service_fixtures import postgres_database, sqlite_database


@pytest.fixture(params=["sqlite", "postgresql"])
def store(request: pytest.FixtureRequest, tmp_path) -> Iterator[JobStore]:
    if request.param == "sqlite":
        made = JobStore(sqlite_database(tmp_path))
        made.create_tables()
        yield made
        made.close()
        return
    with postgres_database() as url:
        made = JobStore(url)
        made.create_tables()
        yield made
        made.close()


def submit(store: JobStore, owner: str = "alice", key: str = "k", spec: str = "{}", **kw):
    row, _ = store.submit(owner, "job", spec, kw.pop("batch_key", key), 3, **kw)
    return row


def test_keys_authenticate_only_their_secret(store: JobStore) -> None:
    key, token = store.create_key("alice")
    assert store.authenticate(token) == key
    assert store.authenticate(token[:-1] + ("A" if token[-1] != "A" else "B")) is None
    assert store.authenticate("ldk_" + key.id) is None
    assert store.authenticate("nonsense") is None
    assert store.count_keys() == 1


def test_an_idempotency_key_replays_the_same_job_and_refuses_another_body(
    store: JobStore,
) -> None:
    first, created = store.submit("alice", "a", '{"x": 1}', "b", 3, idempotency_key="one")
    again, created_again = store.submit("alice", "a", '{"x": 1}', "b", 3, idempotency_key="one")
    assert created and not created_again and again.id == first.id
    with pytest.raises(IdempotencyConflictError):
        store.submit("alice", "a", '{"x": 2}', "b", 3, idempotency_key="one")
    # Keys are scoped per owner.
    other, created_other = store.submit("bob", "a", '{"x": 2}', "b", 3, idempotency_key="one")
    assert created_other and other.id != first.id


def test_jobs_are_scoped_to_their_owner(store: JobStore) -> None:
    job = submit(store, "alice")
    assert store.get(job.id, owner="alice") is not None
    assert store.get(job.id, owner="bob") is None
    assert [r.id for r in store.list_jobs("bob", 10)] == []


def test_a_claim_takes_the_oldest_jobs_of_one_batch_key(store: JobStore) -> None:
    a1 = submit(store, batch_key="A")
    submit(store, batch_key="B")
    a2 = submit(store, batch_key="A")
    a3 = submit(store, batch_key="A")
    claim = store.claim("w", batch_size=2, lease_seconds=30)
    assert claim is not None
    assert [j.id for j in claim.jobs] == [a1.id, a2.id]
    assert all(j.state == RUNNING and j.attempts == 1 for j in claim.jobs)
    rest = store.claim("w", batch_size=5, lease_seconds=30)
    assert rest is not None and [j.batch_key for j in rest.jobs] == ["B"]
    last = store.claim("w", batch_size=5, lease_seconds=30)
    assert last is not None and [j.id for j in last.jobs] == [a3.id]
    assert store.claim("w", batch_size=5, lease_seconds=30) is None


def test_concurrent_claims_never_share_a_job(store: JobStore) -> None:
    ids = {submit(store, batch_key=f"k{i % 3}").id for i in range(40)}
    taken: list[str] = []
    lock = threading.Lock()

    def claimer() -> None:
        while (claim := store.claim("w", batch_size=3, lease_seconds=30)) is not None:
            with lock:
                taken.extend(j.id for j in claim.jobs)

    threads = [threading.Thread(target=claimer) for _ in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(taken) == sorted(ids)


def test_an_expired_lease_requeues_then_fails_and_refuses_the_stale_write(
    store: JobStore,
) -> None:
    job = submit(store)
    first = store.claim("w1", 1, lease_seconds=0.05)
    assert first is not None
    time.sleep(0.1)
    second = store.claim("w2", 1, lease_seconds=30)
    assert second is not None and second.jobs[0].id == job.id
    assert second.jobs[0].attempts == 2
    # The first worker comes back late: nothing it writes lands.
    assert store.report_progress(job.id, first.token, {"stage": 1}) is None
    assert not store.finish(job.id, first.token, SUCCEEDED)
    assert store.heartbeat(first.token, 30) == set()
    assert store.heartbeat(second.token, 30) == {job.id}
    assert store.finish(job.id, second.token, SUCCEEDED, termination={"status": "converged"})
    row = store.get(job.id)
    assert row is not None and row.state == SUCCEEDED and row.attempts == 2


def test_a_job_whose_workers_all_vanish_ends_worker_lost(store: JobStore) -> None:
    job = submit(store)
    for _ in range(3):
        assert store.claim("w", 1, lease_seconds=0.01) is not None
        time.sleep(0.03)
    assert store.claim("w", 1, lease_seconds=30) is None
    row = store.get(job.id)
    assert row is not None and row.state == FAILED and row.error_kind == "worker_lost"
    kinds = [d["state"] for _, k, d in store.events_after(job.id, 0) if k == "state"]
    assert kinds == [QUEUED, RUNNING, QUEUED, RUNNING, QUEUED, RUNNING, FAILED]


def test_a_released_claim_does_not_count_as_an_attempt(store: JobStore) -> None:
    job = submit(store)
    claim = store.claim("w", 1, lease_seconds=30)
    assert claim is not None and store.release(claim.token) == 1
    row = store.get(job.id)
    assert row is not None and row.state == QUEUED and row.attempts == 0


def test_cancel_ends_a_queued_job_and_flags_a_running_one(store: JobStore) -> None:
    queued = submit(store, batch_key="a")
    running = submit(store, batch_key="b")
    claim = store.claim("w", 1, 30, job_ids=[running.id])
    assert claim is not None
    cancelled = store.cancel(queued.id)
    assert cancelled is not None and cancelled.state == CANCELLED
    flagged = store.cancel(running.id)
    assert flagged is not None and flagged.state == RUNNING and flagged.cancel_requested
    assert store.report_progress(running.id, claim.token, {"stage": 1}) is True


def test_pages_walk_every_job_newest_first(store: JobStore) -> None:
    ids = [submit(store).id for _ in range(7)]
    seen: list[str] = []
    after = None
    while True:
        page = store.list_jobs("alice", 3, after)
        seen += [r.id for r in page]
        if len(page) < 3:
            break
        after = (page[-1].created_at, page[-1].id)
    assert seen == list(reversed(ids))
    assert store.counts_by_state()[QUEUED] == 7
