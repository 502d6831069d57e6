"""Broken and hostile BVH input: always a :class:`BVHError` that says where and what was
expected, never another exception, a hang, or unbounded memory."""

from __future__ import annotations

import os
import random
import re
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import hypothesis.strategies as st
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings

from solver.bvh import BVHError, BVHLimits, format_bvh, parse_bvh, read_bvh
from solver.motion import Motion

REPO = Path(__file__).resolve().parents[1]

SMALL = """HIERARCHY
ROOT hip
{
\tOFFSET 0 0 0
\tCHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation
\tJOINT thigh
\t{
\t\tOFFSET 1 -2 0
\t\tCHANNELS 3 Zrotation Xrotation Yrotation
\t\tEnd Site
\t\t{
\t\t\tOFFSET 0 -4 0
\t\t}
\t}
}
MOTION
Frames: 3
Frame Time: 0.01
0 90 0 10 20 30 1 2 3
1 91 0 11 21 31 4 5 6
2 92 0 12 22 32 7 8 9
"""
SMALL_LINES = SMALL.splitlines()
FRAMES_LINE = SMALL_LINES.index("Frames: 3") + 1  # 1-based, as BVHError.line


def line_of(text: str, needle: str) -> int:
    """1-based number of the first line of ``text`` holding ``needle``."""
    for number, line in enumerate(text.splitlines(), start=1):
        if needle in line:
            return number
    raise AssertionError(f"{needle!r} not in the text")


def parse_or_error(raw: bytes | str) -> Motion | BVHError:
    """Parse; a BVHError is an acceptable answer, any other exception fails the test."""
    try:
        return parse_bvh(raw)
    except BVHError as exc:
        error = exc
    assert isinstance(error, ValueError)
    assert error.message and str(error).endswith(error.message)
    assert error.line is None or 1 <= error.line <= len(raw) + 1
    return error


def test_small_fixture_is_valid() -> None:
    motion = parse_bvh(SMALL)
    assert motion.num_frames == 3 and motion.skeleton.num_channels == 9


# -------------------------------------------------------------------- targeted defects


def edit(old: str, new: str, text: str = SMALL) -> str:
    assert old in text, old
    return text.replace(old, new, 1)


SMALL_HEAD = SMALL.split("Frames:")[0]

