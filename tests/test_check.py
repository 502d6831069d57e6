"""``lowdim check``: validity from the BVH alone, against the spec.

A captured clip against its own spec (honest about mocap's non-validity), constructed
motions that pass or break one thing, bad inputs, the torque-limit table, and the
physics of the ground reaction in the joint torques.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from schemas.report import CheckReportModel
from schemas.spec import JobSpec
from service.cli import app
from service.config import get_settings
from solver.body import BODY_LAYOUTS, build_body
from solver.bvh import write_bvh
from solver.check import (
    check_motion,
    ground_wrenches,
    pose_error_deg,
    spec_schedule,
    torques_with_ground,
)
from solver.database import MotionDatabase
from solver.dynamics import GRAVITY, ExternalForces, dynamics_layout, inverse_dynamics
from solver.ground import PART_CODES, foot_geometry
from solver.kinematics import forward_kinematics
from solver.limits import JOINT_ROLES, MAX_TORQUE, torque_limits
from solver.motion import Motion
from solver.rotation import euler_alternative
from solver.sketch import pose_channels, sketch_clip
from solver.validity import ContactSchedule, frame_derivatives

runner = CliRunner()
FPS = 120.0
STAND_FRAME = 60  # 0.5 s into 13_11: standing still before the jump
STAND_FRAMES = 121


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("cache")


@pytest.fixture(scope="module")
def cli_env(mocap_dir: Path, cache: Path) -> Iterator[None]:
    """The CLI reads the database from the environment; the index cache is private."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("LOWDIM_MOCAP_DIR", str(mocap_dir))
        patch.setenv("LOWDIM_CACHE_DIR", str(cache))
        get_settings.cache_clear()
        yield
    get_settings.cache_clear()


@pytest.fixture(scope="module")
def db(mocap_dir: Path, cache: Path) -> MotionDatabase:
    return MotionDatabase(mocap_dir, cache_dir=cache)


def check(*args: str) -> tuple[int, str, CheckReportModel | None]:
    result = runner.invoke(app, ["check", *args])
    report = None
    if "--json" in args and result.exit_code in (0, 1):
        report = CheckReportModel.model_validate_json(result.stdout)
    return result.exit_code, result.output, report


def row(report: CheckReportModel, metric: str) -> float:
    found = [r.value for r in report.rows if r.metric.startswith(metric)]
    assert len(found) == 1, [r.metric for r in report.rows]
    return math.nan if found[0] is None else found[0]


def failing(report: CheckReportModel) -> list[str]:
    return [r.metric for r in report.rows if not r.passed]


# -- (a) a captured clip against its own spec ------------------------------------------


@pytest.fixture(scope="module")
def own_clip(cli_env: None, db: MotionDatabase, tmp_path_factory: pytest.TempPathFactory):
    """13_11 as spec-from-clip sees it (facing +Z, on y = 0), in its file units."""
    folder = tmp_path_factory.mktemp("own")
    spec = folder / "spec.json"
    result = runner.invoke(app, ["spec-from-clip", "13_11", "-o", str(spec)])
    assert result.exit_code == 0, result.output
    bvh = folder / "13_11.bvh"
    write_bvh(sketch_clip(db.load("13_11")).motion, bvh)
    return bvh, spec


@pytest.fixture(scope="module")
def own_reports(own_clip) -> tuple[int, CheckReportModel, int, CheckReportModel]:
    """The check of 13_11 unfiltered, and low-passed at 6 Hz with a 0.1 s guard."""
    bvh, spec = own_clip
    code, output, raw = check(str(bvh), "--spec", str(spec), "--json")
    assert raw is not None, output
    smooth_args = ["--cutoff-hz", "6", "--guard-s", "0.1"]
    smooth_code, output, smooth = check(str(bvh), "--spec", str(spec), "--json", *smooth_args)
    assert smooth is not None, output
    return code, raw, smooth_code, smooth


def test_a_captured_jump_fails_against_its_own_spec(own_reports) -> None:
    code, report, _, _ = own_reports
    assert code == 1
    assert not report.passed
    assert report.metres_per_unit == pytest.approx(0.01)  # cgspeed-daz, from the database
    assert row(report, "start pose error") < 1e-4
    assert row(report, "end pose error") < 1e-4
    for metric in ("foot sliding", "ground penetration", "stance friction ratio"):
        assert 0.0 <= row(report, metric) < math.inf
    # Differentiated twice unfiltered, marker noise is far from free fall.
    assert row(report, "flight residual force") > 5.0
    assert "flight residual force" in failing(report)
    assert len(report.failures) == len(failing(report))


