"""Inverse dynamics against Pinocchio and MuJoCo on the same model, and identities that
cannot be faked (statics, free fall, momentum, power balance), plus gradients."""

from __future__ import annotations

import mujoco
import numpy as np
import pinocchio as pin
import pytest
import torch

from solver.body import Body, build_body
from solver.contacts import foot_models
from solver.database import MotionDatabase
from solver.dynamics import (
    ExternalForces,
    RelativeMotion,
    body_kinematics,
    center_of_mass,
    dynamics_layout,
    generalized_forces,
    inverse_dynamics,
    momentum,
)
from solver.kinematics import local_rotations
from solver.mjcf import body_to_mjcf, mjcf_joint_names
from solver.rotation import euler_to_matrix, matrix_to_quaternion, rotation_rates
from tests.references import pinocchio_model

G = np.array([0.0, -9.81, 0.0])
CLIPS = {"cgspeed-daz": "13_11", "cmu-asf-bvh": "16_01", "cmu-31": "91_46"}


@pytest.fixture(scope="module")
def db(mocap_dir, tmp_path_factory) -> MotionDatabase:
    return MotionDatabase(mocap_dir, cache_dir=tmp_path_factory.mktemp("cache"))


@pytest.fixture(scope="module", params=list(CLIPS))
def body(request, db: MotionDatabase) -> Body:
    clip = CLIPS[request.param]
    return build_body(db.load(clip).skeleton, request.param, total_mass=72.5)


def random_state(body: Body, frames: int, seed: int) -> tuple[torch.Tensor, ...]:
    """Angles over the whole circle (a tenth of the frames at gimbal lock of the middle
    angle), fast rates and large accelerations, as an optimizer's iterates may have."""
    gen = torch.Generator().manual_seed(seed)
    C = body.skeleton.num_channels
    q = (torch.rand(frames, C, generator=gen, dtype=torch.float64) * 2 - 1) * torch.pi
    lock = torch.arange(frames) < frames // 10
    for j in range(body.skeleton.num_joints):
        idx = body.skeleton.rotation_channel_indices(j)
        if len(idx) == 3:
            q[lock, idx[1]] = torch.pi / 2
    pos = list(body.skeleton.position_channel_indices(0).values())
    q[:, pos] = torch.randn(frames, 3, generator=gen, dtype=torch.float64)
    qd = 3.0 * torch.randn(frames, C, generator=gen, dtype=torch.float64)
    qdd = 30.0 * torch.randn(frames, C, generator=gen, dtype=torch.float64)
    return q, qd, qdd


def vee(S: torch.Tensor) -> torch.Tensor:
    return torch.stack((S[..., 2, 1], S[..., 0, 2], S[..., 1, 0]), dim=-1)


def local_angular_motion(angles, rates, accels, order):
    """Body-frame angular velocity and its derivative of ``R(angles(t))``, computed from
    the derivatives of the rotation matrix (torch.func), independently of the Euler-axis
    formulas in solver.dynamics: ``omega^ = R^T dR``, ``d(omega^)/dt = dR^T dR + R^T ddR``.
    """

    def rotation_of(a):
        return euler_to_matrix(a, order)

    def rotation_rates(a, ad, add):
        jac = torch.func.jacfwd(rotation_of)(a)  # (3, 3, 3)
        hess = torch.func.jacfwd(torch.func.jacfwd(rotation_of))(a)  # (3, 3, 3, 3)
        dR = jac @ ad
        ddR = jac @ add + torch.einsum("ijmn,m,n->ij", hess, ad, ad)
        R = rotation_of(a)
        return vee(R.T @ dR), vee(dR.T @ dR + R.T @ ddR)

    return torch.func.vmap(rotation_rates)(angles, rates, accels)


