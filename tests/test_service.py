"""The service end to end: a real ``lowdim serve`` on 127.0.0.1 with spawned workers
running the real solver over the real motion database, driven over HTTP."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from httpx_sse import connect_sse

from schemas.spec import JobSpec
from solver.body import build_body
from solver.bvh import parse_bvh
from solver.check import check_motion
from solver.database import MotionDatabase
from tests.service_fixtures import Service, create_key, quick_jump, standing_still, wait_for

pytestmark = pytest.mark.slow
FINISHED = ("succeeded", "failed", "cancelled")


@pytest.fixture(scope="module")
def db(mocap_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> MotionDatabase:
    return MotionDatabase(mocap_dir, cache_dir=tmp_path_factory.mktemp("cache"))


def quick_spec(db: MotionDatabase, seconds: float) -> JobSpec:
    return quick_jump(db, seconds)


def service_env(mocap_dir: Path, cache: Path, **extra: str) -> dict[str, str]:
    return {
        "LOWDIM_MOCAP_DIR": str(mocap_dir),
        "LOWDIM_CACHE_DIR": str(cache),
        "LOWDIM_LEASE_SECONDS": "2",
        "LOWDIM_POLL_SECONDS": "0.2",
        **extra,
    }


@pytest.fixture(scope="module")
def service(mocap_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Service]:
    folder = tmp_path_factory.mktemp("service")
    running = Service(folder / "var", service_env(mocap_dir, folder / "cache")).start()
    yield running
    running.stop()


@pytest.fixture(scope="module")
def alice(service: Service) -> Iterator[httpx.Client]:
    with service.client(create_key(service.data_dir, "alice")) as client:
        yield client


def submit(client: httpx.Client, spec: JobSpec, **headers: str) -> dict[str, object]:
    response = client.post(
        "/v1/jobs",
        content=spec.model_dump_json(),
        headers={"Content-Type": "application/json", **headers},
    )
    assert response.status_code == 202, response.text
    assert response.headers["Location"] == f"/v1/jobs/{response.json()['id']}"
    job: dict[str, object] = response.json()
    return job


def test_submit_follow_and_download_a_solved_motion(
    service: Service, alice: httpx.Client, db: MotionDatabase
) -> None:
    spec = quick_spec(db, 4.0)
    job = submit(alice, spec)
    assert job["state"] in ("queued", "running")
    events = []
    with connect_sse(alice, "GET", f"/v1/jobs/{job['id']}/events") as source:
        for event in source.iter_sse():
            events.append((event.event, json.loads(event.data)))
            if event.event == "state" and events[-1][1]["state"] in FINISHED:
                break
    kinds = [k for k, _ in events]
    assert "progress" in kinds and events[-1] == ("state", events[-1][1])
    assert events[-1][1]["state"] == "succeeded"
    progress = [d for k, d in events if k == "progress"]
    assert all(0 <= p["fraction"] <= 1 and p["stage"] in (1, 2) for p in progress)

    final = alice.get(f"/v1/jobs/{job['id']}")
    assert "Retry-After" not in final.headers
    body = final.json()
    assert body["termination"]["status"] in ("converged", "time_limit", "infeasible")
    assert body["termination"]["stages"][0]["stage"] == 1
    bvh = alice.get(f"/v1/jobs/{job['id']}/result.bvh")
    assert bvh.status_code == 200
    motion = parse_bvh(bvh.content, length_unit=0.01)
    assert motion.num_frames == round(sum(p.duration or 0 for p in spec.phases) * 30.0) + 1
    # `lowdim check` of the downloaded file says what the job's validity summary says.
    record = db.get("13_11")
    check = check_motion(motion, spec, build_body(motion.skeleton, record.convention, 70.0), db=db)
    assert body["validity"] == {"passed": check.passed, "failures": list(check.failures)}
    report = alice.get(f"/v1/jobs/{job['id']}/report.json").json()
    assert report["validity"]["passed"] == check.passed
    assert len(report["series"]["times_s"]) == len(report["series"]["com_m"])


def test_a_converged_job_downloads_a_motion_that_passes_check(
    service: Service, alice: httpx.Client, db: MotionDatabase
) -> None:
    spec = standing_still(db)
    job = wait_for(alice, str(submit(alice, spec)["id"]), FINISHED, timeout=240.0)
    assert job["state"] == "succeeded", job
    assert job["termination"]["converged"] is True
    assert [s["status"] for s in job["termination"]["stages"]] == ["converged", "converged"]
    bvh = alice.get(f"/v1/jobs/{job['id']}/result.bvh")
    motion = parse_bvh(bvh.content, length_unit=0.01)
    record = db.get("13_11")
    check = check_motion(motion, spec, build_body(motion.skeleton, record.convention, 70.0), db=db)
    assert check.passed, check.failures
    assert job["validity"] == {"passed": True, "failures": []}


def test_another_key_sees_none_of_alices_jobs(
    service: Service, alice: httpx.Client, db: MotionDatabase
) -> None:
    job = submit(alice, quick_spec(db, 2.0))
    with service.client(create_key(service.data_dir, "bob")) as bob:
        for path in ("", "/result.bvh", "/report.json", "/events"):
            assert bob.get(f"/v1/jobs/{job['id']}{path}").status_code == 404, path
        assert bob.post(f"/v1/jobs/{job['id']}:cancel").status_code == 404
        assert bob.get("/v1/jobs").json()["jobs"] == []
    with service.client(create_key(service.data_dir, "ops", admin=True)) as admin:
        assert admin.get(f"/v1/jobs/{job['id']}").status_code == 200
    wait_for(alice, str(job["id"]), FINISHED)


def test_bad_requests_are_problem_details(
    service: Service, alice: httpx.Client, db: MotionDatabase
) -> None:
    spec = quick_spec(db, 2.0)
    anonymous = httpx.get(f"{service.url}/v1/jobs")
    assert anonymous.status_code == 401
    assert anonymous.headers["content-type"] == "application/problem+json"
    broken = json.loads(spec.model_dump_json())
    broken["phases"][0]["duration"] = -1
    bad = alice.post("/v1/jobs", json=broken)
    assert bad.status_code == 422
    assert bad.headers["content-type"] == "application/problem+json"
    assert ["body", "phases", "0", "duration"] in [e["location"] for e in bad.json()["errors"]]
    unknown = json.loads(spec.model_dump_json())
    unknown["character"]["clip"] = "99_99"
    missing = alice.post("/v1/jobs", json=unknown)
    assert missing.status_code == 422
    assert missing.json()["errors"][0]["location"] == ["body", "character", "clip"]
    huge = alice.post(
        "/v1/jobs",
        content=b"{" + b" " * 2_000_000 + b"}",
        headers={"Content-Type": "application/json"},
    )
    assert huge.status_code == 413
    assert alice.get("/v1/jobs/nope").status_code == 404
    assert alice.get("/v1/jobs", params={"page_token": "!!"}).status_code == 400


def test_an_idempotency_key_replays_and_refuses_another_body(
    alice: httpx.Client, db: MotionDatabase
) -> None:
    spec = quick_spec(db, 2.0)
    first = submit(alice, spec, **{"Idempotency-Key": "jump-1"})
    again = submit(alice, spec, **{"Idempotency-Key": "jump-1"})
    assert again["id"] == first["id"]
    other = spec.model_copy(update={"name": "another"})
    clash = alice.post(
        "/v1/jobs",
        content=other.model_dump_json(),
        headers={"Content-Type": "application/json", "Idempotency-Key": "jump-1"},
    )
    assert clash.status_code == 422
    wait_for(alice, str(first["id"]), FINISHED)


def test_etag_and_retry_after_while_running(alice: httpx.Client, db: MotionDatabase) -> None:
    job = submit(alice, quick_spec(db, 3.0))
    first = alice.get(f"/v1/jobs/{job['id']}")
    if first.json()["state"] not in FINISHED:
        assert first.headers["Retry-After"].isdigit()
    same = alice.get(f"/v1/jobs/{job['id']}", headers={"If-None-Match": first.headers["ETag"]})
    assert same.status_code in (200, 304)  # 200 only when the job moved in between
    done = wait_for(alice, str(job["id"]), FINISHED)
    last = alice.get(f"/v1/jobs/{done['id']}")
    again = alice.get(f"/v1/jobs/{done['id']}", headers={"If-None-Match": last.headers["ETag"]})
    assert again.status_code == 304


def test_cancelling_a_running_job_keeps_its_best_motion(
    alice: httpx.Client, db: MotionDatabase
) -> None:
    job = submit(alice, quick_spec(db, 120.0))
    deadline = time.monotonic() + 60
    while alice.get(f"/v1/jobs/{job['id']}").json().get("progress") is None:
        assert time.monotonic() < deadline
        time.sleep(0.2)
    assert alice.post(f"/v1/jobs/{job['id']}:cancel").status_code == 200
    done = wait_for(alice, str(job["id"]), FINISHED, timeout=30)
    assert done["state"] == "cancelled"
    assert alice.get(f"/v1/jobs/{job['id']}/result.bvh").status_code == 200
    assert alice.post(f"/v1/jobs/{job['id']}:cancel").status_code == 409


def test_a_killed_worker_is_replaced_and_its_job_retried(
    service: Service, alice: httpx.Client, db: MotionDatabase
) -> None:
    import os
    import signal

    job = submit(alice, quick_spec(db, 5.0))
    deadline = time.monotonic() + 60
    while alice.get(f"/v1/jobs/{job['id']}").json().get("progress") is None:
        assert time.monotonic() < deadline
        time.sleep(0.1)
    (pid,) = service.worker_pids()
    os.kill(pid, signal.SIGKILL)
    done = wait_for(alice, str(job["id"]), FINISHED, timeout=90)
    assert done["state"] == "succeeded" and done["attempts"] == 2
    assert service.worker_pids() != [pid]
    listed = [j["id"] for j in alice.get("/v1/jobs", params={"page_size": 100}).json()["jobs"]]
    assert listed.count(job["id"]) == 1


def test_health_and_metrics(service: Service) -> None:
    assert httpx.get(f"{service.url}/healthz").json() == {"status": "ok"}
    assert httpx.get(f"{service.url}/readyz").status_code == 200
    text = httpx.get(f"{service.url}/metrics").text
    for name in (
        "lowdim_queue_depth",
        'lowdim_jobs{state="succeeded"}',
        "lowdim_solve_seconds_count",
        "lowdim_batch_size_bucket",
    ):
        assert name in text


def test_killing_the_whole_service_loses_no_job(
    mocap_dir: Path, tmp_path: Path, db: MotionDatabase
) -> None:
    """SIGKILL to uvicorn and its workers mid-solve, then a restart over the same data
    folder: every job finishes, finished results are still there."""
    env = service_env(mocap_dir, tmp_path / "cache")
    first = Service(tmp_path / "var", env).start()
    assert first.admin_token is not None
    with first.client(first.admin_token) as client:
        done = submit(client, quick_spec(db, 2.0))
        wait_for(client, str(done["id"]), FINISHED)
        pending = [submit(client, quick_spec(db, 3.0))["id"] for _ in range(2)]
        deadline = time.monotonic() + 60
        while client.get(f"/v1/jobs/{pending[0]}").json()["state"] != "running":
            assert time.monotonic() < deadline
            time.sleep(0.1)
    first.kill_tree()
    second = Service(tmp_path / "var", env, workers=1)
    second.port = first.port
    second.url = first.url
    second.start()
    try:
        assert second.admin_token is None  # the key of the first run still holds
        with second.client(first.admin_token) as client:
            for job_id in [done["id"], *pending]:
                final = wait_for(client, str(job_id), FINISHED, timeout=120)
                assert final["state"] == "succeeded", final
                assert client.get(f"/v1/jobs/{job_id}/result.bvh").status_code == 200
    finally:
        second.stop()