CASES = [
    # (id, text, message pattern, 1-based line or None)
    ("empty", "", r"file ends early; expected 'HIERARCHY'", None),
    ("whitespace-only", " \n\t\r\n  \n", r"file ends early; expected 'HIERARCHY'", None),
    ("no-hierarchy", SMALL.replace("HIERARCHY\n", ""), r"expected 'HIERARCHY', found 'ROOT'", 1),
    ("no-root", edit("ROOT hip", "JOINT hip"), r"expected 'ROOT', found 'JOINT'", 2),
    ("root-without-name", edit("ROOT hip", "ROOT"), r"ROOT needs a name", 2),
    ("joint-without-name", edit("JOINT thigh", "JOINT"), r"JOINT needs a name", 6),
    ("missing-open-brace", edit("ROOT hip\n{", "ROOT hip"), r"expected '\{', found 'OFFSET'", 3),
    (
        "missing-joint-brace",
        edit("\tJOINT thigh\n\t{", "\tJOINT thigh"),
        r"expected '\{', found 'OFFSET'",
        7,
    ),
    (
        "missing-close-brace",
        edit("\t}\n}\nMOTION", "\t}\nMOTION"),
        r"expected JOINT, End Site or '\}', found 'MOTION'",
        15,
    ),
    ("extra-close-brace", edit("}\nMOTION", "}\n}\nMOTION"), r"expected 'MOTION', found '\}'", 16),
    ("missing-motion", edit("MOTION\n", ""), r"expected 'MOTION', found 'Frames:'", 16),
    ("hierarchy-only", SMALL.split("MOTION")[0], r"file ends early; expected MOTION", 15),
    ("second-root", edit("}\nMOTION", "}\nROOT again\n{\n}\nMOTION"), r"only one ROOT", 16),
    ("missing-offset", edit("\tOFFSET 0 0 0\n", ""), r"expected 'OFFSET', found 'CHANNELS'", 4),
    (
        "short-offset",
        edit("OFFSET 1 -2 0", "OFFSET 1 -2"),
        r"expected OFFSET z, found 'CHANNELS'",
        9,
    ),
    ("offset-word", edit("OFFSET 1 -2 0", "OFFSET 1 two 0"), r"expected OFFSET y, found 'two'", 8),
    ("offset-nan", edit("OFFSET 1 -2 0", "OFFSET 1 nan 0"), r"OFFSET y is not finite \(nan\)", 8),
    ("offset-inf", edit("OFFSET 0 -4 0", "OFFSET 0 -inf 0"), r"OFFSET y is not finite", 12),
    ("offset-overflow", edit("OFFSET 0 0 0", "OFFSET 1e999 0 0"), r"OFFSET x is not finite", 4),
    ("end-sight", edit("End Site", "End Sight"), r"expected 'End Site', found 'End Sight'", 10),
    (
        "end-site-channels",
        edit("OFFSET 0 -4 0", "OFFSET 0 -4 0 CHANNELS 1 Xrotation"),
        r"expected '\}', found 'CHANNELS'",
        12,
    ),
    (
        "channels-twice",
        edit("\t\tEnd Site", "\t\tCHANNELS 1 Xrotation\n\t\tEnd Site"),
        r"expected JOINT, End Site or '\}', found 'CHANNELS'",
        10,
    ),
    (
        "bad-channel-name",
        edit("Zrotation Xrotation", "Zrot Xrotation"),
        r"expected one of Xposition, .*Zrotation, found 'Zrot'",
        9,
    ),
    (
        "lowercase-channel",
        edit("Zrotation Xrotation", "zrotation Xrotation"),
        r"found 'zrotation'",
        9,
    ),
    (
        "channel-count-word",
        edit("CHANNELS 3", "CHANNELS three"),
        r"expected a channel count, found 'three'",
        9,
    ),
    (
        "channel-count-negative",
        edit("CHANNELS 3", "CHANNELS -1"),
        r"channel count -1 outside 0..6",
        9,
    ),
    ("channel-count-seven", edit("CHANNELS 3", "CHANNELS 7"), r"channel count 7 outside 0..6", 9),
    (
        "channel-count-too-big",
        edit(
            "CHANNELS 3 Zrotation Xrotation Yrotation", "CHANNELS 4 Zrotation Xrotation Yrotation"
        ),
        r"expected one of .*, found 'End'",
        10,
    ),
    (
        "repeated-channel",
        edit("Zrotation Xrotation Yrotation", "Zrotation Xrotation Zrotation"),
        r"repeated channel in Zrotation Xrotation Zrotation",
        9,
    ),
    ("duplicate-name", edit("JOINT thigh", "JOINT hip"), r"joint name 'hip' is used twice", 6),
    (
        "no-frames-line",
        edit("Frames: 3\n", ""),
        r"expected 'Frames:', found 'Frame Time: 0.01'",
        17,
    ),
    (
        "frames-word",
        edit("Frames: 3", "Frames: three"),
        r"frame count must be an integer, found 'three'",
        17,
    ),
    (
        "frames-float",
        edit("Frames: 3", "Frames: 2.5"),
        r"frame count must be an integer, found '2.5'",
        17,
    ),
    ("frames-negative", edit("Frames: 3", "Frames: -3"), r"frame count -3 outside 0..2000000", 17),
    (
        "frames-absurd",
        edit("Frames: 3", "Frames: 99999999999"),
        r"frame count 99999999999 outside 0..2000000",
        17,
    ),
    (
        "frames-5000-digits",
        edit("Frames: 3", "Frames: " + "9" * 5000),
        r"frame count must be an integer",
        17,
    ),
    (
        "frames-two-values",
        edit("Frames: 3", "Frames: 3 4"),
        r"expected one number after 'Frames:', found '3 4'",
        17,
    ),
    (
        "frames-empty",
        edit("Frames: 3", "Frames:"),
        r"expected one number after 'Frames:', found ''",
        17,
    ),
    (
        "frames-in-range-tiny-body",
        edit("Frames: 3", "Frames: 1999999"),
        r"expected 1999999 frames, found 3",
        21,
    ),
    ("no-frame-time", edit("Frame Time: 0.01\n", ""), r"expected 'Frame Time:', found '0 90 0", 18),
    (
        "frame-time-zero",
        edit("Frame Time: 0.01", "Frame Time: 0"),
        r"frame time must be positive",
        18,
    ),
    (
        "frame-time-negative",
        edit("Frame Time: 0.01", "Frame Time: -0.01"),
        r"frame time must be positive and finite, found -0.01",
        18,
    ),
    (
        "frame-time-nan",
        edit("Frame Time: 0.01", "Frame Time: nan"),
        r"frame time must be positive",
        18,
    ),
    (
        "frame-time-inf",
        edit("Frame Time: 0.01", "Frame Time: inf"),
        r"frame time must be positive",
        18,
    ),
    (
        "frame-time-word",
        edit("Frame Time: 0.01", "Frame Time: fast"),
        r"frame time must be a number, found 'fast'",
        18,
    ),
    ("header-ends", SMALL.split("Frame Time")[0], r"file ends early; expected 'Frame Time:'", 17),
    (
        "too-few-values",
        edit("1 91 0 11 21 31 4 5 6", "1 91 0 11 21 31 4 5"),
        r"expected 9 values, found 8",
        20,
    ),
    (
        "too-many-values",
        edit("1 91 0 11 21 31 4 5 6", "1 91 0 11 21 31 4 5 6 7"),
        r"expected 9 values, found 10",
        20,
    ),
    ("too-few-frames", SMALL.rsplit("2 92", 1)[0], r"expected 3 frames, found 2", 20),
    (
        "too-many-frames",
        SMALL + "3 93 0 13 23 33 1 1 1\n",
        r"more frame lines than the 3 declared",
        22,
    ),
    ("frame-nan", edit("1 91 0 11", "1 nan 0 11"), r"frame holds NaN or infinite values", 20),
    ("frame-inf", edit("2 92 0 12", "2 92 -inf 12"), r"frame holds NaN or infinite values", 21),
    (
        "frame-overflow",
        edit("0 90 0 10", "0 90 0 1e400"),
        r"frame holds NaN or infinite values",
        19,
    ),
    ("frame-word", edit("1 91 0 11", "1 91 zero 11"), r"expected a number, found 'zero'", 20),
    ("frame-comma", edit("1 91 0 11", "1 91 0,5 11"), r"expected a number, found '0,5'", 20),
    ("frame-hex", edit("2 92 0 12", "2 92 0x1f 12"), r"expected a number, found '0x1f'", 21),
    (
        "frames-zero-with-data",
        edit("Frames: 3", "Frames: 0"),
        r"more frame lines than the 0 declared",
        19,
    ),
]


