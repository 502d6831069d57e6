"""Physical validity of a motion, recomputed from its frames alone.

What :command:`lowdim check` reports, and what the paper's constraints (Section 4.3)
ask of a motion: in flight the body moves under gravity alone, so the root's residual
wrench must vanish (a residual force is a centre-of-mass acceleration error, a residual
torque about the centre of mass an angular-momentum drift); in stance the ground must be
able to supply it: pushing, not pulling; inside the friction cone; with its centre of
pressure inside the support polygon, the convex hull of the soles down (what two feet
can supply together; the Ko-Badler split that shares it out for the joint torques is
no condition of its own, :mod:`solver.ground`). Feet must not slide while down nor sink
into the ground.

Velocities and accelerations come from the frames by second-order central differences
of the root's position channels and of the joints' rotation matrices (not of their Euler
angles, which swing by pi in an instant where they lock). The net external force, in
flight and on the ground, is the centre of mass's acceleration (its own second
differences) times the mass, exact on a ballistic parabola at any frame rate
(:func:`external_force`); the torque about the centre of mass is the inverse
dynamics'. Residuals are given in percent of body weight ``M g`` for forces and of
``M g x 1 m`` for torques.

An acceleration whose stencil spans a change of contact measures neither regime: the
ground force may fall to nothing at a lift-off, so the acceleration is discontinuous
there, and such a frame reads part of the push-off as a flight residual (up to 100%).
Those frames are left out of the per-frame metrics; what could hide there, an impulse,
is measured directly instead: the centre of mass's velocity just before and just after
each contact change (one-sided differences of four frames, third order, evaluated at the
instant of the change) must agree. Three frames (second order) read a landing's onset
of deceleration as an impulse: on a synthesized back flip, 0.33, 0.090, 0.022 and
0.0051 m/s at 60, 120, 240 and 480 fps, falling as ``h^2`` (a truncation error, not
a jump), where four frames read 0.26, 0.00096, 0.00059 and 0.00055.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from scipy.signal import butter, filtfilt
from torch import Tensor

from solver.body import Body
from solver.differences import difference_weights
from solver.dynamics import (
    GRAVITY,
    InverseDynamicsResult,
    Kinematics,
    RelativeMotion,
    inverse_dynamics,
    momentum,
)
from solver.ground import (
    FootGeometry,
    FootWrenches,
    above_feet,
    foot_geometry,
    lifted_support,
    split_ground_wrench,
    support_margins,
)
from solver.kinematics import local_rotations
from solver.motion import Motion
from solver.obstacles import Boxes, leg_points, penetration
from solver.preprocess import unwrap_channels
from solver.rotation import rotation_rates


@dataclass(frozen=True)
class ContactSchedule:
    """Which feet are down at each frame: ``down (T, 2)`` bool, left then right."""

    down: np.ndarray
    change_times: tuple[float, ...] | None = None
    """Seconds of each change of ``down`` between frames, in order, where known (a job
    spec's phase boundaries); None: halfway between the frames."""
    parts: np.ndarray | None = None
    """``(T, 2)`` the part of each foot down (:data:`solver.ground.PART_CODES`: a spec's
    toe or heel contacts are supported by that strip alone); None: whole feet."""

    def parts_tensor(self) -> torch.Tensor | None:
        """``parts`` as a tensor (None: whole feet)."""
        return None if self.parts is None else torch.tensor(self.parts)

    @staticmethod
    def from_phases(phases: list[tuple[int, int, bool, bool]], frames: int) -> ContactSchedule:
        """From ``(start, stop, left_down, right_down)`` frame ranges."""
        down = np.zeros((frames, 2), dtype=bool)
        for start, stop, left, right in phases:
            down[start:stop] = (left, right)
        return ContactSchedule(down)

    def changes(self) -> np.ndarray:
        """``(n,)`` the first frame after each change of contact."""
        return np.flatnonzero((np.diff(self.down.astype(np.int8), axis=0) != 0).any(-1)) + 1

    def near_changes(self, frames: int) -> np.ndarray:
        """``(T,)`` bool: the ``frames`` frames on each side of every change of contact."""
        out = np.zeros(self.down.shape[0], dtype=bool)
        for first in self.changes():
            out[max(first - frames, 0) : first + frames] = True
        return out

    def spanning(self) -> np.ndarray:
        """``(T,)`` bool: frames whose acceleration's stencil spans a change of contact
        (frames ``k - 2 .. k + 2``: :func:`frame_derivatives` differentiates twice)."""
        return self.near_changes(2)


@dataclass(frozen=True)
class ValidityThresholds:
    """Limits a valid motion stays within (defaults documented in the README)."""

    flight_force_pct: float = 5.0
    flight_torque_pct: float = 5.0
    friction: float = 1.0
    cop_margin_m: float = -0.03
    sliding_mm: float = 30.0
    penetration_mm: float = 20.0
    obstacle_penetration_mm: float = 10.0
    body_clearance_m: float = 0.0
    velocity_jump_mps: float = 0.1
    # Used by solver.check, not by ValidityReport.failures: RMS pose error (degrees) at
    # the start, end and key poses; joint torque over its limit, as a fraction of it.
    pose_deg: float = 5.0
    torque_excess: float = 0.0


@dataclass(frozen=True)
class ValidityReport:
    """Worst values over the motion (``nan`` where a metric has no frames).

    flight_force_pct, flight_torque_pct: residual in flight, % of body weight (x 1 m);
    friction_ratio: largest tangential/normal ground force of a foot in stance;
    pulling_frames: stance frames whose needed normal force is negative; cop_margin_m:
    smallest signed distance of the centre of pressure inside the support polygon of the feet down
    (negative: outside); sliding_mm: largest horizontal travel in one stance of the
    foot's heel or toe, whichever stays put better;
    penetration_mm: deepest foot point below the ground; obstacle_penetration_mm: deepest
    point of the legs (:func:`solver.obstacles.leg_points`) or joint centre inside an
    obstacle (0 without obstacles); body_clearance_m: height of the
    lowest joint centre above the ankles over the ground (a body lying on or through the
    floor has none above it); velocity_jump_mps: largest
    change of the centre of mass's velocity across a contact change (an impulse).
    """

    flight_force_pct: float
    flight_torque_pct: float
    friction_ratio: float
    pulling_frames: int
    cop_margin_m: float
    sliding_mm: float
    penetration_mm: float
    body_clearance_m: float
    velocity_jump_mps: float
    obstacle_penetration_mm: float = 0.0

    def failures(self, limits: ValidityThresholds) -> list[str]:
        """The metrics beyond ``limits``, as sentences."""
        checks = [
            (
                self.flight_force_pct > limits.flight_force_pct,
                f"flight residual force {self.flight_force_pct:.1f}% > "
                f"{limits.flight_force_pct}% of body weight",
            ),
            (
                self.flight_torque_pct > limits.flight_torque_pct,
                f"flight residual torque {self.flight_torque_pct:.1f}% > "
                f"{limits.flight_torque_pct}%",
            ),
            (
                self.friction_ratio > limits.friction,
                f"friction ratio {self.friction_ratio:.2f} > mu {limits.friction}",
            ),
            (
                self.pulling_frames > 0,
                f"{self.pulling_frames} stance frames need the ground to pull",
            ),
            (
                self.cop_margin_m < limits.cop_margin_m,
                f"centre of pressure {-self.cop_margin_m * 100:.1f} cm outside the support polygon",
            ),
            (
                self.sliding_mm > limits.sliding_mm,
                f"a foot slides {self.sliding_mm:.0f} mm in stance",
            ),
            (
                self.penetration_mm > limits.penetration_mm,
                f"a foot sinks {self.penetration_mm:.0f} mm into the ground",
            ),
            (
                self.obstacle_penetration_mm > limits.obstacle_penetration_mm,
                f"a leg is {self.obstacle_penetration_mm:.0f} mm inside an obstacle",
            ),
            (
                self.body_clearance_m < limits.body_clearance_m,
                f"a joint centre is {-self.body_clearance_m * 100:.0f} cm below the ground",
            ),
            (
                self.velocity_jump_mps > limits.velocity_jump_mps,
                f"the centre of mass's velocity jumps {self.velocity_jump_mps:.2f} m/s at a "
                "contact change (an impulse)",
            ),
        ]
        return [text for failed, text in checks if failed]


def frame_derivatives(
    motion: Motion, cutoff_hz: float | None = None
) -> tuple[Tensor, Tensor, Tensor]:
    """``q, qd, qdd`` ``(T, C)`` from the frames: central differences of continuous
    channels (one-sided, second order, at the ends).

    cutoff_hz: low-pass the channels first (4th-order zero-phase Butterworth), as
    biomechanics does before differentiating captured motion twice; None for smooth
    (synthesized) motion.
    """
    values = unwrap_channels(motion).channels
    if cutoff_hz is not None:
        values = _low_pass(values, cutoff_hz, motion.fps)
    return _with_derivatives(values, motion.frame_time)


def _low_pass(values: np.ndarray, cutoff_hz: float, fps: float) -> np.ndarray:
    """``values (T, ...)`` through a 4th-order zero-phase Butterworth along the frames."""
    b, a = butter(2, cutoff_hz, fs=fps)
    padlen = min(3 * max(len(a), len(b)), values.shape[0] - 1)
    filtered: np.ndarray = filtfilt(b, a, values, axis=0, padlen=padlen)
    return filtered


def _with_derivatives(values: np.ndarray, dt: float) -> tuple[Tensor, Tensor, Tensor]:
    """``values (T, ...)`` and their first and second central differences (one-sided,
    second order, at the ends), as float64 tensors."""
    first = np.gradient(values, dt, axis=0, edge_order=2)
    second = np.gradient(first, dt, axis=0, edge_order=2)
    x, xd, xdd = (
        torch.tensor(np.ascontiguousarray(v), dtype=torch.float64) for v in (values, first, second)
    )
    return x, xd, xdd


def frame_relative_motion(motion: Motion, cutoff_hz: float | None = None) -> RelativeMotion:
    """The joints' relative motions ``(T, J, ...)`` from the frames' rotation matrices:
    central differences of their entries (as :func:`frame_derivatives` does the
    channels), so that they stay smooth where the file's Euler angles lock.

    cutoff_hz: low-pass the entries first (as :func:`frame_derivatives`), then take the
    nearest rotation of each filtered matrix (its polar factor).
    """
    channels = torch.tensor(motion.channels, dtype=torch.float64)
    joints = tuple(range(motion.skeleton.num_joints))
    R = local_rotations(motion.skeleton, channels, joints).numpy()  # (T, J, 3, 3)
    if cutoff_hz is not None:
        U, _, Vt = np.linalg.svd(_low_pass(R, cutoff_hz, motion.fps))
        R = U @ Vt  # no reflection: the filtered matrices stay near rotations
    rotation, first, second = _with_derivatives(R, motion.frame_time)
    return RelativeMotion(joints, rotation, *rotation_rates(rotation, first, second))


def frame_inverse_dynamics(
    body: Body, motion: Motion, cutoff_hz: float | None = None
) -> InverseDynamicsResult:
    """Inverse dynamics at every frame ``(T, ...)``: the root from its channels'
    differences, the joints from their rotation matrices' (:func:`frame_relative_motion`)."""
    q, qd, qdd = frame_derivatives(motion, cutoff_hz)
    return inverse_dynamics(body, q, qd, qdd, relative=frame_relative_motion(motion, cutoff_hz))


def _support_margin(split: FootWrenches, centres: Tensor, corners: Tensor, down: Tensor) -> Tensor:
    """Metres ``(T,)``: the total centre of pressure's signed distance inside the
    support polygon of the feet down (:func:`solver.ground.support_margins`; centres
    ``(T, 2, 3)``, ``corners (T, 2, 4, 3)``, ``down (T, 2)``); nan where no foot
    pushes."""
    margins, on_hull, total = support_margins(split, centres, corners, down)
    margins = margins / torch.where(total > 0, total, 1.0)[:, None]
    inside = torch.where(on_hull, margins, torch.full_like(margins, math.inf))
    margin = inside.min(dim=-1).values
    return torch.where((total > 0) & torch.isfinite(margin), margin, math.nan)


def _foot_world(
    feet: tuple[FootGeometry, FootGeometry],
    rotation: Tensor,
    origin: Tensor,
    rows: list[int],
    attr: str,
) -> Tensor:
    """World positions ``(T, 2, 3)`` of one point ``attr`` (``"heel"``, ``"toe"``) of each
    foot."""
    out = []
    for foot, row in zip(feet, rows, strict=True):
        local = torch.tensor(getattr(foot, attr), dtype=torch.float64)
        out.append(origin[:, row] + (rotation[:, row] @ local[:, None])[..., 0])
    return torch.stack(out, dim=1)


def validity_metrics(
    motion: Motion,
    body: Body,
    schedule: ContactSchedule,
    ground: float = 0.0,
    cutoff_hz: float | None = None,
    guard_s: float = 0.0,
    obstacles: Boxes | None = None,
) -> ValidityReport:
    """Validity of ``motion`` (SI, true frame rate) for ``body`` under ``schedule``
    among ``obstacles`` (boxes standing on ``y = 0``; none by default);
    ``cutoff_hz`` filters captured motion before differentiating (see
    :func:`frame_derivatives`); ``guard_s`` leaves out flight frames that close to a
    take-off or landing (filtering smears the impacts of captured motion into them)."""
    guard_frames = round(guard_s / motion.frame_time)
    if schedule.down.shape != (motion.num_frames, 2):
        raise ValueError(
            f"schedule.down must have shape ({motion.num_frames}, 2), got {schedule.down.shape}"
        )
    result = frame_inverse_dynamics(body, motion, cutoff_hz)
    k = result.kinematics
    mom = momentum(body, k)
    weight = body.total_mass * float(-GRAVITY[1])
    about_com = result.root_torque - torch.linalg.cross(
        mom.com - k.origin[:, 0], result.root_force, dim=-1
    )
    force = external_force(body, mom.com, motion.frame_time)
    about_root = about_com + torch.linalg.cross(mom.com - k.origin[:, 0], force, dim=-1)
    down = torch.tensor(schedule.down)
    flight = ~down.any(-1)
    # The two frames at each end of the clip hold one-sided differences: left out.
    interior = torch.zeros_like(flight)
    interior[2:-2] = True
    measured = interior & ~torch.tensor(schedule.spanning())
    in_flight = flight & measured & ~torch.tensor(schedule.near_changes(guard_frames))
    feet = foot_geometry(body.skeleton)
    rows = [k.joints.index(f.joint) for f in feet]
    centres, corners, _ = lifted_support(
        feet, k.rotation[:, rows], k.origin[:, rows], schedule.parts_tensor()
    )
    points = torch.stack(
        (
            _foot_world(feet, k.rotation, k.origin, rows, "heel"),
            _foot_world(feet, k.rotation, k.origin, rows, "toe"),
        ),
        dim=2,
    )
    stance = down.any(-1) & measured
    split = split_ground_wrench(force, about_root, k.origin[:, 0], mom.com, centres, down, ground)
    normal = split.force[..., 1]
    active = down & stance[:, None]
    margin = _support_margin(split, centres, corners, down)
    return ValidityReport(
        flight_force_pct=_max(force.norm(dim=-1)[in_flight]) / weight * 100,
        flight_torque_pct=_max(about_com.norm(dim=-1)[in_flight]) / weight * 100,
        friction_ratio=_max(split.friction_ratio[active & (normal > 0)]),
        pulling_frames=int((active & (normal <= 0)).any(-1).sum()),
        cop_margin_m=-_max(-margin[stance & (normal.sum(-1) > 0)]),
        sliding_mm=_sliding(points, schedule.down) * 1000,
        penetration_mm=max(0.0, ground - float(points[..., 1].min())) * 1000,
        body_clearance_m=float(k.origin[:, above_feet(body.skeleton, feet, k.joints), 1].min())
        - ground,
        velocity_jump_mps=velocity_jump(mom.com, schedule, motion.frame_time),
        obstacle_penetration_mm=_obstacle_penetration(body, k, feet, obstacles) * 1000,
    )


def external_force(body: Body, com: Tensor, frame_time: float) -> Tensor:
    """The net external force ``(T, 3)`` (N) the frames' centre of mass ``com (T, 3)``
    needs: ``M (a - g)``, with ``a`` its second central differences (as
    :func:`frame_derivatives` takes them).

    Why not the inverse dynamics' root force: that sums the segments' accelerations,
    built from the rotation matrices' differences, whose truncation error grows with
    the frame time squared and the limbs' speed (an exactly ballistic flight of a leap
    read 7.1 % of body weight at 30 fps and 0.71 % at 120 fps; the paper's condition is
    on the centre of mass's acceleration, and its second differences are exact on a
    parabola at any frame rate). The torque about the centre of mass needs the
    segments' rotations and stays the inverse dynamics'."""
    _, _, acceleration = _with_derivatives(com.numpy(), frame_time)
    gravity = torch.tensor(GRAVITY, dtype=torch.float64)
    force: Tensor = body.total_mass * (acceleration - gravity)
    return force


def _obstacle_penetration(
    body: Body, k: Kinematics, feet: tuple[FootGeometry, FootGeometry], obstacles: Boxes | None
) -> float:
    """Metres: the deepest of the legs' points and the joint centres inside a box."""
    if obstacles is None or obstacles.count == 0:
        return 0.0
    legs = leg_points(body.skeleton, feet, k.joints, k.rotation, k.origin)
    return float(penetration(torch.cat((legs, k.origin), dim=-2), obstacles))


# Frames on each side of a contact change whose one-sided difference gives the centre
# of mass's velocity there (third order: exact on cubics; module doc).
JUMP_FRAMES = 4


def velocity_jump(com: Tensor, schedule: ContactSchedule, frame_time: float) -> float:
    """The largest change ``|v+ - v-|`` m/s of the centre of mass ``(T, 3)`` across the
    schedule's contact changes: its velocity at the instant of each change from the
    :data:`JUMP_FRAMES` frames before and those after (one-sided); changes with fewer
    frames on a side are left out (``nan`` when none remains)."""
    T = com.shape[0]
    times = np.arange(T) * frame_time
    changes = schedule.changes()
    instants = (
        np.asarray(schedule.change_times, dtype=np.float64)
        if schedule.change_times is not None
        else times[changes] - 0.5 * frame_time
    )
    if len(instants) != len(changes):
        raise ValueError(
            f"the schedule has {len(changes)} contact changes but {len(instants)} change times"
        )
    worst = float("nan")
    for first, instant in zip(changes, instants, strict=True):
        if first < JUMP_FRAMES or first + JUMP_FRAMES > T:
            continue
        before = np.arange(first - JUMP_FRAMES, first)
        after = np.arange(first, first + JUMP_FRAMES)
        v = [
            torch.tensor(difference_weights(times[frames], float(instant), 1)) @ com[frames]
            for frames in (before, after)
        ]
        jump = float((v[1] - v[0]).norm())
        worst = jump if math.isnan(worst) else max(worst, jump)
    return worst


def _max(values: Tensor) -> float:
    return float(values.max()) if values.numel() else float("nan")


def _sliding(points: Tensor, down: np.ndarray) -> float:
    """Metres: the largest horizontal travel in one stance of the foot point that stays
    put best, of its heel and toe ``points (T, 2, 2, 3)``: a foot rolling onto its toes
    before lift-off (or down from them) does not slide."""
    worst = 0.0
    for side in range(2):
        series = down[:, side].astype(np.int8)
        edges = np.flatnonzero(np.diff(np.concatenate(([0], series, [0]))))
        for start, stop in zip(edges[::2], edges[1::2], strict=True):
            xz = points[start:stop, side][..., [0, 2]]  # (n, 2, 2)
            travel = (xz - xz[:1]).norm(dim=-1).max(dim=0).values.min()
            worst = max(worst, float(travel))
    return worst
