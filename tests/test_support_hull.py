"""The support polygon of the feet down (the convex hull of their soles) and the centre
of pressure's margins inside it, against SciPy's convex hull (Qhull)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial import ConvexHull

from solver.ground import hull_margins, split_ground_wrench, support_hull, support_points


def qhull_margin(points: np.ndarray, query: np.ndarray) -> float:
    """Signed distance of ``query (2,)`` inside the hull of ``points (P, 2)``: Qhull's
    facets are unit normals with ``n.x + offset <= 0`` inside."""
    equations = ConvexHull(points).equations
    return float(-(equations[:, :2] @ query + equations[:, 2]).max())


def random_feet(rng: np.random.Generator) -> np.ndarray:
    """Two convex soles ``(2, 4, 3)``: rotated, placed rectangles on the ground."""
    feet = []
    for _ in range(2):
        length, breadth = rng.uniform(0.2, 0.3), rng.uniform(0.07, 0.11)
        corners = np.array([[0, 0], [breadth, 0], [breadth, length], [0, length]], float)
        angle = rng.uniform(-np.pi, np.pi)
        turn = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
        xz = corners @ turn.T + rng.uniform(-0.4, 0.4, size=2)
        feet.append(np.stack([xz[:, 0], np.zeros(4), xz[:, 1]], axis=-1))
    return np.stack(feet)


@pytest.mark.parametrize("down", [(True, True), (True, False), (False, True)])
def test_margins_inside_the_hull_equal_qhulls(down: tuple[bool, bool]) -> None:
    """Many stances batched: the smallest margin over the hull's edges, divided by the
    normal force, is the centre of pressure's signed distance inside the hull of the
    feet down, inside and outside it."""
    rng = np.random.default_rng(7)
    samples = 64
    feet = np.stack([random_feet(rng) for _ in range(samples)])  # (S, 2, 4, 3)
    used_centre = feet[:, np.array(down)].reshape(samples, -1, 3).mean(1)[:, [0, 2]]
    cop = used_centre + rng.uniform(-0.2, 0.2, size=(samples, 2))
    normal = rng.uniform(0.1, 2.0, size=samples)
    mask = torch.tensor(down).expand(samples, 2)
    points, valid = support_points(torch.tensor(feet), mask)
    hull = support_hull(points, valid)
    margins = hull_margins(hull, torch.tensor(normal[:, None] * cop), torch.tensor(normal))
    got = torch.where(hull.on_hull, margins, torch.inf).min(-1).values / torch.tensor(normal)
    for s in range(samples):
        used = feet[s][np.array(down)].reshape(-1, 3)[:, [0, 2]]
        assert float(got[s]) == pytest.approx(qhull_margin(used, cop[s]), abs=1e-12)
    assert bool((got > 0).any()) and bool((got < 0).any())


def test_a_body_over_one_foot_of_two_is_supported_though_the_split_is_not() -> None:
    """Both feet down, the centre of mass between them and the centre of pressure under
    the left foot (the body shifting its weight onto it): the ground can supply this,
    and the hull says so, while the Ko-Badler split gives each foot half the load with
    the same offset and puts the right foot's centre of pressure outside its sole."""
    sole = np.array([[-0.05, 0, -0.05], [0.05, 0, -0.05], [0.05, 0, 0.2], [-0.05, 0, 0.2]])
    shift = np.array([0.15, 0.0, 0.0])
    feet = np.stack([sole + shift, sole - shift])  # left at +x, right at -x
    corners = torch.tensor(feet)
    centres = corners.mean(-2)
    com = torch.tensor([0.0, 0.9, 0.075], dtype=torch.float64)
    weight = 700.0
    force = torch.tensor([0.0, weight, 0.0], dtype=torch.float64)
    cop = torch.tensor([0.15, 0.0, 0.075], dtype=torch.float64)  # under the left sole
    torque = torch.linalg.cross(cop - com, force)  # about the centre of mass
    down = torch.tensor([True, True])
    split = split_ground_wrench(force, torque, com, com, centres, down)
    right_sole = feet[1][:, [0, 2]]
    right_cop = split.cop[1, [0, 2]].numpy()
    assert qhull_margin(right_sole, right_cop) < -0.05
    points, valid = support_points(corners, down)
    hull = support_hull(points, valid)
    moment = (split.force[:, 1, None] * split.cop[:, [0, 2]]).sum(0)
    margins = hull_margins(hull, moment, split.force[:, 1].sum())
    inside = float(margins[hull.on_hull].min()) / weight
    assert inside == pytest.approx(qhull_margin(points.numpy(), cop[[0, 2]].numpy()), abs=1e-12)
    assert inside > 0.04


def test_the_margins_are_linear_in_the_wrench_and_carry_its_gradient() -> None:
    """Scaling the wrench scales the margins (finite as the force vanishes), and their
    gradient in the first moment is the edges' inward normals (the hull's choice of
    edges carries none)."""
    rng = np.random.default_rng(3)
    feet = torch.tensor(random_feet(rng))
    points, valid = support_points(feet, torch.tensor([True, True]))
    hull = support_hull(points, valid)
    moment = torch.tensor([0.03, 0.02], dtype=torch.float64, requires_grad=True)
    normal = torch.tensor(0.8, dtype=torch.float64)
    margins = hull_margins(hull, moment, normal)
    torch.testing.assert_close(hull_margins(hull, 0.0 * moment, 0.0 * normal), 0.0 * margins)
    torch.testing.assert_close(hull_margins(hull, 3.0 * moment, 3.0 * normal), 3.0 * margins)
    edge = hull.edge[hull.on_hull]
    inward = hull.orientation[hull.on_hull, None] * torch.stack((-edge[:, 1], edge[:, 0]), -1)
    (grad,) = torch.autograd.grad(margins[hull.on_hull].sum(), moment)
    torch.testing.assert_close(grad, (inward / edge.norm(dim=-1, keepdim=True)).sum(0))