@pytest.mark.parametrize(
    ("text", "pattern", "line"), [c[1:] for c in CASES], ids=[c[0] for c in CASES]
)
def test_defect_raises_bvh_error(text: str, pattern: str, line: int | None) -> None:
    start = time.perf_counter()
    with pytest.raises(BVHError, match=pattern) as info:
        parse_bvh(text, source="broken.bvh")
    assert time.perf_counter() - start < 1.0
    assert info.value.line == line
    assert info.value.source == "broken.bvh"
    where = "broken.bvh" if line is None else f"broken.bvh:{line}"
    assert str(info.value).startswith(f"{where}: ")


def test_truncated_every_few_bytes() -> None:
    """Every prefix of a valid file either fails with a located BVHError or (inside the
    last frame line, where cutting a number leaves a number) parses."""
    raw = SMALL.encode()
    last_line_start = raw.rstrip(b"\n").rfind(b"\n") + 1
    for cut in range(0, len(raw), 3):
        result = parse_or_error(raw[:cut])
        if cut <= last_line_start:
            assert isinstance(result, BVHError), f"prefix of {cut} bytes parsed"
        if isinstance(result, BVHError) and cut > 0:
            assert result.line is not None and 1 <= result.line <= raw[:cut].count(b"\n") + 1


# ---------------------------------------------------------------------- binary junk


def test_nul_byte_is_rejected_with_its_line() -> None:
    raw = SMALL.encode().replace(b"Frame Time", b"Frame\x00Time")
    with pytest.raises(BVHError, match=r"binary data \(NUL byte\)") as info:
        parse_bvh(raw)
    assert info.value.line == line_of(SMALL, "Frame Time")


