"""Acclaim ASF/AMC, the CMU database's original format, read into the BVH model.

An ASF file is the skeleton: bones, each with a rest ``direction`` and ``length`` in the
world frame, an ``axis`` (Euler angles of the bone's local frame ``C``), its degrees of
freedom (``dof rx ry rz``, a subset and an order) and a hierarchy; the root carries the
translation. An AMC file is the motion: per frame, its number, then one line per bone
with the values of its degrees of freedom.

The Acclaim kinematics (the CMU release's own, and the AMC parsers built on it): a
bone's world rotation is ``W = W_parent C M C^-1`` with ``M`` the frame's rotation,
applied about the axes in the order its ``dof`` line lists them (``rx ry rz``:
``M = Rz Ry Rx``), ``C`` the ``axis`` angles applied in the order the axis line names
(``XYZ``: ``C = Rz Ry Rx``); the bone's tip is its parent's tip plus
``length W direction``. In the BVH model each bone becomes a joint at its parent's tip
with world-aligned rest axes, offset by the parent's rest bone vector, its channels
``Zrotation Yrotation Xrotation`` of the local rotation ``C M C^-1`` (exact; with
``C`` the identity, the AMC values themselves); a bone without children ends in an End
Site at its own tip; the root is named ``hip``, as in the ASF-named BVH release
(convention B of the database README), so both share joint names.

Units: ``:units length L`` scales the file's lengths to inches times ``L`` (CMU: 0.45),
so a metre is ``L / 0.0254`` file units; ``angle deg`` or ``rad``. AMC files carry no
frame rate: :func:`read_asf_amc` takes it (CMU captured at 120 fps; the database README
names the clips that are not). Errors are :class:`ASFError` with the file and line.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np
import torch

from solver.bvh import DEFAULT_LIMITS, BVHError, BVHLimits, read_limited
from solver.motion import Motion
from solver.rotation import continuous_euler, euler_to_matrix
from solver.skeleton import EndSite, Skeleton

METRES_PER_INCH = 0.0254
ROOT_NAME = "hip"
CHANNEL_ORDER = "ZYX"  # every joint's rotation channels: R = Rz Ry Rx
_DOF_AXES = {"rx": "X", "ry": "Y", "rz": "Z"}
_ROOT_FIELDS = {"TX", "TY", "TZ", "RX", "RY", "RZ"}
_ROOT_DEFAULTS = {
    "order": "TX TY TZ RX RY RZ",
    "axis": "XYZ",
    "position": "0 0 0",
    "orientation": "0 0 0",
}


class ASFError(BVHError):
    """An ASF or AMC file that cannot be read, with where and why (a :class:`BVHError`,
    so callers that handle motion files catch one type)."""


@dataclass(frozen=True)
class ASFBone:
    """One bone: ``direction (3,)`` unit vector and ``length`` in file units, world
    frame at rest; ``axis (3,)`` angles (radians) and ``axis_order`` of its local frame;
    ``dof``: its rotation axes in AMC order (``"X"``, ``"Y"``, ``"Z"``)."""

    name: str
    direction: np.ndarray
    length: float
    axis: np.ndarray
    axis_order: str
    dof: tuple[str, ...]


@dataclass(frozen=True)
class ASFSkeleton:
    """An ASF file: ``length`` (the units' multiplier), ``degrees`` (angle unit), the
    root's AMC field order and rest ``position``/``orientation`` (with its axis order),
    the bones in file order and each bone's parent (``ROOT_NAME`` for the root)."""

    length: float
    degrees: bool
    root_order: tuple[str, ...]
    root_axis: str
    root_position: np.ndarray
    root_orientation: np.ndarray
    bones: dict[str, ASFBone]
    parents: dict[str, str]

    @property
    def metres_per_unit(self) -> float:
        return METRES_PER_INCH / self.length

    def topological(self) -> list[str]:
        """Bone names parents first, children in hierarchy order (depth first)."""
        children: dict[str, list[str]] = {}
        for child, parent in self.parents.items():
            children.setdefault(parent, []).append(child)
        out: list[str] = []
        stack = list(reversed(children.get(ROOT_NAME, [])))
        while stack:
            name = stack.pop()
            out.append(name)
            stack.extend(reversed(children.get(name, [])))
        return out


def _lines(raw: bytes, source: str, limits: BVHLimits) -> list[str]:
    if len(raw) > limits.max_bytes:
        raise ASFError(f"file is larger than {limits.max_bytes} bytes", source=source)
    if b"\x00" in raw:
        line = raw[: raw.index(b"\x00")].count(b"\n") + 1
        raise ASFError("file contains a NUL byte (binary data?)", line, source)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw[: exc.start].count(b"\n") + 1
        raise ASFError("file is not UTF-8 text", line, source) from None
    return text.splitlines()


def _numbers(words: list[str], count: int, what: str, line: int | None, source: str) -> np.ndarray:
    if len(words) != count:
        raise ASFError(f"{what} needs {count} numbers, got {len(words)}", line, source)
    try:
        values = np.array([float(w) for w in words], dtype=np.float64)
    except ValueError:
        raise ASFError(
            f"{what} holds a value that is not a number: {words}", line, source
        ) from None
    if not np.isfinite(values).all():
        raise ASFError(f"{what} holds a value that is not finite: {words}", line, source)
    return values


def _axis_order(word: str, line: int | None, source: str) -> str:
    order = word.upper()
    if sorted(order) != ["X", "Y", "Z"]:
        raise ASFError(f"axis order must be a permutation of XYZ, got {word!r}", line, source)
    return order


def _sections(lines: list[str], source: str) -> dict[str, list[tuple[int, list[str]]]]:
    """``{":name": [(line number, words), ...]}`` of the keyword sections."""
    sections: dict[str, list[tuple[int, list[str]]]] = {}
    current: str | None = None
    for number, text in enumerate(lines, start=1):
        words = text.split("#", 1)[0].split()
        if not words:
            continue
        if words[0].startswith(":"):
            current = words[0].lower()
            if current in sections:
                raise ASFError(f"section {current} appears twice", number, source)
            sections[current] = [(number, words[1:])] if len(words) > 1 else []
        elif current is None:
            raise ASFError(f"text before the first section: {text.strip()!r}", number, source)
        else:
            sections[current].append((number, words))
    return sections


def _units(entries: list[tuple[int, list[str]]], source: str) -> tuple[float, bool]:
    length, degrees = 1.0, True
    for number, words in entries:
        key = words[0].lower()
        if key == "length":
            length = float(_numbers(words[1:], 1, "units length", number, source)[0])
            if length <= 0:
                raise ASFError(f"units length must be positive, got {length}", number, source)
        elif key == "angle":
            if len(words) != 2 or words[1].lower() not in ("deg", "rad"):
                raise ASFError("units angle must be deg or rad", number, source)
            degrees = words[1].lower() == "deg"
    return length, degrees


def _parse_bone(entries: list[tuple[int, list[str]]], degrees: bool, source: str) -> ASFBone:
    fields: dict[str, tuple[int, list[str]]] = {}
    dof: tuple[str, ...] = ()
    first = entries[0][0] if entries else 0
    for number, words in entries:
        key = words[0].lower()
        if key.startswith("("):  # a further line of the joint limits, which are not read
            continue
        if key in fields and key != "limits":
            raise ASFError(f"bone field {key} appears twice", number, source)
        fields[key] = (number, words[1:])
        if key == "dof":
            unknown = [w for w in words[1:] if w.lower() not in _DOF_AXES]
            if unknown:
                raise ASFError(
                    f"dof holds {unknown}: only rotations rx, ry, rz are read", number, source
                )
            dof = tuple(_DOF_AXES[w.lower()] for w in words[1:])
            if len(set(dof)) != len(dof):
                raise ASFError(f"dof repeats an axis: {words[1:]}", number, source)
    for key in ("name", "direction", "length", "axis"):
        if key not in fields:
            raise ASFError(f"bone without {key}", first, source)
    number, words = fields["name"]
    if len(words) != 1:
        raise ASFError("a bone name is one word", number, source)
    name = words[0]
    direction = _numbers(fields["direction"][1], 3, "direction", fields["direction"][0], source)
    norm = float(np.linalg.norm(direction))
    length = float(_numbers(fields["length"][1], 1, "length", fields["length"][0], source)[0])
    if length < 0:
        raise ASFError(f"bone {name}: negative length {length}", fields["length"][0], source)
    if norm == 0 and length > 0:
        raise ASFError(f"bone {name}: zero direction", fields["direction"][0], source)
    number, words = fields["axis"]
    if len(words) != 4:
        raise ASFError("axis needs three angles and an order (e.g. 0 0 20 XYZ)", number, source)
    axis = _numbers(words[:3], 3, "axis", number, source)
    return ASFBone(
        name=name,
        direction=direction / norm if norm > 0 else direction,
        length=length,
        axis=np.radians(axis) if degrees else axis,
        axis_order=_axis_order(words[3], number, source),
        dof=dof,
    )


def _bones(
    entries: list[tuple[int, list[str]]], degrees: bool, source: str, limits: BVHLimits
) -> dict[str, ASFBone]:
    bones: dict[str, ASFBone] = {}
    block: list[tuple[int, list[str]]] | None = None
    for number, words in entries:
        key = words[0].lower()
        if key == "begin":
            if block is not None:
                raise ASFError("begin inside a bone", number, source)
            block = []
        elif key == "end":
            if block is None:
                raise ASFError("end without begin", number, source)
            bone = _parse_bone(block, degrees, source)
            if bone.name in bones or bone.name in (ROOT_NAME, "root"):
                named = next(n for n, w in block if w[0].lower() == "name")
                raise ASFError(f"bone name {bone.name!r} is used twice", named, source)
            bones[bone.name] = bone
            if len(bones) >= limits.max_joints:
                raise ASFError(f"more than {limits.max_joints - 1} bones", number, source)
            block = None
        elif block is None:
            raise ASFError(f"bone data outside begin/end: {words[0]!r}", number, source)
        else:
            block.append((number, words))
    if block is not None:
        raise ASFError("bonedata ends inside a bone (missing end)", entries[-1][0], source)
    return bones


def _hierarchy(
    entries: list[tuple[int, list[str]]], bones: dict[str, ASFBone], source: str
) -> dict[str, str]:
    parents: dict[str, str] = {}
    for number, words in entries:
        if words[0].lower() in ("begin", "end"):
            continue
        parent = ROOT_NAME if words[0] == "root" else words[0]
        if parent != ROOT_NAME and parent not in bones:
            raise ASFError(f"hierarchy names an unknown bone {words[0]!r}", number, source)
        for child in words[1:]:
            if child not in bones:
                raise ASFError(f"hierarchy names an unknown bone {child!r}", number, source)
            if child in parents:
                raise ASFError(f"bone {child!r} has two parents", number, source)
            parents[child] = parent
    orphans = [b for b in bones if b not in parents]
    if orphans:
        raise ASFError(f"bones outside the hierarchy: {orphans}", source=source)
    # every chain must reach the root (no cycles)
    for bone in bones:
        seen, node = set(), bone
        while node != ROOT_NAME:
            if node in seen:
                raise ASFError(f"the hierarchy has a cycle through {bone!r}", source=source)
            seen.add(node)
            node = parents[node]
    return parents


def parse_asf(
    raw: bytes | str, source: str = "<asf>", limits: BVHLimits = DEFAULT_LIMITS
) -> ASFSkeleton:
    """An ASF skeleton from its bytes or text (module doc)."""
    data = raw.encode("utf-8") if isinstance(raw, str) else raw
    sections = _sections(_lines(data, source, limits), source)
    for required in (":root", ":bonedata", ":hierarchy"):
        if required not in sections:
            raise ASFError(f"no {required} section", source=source)
    length, degrees = _units(sections.get(":units", []), source)
    # What a root section leaves out is the Acclaim default (no line to point at).
    root: dict[str, tuple[int | None, list[str]]] = {
        key: (None, text.split()) for key, text in _ROOT_DEFAULTS.items()
    }
    root |= {words[0].lower(): (number, words[1:]) for number, words in sections[":root"]}
    order_line, order_words = root["order"]
    order = tuple(w.upper() for w in order_words)
    if set(order) != _ROOT_FIELDS or len(order) != 6:
        raise ASFError(
            f"root order must hold TX TY TZ RX RY RZ once each, got {order}", order_line, source
        )
    axis_line, axis_words = root["axis"]
    root_axis = _axis_order(axis_words[0] if axis_words else "", axis_line, source)
    position = _numbers(root["position"][1], 3, "root position", root["position"][0], source)
    orientation = _numbers(
        root["orientation"][1], 3, "root orientation", root["orientation"][0], source
    )
    bones = _bones(sections[":bonedata"], degrees, source, limits)
    parents = _hierarchy(sections[":hierarchy"], bones, source)
    return ASFSkeleton(
        length=length,
        degrees=degrees,
        root_order=order,
        root_axis=root_axis,
        root_position=position,
        root_orientation=np.radians(orientation) if degrees else orientation,
        bones=bones,
        parents=parents,
    )


def parse_amc(
    raw: bytes | str,
    skeleton: ASFSkeleton,
    source: str = "<amc>",
    limits: BVHLimits = DEFAULT_LIMITS,
) -> dict[str, np.ndarray]:
    """Per bone (and ``"root"``), its values ``(T, dof)`` in file units (angles as the
    ASF declares them), checking consecutive frame numbers, every bone once per frame
    and each line's value count."""
    data = raw.encode("utf-8") if isinstance(raw, str) else raw
    counts = {name: len(bone.dof) for name, bone in skeleton.bones.items()}
    counts["root"] = 6
    frames: list[dict[str, np.ndarray]] = []
    current: dict[str, np.ndarray] | None = None
    first_index: int | None = None
    started_at = 0
    for number, text in enumerate(_lines(data, source, limits), start=1):
        words = text.split("#", 1)[0].split()
        if not words:
            continue
        if words[0].startswith(":"):
            if current is not None:
                raise ASFError(f"keyword {words[0]} after the first frame", number, source)
            continue
        if len(words) == 1 and words[0].isdigit():
            index = int(words[0])
            if current is not None:
                _check_frame(current, counts, started_at, source)
                frames.append(current)
            if first_index is None:
                first_index = index
            elif index != first_index + len(frames):
                raise ASFError(
                    f"frame {index} follows frame {first_index + len(frames) - 1}", number, source
                )
            if len(frames) >= limits.max_frames:
                raise ASFError(f"more than {limits.max_frames} frames", number, source)
            current, started_at = {}, number
            continue
        if current is None:
            raise ASFError(
                f"bone values before the first frame number: {words[0]!r}", number, source
            )
        name = words[0]
        if name not in counts:
            raise ASFError(f"unknown bone {name!r}", number, source)
        if name in current:
            raise ASFError(f"bone {name!r} twice in one frame", number, source)
        current[name] = _numbers(words[1:], counts[name], f"bone {name}", number, source)
    if current is not None:
        _check_frame(current, counts, started_at, source)
        frames.append(current)
    if not frames:
        raise ASFError("no frames", source=source)
    return {
        name: np.stack([f.get(name, np.zeros(counts[name])) for f in frames]) for name in counts
    }


def _check_frame(
    frame: dict[str, np.ndarray], counts: dict[str, int], line: int, source: str
) -> None:
    missing = [n for n, c in counts.items() if c > 0 and n not in frame]
    if missing:
        raise ASFError(f"frame lacks the bones {missing}", line, source)


def _rotation(angles: np.ndarray, axes: str) -> torch.Tensor:
    """``(..., 3, 3)``: rotations about ``axes`` applied in their listed order (the first
    first: ``R = R_last ... R_first``), ``angles (..., len(axes))`` radians."""
    t = torch.as_tensor(angles, dtype=torch.float64)
    if not axes:
        return torch.eye(3, dtype=torch.float64).expand(*t.shape[:-1], 3, 3)
    t = t.reshape(*t.shape[:-1], len(axes))
    return euler_to_matrix(t.flip(-1), axes[::-1])


def _end_site(bone: ASFBone, joint: int, unit: float) -> EndSite:
    """The tip of a bone without children, in its joint's frame (metres)."""
    x, y, z = (float(v) for v in bone.length * bone.direction * unit)
    return EndSite(joint, (x, y, z))


def asf_to_motion(skeleton: ASFSkeleton, values: dict[str, np.ndarray], fps: float) -> Motion:
    """The BVH-model :class:`Motion` of parsed ASF/AMC data at ``fps`` (module doc)."""
    if not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be positive, got {fps}")
    unit = skeleton.metres_per_unit
    names = skeleton.topological()
    index = {ROOT_NAME: 0, **{n: i + 1 for i, n in enumerate(names)}}
    parents = [-1] + [index[skeleton.parents[n]] for n in names]
    offsets = np.zeros((len(names) + 1, 3))
    for i, name in enumerate(names, start=1):
        parent = skeleton.parents[name]
        if parent != ROOT_NAME:
            bone = skeleton.bones[parent]
            offsets[i] = bone.length * bone.direction * unit
    has_child = {skeleton.parents[n] for n in names}
    end_sites = tuple(
        _end_site(skeleton.bones[n], index[n], unit) for n in names if n not in has_child
    )
    rotations = ("Zrotation", "Yrotation", "Xrotation")
    channels = [("Xposition", "Yposition", "Zposition", *rotations)] + [rotations] * len(names)
    frames = values["root"].shape[0]
    scale = math.pi / 180 if skeleton.degrees else 1.0
    root = values["root"]
    order = skeleton.root_order
    translation = np.stack([root[:, order.index(a)] for a in ("TX", "TY", "TZ")], axis=1)
    root_axes = "".join(a[1] for a in order if a.startswith("R"))
    root_angles = np.stack([root[:, order.index("R" + a)] for a in root_axes], axis=1) * scale
    O = _rotation(skeleton.root_orientation, skeleton.root_axis)
    local = [O @ _rotation(root_angles, root_axes)]
    for name in names:
        bone = skeleton.bones[name]
        C = _rotation(bone.axis, bone.axis_order)
        M = _rotation(values[name] * scale, "".join(bone.dof)).expand(frames, 3, 3)
        local.append(C @ M @ C.T)
    angles = continuous_euler(torch.stack(local, dim=1), CHANNEL_ORDER).numpy()  # (T, J, 3)
    columns = [(translation + skeleton.root_position) * unit, angles.reshape(frames, -1)]
    return Motion(
        skeleton=Skeleton(
            names=tuple([ROOT_NAME, *names]),
            parents=tuple(parents),
            offsets=offsets,
            channels=tuple(tuple(c) for c in channels),
            end_sites=end_sites,
            length_unit=unit,
        ),
        channels=np.concatenate(columns, axis=1),
        frame_time=1.0 / fps,
    )


def read_asf_amc(
    asf_path: str | os.PathLike[str],
    amc_path: str | os.PathLike[str],
    fps: float = 120.0,
    limits: BVHLimits = DEFAULT_LIMITS,
) -> Motion:
    """The motion of an AMC file on the skeleton of an ASF file, at ``fps`` frames per
    second (AMC files do not say; CMU's are 120 unless the database README says other)."""
    skeleton = parse_asf(read_limited(asf_path, limits, ASFError), os.fspath(asf_path), limits)
    values = parse_amc(
        read_limited(amc_path, limits, ASFError), skeleton, os.fspath(amc_path), limits
    )
    return asf_to_motion(skeleton, values, fps)
