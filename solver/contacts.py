"""Foot contacts detected on motion-capture clips.

Each foot has a heel point (the ankle joint) and a toe point (the toe joint, or the
foot's end site on skeletons without toes). A point is in contact when it is slow and
low: speed below ``speed`` m/s and height within ``height`` m of its own resting height
above a local ground estimate. The ground is estimated per step, as a running minimum of
the lowest foot point over a window, because in some clips the floor drifts by 8-14 cm
over a few seconds and one global threshold would miss whole steps.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from numpy.typing import NDArray
from scipy.ndimage import minimum_filter1d, uniform_filter1d

from solver.kinematics import forward_kinematics, points_in_world
from solver.motion import Motion
from solver.skeleton import FloatArray, Skeleton

FootContact = Literal["none", "heel", "toe", "foot"]
SIDES = ("left", "right")

# Joint names of the feet in the skeleton conventions lowdim knows (see solver.database).
_FOOT_NAMES = {
    "left": ("lFoot", "lfoot", "LeftAnkle", "LeftFoot", "left_ankle"),
    "right": ("rFoot", "rfoot", "RightAnkle", "RightFoot", "right_ankle"),
}


@dataclass(frozen=True)
class FootModel:
    """Where a foot touches the ground.

    side: ``"left"`` or ``"right"``; heel_joint: the ankle joint index (its origin is the
    heel point); toe_joint and toe_offset: ``(3,)`` metres, the toe point in that joint's
    frame.
    """

    side: str
    heel_joint: int
    toe_joint: int
    toe_offset: tuple[float, float, float]


@dataclass(frozen=True)
class ContactThresholds:
    """Thresholds of contact detection, in SI units."""

    speed: float = 1.2
    height: float = 0.08
    ground_window: float = 1.0
    smoothing: float = 0.05
    min_duration: float = 0.05


@dataclass(frozen=True)
class ContactPhase:
    """A stretch of frames with one contact state per foot.

    start, stop: frame indices (``stop`` exclusive); start_time, end_time: seconds;
    left, right: which part of each foot is down.
    """

    start: int
    stop: int
    start_time: float
    end_time: float
    left: FootContact
    right: FootContact

    @property
    def label(self) -> str:
        """Compact name: ``double``, ``left``, ``right`` or ``flight``."""
        down = (self.left != "none", self.right != "none")
        return {(True, True): "double", (True, False): "left", (False, True): "right"}.get(
            down, "flight"
        )


def foot_models(skeleton: Skeleton) -> tuple[FootModel, FootModel]:
    """The left and right :class:`FootModel` of a skeleton, found by joint names.

    Raises ``ValueError`` when the skeleton has no recognizable feet.
    """
    models = []
    for side in SIDES:
        found = [n for n in _FOOT_NAMES[side] if n in skeleton.names]
        if not found:
            raise ValueError(
                f"no {side} foot joint among {', '.join(_FOOT_NAMES[side])} in this skeleton"
            )
        heel = skeleton.index(found[0])
        models.append(_foot_model(skeleton, side, heel))
    return models[0], models[1]


def _foot_model(skeleton: Skeleton, side: str, heel: int) -> FootModel:
    toes = [c for c in skeleton.children(heel) if np.linalg.norm(skeleton.offsets[c]) > 0]
    if toes:
        return FootModel(side, heel, toes[0], (0.0, 0.0, 0.0))
    sites = skeleton.end_sites_of(heel)
    if not sites:
        raise ValueError(f"the {side} foot {skeleton.names[heel]} has no toe joint or end site")
    return FootModel(side, heel, heel, sites[0].offset)


def foot_point_positions(motion: Motion) -> FloatArray:
    """``(T, 2, 2, 3)`` metres: per frame, per foot (left, right), heel and toe points."""
    feet = foot_models(motion.skeleton)
    pose = forward_kinematics(motion.skeleton, motion.channels_tensor())
    joints, local = [], []
    for foot in feet:
        joints += [foot.heel_joint, foot.toe_joint]
        local += [(0.0, 0.0, 0.0), foot.toe_offset]
    points = points_in_world(pose, joints, torch.tensor(local, dtype=torch.float64))
    return points.numpy().reshape(motion.num_frames, 2, 2, 3)


def _frames(seconds: float, frame_time: float) -> int:
    return max(1, round(seconds / frame_time))


def _remove_short_runs(mask: NDArray[np.bool_], min_len: int) -> NDArray[np.bool_]:
    """Flip runs shorter than ``min_len`` frames (either value) along axis 0, shortest first."""
    out = mask.copy()
    for column in np.ndindex(out.shape[1:]):
        series = out[(slice(None), *column)]
        changed = True
        while changed:
            changed = False
            edges = np.flatnonzero(np.diff(series.astype(np.int8))) + 1
            bounds = np.concatenate(([0], edges, [series.size]))
            lengths = np.diff(bounds)
            interior = [(lengths[k], k) for k in range(len(lengths)) if lengths[k] < min_len]
            if interior and len(lengths) > 1:
                _, k = min(interior)
                series[bounds[k] : bounds[k + 1]] = ~series[bounds[k]]
                changed = True
    return out


def _remove_short_states(key: NDArray[np.int64], min_len: int) -> NDArray[np.int64]:
    """Give runs shorter than ``min_len`` frames of a state sequence ``(T,)`` to their longer
    neighbour, shortest first: a foot leaving the ground 10 ms before the other is one
    take-off, not a phase of its own."""
    key = key.copy()
    while True:
        bounds = np.concatenate(([0], np.flatnonzero(np.diff(key)) + 1, [key.size]))
        lengths = np.diff(bounds)
        if len(lengths) < 2 or lengths.min() >= min_len:
            return key
        k = int(lengths.argmin())
        left = lengths[k - 1] if k > 0 else -1
        right = lengths[k + 1] if k + 1 < len(lengths) else -1
        neighbour = k - 1 if left >= right else k + 1
        key[bounds[k] : bounds[k + 1]] = key[bounds[neighbour]]


def detect_point_contacts(
    motion: Motion, thresholds: ContactThresholds = ContactThresholds()
) -> NDArray[np.bool_]:
    """``(T, 2, 2)`` booleans: per frame, per foot (left, right), heel and toe in contact."""
    if motion.num_frames < 3:
        raise ValueError("contact detection needs at least 3 frames")
    dt = motion.frame_time
    points = foot_point_positions(motion)
    smooth = uniform_filter1d(points, _frames(thresholds.smoothing, dt), axis=0, mode="nearest")
    speed = np.linalg.norm(np.gradient(smooth, dt, axis=0), axis=-1)
    height = smooth[..., 1]
    lowest = height.reshape(motion.num_frames, -1).min(axis=1)
    ground = minimum_filter1d(lowest, _frames(thresholds.ground_window, dt), mode="nearest")
    above = height - ground[:, None, None]
    rest = np.percentile(above, 5, axis=0)
    down = (speed < thresholds.speed) & (above - rest < thresholds.height)
    return _remove_short_runs(down, _frames(thresholds.min_duration, dt))


def _foot_state(heel: bool, toe: bool) -> FootContact:
    if heel and toe:
        return "foot"
    return "heel" if heel else ("toe" if toe else "none")


def contact_phases(
    motion: Motion, thresholds: ContactThresholds = ContactThresholds()
) -> list[ContactPhase]:
    """The clip cut into phases of constant foot contact (which feet, which parts)."""
    down = detect_point_contacts(motion, thresholds)
    foot_down: NDArray[np.bool_] = np.asarray(down.any(axis=2))
    key = _remove_short_states(
        foot_down[:, 0].astype(np.int64) * 2 + foot_down[:, 1],
        _frames(thresholds.min_duration, motion.frame_time),
    )
    foot_down = np.stack((key >= 2, key % 2 == 1), axis=1)
    edges = np.concatenate(([0], np.flatnonzero(np.diff(key)) + 1, [motion.num_frames]))
    phases = []
    for start, stop in itertools.pairwise(edges):
        states = []
        for side in range(2):
            if not foot_down[start, side]:
                states.append("none")
                continue
            heel, toe = (
                down[start:stop, side, 0].mean() >= 0.5,
                down[start:stop, side, 1].mean() >= 0.5,
            )
            states.append(_foot_state(bool(heel), bool(toe)) if heel or toe else "foot")
        phases.append(
            ContactPhase(
                start=int(start),
                stop=int(stop),
                start_time=float(start * motion.frame_time),
                end_time=float(stop * motion.frame_time),
                left=states[0],  # type: ignore[arg-type]
                right=states[1],  # type: ignore[arg-type]
            )
        )
    return phases
