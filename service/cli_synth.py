"""``lowdim spec-from-clip`` and ``lowdim check``: job specs from real clips, and the
validity of a motion against its spec (later also synth)."""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Annotated

import typer
from pydantic import ValidationError

from schemas.report import CheckReportModel, CheckRowModel, TorquePeakModel
from schemas.spec import BasisChoice, JobSpec
from service.cli_common import AsJson, MocapDir, fail, open_database
from service.reports import synthesis_report
from solver.body import build_body
from solver.bvh import BVHError, read_bvh, write_bvh
from solver.check import CheckReport, check_motion
from solver.database import (
    ClipNotFoundError,
    MotionDatabase,
    load_amc,
    load_corrected,
    make_record,
)
from solver.motion import Motion
from solver.sketch import default_basis, spec_from_clip
from solver.synthesis import JobProgress, synthesize

THRESHOLD_BROKEN = 1  # exit code of `lowdim check` when a metric is beyond its limit
BAD_INPUT = 2  # ... when the files do not make a check (as click's usage errors)


def spec_from_clip_command(
    clip: Annotated[str, typer.Argument(help="A database clip id (e.g. 13_11) or a BVH file.")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Spec file to write (JSON).")],
    basis: Annotated[
        str | None,
        typer.Option(
            help="Basis clips ID,ID,... or 'auto' [default: same behaviour and convention]."
        ),
    ] = None,
    asf: Annotated[
        Path | None,
        typer.Option(
            help="The ASF skeleton of an AMC clip file [default: the one ASF file beside it]."
        ),
    ] = None,
    fps: Annotated[
        float | None,
        typer.Option(help="The frame rate of an AMC clip file [default: 120, CMU's].", min=1e-3),
    ] = None,
    mocap_dir: MocapDir = None,
) -> None:
    """Write the job spec an animator would sketch for a real clip: start and end poses,
    detected contact phases with foot positions and facing, peak COM height.

    The clip is turned to face +Z and put on the ground y = 0; the basis never holds
    the clip itself.

    Example: lowdim spec-from-clip 13_11 --basis 13_13,13_39,13_40 -o jump.json

    An AMC file (CMU ASF/AMC) is read on its ASF skeleton: `--asf SKELETON.asf`, or the
    one ASF file in its folder.
    """
    db = open_database(mocap_dir)
    path = Path(clip)
    try:
        inside = _database_id(db, path)
        if inside is not None:
            clip = inside
        suffix = path.suffix.lower()
        if inside is None and suffix in (".bvh", ".amc") and path.is_file():
            clip_file = (
                load_amc(path, path.stem, asf, fps)
                if suffix == ".amc"
                else load_corrected(path, path.stem)
            )
            record = make_record(path, str(path), path.stem, clip=clip_file)
            motion = clip_file.motion
            twins = [r.id for r in db.index() if r.skeleton_signature == record.skeleton_signature]
            if not twins:
                raise fail(
                    f"no database clip shares the skeleton of {path}; its character is unknown"
                )
            character = _character(db, twins, motion)
        else:
            record = db.get(clip)
            motion = db.load(clip)
            character = record.id
        if basis is None:
            choice = BasisChoice(clips=default_basis(db, record) or "auto")
        elif basis == "auto":
            choice = BasisChoice(clips="auto")
        else:
            choice = BasisChoice(clips=[c for c in basis.split(",") if c])
        spec = spec_from_clip(motion, record, choice, character)
    except ClipNotFoundError:
        raise fail(f"no clip {clip!r} in the database (see `lowdim db list`)") from None
    except (BVHError, ValueError) as exc:
        raise fail(str(exc)) from None
    output.write_text(spec.model_dump_json(indent=2, exclude_none=True) + "\n", encoding="utf-8")
    typer.echo(f"wrote {output}: {len(spec.phases)} phases, basis {spec.basis.clips}")


def _character(db: MotionDatabase, twins: list[str], motion: Motion) -> str:
    """Of the database clips with the file's joints, the first whose bone lengths are
    the file's too (the same subject's skeleton), else the first."""
    same = (t for t in twins if db.load(t).skeleton.allclose(motion.skeleton, atol=1e-6))
    return next(same, twins[0])


def _database_id(db: MotionDatabase, path: Path) -> str | None:
    """The id of a file that lies in the database, else None."""
    if not path.is_file():
        return None
    resolved = path.resolve()
    if not resolved.is_relative_to(db.root):
        return None
    rel = resolved.relative_to(db.root).as_posix()
    return next((r.id for r in db.index() if r.path == rel), None)


def check_command(
    bvh: Annotated[Path, typer.Argument(metavar="OUT.bvh", help="The motion to check.")],
    spec_file: Annotated[
        Path, typer.Option("--spec", help="The job spec (JSON) the motion was made for.")
    ],
    length_unit: Annotated[
        float | None,
        typer.Option(
            "--length-unit",
            help="Metres per BVH length unit (default: that of the spec's character clip in "
            "the database; a synthesized motion's report states it as metres_per_unit).",
            show_default=False,
        ),
    ] = None,
    cutoff_hz: Annotated[
        float | None,
        typer.Option(
            "--cutoff-hz",
            help="Low-pass the channels before differentiating (captured motion, e.g. 6).",
        ),
    ] = None,
    guard_s: Annotated[
        float,
        typer.Option(
            "--guard-s", min=0.0, help="Leave out flight frames this close to a contact change."
        ),
    ] = 0.0,
    mocap_dir: MocapDir = None,
    as_json: AsJson = False,
) -> None:
    """Recompute a motion's physical validity from its BVH alone, against its spec.

    Flight: residual force and torque (centre-of-mass acceleration against
    gravity, angular-momentum drift), % of body weight. Stance: friction ratio,
    pulling and centre-of-pressure margin of the ground force. Foot sliding,
    penetration of the ground y = 0 and of the spec's obstacles, joint torques against
    adult limits, start, end and key pose errors.

    Exit code 0: every metric within its limit; 1: a limit is broken; 2: bad input.

    Example: lowdim check out.bvh --spec jump.json --cutoff-hz 6
    """
    spec = _read_spec(spec_file)
    if not bvh.is_file():
        raise fail(f"no BVH file {bvh}", BAD_INPUT)
    if length_unit is not None and not (math.isfinite(length_unit) and length_unit > 0):
        raise fail(
            f"--length-unit must be a positive number of metres, got {length_unit}", BAD_INPUT
        )
    db = open_database(mocap_dir, exit_code=BAD_INPUT)
    try:
        record = db.get(spec.character.clip)
    except ClipNotFoundError:
        raise fail(
            f"{spec_file}: character.clip {spec.character.clip!r} is not in the database at "
            f"{db.root} (see `lowdim db list`)",
            BAD_INPUT,
        ) from None
    unit = record.length_unit if length_unit is None else length_unit
    try:
        motion = read_bvh(bvh, length_unit=unit)
        if motion.skeleton.signature != record.skeleton_signature:
            raise ValueError(
                f"{bvh} does not have the skeleton of the character clip {record.id} "
                f"({record.convention}, {record.joints} joints)"
            )
        body = build_body(motion.skeleton, record.convention, spec.character.mass_kg)
        report = check_motion(motion, spec, body, db=db, cutoff_hz=cutoff_hz, guard_s=guard_s)
    except ValueError as exc:  # BVHError is one
        raise fail(str(exc), BAD_INPUT) from None
    model = _report_model(report, bvh, spec, motion, unit, cutoff_hz, guard_s)
    typer.echo(model.model_dump_json(indent=2) if as_json else _report_table(model))
    if not report.passed:
        raise typer.Exit(code=THRESHOLD_BROKEN)


def _read_spec(path: Path) -> JobSpec:
    """The spec, or exit 2 naming the path of each problem (``phases.1.duration: ...``)."""
    try:
        return JobSpec.model_validate_json(path.read_bytes())
    except OSError as exc:
        raise fail(f"cannot read the spec {path}: {exc.strerror or exc}", BAD_INPUT) from None
    except ValidationError as exc:
        problems = "\n".join(
            f"  {'.'.join(str(p) for p in e['loc']) or '(spec)'}: {e['msg']}" for e in exc.errors()
        )
        raise fail(f"{path} is not a valid job spec:\n{problems}", BAD_INPUT) from None


def _report_model(
    report: CheckReport,
    bvh: Path,
    spec: JobSpec,
    motion: Motion,
    unit: float,
    cutoff_hz: float | None,
    guard_s: float,
) -> CheckReportModel:
    peak = report.torque
    return CheckReportModel(
        bvh=str(bvh),
        spec_name=spec.name,
        frames=motion.num_frames,
        fps=motion.fps,
        metres_per_unit=unit,
        cutoff_hz=cutoff_hz,
        guard_s=guard_s,
        passed=report.passed,
        rows=[
            CheckRowModel(
                metric=r.metric,
                value=None if math.isnan(r.value) else r.value,
                limit=r.limit,
                unit=r.unit,
                at_most=r.at_most,
                passed=r.passed,
            )
            for r in report.rows()
        ],
        torque=TorquePeakModel(
            joint=peak.joint,
            role=peak.role,
            frame=peak.frame,
            torque_nm=peak.torque_nm,
            limit_nm=peak.limit_nm,
            excess=peak.excess,
        ),
        failures=list(report.failures),
    )


def _number(value: float) -> str:
    return f"{value:.1f}" if abs(value) >= 10 else f"{value:.3f}"


def _report_table(model: CheckReportModel) -> str:
    filtered = f"low-passed at {model.cutoff_hz:g} Hz" if model.cutoff_hz else "unfiltered"
    lines = [
        f"{model.bvh} against {model.spec_name!r}: {model.frames} frames at {model.fps:g} fps, "
        f"{model.metres_per_unit:g} m per BVH unit, {filtered}",
        f"{'metric':<40} {'value':>10} {'limit':>12}  {'unit':<8} result",
    ]
    for row in model.rows:
        value = "-" if row.value is None else _number(row.value)
        limit = f"{'<=' if row.at_most else '>='} {row.limit:g}"
        result = "n/a" if row.value is None else "ok" if row.passed else "FAIL"
        lines.append(f"{row.metric:<40} {value:>10} {limit:>12}  {row.unit:<8} {result}")
    if model.passed:
        lines.append("PASS: every metric within its limit")
    else:
        lines.append(f"FAIL: {len(model.failures)} limits broken")
        lines += [f"  {text}" for text in model.failures]
    return "\n".join(lines)


# Seconds between progress lines: the augmented Lagrangian's iterations (about 0.1 s
# each) print every few dozen, the SQP finish's (10-60 s each) every one.
PROGRESS_SECONDS = 5.0


def progress_printer(
    every: float = PROGRESS_SECONDS, clock: Callable[[], float] = time.monotonic
) -> Callable[[JobProgress], None]:
    """A progress callback that writes the first event and then at most one line per
    ``every`` seconds to stderr: stage, outer and inner iteration, objective, largest
    violation and the step's length (an SQP step no longer than its trust region)."""
    last = [-math.inf]

    def progress(update: JobProgress) -> None:
        now = clock()
        if now - last[0] < every:
            return
        last[0] = now
        p = update.progress
        typer.echo(
            f"stage {update.stage} outer {p.outer_iteration:3d} inner {p.inner_iteration:4d} "
            f"objective {float(p.objective):12.5g} violation {float(p.max_violation):9.3g} "
            f"step {float(p.step):9.3g}",
            err=True,
        )

    return progress


def synth_command(
    spec_path: Annotated[Path, typer.Argument(help="Job spec (JSON).", metavar="SPEC.json")],
    output: Annotated[Path, typer.Option("-o", "--output", help="BVH file to write.")],
    report: Annotated[Path | None, typer.Option(help="Also write a JSON report here.")] = None,
    solved_spec: Annotated[
        Path | None,
        typer.Option(
            help="Also write the spec with every open phase duration as solved "
            "(what `lowdim check` needs for a spec with open durations)."
        ),
    ] = None,
    mocap_dir: MocapDir = None,
) -> None:
    """Synthesize the motion of a job spec and write it as BVH on the character's
    skeleton, in the skeleton's file units, at the spec's output_fps.

    Progress (stage, outer/inner iteration, objective, max violation, step) goes to stderr,
    a line every 5 s.
    Exits 0 only when both stages converged; the best motion is written either way.

    Example: lowdim synth jump.json -o jump.bvh --report jump.report.json

    A spec with open phase durations: `--solved-spec solved.json` writes the durations
    chosen, and `lowdim check jump.bvh --spec solved.json` checks the result.
    """
    spec = _read_spec(spec_path)
    db = open_database(mocap_dir, exit_code=2)
    try:
        result = synthesize([spec], db, callback=progress_printer())[0]
    except (BVHError, ValueError) as exc:
        raise fail(str(exc), BAD_INPUT) from None
    write_bvh(result.motion, output)
    summary = synthesis_report(result, db)
    if report is not None:
        report.write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    if solved_spec is not None:
        solved = result.solved_spec.model_dump_json(indent=2, exclude_none=True)
        solved_spec.write_text(solved + "\n", encoding="utf-8")
    for s in result.stages:
        first_order = "" if s.stationarity is None else f", stationarity {s.stationarity:.3g}"
        finish = f" + {s.sqp_iterations} SQP" if s.sqp_iterations else ""
        typer.echo(
            f"stage {s.stage}: {s.status}, {s.iterations}{finish} iterations, "
            f"objective {s.objective:.5g}, "
            f"max violation {s.max_violation:.3g}{first_order}, {s.wall_time:.1f} s"
        )
    for conflict in result.conflicts:
        typer.echo(f"infeasible: {conflict.message}", err=True)
    typer.echo(f"wrote {output}")
    if not result.converged:
        raise typer.Exit(code=1)
