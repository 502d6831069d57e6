"""Rotation helpers against an independent reference, scipy's ``Rotation``.

scipy's upper-case Euler sequences are intrinsic, ``from_euler("ZXY", (a, b, c))`` is
``Rz(a) @ Rx(b) @ Ry(c)``: the BVH convention :mod:`solver.rotation` declares. scipy
quaternions are ``(x, y, z, w)``, ours ``(w, x, y, z)``; ``q`` and ``-q`` are the same
rotation, so quaternions are compared up to sign and rotations through their matrices.
"""

from __future__ import annotations

import math

import hypothesis.strategies as st
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from scipy.spatial.transform import Rotation, Slerp

from solver.rotation import (
    axis_rotation,
    check_order,
    continuous_euler,
    euler_alternative,
    euler_to_matrix,
    heading_angle,
    matrix_to_euler,
    matrix_to_quaternion,
    quaternion_power,
    quaternion_slerp,
    quaternion_to_matrix,
    rotation_rates,
    wrap_angle,
)

THREE_AXIS = ("XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX")
SHORT = ("X", "Y", "Z", "XY", "XZ", "YX", "YZ", "ZX", "ZY")
SHAPES = ((), (5,), (2, 3), (2, 3, 4))  # (), (T,), (B, T), (B, T, J)
PI = math.pi

angle = st.floats(-3 * PI, 3 * PI, allow_nan=False)
unit = st.floats(0.0, 1.0)


def t64(x: np.ndarray | list[float]) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x, dtype=np.float64))


def wxyz(scipy_xyzw: np.ndarray) -> np.ndarray:
    return np.roll(scipy_xyzw, 1, axis=-1)


def xyzw(ours_wxyz: np.ndarray) -> np.ndarray:
    return np.roll(ours_wxyz, -1, axis=-1)


def assert_same_up_to_sign(q: np.ndarray, ref: np.ndarray, atol: float) -> None:
    """Unit quaternions ``(..., 4)`` equal as rotations: ``q == ref`` or ``q == -ref``."""
    err = np.minimum(np.abs(q - ref).max(-1), np.abs(q + ref).max(-1))
    assert err.max() <= atol, f"worst quaternion difference {err.max():.3g} > {atol}"


