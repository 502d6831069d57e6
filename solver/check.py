"""What :command:`lowdim check` reports: a motion's validity against its job spec, from
its frames alone.

Nothing of an optimizer's state is used: the motion's frames, the spec and the de Leva
body give everything, so a synthesized motion and a captured clip are judged alike.

1. The contact schedule comes from the spec: phase ``i`` covers ``[start_i, end_i)``
   seconds (the running sum of the phase durations), sampled at the frames.
2. :func:`solver.validity.validity_metrics` gives the flight residuals (centre-of-mass
   acceleration error against gravity and angular-momentum drift about the centre of
   mass, as % of body weight), the friction ratio, pulling and centre-of-pressure margin
   of the ground force stance needs, foot sliding and ground penetration.
3. Joint torques come from inverse dynamics with the ground's reaction (Ko and Badler's
   split, :func:`solver.ground.split_ground_wrench`) acting on the feet; their magnitude
   is compared with the table of :mod:`solver.limits`.
4. Start, end and key poses: the frame nearest each pose's time against the spec's pose,
   as the RMS difference of the rotation channels (degrees).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
import torch
from torch import Tensor

from schemas.spec import JobSpec, PoseRef
from solver.body import Body
from solver.database import ClipNotFoundError, MotionDatabase, find_convention
from solver.dynamics import InverseDynamicsResult, momentum
from solver.ground import (
    PART_CODES,
    FootWrenches,
    foot_geometry,
    lifted_support,
    split_ground_wrench,
)
from solver.limits import JointRole, TorqueLimits, torque_limits
from solver.motion import Motion
from solver.obstacles import obstacle_boxes
from solver.pca import channel_name, nearest_branch, select_channels
from solver.skeleton import FloatArray, Skeleton
from solver.sketch import sketch_clip
from solver.validity import (
    ContactSchedule,
    ValidityReport,
    ValidityThresholds,
    frame_inverse_dynamics,
    validity_metrics,
)

# Seconds: absorbs the rounding of phase durations (written to 6 decimals) when frames
# fall exactly on a phase boundary.
BOUNDARY_TOLERANCE = 1e-4
MIN_FRAMES = 5  # two frames at each end hold one-sided differences


@dataclass(frozen=True)
class TorquePeak:
    """The joint torque nearest its limit: joint name and role, frame index, torque
    magnitude and limit (N m)."""

    joint: str
    role: JointRole
    frame: int
    torque_nm: float
    limit_nm: float

    @property
    def excess(self) -> float:
        """``(|torque| - limit) / limit``, 0 when within the limit."""
        return max(0.0, (self.torque_nm - self.limit_nm) / self.limit_nm)


@dataclass(frozen=True)
class CheckRow:
    """One line of the check: ``value`` against ``limit`` in ``unit``; ``at_most``: the
    value must not exceed the limit (else: not fall below it). ``nan`` (no frames to
    measure) passes."""

    metric: str
    value: float
    limit: float
    unit: str
    at_most: bool = True

    @property
    def passed(self) -> bool:
        if math.isnan(self.value):
            return True
        return self.value <= self.limit if self.at_most else self.value >= self.limit


@dataclass(frozen=True)
class CheckReport:
    """The check of one motion against its spec.

    validity: the metrics of :func:`solver.validity.validity_metrics`; start_pose_deg,
    end_pose_deg: RMS pose errors in degrees; key_pose_deg: one per key pose of the
    spec, in its order; torque: the joint nearest its torque limit; limits: the
    thresholds used; failures: the broken ones, as sentences (empty: the motion passes).
    """

    validity: ValidityReport
    start_pose_deg: float
    end_pose_deg: float
    key_pose_deg: tuple[float, ...]
    key_pose_times: tuple[float, ...]
    torque: TorquePeak
    limits: ValidityThresholds
    failures: tuple[str, ...]

    @property
    def passed(self) -> bool:
        return not self.failures

    def rows(self) -> list[CheckRow]:
        """Every metric with its limit, in the order the CLI prints them."""
        v, t = self.validity, self.limits
        rows = [
            CheckRow("flight residual force", v.flight_force_pct, t.flight_force_pct, "% BW"),
            CheckRow("flight residual torque", v.flight_torque_pct, t.flight_torque_pct, "% BW m"),
            CheckRow("stance friction ratio", v.friction_ratio, t.friction, "mu"),
            CheckRow("stance frames pulling", float(v.pulling_frames), 0.0, "frames"),
            CheckRow("COP margin", v.cop_margin_m * 100, t.cop_margin_m * 100, "cm", False),
            CheckRow("foot sliding", v.sliding_mm, t.sliding_mm, "mm"),
            CheckRow("ground penetration", v.penetration_mm, t.penetration_mm, "mm"),
            CheckRow(
                "obstacle penetration",
                v.obstacle_penetration_mm,
                t.obstacle_penetration_mm,
                "mm",
            ),
            CheckRow(
                "body clearance", v.body_clearance_m * 100, t.body_clearance_m * 100, "cm", False
            ),
            CheckRow(
                "velocity jump at contact changes", v.velocity_jump_mps, t.velocity_jump_mps, "m/s"
            ),
            CheckRow(
                f"torque-limit excess ({self.torque.joint})",
                self.torque.excess * 100,
                t.torque_excess * 100,
                "% over",
            ),
            CheckRow("start pose error", self.start_pose_deg, t.pose_deg, "deg"),
            CheckRow("end pose error", self.end_pose_deg, t.pose_deg, "deg"),
        ]
        rows += [
            CheckRow(f"key pose {k} error (t={time:g} s)", error, t.pose_deg, "deg")
            for k, (error, time) in enumerate(
                zip(self.key_pose_deg, self.key_pose_times, strict=True)
            )
        ]
        return rows


def spec_thresholds(spec: JobSpec, base: ValidityThresholds | None = None) -> ValidityThresholds:
    """``base`` (default: the documented defaults) with mu from ``spec.solver.friction``."""
    return replace(base or ValidityThresholds(), friction=spec.solver.friction)


def spec_schedule(spec: JobSpec, num_frames: int, frame_time: float) -> ContactSchedule:
    """Feet down at each of ``num_frames`` frames ``frame_time`` seconds apart.

    Phase ``i`` covers ``[start_i, end_i)`` seconds; frames past the last phase's end (at
    most one frame time, else ``ValueError``) belong to it. Every phase needs a fixed
    duration, and only foot contacts are known to the check.
    """
    durations: list[float] = []
    table = np.zeros((len(spec.phases), 2), dtype=bool)
    parts = np.zeros((len(spec.phases), 2), dtype=np.int64)
    for i, phase in enumerate(spec.phases):
        if phase.duration is None:
            raise ValueError(
                f"phases[{i}] has no fixed duration; check needs the duration of every phase: "
                "check against the solved spec (`lowdim synth --solved-spec`, or the "
                "report's solved_spec)"
            )
        hands = [c.limb for c in phase.contacts if c.limb.endswith("_hand")]
        if hands:
            raise ValueError(f"phases[{i}] has hand contacts {hands}; check handles feet only")
        durations.append(phase.duration)
        limbs = {c.limb for c in phase.contacts}
        table[i] = ("left_foot" in limbs, "right_foot" in limbs)
        for c in phase.contacts:
            parts[i, 0 if c.limb == "left_foot" else 1] = PART_CODES[c.part]
    ends = np.cumsum(durations)
    covered = num_frames * frame_time
    if abs(ends[-1] - covered) > frame_time + BOUNDARY_TOLERANCE:
        raise ValueError(
            f"the motion has {num_frames} frames at {1 / frame_time:g} fps ({covered:.4f} s) "
            f"but the spec's phases add up to {ends[-1]:.4f} s"
        )
    t = np.arange(num_frames) * frame_time + BOUNDARY_TOLERANCE
    phase_of_frame = np.minimum(np.searchsorted(ends, t, side="right"), len(durations) - 1)
    down = table[phase_of_frame]
    # Each change of contact happens at the phase boundary between its two frames.
    changes = ContactSchedule(down).changes()
    boundaries = ends[:-1]
    instants = (
        tuple(
            float(boundaries[np.abs(boundaries - (c - 0.5) * frame_time).argmin()]) for c in changes
        )
        if len(boundaries)
        else ()
    )
    return ContactSchedule(down, instants, parts[phase_of_frame] if parts.any() else None)


PoseSource = Callable[[str], Motion]


def database_poses(db: MotionDatabase) -> PoseSource:
    """Clips for clip-frame poses, as the spec's frame sees them: turned to face +Z at
    their first frame and put on the ground y = 0 (as ``spec-from-clip`` does); loaded
    once each."""
    cache: dict[str, Motion] = {}

    def load(clip: str) -> Motion:
        if clip not in cache:
            try:
                cache[clip] = sketch_clip(db.load(clip)).motion
            except ClipNotFoundError:
                raise ValueError(f"no clip {clip!r} in the database at {db.root}") from None
        return cache[clip]

    return load


def resolve_pose(
    pose: PoseRef, skeleton: Skeleton, clips: PoseSource | None, where: str
) -> FloatArray:
    """``(C,)`` channels (metres, radians) of a spec pose on ``skeleton``; ``where`` names
    the pose in errors (``"end_pose"``)."""
    C = skeleton.num_channels
    if pose.channels is not None:
        values = np.asarray(pose.channels, dtype=np.float64)
        if values.shape != (C,):
            raise ValueError(
                f"{where}.channels has {values.size} values; the character's skeleton has {C}"
            )
        out: FloatArray = np.where(skeleton.is_rotation_channel, np.radians(values), values)
        return out
    if clips is None:
        raise ValueError(f"{where} is a clip frame; resolving it needs the motion database")
    if pose.clip is None or pose.frame is None:
        raise ValueError(f"{where} needs channels, or a clip and a frame")
    clip = clips(pose.clip)
    if not clip.skeleton.same_structure(skeleton):
        raise ValueError(f"{where}: clip {pose.clip} does not have the character's skeleton")
    if pose.frame >= clip.num_frames:
        raise ValueError(
            f"{where}.frame {pose.frame} is past the end of {pose.clip} ({clip.num_frames} frames)"
        )
    frame: FloatArray = clip.channels[pose.frame]
    return frame


def pose_error_deg(actual: FloatArray, target: FloatArray, skeleton: Skeleton) -> float:
    """RMS difference in degrees of two poses ``(C,)`` (radians) over the rotation
    channels of every joint but fingers, thumbs and eyes (a basis's angle vector,
    :func:`solver.pca.select_channels`). Each Euler triple of ``actual`` is first put on
    the branch nearest ``target``: equal rotations give 0."""
    index = list(select_channels(skeleton).index)
    names = [channel_name(skeleton, i) for i in index]
    aligned = nearest_branch(actual[index], target[index], names)
    return math.degrees(float(np.sqrt(np.mean((aligned - target[index]) ** 2))))


def ground_wrenches(
    body: Body, result: InverseDynamicsResult, schedule: ContactSchedule, ground: float = 0.0
) -> FootWrenches:
    """The ground's action on each foot ``(T, 2, ...)``: the root's residual wrench split
    between the feet down (Ko and Badler), zero for feet in the air."""
    k = result.kinematics
    feet = foot_geometry(body.skeleton)
    rows = [k.joints.index(foot.joint) for foot in feet]
    centres, _, _ = lifted_support(
        feet, k.rotation[:, rows], k.origin[:, rows], schedule.parts_tensor()
    )
    com = momentum(body, k).com
    down = torch.tensor(schedule.down)
    return split_ground_wrench(
        result.root_force,
        result.root_torque,
        k.origin[:, 0],
        com,
        centres,
        down,
        ground,
    )


def torques_with_ground(
    body: Body, result: InverseDynamicsResult, wrenches: FootWrenches, joints: tuple[int, ...]
) -> Tensor:
    """World joint torques ``(T, L, 3)`` N m of ``joints`` (about their origins) with the
    ground's reaction acting on the feet.

    Inverse dynamics is linear in the applied forces: a joint whose subtree holds foot
    ``i`` needs ``(cop_i - o_j) x F_i + m_i e_y`` less torque, with ``F_i`` the ground
    force at the centre of pressure and ``m_i`` the free moment about the vertical. (Where
    a foot would have to pull, the split's centre of pressure is taken as it is; those
    frames fail the check anyway.)
    """
    k = result.kinematics
    skeleton = body.skeleton
    feet = foot_geometry(skeleton)
    holds = torch.zeros((len(joints), 2), dtype=torch.float64)
    for i, foot in enumerate(feet):
        j = foot.joint
        while j >= 0:
            if j in joints:
                holds[joints.index(j), i] = 1.0
            j = skeleton.parents[j]
    origin = k.origin[:, [k.joints.index(j) for j in joints]]  # (T, L, 3)
    arm = wrenches.cop[:, None] - origin[:, :, None]  # (T, L, 2, 3)
    force = wrenches.force[:, None].expand_as(arm)
    free = torch.zeros_like(wrenches.force)
    free[..., 1] = wrenches.moment
    moment = torch.linalg.cross(arm, force, dim=-1) + free[:, None]
    applied = (holds[None, :, :, None] * moment).sum(-2)
    torques: Tensor = result.joint_torque[:, list(joints)] - applied
    return torques


def torque_peak(
    torques: Tensor, limits: TorqueLimits, skeleton: Skeleton, spanning: np.ndarray | None = None
) -> TorquePeak:
    """The joint and frame where ``|torque| / limit`` is largest; torques ``(T, L, 3)`` of
    ``limits.joints``, the two frames at each end (one-sided differences) and the frames
    ``spanning (T,)`` a contact change (:meth:`ContactSchedule.spanning`) left out."""
    ratio = torques.norm(dim=-1) / torch.tensor(limits.limits)  # (T, L)
    left_out = torch.ones(ratio.shape[0], dtype=torch.bool)
    left_out[2:-2] = False
    if spanning is not None:
        left_out |= torch.tensor(spanning)
    ratio = torch.where(left_out[:, None], torch.zeros((), dtype=ratio.dtype), ratio)
    frame, column = divmod(int(ratio.argmax()), len(limits.joints))
    return TorquePeak(
        joint=skeleton.names[limits.joints[column]],
        role=limits.roles[column],
        frame=frame,
        torque_nm=float(torques[frame, column].norm()),
        limit_nm=float(limits.limits[column]),
    )


def check_motion(
    motion: Motion,
    spec: JobSpec,
    body: Body,
    thresholds: ValidityThresholds | None = None,
    *,
    db: MotionDatabase | None = None,
    cutoff_hz: float | None = None,
    guard_s: float = 0.0,
) -> CheckReport:
    """Check ``motion`` (SI units, true frame rate, ground ``y = 0``) against ``spec``.

    body: the character's de Leva body (its skeleton is the motion's); thresholds:
    default :func:`spec_thresholds` (the documented defaults, mu from the spec); db:
    resolves poses given as clip frames; cutoff_hz, guard_s: see
    :func:`solver.validity.validity_metrics` (low-pass captured motion; leave out flight
    frames near contact changes). ``ValueError`` when the inputs do not fit together.
    """
    _check_inputs(motion, body, cutoff_hz, guard_s)
    limits = thresholds if thresholds is not None else spec_thresholds(spec)
    schedule = spec_schedule(spec, motion.num_frames, motion.frame_time)
    start, end, keys = spec_pose_errors(motion, spec, db)
    validity = validity_metrics(
        motion,
        body,
        schedule,
        ground=0.0,
        cutoff_hz=cutoff_hz,
        guard_s=guard_s,
        obstacles=obstacle_boxes(spec.obstacles),
    )
    peak = _torque_check(motion, body, schedule, cutoff_hz)
    failures = validity.failures(limits)
    if peak.excess > limits.torque_excess:
        failures.append(
            f"{peak.joint} ({peak.role}) needs {peak.torque_nm:.0f} N m at frame {peak.frame}, "
            f"{peak.excess * 100:.0f}% over its {peak.limit_nm:.0f} N m limit"
        )
    named = [("start pose", start), ("end pose", end)]
    named += [(f"key pose {k} (t={p.time:g} s)", keys[k]) for k, p in enumerate(spec.key_poses)]
    failures += [
        f"{label} is {error:.1f} deg RMS off > {limits.pose_deg} deg"
        for label, error in named
        if error > limits.pose_deg
    ]
    return CheckReport(
        validity=validity,
        start_pose_deg=start,
        end_pose_deg=end,
        key_pose_deg=keys,
        key_pose_times=tuple(k.time for k in spec.key_poses),
        torque=peak,
        limits=limits,
        failures=tuple(failures),
    )


def spec_pose_errors(
    motion: Motion, spec: JobSpec, db: MotionDatabase | None = None
) -> tuple[float, float, tuple[float, ...]]:
    """Pose errors (degrees RMS, :func:`pose_error_deg`) of the first frame against the
    start pose, the last against the end pose, and the frame nearest each key pose's time
    against it; ``db`` resolves clip-frame poses."""
    clips = database_poses(db) if db is not None else None
    skeleton = motion.skeleton
    last = motion.num_frames - 1

    def error_at(pose: PoseRef, frame: int, where: str) -> float:
        target = resolve_pose(pose, skeleton, clips, where)
        return pose_error_deg(motion.channels[frame], target, skeleton)

    keys = tuple(
        error_at(key, min(round(key.time / motion.frame_time), last), f"key_poses[{k}]")
        for k, key in enumerate(spec.key_poses)
    )
    return (
        error_at(spec.start_pose, 0, "start_pose"),
        error_at(spec.end_pose, last, "end_pose"),
        keys,
    )


def _check_inputs(motion: Motion, body: Body, cutoff_hz: float | None, guard_s: float) -> None:
    if not body.skeleton.same_structure(motion.skeleton):
        raise ValueError("the body's skeleton is not the motion's")
    if motion.num_frames < MIN_FRAMES:
        raise ValueError(f"check needs at least {MIN_FRAMES} frames, got {motion.num_frames}")
    if cutoff_hz is not None and not 0 < cutoff_hz < motion.fps / 2:
        raise ValueError(
            f"cutoff_hz must lie between 0 and half the frame rate ({motion.fps / 2:g} Hz), "
            f"got {cutoff_hz:g}"
        )
    if not guard_s >= 0:
        raise ValueError(f"guard_s must be >= 0 seconds, got {guard_s}")


def _torque_check(
    motion: Motion, body: Body, schedule: ContactSchedule, cutoff_hz: float | None
) -> TorquePeak:
    convention = find_convention(body.skeleton)
    if convention is None:
        raise ValueError("the skeleton's convention is unknown: no torque limits for it")
    limits = torque_limits(body.skeleton, convention.name, body.total_mass)
    result = frame_inverse_dynamics(body, motion, cutoff_hz)
    wrenches = ground_wrenches(body, result, schedule)
    torques = torques_with_ground(body, result, wrenches, limits.joints)
    return torque_peak(torques, limits, body.skeleton, schedule.spanning())
