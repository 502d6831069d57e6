"""Obstacles (boxes on the ground): the signed distance against a projection reference,
its gradient, the yaw convention shared with the spec's footprint test, the legs'
points, the spec's validation, the ``obstacle`` constraint rows and the check."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from pydantic import ValidationError

from schemas.spec import JobSpec, Obstacle
from solver.body import build_body
from solver.check import check_motion
from solver.database import MotionDatabase
from solver.ground import foot_geometry
from solver.kinematics import forward_kinematics
from solver.obstacles import leg_points, obstacle_boxes, penetration, signed_distance
from solver.problem import build_problem
from solver.synthesis import StageEvaluator


def projection_distance(point: np.ndarray, obstacle: Obstacle) -> float:
    """Reference: the distance to the box by projecting onto it in its own frame (the
    nearest point of a box is the clamped point); inside, minus the distance to the
    nearest face."""
    angle = math.radians(obstacle.yaw_deg)
    c, s = math.cos(angle), math.sin(angle)
    world_from_box = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    centre = np.array([obstacle.center[0], 0.5 * obstacle.height, obstacle.center[1]])
    half = np.array([0.5 * obstacle.size[0], 0.5 * obstacle.height, 0.5 * obstacle.size[1]])
    local = world_from_box.T @ (point - centre)
    nearest = np.clip(local, -half, half)
    if np.any(nearest != local):
        return float(np.linalg.norm(local - nearest))
    return -float(np.min(half - np.abs(local)))


BOXES = [
    Obstacle(center=(0.3, 1.0), size=(0.6, 0.25), height=0.3),
    Obstacle(center=(-0.5, 0.2), size=(0.4, 1.2), height=0.15, yaw_deg=30.0),
]


def test_signed_distance_equals_the_projection_reference() -> None:
    rng = np.random.default_rng(0)
    points = rng.uniform([-1.5, -0.2, -0.8], [1.5, 0.8, 2.0], size=(400, 3))
    boxes = obstacle_boxes(BOXES)
    distance = signed_distance(torch.tensor(points), boxes)
    reference = np.array([[projection_distance(p, o) for o in BOXES] for p in points])
    np.testing.assert_allclose(distance.numpy(), reference, rtol=0, atol=1e-12)
    assert (reference < 0).any() and (reference > 0).any()


def test_the_gradient_is_a_unit_vector_outside_and_matches_differences() -> None:
    boxes = obstacle_boxes(BOXES[1:])
    points = torch.tensor(
        [[-0.5, 0.4, 0.2], [0.1, 0.05, 0.9], [-0.9, 0.3, -0.6], [-0.5, 0.1, 0.25]],
        dtype=torch.float64,
        requires_grad=True,
    )
    distance = signed_distance(points, boxes)[:, 0]
    (grad,) = torch.autograd.grad(distance.sum(), points)
    outside = distance.detach() > 0
    torch.testing.assert_close(
        grad[outside].norm(dim=-1), torch.ones(int(outside.sum()), dtype=torch.float64)
    )
    assert not outside.all()  # the last point is inside: the nearest face's normal
    h = 1e-6
    for axis in range(3):
        step = torch.zeros(3, dtype=torch.float64)
        step[axis] = h
        with torch.no_grad():
            central = (
                signed_distance(points + step, boxes) - signed_distance(points - step, boxes)
            )[:, 0] / (2 * h)
        torch.testing.assert_close(grad[:, axis], central, rtol=0, atol=1e-7)


def test_the_footprint_test_and_the_distance_share_the_yaw_convention() -> None:
    box = Obstacle(center=(0.0, 0.0), size=(1.0, 0.2), height=0.4, yaw_deg=90.0)
    # Turned by 90 degrees its long side runs along world z.
    assert box.covers(0.0, 0.45) and not box.covers(0.45, 0.0)
    boxes = obstacle_boxes([box])
    on_ground = torch.tensor([[0.0, 0.1, 0.45], [0.45, 0.1, 0.0]], dtype=torch.float64)
    distance = signed_distance(on_ground, boxes)[:, 0]
    assert float(distance[0]) < 0 < float(distance[1])
    torch.testing.assert_close(distance[1], torch.tensor(0.35, dtype=torch.float64))


def test_penetration_is_the_deepest_point_inside() -> None:
    boxes = obstacle_boxes(BOXES[:1])
    points = torch.tensor([[0.3, 0.25, 1.0], [0.3, 0.5, 1.0], [0.3, 0.1, 1.0]])
    assert float(penetration(points.double(), boxes)) == pytest.approx(0.1)
    assert float(penetration(points.double(), obstacle_boxes([]))) == 0.0


def test_leg_points_lie_on_the_shins_and_the_soles(db: MotionDatabase) -> None:
    motion = db.load("13_11")
    skeleton = motion.skeleton
    k = forward_kinematics(skeleton, torch.tensor(motion.channels[:5]))
    joints = tuple(range(skeleton.num_joints))
    feet = foot_geometry(skeleton)
    points = leg_points(skeleton, feet, joints, k.rotation, k.position)
    assert points.shape == (5, 12, 3)
    for side, foot in enumerate(feet):
        knee = k.position[:, skeleton.parents[foot.joint]]
        ankle = k.position[:, foot.joint]
        leg = points[:, 6 * side : 6 * side + 6]
        torch.testing.assert_close(leg[:, 0], knee)
        torch.testing.assert_close(leg[:, 3], ankle)
        torch.testing.assert_close(leg[:, 1], knee + (ankle - knee) / 3)
        torch.testing.assert_close(leg[:, 2], knee + 2 * (ankle - knee) / 3)
        R = k.rotation[:, foot.joint]
        heel = ankle + R @ torch.as_tensor(foot.heel)
        torch.testing.assert_close(leg[:, 4], heel)


def test_a_contact_target_on_an_obstacle_is_refused(jump_spec: JobSpec) -> None:
    target = jump_spec.phases[0].contacts[0].position
    assert target is not None
    box = Obstacle(center=target, size=(0.4, 0.4), height=0.2)
    data = jump_spec.model_dump(mode="json")
    data["obstacles"] = [box.model_dump(mode="json")]
    with pytest.raises(ValidationError, match=r"phases\[0\]\.contacts\[0\].*obstacles\[0\]"):
        JobSpec.model_validate(data)
    with pytest.raises(ValidationError, match="size"):
        Obstacle(center=(0, 0), size=(0.0, 1.0), height=0.2)


def with_box_under_the_flight(spec: JobSpec, height: float) -> JobSpec:
    """A box across the path between the first and the last stance's targets."""
    first = spec.phases[0].contacts[0].position
    last = spec.phases[-1].contacts[0].position
    assert first is not None and last is not None
    middle = (0.5 * (first[0] + last[0]), 0.5 * (first[1] + last[1]))
    box = Obstacle(center=middle, size=(1.0, 0.2), height=height)
    return spec.model_copy(update={"obstacles": [box]})


