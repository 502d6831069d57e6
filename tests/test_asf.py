"""The ASF/AMC reader: the Acclaim kinematics (checked against SciPy's rotations),
units and rate (the captured hops are ballistic), the BVH round trip, and every defect
an ASF or AMC file can have raising :class:`ASFError` with its line."""

from __future__ import annotations

import contextlib
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from solver import ASFError, BVHError, parse_amc, parse_asf, read_asf_amc
from solver.asf import ROOT_NAME, asf_to_motion
from solver.bvh import BVHLimits, format_bvh, parse_bvh
from solver.contacts import contact_phases
from solver.kinematics import end_site_positions, forward_kinematics

ASF = """# a small skeleton
:version 1.10
:name test
:units
  mass 1.0
  length 0.45
  angle deg
:documentation
  three bones
:root
   order TX TY TZ RX RY RZ
   axis XYZ
   position 0 0 0
   orientation 0 0 0
:bonedata
  begin
     id 1
     name thigh
     direction 0.34202 -0.939693 0
     length 7.0
     axis 0 0 20 XYZ
    dof rx ry rz
    limits (-160.0 20.0)
           (-70.0 70.0)
           (-60.0 70.0)
  end
  begin
     id 2
     name shin
     direction 0 -1 0
     length 7.5
     axis 0 0 20 XYZ
    dof rx
    limits (-10.0 170.0)
  end
  begin
     id 3
     name foot
     direction 0 -0.2 0.98
     length 2.0
     axis -90 0 20 XYZ
    dof rx rz
    limits (-45.0 90.0)
           (-70.0 20.0)
  end
  begin
     id 4
     name spine
     direction 0 1 0
     length 3.0
     axis 0 0 0 XYZ
  end
:hierarchy
  begin
    root thigh spine
    thigh shin
    shin foot
  end
"""

AMC = """#!OML:ASF test.asf
:FULLY-SPECIFIED
:DEGREES
1
root 1.0 17.0 -2.0 10 20 30
thigh 5 -10 15
shin 40
foot -20 10
2
root 1.5 17.5 -2.5 12 25 33
thigh 6 -12 18
shin 45
foot -25 12
3
root 2.0 18.0 -3.0 15 30 36
thigh 8 -15 20
shin 50
foot -30 15
"""


@pytest.fixture(scope="module")
def hops(mocap_dir: Path):
    folder = mocap_dir / "jump_forward_asfamc"
    return read_asf_amc(folder / "01.asf", folder / "01_01.amc", fps=120.0)


def acclaim_tips(asf_text: str, amc_text: str) -> dict[str, np.ndarray]:
    """Every bone's tip ``(T, 3)`` in file units by the Acclaim recursion, with SciPy's
    rotations: ``W = W_parent C M C^-1``, ``tip = parent tip + length W direction``."""
    skeleton = parse_asf(asf_text)
    values = parse_amc(amc_text, skeleton)
    root = values["root"]
    world = {ROOT_NAME: Rotation.from_euler("xyz", root[:, 3:6], degrees=True).as_matrix()}
    tips = {ROOT_NAME: root[:, :3]}
    for name in skeleton.topological():
        bone = skeleton.bones[name]
        parent = skeleton.parents[name]
        C = Rotation.from_euler(bone.axis_order.lower(), np.degrees(bone.axis), degrees=True)
        axes = "".join(bone.dof).lower()
        M = (
            Rotation.from_euler(axes, values[name], degrees=True).as_matrix()
            if axes
            else np.tile(np.eye(3), (root.shape[0], 1, 1))
        )
        W = world[parent] @ C.as_matrix() @ M @ C.inv().as_matrix()
        world[name] = W
        tips[name] = tips[parent] + bone.length * (W @ bone.direction)
    return tips


def test_forward_kinematics_follows_the_acclaim_recursion() -> None:
    """The BVH-model motion puts every joint at its parent bone's tip and every End Site
    at a leaf bone's tip, as SciPy's rotations composed the Acclaim way do (1e-9 m)."""
    skeleton = parse_asf(ASF)
    motion = asf_to_motion(skeleton, parse_amc(AMC, skeleton), fps=120.0)
    tips = acclaim_tips(ASF, AMC)
    unit = skeleton.metres_per_unit
    pose = forward_kinematics(motion.skeleton, torch.tensor(motion.channels))
    for j, name in enumerate(motion.skeleton.names):
        start = ROOT_NAME if j == 0 else skeleton.parents[name]
        np.testing.assert_allclose(pose.position[:, j].numpy(), tips[start] * unit, atol=1e-9)
    ends = end_site_positions(motion.skeleton, pose).numpy()
    leaves = [motion.skeleton.names[s.parent] for s in motion.skeleton.end_sites]
    assert sorted(leaves) == ["foot", "spine"]
    for k, leaf in enumerate(leaves):
        np.testing.assert_allclose(ends[:, k], tips[leaf] * unit, atol=1e-9)


