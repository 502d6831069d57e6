"""Validity metrics: exact on constructed motions, plausible on captured ones."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from solver import validity
from solver.body import build_body
from solver.database import MotionDatabase
from solver.dynamics import GRAVITY, center_of_mass
from solver.rotation import matrix_to_euler
from solver.sketch import sketch_clip
from solver.validity import (
    ContactSchedule,
    ValidityThresholds,
    frame_relative_motion,
    validity_metrics,
)

JUMPS = ["13_11", "13_13", "13_39", "16_01", "91_46", "91_51"]


@pytest.fixture(scope="module")
def db(mocap_dir, tmp_path_factory) -> MotionDatabase:
    return MotionDatabase(mocap_dir, cache_dir=tmp_path_factory.mktemp("cache"))


def frozen_pose_motion(db: MotionDatabase, clip: str, frames: int, root_y):
    """One pose of a clip held rigid while the root follows ``root_y(t)``."""
    sketch = sketch_clip(db.load(clip))
    motion = sketch.motion
    dt = 1.0 / 120.0
    t = np.arange(frames) * dt
    values = np.repeat(motion.channels[:1], frames, axis=0)
    y = motion.skeleton.position_channel_indices(0)["Y"]
    values[:, y] = values[0, y] + root_y(t)
    return motion.replace(channels=values, frame_time=dt), sketch


def test_a_rigid_body_in_free_fall_is_valid_in_flight(db: MotionDatabase) -> None:
    g = -GRAVITY[1]
    motion, _ = frozen_pose_motion(db, "13_11", 60, lambda t: 2.0 * t - 0.5 * g * t * t)
    body = build_body(motion.skeleton, "cgspeed-daz")
    report = validity_metrics(motion, body, ContactSchedule(np.zeros((60, 2), dtype=bool)))
    assert report.flight_force_pct < 1e-6
    assert report.flight_torque_pct < 1e-6


def test_a_ballistic_centre_of_mass_reads_no_flight_force_at_30_fps(db: MotionDatabase) -> None:
    """Legs and arms swung at 1.5 Hz through 0.8 rad while the root moves so that the
    centre of mass follows a parabola exactly, at 30 fps: the centre of mass's own
    differences read no residual force, where the segments' accelerations from the
    rotation matrices' differences (the inverse dynamics' root force) read several
    percent of body weight."""
    motion, _ = frozen_pose_motion(db, "13_11", 31, lambda t: 0.0 * t)
    skeleton = motion.skeleton
    dt = 1.0 / 30.0
    t = np.arange(motion.num_frames) * dt
    channels = motion.channels.copy()
    swing = 0.8 * np.sin(2 * np.pi * 1.5 * t)
    for name, sign in (("lThigh", 1), ("rThigh", -1), ("lShldr", -1), ("rShldr", 1)):
        index = list(skeleton.rotation_channel_indices(skeleton.index(name)))
        order = skeleton.rotation_order(skeleton.index(name))
        R = Rotation.from_rotvec(np.outer(sign * swing, [1.0, 0.0, 0.0])).as_matrix()
        base = Rotation.from_euler(order, channels[0, index]).as_matrix()
        channels[:, index] = matrix_to_euler(torch.tensor(base @ R), order).numpy()
    body = build_body(skeleton, "cgspeed-daz")
    axes = skeleton.position_channel_indices(0)
    position = [axes["X"], axes["Y"], axes["Z"]]
    channels[:, position] = 0.0
    offset = center_of_mass(body, torch.tensor(channels)).numpy()
    g = -GRAVITY[1]
    parabola = np.stack([0.5 + 1.2 * t, 1.0 + 2.5 * t - 0.5 * g * t * t, 3.0 * t], 1)
    channels[:, position] = parabola - offset
    flight = motion.replace(channels=channels, frame_time=dt)
    schedule = ContactSchedule(np.zeros((flight.num_frames, 2), dtype=bool))
    assert validity_metrics(flight, body, schedule).flight_force_pct < 1e-6
    root_force = validity.frame_inverse_dynamics(body, flight).root_force[2:-2]
    assert float(root_force.norm(dim=-1).max()) / (body.total_mass * g) > 0.01


def test_a_pose_hovering_in_the_air_is_not(db: MotionDatabase) -> None:
    motion, _ = frozen_pose_motion(db, "13_11", 60, lambda t: 0.0 * t)
    body = build_body(motion.skeleton, "cgspeed-daz")
    report = validity_metrics(motion, body, ContactSchedule(np.zeros((60, 2), dtype=bool)))
    assert report.flight_force_pct == pytest.approx(100.0)
    assert report.failures(ValidityThresholds())


def test_standing_still_needs_no_friction_and_does_not_slide(db: MotionDatabase) -> None:
    motion, _ = frozen_pose_motion(db, "13_11", 40, lambda t: 0.0 * t)
    body = build_body(motion.skeleton, "cgspeed-daz")
    report = validity_metrics(motion, body, ContactSchedule(np.ones((40, 2), dtype=bool)))
    assert report.friction_ratio < 1e-9
    assert report.pulling_frames == 0
    assert report.sliding_mm < 1e-9
    assert np.isnan(report.flight_force_pct)


@pytest.mark.parametrize("clip", JUMPS)
def test_captured_jumps_are_nearly_valid(db: MotionDatabase, clip: str) -> None:
    """Real jumps, filtered at 6 Hz before differentiating: the ground never has to pull,
    friction stays under 1, and the mid-flight angular momentum drifts by less than 12%
    of body weight x 1 m (the residual force is larger: de Leva's mass distribution on a
    retargeted figure and marker noise leave 12-37% peaks, measured)."""
    sketch = sketch_clip(db.load(clip))
    phases = [(p.start, p.stop, p.left != "none", p.right != "none") for p in sketch.phases]
    schedule = ContactSchedule.from_phases(phases, sketch.motion.num_frames)
    body = build_body(sketch.motion.skeleton, db.get(clip).convention)
    report = validity_metrics(sketch.motion, body, schedule, cutoff_hz=6.0, guard_s=0.1)
    assert report.pulling_frames == 0
    assert report.friction_ratio < 1.0
    assert report.flight_torque_pct < 12.0
    assert report.flight_force_pct < 40.0


def test_schedule_shape_is_checked(db: MotionDatabase) -> None:
    motion, _ = frozen_pose_motion(db, "13_11", 10, lambda t: 0.0 * t)
    body = build_body(motion.skeleton, "cgspeed-daz")
    with pytest.raises(ValueError, match=r"schedule\.down"):
        validity_metrics(motion, body, ContactSchedule(np.zeros((3, 2), dtype=bool)))


def push_off_motion(db: MotionDatabase, kick: float):
    """A rigid pose pushed up at 1 g for 20.5 frames, then ballistic with its take-off
    velocity plus ``kick`` m/s: the acceleration jumps at the change of contact, the
    velocity by ``kick``."""
    g = -GRAVITY[1]
    dt = 1.0 / 120.0
    t0 = 20.5 * dt

    def root_y(t):
        stance = 0.5 * g * t * t
        tau = t - t0
        flight = 0.5 * g * t0 * t0 + (g * t0 + kick) * tau - 0.5 * g * tau * tau
        return np.where(t < t0, stance, flight)

    motion, _ = frozen_pose_motion(db, "13_11", 60, root_y)
    down = np.zeros((60, 2), dtype=bool)
    down[:21] = True
    return motion, ContactSchedule(down, change_times=(t0,))


def test_a_push_off_is_valid_on_both_sides_of_the_lift_off(db: MotionDatabase) -> None:
    """The frames whose acceleration's stencil spans the lift-off are left out: they
    would read part of the push-off as a flight residual of up to 100%."""
    motion, schedule = push_off_motion(db, kick=0.0)
    body = build_body(motion.skeleton, "cgspeed-daz")
    report = validity_metrics(motion, body, schedule)
    assert report.flight_force_pct < 1e-6
    assert report.velocity_jump_mps < 1e-9
    assert report.pulling_frames == 0
    assert report.friction_ratio < 1e-9
    assert not report.failures(ValidityThresholds(penetration_mm=1e9))
    assert list(np.flatnonzero(schedule.spanning())) == [19, 20, 21, 22]


def test_a_sharp_landing_without_an_impulse_reads_no_velocity_jump(
    db: MotionDatabase, monkeypatch: pytest.MonkeyPatch
) -> None:
    """After touchdown the centre of mass decelerates with a jerk of 4000 m/s^3 (a
    landing's onset) but its velocity is continuous: the four-frame one-sided
    differences are exact on cubics and read no jump, where three frames, extrapolated
    half a frame to the instant of the change, read 0.27 m/s at 120 fps."""
    g = -GRAVITY[1]
    dt = 1.0 / 120.0
    t0 = 30.5 * dt
    jerk = 4000.0

    def root_y(t):
        fall = 1.5 - 0.5 * g * t * t
        tau = np.maximum(t - t0, 0.0)
        return fall + jerk * tau**3 / 6.0

    motion, _ = frozen_pose_motion(db, "13_11", 60, root_y)
    down = np.zeros((60, 2), dtype=bool)
    down[31:] = True
    body = build_body(motion.skeleton, "cgspeed-daz")
    schedule = ContactSchedule(down, change_times=(t0,))
    assert validity_metrics(motion, body, schedule).velocity_jump_mps < 1e-9
    monkeypatch.setattr(validity, "JUMP_FRAMES", 3)
    three = validity_metrics(motion, body, schedule).velocity_jump_mps
    assert three == pytest.approx(0.266, abs=1e-3)  # a failure at the 0.1 m/s limit


def test_an_impulse_at_lift_off_is_measured(db: MotionDatabase) -> None:
    motion, schedule = push_off_motion(db, kick=0.3)
    body = build_body(motion.skeleton, "cgspeed-daz")
    report = validity_metrics(motion, body, schedule)
    assert report.velocity_jump_mps == pytest.approx(0.3, abs=1e-9)
    assert report.flight_force_pct < 1e-6
    assert any("impulse" in text for text in report.failures(ValidityThresholds()))
    # without the instant of the change, halfway between the frames: the same here
    halfway = validity_metrics(motion, body, ContactSchedule(schedule.down))
    assert halfway.velocity_jump_mps == pytest.approx(0.3, abs=1e-9)


@pytest.mark.parametrize(("cutoff_hz", "tolerance"), [(None, 1e-4), (10.0, 5e-3)])
def test_frame_rates_pass_the_hips_gimbal_lock(
    db: MotionDatabase, cutoff_hz: float | None, tolerance: float
) -> None:
    """A thigh spun at a constant rate through its ZXY gimbal lock (flexed to -90 deg),
    written as the file's Euler angles: the rates from the frames' rotation matrices are
    that constant rate and no angular acceleration, filtered or not, and the rotations
    stay rotations."""
    motion, _ = frozen_pose_motion(db, "13_11", 121, lambda t: 0.0 * t)
    skeleton = motion.skeleton
    hip = skeleton.index("lThigh")
    assert skeleton.rotation_order(hip) == "ZXY"
    t = np.arange(motion.num_frames) * motion.frame_time - 0.5
    w = np.array([0.4, -0.3, 1.2])  # rad/s, in the pelvis frame
    R0 = Rotation.from_euler("ZXY", [0.1, -np.pi / 2, 0.2]).as_matrix()
    R = Rotation.from_rotvec(t[:, None] * w).as_matrix() @ R0
    channels = motion.channels.copy()
    index = list(skeleton.rotation_channel_indices(hip))
    channels[:, index] = matrix_to_euler(torch.tensor(R), "ZXY").numpy()
    relative = frame_relative_motion(motion.replace(channels=channels), cutoff_hz)
    row = relative.joints.index(hip)
    inside = slice(10, -10)  # the filter's and the one-sided differences' ends
    omega, alpha = relative.omega[inside, row].numpy(), relative.alpha[inside, row].numpy()
    np.testing.assert_allclose(omega, np.tile(w, (len(omega), 1)), atol=tolerance)
    np.testing.assert_allclose(alpha, 0.0, atol=20 * tolerance)
    rotation = relative.rotation[:, row]
    eye = torch.eye(3, dtype=rotation.dtype).expand_as(rotation)
    assert float((rotation @ rotation.transpose(-1, -2) - eye).abs().max()) < 1e-12