def angle_difference(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a - b`` wrapped to ``[-pi, pi]``: angles equal modulo 2 pi give about 0."""
    return np.angle(np.exp(1j * (a - b)))


def random_rotations(n: int, seed: int) -> np.ndarray:
    return Rotation.random(n, rng=np.random.default_rng(seed)).as_matrix()


# ----------------------------------------------------------------------------- orders


@pytest.mark.parametrize("bad", ["", "XX", "W", "XYZX", "xyw", "X Y"])
def test_check_order_rejects(bad: str) -> None:
    with pytest.raises(ValueError, match="order must be 1-3 distinct axes"):
        check_order(bad)


def test_check_order_upper_cases() -> None:
    assert check_order("zxy") == "ZXY"


def test_euler_to_matrix_rejects_wrong_last_dim() -> None:
    with pytest.raises(ValueError, match=r"last dim 2 != len\(order\) 3"):
        euler_to_matrix(torch.zeros(4, 2, dtype=torch.float64), "ZXY")


# ------------------------------------------------------------------------ euler_to_matrix


@pytest.mark.parametrize("order", THREE_AXIS + SHORT)
def test_euler_to_matrix_matches_scipy(order: str) -> None:
    rng = np.random.default_rng(len(order) * 100 + sum(map(ord, order)))
    angles = rng.uniform(-2 * PI, 2 * PI, size=(300, len(order)))
    ours = euler_to_matrix(t64(angles), order)
    assert ours.dtype == torch.float64
    ref = Rotation.from_euler(order, angles).as_matrix()
    np.testing.assert_allclose(ours.numpy(), ref, rtol=0, atol=1e-14)


@pytest.mark.parametrize("order", THREE_AXIS)
def test_euler_to_matrix_composes_in_listed_order(order: str) -> None:
    """The BVH convention spelled out: R = R_order[0](a) @ R_order[1](b) @ R_order[2](c)."""
    a, b, c = 0.3, -1.1, 2.5
    single = [
        Rotation.from_euler(ax, [[v]]).as_matrix()[0]
        for ax, v in zip(order, (a, b, c), strict=True)
    ]
    ours = euler_to_matrix(t64([a, b, c]), order).numpy()
    np.testing.assert_allclose(ours, single[0] @ single[1] @ single[2], rtol=0, atol=1e-14)


@pytest.mark.parametrize("order", THREE_AXIS + SHORT)
def test_euler_to_matrix_derivatives_match_the_product_of_axis_rotations(order: str) -> None:
    """The entry-by-entry product against the matrix product it stands for, in values
    and in both modes of differentiation, over a batch."""
    rng = np.random.default_rng(7 + sum(map(ord, order)))
    angles = t64(rng.uniform(-PI, PI, size=(2, 3, len(order))))

    def product(a: torch.Tensor) -> torch.Tensor:
        R = axis_rotation(order[0], a[..., 0])
        for i in range(1, len(order)):
            R = R @ axis_rotation(order[i], a[..., i])
        return R

    def ours(a: torch.Tensor) -> torch.Tensor:
        return euler_to_matrix(a, order)

    torch.testing.assert_close(ours(angles), product(angles), rtol=0, atol=1e-15)
    for jacobian in (torch.func.jacfwd, torch.func.jacrev):
        torch.testing.assert_close(
            jacobian(ours)(angles), jacobian(product)(angles), rtol=0, atol=1e-15
        )


@settings(max_examples=60, deadline=None)
@given(order=st.sampled_from(THREE_AXIS), a=angle, b=angle, c=angle)
def test_euler_to_matrix_is_a_rotation(order: str, a: float, b: float, c: float) -> None:
    R = euler_to_matrix(t64([a, b, c]), order).numpy()
    np.testing.assert_allclose(R @ R.T, np.eye(3), rtol=0, atol=1e-14)
    assert abs(np.linalg.det(R) - 1.0) < 1e-14


# ------------------------------------------------------------------------ matrix_to_euler


@pytest.mark.parametrize("order", THREE_AXIS)
def test_matrix_to_euler_matches_scipy_on_random_rotations(order: str) -> None:
    R = random_rotations(500, seed=sum(map(ord, order)))
    ours = matrix_to_euler(t64(R), order).numpy()
    # Matrices first: whatever the angles, they must give back R.
    back = euler_to_matrix(t64(ours), order).numpy()
    np.testing.assert_allclose(back, R, rtol=0, atol=1e-13)
    # Angles against scipy away from gimbal lock (scipy warns there, and only a + c is defined).
    ref = Rotation.from_matrix(R).as_euler(order)
    away = np.cos(ref[:, 1]) > 1e-3
    assert away.sum() > 450
    np.testing.assert_allclose(ours[away, 1], ref[away, 1], rtol=0, atol=1e-10)
    for k in (0, 2):
        diff = angle_difference(ours[away, k], ref[away, k])
        np.testing.assert_allclose(diff, 0.0, rtol=0, atol=1e-10)


@pytest.mark.parametrize("order", THREE_AXIS)
def test_matrix_to_euler_ranges(order: str) -> None:
    R = random_rotations(500, seed=7 + sum(map(ord, order)))
    e = matrix_to_euler(t64(R), order).numpy()
    assert np.all(np.abs(e[:, 1]) <= PI / 2)
    assert np.all((e[:, [0, 2]] > -PI) & (e[:, [0, 2]] <= PI))


@pytest.mark.parametrize("order", THREE_AXIS)
def test_matrix_to_euler_recovers_canonical_angles(order: str) -> None:
    rng = np.random.default_rng(3 + sum(map(ord, order)))
    n = 400
    angles = np.stack(
        (
            rng.uniform(-PI + 1e-6, PI, n),
            rng.uniform(-PI / 2 + 1e-3, PI / 2 - 1e-3, n),
            rng.uniform(-PI + 1e-6, PI, n),
        ),
        axis=-1,
    )
    R = Rotation.from_euler(order, angles).as_matrix()
    np.testing.assert_allclose(matrix_to_euler(t64(R), order).numpy(), angles, rtol=0, atol=1e-10)


@pytest.mark.parametrize("order", THREE_AXIS)
@pytest.mark.parametrize("middle", [PI / 2, -PI / 2])
def test_matrix_to_euler_exactly_at_gimbal_lock(order: str, middle: float) -> None:
    outer = np.array([-PI, -2.0, -0.5, 0.0, 0.7, 2.9, PI])
    a, c = np.meshgrid(outer, outer, indexing="ij")
    angles = np.stack((a.ravel(), np.full(a.size, middle), c.ravel()), axis=-1)
    R = euler_to_matrix(t64(angles), order)
    e = matrix_to_euler(R, order)
    assert torch.isfinite(e).all()
    # Locked: only a +- c is defined, and the function documents c = 0 there.
    np.testing.assert_allclose(e[:, 1].numpy(), middle, rtol=0, atol=1e-15)
    assert torch.all(e[:, 2] == 0.0)
    np.testing.assert_allclose(euler_to_matrix(e, order).numpy(), R.numpy(), rtol=0, atol=1e-14)


@pytest.mark.parametrize("order", THREE_AXIS)
def test_matrix_to_euler_clamps_rounding_past_one(order: str) -> None:
    """A lock matrix whose sin(b) entry rounds to just above 1 must not give NaN."""
    R = euler_to_matrix(t64([0.4, PI / 2, 0.0]), order) * (1.0 + 4e-16)
    e = matrix_to_euler(R, order)
    assert torch.isfinite(e).all()
    np.testing.assert_allclose(euler_to_matrix(e, order).numpy(), R.numpy(), rtol=0, atol=1e-14)


@pytest.mark.parametrize("order", THREE_AXIS)
@pytest.mark.parametrize("gap", [1e-4, 1e-7, 1e-8, 3e-9, 1e-10])
def test_matrix_to_euler_near_gimbal_lock(order: str, gap: float) -> None:
    angles = t64([[1.3, PI / 2 - gap, -0.6], [-2.2, -PI / 2 + gap, 0.9]])
    R = euler_to_matrix(angles, order)
    back = euler_to_matrix(matrix_to_euler(R, order), order)
    # The angles are ill-conditioned here (error ~ eps / cos b); the matrix must not be.
    np.testing.assert_allclose(back.numpy(), R.numpy(), rtol=0, atol=1e-7)


@settings(max_examples=150, deadline=None)
@given(order=st.sampled_from(THREE_AXIS), a=angle, b=angle, c=angle)
def test_matrix_to_euler_round_trip_property(order: str, a: float, b: float, c: float) -> None:
    R = euler_to_matrix(t64([a, b, c]), order)
    e = matrix_to_euler(R, order)
    assert abs(float(e[1])) <= PI / 2 and -PI < float(e[0]) <= PI and -PI < float(e[2]) <= PI
    # Worst case measured near lock, where the outer angles cost eps / cos(b): ~1e-8.
    np.testing.assert_allclose(euler_to_matrix(e, order).numpy(), R.numpy(), rtol=0, atol=1e-7)


def test_matrix_to_euler_half_pi_turn_gives_plus_pi() -> None:
    """A half turn about X built from a quaternion has exact zeros, R[1, 2] = +0.0, and
    atan2(-0.0, -1) is -pi; the documented range is (-pi, pi]."""
    R = quaternion_to_matrix(t64([0.0, 1.0, 0.0, 0.0]))
    e = matrix_to_euler(R, "XYZ")
    assert float(e[0]) == PI
    np.testing.assert_allclose(euler_to_matrix(e, "XYZ").numpy(), R.numpy(), atol=1e-15)


def test_matrix_to_euler_rejects_short_orders() -> None:
    with pytest.raises(ValueError, match="3-axis order"):
        matrix_to_euler(torch.eye(3, dtype=torch.float64), "XY")


# ---------------------------------------------------------------------- euler_alternative


@pytest.mark.parametrize("order", THREE_AXIS)
def test_euler_alternative_is_the_same_rotation(order: str) -> None:
    rng = np.random.default_rng(11 + sum(map(ord, order)))
    angles = t64(rng.uniform(-PI, PI, size=(200, 3)))
    alt = euler_alternative(angles, order)
    np.testing.assert_allclose(
        euler_to_matrix(alt, order).numpy(), euler_to_matrix(angles, order).numpy(), atol=1e-14
    )
    np.testing.assert_allclose(alt[:, 1].numpy(), PI - angles[:, 1].numpy(), atol=1e-15)
    # Outside gimbal lock the two triples really differ.
    assert torch.all((alt - angles).abs().amax(-1) > 1.0)


@pytest.mark.parametrize(("order", "width"), [("XY", 2), ("XY", 3), ("Z", 1)])
def test_euler_alternative_rejects_short_orders(order: str, width: int) -> None:
    # Ri(a+pi) Rj(pi-b) only equals Ri(a) Rj(b) with a third axis to absorb the flips.
    with pytest.raises(ValueError, match="3-axis order"):
        euler_alternative(torch.zeros(width, dtype=torch.float64), order)


# ---------------------------------------------------------------------------- quaternions


def special_rotations() -> np.ndarray:
    """Identity, half turns and near-half turns: each of w, x, y, z is the largest component
    for some of them, so every branch of Shepperd's method runs."""
    axes = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [0, 1, 1], [1, 1, 1], [-1, 2, 3]])
    axes = axes / np.linalg.norm(axes, axis=-1, keepdims=True)
    angles = np.array([0.0, 1e-9, 0.5, PI / 2, PI - 1e-6, PI - 1e-9, PI])
    rotvecs = (axes[:, None, :] * angles[None, :, None]).reshape(-1, 3)
    return Rotation.from_rotvec(rotvecs).as_matrix()


