"""Leg IK: contacts met exactly by forward kinematics, the swivel as the one free
parameter, recovered from poses, differentiable."""

from __future__ import annotations

import math

import pytest
import torch

from solver.database import MotionDatabase
from solver.ik import estimate_hinge_axis, leg_chain, leg_swivel, solve_leg
from solver.kinematics import forward_kinematics
from solver.rotation import matrix_to_euler

CLIPS = {"13_11": "lShin", "16_01": "ltibia", "91_46": "LeftKnee"}


@pytest.fixture(scope="module")
def db(mocap_dir, tmp_path_factory) -> MotionDatabase:
    return MotionDatabase(mocap_dir, cache_dir=tmp_path_factory.mktemp("cache"))


def with_rotations(skeleton, q: torch.Tensor, rotations: dict[int, torch.Tensor]) -> torch.Tensor:
    """``q`` with the given joints' local rotations written as their Euler channels."""
    q = q.clone()
    for joint, R in rotations.items():
        idx = list(skeleton.rotation_channel_indices(joint))
        q[..., idx] = matrix_to_euler(R, skeleton.rotation_order(joint))
    return q


def hinge_pose(db: MotionDatabase, clip: str, side: str):
    """A clip's frames with each knee replaced by a pure hinge rotation about the
    estimated axis, so that the leg is exactly a seven-DOF chain."""
    motion = db.load(clip)
    skeleton = motion.skeleton
    probe = leg_chain(skeleton, side)
    axis = estimate_hinge_axis([motion], probe.knee)
    chain = leg_chain(skeleton, side, knee_axis=axis)
    q = motion.channels_tensor()[::25]
    idx = list(skeleton.rotation_channel_indices(chain.knee))
    angle = torch.linspace(0.05, 1.4, q.shape[0], dtype=torch.float64)
    k = torch.tensor(axis, dtype=torch.float64)
    K = torch.tensor([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]], dtype=torch.float64)
    R = (
        torch.eye(3, dtype=torch.float64)
        + torch.sin(angle)[:, None, None] * K
        + (1 - torch.cos(angle))[:, None, None] * (K @ K)
    )
    q[:, idx] = matrix_to_euler(R, skeleton.rotation_order(chain.knee))
    return skeleton, chain, q


def leg_targets(skeleton, chain, q):
    pose = forward_kinematics(skeleton, q)
    parent = skeleton.parents[chain.hip]
    return (
        pose.position[:, chain.hip],
        pose.rotation[:, parent],
        pose.position[:, chain.knee],
        pose.position[:, chain.ankle],
        pose.rotation[:, chain.ankle],
    )


@pytest.mark.parametrize("clip", list(CLIPS))
@pytest.mark.parametrize("side", ["left", "right"])
def test_ik_reproduces_a_hinge_leg_pose(db: MotionDatabase, clip: str, side: str) -> None:
    skeleton, chain, q = hinge_pose(db, clip, side)
    hip, parent_R, knee, ankle, foot_R = leg_targets(skeleton, chain, q)
    swivel = leg_swivel(chain, hip, parent_R, knee, ankle)
    solution = solve_leg(chain, hip, parent_R, ankle, foot_R, swivel)
    assert float(solution.reach_violation.max()) == 0.0
    q_ik = with_rotations(
        skeleton,
        q,
        {chain.hip: solution.hip, chain.knee: solution.knee, chain.ankle: solution.ankle},
    )
    pose = forward_kinematics(skeleton, q_ik)
    assert torch.allclose(pose.position[:, chain.ankle], ankle, atol=1e-9)
    assert torch.allclose(pose.rotation[:, chain.ankle], foot_R, atol=1e-9)
    assert torch.allclose(pose.position[:, chain.knee], knee, atol=1e-7)


def test_swivel_turns_the_knee_about_the_hip_ankle_axis(db: MotionDatabase) -> None:
    skeleton, chain, q = hinge_pose(db, "13_11", "left")
    hip, parent_R, _, ankle, foot_R = (x[:1] for x in leg_targets(skeleton, chain, q))
    knees = []
    for swivel in torch.linspace(-0.8, 0.8, 5, dtype=torch.float64):
        s = solve_leg(chain, hip, parent_R, ankle, foot_R, swivel.reshape(1))
        pose = forward_kinematics(
            skeleton,
            with_rotations(
                skeleton, q[:1], {chain.hip: s.hip, chain.knee: s.knee, chain.ankle: s.ankle}
            ),
        )
        assert torch.allclose(pose.position[:, chain.ankle], ankle, atol=1e-9)
        knees.append(pose.position[0, chain.knee])
        recovered = leg_swivel(chain, hip, parent_R, pose.position[:, chain.knee], ankle)
        assert float(recovered) == pytest.approx(float(swivel), abs=1e-9)
    axis = (ankle - hip)[0] / (ankle - hip)[0].norm()
    heights = [float((k - hip[0]) @ axis) for k in knees]
    assert max(heights) - min(heights) < 1e-9  # the knee moves on a circle about the axis