def test_invalid_utf8_is_rejected_with_its_line() -> None:
    raw = SMALL.encode().replace(b"thigh", b"th\xffgh")
    with pytest.raises(BVHError, match=r"not UTF-8 text \(byte 0xff\)") as info:
        parse_bvh(raw)
    assert info.value.line == line_of(SMALL, "thigh")


def test_utf16_file_is_rejected() -> None:
    with pytest.raises(BVHError, match="NUL byte"):
        parse_bvh(SMALL.encode("utf-16"))


def test_lone_surrogate_in_text_is_a_bvh_error() -> None:
    # A str decoded with errors="surrogateescape" from a binary file carries lone surrogates.
    text = (b"HIERARCHY\n\xff\xfe").decode("utf-8", errors="surrogateescape")
    with pytest.raises(BVHError, match="not encodable as UTF-8"):
        parse_bvh(text)


def test_utf8_names_are_fine() -> None:
    motion = parse_bvh(SMALL.replace("thigh", "Oberschenkel_ü_大腿"))
    assert motion.skeleton.names[1] == "Oberschenkel_ü_大腿"


@pytest.mark.parametrize("seed", range(20))
def test_random_bytes_raise_bvh_error(seed: int) -> None:
    rng = random.Random(seed)
    size = rng.choice([1, 10, 100, 1000, 10_000])
    raw = rng.randbytes(size)
    assert isinstance(parse_or_error(raw), BVHError)
    # The same bytes as valid UTF-8 text after a valid file reach the frame parser instead.
    junk = raw.decode("latin-1").replace("\x00", "")
    assert isinstance(parse_or_error(SMALL + junk), BVHError)


# ------------------------------------------------------------------------- size limits


def test_file_larger_than_max_bytes() -> None:
    with pytest.raises(BVHError, match=r"file larger than 100 bytes"):
        parse_bvh(SMALL, limits=BVHLimits(max_bytes=100))


@pytest.mark.parametrize(
    ("limits", "pattern"),
    [
        (BVHLimits(max_joints=1), r"more than 1 joints"),
        (BVHLimits(max_depth=1), r"hierarchy deeper than 1"),
        (BVHLimits(max_frames=2), r"frame count 3 outside 0..2"),
        (BVHLimits(max_channels_per_joint=3), r"channel count 6 outside 0..3"),
    ],
)
def test_limits_are_enforced(limits: BVHLimits, pattern: str) -> None:
    with pytest.raises(BVHError, match=pattern) as info:
        parse_bvh(SMALL, limits=limits)
    assert info.value.line is not None


def test_read_bvh_stops_reading_past_max_bytes(tmp_path: Path) -> None:
    path = tmp_path / "big.bvh"
    path.write_text(SMALL + "0 0 0 0 0 0 0 0 0\n" * 1000)
    with pytest.raises(BVHError, match=r"file larger than 1000 bytes") as info:
        read_bvh(path, limits=BVHLimits(max_bytes=1000))
    assert info.value.source == str(path)


def nested_joints(n: int) -> Iterator[str]:
    """A root with a chain of ``n`` joints below it (two lines per joint, the least the
    reader allows: a name ends at the end of its line)."""
    yield "HIERARCHY\nROOT r\n{ OFFSET 0 0 0 CHANNELS 0\n"
    for i in range(n):
        yield f"JOINT j{i}\n{{ OFFSET 0 1 0 CHANNELS 1 Zrotation\n"
    yield "} " * (n + 1) + "\nMOTION\nFrames: 0\nFrame Time: 0.01\n"


def sibling_joints(n: int) -> Iterator[str]:
    """A root with ``n`` children."""
    yield "HIERARCHY\nROOT r\n{ OFFSET 0 0 0 CHANNELS 0\n"
    for i in range(n):
        yield f"JOINT j{i}\n{{ OFFSET 0 1 0 CHANNELS 0 }}\n"
    yield "}\nMOTION\nFrames: 0\nFrame Time: 0.01\n"