def test_the_obstacle_rows_are_the_clearance_less_each_leg_points_distance(
    db: MotionDatabase, jump_spec: JobSpec
) -> None:
    spec = with_box_under_the_flight(jump_spec, height=0.4)
    problem = build_problem(db, spec)
    x = problem.initial.clone()
    with torch.no_grad():
        _, dynamics, _, cons = StageEvaluator(problem, 1).evaluate(x)
    rows = cons.ineq[0, torch.tensor([f == "obstacle" for f in cons.ineq_families])]
    k = dynamics.kinematics
    points = leg_points(problem.skeleton, problem.feet, k.joints, k.rotation, k.origin)
    expected = spec.solver.obstacle_clearance_m - signed_distance(
        points, obstacle_boxes(spec.obstacles)
    )
    torch.testing.assert_close(rows, expected.flatten(), rtol=0, atol=1e-12)
    assert rows.numel() == problem.times.shape[0] * 12
    # The straight initial guess drags the feet through a 40 cm box.
    assert float(rows.max()) > 0.1
    far = spec.model_copy(
        update={"obstacles": [Obstacle(center=(5.0, 5.0), size=(0.3, 0.3), height=0.3)]}
    )
    with torch.no_grad():
        far_cons = StageEvaluator(build_problem(db, far), 1).evaluate(x)[3]
    far_rows = far_cons.ineq[0, torch.tensor([f == "obstacle" for f in far_cons.ineq_families])]
    assert float(far_rows.max()) < -3.0


def test_the_check_finds_a_leg_inside_an_obstacle(db: MotionDatabase, jump_spec: JobSpec) -> None:
    motion = db.load("13_11")
    body = build_body(motion.skeleton, db.get("13_11").convention, 70.0)
    spec = with_box_under_the_flight(jump_spec, height=0.8)
    clear = check_motion(motion, jump_spec, body, db=db)
    assert clear.validity.obstacle_penetration_mm == 0.0
    blocked = check_motion(motion, spec, body, db=db)
    # The captured jump was not made over this box: its feet pass through it.
    assert blocked.validity.obstacle_penetration_mm > 50.0
    assert any("inside an obstacle" in failure for failure in blocked.failures)
    assert any(row.metric == "obstacle penetration" for row in blocked.rows())
