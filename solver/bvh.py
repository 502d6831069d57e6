"""BVH in and out, faithful to the file.

``write_bvh(read_bvh(f))`` keeps the hierarchy, every channel order, every frame (a
reference T-pose frame too) and the frame time, changing nothing but number formatting.
Corrections of a particular database (dropping a T-pose, a wrong frame time, the length
scale) belong to :mod:`solver.database`, never here.

Units: the file's angles are degrees and are converted to radians here, the only place
lowdim sees degrees. Lengths are multiplied by ``length_unit`` (metres per file unit),
which the caller states: a BVH file does not say what its unit is.

Malformed or hostile input raises :class:`BVHError` with the line number and what was
expected; sizes are bounded by :class:`BVHLimits` so memory stays bounded.
"""

from __future__ import annotations

import math
import os
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from solver.motion import Motion
from solver.skeleton import CHANNEL_NAMES, EndSite, Skeleton


class BVHError(ValueError):
    """A BVH file that cannot be read, with where and why."""

    def __init__(self, message: str, line: int | None = None, source: str | None = None) -> None:
        self.message = message
        self.line = line
        self.source = source
        where = source or "<bvh>"
        if line is not None:
            where = f"{where}:{line}"
        super().__init__(f"{where}: {message}")


@dataclass(frozen=True)
class BVHLimits:
    """Upper bounds that keep a hostile file from exhausting memory or time."""

    # Parsing holds the text and its lines: worst case about 25 bytes of memory per byte
    # of input (a file of short lines), so the cap bounds memory near 3 GiB.
    max_bytes: int = 128 * 1024 * 1024
    max_joints: int = 1024
    max_depth: int = 256
    max_frames: int = 2_000_000
    max_channels_per_joint: int = 6


DEFAULT_LIMITS = BVHLimits()


@dataclass
class _Token:
    text: str
    line: int


class _Tokens:
    """Whitespace tokens of the hierarchy with their 1-based line numbers."""

    def __init__(self, lines: list[str], source: str) -> None:
        self._iter = self._generate(lines)
        self.source = source
        self.last_line = 0
        self.lines = lines

    @staticmethod
    def _generate(lines: list[str]) -> Iterator[_Token]:
        for number, line in enumerate(lines, start=1):
            for text in line.split():
                yield _Token(text, number)

    def next(self, expected: str) -> _Token:
        try:
            token = next(self._iter)
        except StopIteration:
            # last_line is 0 when the file holds no token at all: no line to point at.
            line = self.last_line or None
            raise BVHError(f"file ends early; expected {expected}", line, self.source) from None
        self.last_line = token.line
        return token

    def expect(self, word: str) -> _Token:
        token = self.next(repr(word))
        if token.text != word:
            raise BVHError(f"expected {word!r}, found {token.text!r}", token.line, self.source)
        return token

    def rest_of_line(self, line: int, after: int) -> str:
        """The text on ``line`` after its first ``after`` tokens and before any ``{``,
        consuming those tokens (``JOINT name {`` on one line is valid BVH)."""
        words = self.lines[line - 1].split()[after:]
        if "{" in words:
            words = words[: words.index("{")]
        for _ in words:
            self.next("a name")
        return " ".join(words)

    def number(self, what: str) -> float:
        token = self.next(what)
        try:
            value = float(token.text)
        except ValueError:
            raise BVHError(
                f"expected {what}, found {token.text!r}", token.line, self.source
            ) from None
        if not math.isfinite(value):
            raise BVHError(f"{what} is not finite ({token.text})", token.line, self.source)
        return value


@dataclass
class _Hierarchy:
    names: list[str]
    parents: list[int]
    offsets: list[tuple[float, float, float]]
    channels: list[tuple[str, ...]]
    end_sites: list[EndSite]
    motion_line: int


def _parse_offset(tokens: _Tokens) -> tuple[float, float, float]:
    tokens.expect("OFFSET")
    return (tokens.number("OFFSET x"), tokens.number("OFFSET y"), tokens.number("OFFSET z"))