_CHILD = """
import resource, sys, time
from solver.bvh import BVHError, read_bvh
path = sys.argv[1]
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
reader, reference = [], []
for _ in range(3):
    start = time.perf_counter()
    try:
        read_bvh(path)
        print("PARSED")
    except BVHError as exc:
        error = f"BVHError {exc.line} {exc.message}"
    reader.append(time.perf_counter() - start)
    if not reference:
        grown = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before
    start = time.perf_counter()
    with open(path, "rb") as handle:
        handle.read().decode("utf-8").splitlines()
    reference.append(time.perf_counter() - start)
print(error)
print(f"reader {min(reader):.3f} reference {min(reference):.3f} grown_kib {grown}")
"""


@pytest.mark.parametrize(
    ("layout", "pattern"),
    [(nested_joints, r"hierarchy deeper than 256"), (sibling_joints, r"more than 1024 joints")],
    ids=["nested", "siblings"],
)
def test_a_million_joints_is_stopped_fast(
    layout: Callable[[int], Iterator[str]], pattern: str, tmp_path: Path
) -> None:
    """10^6 declared joints (40-50 MB): BVHLimits stops the parse at joint 1024 or depth
    256. Run in a fresh interpreter so that its peak RSS measures this parse alone."""
    path = tmp_path / "huge.bvh"
    with path.open("w") as handle:
        handle.writelines(layout(10**6))
    size = path.stat().st_size
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    done = subprocess.run(
        [sys.executable, "-c", _CHILD, str(path)],
        capture_output=True,
        text=True,
        env=env,
        cwd=REPO,
        timeout=60,
        check=False,
    )
    out = done.stdout
    assert done.returncode == 0 and out.startswith("BVHError"), out + done.stderr
    assert re.search(pattern, out), out
    # The error is raised at the joint past the limit, not after the whole file.
    line = int(re.search(r"BVHError (\d+)", out).group(1))  # type: ignore[union-attr]
    assert line < 3 * 1024, out
    times = re.search(r"reader (\S+) reference (\S+)", out)
    assert times is not None, out
    reader, reference = float(times.group(1)), float(times.group(2))
    grown = int(re.search(r"grown_kib (\d+)", out).group(1)) * 1024  # type: ignore[union-attr]
    # Measured: the reader takes 1-2x the time of reading, decoding and splitting the file
    # into lines (the reference, timed in the same process, best of three each), and its
    # memory is 5-6x the file size, all of it that text and its list of lines: the reader
    # splits the whole file before the limits can stop it. Without the limits the joint
    # name check alone is quadratic, minutes for 10^6 joints.
    assert reader < 10 * reference, out
    assert grown < 10 * size, f"RSS grew {grown / 2**20:.0f} MiB for a {size / 2**20:.0f} MiB file"


def test_limits_allow_exactly_the_maximum_depth(tmp_path: Path) -> None:
    motion = parse_bvh("".join(nested_joints(255)))
    assert motion.skeleton.num_joints == 256
    assert max(motion.skeleton.depth) == 255
    assert parse_bvh(format_bvh(motion)).skeleton.names == motion.skeleton.names


# ------------------------------------------------------------------------ files on disk


def test_read_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "missing.bvh"
    with pytest.raises(BVHError, match=r"cannot read file: No such file or directory") as info:
        read_bvh(path)
    assert info.value.source == str(path)
    assert info.value.line is None


def test_read_directory(tmp_path: Path) -> None:
    with pytest.raises(BVHError, match=r"cannot read file: Is a directory") as info:
        read_bvh(tmp_path)
    assert info.value.source == str(tmp_path)


def test_error_names_the_file(tmp_path: Path) -> None:
    path = tmp_path / "bad.bvh"
    path.write_text(edit("Frames: 3", "Frames: x"))
    with pytest.raises(BVHError) as info:
        read_bvh(path)
    assert str(info.value).startswith(f"{path}:{FRAMES_LINE}: frame count must be an integer")


# -------------------------------------------------------------------- property tests

VOCABULARY = [
    "HIERARCHY", "ROOT", "JOINT", "End", "Site", "{", "}", "OFFSET", "CHANNELS", "MOTION",
    "Frames:", "Frame", "Time:", "0", "1", "-1", "3", "6", "7", "1e400", "nan", "0.01",
    "Xposition", "Zrotation", "Yrotation", "hip", "\n", "\r", "\t", "",
]  # fmt: skip


