"""Job specs made from real clips, for comparing synthesized motion with ground truth.

:func:`spec_from_clip` reads what an animator would have sketched from a captured
motion: its start and end poses, the detected contact phases with their durations,
where each foot stood and which way it faced, and the peak height of the centre of
mass. The clip is first put in the spec's frame: turned to face +Z with the root above
the origin (Section 4.1) and shifted so that the ground it stands on is ``y = 0``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from schemas.spec import (
    BasisChoice,
    Character,
    ContactPart,
    ContactTarget,
    Controls,
    JobSpec,
    Limb,
    Phase,
    PoseRef,
)
from solver.body import build_body
from solver.contacts import ContactPhase, FootContact, contact_phases
from solver.database import ClipRecord, MotionDatabase
from solver.dynamics import body_kinematics, momentum
from solver.ground import foot_geometry
from solver.kinematics import forward_kinematics, local_rotations
from solver.motion import Motion
from solver.preprocess import face_positive_z
from solver.rotation import TUMBLE_AXES, heading_angle, without_heading_and_tumble

_PART: dict[FootContact, ContactPart] = {"foot": "whole", "heel": "heel", "toe": "toe"}
_LIMBS: tuple[Limb, Limb] = ("left_foot", "right_foot")


@dataclass(frozen=True)
class ClipSketch:
    """A clip in the spec's frame with what :func:`spec_from_clip` read from it.

    motion: the clip turned to face +Z and on the ground ``y = 0``; ground_shift: metres
    subtracted from heights; foot_centres: ``(T, 2, 3)`` support centres of the feet.
    """

    motion: Motion
    ground_shift: float
    foot_centres: np.ndarray
    phases: tuple[ContactPhase, ...]


def foot_centres(motion: Motion) -> np.ndarray:
    """``(T, 2, 3)`` world support centres of the left and right foot."""
    pose = forward_kinematics(motion.skeleton, motion.channels_tensor())
    out = []
    for foot in foot_geometry(motion.skeleton):
        R = pose.rotation[:, foot.joint]
        local = torch.tensor(foot.centre, dtype=torch.float64)
        out.append((pose.position[:, foot.joint] + (R @ local[:, None])[..., 0]).numpy())
    return np.stack(out, axis=1)


def sketch_clip(motion: Motion) -> ClipSketch:
    """Canonical frame, ground and contacts of a corrected clip (SI units, true rate)."""
    turned = face_positive_z(motion)
    phases = tuple(contact_phases(turned))
    centres = foot_centres(turned)
    heights = [
        centres[p.start : p.stop, s, 1] for p in phases for s in range(2) if _state(p, s) != "none"
    ]
    if not heights:
        raise ValueError("the clip never touches the ground: no contact to place a ground under")
    ground = float(np.median(np.concatenate(heights)))
    values = np.array(turned.channels, copy=True)
    y = turned.skeleton.position_channel_indices(0)["Y"]
    values[:, y] -= ground
    centres = centres.copy()
    centres[..., 1] -= ground
    return ClipSketch(turned.replace(channels=values), ground, centres, phases)


def _state(phase: ContactPhase, side: int) -> FootContact:
    return phase.left if side == 0 else phase.right


def _facing_deg(motion: Motion, joint: int, start: int, stop: int) -> float:
    pose = forward_kinematics(motion.skeleton, motion.channels_tensor()[start:stop])
    yaw = heading_angle(pose.rotation[:, joint]).numpy()
    return math.degrees(math.atan2(np.sin(yaw).mean(), np.cos(yaw).mean()))


def _contact_spans(phases: tuple[ContactPhase, ...], side: int) -> list[tuple[int, int]]:
    """Per phase, the frames ``[start, stop)`` of the whole contact of foot ``side`` that
    the phase is part of (the phases it stays down through, together)."""
    spans = [(p.start, p.stop) for p in phases]
    i = 0
    while i < len(phases):
        if _state(phases[i], side) == "none":
            i += 1
            continue
        j = i
        while j + 1 < len(phases) and _state(phases[j + 1], side) != "none":
            j += 1
        for k in range(i, j + 1):
            spans[k] = (phases[i].start, phases[j].stop)
        i = j + 1
    return spans


def phases_from_sketch(sketch: ClipSketch) -> list[Phase]:
    """Spec phases with fixed durations, contact parts, positions and facing. A foot that
    stays down through several phases gets one place and facing for all of them, taken
    over its whole contact: a foot in contact cannot move (:mod:`solver.feasibility`),
    though a captured one may pivot a few degrees, as 91_58's landing foot turns 9."""
    feet = foot_geometry(sketch.motion.skeleton)
    dt = sketch.motion.frame_time
    spans = [_contact_spans(sketch.phases, side) for side in range(2)]
    out = []
    for i, phase in enumerate(sketch.phases):
        contacts = []
        for side in range(2):
            state = _state(phase, side)
            if state == "none":
                continue
            start, stop = spans[side][i]
            centre = sketch.foot_centres[start:stop, side].mean(axis=0)
            contacts.append(
                ContactTarget(
                    limb=_LIMBS[side],
                    part=_PART[state],
                    position=(round(float(centre[0]), 4), round(float(centre[2]), 4)),
                    facing_deg=round(_facing_deg(sketch.motion, feet[side].joint, start, stop), 2),
                )
            )
        out.append(Phase(contacts=contacts, duration=round((phase.stop - phase.start) * dt, 6)))
    return out


