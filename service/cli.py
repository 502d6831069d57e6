"""The ``lowdim`` command line."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from service.cli_basis import basis_app, pca_report
from service.cli_body import body_app
from service.cli_client import download, status, submit, watch
from service.cli_common import (
    AsJson,
    MocapDir,
    contact_pattern,
    fail,
    open_database,
    resolve_clip,
    summary,
)
from service.cli_serve import keys_app, serve, worker
from service.cli_synth import check_command, spec_from_clip_command, synth_command
from service.config import get_settings

app = typer.Typer(
    name="lowdim",
    help="Physically valid human motion from a sparse sketch, optimized in a PCA space "
    "learned from motion capture.",
    no_args_is_help=True,
    add_completion=False,
)
db_app = typer.Typer(
    help="The motion-capture database: list, inspect and download clips.",
    no_args_is_help=True,
)
app.add_typer(db_app, name="db")
app.add_typer(basis_app, name="basis")
app.command("pca-report")(pca_report)
app.add_typer(body_app, name="body")
app.command("spec-from-clip")(spec_from_clip_command)
app.command("check")(check_command)
app.command("synth")(synth_command)
app.command("serve")(serve)
app.command("worker")(worker)
app.add_typer(keys_app, name="keys")
app.command("submit")(submit)
app.command("status")(status)
app.command("watch")(watch)
app.command("download")(download)


@db_app.command("list")
def db_list(
    behavior: Annotated[
        str | None, typer.Option(help="Only clips with this behaviour label.")
    ] = None,
    mocap_dir: MocapDir = None,
    as_json: AsJson = False,
) -> None:
    """List the clips of the database.

    Example: lowdim db list --behavior jump_forward
    """
    db = open_database(mocap_dir)
    records = [r for r in db.index() if behavior is None or r.behavior == behavior]
    if as_json:
        typer.echo(json.dumps([summary(r).model_dump() for r in records], indent=2))
        return
    header = (
        f"{'clip':<8} {'behavior':<20} {'convention':<12} {'frames':>6} {'fps':>6} "
        f"{'dur s':>6}  contacts"
    )
    typer.echo(header)
    for r in records:
        typer.echo(
            f"{r.id:<8} {r.behavior:<20} {r.convention:<12} {r.frames:>6} {r.fps:>6.1f} "
            f"{r.duration:>6.2f}  {contact_pattern(r)}"
        )
    typer.echo(f"{len(records)} clips in {db.root}")
    for rel, reason in db.errors().items():
        typer.echo(f"skipped {rel}: {reason}", err=True)


@db_app.command("show")
def db_show(
    clip: Annotated[str, typer.Argument(help="A database clip id (e.g. 13_11) or a BVH file.")],
    mocap_dir: MocapDir = None,
    as_json: AsJson = False,
) -> None:
    """Show one clip: frames, frame rate, duration, corrections and contact phases.

    Example: lowdim db show 13_11
    """
    record = resolve_clip(mocap_dir, clip)
    if as_json:
        typer.echo(summary(record).model_dump_json(indent=2))
        return
    lines = [
        f"clip        {record.id}",
        f"path        {record.path}",
        f"behavior    {record.behavior or '-'}",
        f"convention  {record.convention} ({record.joints} joints, "
        f"signature {record.skeleton_signature})",
        f"frames      {record.frames} (file header: {record.header_frames})",
        f"fps         {record.fps:.3f} (file header: {1.0 / record.header_frame_time:.3f})",
        f"duration    {record.duration:.3f} s",
        f"length unit {record.length_unit:.6g} m per file unit",
    ]
    lines += [f"correction  {note}" for note in record.corrections]
    lines.append("contacts    start    end      left   right  phase")
    lines += [
        f"            {p.start_time:6.3f}  {p.end_time:6.3f}  {p.left:<6} {p.right:<6} {p.label}"
        for p in record.contacts
    ]
    typer.echo("\n".join(lines))


@db_app.command("fetch-cmu")
def db_fetch_cmu(
    dest: Annotated[
        Path | None,
        typer.Option(help="Folder to create [default: $LOWDIM_MOCAP_DIR, else ./data/mocap]."),
    ] = None,
    url: Annotated[str | None, typer.Option(help="Archive URL (a zip of BVH files).")] = None,
    sha256: Annotated[
        str | None,
        typer.Option(help="Expected SHA-256 of the archive; a mismatch installs nothing."),
    ] = None,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing database folder.")] = False,
) -> None:
    """Download the public CMU BVH conversion, verify it and unpack it.

    Every BVH file is checked: the archive's CRCs, safe member paths, and a full parse
    of each clip (clips that fail are left out and listed).

    Example: lowdim db fetch-cmu --dest data/mocap
    """
    from service.fetch import DEFAULT_CMU_URL, FetchError, fetch_cmu

    target = dest or get_settings().mocap_dir
    try:
        report = fetch_cmu(
            target,
            url or DEFAULT_CMU_URL,
            sha256=sha256,
            overwrite=overwrite,
            progress=lambda message: typer.echo(message, err=True),
        )
    except (FetchError, ValueError) as exc:
        raise fail(str(exc)) from None
    typer.echo(f"sha256 {report.sha256}")
    typer.echo(f"{report.clips} clips in {report.dest}; {len(report.rejected)} members rejected")
    for item in report.rejected:
        typer.echo(f"rejected {item.member}: {item.reason}", err=True)