@st.composite
def mutated_bvh(draw: st.DrawFn) -> bytes:
    """SMALL after a few random edits: byte deletions, insertions, replacements,
    truncation, token swaps, token replacements from the BVH vocabulary, line
    duplication or deletion."""
    data = bytearray(SMALL.encode())
    for _ in range(draw(st.integers(1, 4))):
        kind = draw(
            st.sampled_from(
                ["delete", "insert", "replace", "truncate", "swap", "token", "dup", "drop"]
            )
        )
        n = len(data)
        if kind in ("delete", "insert", "replace", "truncate") and n == 0:
            continue
        if kind == "delete":
            i = draw(st.integers(0, n - 1))
            del data[i : i + draw(st.integers(1, 8))]
        elif kind == "insert":
            data[draw(st.integers(0, n)) : 0] = draw(st.binary(min_size=1, max_size=8))
        elif kind == "replace":
            data[draw(st.integers(0, n - 1))] = draw(st.integers(0, 255))
        elif kind == "truncate":
            del data[draw(st.integers(0, n - 1)) :]
        else:
            parts = re.split(rb"(\s+)", bytes(data))
            words = list(range(0, len(parts), 2))
            if not words:
                continue
            i, j = draw(st.sampled_from(words)), draw(st.sampled_from(words))
            lines = bytes(data).split(b"\n")
            line = draw(st.integers(0, len(lines) - 1))
            if kind == "swap":
                parts[i], parts[j] = parts[j], parts[i]
                data = bytearray(b"".join(parts))
            elif kind == "token":
                parts[i] = draw(st.sampled_from(VOCABULARY)).encode()
                data = bytearray(b"".join(parts))
            elif kind == "dup":
                lines.insert(line, lines[line])
                data = bytearray(b"\n".join(lines))
            else:
                del lines[line]
                data = bytearray(b"\n".join(lines))
    return bytes(data)


def check_result(result: Motion | BVHError) -> None:
    if isinstance(result, Motion):
        assert result.channels.shape == (result.num_frames, result.skeleton.num_channels)
        assert np.isfinite(result.channels).all()
        assert result.frame_time > 0


@settings(max_examples=1500, deadline=200, suppress_health_check=[HealthCheck.too_slow])
@given(mutated_bvh())
def test_mutated_bvh_parses_or_raises_bvh_error(raw: bytes) -> None:
    check_result(parse_or_error(raw))


@settings(max_examples=500, deadline=200)
@given(st.binary(max_size=2000))
def test_random_bytes_parse_or_raise_bvh_error(raw: bytes) -> None:
    check_result(parse_or_error(raw))
    check_result(parse_or_error(SMALL.encode() + raw))


@settings(max_examples=500, deadline=200)
@given(st.lists(st.sampled_from(VOCABULARY), max_size=80).map(" ".join))
def test_random_token_soup_parses_or_raises_bvh_error(text: str) -> None:
    check_result(parse_or_error(text))
    check_result(parse_or_error("HIERARCHY ROOT hip { OFFSET 0 0 0 " + text))


@settings(max_examples=200, deadline=200)
@given(st.text(max_size=500))
def test_random_text_parses_or_raises_bvh_error(text: str) -> None:
    check_result(parse_or_error(text))
    check_result(parse_or_error(SMALL_HEAD + text))


@settings(max_examples=100, deadline=200)
@given(
    st.integers(-(10**12), 10**12),
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(0, 12),
)
def test_random_motion_header(frames: int, frame_time: float, values: int) -> None:
    """Any frame count or frame time with a short body is a BVHError or a valid Motion,
    and is answered at once (no allocation by the declared count)."""
    text = f"{SMALL_HEAD}Frames: {frames}\nFrame Time: {frame_time!r}\n"
    text += " ".join(["1"] * values) + "\n"
    start = time.perf_counter()
    result = parse_or_error(text)
    assert time.perf_counter() - start < 0.1
    check_result(result)
    if isinstance(result, Motion):
        assert frame_time > 0
        assert (frames, values) in ((1, 9), (0, 0))


@pytest.mark.parametrize("junk", [b"ab\n" * 5_000_000, b"\n" * 12_000_000, b"\r" * 12_000_000])
def test_files_of_millions_of_short_lines_are_refused_before_splitting(junk: bytes) -> None:
    start = time.perf_counter()
    with pytest.raises(BVHError, match="lines"):
        parse_bvh(junk)
    assert time.perf_counter() - start < 1.0