def test_inverse_dynamics_matches_pinocchio(body: Body) -> None:
    """Pinocchio's free flyer takes the root's linear and angular velocity in the root
    frame, and its spherical joints the relative angular velocity in the child frame;
    the accelerations are the time derivatives of those coordinates. Its forces come
    back in the same local frames: the root wrench about the root origin, joint torques
    in each child frame."""
    skeleton = body.skeleton
    frames = 1000 if skeleton.num_joints > 40 else 300
    q, qd, qdd = random_state(body, frames, seed=1)
    ours = inverse_dynamics(body, q, qd, qdd)
    R = ours.kinematics.rotation
    pos = [skeleton.position_channel_indices(0)[a] for a in "XYZ"]
    model = pinocchio_model(body)
    data = model.createData()
    pin_q = np.zeros((frames, model.nq))
    pin_v = np.zeros((frames, model.nv))
    pin_a = np.zeros((frames, model.nv))
    for j in range(skeleton.num_joints):
        idx = list(skeleton.rotation_channel_indices(j))
        order = skeleton.rotation_order(j)
        w, wd = local_angular_motion(q[:, idx], qd[:, idx], qdd[:, idx], order)
        R_loc = euler_to_matrix(q[:, idx], order)
        quat = matrix_to_quaternion(R_loc)[:, [1, 2, 3, 0]]  # Pinocchio: x, y, z, w
        jm = model.joints[j + 1]
        if j == 0:
            v_local = (R_loc.transpose(-1, -2) @ qd[:, pos, None])[..., 0]
            a_local = (R_loc.transpose(-1, -2) @ qdd[:, pos, None])[..., 0] - torch.cross(
                w, v_local, dim=-1
            )
            pin_q[:, 0:3], pin_q[:, 3:7] = q[:, pos].numpy(), quat.numpy()
            pin_v[:, 0:6] = torch.cat((v_local, w), -1).numpy()
            pin_a[:, 0:6] = torch.cat((a_local, wd), -1).numpy()
        else:
            pin_q[:, jm.idx_q : jm.idx_q + 4] = quat.numpy()
            pin_v[:, jm.idx_v : jm.idx_v + 3] = w.numpy()
            pin_a[:, jm.idx_v : jm.idx_v + 3] = wd.numpy()
    expected = np.stack(
        [pin.rnea(model, data, pin_q[t], pin_v[t], pin_a[t]) for t in range(frames)]
    )
    RT = torch.zeros(frames, skeleton.num_joints, 3, 3, dtype=torch.float64)
    RT[:, list(ours.kinematics.joints)] = R.transpose(-1, -2)
    root = torch.cat(
        (
            (RT[:, 0] @ ours.root_force[..., None])[..., 0],
            (RT[:, 0] @ ours.root_torque[..., None])[..., 0],
        ),
        -1,
    )
    joints = (RT[:, 1:] @ ours.joint_torque[:, 1:, :, None])[..., 0].reshape(frames, -1)
    got = torch.cat((root, joints), -1).numpy()
    scale = np.maximum(np.abs(expected).max(axis=1, keepdims=True), 1.0)
    assert np.abs(got - expected).max(axis=1).max() <= 1e-8 * scale.max()
    assert (np.abs(got - expected) / scale).max() < 1e-9


