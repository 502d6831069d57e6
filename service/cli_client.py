"""``lowdim submit | status | watch | download``: a client of a running service."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated, Any

import httpx
import typer
from httpx_sse import connect_sse

from service.cli_common import fail

FINISHED = ("succeeded", "failed", "cancelled")
Server = Annotated[
    str,
    typer.Option(envvar="LOWDIM_SERVER", help="Service URL [env LOWDIM_SERVER]."),
]
ApiKeyOption = Annotated[
    str,
    typer.Option(envvar="LOWDIM_API_KEY", help="API key [env LOWDIM_API_KEY].", show_default=False),
]
DEFAULT_SERVER = "http://127.0.0.1:8000"


def _client(server: str, api_key: str) -> httpx.Client:
    return httpx.Client(
        base_url=server.rstrip("/"),
        headers={"Authorization": f"Bearer {api_key}"},
        timeout=httpx.Timeout(30.0, read=60.0),
    )


def _checked(response: httpx.Response) -> httpx.Response:
    if response.is_success:
        return response
    try:
        body = response.json()
        message = body.get("detail") or body.get("title") or response.text
    except ValueError:
        message = response.text
    raise fail(f"{response.status_code}: {message}")


def _line(job: dict[str, Any]) -> str:
    text = f"{job['id']} {job['state']}"
    progress = job.get("progress")
    if job["state"] == "running" and progress:
        text += (
            f" stage {progress['stage']}/{progress['stages']} iteration {progress['iteration']}"
            f" violation {progress['max_violation']:.3g} ({progress['fraction']:.0%})"
        )
    if job.get("termination"):
        text += f" termination {job['termination']['status']}"
    if job.get("validity"):
        text += f" check {'pass' if job['validity']['passed'] else 'FAIL'}"
    if job.get("error"):
        text += f" error {job['error']['kind']}: {job['error']['message']}"
    return text


def submit(
    spec: Annotated[Path, typer.Argument(help="Job spec (JSON).", metavar="SPEC.json")],
    wait: Annotated[bool, typer.Option(help="Wait until the job finishes.")] = False,
    idempotency_key: Annotated[
        str | None, typer.Option(help="Resubmitting with this key returns the same job.")
    ] = None,
    server: Server = DEFAULT_SERVER,
    api_key: ApiKeyOption = "",
) -> None:
    """Submit a job spec; prints the job id (with --wait, the final state too).

    Example: lowdim submit examples/jump_forward_2s.json --wait
    """
    headers = {"Content-Type": "application/json"}
    if idempotency_key:
        headers["Idempotency-Key"] = idempotency_key
    with _client(server, api_key) as client:
        job = _checked(client.post("/v1/jobs", content=spec.read_bytes(), headers=headers)).json()
        typer.echo(job["id"])
        if not wait:
            return
        while job["state"] not in FINISHED:
            time.sleep(float(client.get(f"/v1/jobs/{job['id']}").headers.get("Retry-After", 2)))
            job = _checked(client.get(f"/v1/jobs/{job['id']}")).json()
        typer.echo(_line(job))
        if job["state"] != "succeeded":
            raise typer.Exit(code=1)


def status(
    job_id: Annotated[str, typer.Argument(help="Job id.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print the job resource.")] = False,
    server: Server = DEFAULT_SERVER,
    api_key: ApiKeyOption = "",
) -> None:
    """Print a job's state, progress, termination and validity.

    Example: lowdim status 3f2a...
    """
    with _client(server, api_key) as client:
        job = _checked(client.get(f"/v1/jobs/{job_id}")).json()
    typer.echo(json.dumps(job, indent=2) if as_json else _line(job))


def watch(
    job_id: Annotated[str, typer.Argument(help="Job id.")],
    server: Server = DEFAULT_SERVER,
    api_key: ApiKeyOption = "",
) -> None:
    """Follow a job live (its server-sent events) until it finishes.

    Example: lowdim watch 3f2a...
    """
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    with (
        _client(server, api_key) as client,
        Progress(TextColumn("{task.description}"), BarColumn(), TimeElapsedColumn()) as bar,
    ):
        task = bar.add_task(job_id[:8], total=1.0)
        with connect_sse(client, "GET", f"/v1/jobs/{job_id}/events") as source:
            if not source.response.is_success:
                source.response.read()
                _checked(source.response)
            for event in source.iter_sse():
                data = json.loads(event.data) if event.data else {}
                if event.event == "progress":
                    bar.update(
                        task,
                        completed=data["fraction"],
                        description=f"{job_id[:8]} stage {data['stage']}/{data['stages']} "
                        f"it {data['iteration']} viol {data['max_violation']:.2e}",
                    )
                elif event.event == "state":
                    bar.update(task, description=f"{job_id[:8]} {data['state']}")
                    if data["state"] in FINISHED:
                        bar.update(task, completed=1.0)
                        break
        job = _checked(client.get(f"/v1/jobs/{job_id}")).json()
    typer.echo(_line(job))


def download(
    job_id: Annotated[str, typer.Argument(help="Job id.")],
    output: Annotated[Path, typer.Option("-o", "--output", help="BVH file to write.")],
    report: Annotated[Path | None, typer.Option(help="Also write the JSON report here.")] = None,
    server: Server = DEFAULT_SERVER,
    api_key: ApiKeyOption = "",
) -> None:
    """Download a finished job's motion (BVH) and, optionally, its report.

    Example: lowdim download 3f2a... -o jump.bvh --report jump.json
    """
    with _client(server, api_key) as client:
        output.write_bytes(_checked(client.get(f"/v1/jobs/{job_id}/result.bvh")).content)
        if report is not None:
            report.write_bytes(_checked(client.get(f"/v1/jobs/{job_id}/report.json")).content)
    typer.echo(f"wrote {output}")