def test_the_database_clip_matches_the_recursion_too(mocap_dir: Path, hops) -> None:
    folder = mocap_dir / "jump_forward_asfamc"
    asf = (folder / "01.asf").read_text()
    amc_lines = (folder / "01_01.amc").read_text().splitlines()
    # the header and the first 40 frames (30 lines each: the number and 29 bones)
    head = next(i for i, line in enumerate(amc_lines) if line.strip() == "1")
    amc = "\n".join(amc_lines[: head + 40 * 30])
    tips = acclaim_tips(asf, amc)
    skeleton = parse_asf(asf)
    pose = forward_kinematics(hops.skeleton, torch.tensor(hops.channels[:40]))
    for j, name in enumerate(hops.skeleton.names):
        start = ROOT_NAME if j == 0 else skeleton.parents[name]
        np.testing.assert_allclose(
            pose.position[:, j].numpy(), tips[start] * skeleton.metres_per_unit, atol=1e-9
        )
    assert hops.num_frames == 2751 and hops.skeleton.num_joints == 31
    assert hops.skeleton.length_unit == pytest.approx(0.0254 / 0.45)


def test_the_captured_hops_are_ballistic_at_120_fps(hops) -> None:
    """Units and rate: in 01_01's flights the root's height falls at about g (the
    database README: -9.7 to -10.6 m/s^2 at 120 fps and 0.0254/0.45 m per unit)."""
    fits = []
    for phase in contact_phases(hops):
        if phase.left == "none" and phase.right == "none" and phase.stop - phase.start >= 20:
            t = np.arange(phase.start, phase.stop) * hops.frame_time
            fits.append(2 * np.polyfit(t, hops.channels[phase.start : phase.stop, 1], 2)[0])
    assert len(fits) >= 8
    assert -10.8 < float(np.median(fits)) < -9.4


def test_the_motion_survives_a_bvh_round_trip(hops) -> None:
    again = parse_bvh(format_bvh(hops), length_unit=hops.skeleton.length_unit)
    assert again.skeleton.names == hops.skeleton.names
    np.testing.assert_allclose(again.channels, hops.channels, atol=1e-7)
    # no channel jumps by a turn between frames (continuous Euler branches)
    assert float(np.abs(np.diff(hops.channels[:, 3:], axis=0)).max()) < 1.0


def mutate(text: str, old: str, new: str) -> str:
    assert old in text, old
    return text.replace(old, new, 1)


def line_of(text: str, marker: str, occurrence: int = 1) -> int:
    """The 1-based line of the ``occurrence``-th line holding ``marker``."""
    found = [i for i, line in enumerate(text.splitlines(), start=1) if marker in line]
    return found[occurrence - 1]


# (defective text, error pattern, the marker of the line the error names, its occurrence)
ASF_DEFECTS = [
    (mutate(ASF, ":root", ":nothing"), "no :root section", None, 1),
    (mutate(ASF, "length 7.0", "length seven"), "not a number", "length seven", 1),
    (mutate(ASF, "direction 0 -1 0", "direction 0 -1"), "direction needs 3", "direction 0 -1", 1),
    (mutate(ASF, "0 0 20 XYZ\n    dof rx\n", "0 0 20 XQZ\n    dof rx\n"), "permutation", "XQZ", 1),
    (mutate(ASF, "dof rx ry rz", "dof rx tx"), "only rotations", "dof rx tx", 1),
    (mutate(ASF, "dof rx ry rz", "dof rx rx"), "repeats an axis", "dof rx rx", 1),
    (
        mutate(ASF, "    shin foot\n", "    shin foot\n    foot thigh\n"),
        "two parents",
        "foot thigh",
        1,
    ),
    (mutate(ASF, "    shin foot\n", "    shin toe\n"), "unknown bone 'toe'", "shin toe", 1),
    (mutate(ASF, "    shin foot\n", ""), "outside the hierarchy", None, 1),
    (mutate(ASF, "name shin", "name thigh"), "used twice", "name thigh", 2),
    (mutate(ASF, "  end\n:hierarchy", ":hierarchy"), "missing end", "axis 0 0 0 XYZ", 1),
    (mutate(ASF, "angle deg", "angle grad"), "deg or rad", "angle grad", 1),
    (mutate(ASF, "length 0.45", "length -1"), "must be positive", "length -1", 1),
    (mutate(ASF, "TX TY TZ RX RY RZ", "TX TY RX RY RZ"), "root order", "order TX", 1),
    ("junk before\n" + ASF, "before the first section", "junk before", 1),
]