def test_inverse_dynamics_matches_mujoco(body: Body) -> None:
    """The exported MJCF: a free root (world linear velocity, body-frame angular
    velocity; force in the world, torque in the body frame) and hinge chains whose
    coordinates are the Euler channels, so their forces are the generalized forces."""
    skeleton = body.skeleton
    model = mujoco.MjModel.from_xml_string(body_to_mjcf(body))
    data = mujoco.MjData(model)
    frames = 200
    q, qd, qdd = random_state(body, frames, seed=2)
    ours = inverse_dynamics(body, q, qd, qdd)
    tau = generalized_forces(body, q, ours)
    pos = [skeleton.position_channel_indices(0)[a] for a in "XYZ"]
    root_idx = list(skeleton.rotation_channel_indices(0))
    w, wd = local_angular_motion(
        q[:, root_idx], qd[:, root_idx], qdd[:, root_idx], skeleton.rotation_order(0)
    )
    quat = matrix_to_quaternion(euler_to_matrix(q[:, root_idx], skeleton.rotation_order(0)))
    hinge = []
    for name in mjcf_joint_names(body):
        joint, axis = name.rsplit("_", 1)
        j = skeleton.index(joint)
        hinge.append(skeleton.rotation_channel_indices(j)[skeleton.rotation_order(j).index(axis)])
    R0T = ours.kinematics.rotation[:, 0].transpose(-1, -2)
    for t in range(frames):
        data.qpos[:] = np.concatenate(
            (q[t, pos].numpy() + skeleton.offsets[0], quat[t].numpy(), q[t, hinge].numpy())
        )
        data.qvel[:] = np.concatenate((qd[t, pos].numpy(), w[t].numpy(), qd[t, hinge].numpy()))
        data.qacc[:] = np.concatenate((qdd[t, pos].numpy(), wd[t].numpy(), qdd[t, hinge].numpy()))
        mujoco.mj_inverse(model, data)
        got = np.concatenate(
            (
                ours.root_force[t].numpy(),
                (R0T[t] @ ours.root_torque[t]).numpy(),
                tau[t, hinge].numpy(),
            )
        )
        scale = max(np.abs(data.qfrc_inverse).max(), 1.0)
        np.testing.assert_allclose(got, data.qfrc_inverse, rtol=0, atol=1e-8 * scale)


def test_mjcf_total_mass(body: Body) -> None:
    model = mujoco.MjModel.from_xml_string(body_to_mjcf(body))
    assert model.body_mass.sum() == pytest.approx(72.5, abs=1e-9)


def static_state(body: Body, frames: int = 4) -> tuple[torch.Tensor, ...]:
    q, _, _ = random_state(body, frames, seed=3)
    zero = torch.zeros_like(q)
    return q, zero, zero.clone()


def test_standing_still_the_root_carries_the_weight(body: Body) -> None:
    q, qd, qdd = static_state(body)
    result = inverse_dynamics(body, q, qd, qdd)
    weight = torch.tensor([0.0, 72.5 * 9.81, 0.0], dtype=torch.float64)
    assert torch.allclose(result.root_force, weight.expand_as(result.root_force), atol=1e-9)
    com = momentum(body, result.kinematics).com
    expected = torch.cross(com - result.kinematics.origin[:, 0], weight.expand_as(com), dim=-1)
    assert torch.allclose(result.root_torque, expected, atol=1e-9)


def test_free_fall_needs_no_wrench_and_no_torque(body: Body) -> None:
    q, qd, qdd = static_state(body)
    pos = list(body.skeleton.position_channel_indices(0).values())
    qd[:, pos] = torch.tensor([1.0, 2.0, -0.5], dtype=torch.float64)
    qdd[:, pos] = torch.tensor(G)
    result = inverse_dynamics(body, q, qd, qdd)
    assert float(result.joint_force.abs().max()) < 1e-10
    assert float(result.joint_torque.abs().max()) < 1e-10


def test_root_wrench_is_the_rate_of_momentum(body: Body) -> None:
    """Newton and Euler for the whole body: F = dP/dt - M g, and the torque about the
    root is dL/dt about the centre of mass plus the moment of that force."""
    q, qd, qdd = random_state(body, 50, seed=4)
    result = inverse_dynamics(body, q, qd, qdd)
    m = momentum(body, result.kinematics)
    g = torch.tensor(G)
    assert torch.allclose(result.root_force, m.linear_rate - 72.5 * g, atol=1e-8)
    arm = m.com - result.kinematics.origin[:, 0]
    expected = m.angular_rate + torch.cross(arm, 72.5 * (m.com_acceleration - g), dim=-1)
    assert torch.allclose(result.root_torque, expected, atol=1e-8)