def test_filtering_changes_the_numbers(own_reports) -> None:
    _, raw, code, smooth = own_reports
    assert code == 1  # still not valid: mid-flight residuals of 10-40 % remain
    assert smooth.cutoff_hz == 6.0 and smooth.guard_s == 0.1
    assert row(smooth, "flight residual force") < row(raw, "flight residual force") / 3
    assert row(smooth, "stance frames pulling") == 0 < row(raw, "stance frames pulling")
    assert row(smooth, "stance friction ratio") < 1.0 < row(raw, "stance friction ratio")
    assert row(smooth, "start pose error") == pytest.approx(row(raw, "start pose error"))


# -- (b) a frozen standing pose passes, (c) broken variants fail -----------------------


def standing(db: MotionDatabase) -> tuple[Motion, np.ndarray]:
    """13_11's standing pose with its lowest sole point on y = 0, held for 1 s."""
    motion = sketch_clip(db.load("13_11")).motion
    pose = motion.channels[STAND_FRAME].copy()
    fk = forward_kinematics(motion.skeleton, torch.tensor(pose))
    soles = [
        fk.position[f.joint] + fk.rotation[f.joint] @ torch.tensor(point)
        for f in foot_geometry(motion.skeleton)
        for point in (f.heel, f.toe)
    ]
    pose[motion.skeleton.position_channel_indices(0)["Y"]] -= float(torch.stack(soles)[:, 1].min())
    values = np.repeat(pose[None], STAND_FRAMES, axis=0)
    return motion.replace(channels=values, frame_time=1.0 / FPS), pose


def standing_spec(motion: Motion, **changes: object) -> dict:
    spec = {
        "name": "stand still",
        "character": {"clip": "13_11", "mass_kg": 70.0},
        "basis": {"clips": ["13_13"]},
        "phases": [
            {
                "contacts": [{"limb": "left_foot"}, {"limb": "right_foot"}],
                "duration": motion.num_frames / FPS,
            }
        ],
        "start_pose": {"channels": pose_channels(motion, 0)},
        "end_pose": {"clip": "13_11", "frame": STAND_FRAME},
        "key_poses": [{"clip": "13_11", "frame": STAND_FRAME, "time": 0.5}],
    }
    spec.update(changes)
    return spec


def write_case(folder: Path, motion: Motion, spec: dict | str) -> list[str]:
    """``[BVH, "--spec", SPEC]`` of the files written."""
    bvh, spec_file = folder / "motion.bvh", folder / "spec.json"
    write_bvh(motion, bvh)
    spec_file.write_text(spec if isinstance(spec, str) else json.dumps(spec))
    return [str(bvh), "--spec", str(spec_file)]


def test_b_standing_still_passes_every_threshold(
    cli_env: None, db: MotionDatabase, tmp_path: Path
) -> None:
    motion, _ = standing(db)
    code, output, report = check(*write_case(tmp_path, motion, standing_spec(motion)), "--json")
    assert code == 0, output
    assert report is not None and report.passed and not report.failures
    assert row(report, "stance friction ratio") < 1e-9
    assert row(report, "stance frames pulling") == 0
    assert row(report, "foot sliding") < 1e-6
    assert row(report, "ground penetration") < 1e-6
    assert math.isnan(row(report, "flight residual force"))  # no flight frame
    assert row(report, "key pose 0") < 1e-4
    assert report.torque.excess == 0.0
    table = runner.invoke(app, ["check", *write_case(tmp_path, motion, standing_spec(motion))])
    assert table.exit_code == 0 and "PASS" in table.output


def test_b_a_spec_on_the_toes_measures_the_toe_strip(db: MotionDatabase) -> None:
    """Feet down on their toes alone (``part: "toe"``) or their heels: the schedule marks
    them and the check's support polygon shrinks to the toe or heel strips (the strips'
    geometry: ``tests/test_toe_contacts.py``), so the centre of pressure's margin can
    only fall, and falls on one side at least: it cannot lie within 0.1 mm of both the
    toes' front edge and the heels' back edge."""
    motion, _ = standing(db)
    body = build_body(motion.skeleton, db.get("13_11").convention, 70.0)
    flat = JobSpec.model_validate(standing_spec(motion))
    margins = [check_motion(motion, flat, body, db=db).validity.cop_margin_m]
    for part in ("toe", "heel"):
        on_part = [{"limb": "left_foot", "part": part}, {"limb": "right_foot", "part": part}]
        spec = JobSpec.model_validate(
            standing_spec(
                motion, phases=[{"contacts": on_part, "duration": motion.num_frames / FPS}]
            )
        )
        schedule = spec_schedule(spec, motion.num_frames, motion.frame_time)
        assert schedule.parts is not None and bool((schedule.parts == PART_CODES[part]).all())
        margins.append(check_motion(motion, spec, body, db=db).validity.cop_margin_m)
    assert spec_schedule(flat, motion.num_frames, motion.frame_time).parts is None
    assert all(math.isfinite(m) for m in margins)
    assert margins[1] <= margins[0] + 1e-12 and margins[2] <= margins[0] + 1e-12
    assert min(margins[1], margins[2]) < margins[0] - 1e-4