def test_matrix_to_quaternion_matches_scipy() -> None:
    R = np.concatenate((random_rotations(1000, seed=1), special_rotations()))
    q = matrix_to_quaternion(t64(R)).numpy()
    assert np.all(q[:, 0] >= 0.0)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, rtol=0, atol=1e-15)
    assert_same_up_to_sign(q, wxyz(Rotation.from_matrix(R).as_quat()), atol=1e-14)
    largest = np.abs(q).argmax(-1)
    assert set(largest.tolist()) == {0, 1, 2, 3}


def test_quaternion_to_matrix_matches_scipy() -> None:
    q_xyzw = Rotation.random(1000, rng=np.random.default_rng(2)).as_quat()
    ours = quaternion_to_matrix(t64(wxyz(q_xyzw))).numpy()
    np.testing.assert_allclose(ours, Rotation.from_quat(q_xyzw).as_matrix(), rtol=0, atol=1e-14)
    # -q is the same rotation.
    np.testing.assert_allclose(quaternion_to_matrix(t64(-wxyz(q_xyzw))).numpy(), ours, atol=0)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4))
def test_quaternion_round_trip_property(raw: list[float]) -> None:
    q = np.array(raw)
    if np.linalg.norm(q) < 1e-3:
        q = np.array([1.0, 0.0, 0.0, 0.0])
    q = q / np.linalg.norm(q)
    back = matrix_to_quaternion(quaternion_to_matrix(t64(q))).numpy()
    assert_same_up_to_sign(back, q, atol=1e-14)
    assert back[0] >= 0.0