def trajectory(body: Body, t: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """A smooth motion and its exact derivatives: q = a + b sin(w t + phi)."""
    gen = torch.Generator().manual_seed(5)
    C = body.skeleton.num_channels
    a, b = (
        torch.randn(C, generator=gen, dtype=torch.float64),
        torch.rand(C, generator=gen, dtype=torch.float64),
    )
    w, phi = (
        1.0 + 3.0 * torch.rand(C, generator=gen, dtype=torch.float64),
        torch.rand(C, generator=gen, dtype=torch.float64),
    )
    arg = w * t[:, None] + phi
    return a + b * torch.sin(arg), b * w * torch.cos(arg), -b * w * w * torch.sin(arg)


def mechanical_energy(body: Body, q, qd) -> torch.Tensor:
    k = body_kinematics(body, q, qd, torch.zeros_like(q))
    rows = list(k.joints)
    mass = torch.tensor(body.mass[rows])
    I = k.rotation @ torch.tensor(body.inertia[rows]) @ k.rotation.transpose(-1, -2)
    rot = 0.5 * (k.omega * (I @ k.omega[..., None])[..., 0]).sum(-1)
    trans = 0.5 * mass * (k.com_velocity * k.com_velocity).sum(-1)
    potential = -mass * (k.com @ torch.tensor(G))
    return (rot + trans + potential).sum(-1)


def test_power_balance(body: Body) -> None:
    """dE/dt = sum of joint torque . relative angular velocity + root wrench power."""
    t = torch.linspace(0.0, 1.0, 21, dtype=torch.float64)
    h = 1e-5
    q, qd, qdd = trajectory(body, t)
    result = inverse_dynamics(body, q, qd, qdd)
    k = result.kinematics
    parents = dynamics_layout(body).parent_rows[1:]
    relative = k.omega[:, 1:] - k.omega[:, parents]
    torque = result.joint_torque[:, list(k.joints)]
    power = (torque[:, 1:] * relative).sum((-1, -2))
    power = (
        power
        + (result.root_force * k.velocity[:, 0]).sum(-1)
        + (result.root_torque * k.omega[:, 0]).sum(-1)
    )
    plus, minus = trajectory(body, t + h), trajectory(body, t - h)
    dE = (mechanical_energy(body, *plus[:2]) - mechanical_energy(body, *minus[:2])) / (2 * h)
    assert torch.allclose(power, dE, rtol=1e-6, atol=1e-6 * float(power.abs().max()))


def test_external_forces_take_over_the_root_wrench(body: Body) -> None:
    """Standing on two points that carry the weight, the root needs no wrench."""
    q, qd, qdd = static_state(body, frames=1)
    k = body_kinematics(body, q, qd, qdd)
    com = momentum(body, k).com
    foot = foot_models(body.skeleton)[0].heel_joint
    points = torch.stack(
        (com + torch.tensor([0.1, -1.0, 0.0]), com + torch.tensor([-0.1, -1.0, 0.0])), dim=-2
    )
    forces = torch.tensor([0.0, 72.5 * 9.81 / 2, 0.0], dtype=torch.float64).expand(1, 2, 3)
    result = inverse_dynamics(body, q, qd, qdd, ExternalForces((foot, foot), points, forces))
    assert float(result.root_force.abs().max()) < 1e-9
    assert float(result.root_torque.abs().max()) < 1e-9


def test_batched_equals_one_by_one(body: Body) -> None:
    q, qd, qdd = random_state(body, 12, seed=6)
    shaped = [x.reshape(3, 4, -1) for x in (q, qd, qdd)]
    batched = inverse_dynamics(body, *shaped).joint_torque
    for i, j in np.ndindex(3, 4):
        single = inverse_dynamics(body, *(x[i, j] for x in shaped)).joint_torque
        assert torch.allclose(batched[i, j], single, atol=1e-10, rtol=1e-13)


def test_gradients_match_finite_differences(db: MotionDatabase) -> None:
    body = build_body(db.load("16_01").skeleton, "cmu-asf-bvh")
    q, qd, qdd = random_state(body, 2, seed=7)

    def torques(q, qd, qdd):
        return inverse_dynamics(body, q, qd, qdd).joint_torque

    inputs = tuple(x.clone().requires_grad_(True) for x in (q, qd, qdd))
    # fast_mode compares the vector-Jacobian product along random directions with
    # finite differences, instead of building the full Jacobian both ways.
    assert torch.autograd.gradcheck(torques, inputs, eps=1e-6, atol=1e-5, rtol=1e-5, fast_mode=True)


@pytest.mark.parametrize("name", ["q", "qd", "qdd"])
def test_non_finite_input_is_refused_by_name(db: MotionDatabase, name: str) -> None:
    body = build_body(db.load("16_01").skeleton, "cmu-asf-bvh")
    state = dict(zip(("q", "qd", "qdd"), random_state(body, 3, seed=8), strict=True))
    state[name][1, 7] = float("nan")
    with pytest.raises(ValueError, match=rf"{name} is not finite at index \(1, 7\)"):
        inverse_dynamics(body, state["q"], state["qd"], state["qdd"])


def test_wrong_shape_is_refused(db: MotionDatabase) -> None:
    body = build_body(db.load("16_01").skeleton, "cmu-asf-bvh")
    x = torch.zeros(2, 5, dtype=torch.float64)
    with pytest.raises(ValueError, match="shape"):
        inverse_dynamics(body, x, x, x)


def test_center_of_mass_matches_pinocchio(body: Body) -> None:
    skeleton = body.skeleton
    q, _, _ = random_state(body, 20, seed=7)
    ours = center_of_mass(body, q)
    model = pinocchio_model(body)
    data = model.createData()
    pos = [skeleton.position_channel_indices(0)[a] for a in "XYZ"]
    for t in range(q.shape[0]):
        pin_q = np.zeros(model.nq)
        for j in range(skeleton.num_joints):
            idx = list(skeleton.rotation_channel_indices(j))
            R_loc = euler_to_matrix(q[t, idx], skeleton.rotation_order(j))
            quat = matrix_to_quaternion(R_loc)[[1, 2, 3, 0]].numpy()
            jm = model.joints[j + 1]
            if j == 0:
                pin_q[0:3], pin_q[3:7] = q[t, pos].numpy(), quat
            else:
                pin_q[jm.idx_q : jm.idx_q + 4] = quat
        expected = pin.centerOfMass(model, data, pin_q)
        np.testing.assert_allclose(ours[t].numpy(), expected, atol=1e-10)


def test_relative_motions_from_rotation_derivatives_equal_the_euler_path(body: Body) -> None:
    """The joints' rotations differentiated as matrices (torch.func, chain rule through
    the channels) and turned into rates by :func:`rotation_rates` drive the same inverse
    dynamics as the Euler-axis formulas, gimbal-locked frames included."""
    skeleton = body.skeleton
    q, qd, qdd = random_state(body, 8, seed=9)

    def rotations(x: torch.Tensor) -> torch.Tensor:
        return local_rotations(skeleton, x)

    def derivatives(x, xd, xdd):
        jac = torch.func.jacfwd(rotations)(x)  # (J, 3, 3, C)
        hess = torch.func.jacfwd(torch.func.jacfwd(rotations))(x)  # (J, 3, 3, C, C)
        return jac @ xd, jac @ xdd + torch.einsum("jabmn,m,n->jab", hess, xd, xd)

    R = rotations(q)
    R_dot, R_ddot = torch.func.vmap(derivatives)(q, qd, qdd)
    joints = tuple(range(skeleton.num_joints))
    relative = RelativeMotion(joints, R, *rotation_rates(R, R_dot, R_ddot))
    by_matrices = inverse_dynamics(body, q, qd, qdd, relative=relative)
    by_euler = inverse_dynamics(body, q, qd, qdd)
    scale = float(by_euler.joint_torque.abs().max())
    for name in ("root_force", "root_torque", "joint_force", "joint_torque"):
        got, expected = getattr(by_matrices, name), getattr(by_euler, name)
        assert float((got - expected).abs().max()) <= 1e-9 * scale, name