def pose_channels(motion: Motion, frame: int) -> list[float]:
    """A frame's channels in spec units: metres for positions, degrees for rotations."""
    values = np.where(
        motion.skeleton.is_rotation_channel,
        np.degrees(motion.channels[frame]),
        motion.channels[frame],
    )
    return [round(float(v), 6) for v in values]


# Degrees of tumble beyond which a clip is a flip: its root's forward (or, in a side
# flip, lateral) axis sweeps through the vertical, so its heading is read from the axis
# it turns about.
FLIP_TUMBLE_DEG = 180.0


def flip_tumble(motion: Motion) -> tuple[str, float, float] | None:
    """For a flip, the body axis its root tumbles about (:data:`TUMBLE_AXES`: 'lateral'
    for a back or front flip, 'forward' for a side flip), whichever turns further, with
    the tumble and that axis' heading change, degrees, unwrapped over the frames; None
    when neither turns beyond :data:`FLIP_TUMBLE_DEG`."""
    R = local_rotations(motion.skeleton, motion.channels_tensor())[:, 0]
    turns = {}
    for axis in TUMBLE_AXES:
        heading, tumble = (np.unwrap(a.numpy()) for a in without_heading_and_tumble(R, axis)[1:])
        turns[axis] = (
            math.degrees(float(tumble[-1] - tumble[0])),
            math.degrees(float(heading[-1] - heading[0])),
        )
    axis = max(turns, key=lambda a: abs(turns[a][0]))
    if abs(turns[axis][0]) <= FLIP_TUMBLE_DEG:
        return None
    return axis, *turns[axis]


def clip_controls(motion: Motion, convention: str, phases: list[Phase]) -> Controls:
    """Peak COM height (when the clip has a flight), horizontal root travel and turn (the
    root's heading change, unwrapped over the frames); for a flip (:func:`flip_tumble`),
    its tumble and the turn of the axis it tumbles about."""
    body = build_body(motion.skeleton, convention)
    q = motion.channels_tensor()
    zero = torch.zeros_like(q)
    com = momentum(body, body_kinematics(body, q, zero, zero)).com.numpy()
    root = motion.root_position()
    R = local_rotations(motion.skeleton, q)[:, 0]
    # Unwrapped over every frame: a 265 degree jump turn must not read as -95.
    yaw = np.unwrap(heading_angle(R).numpy())
    turn = math.degrees(float(yaw[-1] - yaw[0]))
    flip = flip_tumble(motion)
    tumble = None
    if flip is not None:
        _, tumble, turn = flip
    return Controls(
        jump_height_m=round(float(com[:, 1].max()), 4)
        if any(p.is_flight for p in phases)
        else None,
        jump_length_m=round(float(np.linalg.norm(root[-1, [0, 2]] - root[0, [0, 2]])), 4),
        turn_deg=round(turn, 2),
        tumble_deg=None if tumble is None else round(tumble, 2),
    )


def default_basis(db: MotionDatabase, record: ClipRecord) -> list[str]:
    """Other clips of the same behaviour and skeleton convention."""
    return [
        r.id
        for r in db.index()
        if r.id != record.id and r.behavior == record.behavior and r.convention == record.convention
    ]


def spec_from_clip(
    motion: Motion,
    record: ClipRecord,
    basis: BasisChoice,
    character_clip: str,
) -> JobSpec:
    """The spec an animator would write for this clip (see module doc).

    motion: the clip, corrected (SI, true rate); record: its index entry (id, convention);
    basis: the space to synthesize it in, which must not contain the clip itself;
    character_clip: the database clip whose skeleton the spec names.
    """
    if isinstance(basis.clips, list) and record.id in basis.clips:
        raise ValueError(f"the basis must not contain the clip {record.id} itself")
    if record.id not in basis.exclude:
        basis = basis.model_copy(update={"exclude": [*basis.exclude, record.id]})
    sketch = sketch_clip(motion)
    phases = phases_from_sketch(sketch)
    controls = clip_controls(sketch.motion, record.convention, phases)
    flip = flip_tumble(sketch.motion)
    if flip is not None:  # a flip: its full circle stays out of the space
        basis = basis.model_copy(
            update={"heading": "separate", "tumble": "separate", "tumble_axis": flip[0]}
        )
    return JobSpec(
        name=f"from {record.id}",
        character=Character(clip=character_clip),
        basis=basis,
        phases=phases,
        start_pose=PoseRef(channels=pose_channels(sketch.motion, 0)),
        end_pose=PoseRef(channels=pose_channels(sketch.motion, sketch.motion.num_frames - 1)),
        controls=controls,
        output_fps=round(motion.fps, 6),
    )