# --------------------------------------------------------------------------------- slerp


def random_quaternions(n: int, seed: int) -> np.ndarray:
    return wxyz(Rotation.random(n, rng=np.random.default_rng(seed)).as_quat())


def test_slerp_endpoints() -> None:
    q0, q1 = random_quaternions(200, 3), random_quaternions(200, 4)
    zero, one = torch.zeros(200, dtype=torch.float64), torch.ones(200, dtype=torch.float64)
    np.testing.assert_allclose(quaternion_slerp(t64(q0), t64(q1), zero).numpy(), q0, atol=1e-14)
    # At t = 1 the result is q1 or -q1 (the shorter arc flips q1 when q0 . q1 < 0).
    end = quaternion_slerp(t64(q0), t64(q1), one).numpy()
    assert_same_up_to_sign(end, q1, atol=1e-14)
    flipped = (q0 * q1).sum(-1) < 0
    assert flipped.any() and (~flipped).any()
    np.testing.assert_allclose(end[~flipped], q1[~flipped], atol=1e-14)
    np.testing.assert_allclose(end[flipped], -q1[flipped], atol=1e-14)


@pytest.mark.parametrize("t", [0.0, 0.1, 0.5, 0.77, 1.0])
def test_slerp_matches_scipy(t: float) -> None:
    q0, q1 = random_quaternions(100, 5), random_quaternions(100, 6)
    ours = quaternion_slerp(t64(q0), t64(q1), torch.full((100,), t, dtype=torch.float64))
    for i in range(100):
        pair = Rotation.from_quat(np.stack((xyzw(q0[i]), xyzw(q1[i]))))
        ref = Slerp([0.0, 1.0], pair)([t]).as_matrix()[0]
        np.testing.assert_allclose(quaternion_to_matrix(ours[i]).numpy(), ref, atol=1e-12)


