"""What every solver benchmark starts with."""

from __future__ import annotations

import os
from pathlib import Path

import torch

from solver.database import MotionDatabase


def single_thread_database() -> MotionDatabase:
    """One torch thread (times compare across runs and machines) and the database of
    ``LOWDIM_MOCAP_DIR`` (cache in ``LOWDIM_CACHE_DIR`` when set)."""
    torch.set_num_threads(1)
    mocap = os.environ.get("LOWDIM_MOCAP_DIR")
    if not mocap:
        raise SystemExit("set LOWDIM_MOCAP_DIR to the motion-capture folder")
    return MotionDatabase(Path(mocap), cache_dir=os.environ.get("LOWDIM_CACHE_DIR"))
