"""``lowdim serve``, ``lowdim worker`` and ``lowdim keys``: running the service."""

from __future__ import annotations

import multiprocessing
import os
import sys
import threading
import time
from multiprocessing.process import BaseProcess
from pathlib import Path
from typing import Annotated

import typer

from service.config import Settings, get_settings
from service.store import JobStore

keys_app = typer.Typer(help="API keys of the service.", no_args_is_help=True)

DataDir = Annotated[
    Path | None,
    typer.Option(help="Job table and results [default: $LOWDIM_DATA_DIR, else ./var]."),
]


def _settings(data_dir: Path | None, **overrides: object) -> Settings:
    base = get_settings()
    update = {k: v for k, v in overrides.items() if v is not None}
    if data_dir is not None:
        update["data_dir"] = data_dir
    settings = base.model_copy(update=update)
    settings.results_dir.mkdir(parents=True, exist_ok=True)
    return settings


def _store(settings: Settings) -> JobStore:
    store = JobStore(settings.job_database_url)
    store.create_tables()
    return store


class Supervisor:
    """Worker processes (spawned: a crashing solve cannot take the API down), each
    restarted when it dies."""

    def __init__(self, settings: Settings, count: int) -> None:
        self.settings = settings
        self.count = count
        self.context = multiprocessing.get_context("spawn")
        self.processes: list[BaseProcess] = []
        self.stopping = threading.Event()
        self.watcher = threading.Thread(target=self._watch, daemon=True)

    def _spawn(self, index: int) -> BaseProcess:
        from service.worker import worker_main

        name = f"worker-{index}@{os.getpid()}"
        process = self.context.Process(
            target=worker_main,
            args=(self.settings.model_dump_json(), name, os.getpid()),
            name=name,
            daemon=False,
        )
        process.start()
        return process

    def start(self) -> None:
        self.processes = [self._spawn(i) for i in range(self.count)]
        self.watcher.start()

    def _watch(self) -> None:
        while not self.stopping.wait(0.5):
            for i, process in enumerate(self.processes):
                if process.exitcode is not None and not self.stopping.is_set():
                    typer.echo(
                        f"worker {process.name} exited ({process.exitcode}); restarting", err=True
                    )
                    self.processes[i] = self._spawn(i)

    def stop(self, grace: float = 10.0) -> None:
        """SIGTERM (the workers put their jobs back in the queue), then SIGKILL."""
        self.stopping.set()
        for process in self.processes:
            if process.exitcode is None:
                process.terminate()
        deadline = time.monotonic() + grace
        for process in self.processes:
            process.join(max(0.0, deadline - time.monotonic()))
            if process.exitcode is None:
                process.kill()
                process.join()

    def pids(self) -> list[int]:
        return [p.pid for p in self.processes if p.pid is not None]


def serve(
    host: Annotated[str, typer.Option(help="Interface to listen on.")] = "127.0.0.1",
    port: Annotated[int, typer.Option(help="TCP port.")] = 8000,
    data_dir: DataDir = None,
    workers: Annotated[
        int | None,
        typer.Option(help="Worker processes [default: $LOWDIM_WORKERS, else 1; 0: API only]."),
    ] = None,
) -> None:
    """Run the HTTP API and its worker processes over one data folder.

    With no API key yet, an admin key is created and printed (local development).
    With LOWDIM_BROKER_URL set, jobs go to Celery workers and none are started here.

    Example: lowdim serve --port 8000 --data-dir ./var --workers 2
    """
    import uvicorn

    from service.api import create_app

    settings = _settings(data_dir, workers=workers)
    store = _store(settings)
    if store.count_keys() == 0:
        _key, token = store.create_key("dev", admin=True)
        typer.echo(f"no API keys yet; created an admin key for local use:\n  {token}")
    store.close()
    count = 0 if settings.broker_url else settings.workers
    supervisor = Supervisor(settings, count)
    supervisor.start()
    typer.echo(f"lowdim on http://{host}:{port} with {count} worker processes", err=True)
    try:
        uvicorn.run(create_app(settings), host=host, port=port, log_level="warning")
    finally:
        supervisor.stop()


def worker(
    data_dir: DataDir = None,
    processes: Annotated[int, typer.Option(help="Worker processes to run.")] = 1,
    celery: Annotated[
        bool, typer.Option(help="Run Celery workers on LOWDIM_BROKER_URL instead.")
    ] = False,
) -> None:
    """Run workers alone (the API elsewhere, on the same job table).

    Example: lowdim worker --data-dir ./var --processes 2
    """
    settings = _settings(data_dir)
    if celery:
        if not settings.broker_url:
            raise typer.BadParameter("--celery needs LOWDIM_BROKER_URL (amqp://...)")
        os.environ["LOWDIM_DATA_DIR"] = str(settings.data_dir)
        os.execv(
            sys.executable,
            [
                sys.executable,
                "-m",
                "celery",
                "-A",
                "service.celery_app",
                "worker",
                "--concurrency",
                str(processes),
                "--queues",
                settings.celery_queue,
                "--prefetch-multiplier",
                "1",
                "--loglevel",
                "INFO",
                "--without-gossip",
                "--without-mingle",
            ],
        )
    _store(settings).close()
    supervisor = Supervisor(settings, processes)
    supervisor.start()
    typer.echo(f"{processes} worker processes on {settings.job_database_url}", err=True)
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        supervisor.stop()


@keys_app.command("create")
def keys_create(
    name: Annotated[str, typer.Argument(help="Who the key is for.")],
    admin: Annotated[bool, typer.Option(help="The key sees every user's jobs.")] = False,
    data_dir: DataDir = None,
) -> None:
    """Create an API key and print it (only its hash is kept: store it now).

    Example: lowdim keys create alice
    """
    store = _store(_settings(data_dir))
    key, token = store.create_key(name, admin=admin)
    store.close()
    typer.echo(token)
    typer.echo(f"key {key.id} for {name}{' (admin)' if admin else ''}", err=True)