@pytest.mark.parametrize(("text", "pattern", "marker", "occurrence"), ASF_DEFECTS)
def test_asf_defects_raise_with_their_line(
    text: str, pattern: str, marker: str | None, occurrence: int
) -> None:
    with pytest.raises(ASFError, match=pattern) as info:
        parse_asf(text, "bad.asf")
    assert info.value.line == (None if marker is None else line_of(text, marker, occurrence))
    assert isinstance(info.value, BVHError) and str(info.value).startswith("bad.asf")


AMC_DEFECTS = [
    (mutate(AMC, "shin 45", "shank 45"), "unknown bone 'shank'", "shank 45", 1),
    (mutate(AMC, "shin 45", "shin 45 3"), "bone shin needs 1 numbers", "shin 45 3", 1),
    (mutate(AMC, "foot -25 12", "foot -25 x"), "not a number", "foot -25 x", 1),
    (mutate(AMC, "foot -25 12", "foot -25 nan"), "not finite", "foot -25 nan", 1),
    (mutate(AMC, "\n3\n", "\n4\n"), "frame 4 follows frame 2", "4", 1),
    (mutate(AMC, "thigh 6 -12 18\n", ""), "lacks the bones", "2", 1),
    (mutate(AMC, "shin 45\n", "shin 45\nshin 45\n"), "twice in one frame", "shin 45", 2),
    (mutate(AMC, "1\nroot", "root"), "before the first frame number", "root 1.0", 1),
    (AMC.split("\n1\n")[0], "no frames", None, 1),
    (AMC + ":KEYWORD\n", "after the first frame", ":KEYWORD", 1),
]


@pytest.mark.parametrize(("text", "pattern", "marker", "occurrence"), AMC_DEFECTS)
def test_amc_defects_raise_with_their_line(
    text: str, pattern: str, marker: str | None, occurrence: int
) -> None:
    with pytest.raises(ASFError, match=pattern) as info:
        parse_amc(text, parse_asf(ASF), "bad.amc")
    expected = None if marker is None else line_of(text, marker, occurrence)
    if marker in ("2", "4"):  # a frame number: the line that holds only it
        expected = text.splitlines().index(marker) + 1
    assert info.value.line == expected


def test_truncated_files_parse_or_raise_asf_error() -> None:
    skeleton = parse_asf(ASF)
    for end in range(0, len(ASF), 7):
        with contextlib.suppress(ASFError):
            parse_asf(ASF[:end])
    for end in range(0, len(AMC), 3):
        try:
            values = parse_amc(AMC[:end], skeleton)
        except ASFError:
            continue
        assert all(v.shape[0] == values["root"].shape[0] for v in values.values())


def test_binary_and_undecodable_input_is_refused_with_its_line() -> None:
    with pytest.raises(ASFError, match="NUL") as info:
        parse_asf(ASF.encode()[:40] + b"\x00" + ASF.encode()[40:])
    assert info.value.line == 3
    with pytest.raises(ASFError, match="UTF-8"):
        parse_amc(AMC.encode() + b"\xff\xfe", parse_asf(ASF))


def test_limits_are_enforced() -> None:
    with pytest.raises(ASFError, match="more than 2 frames"):
        parse_amc(AMC, parse_asf(ASF), limits=BVHLimits(max_frames=2))
    with pytest.raises(ASFError, match="more than 2 bones"):
        parse_asf(ASF, limits=BVHLimits(max_joints=3))
    with pytest.raises(ASFError, match="larger than"):
        parse_asf(ASF, limits=BVHLimits(max_bytes=100))


def test_missing_files_and_folders_are_asf_errors(tmp_path: Path) -> None:
    (tmp_path / "a.asf").write_text(ASF)
    with pytest.raises(ASFError, match="cannot read"):
        read_asf_amc(tmp_path / "a.asf", tmp_path / "missing.amc")
    with pytest.raises(ASFError, match="cannot read"):
        read_asf_amc(tmp_path, tmp_path / "missing.amc")
    (tmp_path / "a.amc").write_text(AMC)
    motion = read_asf_amc(tmp_path / "a.asf", tmp_path / "a.amc", fps=60.0)
    assert motion.num_frames == 3 and motion.frame_time == pytest.approx(1 / 60)
    with pytest.raises(ValueError, match="fps"):
        read_asf_amc(tmp_path / "a.asf", tmp_path / "a.amc", fps=0.0)