def _parse_channels(tokens: _Tokens, head: _Token, limits: BVHLimits) -> tuple[str, ...]:
    """Parse ``n name_1 .. name_n`` after a consumed ``CHANNELS`` keyword ``head``."""
    count_token = tokens.next("a channel count")
    try:
        count = int(count_token.text)
    except ValueError:
        raise BVHError(
            f"expected a channel count, found {count_token.text!r}", count_token.line, tokens.source
        ) from None
    if not 0 <= count <= limits.max_channels_per_joint:
        raise BVHError(
            f"channel count {count} outside 0..{limits.max_channels_per_joint}",
            head.line,
            tokens.source,
        )
    names = []
    for _ in range(count):
        token = tokens.next("a channel name")
        if token.text not in CHANNEL_NAMES:
            raise BVHError(
                f"expected one of {', '.join(CHANNEL_NAMES)}, found {token.text!r}",
                token.line,
                tokens.source,
            )
        names.append(token.text)
    if len(set(names)) != len(names):
        raise BVHError(f"repeated channel in {' '.join(names)}", head.line, tokens.source)
    return tuple(names)


def _parse_joint(
    tokens: _Tokens, h: _Hierarchy, keyword: _Token, parent: int, limits: BVHLimits
) -> int:
    """Parse ``NAME { OFFSET .. [CHANNELS ..]`` after ROOT/JOINT; return the new index."""
    name = tokens.rest_of_line(keyword.line, 1)
    if not name:
        raise BVHError(f"{keyword.text} needs a name", keyword.line, tokens.source)
    if name in h.names:
        raise BVHError(f"joint name {name!r} is used twice", keyword.line, tokens.source)
    if len(h.names) >= limits.max_joints:
        raise BVHError(f"more than {limits.max_joints} joints", keyword.line, tokens.source)
    tokens.expect("{")
    offset = _parse_offset(tokens)
    h.names.append(name)
    h.parents.append(parent)
    h.offsets.append(offset)
    h.channels.append(())
    return len(h.names) - 1


def _parse_hierarchy(tokens: _Tokens, limits: BVHLimits) -> _Hierarchy:
    tokens.expect("HIERARCHY")
    h = _Hierarchy([], [], [], [], [], 0)
    root = tokens.expect("ROOT")
    stack = [_parse_joint(tokens, h, root, -1, limits)]
    pending_channels = True  # CHANNELS may follow OFFSET of the joint just opened
    while stack:
        token = tokens.next("JOINT, End Site, CHANNELS or '}'")
        if token.text == "CHANNELS" and pending_channels:
            h.channels[stack[-1]] = _parse_channels(tokens, token, limits)
            pending_channels = False
        elif token.text == "JOINT":
            if len(stack) >= limits.max_depth:
                raise BVHError(
                    f"hierarchy deeper than {limits.max_depth}", token.line, tokens.source
                )
            stack.append(_parse_joint(tokens, h, token, stack[-1], limits))
            pending_channels = True
        elif token.text == "End":
            site = tokens.next("'Site'")
            if site.text != "Site":
                raise BVHError(
                    f"expected 'End Site', found 'End {site.text}'", site.line, tokens.source
                )
            tokens.expect("{")
            x, y, z = _parse_offset(tokens)
            tokens.expect("}")
            h.end_sites.append(EndSite(stack[-1], (x, y, z)))
            pending_channels = False
        elif token.text == "}":
            stack.pop()
            pending_channels = False
        else:
            raise BVHError(
                f"expected JOINT, End Site or '}}', found {token.text!r}", token.line, tokens.source
            )
    motion = tokens.next("MOTION")
    if motion.text == "ROOT":
        raise BVHError("only one ROOT is supported", motion.line, tokens.source)
    if motion.text != "MOTION":
        raise BVHError(f"expected 'MOTION', found {motion.text!r}", motion.line, tokens.source)
    h.motion_line = motion.line
    return h


def _header_value(lines: list[str], number: int, label: str, source: str) -> tuple[str, int]:
    """The value after ``label`` on the next non-blank line from ``number`` (0-based)."""
    while number < len(lines) and not lines[number].strip():
        number += 1
    if number >= len(lines):
        raise BVHError(f"file ends early; expected {label!r}", len(lines), source)
    # Collapse whitespace: other readers take "Frame\tTime:" or "Frame  Time:" as tokens.
    line = " ".join(lines[number].split())
    if not line.startswith(label):
        raise BVHError(f"expected {label!r}, found {line[:40]!r}", number + 1, source)
    value = line[len(label) :].strip()
    if not value or len(value.split()) != 1:
        raise BVHError(f"expected one number after {label!r}, found {value!r}", number + 1, source)
    return value, number + 1


