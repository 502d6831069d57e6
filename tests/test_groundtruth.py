"""Ground-truth errors: identities that hold exactly (a motion against itself, a shifted
root, one joint turned about its first Euler axis) and the geodesic angle against SciPy."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from solver.body import Body, build_body
from solver.database import MotionDatabase
from solver.groundtruth import ground_truth_errors, rotation_angle
from solver.motion import Motion
from solver.sketch import sketch_clip

CLIP = "13_11"


@pytest.fixture(scope="module")
def clip(mocap_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Motion, Body]:
    db = MotionDatabase(mocap_dir, cache_dir=tmp_path_factory.mktemp("cache"))
    motion = sketch_clip(db.load(CLIP)).motion.slice_frames(0, 60)
    return motion, build_body(motion.skeleton, db.get(CLIP).convention, 70.0)


def test_rotation_angle_matches_scipy_magnitude_near_zero_and_pi() -> None:
    rng = np.random.default_rng(3)
    a = Rotation.random(200, random_state=rng)
    rotvec = Rotation.random(200, random_state=rng).as_rotvec()
    unit = rotvec / np.linalg.norm(rotvec, axis=1, keepdims=True)
    angles = np.concatenate([rng.uniform(0, math.pi, 190), [1e-9, 1e-5, math.pi - 1e-7] * 3, [0]])
    b = a * Rotation.from_rotvec(unit * angles[:, None])
    got = rotation_angle(torch.tensor(a.as_matrix()), torch.tensor(b.as_matrix())).numpy()
    expected = (a.inv() * b).magnitude()
    np.testing.assert_allclose(got, expected, atol=1e-8)


def test_a_clip_against_itself_has_no_error(clip: tuple[Motion, Body]) -> None:
    motion, body = clip
    errors = ground_truth_errors(motion, motion, body)
    assert errors.frames == motion.num_frames
    assert errors.joint_rmse_deg == pytest.approx(0.0, abs=1e-5)
    assert errors.root_rmse_deg == pytest.approx(0.0, abs=1e-5)
    assert errors.com_rmse_cm == pytest.approx(0.0, abs=1e-9)


def test_a_shifted_root_moves_the_com_by_the_shift_and_no_joint(clip: tuple[Motion, Body]) -> None:
    motion, body = clip
    values = np.array(motion.channels, copy=True)
    x = motion.skeleton.position_channel_indices(0)["X"]
    values[:, x] += 0.05
    errors = ground_truth_errors(motion.replace(channels=values), motion, body)
    assert errors.com_rmse_cm == pytest.approx(5.0, abs=1e-9)
    assert errors.com_max_cm == pytest.approx(5.0, abs=1e-9)
    assert errors.joint_rmse_deg == pytest.approx(0.0, abs=1e-5)


def test_one_joint_turned_by_theta_gives_theta_over_root_of_the_joint_count(
    clip: tuple[Motion, Body],
) -> None:
    # Adding theta to a joint's first Euler channel turns it by exactly theta
    # (R1^T R2 is a conjugate of a rotation by theta), whatever its other two angles.
    motion, body = clip
    skeleton = motion.skeleton
    rotating = [j for j in range(1, skeleton.num_joints) if skeleton.rotation_order(j)]
    joint = skeleton.names.index("lShldr") if "lShldr" in skeleton.names else rotating[5]
    theta = math.radians(12.0)
    values = np.array(motion.channels, copy=True)
    values[:, skeleton.rotation_channel_indices(joint)[0]] += theta
    errors = ground_truth_errors(motion.replace(channels=values), motion, body)
    assert errors.joint_rmse_deg == pytest.approx(12.0 / math.sqrt(len(rotating)), rel=1e-9)
    assert errors.root_rmse_deg == pytest.approx(0.0, abs=1e-5)
    assert errors.com_rmse_cm > 0.1  # an arm moved


def test_only_common_frames_compare_and_rates_must_agree(clip: tuple[Motion, Body]) -> None:
    motion, body = clip
    assert ground_truth_errors(motion.slice_frames(0, 20), motion, body).frames == 20
    with pytest.raises(ValueError, match="rate"):
        ground_truth_errors(motion.replace(frame_time=motion.frame_time * 2), motion, body)