@pytest.mark.parametrize("t", [0.0, 0.3, 1.0, 1.7])
def test_quaternion_power_scales_the_rotation_vector(t: float) -> None:
    """``q^t`` is the rotation of ``t`` times ``q``'s rotation vector (SciPy), ``q`` or
    ``-q`` alike; near the identity included."""
    q = random_quaternions(100, 9)
    q[:10, 1:] *= 1e-9  # within a few nano-radians of the identity
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    vectors = Rotation.from_quat(xyzw(q)).as_rotvec()
    ref = Rotation.from_rotvec(t * vectors).as_matrix()
    for sign in (1.0, -1.0):
        ours = quaternion_power(t64(sign * q), torch.full((100,), t, dtype=torch.float64))
        np.testing.assert_allclose(quaternion_to_matrix(ours).numpy(), ref, atol=1e-12)


def test_quaternion_power_has_its_derivatives_at_the_identity() -> None:
    """Finite gradients against finite differences at and near ``q = 1`` (``acos`` of the
    scalar part has none there)."""
    for q in ([1.0, 0.0, 0.0, 0.0], [0.999, 0.02, -0.03, 0.01], [0.2, 0.5, -0.6, 0.59]):
        q0 = t64(q) / t64(q).norm()
        x = torch.cat((q0, t64([0.4]))).requires_grad_(True)
        power = lambda x: quaternion_power(x[:4], x[4])  # noqa: E731
        assert torch.autograd.gradcheck(power, (x,), eps=1e-7, atol=1e-6)


def test_slerp_midpoint_halves_the_angle() -> None:
    q0, q1 = random_quaternions(100, 7), random_quaternions(100, 8)
    half = torch.full((100,), 0.5, dtype=torch.float64)
    mid = Rotation.from_quat(xyzw(quaternion_slerp(t64(q0), t64(q1), half).numpy()))
    r0, r1 = Rotation.from_quat(xyzw(q0)), Rotation.from_quat(xyzw(q1))
    np.testing.assert_allclose(
        (r0.inv() * mid).magnitude(), (mid.inv() * r1).magnitude(), atol=1e-12
    )
    np.testing.assert_allclose(
        2 * (r0.inv() * mid).magnitude(), (r0.inv() * r1).magnitude(), atol=1e-12
    )


