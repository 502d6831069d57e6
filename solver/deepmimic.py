"""DeepMimic ``humanoid3d`` motion files (JSON), read into the BVH model.

A character file (``humanoid3d.txt``) holds the skeleton as ``Skeleton.Joints``: each
joint an ``ID`` (its index, parents first), a ``Name``, a ``Type`` (``none`` for the
root, ``spherical``, ``revolute`` about its own z axis, ``fixed``), a ``Parent`` and its
origin ``AttachX/Y/Z`` in the parent's frame (metres, Y up); ``AttachTheta*``, a rest
rotation, is zero in every character lowdim reads (others are refused). ``BodyDefs``
gives each joint's body: a ``box``, ``sphere`` or ``capsule`` centred at its own
``Attach`` offset, sized by ``Param0-2``.

A motion file is ``{"Loop": ..., "Frames": [[dt, ...], ...]}``: per frame its duration
(the last row's is 0), the root's position and rotation quaternion ``(w, x, y, z)``,
then per joint after the root, in ID order, its rotation in its parent's frame: a
quaternion for a spherical joint, an angle (radians) for a revolute one, nothing for a
fixed one.

In the BVH model every joint that moves becomes a joint, in the depth-first order a BVH
file lists them, at its ``Attach`` offset with
channels ``Xrotation Yrotation Zrotation`` (``R = Rx Ry Rz``, :mod:`solver.rotation`),
the root with ``Xposition Yposition Zposition`` before them, a revolute joint with the
same three, its angle in ``Xrotation`` and the other two zero (lowdim's dynamics, IK
and bases take every joint as spherical). A fixed joint without children becomes an End
Site of its parent at its offset (the wrists). A moving joint without children gets an
End Site at the far face of its body, along the axis its body's centre lies on (the
ankles: the foot box's front, 13.35 cm ahead of the ankle; the neck: the head sphere's
top). Frame time: the first row's duration. Errors are :class:`DeepMimicError` with the
file and, for a frame, its row (from 1).

The humanoid faces +X at rest, the CMU skeletons +Z, which the rest of lowdim takes as
forward (the feet's heel-to-toe axis, a spec's facing). So the reader turns the whole
motion a quarter turn about the vertical, ``C = Ry(-90 deg)`` (+X to +Z): every offset
and end site becomes ``C o``, the root's path ``C p``, every local rotation ``C R
C^T``; then every point of the figure is ``C`` times the file's, and a revolute joint's
axis, its own z, becomes -x: its ``Xrotation`` is minus the file's angle.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch

from solver.bvh import DEFAULT_LIMITS, BVHError, BVHLimits, read_limited
from solver.motion import Motion
from solver.rotation import continuous_euler, quaternion_to_matrix
from solver.skeleton import EndSite, Skeleton

# A spherical joint's channels: R = Rx Ry Rz on the turned figure, the file's own axes
# in the order Rz Ry Rx (flexion, twist, abduction), so that the angles pass near
# gimbal lock where they did before the turn: decomposed Rz Ry Rx after it, the
# handspring's left hip swung 1.8 rad in a frame.
CHANNEL_ORDER = "XYZ"
JointType = Literal["none", "spherical", "revolute", "fixed"]
# Numbers of a frame row per joint type, after the row's duration.
_WIDTH: dict[str, int] = {"none": 7, "spherical": 4, "revolute": 1, "fixed": 0}
_ROTATIONS = ("Xrotation", "Yrotation", "Zrotation")


class DeepMimicError(BVHError):
    """A DeepMimic character or motion file that cannot be read, with where and why (a
    :class:`BVHError`, so callers that handle motion files catch one type)."""


@dataclass(frozen=True)
class DeepMimicBody:
    """A joint's body: ``shape`` (``box``, ``sphere``, ``capsule``), its centre
    ``attach (3,)`` in the joint's frame and its sizes ``params (3,)`` (a box's x, y, z
    extents; a sphere's diameter; a capsule's diameter and its height along y)."""

    shape: str
    attach: np.ndarray
    params: np.ndarray


@dataclass(frozen=True)
class DeepMimicJoint:
    """One joint of a character file."""

    name: str
    kind: JointType
    parent: int
    attach: np.ndarray
    body: DeepMimicBody | None = None


def _number(value: object, what: str, source: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise DeepMimicError(f"{what} must be a finite number, got {value!r}", source=source)
    return float(value)


def _vector(entry: dict[str, Any], keys: tuple[str, ...], what: str, source: str) -> np.ndarray:
    return np.array([_number(entry.get(k, 0.0), f"{what} {k}", source) for k in keys])


def _load_json(raw: bytes, source: str, limits: BVHLimits) -> Any:
    if len(raw) > limits.max_bytes:
        raise DeepMimicError(f"file exceeds {limits.max_bytes} bytes", source=source)
    try:
        return json.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise DeepMimicError(f"not UTF-8 text ({exc.reason})", source=source) from None
    except json.JSONDecodeError as exc:
        raise DeepMimicError(f"not JSON: {exc.msg}", line=exc.lineno, source=source) from None


def _body(entry: dict[str, Any], source: str) -> DeepMimicBody:
    shape = entry.get("Shape")
    if shape not in ("box", "sphere", "capsule"):
        raise DeepMimicError(
            f"body {entry.get('Name')!r} has unknown shape {shape!r}", source=source
        )
    what = f"body {entry.get('Name')!r}"
    return DeepMimicBody(
        shape=shape,
        attach=_vector(entry, ("AttachX", "AttachY", "AttachZ"), what, source),
        params=_vector(entry, ("Param0", "Param1", "Param2"), what, source),
    )


def parse_character(
    raw: bytes, source: str = "<character>", limits: BVHLimits = DEFAULT_LIMITS
) -> tuple[DeepMimicJoint, ...]:
    """The joints of a character file (module doc), in ID order."""
    document = _load_json(raw, source, limits)
    try:
        entries = document["Skeleton"]["Joints"]
    except (KeyError, TypeError):
        raise DeepMimicError("no Skeleton.Joints list", source=source) from None
    if not isinstance(entries, list) or not entries:
        raise DeepMimicError("Skeleton.Joints must be a non-empty list", source=source)
    if len(entries) > limits.max_joints:
        raise DeepMimicError(f"more than {limits.max_joints} joints", source=source)
    bodies = {
        b.get("Name"): _body(b, source) for b in document.get("BodyDefs", []) if isinstance(b, dict)
    }
    joints: list[DeepMimicJoint] = []
    for index, entry in enumerate(entries):
        if not isinstance(entry, dict) or entry.get("ID") != index:
            raise DeepMimicError(f"joint {index} must be an object with ID {index}", source=source)
        name, kind, parent = entry.get("Name"), entry.get("Type"), entry.get("Parent")
        if not isinstance(name, str) or not name:
            raise DeepMimicError(f"joint {index} has no name", source=source)
        if kind not in _WIDTH or (kind == "none") != (index == 0):
            raise DeepMimicError(
                f"joint {name!r} has type {kind!r}; the root alone is 'none', the others "
                "'spherical', 'revolute' or 'fixed'",
                source=source,
            )
        if not isinstance(parent, int) or not (parent == -1 if index == 0 else 0 <= parent < index):
            raise DeepMimicError(f"joint {name!r} has parent {parent!r}", source=source)
        rest = _vector(entry, ("AttachThetaX", "AttachThetaY", "AttachThetaZ"), name, source)
        if np.any(rest != 0.0):
            raise DeepMimicError(
                f"joint {name!r} has a rest rotation; not supported", source=source
            )
        attach = _vector(entry, ("AttachX", "AttachY", "AttachZ"), name, source)
        joints.append(DeepMimicJoint(name, kind, parent, attach, bodies.get(name)))
    names = [j.name for j in joints]
    if len(set(names)) != len(names):
        raise DeepMimicError("joint names must be unique", source=source)
    for j, joint in enumerate(joints):
        if joint.kind == "fixed" and any(k.parent == j for k in joints):
            raise DeepMimicError(
                f"fixed joint {joint.name!r} has children; not supported", source=source
            )
    return tuple(joints)


def parse_deepmimic_motion(
    raw: bytes,
    joints: tuple[DeepMimicJoint, ...],
    source: str = "<motion>",
    limits: BVHLimits = DEFAULT_LIMITS,
) -> tuple[float, np.ndarray]:
    """The frame time and the ``(T, 1 + 7 + ...)`` frame rows of a motion file for the
    character ``joints`` (module doc), rows checked for their width and numbers."""
    document = _load_json(raw, source, limits)
    frames = document.get("Frames") if isinstance(document, dict) else None
    if not isinstance(frames, list) or not frames:
        raise DeepMimicError("no Frames list", source=source)
    if len(frames) > limits.max_frames:
        raise DeepMimicError(f"more than {limits.max_frames} frames", source=source)
    width = 1 + sum(_WIDTH[j.kind] for j in joints)
    for row, frame in enumerate(frames, start=1):
        if not isinstance(frame, list) or len(frame) != width:
            size = len(frame) if isinstance(frame, list) else "no list"
            raise DeepMimicError(
                f"frame row {row} has {size} numbers; this character needs {width}",
                source=source,
            )
        for value in frame:
            _number(value, f"frame row {row}: a value", source)
    values = np.array(frames, dtype=np.float64)
    frame_time = float(values[0, 0])
    if not frame_time > 0:
        raise DeepMimicError(f"frame row 1 lasts {frame_time} s; must be positive", source=source)
    return frame_time, values


def _quaternions(values: np.ndarray, what: str, source: str) -> torch.Tensor:
    """``(T, 3, 3)`` rotations of ``(T, 4)`` quaternions, normalized (the files round
    them to about 1e-16); zero ones refused."""
    q = torch.from_numpy(values)
    norm = q.norm(dim=-1, keepdim=True)
    if bool((norm < 1e-6).any()):
        raise DeepMimicError(f"{what} has a zero quaternion", source=source)
    return quaternion_to_matrix(q / norm)


def _far_face(body: DeepMimicBody) -> tuple[float, float, float]:
    """The centre of the face of ``body`` farthest from its joint, along the axis of its
    centre's largest coordinate."""
    axis = int(np.argmax(np.abs(body.attach)))
    if body.shape == "box":
        half = body.params[axis] / 2
    elif body.shape == "sphere":
        half = body.params[0] / 2
    else:  # a capsule: its height along y, then its rounded end
        half = body.params[0] / 2 + (body.params[1] / 2 if axis == 1 else 0.0)
    tip = body.attach.copy()
    tip[axis] += math.copysign(half, body.attach[axis])
    return _point(tip)


