"""Scale-out mode for real: the job table in PostgreSQL, Celery workers over RabbitMQ
(both on 127.0.0.1), the API from ``lowdim serve`` with no embedded workers."""

from __future__ import annotations

import os
import secrets
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import psutil
import pytest
from kombu import Connection

from schemas.spec import JobSpec
from solver.bvh import parse_bvh
from solver.database import MotionDatabase
from tests.service_fixtures import Service, postgres_database, quick_jump, wait_for

pytestmark = pytest.mark.slow
BROKER = os.environ.get("LOWDIM_TEST_BROKER", "amqp://guest:guest@127.0.0.1:5672//")
FINISHED = ("succeeded", "failed", "cancelled")


class CeleryWorkers:
    """``lowdim worker --celery`` in its own process group."""

    def __init__(self, env: dict[str, str], log: Path) -> None:
        self.env, self.log = env, log
        self.process: subprocess.Popen[bytes] | None = None

    def start(self) -> CeleryWorkers:
        command = [str(Path(sys.executable).with_name("lowdim")), "worker", "--celery"]
        with open(self.log, "a") as log:
            self.process = subprocess.Popen(
                command, env=self.env, stdout=log, stderr=log, start_new_session=True
            )
        deadline = time.monotonic() + 60
        while not self.pool_pids():
            assert self.process.poll() is None, self.log.read_text()
            assert time.monotonic() < deadline, self.log.read_text()
            time.sleep(0.2)
        return self

    def pool_pids(self) -> list[int]:
        assert self.process is not None
        try:
            return [c.pid for c in psutil.Process(self.process.pid).children()]
        except psutil.NoSuchProcess:
            return []

    def stop(self) -> None:
        assert self.process is not None
        os.killpg(self.process.pid, signal.SIGTERM)
        try:
            self.process.wait(20)
        except subprocess.TimeoutExpired:
            os.killpg(self.process.pid, signal.SIGKILL)
            self.process.wait()


@pytest.fixture(scope="module")
def cluster(
    mocap_dir: Path, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[tuple[Service, CeleryWorkers]]:
    folder = tmp_path_factory.mktemp("celery")
    queue = f"lowdim-test-{secrets.token_hex(4)}"
    with postgres_database() as url:
        env = {
            **os.environ,
            "LOWDIM_MOCAP_DIR": str(mocap_dir),
            "LOWDIM_CACHE_DIR": str(folder / "cache"),
            "LOWDIM_DATA_DIR": str(folder / "var"),
            "LOWDIM_DATABASE_URL": url,
            "LOWDIM_BROKER_URL": BROKER,
            "LOWDIM_CELERY_QUEUE": queue,
            "LOWDIM_LEASE_SECONDS": "2",
        }
        api = Service(folder / "var", env, workers=0).start()
        workers = CeleryWorkers(env, folder / "celery.log").start()
        try:
            yield api, workers
        finally:
            workers.stop()
            api.stop()
            with Connection(BROKER) as conn:
                conn.default_channel.queue_delete(queue)


def quick_spec(mocap_dir: Path, cache: Path, seconds: float) -> JobSpec:
    return quick_jump(MotionDatabase(mocap_dir, cache_dir=cache), seconds)


def _submit(client: httpx.Client, spec: JobSpec) -> str:
    response = client.post(
        "/v1/jobs", content=spec.model_dump_json(), headers={"Content-Type": "application/json"}
    )
    assert response.status_code == 202, response.text
    return str(response.json()["id"])


def test_a_job_solved_by_a_celery_worker_over_postgresql(
    cluster: tuple[Service, CeleryWorkers], mocap_dir: Path, tmp_path: Path
) -> None:
    api, _ = cluster
    assert api.admin_token is not None
    with api.client(api.admin_token) as client:
        job_id = _submit(client, quick_spec(mocap_dir, tmp_path, 3.0))
        done = wait_for(client, job_id, FINISHED, timeout=120)
        assert done["state"] == "succeeded" and done["attempts"] == 1
        bvh = client.get(f"/v1/jobs/{job_id}/result.bvh")
        assert bvh.status_code == 200
        assert parse_bvh(bvh.content, length_unit=0.01).num_frames > 0


def test_a_celery_worker_killed_mid_solve_loses_no_job(
    cluster: tuple[Service, CeleryWorkers], mocap_dir: Path, tmp_path: Path
) -> None:
    api, workers = cluster
    assert api.admin_token is not None
    with api.client(api.admin_token) as client:
        job_id = _submit(client, quick_spec(mocap_dir, tmp_path, 5.0))
        deadline = time.monotonic() + 90
        while client.get(f"/v1/jobs/{job_id}").json().get("progress") is None:
            assert time.monotonic() < deadline
            time.sleep(0.1)
        (pid,) = workers.pool_pids()
        os.kill(pid, signal.SIGKILL)
        done = wait_for(client, job_id, FINISHED, timeout=120)
        assert done["state"] == "succeeded" and done["attempts"] == 2, done