@settings(max_examples=100, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), t=unit, eps=st.sampled_from([0.0, 1e-12, 1e-8, 1e-4]))
def test_slerp_property(seed: int, t: float, eps: float) -> None:
    """Unit norm, shorter arc (q1 and -q1 give one rotation), and the near-equal branch."""
    q0 = random_quaternions(1, seed)[0]
    q1 = (
        q0 + eps * random_quaternions(1, seed + 1)[0] if eps else random_quaternions(1, seed + 1)[0]
    )
    q1 = q1 / np.linalg.norm(q1)
    tt = t64([t])[0]
    q = quaternion_slerp(t64(q0), t64(q1), tt)
    assert torch.isfinite(q).all()
    assert abs(float(q.norm()) - 1.0) < 1e-14
    q_neg = quaternion_slerp(t64(q0), t64(-q1), tt)
    np.testing.assert_allclose(q_neg.numpy(), q.numpy(), atol=1e-14)
    pair = Rotation.from_quat(np.stack((xyzw(q0), xyzw(q1))))
    ref = Slerp([0.0, 1.0], pair)([t]).as_matrix()[0]
    np.testing.assert_allclose(quaternion_to_matrix(q).numpy(), ref, atol=1e-12)


# ---------------------------------------------------------------------------- broadcasting


@pytest.mark.parametrize("shape", SHAPES)
def test_euler_and_matrix_broadcast(shape: tuple[int, ...]) -> None:
    rng = np.random.default_rng(len(shape))
    angles = rng.uniform(-PI, PI, size=(*shape, 3))
    R = euler_to_matrix(t64(angles), "ZXY")
    assert R.shape == (*shape, 3, 3)
    flat = Rotation.from_euler("ZXY", angles.reshape(-1, 3)).as_matrix()
    np.testing.assert_allclose(R.numpy().reshape(-1, 3, 3), flat, atol=1e-14)
    e = matrix_to_euler(R, "ZXY")
    assert e.shape == (*shape, 3)
    np.testing.assert_allclose(
        e.numpy().reshape(-1, 3), matrix_to_euler(R.reshape(-1, 3, 3), "ZXY").numpy(), atol=0
    )
    assert euler_alternative(e, "ZXY").shape == (*shape, 3)
    assert heading_angle(R).shape == shape


@pytest.mark.parametrize("shape", SHAPES)
def test_quaternions_broadcast(shape: tuple[int, ...]) -> None:
    n = int(np.prod(shape))
    R = random_rotations(max(n, 1), seed=20 + len(shape))[:n].reshape(*shape, 3, 3)
    q = matrix_to_quaternion(t64(R))
    assert q.shape == (*shape, 4)
    assert_same_up_to_sign(
        q.numpy().reshape(-1, 4), wxyz(Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat()), 1e-14
    )
    back = quaternion_to_matrix(q)
    assert back.shape == (*shape, 3, 3)
    np.testing.assert_allclose(back.numpy(), R, atol=1e-14)


def test_slerp_broadcasts_over_batch_time_joints() -> None:
    B, T, J = 2, 3, 4
    q0 = random_quaternions(B * T * J, 30).reshape(B, T, J, 4)
    q1 = random_quaternions(J, 31)  # one target per joint
    t = np.random.default_rng(32).uniform(0, 1, size=(B, T, 1))
    out = quaternion_slerp(t64(q0), t64(q1), t64(t))
    assert out.shape == (B, T, J, 4)
    for b in range(B):
        for i in range(T):
            for j in range(J):
                one = quaternion_slerp(t64(q0[b, i, j]), t64(q1[j]), t64(t[b, i, 0]))
                np.testing.assert_allclose(out[b, i, j].numpy(), one.numpy(), atol=1e-15)


# ------------------------------------------------------------------------- heading & wrap


@settings(max_examples=100, deadline=None)
@given(yaw=angle, pitch=st.floats(-1.5, 1.5), roll=angle)
def test_heading_is_the_yaw_of_yxz(yaw: float, pitch: float, roll: float) -> None:
    """The local +Z axis of Ry(yaw) Rx(pitch) Rz(roll) has heading yaw (for |pitch| < pi/2)."""
    R = euler_to_matrix(t64([yaw, pitch, roll]), "YXZ")
    h = float(heading_angle(R))
    assert -PI < h <= PI
    ref = Rotation.from_matrix(R.numpy()).as_euler("YXZ")[0]
    assert abs(angle_difference(np.array(h), np.array(ref))) < 1e-10
    assert abs(angle_difference(np.array(h), np.array(yaw))) < 1e-10