def _parse_frame_header(
    lines: list[str], start: int, source: str, limits: BVHLimits
) -> tuple[int, float, int]:
    """Parse ``Frames: N`` and ``Frame Time: t``; return (N, t, index of the first frame line)."""
    text, after = _header_value(lines, start, "Frames:", source)
    try:
        frames = int(text)
    except ValueError:
        raise BVHError(f"frame count must be an integer, found {text!r}", after, source) from None
    if not 0 <= frames <= limits.max_frames:
        raise BVHError(f"frame count {frames} outside 0..{limits.max_frames}", after, source)
    text, first = _header_value(lines, after, "Frame Time:", source)
    try:
        frame_time = float(text)
    except ValueError:
        raise BVHError(f"frame time must be a number, found {text!r}", first, source) from None
    if not (math.isfinite(frame_time) and frame_time > 0):
        raise BVHError(f"frame time must be positive and finite, found {text}", first, source)
    return frames, frame_time, first


def _parse_frames(
    lines: list[str], first: int, frames: int, channels: int, source: str
) -> np.ndarray:
    """``(frames, channels)`` float64 from the frame lines, checked line by line."""
    values: list[str] = []
    count = 0
    for number in range(first, len(lines)):
        words = lines[number].split()
        if not words:
            continue
        count += 1
        if count > frames:
            raise BVHError(f"more frame lines than the {frames} declared", number + 1, source)
        if len(words) != channels:
            raise BVHError(f"expected {channels} values, found {len(words)}", number + 1, source)
        values.extend(words)
    if count != frames:
        raise BVHError(f"expected {frames} frames, found {count}", len(lines), source)
    try:
        data = np.array(values, dtype=np.float64).reshape(frames, channels)
    except ValueError:
        data = _locate_bad_number(lines, first, channels, source)
    if not np.isfinite(data).all():
        row = int(np.argwhere(~np.isfinite(data))[0][0])
        raise BVHError("frame holds NaN or infinite values", _frame_line(lines, first, row), source)
    return data


def _frame_line(lines: list[str], first: int, row: int) -> int:
    """1-based line number of frame ``row`` (0-based), skipping blank lines."""
    seen = -1
    for number in range(first, len(lines)):
        if lines[number].strip():
            seen += 1
            if seen == row:
                return number + 1
    return len(lines)


def _locate_bad_number(lines: list[str], first: int, channels: int, source: str) -> np.ndarray:
    """Find the first word that is not a number and report it (always raises)."""
    for number in range(first, len(lines)):
        for word in lines[number].split():
            try:
                float(word)
            except ValueError:
                raise BVHError(
                    f"expected a number, found {word[:40]!r}", number + 1, source
                ) from None
    raise BVHError("unreadable frame data", first + 1, source)  # pragma: no cover


def _decode(raw: bytes, source: str) -> list[str]:
    """Text lines of the file; binary junk is an error, not a guess."""
    nul = raw.find(b"\x00")
    if nul >= 0:
        raise BVHError(
            "binary data (NUL byte) in a text format", raw.count(b"\n", 0, nul) + 1, source
        )
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw.count(b"\n", 0, exc.start) + 1
        raise BVHError(f"not UTF-8 text (byte 0x{raw[exc.start]:02x})", line, source) from None
    # splitlines() also splits at a lone carriage return, which some converters leave.
    return text.splitlines()


def parse_bvh(
    raw: bytes | str,
    *,
    length_unit: float = 1.0,
    source: str = "<bvh>",
    limits: BVHLimits = DEFAULT_LIMITS,
) -> Motion:
    """Parse BVH text.

    raw: the file's bytes or text; length_unit: metres per file unit (lengths are
    multiplied by it); source: a name for error messages.
    Returns a :class:`Motion` with channels ``(T, C)`` in metres and radians.
    """
    if not (math.isfinite(length_unit) and length_unit > 0):
        raise ValueError(f"length_unit must be positive, got {length_unit}")
    try:
        data = raw.encode("utf-8") if isinstance(raw, str) else raw
    except UnicodeEncodeError as exc:  # lone surrogates, e.g. from surrogateescape decoding
        raise BVHError(f"text is not encodable as UTF-8 ({exc.reason})", None, source) from None
    if len(data) > limits.max_bytes:
        raise BVHError(f"file larger than {limits.max_bytes} bytes", None, source)
    # Splitting into lines is where memory goes; refuse files with more lines than any
    # hierarchy and frame block within the limits could need, before splitting.
    max_lines = limits.max_frames + 16 * limits.max_joints + 1024
    if data.count(b"\n") + data.count(b"\r") > 2 * max_lines:
        raise BVHError(f"more than {max_lines} lines", None, source)
    lines = _decode(data, source)
    h = _parse_hierarchy(_Tokens(lines, source), limits)
    num_channels = sum(len(c) for c in h.channels)
    frames, frame_time, first = _parse_frame_header(lines, h.motion_line, source, limits)
    values = _parse_frames(lines, first, frames, num_channels, source)
    skeleton = Skeleton(
        names=tuple(h.names),
        parents=tuple(h.parents),
        offsets=np.array(h.offsets, dtype=np.float64).reshape(-1, 3) * length_unit,
        channels=tuple(h.channels),
        end_sites=tuple(
            EndSite(
                s.parent,
                (s.offset[0] * length_unit, s.offset[1] * length_unit, s.offset[2] * length_unit),
            )
            for s in h.end_sites
        ),
        length_unit=length_unit,
    )
    rotation = skeleton.is_rotation_channel
    values[:, rotation] = np.deg2rad(values[:, rotation])
    values[:, ~rotation] *= length_unit
    return Motion(skeleton=skeleton, channels=values, frame_time=frame_time)