def _point(v: np.ndarray) -> tuple[float, float, float]:
    x, y, z = (float(c) for c in v)
    return x, y, z


def _depth_first(joints: tuple[DeepMimicJoint, ...]) -> list[int]:
    """The joints' indices in the order a BVH file lists them: each joint's subtree
    before its next sibling, siblings in ID order."""
    order: list[int] = []
    stack = [0]
    while stack:
        j = stack.pop()
        order.append(j)
        stack.extend(sorted((k for k, c in enumerate(joints) if c.parent == j), reverse=True))
    return order


# The quarter turn about the vertical that takes the humanoid's +X (its facing) to +Z.
TURN = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])


def _turned(point: np.ndarray) -> tuple[float, float, float]:
    return _point(TURN @ point)


def deepmimic_to_motion(
    joints: tuple[DeepMimicJoint, ...], frame_time: float, values: np.ndarray, source: str = ""
) -> Motion:
    """The BVH-model :class:`Motion` of parsed character ``joints`` and frame rows
    ``values (T, W)`` (module doc)."""
    moving = [j for j in _depth_first(joints) if joints[j].kind != "fixed"]
    index = {j: i for i, j in enumerate(moving)}
    T = values.shape[0]
    locals_: dict[int, torch.Tensor] = {}
    revolute: dict[int, np.ndarray] = {}
    column = 1
    for j, joint in enumerate(joints):
        width = _WIDTH[joint.kind]
        block = values[:, column : column + width]
        column += width
        if joint.kind == "none":
            locals_[j] = _quaternions(block[:, 3:], joint.name, source)
        elif joint.kind == "spherical":
            locals_[j] = _quaternions(block, joint.name, source)
        elif joint.kind == "revolute":
            revolute[j] = block[:, 0]
    euler_joints = [j for j in moving if j in locals_]
    turn = torch.from_numpy(TURN)
    stacked = turn @ torch.stack([locals_[j] for j in euler_joints], dim=1) @ turn.T
    angles = continuous_euler(stacked, CHANNEL_ORDER).numpy()
    columns: list[np.ndarray] = []
    channels: list[tuple[str, ...]] = []
    for j in moving:
        if joints[j].kind == "revolute":
            angle = -revolute[j][:, None]
            columns.append(np.concatenate([angle, np.zeros((T, 2))], axis=1))
            channels.append(_ROTATIONS)
            continue
        if j == 0:
            columns.append(values[:, 1:4] @ TURN.T)
        columns.append(angles[:, euler_joints.index(j)])
        channels.append(
            ("Xposition", "Yposition", "Zposition", *_ROTATIONS) if j == 0 else _ROTATIONS
        )
    has_child = {joint.parent for joint in joints}
    end_sites = [
        EndSite(index[joint.parent], _turned(joint.attach))
        for joint in joints
        if joint.kind == "fixed"
    ]
    for j in moving:
        body = joints[j].body
        if j not in has_child and body is not None:
            end_sites.append(EndSite(index[j], _turned(np.array(_far_face(body)))))
    skeleton = Skeleton(
        names=tuple(joints[j].name for j in moving),
        parents=tuple(-1 if j == 0 else index[joints[j].parent] for j in moving),
        offsets=np.array([TURN @ joints[j].attach for j in moving]),
        channels=tuple(channels),
        end_sites=tuple(sorted(end_sites, key=lambda s: s.parent)),
        length_unit=1.0,
    )
    return Motion(skeleton, np.concatenate(columns, axis=1).reshape(T, -1), frame_time)


def read_deepmimic(
    motion_path: str | os.PathLike[str],
    character_path: str | os.PathLike[str],
    limits: BVHLimits = DEFAULT_LIMITS,
) -> Motion:
    """The motion of a DeepMimic motion file on the skeleton of its character file
    (``humanoid3d.txt``), in metres and radians at the file's frame time."""
    joints = parse_character(
        read_limited(character_path, limits, DeepMimicError), os.fspath(character_path), limits
    )
    source = os.fspath(motion_path)
    frame_time, values = parse_deepmimic_motion(
        read_limited(motion_path, limits, DeepMimicError), joints, source, limits
    )
    return deepmimic_to_motion(joints, frame_time, values, source)
