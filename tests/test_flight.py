"""The root's rotation in flight from conservation of angular momentum (solver.flight):
the exponential map against SciPy, the integrator against SciPy's solve_ivp on a free
rigid body and a gyrostat, the root-frame momentum against the body's world momentum,
and a jump's flight against its own inverse dynamics."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp
from scipy.spatial.transform import Rotation

from schemas.spec import BasisChoice, JobSpec
from solver.database import MotionDatabase
from solver.dynamics import RelativeMotion, body_kinematics, momentum
from solver.flight import conserved_rotations, root_frame_momentum, world_angular_momentum
from solver.objective import evaluate_dynamics
from solver.problem import Problem, build_problem, flight_nodes, stack_problems, trajectory
from solver.rotation import matrix_to_rotation_vector, rotation_vector_to_matrix
from solver.sketch import spec_from_clip
from solver.synthesis import StageEvaluator


def test_the_exponential_map_is_scipys_and_smooth_at_zero() -> None:
    generator = torch.Generator().manual_seed(3)
    v = torch.randn(50, 3, generator=generator, dtype=torch.float64) * 2.0
    R = rotation_vector_to_matrix(v)
    np.testing.assert_allclose(R.numpy(), Rotation.from_rotvec(v.numpy()).as_matrix(), atol=1e-14)
    zero = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    (grad,) = torch.autograd.grad(rotation_vector_to_matrix(zero)[2, 1], zero)
    # d R / d v at 0 is the cross-product matrix: R[2, 1] = v_x.
    np.testing.assert_allclose(grad.numpy(), [1.0, 0.0, 0.0], atol=1e-15)
    back = matrix_to_rotation_vector(R)
    inside = v.norm(dim=-1) < np.pi
    np.testing.assert_allclose(back[inside].numpy(), v[inside].numpy(), atol=1e-12)
    tiny = torch.tensor([1e-9, -2e-9, 3e-9], dtype=torch.float64)
    np.testing.assert_allclose(
        matrix_to_rotation_vector(rotation_vector_to_matrix(tiny)), tiny, rtol=1e-12, atol=1e-24
    )


def _reference_rotation(
    inertia: np.ndarray, own: np.ndarray, L: np.ndarray, R0: np.ndarray, times: np.ndarray
) -> np.ndarray:
    """SciPy's solution of R' = R [I^-1 (R^T L - h)]x, the flattened matrix as state."""
    inverse = np.linalg.inv(inertia)

    def rate(_: float, y: np.ndarray) -> np.ndarray:
        R = y.reshape(3, 3)
        w = inverse @ (R.T @ L - own)
        W = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
        return (R @ W).ravel()

    solved = solve_ivp(
        rate, (times[0], times[-1]), R0.ravel(), t_eval=times, rtol=1e-12, atol=1e-12
    )
    return solved.y.T.reshape(-1, 3, 3)


@pytest.mark.parametrize("own", [(0.0, 0.0, 0.0), (0.4, -1.1, 0.7)], ids=["free", "gyrostat"])
def test_a_tumbling_body_turns_as_scipy_integrates_it(own: tuple[float, float, float]) -> None:
    """A body of unequal principal moments spun at 9 rad/s near its unstable middle axis
    (a tennis racket's flip) for 1 s: at 60 samples per second the rotations are SciPy's
    to 1e-4 rad, and at 120 more than 12 times closer (the integrator is of fourth
    order)."""
    inertia = np.array([[1.2, 0.1, 0.0], [0.1, 2.6, 0.2], [0.0, 0.2, 3.9]])
    R0 = Rotation.from_euler("zxy", [0.3, -0.5, 1.0]).as_matrix()
    L = R0 @ (inertia @ np.array([0.1, 9.0, 0.4]) + np.array(own))
    errors = []
    for count in (61, 121):
        times = np.linspace(0.0, 1.0, count)
        expected = _reference_rotation(inertia, np.array(own), L, R0, times)
        R = conserved_rotations(
            torch.from_numpy(R0)[None],
            torch.from_numpy(L)[None],
            torch.from_numpy(inertia).expand(1, count, 3, 3),
            torch.tensor(own, dtype=torch.float64).expand(1, count, 3),
            torch.from_numpy(times)[None],
        )[0]
        difference = matrix_to_rotation_vector(
            R.transpose(-1, -2) @ torch.from_numpy(expected)
        ).numpy()
        errors.append(np.linalg.norm(difference, axis=-1).max())
    assert errors[0] < 1e-4 and errors[1] < errors[0] / 12
    # It did tumble: the body turned through more than a half turn.
    assert np.abs(Rotation.from_matrix(expected[-1] @ R0.T).magnitude()) > 1.0


def test_the_root_frame_momentum_adds_up_to_the_bodys_world_momentum(
    db: MotionDatabase, jump_spec: JobSpec
) -> None:
    """For random root rotations and angular velocities over a jump's joint motions,
    R (I R^T w + h) is the angular momentum of the whole body's world-frame kinematics."""
    problem = build_problem(db, jump_spec)
    motion = trajectory(problem, problem.initial)
    relative = motion.relative
    generator = torch.Generator().manual_seed(5)
    S = relative.rotation.shape[1]
    R_root = rotation_vector_to_matrix(
        torch.randn(1, S, 3, generator=generator, dtype=torch.float64)
    )
    w_root = torch.randn(1, S, 3, generator=generator, dtype=torch.float64) * 3.0
    root = relative.joints.index(0)
    full = RelativeMotion(
        relative.joints,
        relative.rotation.index_copy(2, torch.tensor([root]), R_root[:, :, None]),
        relative.omega.index_copy(2, torch.tensor([root]), w_root[:, :, None]),
        relative.alpha,
    )
    q = motion.q.detach()
    k = body_kinematics(problem.body, q, motion.qd.detach(), motion.qdd.detach(), full)
    expected = momentum(problem.body, k).angular
    inertia, own = root_frame_momentum(problem.body, relative)
    got = world_angular_momentum(R_root, w_root, inertia, own)
    torch.testing.assert_close(got, expected, rtol=1e-10, atol=1e-10)
    eigenvalues = torch.linalg.eigvalsh(inertia)
    assert bool((eigenvalues > 0).all())


@pytest.fixture(scope="module")
def jump(db: MotionDatabase, jump_spec: JobSpec):
    return build_problem(
        db,
        jump_spec.model_copy(
            update={"solver": jump_spec.solver.model_copy(update={"sample_fps": 60.0})}
        ),
    )


def _flight_torque_pct(problem, motion) -> torch.Tensor:
    dynamics = evaluate_dynamics(problem, motion)
    k = dynamics.kinematics
    com = momentum(problem.body, k).com
    about_com = dynamics.root_torque - torch.linalg.cross(
        com - k.origin[..., 0, :], dynamics.root_force, dim=-1
    )
    return about_com.norm(dim=-1) / (problem.body.total_mass * 9.81) * 100


def _airborne_run(db: MotionDatabase, fps: float) -> Problem:
    """CMU 09_02 from its first lift-off on, sketched at ``fps`` samples per second: it
    ends in the air, where nothing asks the flight's rotation to meet a stance's."""
    airborne = db.load("09_02").slice_frames(10)
    spec = spec_from_clip(airborne, db.get("09_02"), BasisChoice(clips=["09_01"]), "09_02")
    solver = spec.solver.model_copy(update={"sample_fps": fps, "control_points": 10})
    return build_problem(db, spec.model_copy(update={"solver": solver}))


def test_a_last_flight_keeps_its_lift_off_momentum_by_its_own_inverse_dynamics(
    db: MotionDatabase,
) -> None:
    """The run's last flight at its initial guess, at 60 and 120 samples per second: the
    inverse dynamics, which knows nothing of the integrator, finds a residual torque
    about the centre of mass that falls as the square of the step (the differences'
    order: 3.2 % of body weight x 1 m, then 0.83 %), where the splines' rotation keeps
    one of 24-26 %; the angular momentum of its kinematics drifts from its lift-off
    value the same way."""
    kept, free, drift = [], [], []
    for fps in (60.0, 120.0):
        problem = _airborne_run(db, fps)
        last = problem.flights - 1
        nodes, landed = flight_nodes(problem, last)
        assert not landed and nodes[-1] == problem.samples - 1
        with torch.no_grad():
            splined = trajectory(problem, problem.initial)
            conserved = trajectory(problem, problem.initial, conserve_momentum=True)
            k = evaluate_dynamics(problem, conserved).kinematics
        inside = torch.tensor(nodes[2:])  # the first flight sample's stencils reach back
        kept.append(float(_flight_torque_pct(problem, conserved)[0, inside].max()))
        free.append(float(_flight_torque_pct(problem, splined)[0, inside].max()))
        L = momentum(problem.body, k).angular[0]
        change = (L[inside] - L[nodes[0]]).norm(dim=-1).max() / L[nodes[0]].norm()
        drift.append(float(change))
        assert bool((conserved.spin_gap[0, last] == 0).all())
    assert kept[0] < 5.0 and kept[1] < kept[0] / 3.5 and kept[1] < 1.0
    assert free[1] > 3 * kept[1] and free[1] > free[0] / 2  # the splines' does not fall
    assert drift[1] < drift[0] / 3.5 and drift[1] < 0.05


def test_a_landing_meets_the_stance_rotation_and_asks_for_its_momentum(jump) -> None:
    """At the 13_11 jump's initial guess the flight's rotation reaches the stance's at
    touchdown whatever the mismatch (spread over the flight), stance samples keep their
    splines' rotation, and the momentum row is the stance's angular momentum at touchdown
    less that at lift-off, by the kinematics of the inverse dynamics."""
    problem = jump
    with torch.no_grad():
        splined = trajectory(problem, problem.initial)
        conserved = trajectory(problem, problem.initial, conserve_momentum=True)
    nodes, landed = flight_nodes(problem, 0)
    assert landed
    lift_off, touchdown = nodes[0], nodes[-1]
    assert float(conserved.spin_gap[0, 0, 0].norm()) > 0.1  # the guess does not spin right
    rotation = conserved.relative.rotation[0, :, conserved.relative.joints.index(0)]
    steps = matrix_to_rotation_vector(rotation[1:].transpose(-1, -2) @ rotation[:-1]).norm(dim=-1)
    flight_steps = steps[lift_off:touchdown]
    assert float(flight_steps.max()) < 3 * float(flight_steps.median())  # no jump at the end
    with torch.no_grad():
        k = evaluate_dynamics(problem, conserved).kinematics
    L = momentum(problem.body, k).angular[0]  # the stance's rates at lift-off and touchdown
    weight = problem.body.total_mass * 9.81
    torch.testing.assert_close(
        conserved.spin_gap[0, 0, 1], (L[touchdown] - L[lift_off]) / weight, rtol=0, atol=1e-12
    )
    torch.testing.assert_close(conserved.q[0, : lift_off + 1], splined.q[0, : lift_off + 1])
    torch.testing.assert_close(conserved.q[0, touchdown:], splined.q[0, touchdown:])
    moved = conserved.q[0, nodes[1:-1], 3:6] - splined.q[0, nodes[1:-1], 3:6]
    assert float(moved.abs().max()) > 1e-3


def test_the_conserved_flight_is_differentiable_and_batches(jump) -> None:
    """The touchdown rows' directional derivative is its central difference's, and a
    stack of two jobs gives each job's rows alone."""
    problem = jump
    generator = torch.Generator().manual_seed(11)
    direction = torch.randn(problem.initial.shape, generator=generator, dtype=torch.float64)
    x = problem.initial.clone().requires_grad_(True)
    gap = trajectory(problem, x, conserve_momentum=True).spin_gap.flatten()
    (derivative,) = torch.autograd.grad(gap, x, torch.ones_like(gap))
    step = 1e-6
    with torch.no_grad():
        plus = trajectory(problem, problem.initial + step * direction, conserve_momentum=True)
        minus = trajectory(problem, problem.initial - step * direction, conserve_momentum=True)
    numeric = float((plus.spin_gap - minus.spin_gap).sum()) / (2 * step)
    assert float((derivative * direction).sum()) == pytest.approx(numeric, rel=1e-6, abs=1e-9)
    stack = stack_problems([problem, problem])
    moved = torch.cat((problem.initial, problem.initial + 0.01 * direction))
    with torch.no_grad():
        both = StageEvaluator(stack, 2).evaluate(moved)[3].eq
        alone = StageEvaluator(problem, 2).evaluate(moved[1:])[3].eq
    torch.testing.assert_close(both[1:], alone, rtol=1e-12, atol=1e-12)


def test_the_spread_mismatch_is_whole_short_of_a_half_turn_and_continuous_past_it() -> None:
    """The part of a touchdown mismatch a flight spreads (``_short_of_half_turn``): the
    whole rotation vector up to ``HALF_TURN_FADE``; where the rotation vector flips (a half
    turn about ``n`` is one about ``-n``) the spread rotations on either side agree,
    where spreading the whole vector turns the flight half a turn apart; and its
    derivative matches central differences across the fade."""
    from solver.problem import HALF_TURN_FADE, _short_of_half_turn

    generator = torch.Generator().manual_seed(5)
    axes = torch.randn(6, 3, generator=generator, dtype=torch.float64)
    axes = axes / axes.norm(dim=-1, keepdim=True)
    small = axes * torch.linspace(0.0, HALF_TURN_FADE, 6, dtype=torch.float64)[:, None]
    assert torch.equal(_short_of_half_turn(small), small)

    eps = 1e-5
    before = matrix_to_rotation_vector(rotation_vector_to_matrix((np.pi - eps) * axes))
    after = matrix_to_rotation_vector(rotation_vector_to_matrix((np.pi + eps) * axes))
    assert torch.allclose(after, -(np.pi - eps) * axes, atol=1e-9)  # the flip
    fractions = torch.linspace(0.0, 1.0, 11, dtype=torch.float64)[:, None, None]

    def spread(phi: torch.Tensor, faded: bool) -> torch.Tensor:
        part = _short_of_half_turn(phi) if faded else phi
        return rotation_vector_to_matrix(fractions * part[None])

    assert float((spread(before, True) - spread(after, True)).abs().max()) < 1e-6
    assert float((spread(before, False) - spread(after, False)).abs().max()) > 1.0

    angles = torch.linspace(2.5, 3.1, 8, dtype=torch.float64)[:, None]
    phi = (angles * axes[:1]).requires_grad_(True)
    direction = torch.randn(phi.shape, generator=generator, dtype=torch.float64)
    (grad,) = torch.autograd.grad((_short_of_half_turn(phi) * direction).sum(), phi)
    h = 1e-6
    with torch.no_grad():
        plus = (_short_of_half_turn(phi + h * direction) * direction).sum(-1)
        minus = (_short_of_half_turn(phi - h * direction) * direction).sum(-1)
    analytic = (grad * direction).sum(-1)
    assert torch.allclose(analytic, (plus - minus) / (2 * h), rtol=1e-6, atol=1e-7)
