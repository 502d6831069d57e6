"""The motion database: conventions, corrections, labels, the cached index, safe paths."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from solver import read_bvh, write_bvh
from solver.body import build_body
from solver.database import (
    CMU_ASF_UNIT,
    ClipNotFoundError,
    MotionDatabase,
    estimate_length_unit,
    find_convention,
)


@pytest.fixture(scope="module")
def db(mocap_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> MotionDatabase:
    return MotionDatabase(mocap_dir, cache_dir=tmp_path_factory.mktemp("cache"))


def test_every_bvh_amc_and_deepmimic_clip_is_indexed(db: MotionDatabase, mocap_dir: Path) -> None:
    files = sorted(
        p.relative_to(mocap_dir).as_posix()
        for pattern in ("*/*.bvh", "*/*.amc", "*_deepmimic/*.txt")
        for p in mocap_dir.glob(pattern)
        if p.name != "humanoid3d.txt"
    )
    assert [r.path for r in sorted(db.index(), key=lambda r: r.path)] == files
    assert db.errors() == {}
    for record in db.index():
        assert record.contacts, record.id
        assert record.convention != "unknown"


def test_deepmimic_clips_keep_the_bvh_clips_ids(db: MotionDatabase) -> None:
    """The DeepMimic retargets of 13_11 and 13_13 share the BVH clips' stems: the BVH
    clips keep them, the retargets' ids say what they are; the character is no clip."""
    assert db.get("13_11").path == "jump_forward/13_11.bvh"
    retarget = db.get("13_11-deepmimic")
    assert retarget.convention == "deepmimic-humanoid3d"
    assert retarget.fps == pytest.approx(30.0) and retarget.length_unit == 1.0
    assert [p.label for p in retarget.contacts] == ["double", "flight", "double"]
    assert db.get("13_13-deepmimic").path == "jump_forward_deepmimic/13_13.txt"
    assert db.get("49_04").behavior == "leap_deepmimic"
    assert not any("/" in r.id for r in db.index())
    assert not any(r.path.endswith("humanoid3d.txt") for r in db.index())
    # The same trial, retargeted: about as long, the flight about as long.
    flights = [
        [p.end_time - p.start_time for p in db.get(c).contacts if p.label == "flight"]
        for c in ("13_11", "13_11-deepmimic")
    ]
    assert flights[1][0] == pytest.approx(flights[0][0], abs=0.07)


def test_behaviour_labels_come_from_the_manifest(db: MotionDatabase) -> None:
    assert db.get("13_11").behavior == "jump_forward"
    assert db.get("91_46").behavior == "jump_turn"  # the manifest's label, not the folder's
    assert {r.behavior for r in db.index()} >= {"walk", "run", "jump_vertical"}


def test_tpose_frame_is_dropped_for_the_daz_convention(db: MotionDatabase, mocap_dir: Path) -> None:
    record = db.get("13_11")
    assert record.convention == "cgspeed-daz"
    assert record.header_frames == 416 and record.frames == 411 and record.tpose_dropped
    raw = read_bvh(mocap_dir / record.path, length_unit=0.01)
    np.testing.assert_array_equal(db.load("13_11").channels, raw.channels[5:])
    assert any("blended in" in note for note in record.corrections)
    assert not db.get("91_46").tpose_dropped


def rotation_steps(channels: np.ndarray, position_columns: set[int]) -> np.ndarray:
    """``(T - 1,)`` radians: the largest change of any rotation channel per frame (a
    wrap by 2 pi is no change)."""
    rotations = [i for i in range(channels.shape[1]) if i not in position_columns]
    step = np.diff(channels[:, rotations], axis=0)
    return np.abs((step + np.pi) % (2 * np.pi) - np.pi).max(axis=1)


def test_the_frames_blended_in_from_the_tpose_are_dropped(
    db: MotionDatabase, mocap_dir: Path
) -> None:
    """Every DAZ clip's file starts with a blend from its T-pose over 4 frames (each joint
    step several times the clip's typical one); what the database serves starts after
    it, as calm as the clip's middle."""
    daz = [r for r in db.index() if r.convention == "cgspeed-daz"]
    assert len(daz) >= 30
    for record in daz:
        raw = read_bvh(mocap_dir / record.path, length_unit=record.length_unit)
        columns = set(raw.skeleton.position_channel_indices(0).values())
        file_steps = rotation_steps(raw.channels[1:], columns)
        typical = float(np.median(file_steps))
        assert (file_steps[:3] > 3 * typical).all(), record.id
        served = rotation_steps(db.load(record.id).channels, columns)
        assert served[0] < 3 * typical, (record.id, served[:3], typical)


def test_16_01_runs_at_120_fps(db: MotionDatabase) -> None:
    record = db.get("16_01")
    assert record.header_frame_time == pytest.approx(0.033333)
    assert record.fps == pytest.approx(120.0)
    assert record.duration == pytest.approx(321 / 120.0)
    assert any("120 fps" in note for note in record.corrections)
    assert db.load("16_01").frame_time == pytest.approx(1 / 120)


def test_length_units_per_convention(db: MotionDatabase) -> None:
    assert db.get("13_11").length_unit == 0.01
    assert db.get("16_01").length_unit == pytest.approx(CMU_ASF_UNIT)
    # Standing hip heights from the README: about 0.8-0.9 m and 1.0 m.
    assert 0.75 < db.load("13_11").root_position()[0, 1] < 0.95
    assert 0.9 < db.load("16_01").root_position()[0, 1] < 1.1


