"""The DeepMimic reader (solver.deepmimic) on the database's convention-E clips: every
joint where SciPy's quaternion kinematics of the raw file puts it, the channels
continuous, the BVH round trip exact, and bad files refused with where and why."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from schemas.spec import BasisChoice
from solver.bvh import format_bvh, parse_bvh
from solver.database import MotionDatabase
from solver.deepmimic import DeepMimicError, parse_character, read_deepmimic
from solver.kinematics import end_site_positions, forward_kinematics
from solver.problem import build_problem
from solver.sketch import spec_from_clip
from solver.stage import StageEvaluator
from tests.conftest import _mocap_dir

CLIPS = sorted(p for p in _mocap_dir().glob("*_deepmimic/*.txt") if p.name != "humanoid3d.txt")


def character_of(clip: Path) -> Path:
    return clip.parent / "humanoid3d.txt"


# The reader's quarter turn about the vertical: the humanoid's +X (its facing) to +Z.
QUARTER_TURN = Rotation.from_euler("y", -90, degrees=True)


def scipy_positions(clip: Path) -> tuple[list[str], np.ndarray]:
    """Every joint's world position ``(T, J, 3)`` straight from the files, by SciPy:
    position plus parent rotation times offset, rotations composed from the root; then
    turned as the reader turns the figure (to face +Z)."""
    joints = json.loads(character_of(clip).read_text())["Skeleton"]["Joints"]
    frames = np.array(json.loads(clip.read_text())["Frames"])
    T = frames.shape[0]
    rotations: list[Rotation] = []
    positions = np.zeros((T, len(joints), 3))
    column = 1
    for j, joint in enumerate(joints):
        offset = np.array([joint["AttachX"], joint["AttachY"], joint["AttachZ"]])
        if joint["Type"] == "none":
            local = Rotation.from_quat(frames[:, column + 3 : column + 7][:, [1, 2, 3, 0]])
            positions[:, j] = frames[:, column : column + 3]
            rotations.append(local)
            column += 7
            continue
        if joint["Type"] == "spherical":
            local = Rotation.from_quat(frames[:, column : column + 4][:, [1, 2, 3, 0]])
            column += 4
        elif joint["Type"] == "revolute":
            local = Rotation.from_rotvec(frames[:, column, None] * np.array([0.0, 0.0, 1.0]))
            column += 1
        else:
            local = Rotation.identity(T)
        parent = joint["Parent"]
        positions[:, j] = positions[:, parent] + rotations[parent].apply(np.tile(offset, (T, 1)))
        rotations.append(rotations[parent] * local)
    turned = QUARTER_TURN.apply(positions.reshape(-1, 3)).reshape(positions.shape)
    return [j["Name"] for j in joints], turned


def test_the_database_has_convention_e_clips() -> None:
    assert len(CLIPS) >= 8


@pytest.mark.parametrize("clip", CLIPS, ids=lambda p: p.stem)
def test_every_joint_where_scipy_puts_it(clip: Path) -> None:
    motion = read_deepmimic(clip, character_of(clip))
    names, expected = scipy_positions(clip)
    pose = forward_kinematics(motion.skeleton, motion.channels_tensor())
    got = {name: pose.position[:, j].numpy() for j, name in enumerate(motion.skeleton.names)}
    sites = end_site_positions(motion.skeleton, pose).numpy()
    for site, position in zip(motion.skeleton.end_sites, sites.transpose(1, 0, 2), strict=True):
        parent = motion.skeleton.names[site.parent]
        if parent.endswith("_elbow"):
            got[parent.replace("_elbow", "_wrist")] = position
    assert set(got) >= set(names)
    for j, name in enumerate(names):
        np.testing.assert_allclose(got[name], expected[:, j], rtol=0, atol=1e-9, err_msg=name)


def test_the_leap_reads_as_the_database_readme_says() -> None:
    clip = next(p for p in CLIPS if p.stem == "49_04")
    motion = read_deepmimic(clip, character_of(clip))
    skeleton = motion.skeleton
    assert motion.num_frames == 62 and motion.frame_time == pytest.approx(1 / 30)
    assert skeleton.num_joints == 13 and skeleton.num_channels == 42
    knee = skeleton.names.index("right_knee")
    assert skeleton.channels[knee] == ("Xrotation", "Yrotation", "Zrotation")
    start = skeleton.channel_starts[knee]
    # Revolute: about the figure's lateral axis alone.
    assert not motion.channels[:, start + 1 : start + 3].any()
    assert np.abs(motion.channels[:, start]).max() > 0.5
    assert skeleton.channels[0] == (
        "Xposition",
        "Yposition",
        "Zposition",
        "Xrotation",
        "Yrotation",
        "Zrotation",
    )
    sites = {skeleton.names[s.parent]: s.offset for s in skeleton.end_sites}
    assert sites["right_elbow"] == pytest.approx((0.0, -0.258947, 0.0))
    # The foot box's front face, 4.5 + 17.7 / 2 cm ahead of the ankle, ahead being +Z.
    assert sites["right_ankle"] == pytest.approx((0.0, -0.0225, 0.1335))
    assert sites["neck"] == pytest.approx((0.0, 0.175 + 0.1025, 0.0))
    # The right hip on the figure's right (-X when facing +Z, as in the CMU skeletons).
    hip = skeleton.offsets[skeleton.names.index("right_hip")]
    assert hip == pytest.approx((-0.084887, 0.0, 0.0))


@pytest.mark.parametrize("clip", CLIPS, ids=lambda p: p.stem)
def test_channels_never_jump_by_a_turn(clip: Path) -> None:
    motion = read_deepmimic(clip, character_of(clip))
    rotation = motion.skeleton.is_rotation_channel
    steps = np.abs(np.diff(motion.channels[:, rotation], axis=0))
    assert steps.max() < 1.0


def test_the_bvh_round_trip_is_exact() -> None:
    clip = CLIPS[0]
    motion = read_deepmimic(clip, character_of(clip))
    back = parse_bvh(format_bvh(motion, digits=17).encode(), length_unit=1.0)
    assert back.skeleton.names == motion.skeleton.names
    np.testing.assert_allclose(back.channels, motion.channels, rtol=0, atol=1e-12)
    assert back.frame_time == pytest.approx(motion.frame_time)


def write(tmp_path: Path, name: str, document: object) -> Path:
    path = tmp_path / name
    path.write_text(json.dumps(document) if not isinstance(document, str) else document)
    return path


@pytest.fixture
def character() -> dict[str, object]:
    return json.loads(character_of(CLIPS[0]).read_text())


def test_a_short_row_is_refused_with_its_number(tmp_path: Path) -> None:
    frames = json.loads(CLIPS[0].read_text())["Frames"]
    frames[2] = frames[2][:-1]
    path = write(tmp_path, "m.txt", {"Loop": "none", "Frames": frames})
    with pytest.raises(DeepMimicError, match="frame row 3 has 43 numbers; this character needs 44"):
        read_deepmimic(path, character_of(CLIPS[0]))


def test_bad_values_and_files_are_refused(tmp_path: Path, character: dict[str, object]) -> None:
    frames = json.loads(CLIPS[0].read_text())["Frames"]
    frames[1][5] = "x"
    with pytest.raises(DeepMimicError, match="frame row 2: a value must be a finite number"):
        read_deepmimic(write(tmp_path, "m.txt", {"Frames": frames}), character_of(CLIPS[0]))
    with pytest.raises(DeepMimicError, match="not JSON"):
        read_deepmimic(write(tmp_path, "bad.txt", "{"), character_of(CLIPS[0]))
    with pytest.raises(DeepMimicError, match="cannot read"):
        read_deepmimic(tmp_path / "missing.txt", character_of(CLIPS[0]))
    with pytest.raises(DeepMimicError, match="no Frames list"):
        read_deepmimic(write(tmp_path, "empty.txt", {"Frames": []}), character_of(CLIPS[0]))
    frames = json.loads(CLIPS[0].read_text())["Frames"]
    frames[0][0] = 0.0
    with pytest.raises(DeepMimicError, match=r"frame row 1 lasts 0\.0 s"):
        read_deepmimic(write(tmp_path, "zero.txt", {"Frames": frames}), character_of(CLIPS[0]))
    frames = json.loads(CLIPS[0].read_text())["Frames"]
    frames[0][8:12] = [0.0, 0.0, 0.0, 0.0]
    with pytest.raises(DeepMimicError, match="chest has a zero quaternion"):
        read_deepmimic(write(tmp_path, "q.txt", {"Frames": frames}), character_of(CLIPS[0]))


def test_bad_characters_are_refused(character: dict[str, object]) -> None:
    joints = character["Skeleton"]["Joints"]  # type: ignore[index]

    def parse(change: dict[str, object], joint: int = 4) -> None:
        document = json.loads(json.dumps(character))
        document["Skeleton"]["Joints"][joint].update(change)
        parse_character(json.dumps(document).encode())

    assert len(parse_character(json.dumps(character).encode())) == len(joints)
    with pytest.raises(DeepMimicError, match="joint 'right_knee' has type 'ball'"):
        parse({"Type": "ball"})
    with pytest.raises(DeepMimicError, match="joint 'right_knee' has parent 7"):
        parse({"Parent": 7})
    with pytest.raises(DeepMimicError, match="rest rotation"):
        parse({"AttachThetaX": 0.3})
    with pytest.raises(DeepMimicError, match="joint 4 must be an object with ID 4"):
        parse({"ID": 9})
    with pytest.raises(DeepMimicError, match="fixed joint 'right_knee' has children"):
        parse({"Type": "fixed"})
    with pytest.raises(DeepMimicError, match=r"no Skeleton\.Joints"):
        parse_character(b"{}")


def test_a_deepmimic_jump_builds_a_problem_whose_stages_evaluate(db: MotionDatabase) -> None:
    """The retarget of 13_11 sketched and set up in a space of the other two DeepMimic
    forward jumps (one convention): every stage's objective and constraints are finite
    at the initial guess, and the body is the humanoid's."""
    record = db.get("13_11-deepmimic")
    basis = BasisChoice(clips=["13_13-deepmimic", "16_07"], dims=6)
    spec = spec_from_clip(db.load(record.id), record, basis, "13_13-deepmimic")
    problem = build_problem(db, spec)
    assert problem.body.skeleton.names[1] == "chest"
    for stage in (1, 2):
        _, _, terms, cons = StageEvaluator(problem, stage).evaluate(problem.initial)
        assert torch.isfinite(terms.total).all()
        assert torch.isfinite(cons.eq).all() and torch.isfinite(cons.ineq).all()
