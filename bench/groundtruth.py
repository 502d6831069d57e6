"""Synthesized forward jumps against the real ones, leave-one-out.

Run as ``python -m bench.groundtruth [CLIP ...]`` (``make bench-groundtruth``). For every
forward jump of the database's cgspeed-daz convention (or the clips named), sketch a
spec from the clip (``spec-from-clip``: its poses, contacts, durations and peak COM
height), synthesize it in a 7-D space of the *other* jumps of that convention (forward
and vertical; never the clip itself), and measure the result against the clip frame by
frame (:mod:`solver.groundtruth`) and with ``lowdim check``.

Each solve runs under ``LOWDIM_BENCH_SECONDS`` (default 900) of wall time on one torch
thread. Rows are merged into ``bench/results/groundtruth.json`` by clip, so that clips
can be measured in separate runs; the synthesized BVHs go beside it.
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from pathlib import Path

import torch

from schemas.spec import BasisChoice
from solver.body import build_body
from solver.bvh import write_bvh
from solver.check import check_motion
from solver.database import MotionDatabase
from solver.groundtruth import ground_truth_errors
from solver.sketch import sketch_clip, spec_from_clip
from solver.synthesis import synthesize

RESULTS = Path(__file__).parent / "results"
CONVENTION, BEHAVIORS, DIMS = "cgspeed-daz", ("jump_forward", "jump_vertical"), 7


def jump_clips(db: MotionDatabase) -> tuple[list[str], list[str]]:
    """(forward jumps, all jumps) of the convention, by id."""
    records = [r for r in db.index() if r.convention == CONVENTION and r.behavior in BEHAVIORS]
    forward = [r.id for r in records if r.behavior == "jump_forward"]
    return forward, [r.id for r in records]


def measure(db: MotionDatabase, clip: str, jumps: list[str], seconds: float) -> dict[str, object]:
    basis = [c for c in jumps if c != clip]
    motion = db.load(clip)
    spec = spec_from_clip(motion, db.get(clip), BasisChoice(clips=basis, dims=DIMS), clip)
    spec = spec.model_copy(
        update={"solver": spec.solver.model_copy(update={"time_limit_s": seconds})}
    )
    started = time.perf_counter()
    result = synthesize([spec], db)[0]
    wall = time.perf_counter() - started
    body = build_body(result.motion.skeleton, db.get(clip).convention, spec.character.mass_kg)
    errors = ground_truth_errors(result.motion, sketch_clip(motion).motion, body)
    check = check_motion(result.motion, spec, body, db=db)
    write_bvh(result.motion, RESULTS / "groundtruth" / f"{clip}.bvh")
    return {
        "clip": clip,
        "basis": basis,
        "dims": DIMS,
        "duration_s": round(result.motion.duration, 4),
        "unknowns": int(result.unknowns.numel()),
        "stages": [
            {
                "status": s.status,
                "iterations": s.iterations,
                "wall_s": round(s.wall_time, 1),
                "max_violation": s.max_violation,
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


def print_row(row: dict[str, object]) -> None:
    stages = row["stages"]
    basis = row["basis"]
    assert isinstance(stages, list) and isinstance(basis, list)
    status = "/".join(str(s["status"]) for s in stages)
    print(
        f"{row['clip']!s:7s} basis {','.join(basis):30s} "
        f"joints {row['joint_rmse_deg']:5.1f} deg  root {row['root_rmse_deg']:5.1f} deg  "
        f"COM {row['com_rmse_cm']:5.1f} cm (max {row['com_max_cm']:5.1f})  "
        f"{row['wall_s']:6.1f} s  {status}  check {'passed' if row['check_passed'] else 'FAILED'}"
    )


def main() -> None:
    torch.set_num_threads(1)
    mocap = os.environ.get("LOWDIM_MOCAP_DIR")
    if not mocap:
        raise SystemExit("set LOWDIM_MOCAP_DIR to the motion-capture folder")
    seconds = float(os.environ.get("LOWDIM_BENCH_SECONDS", "900"))
    db = MotionDatabase(Path(mocap), cache_dir=os.environ.get("LOWDIM_CACHE_DIR"))
    forward, jumps = jump_clips(db)
    clips = sys.argv[1:] or forward
    unknown = sorted(set(clips) - set(forward))
    if unknown:
        raise SystemExit(f"not a {CONVENTION} forward jump: {', '.join(unknown)}")
    (RESULTS / "groundtruth").mkdir(parents=True, exist_ok=True)
    for clip in clips:
        row = measure(db, clip, jumps, seconds)
        print_row(row)
        save_row(row, seconds)


def save_row(row: dict[str, object], seconds: float) -> None:
    """Merge one clip's row into the results file (read just now: runs may overlap)."""
    path = RESULTS / "groundtruth.json"
    saved = json.loads(path.read_text(encoding="utf-8")) if path.is_file() else {"rows": []}
    rows = {r["clip"]: r for r in saved["rows"]}
    rows[str(row["clip"])] = {**row, "time_limit_s": seconds}
    out = {
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "torch_threads": 1},
        "rows": [rows[c] for c in sorted(rows)],
    }
    path.write_text(json.dumps(out, indent=2) + "\n", encoding="utf-8")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
