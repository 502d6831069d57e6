"""Job tables for the service tests: a fresh SQLite file, or a fresh PostgreSQL
database on the local server (dropped afterwards)."""

from __future__ import annotations

import os
import secrets
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx
import psutil
import psycopg

from schemas.spec import JobSpec
from solver.database import MotionDatabase
from tests.specs import sketch_13_11

POSTGRES = os.environ.get("LOWDIM_TEST_POSTGRES", "postgresql://postgres@127.0.0.1:5432")


@contextmanager
def postgres_database() -> Iterator[str]:
    """The URL of a new, empty PostgreSQL database."""
    name = f"lowdim_test_{secrets.token_hex(4)}"
    with psycopg.connect(f"{POSTGRES}/postgres", autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    try:
        yield f"{POSTGRES}/{name}"
    finally:
        with psycopg.connect(f"{POSTGRES}/postgres", autocommit=True) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


def sqlite_database(folder: Path) -> str:
    return f"sqlite:///{folder / 'lowdim.db'}"


class Service:
    """A real ``lowdim serve`` (uvicorn and spawned workers) on 127.0.0.1, in its own
    process group so that a test can kill the whole tree at once."""

    def __init__(self, data_dir: Path, env: dict[str, str] | None = None, workers: int = 1):
        self.data_dir = data_dir
        self.env = {**os.environ, **(env or {})}
        self.workers = workers
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.process: subprocess.Popen[bytes] | None = None
        self.admin_token: str | None = None
        self.log = data_dir / f"serve-{self.port}.log"

    def start(self, timeout: float = 60.0) -> Service:
        self.data_dir.mkdir(parents=True, exist_ok=True)
        command = [
            str(Path(sys.executable).with_name("lowdim")),
            "serve",
            "--port",
            str(self.port),
            "--data-dir",
            str(self.data_dir),
            "--workers",
            str(self.workers),
        ]
        self.out = self.data_dir / f"serve-{self.port}-{time.time_ns()}.out"
        with open(self.log, "a") as log, open(self.out, "w") as out:
            self.process = subprocess.Popen(
                command, env=self.env, stdout=out, stderr=log, start_new_session=True
            )
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                if httpx.get(f"{self.url}/readyz", timeout=1.0).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if self.process.poll() is not None:
                raise RuntimeError(f"lowdim serve exited: {self.log.read_text()}")
            time.sleep(0.2)
        else:
            raise RuntimeError(f"lowdim serve did not become ready: {self.log.read_text()}")
        first = self._first_key_line()
        if first is not None:
            self.admin_token = first
        return self

    def _first_key_line(self) -> str | None:
        """The admin key ``serve`` prints when the data folder has none yet."""
        text = self.out.read_text()
        tokens = [w for w in text.split() if w.startswith("ldk_")]
        return tokens[0] if tokens else None

    def worker_pids(self) -> list[int]:
        assert self.process is not None
        return [
            p.pid
            for p in psutil.Process(self.process.pid).children(recursive=True)
            if "spawn_main" in " ".join(p.cmdline())
        ]

    def kill_tree(self) -> None:
        """SIGKILL to uvicorn and every worker at once."""
        assert self.process is not None
        os.killpg(self.process.pid, signal.SIGKILL)
        self.process.wait()

    def stop(self) -> None:
        if self.process is None or self.process.poll() is not None:
            return
        self.process.terminate()
        try:
            self.process.wait(20)
        except subprocess.TimeoutExpired:
            os.killpg(self.process.pid, signal.SIGKILL)
            self.process.wait()

    def client(self, token: str) -> httpx.Client:
        return httpx.Client(
            base_url=self.url, headers={"Authorization": f"Bearer {token}"}, timeout=30.0
        )


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def create_key(data_dir: Path, name: str, admin: bool = False) -> str:
    command = [str(Path(sys.executable).with_name("lowdim")), "keys", "create", name]
    command += ["--data-dir", str(data_dir)] + (["--admin"] if admin else [])
    done = subprocess.run(command, capture_output=True, text=True, check=True)
    return done.stdout.split()[0]


def wait_for(
    client: httpx.Client, job_id: str, states: tuple[str, ...], timeout: float = 90.0
) -> dict[str, object]:
    """Poll the job until its state is one of ``states``."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job: dict[str, object] = client.get(f"/v1/jobs/{job_id}").json()
        if job["state"] in states:
            return job
        time.sleep(0.2)
    raise AssertionError(f"job {job_id} never reached {states}: {job}")


def quick_jump(db: MotionDatabase, seconds: float) -> JobSpec:
    """The forward jump of clip 13_11 sketched from the clip, coarse (15 samples/s,
    K = 10, output at 30 fps), under a wall-clock limit: a real solve of a few seconds."""
    made = sketch_13_11(db, sample_fps=15.0, control_points=10, time_limit_s=seconds)
    return made.model_copy(update={"output_fps": 30.0, "name": "quick jump"})


def standing_still(db: MotionDatabase) -> JobSpec:
    """Half a second of 13_11's standing start sketched from the clip (one double
    support, 10 samples/s, K = 5, output at 30 fps): a solve that converges in both
    stages and passes ``lowdim check``, in seconds."""
    made = sketch_13_11(db, frames=61, sample_fps=10.0, control_points=5, time_limit_s=120.0)
    return made.model_copy(update={"output_fps": 30.0, "name": "standing"})