def test_length_unit_override(mocap_dir: Path, tmp_path: Path) -> None:
    scaled = MotionDatabase(mocap_dir, cache_dir=tmp_path, length_units={"cgspeed-daz": 0.0106})
    assert scaled.get("13_11").length_unit == 0.0106
    with pytest.raises(ValueError, match="unknown conventions"):
        MotionDatabase(mocap_dir, cache_dir=tmp_path, length_units={"nope": 1.0})


def test_unknown_skeleton_gets_an_estimated_unit(db: MotionDatabase, tmp_path: Path) -> None:
    motion = db.load("16_01")
    renamed = motion.skeleton.__class__(
        names=tuple(
            f"j{i}" if n not in ("lfoot", "rfoot") else n
            for i, n in enumerate(motion.skeleton.names)
        ),
        parents=motion.skeleton.parents,
        offsets=motion.skeleton.offsets,
        channels=motion.skeleton.channels,
        end_sites=motion.skeleton.end_sites,
        length_unit=motion.skeleton.length_unit,
    )
    assert find_convention(renamed) is None
    unit = estimate_length_unit(renamed)
    assert 0.5 * CMU_ASF_UNIT < unit < 2.0 * CMU_ASF_UNIT
    folder = tmp_path / "db" / "mystery"
    folder.mkdir(parents=True)
    write_bvh(motion.replace(skeleton=renamed), folder / "x_01.bvh")
    record = MotionDatabase(tmp_path / "db", cache_dir=tmp_path / "cache").get("x_01")
    assert record.convention == "unknown" and record.behavior == "mystery"
    assert "estimated" in record.corrections[0]


def test_index_cache_is_reused_and_invalidated(mocap_dir: Path, tmp_path: Path) -> None:
    root = tmp_path / "db"
    shutil.copytree(mocap_dir / "jump_forward", root / "jump_forward")
    cache = tmp_path / "cache"
    first = MotionDatabase(root, cache_dir=cache)
    assert [r.id for r in first.index()] == ["13_11", "13_13"]
    cache_file = first.cache_file
    stamp = cache_file.stat().st_mtime_ns
    again = MotionDatabase(root, cache_dir=cache)
    assert [r.to_json() for r in again.index()] == [r.to_json() for r in first.index()]
    assert cache_file.stat().st_mtime_ns == stamp  # nothing recomputed, nothing written

    clip = root / "jump_forward" / "13_13.bvh"
    motion = read_bvh(clip)
    write_bvh(motion.slice_frames(0, 200), clip)
    os.utime(clip, ns=(stamp + 10**9, stamp + 10**9))
    changed = MotionDatabase(root, cache_dir=cache)
    assert changed.get("13_13").header_frames == 200
    assert changed.get("13_11").frames == first.get("13_11").frames

    (root / "jump_forward" / "broken.bvh").write_text("HIERARCHY\nROOT hip\n{\n")
    with_error = MotionDatabase(root, cache_dir=cache)
    assert "jump_forward/broken.bvh" in with_error.errors()
    assert [r.id for r in with_error.index()] == ["13_11", "13_13"]


def test_unknown_clip(db: MotionDatabase) -> None:
    with pytest.raises(ClipNotFoundError, match="no clip"):
        db.get("99_99")


@pytest.mark.parametrize(
    "bad", ["../MANIFEST.tsv", "/etc/passwd", "walk/../../x.bvh", "", "a\x00b"]
)
def test_paths_never_escape_the_database(db: MotionDatabase, bad: str) -> None:
    with pytest.raises(ValueError, match="database"):
        db.safe_path(bad)


def test_symlink_out_of_the_database_is_refused(tmp_path: Path) -> None:
    root = tmp_path / "db"
    root.mkdir()
    (tmp_path / "outside.bvh").write_text("x")
    (root / "link.bvh").symlink_to(tmp_path / "outside.bvh")
    with pytest.raises(ValueError, match="leaves the database"):
        MotionDatabase(root, cache_dir=tmp_path / "cache").safe_path("link.bvh")


def test_missing_database_folder(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="does not exist"):
        MotionDatabase(tmp_path / "nowhere")


def test_amc_clips_are_read_on_their_folders_skeleton_at_their_rate(db: MotionDatabase) -> None:
    """The ASF/AMC originals: CMU's 120 fps where nothing else is known (01_01's hops are
    ballistic at it: ``tests/test_asf.py``), 60 fps for the flips (their source's
    metadata), their own convention, and a body model for each."""
    hops, flip = db.get("01_01"), db.get("88_01")
    assert hops.convention == flip.convention == "cmu-asf-amc"
    assert hops.fps == 120.0 and hops.frames == 2751 and "120 fps assumed" in hops.corrections[0]
    assert flip.fps == 60.0 and flip.frames == 202 and "60 fps" in flip.corrections[0]
    assert flip.behavior == "flip" and flip.contacts
    motion = db.load("90_08")
    assert motion.skeleton.length_unit == pytest.approx(0.0254 / 0.45)
    body = build_body(motion.skeleton, "cmu-asf-amc", 70.0)
    assert float(body.mass.sum()) == pytest.approx(70.0)


def test_an_amc_file_needs_one_skeleton_in_its_folder(mocap_dir: Path, tmp_path: Path) -> None:
    root = tmp_path / "db"
    (root / "flip").mkdir(parents=True)
    shutil.copy(mocap_dir / "flip" / "88_01.amc", root / "flip" / "88_01.amc")
    lonely = MotionDatabase(root, cache_dir=tmp_path / "cache")
    assert lonely.index() == [] and "exactly one ASF" in lonely.errors()["flip/88_01.amc"]
    shutil.copy(mocap_dir / "flip" / "08.asf", root / "flip" / "08.asf")
    paired = MotionDatabase(root, cache_dir=tmp_path / "cache")
    assert [r.id for r in paired.index()] == ["88_01"]  # the skeleton's arrival re-indexes
