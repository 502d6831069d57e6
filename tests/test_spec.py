"""The job spec schema and specs made from real clips."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from pydantic import ValidationError
from typer.testing import CliRunner

from schemas.spec import BasisChoice, JobSpec
from service.cli import app
from service.config import get_settings
from solver.database import MotionDatabase
from solver.sketch import sketch_clip, spec_from_clip

MINIMAL = {
    "character": {"clip": "13_11"},
    "basis": {"clips": ["13_13"]},
    "phases": [
        {"contacts": [{"limb": "left_foot"}, {"limb": "right_foot"}], "duration": 0.8},
        {"contacts": [], "duration": 0.45},
        {"contacts": [{"limb": "left_foot"}, {"limb": "right_foot"}]},
    ],
    "start_pose": {"clip": "13_11", "frame": 0},
    "end_pose": {"clip": "13_11", "frame": 400},
    "controls": {"jump_height_m": 1.2},
}


@pytest.fixture(scope="module")
def db(mocap_dir, tmp_path_factory) -> MotionDatabase:
    return MotionDatabase(mocap_dir, cache_dir=tmp_path_factory.mktemp("cache"))


def test_minimal_spec_fills_defaults() -> None:
    spec = JobSpec.model_validate(MINIMAL)
    assert spec.character.mass_kg == 70.0
    assert spec.weights.torque == spec.weights.acceleration == spec.weights.prior == 1.0
    assert spec.phases[1].is_flight and spec.phases[2].duration is None
    assert spec.fixed_duration is None
    assert JobSpec.model_validate_json(spec.model_dump_json()) == spec


def errors_of(data: dict) -> list[dict]:
    with pytest.raises(ValidationError) as info:
        JobSpec.model_validate(data)
    return info.value.errors()


@pytest.mark.parametrize(
    ("change", "where", "says"),
    [
        (
            {"character": {"clip": "13_11", "mass_kg": -5}},
            ("character", "mass_kg"),
            "greater than 20",
        ),
        ({"phases": []}, ("phases",), "at least 1"),
        ({"phases": [{"contacts": [], "duration": 0.01}]}, ("phases", 0), "too short"),
        (
            {"phases": [{"contacts": [{"limb": "left_foot"}, {"limb": "left_foot"}]}]},
            ("phases", 0),
            "twice",
        ),
        (
            {"phases": [{"contacts": [{"limb": "tail"}]}]},
            ("phases", 0, "contacts", 0, "limb"),
            "left_foot",
        ),
        ({"start_pose": {"clip": "13_11"}}, ("start_pose",), "needs its frame"),
        (
            {"start_pose": {"clip": "13_11", "frame": 0, "channels": [0.0]}},
            ("start_pose",),
            "either",
        ),
        ({"basis": {"clips": []}}, ("basis",), "at least one"),
        (
            {"basis": {"clips": ["13_13"], "exclude": ["13_13"]}},
            ("basis",),
            "both used and excluded",
        ),
        ({"weights": {"torque": -1}}, ("weights", "torque"), "greater than or equal to 0"),
        ({"surprise": 1}, ("surprise",), "Extra inputs"),
        ({"solver": {"sqp_merit": "l2"}}, ("solver", "sqp_merit"), "'l1' or 'augmented'"),
    ],
)
def test_invalid_specs_say_which_field_and_why(change: dict, where: tuple, says: str) -> None:
    errors = errors_of({**MINIMAL, **change})
    assert any(tuple(e["loc"])[: len(where)] == where and says in e["msg"] for e in errors), errors


def test_consecutive_flights_and_late_key_poses_are_refused() -> None:
    flights = {**MINIMAL, "phases": [{"duration": 0.3}, {"duration": 0.3}]}
    assert any("both flights" in e["msg"] for e in errors_of(flights))
    fixed = [{**p, "duration": 0.5} for p in MINIMAL["phases"]]
    late = {**MINIMAL, "phases": fixed, "key_poses": [{"clip": "13_11", "frame": 3, "time": 9.0}]}
    assert any("after the motion's end" in e["msg"] for e in errors_of(late))
    no_flight = {**MINIMAL, "phases": [MINIMAL["phases"][0]]}
    assert any("needs a flight" in e["msg"] for e in errors_of(no_flight))


def test_spec_from_a_forward_jump(db: MotionDatabase) -> None:
    record = db.get("13_11")
    spec = spec_from_clip(db.load("13_11"), record, BasisChoice(clips=["13_13"]), "13_11")
    assert [len(p.contacts) for p in spec.phases] == [2, 0, 2]
    assert spec.basis.exclude == ["13_11"]
    assert sum(p.duration or 0 for p in spec.phases) == pytest.approx(
        db.load("13_11").num_frames / 120, abs=0.01
    )
    take_off, landing = spec.phases[0].contacts, spec.phases[2].contacts
    assert {c.limb for c in take_off} == {"left_foot", "right_foot"}
    # The jump travels about 1.2 m along +Z; feet land about that far ahead.
    assert 1.0 < landing[0].position[1] - take_off[0].position[1] < 1.5
    assert all(abs(c.position[0]) < 0.4 for c in take_off + landing)
    assert 0.9 < spec.controls.jump_height_m < 1.5
    channels = spec.start_pose.channels
    assert channels[0] == pytest.approx(0.0, abs=1e-9) and channels[2] == pytest.approx(
        0.0, abs=1e-9
    )


def test_sketch_puts_the_feet_on_the_ground(db: MotionDatabase) -> None:
    sketch = sketch_clip(db.load("16_01"))
    stance = [(p.start, p.stop) for p in sketch.phases if p.label == "double"]
    heights = [sketch.foot_centres[a:b, :, 1] for a, b in stance]
    assert all(abs(float(h.mean())) < 0.02 for h in heights)


def test_basis_never_holds_the_clip(db: MotionDatabase) -> None:
    with pytest.raises(ValueError, match="must not contain the clip 13_11"):
        spec_from_clip(
            db.load("13_11"), db.get("13_11"), BasisChoice(clips=["13_11", "13_13"]), "13_11"
        )


def test_spec_from_clip_command(
    mocap_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("LOWDIM_MOCAP_DIR", str(mocap_dir))
    monkeypatch.setenv("LOWDIM_CACHE_DIR", str(tmp_path / "cache"))
    get_settings.cache_clear()
    out = tmp_path / "spec.json"
    runner = CliRunner()
    result = runner.invoke(
        app, ["spec-from-clip", str(mocap_dir / "jump_vertical" / "13_40.bvh"), "-o", str(out)]
    )
    assert result.exit_code == 0, result.output
    spec = JobSpec.model_validate(json.loads(out.read_text()))
    assert "13_40" not in spec.basis.clips and set(spec.basis.clips) == {"13_39", "13_41", "13_42"}
    assert (
        runner.invoke(app, ["spec-from-clip", "13_40", "--basis", "auto", "-o", str(out)]).exit_code
        == 0
    )
    assert JobSpec.model_validate_json(out.read_text()).basis.clips == "auto"
    get_settings.cache_clear()


def test_spec_from_clip_reads_amc_files_on_their_skeleton(
    mocap_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """An AMC file outside the database, its ASF given apart: the character is the
    database clip with the same subject's skeleton (08.asf: 88_01 or 90_08, not 01_01,
    whose joints are the same but whose bones are subject 01's)."""
    monkeypatch.setenv("LOWDIM_MOCAP_DIR", str(mocap_dir))
    monkeypatch.setenv("LOWDIM_CACHE_DIR", str(tmp_path / "cache"))
    get_settings.cache_clear()
    clip, skeleton = tmp_path / "flip.amc", tmp_path / "subject.asf"
    shutil.copy(mocap_dir / "flip" / "88_01.amc", clip)
    shutil.copy(mocap_dir / "flip" / "08.asf", skeleton)
    (tmp_path / "other.asf").write_text("not used: --asf names the skeleton")
    out = tmp_path / "spec.json"
    runner = CliRunner()
    args = ["spec-from-clip", str(clip), "--asf", str(skeleton), "--basis", "90_08", "-o", str(out)]
    result = runner.invoke(app, [*args, "--fps", "60"])
    assert result.exit_code == 0, result.output
    spec = JobSpec.model_validate_json(out.read_text())
    assert spec.character.clip in ("88_01", "90_08") and spec.basis.clips == ["90_08"]
    assert sum(p.duration or 0.0 for p in spec.phases) == pytest.approx(202 / 60.0, abs=0.03)
    assert runner.invoke(app, args).exit_code == 0  # CMU's 120 fps when not given
    halved = sum(p.duration or 0.0 for p in JobSpec.model_validate_json(out.read_text()).phases)
    assert halved == pytest.approx(202 / 120.0, abs=0.03)
    # without --asf the folder's two ASF files are ambiguous: a clear error, exit 1
    result = runner.invoke(app, ["spec-from-clip", str(clip), "-o", str(out)])
    assert result.exit_code == 1 and "exactly one ASF" in result.output
    get_settings.cache_clear()