def test_unreachable_target_reports_its_violation(db: MotionDatabase) -> None:
    skeleton, chain, q = hinge_pose(db, "13_11", "left")
    hip, parent_R, _, ankle, foot_R = (x[:1] for x in leg_targets(skeleton, chain, q))
    far = hip + (ankle - hip) * 3.0
    s = solve_leg(chain, hip, parent_R, far, foot_R, torch.zeros(1, dtype=torch.float64))
    expected = float((far - hip).norm()) - chain.reach
    assert float(s.reach_violation) == pytest.approx(expected)
    assert torch.isfinite(s.hip).all()


def test_hinge_axis_of_the_daz_figure_is_local_x(db: MotionDatabase) -> None:
    motion = db.load("13_11")
    axis = estimate_hinge_axis([motion], motion.skeleton.index("lShin"))
    assert axis[0] > 0.99


def test_ik_is_differentiable(db: MotionDatabase) -> None:
    skeleton, chain, q = hinge_pose(db, "16_01", "left")
    hip, parent_R, knee, ankle, foot_R = (x[:2] for x in leg_targets(skeleton, chain, q))
    swivel = leg_swivel(chain, hip, parent_R, knee, ankle)

    def angles(hip, ankle, swivel):
        s = solve_leg(chain, hip, parent_R, ankle, foot_R, swivel)
        return torch.cat((s.hip.flatten(1), s.knee.flatten(1), s.ankle.flatten(1)), -1)

    inputs = tuple(x.clone().requires_grad_(True) for x in (hip, ankle, swivel))
    assert torch.autograd.gradcheck(angles, inputs, eps=1e-6, atol=1e-6)


def test_snap_axis_keeps_tilted_hinges_and_snaps_near_ones() -> None:
    from solver.ik import snap_axis

    assert snap_axis((0.995, 0.0998, 0.0)) == (1.0, 0.0, 0.0)
    assert snap_axis((-0.02, -0.9998, 0.0)) == (0.0, -1.0, 0.0)
    tilted = (0.94, 0.34, 0.0)  # 20 degrees off X: the CMU tibia axis
    assert snap_axis(tilted) == tilted


def test_a_reach_limit_keeps_the_knee_bent_and_smooth(db: MotionDatabase) -> None:
    """With a limit the knee stays ``min_flexion`` from straight: targets well inside are
    met to within 0.02 softness, farther ones count as violation from ``4 softness``
    short of the limit, and the flexion's slope stays bounded through the limit."""
    from solver.ik import ReachLimit, knee_angle

    _, chain, _ = hinge_pose(db, "13_11", "left")
    limit = ReachLimit(min_flexion=math.radians(3.0), softness=1e-3)
    longest = chain.distance_at(limit.min_flexion)
    assert chain.distance_at(0.0) == pytest.approx(chain.reach)
    inside = torch.tensor([longest - 0.05, longest - 4e-3], dtype=torch.float64)
    exact, _ = knee_angle(chain, inside)
    limited, excess = knee_angle(chain, inside, limit)
    assert bool((excess <= 0).all())
    extended, _ = knee_angle(chain, torch.tensor(chain.reach, dtype=torch.float64))
    assert float((limited - exact).abs()[0]) < 1e-12
    # 0.02 mm of reach near 3 degrees of flexion is about 1e-3 rad
    assert float((limited - exact).abs()[1]) < 2e-3
    d = torch.linspace(longest - 0.01, chain.reach + 0.05, 400, dtype=torch.float64)
    d.requires_grad_(True)
    theta, violation = knee_angle(chain, d, limit)
    (slope,) = torch.autograd.grad(theta.sum(), d)
    assert float(slope.abs().max()) < 1e3
    flexion = (theta.detach() - extended).abs()
    # (the straight reference itself is 1.4e-6 rad off: acos is clamped at 1 - 1e-12)
    assert float(flexion.min()) > limit.min_flexion - 1e-5
    expected = d - (longest - 4e-3)
    assert torch.allclose(violation.detach(), expected.detach(), atol=1e-12)