def _sink(values: np.ndarray, motion: Motion) -> None:
    values[:, motion.skeleton.position_channel_indices(0)["Y"]] -= 0.05


def _slide(values: np.ndarray, motion: Motion) -> None:
    values[:, motion.skeleton.position_channel_indices(0)["X"]] += np.linspace(
        0.0, 0.1, len(values)
    )


def _wave_arm(values: np.ndarray, motion: Motion) -> None:
    elbow = motion.skeleton.rotation_channel_indices(motion.skeleton.index("lForeArm"))
    t = np.arange(len(values)) / FPS
    values[:, elbow[0]] += 0.6 * np.sin(2 * math.pi * 10.0 * t)


@pytest.mark.parametrize(
    ("change", "metric", "expected"),
    [(_sink, "ground penetration", 50.0), (_slide, "foot sliding", 100.0)],
)
def test_c_a_broken_motion_fails_and_names_the_metric(
    cli_env: None, db: MotionDatabase, tmp_path: Path, change, metric: str, expected: float
) -> None:
    motion, _ = standing(db)
    values = np.array(motion.channels)
    change(values, motion)
    broken = motion.replace(channels=values)
    code, output, report = check(*write_case(tmp_path, broken, standing_spec(broken)), "--json")
    assert code == 1, output
    assert report is not None
    assert failing(report) == [metric]  # nothing else breaks
    assert row(report, metric) == pytest.approx(expected, abs=1.0)
    code, output, _ = check(*write_case(tmp_path, broken, standing_spec(broken)))
    assert code == 1
    for name in (metric, "flight residual torque", "COP margin", "torque-limit excess", "FAIL"):
        assert name in output


def test_c_a_body_through_the_floor_breaks_the_body_clearance(
    cli_env: None, db: MotionDatabase, tmp_path: Path
) -> None:
    motion, _ = standing(db)
    _, _, upright = check(*write_case(tmp_path, motion, standing_spec(motion)), "--json")
    values = np.array(motion.channels)
    values[:, motion.skeleton.position_channel_indices(0)["Y"]] -= 1.0
    sunk = motion.replace(channels=values)
    code, _, report = check(*write_case(tmp_path, sunk, standing_spec(sunk)), "--json")
    assert code == 1 and upright is not None and report is not None
    assert row(upright, "body clearance") > 30.0  # knees and hands well above the floor
    assert row(report, "body clearance") == pytest.approx(row(upright, "body clearance") - 100.0)
    assert "body clearance" in failing(report)


def test_c_a_fast_arm_wave_breaks_the_torque_limit(
    cli_env: None, db: MotionDatabase, tmp_path: Path
) -> None:
    motion, _ = standing(db)
    values = np.array(motion.channels)
    _wave_arm(values, motion)
    waving = motion.replace(channels=values)
    code, output, report = check(*write_case(tmp_path, waving, standing_spec(waving)), "--json")
    assert code == 1, output
    assert report is not None
    assert "torque-limit excess (lShldr)" in failing(report)
    assert report.torque.role == "shoulder" and report.torque.torque_nm > 90.0
    assert any("shoulder" in text for text in report.failures)


def test_c_an_end_pose_off_by_60_degrees_on_one_channel(
    cli_env: None, db: MotionDatabase, tmp_path: Path
) -> None:
    motion, pose = standing(db)
    target = pose.copy()
    target[motion.skeleton.rotation_channel_indices(motion.skeleton.index("rShin"))[1]] += 1.0
    off = motion.replace(channels=target[None])
    spec = standing_spec(motion, end_pose={"channels": pose_channels(off, 0)})
    code, output, report = check(*write_case(tmp_path, motion, spec), "--json")
    assert code == 1, output
    assert report is not None and failing(report) == ["end pose error"]
    # One of the 63 angles of the basis's angle vector off by 1 rad: RMS 57.3/sqrt(63).
    assert row(report, "end pose error") == pytest.approx(math.degrees(1.0) / math.sqrt(63))


# -- (d) bad inputs ---------------------------------------------------------------------


