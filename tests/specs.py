"""Job specs the tests solve: CMU 13_11 sketched by ``spec-from-clip`` with the basis of
its two nearest jumps of subject 13 (13_13, 13_39, 13_40)."""

from __future__ import annotations

from schemas.spec import BasisChoice, JobSpec
from solver.database import MotionDatabase
from solver.sketch import spec_from_clip

BASIS = ["13_13", "13_39", "13_40"]


def sketch_13_11(db: MotionDatabase, frames: int | None = None, **solver: object) -> JobSpec:
    """The spec of 13_11's first ``frames`` frames (all: the whole forward jump) with the
    solver options ``solver`` changed (e.g. ``sample_fps=15.0, control_points=10``)."""
    motion = db.load("13_11")
    if frames is not None:
        motion = motion.slice_frames(0, frames)
    made = spec_from_clip(motion, db.get("13_11"), BasisChoice(clips=BASIS), "13_11")
    return made.model_copy(update={"solver": made.solver.model_copy(update=solver)})