def read_bvh(
    path: str | os.PathLike[str],
    *,
    length_unit: float = 1.0,
    limits: BVHLimits = DEFAULT_LIMITS,
) -> Motion:
    """Read a BVH file; see :func:`parse_bvh`. Errors are :class:`BVHError`."""
    raw = read_limited(path, limits)
    return parse_bvh(raw, length_unit=length_unit, source=os.fspath(path), limits=limits)


def read_limited(
    path: str | os.PathLike[str],
    limits: BVHLimits = DEFAULT_LIMITS,
    error: type[BVHError] = BVHError,
) -> bytes:
    """A motion file's bytes, at most one past ``limits.max_bytes`` (so that the parser
    can refuse it as too large); a file that cannot be opened raises ``error``."""
    try:
        with open(path, "rb") as handle:
            return handle.read(limits.max_bytes + 1)
    except OSError as exc:
        raise error(f"cannot read file: {exc.strerror or exc}", None, os.fspath(path)) from None


def _fmt(value: float, digits: int) -> str:
    text = f"{value:.{digits}g}"
    return "0" if text == "-0" else text


def _format_joint(skeleton: Skeleton, joint: int, depth: int, digits: int, out: list[str]) -> None:
    pad = "\t" * depth
    unit = skeleton.length_unit
    keyword = "ROOT" if joint == 0 else "JOINT"
    out.append(f"{pad}{keyword} {skeleton.names[joint]}")
    out.append(f"{pad}{{")
    offset = " ".join(_fmt(v / unit, digits) for v in skeleton.offsets[joint])
    out.append(f"{pad}\tOFFSET {offset}")
    chans = skeleton.channels[joint]
    out.append(f"{pad}\tCHANNELS {len(chans)}{''.join(' ' + c for c in chans)}")
    for site in skeleton.end_sites_of(joint):
        out.append(f"{pad}\tEnd Site")
        out.append(f"{pad}\t{{")
        site_offset = " ".join(_fmt(v / unit, digits) for v in site.offset)
        out.append(f"{pad}\t\tOFFSET {site_offset}")
        out.append(f"{pad}\t}}")
    for child in skeleton.children(joint):
        _format_joint(skeleton, child, depth + 1, digits, out)
    out.append(f"{pad}}}")


def format_bvh(motion: Motion, *, digits: int = 10) -> str:
    """BVH text for ``motion``, back in the skeleton's file units and degrees.

    digits: significant digits per number; 10 keeps every value of a 6-digit source
    file exact after the unit round trip.
    """
    skeleton = motion.skeleton
    out = ["HIERARCHY"]
    _format_joint(skeleton, 0, 0, digits, out)
    out.append("MOTION")
    out.append(f"Frames: {motion.num_frames}")
    out.append(f"Frame Time: {_fmt(motion.frame_time, digits)}")
    rotation = skeleton.is_rotation_channel
    values = np.where(rotation, np.rad2deg(motion.channels), motion.channels / skeleton.length_unit)
    out.extend(" ".join(_fmt(v, digits) for v in row) for row in values.tolist())
    return "\n".join(out) + "\n"


def write_bvh(motion: Motion, path: str | os.PathLike[str], *, digits: int = 10) -> None:
    """Write ``motion`` as BVH, atomically: a reader never sees a half-written file.

    The layout (one keyword per line, tab indents, ``End Site`` blocks) is the one
    Blender's importer and three.js's BVHLoader parse.
    """
    path = Path(path)
    text = format_bvh(motion, digits=digits)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent or Path("."))
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="\n") as handle:
            handle.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
