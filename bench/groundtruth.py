"""Synthesized forward jumps (and runs, walks) against the real ones, leave-one-out.

Run as ``python -m bench.groundtruth [--dims D|full] [--prior W] [--turns [--heading
separate] | --behavior run|walk] [CLIP ...]`` (``make bench-groundtruth``; ``make
bench-dimensions`` runs the space comparison, ``make bench-turns`` the jump turns,
``make bench-groundtruth-runs`` the runs). For
every forward jump of the database's cgspeed-daz convention (or the clips named), sketch
a spec from the clip (``spec-from-clip``: its poses, contacts, durations and peak COM
height), synthesize it in a D-dimensional space (default 7) of the *other* jumps of
that convention (forward and vertical; never the clip itself) with prior weight wP = W
(default 1), and measure the result against the clip frame by frame
(:mod:`solver.groundtruth`) and with ``lowdim check``. ``--dims full`` keeps every
component (the full space of the joint angles, Section 5's comparison). ``--turns``
does the same for the jump turns of the cmu-31 convention (91_46, 91_51, 91_53, 91_58:
98 to 265 degrees), each from the other three, with ``--heading separate`` taking the
root's heading out of the space (``basis.heading``), so that 91_58's 265 degrees come
from turns of at most 176.

Each solve runs ``ITERATIONS`` augmented-Lagrangian iterations a stage and then the
SQP finish, under ``LOWDIM_BENCH_SECONDS`` (default 7200) of wall time on one torch
thread. Rows are merged into ``bench/results/groundtruth.json`` by clip, D and W, so
that they can be measured in separate runs; the synthesized BVHs go beside it.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path
from typing import Literal

from bench.common import single_thread_database, single_thread_machine
from schemas.spec import BasisChoice
from solver.body import build_body
from solver.bvh import write_bvh
from solver.check import check_motion
from solver.database import MotionDatabase
from solver.groundtruth import ground_truth_errors
from solver.problem import choose_basis
from solver.sketch import sketch_clip, spec_from_clip
from solver.synthesis import synthesize

RESULTS = Path(__file__).parent / "results"
CONVENTION, BEHAVIORS = "cgspeed-daz", ("jump_forward", "jump_vertical")
TURNS_CONVENTION, TURNS = "cmu-31", "jump_turn"
GAITS = ("run", "walk")
# The augmented Lagrangian's iterations per stage before the SQP finish, as the
# examples ask (the 2 s jump's stages converged from there).
ITERATIONS = 2000


def jump_clips(db: MotionDatabase) -> tuple[list[str], list[str]]:
    """(forward jumps, all jumps) of the convention, by id."""
    records = [r for r in db.index() if r.convention == CONVENTION and r.behavior in BEHAVIORS]
    forward = [r.id for r in records if r.behavior == "jump_forward"]
    return forward, [r.id for r in records]


def gait_clips(db: MotionDatabase, behavior: str) -> list[str]:
    """The runs or walks (``behavior``) of the cgspeed-daz convention, by id."""
    return [r.id for r in db.index() if r.convention == CONVENTION and r.behavior == behavior]


def turn_clips(db: MotionDatabase) -> list[str]:
    """The jump turns of the cmu-31 convention, by id."""
    return [r.id for r in db.index() if r.convention == TURNS_CONVENTION and r.behavior == TURNS]


def measure(
    db: MotionDatabase,
    clip: str,
    jumps: list[str],
    dims: int | None,
    prior: float,
    seconds: float,
    heading: Literal["in_basis", "separate"] = "in_basis",
) -> dict[str, object]:
    """One leave-one-out solve of ``clip`` (module doc); dims None: the full space."""
    basis = [c for c in jumps if c != clip]
    motion = db.load(clip)
    choice = BasisChoice(clips=basis, dims=dims or 1, heading=heading)
    spec = spec_from_clip(motion, db.get(clip), choice, clip)
    d = len(choose_basis(db, spec).channel_index) if dims is None else dims
    spec = spec.model_copy(
        update={
            "basis": spec.basis.model_copy(update={"dims": d}),
            "solver": spec.solver.model_copy(
                update={"time_limit_s": seconds, "max_iterations": ITERATIONS}
            ),
            "weights": spec.weights.model_copy(update={"prior": prior}),
        }
    )
    started = time.perf_counter()
    result = synthesize([spec], db)[0]
    wall = time.perf_counter() - started
    body = build_body(result.motion.skeleton, db.get(clip).convention, spec.character.mass_kg)
    errors = ground_truth_errors(result.motion, sketch_clip(motion).motion, body)
    check = check_motion(result.motion, spec, body, db=db)
    key = row_key(clip, d if dims is not None else None, prior, heading)
    write_bvh(result.motion, RESULTS / "groundtruth" / f"{key.replace(' ', '_')}.bvh")
    return {
        "key": key,
        "clip": clip,
        "basis": basis,
        "dims": d,
        "full_space": dims is None,
        "prior_weight": prior,
        "heading": heading,
        "turn_deg": spec.controls.turn_deg,
        "duration_s": round(result.motion.duration, 4),
        "unknowns": int(result.unknowns.numel()),
        "stages": [
            {
                "status": s.status,
                "iterations": s.iterations,
                "wall_s": round(s.wall_time, 1),
                "max_violation": s.max_violation,
                "worst_families": worst_of(s.worst_families, spec.solver.feasibility_tolerance),
            }
            for s in result.stages
        ],
        "wall_s": round(wall, 1),
        "objective": result.terms,
        "joint_rmse_deg": errors.joint_rmse_deg,
        "root_rmse_deg": errors.root_rmse_deg,
        "com_rmse_cm": errors.com_rmse_cm,
        "com_max_cm": errors.com_max_cm,
        "frames": errors.frames,
        "check_passed": check.passed,
        "check_failures": list(check.failures),
    }


def worst_of(families: dict[str, float], tolerance: float) -> dict[str, float]:
    """The constraint families violated beyond ``tolerance``, worst first."""
    broken = [(name, value) for name, value in families.items() if value > tolerance]
    return dict(sorted(broken, key=lambda kv: -kv[1]))


def row_key(clip: str, dims: int | None, prior: float, heading: str = "in_basis") -> str:
    key = f"{clip} d={'full' if dims is None else dims} wP={prior:g}"
    return key if heading == "in_basis" else f"{key} heading={heading}"


def print_row(row: dict[str, object]) -> None:
    stages = row["stages"]
    basis = row["basis"]
    assert isinstance(stages, list) and isinstance(basis, list)
    status = "/".join(str(s["status"]) for s in stages)
    print(
        f"{row['key']!s:22s} basis {','.join(basis):30s} "
        f"joints {row['joint_rmse_deg']:5.1f} deg  root {row['root_rmse_deg']:5.1f} deg  "
        f"COM {row['com_rmse_cm']:5.1f} cm (max {row['com_max_cm']:5.1f})  "
        f"{row['wall_s']:6.1f} s  {status}  check {'passed' if row['check_passed'] else 'FAILED'}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("clips", nargs="*", help="forward jumps (default: all)")
    parser.add_argument("--dims", default="7", help="components of the space, or 'full'")
    parser.add_argument("--prior", type=float, default=1.0, help="prior weight wP")
    parser.add_argument("--turns", action="store_true", help="the cmu-31 jump turns")
    parser.add_argument("--heading", choices=("in_basis", "separate"), default="in_basis")
    parser.add_argument("--behavior", choices=GAITS, help="runs or walks instead of jumps")
    args = parser.parse_args()
    seconds = float(os.environ.get("LOWDIM_BENCH_SECONDS", "7200"))
    db = single_thread_database()
    forward, jumps = jump_clips(db)
    kind = f"{CONVENTION} forward jump"
    if args.turns:
        forward = jumps = turn_clips(db)
        kind = f"{TURNS_CONVENTION} jump turn"
    elif args.behavior:
        forward = jumps = gait_clips(db, args.behavior)
        kind = f"{CONVENTION} {args.behavior}"
    clips = args.clips or forward
    unknown = sorted(set(clips) - set(forward))
    if unknown:
        raise SystemExit(f"not a {kind}: {', '.join(unknown)}")
    dims = None if args.dims == "full" else int(args.dims)
    (RESULTS / "groundtruth").mkdir(parents=True, exist_ok=True)
    for clip in clips:
        row = measure(db, clip, jumps, dims, args.prior, seconds, args.heading)
        print_row(row)
        save_row(row, seconds)


def save_row(row: dict[str, object], seconds: float) -> None:
    """Merge one clip's row into the results file (read just now: runs may overlap)."""
    path = RESULTS / "groundtruth.json"
    saved = json.loads(path.read_text(encoding="utf-8")) if path.is_file() else {"rows": []}
    rows = {r["key"]: r for r in saved["rows"] if "key" in r}
    rows[str(row["key"])] = {**row, "time_limit_s": seconds}
    out = {
        "machine": single_thread_machine(),
        "rows": [rows[c] for c in sorted(rows)],
    }
    path.write_text(json.dumps(out, indent=2) + "\n", encoding="utf-8")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