def test_heading_of_a_half_turn_is_plus_pi() -> None:
    # sin(-pi) = -1.2e-16 and atan2 of it with -1 rounds to -pi: outside (-pi, pi].
    assert float(heading_angle(euler_to_matrix(t64([-PI]), "Y"))) == PI
    assert float(heading_angle(torch.eye(3, dtype=torch.float64))) == 0.0


@pytest.mark.parametrize(
    ("value", "expected"),
    [
        (0.0, 0.0),
        (PI, PI),
        (-PI, PI),
        (3 * PI, PI),
        (2 * PI, 0.0),
        (math.nextafter(PI, 4.0), -PI + (math.nextafter(PI, 4.0) - PI)),
        (math.nextafter(-PI, -4.0), PI - (-PI - math.nextafter(-PI, -4.0))),
    ],
)
def test_wrap_angle_boundaries(value: float, expected: float) -> None:
    out = float(wrap_angle(t64([value]))[0])
    assert -PI < out <= PI
    # Just above pi the exact answer is -pi + 4e-16; pi is as good within rounding.
    assert abs(angle_difference(np.array(out), np.array(expected))) < 1e-15


@settings(max_examples=300, deadline=None)
@given(st.floats(-1e4, 1e4, allow_nan=False))
def test_wrap_angle_property(x: float) -> None:
    w = float(wrap_angle(t64([x]))[0])
    assert -PI < w <= PI
    # Same angle: an integer number of turns apart (rounding grows with |x|).
    turns = (x - w) / (2 * PI)
    assert abs(turns - round(turns)) < 1e-12 * max(1.0, abs(x))


def test_wrap_angle_broadcasts() -> None:
    x = t64(np.linspace(-20, 20, 24).reshape(2, 3, 4))
    w = wrap_angle(x)
    assert w.shape == (2, 3, 4)
    np.testing.assert_allclose(np.cos(w.numpy()), np.cos(x.numpy()), atol=1e-14)
    np.testing.assert_allclose(np.sin(w.numpy()), np.sin(x.numpy()), atol=1e-14)


# ---------------------------------------------------------------------------- gradients


@pytest.mark.parametrize("order", THREE_AXIS + SHORT)
def test_euler_to_matrix_gradcheck(order: str) -> None:
    rng = np.random.default_rng(40 + sum(map(ord, order)))
    angles = t64(rng.uniform(-PI, PI, size=(3, len(order)))).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a: euler_to_matrix(a, order), (angles,))
    zero = torch.zeros(len(order), dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a: euler_to_matrix(a, order), (zero,))


def test_quaternion_to_matrix_gradcheck() -> None:
    q = t64(random_quaternions(4, 50)).requires_grad_(True)
    assert torch.autograd.gradcheck(quaternion_to_matrix, (q,))


def test_matrix_to_quaternion_gradcheck() -> None:
    """Away from ties between Shepperd's candidates the map is smooth on every branch."""
    # w, x, y, z largest in turn, with margins: 0.5 rad, or pi - 0.3 rad about x, y or z.
    rotvecs = np.array(
        [[0.3, -0.2, 0.4], [PI - 0.3, 0.1, 0], [0, PI - 0.3, 0.2], [0.1, 0, PI - 0.3]]
    )
    R = t64(Rotation.from_rotvec(rotvecs).as_matrix()).requires_grad_(True)
    assert torch.autograd.gradcheck(matrix_to_quaternion, (R,))


def test_slerp_gradcheck() -> None:
    q0, q1 = t64(random_quaternions(3, 60)), t64(random_quaternions(3, 61))
    t = t64([0.2, 0.5, 0.9])
    inputs = (q0.requires_grad_(True), q1.requires_grad_(True), t.requires_grad_(True))
    assert torch.autograd.gradcheck(quaternion_slerp, inputs)