def _bad_cases(motion: Motion, other: Motion) -> list[tuple[str, Motion, object, list[str], str]]:
    good = standing_spec(motion)
    phases = good["phases"]
    return [
        ("not json", motion, "{phases: [", [], "Invalid JSON"),
        (
            "negative duration",
            motion,
            {**good, "phases": [{**phases[0], "duration": -1.0}]},
            [],
            "phases.0.duration",
        ),
        ("unknown character", motion, {**good, "character": {"clip": "99_99"}}, [], "99_99"),
        ("other skeleton", other, good, [], "does not have the skeleton"),
        (
            "duration mismatch",
            motion,
            {**good, "phases": [{**phases[0], "duration": 3.0}]},
            [],
            "add up to 3.0000 s",
        ),
        (
            "free duration",
            motion,
            {**good, "phases": [{"contacts": phases[0]["contacts"]}]},
            [],
            "no fixed duration",
        ),
        (
            "short pose",
            motion,
            {**good, "start_pose": {"channels": [0.0, 1.0]}},
            [],
            "start_pose.channels has 2 values",
        ),
        (
            "pose past the clip",
            motion,
            {**good, "end_pose": {"clip": "13_11", "frame": 10**6}},
            [],
            "past the end",
        ),
        ("cutoff above Nyquist", motion, good, ["--cutoff-hz", "80"], "half the frame rate"),
        ("zero length unit", motion, good, ["--length-unit", "0"], "--length-unit must be"),
    ]


def test_d_bad_inputs_exit_2_with_a_clear_message(
    cli_env: None, db: MotionDatabase, tmp_path: Path
) -> None:
    motion, _ = standing(db)
    other = sketch_clip(db.load("16_01")).motion.slice_frames(0, STAND_FRAMES)
    for name, bvh_motion, spec, extra, says in _bad_cases(motion, other):
        folder = tmp_path / name.replace(" ", "_")
        folder.mkdir()
        args = write_case(folder, bvh_motion.replace(frame_time=1 / FPS), spec)
        result = runner.invoke(app, ["check", *args, *extra])
        assert result.exit_code == 2, (name, result.output)
        assert says in result.output, (name, result.output)
    bvh, _, spec_file = args
    missing = runner.invoke(app, ["check", str(tmp_path / "none.bvh"), "--spec", spec_file])
    assert missing.exit_code == 2 and "no BVH file" in missing.output
    no_spec = runner.invoke(app, ["check", bvh, "--spec", str(tmp_path / "none.json")])
    assert no_spec.exit_code == 2 and "cannot read the spec" in no_spec.output


# -- (e) the torque-limit table ---------------------------------------------------------


@pytest.mark.parametrize("convention", sorted(BODY_LAYOUTS))
def test_e_every_segment_joint_but_the_root_has_a_limit(convention: str) -> None:
    layout = BODY_LAYOUTS[convention]
    root = layout[0].joint  # the lower trunk rides on the root
    assert layout[0].kind == "lower_trunk"
    assert {s.joint for s in layout} - {root} == set(JOINT_ROLES[convention])
    assert set(JOINT_ROLES[convention].values()) <= set(MAX_TORQUE)


@pytest.mark.parametrize("clip", ["13_11", "16_01", "91_46"])
def test_e_limits_cover_every_joint_with_mass(db: MotionDatabase, clip: str) -> None:
    record = db.get(clip)
    skeleton = db.load(clip).skeleton
    body = build_body(skeleton, record.convention, 70.0)
    limits = torque_limits(skeleton, record.convention, 70.0)
    assert set(limits.joints) == {j for j in range(1, skeleton.num_joints) if body.mass[j] > 0}
    heavy = torque_limits(skeleton, record.convention, 105.0)
    np.testing.assert_allclose(heavy.limits, 1.5 * limits.limits)


# -- the pieces -------------------------------------------------------------------------


def test_phases_cover_half_open_intervals_at_the_frames() -> None:
    both = [{"limb": "left_foot"}, {"limb": "right_foot"}]
    spec = JobSpec.model_validate(
        {
            "character": {"clip": "13_11"},
            "basis": {"clips": ["13_13"]},
            # Durations as spec-from-clip writes them: frame counts / 120, 6 decimals.
            "phases": [
                {"contacts": both, "duration": round(61 / 120, 6)},
                {"contacts": [], "duration": round(29 / 120, 6)},
                {"contacts": [{"limb": "left_foot"}], "duration": round(30 / 120, 6)},
            ],
            "start_pose": {"clip": "13_11", "frame": 0},
            "end_pose": {"clip": "13_11", "frame": 1},
        }
    )
    down = spec_schedule(spec, 120, 1 / 120).down
    assert down[:61].all() and not down[61:90].any()
    assert down[90:, 0].all() and not down[90:, 1].any()
    with pytest.raises(ValueError, match="add up to"):
        spec_schedule(spec, 100, 1 / 120)