def _spin_through_lock(t: np.ndarray) -> tuple[np.ndarray, ...]:
    """``R(t) = exp(theta(t) [u]x) R0`` with ``R0`` a ZXY gimbal-lock pose (middle angle
    -90 degrees, a hip flexed to horizontal) and ``theta = sin(3 t)``: the rotations
    ``(T, 3, 3)`` (scipy), and the exact ``R'``, ``R''``, ``omega = theta' u`` and
    ``alpha = theta'' u``."""
    u = np.array([0.3, 0.4, -0.5]) / np.linalg.norm([0.3, 0.4, -0.5])
    K = np.array([[0, -u[2], u[1]], [u[2], 0, -u[0]], [-u[1], u[0], 0]])
    R0 = Rotation.from_euler("ZXY", [0.2, -PI / 2, 0.1]).as_matrix()
    theta, theta_d, theta_dd = np.sin(3 * t), 3 * np.cos(3 * t), -9 * np.sin(3 * t)
    R = Rotation.from_rotvec(theta[:, None] * u).as_matrix() @ R0
    R_dot = theta_d[:, None, None] * K @ R
    R_ddot = (theta_dd[:, None, None] * K + theta_d[:, None, None] ** 2 * K @ K) @ R
    return R, R_dot, R_ddot, theta_d[:, None] * u, theta_dd[:, None] * u


def test_rotation_rates_of_exact_derivatives() -> None:
    t = np.linspace(-0.5, 0.5, 41)
    R, R_dot, R_ddot, omega, alpha = _spin_through_lock(t)
    got_w, got_a = rotation_rates(t64(R), t64(R_dot), t64(R_ddot))
    np.testing.assert_allclose(got_w.numpy(), omega, atol=1e-12)
    np.testing.assert_allclose(got_a.numpy(), alpha, atol=1e-12)


def test_rotation_rates_from_differences_pass_gimbal_lock() -> None:
    """Central differences of the matrices' entries at 120 Hz give the angular velocity
    and acceleration to second order through the lock, where differences of the ZXY
    angles (what the file stores) are off by far more than the rates themselves."""
    h = 1 / 120
    t = np.arange(-40, 41) * h
    R, _, _, omega, alpha = _spin_through_lock(t)
    R_dot = np.gradient(R, h, axis=0, edge_order=2)
    R_ddot = np.gradient(R_dot, h, axis=0, edge_order=2)
    got_w, got_a = (x.numpy() for x in rotation_rates(t64(R), t64(R_dot), t64(R_ddot)))
    inside = slice(2, -2)
    assert np.abs(got_w - omega)[inside].max() < 1e-3 * np.abs(omega).max()
    assert np.abs(got_a - alpha)[inside].max() < 1e-2 * np.abs(alpha).max()
    # The Euler path: the ZXY angles' own differences through the same motion.
    angles = np.unwrap(matrix_to_euler(t64(R), "ZXY").numpy(), axis=0)
    rates = np.gradient(angles, h, axis=0, edge_order=2)
    assert np.abs(rates).max() > 10 * np.abs(omega).max()


@pytest.mark.parametrize("order", THREE_AXIS)
def test_continuous_euler_follows_a_path_through_the_wrap(order: str) -> None:
    """Two joints spun two full turns about tilted axes: the angles reproduce every
    rotation (SciPy's matrices) and step by less than a radian between frames 3 degrees
    apart (more than the path only near gimbal lock), where the principal angles jump
    by about 2 pi."""
    t = torch.linspace(0.0, 4 * PI, 241, dtype=torch.float64)
    axes = np.array([[0.3, 0.9, 0.2], [0.8, -0.1, 0.5]])
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    rotvec = t.numpy()[:, None, None] * axes[None]
    R = torch.from_numpy(Rotation.from_rotvec(rotvec.reshape(-1, 3)).as_matrix()).reshape(
        241, 2, 3, 3
    )
    angles = continuous_euler(R, order)
    assert angles.shape == (241, 2, 3)
    torch.testing.assert_close(euler_to_matrix(angles, order), R, rtol=0, atol=1e-12)
    assert float(angles.diff(dim=0).abs().max()) < 1.0
    assert float(matrix_to_euler(R, order).diff(dim=0).abs().max()) > PI