def test_equal_rotations_have_no_pose_error(db: MotionDatabase) -> None:
    motion = sketch_clip(db.load("13_11")).motion
    pose = motion.channels[200]
    skeleton = motion.skeleton
    other = pose.copy()
    for j in range(skeleton.num_joints):
        idx = list(skeleton.rotation_channel_indices(j))
        if len(idx) == 3:  # the equivalent triple, shifted by a turn
            alternative = euler_alternative(torch.tensor(pose[idx]), skeleton.rotation_order(j))
            other[idx] = alternative.numpy() + 2 * math.pi
    assert np.abs(other - pose)[skeleton.is_rotation_channel].max() > 1.0
    assert pose_error_deg(other, pose, skeleton) < 1e-9


@pytest.fixture(scope="module")
def landing(db: MotionDatabase):
    """16_01 (cmu-asf-bvh, with toes) filtered, its own contacts, inverse dynamics."""
    sketch = sketch_clip(db.load("16_01"))
    phases = [(p.start, p.stop, p.left != "none", p.right != "none") for p in sketch.phases]
    schedule = ContactSchedule.from_phases(phases, sketch.motion.num_frames)
    body = build_body(sketch.motion.skeleton, "cmu-asf-bvh")
    q, qd, qdd = frame_derivatives(sketch.motion, 6.0)
    return body, schedule, q, qd, qdd, inverse_dynamics(body, q, qd, qdd)


def test_the_ground_reaction_leaves_no_residual_at_the_root_in_stance(landing) -> None:
    body, schedule, *_, result = landing
    joints = tuple(sorted(dynamics_layout(body).joints))
    torques = torques_with_ground(body, result, ground_wrenches(body, result, schedule), joints)
    stance = torch.tensor(schedule.down.any(-1))
    before = result.root_torque[stance].norm(dim=-1).max()
    assert float(before) > 50.0
    assert float(torques[stance, joints.index(0)].norm(dim=-1).max()) < 1e-9 * float(before)


def test_joint_torques_equal_inverse_dynamics_with_external_ground_forces(landing) -> None:
    """Against the engine's own external-force path: the foot's force at its centre of
    pressure, the free moment as a couple of two point forces 10 cm apart."""
    body, schedule, q, qd, qdd, result = landing
    wrenches = ground_wrenches(body, result, schedule)
    joints, points, forces = [], [], []
    for side, foot in enumerate(foot_geometry(body.skeleton)):
        cop, force = wrenches.cop[:, side], wrenches.force[:, side]
        arm = torch.zeros_like(cop)
        arm[:, 0] = 0.1
        couple = torch.zeros_like(force)
        couple[:, 2] = -wrenches.moment[:, side] / 0.1  # (0.1, 0, 0) x (0, 0, f) = (0, -0.1 f, 0)
        joints += [foot.joint] * 3
        points += [cop, cop + arm, cop]
        forces += [force, couple, -couple]
    external = ExternalForces(tuple(joints), torch.stack(points, 1), torch.stack(forces, 1))
    reference = inverse_dynamics(body, q, qd, qdd, external=external)
    limited = torque_limits(body.skeleton, "cmu-asf-bvh", body.total_mass).joints
    ours = torques_with_ground(body, result, wrenches, limited)
    scale = float(ours.norm(dim=-1).max())
    assert (
        float((reference.joint_torque[:, list(limited)] - ours).norm(dim=-1).max()) < 1e-9 * scale
    )


def test_a_rigid_body_in_free_fall_needs_no_joint_torque(db: MotionDatabase) -> None:
    motion = sketch_clip(db.load("13_11")).motion
    t = np.arange(40) / FPS
    values = np.repeat(motion.channels[STAND_FRAME][None], 40, axis=0)
    values[:, motion.skeleton.position_channel_indices(0)["Y"]] += 1.0 + 0.5 * GRAVITY[1] * t * t
    falling = motion.replace(channels=values, frame_time=1 / FPS)
    body = build_body(falling.skeleton, "cgspeed-daz")
    schedule = ContactSchedule(np.zeros((40, 2), dtype=bool))
    q, qd, qdd = frame_derivatives(falling)
    result = inverse_dynamics(body, q, qd, qdd)
    joints = torque_limits(body.skeleton, "cgspeed-daz", 70.0).joints
    torques = torques_with_ground(body, result, ground_wrenches(body, result, schedule), joints)
    assert float(torques.norm(dim=-1).max()) < 1e-8
