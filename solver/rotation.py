"""Rotations: the one convention lowdim uses, declared here and nowhere else.

* World frame: metres, Y up; after preprocessing a character starts facing +Z.
* Rotation matrices act on column vectors: ``v_parent = R @ v_child``. A joint's
  world rotation is ``R_world[parent] @ R_local``.
* Quaternions are ``(w, x, y, z)`` with unit norm.
* Euler angles follow the BVH channel convention: channels listed as
  ``Zrotation Xrotation Yrotation`` with angles ``(a, b, c)`` give
  ``R = Rz(a) @ Rx(b) @ Ry(c)`` (intrinsic rotations composed left to right in the
  listed order). Blender's importer, three.js's BVHLoader and bvhio read BVH this way.
  An ``order`` string names the axes in that same listed order, e.g. ``"ZXY"``.

All functions broadcast over leading dimensions, ``(..., 3)`` or ``(..., 3, 3)``,
and are differentiable where the math is.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

AXES = "XYZ"


def check_order(order: str) -> str:
    """Return ``order`` upper-cased after checking it names 1-3 distinct axes of XYZ."""
    up = order.upper()
    if not 1 <= len(up) <= 3 or any(a not in AXES for a in up) or len(set(up)) != len(up):
        raise ValueError(f"order must be 1-3 distinct axes of XYZ, got {order!r}")
    return up


def axis_rotation(axis: str, angle: Tensor) -> Tensor:
    """Rotation matrices about one coordinate axis.

    axis: ``"X"``, ``"Y"`` or ``"Z"``; angle: ``(...)`` radians -> ``(..., 3, 3)``.
    """
    c, s = torch.cos(angle), torch.sin(angle)
    one, zero = torch.ones_like(angle), torch.zeros_like(angle)
    if axis == "X":
        rows = (one, zero, zero, zero, c, -s, zero, s, c)
    elif axis == "Y":
        rows = (c, zero, s, zero, one, zero, -s, zero, c)
    elif axis == "Z":
        rows = (c, -s, zero, s, c, zero, zero, zero, one)
    else:
        raise ValueError(f"axis must be X, Y or Z, got {axis!r}")
    return torch.stack(rows, dim=-1).reshape((*angle.shape, 3, 3))


def euler_to_matrix(angles: Tensor, order: str) -> Tensor:
    """Compose Euler angles in channel order: ``R = R_order[0] @ R_order[1] @ ...``.

    angles: ``(..., len(order))`` radians -> ``(..., 3, 3)``.

    The product is formed entry by entry, the axis rotations' constant zeros and ones
    left out: as batched 3 x 3 matrix products it was the synthesis' costliest function
    (13 % of an SQP iteration on the 13_11 jump), and this form takes about half their
    time forward and backward, a fifth in the Jacobians' forward mode (``(32, 250, 31,
    3)`` angles, one thread).
    """
    order = check_order(order)
    if angles.shape[-1] != len(order):
        raise ValueError(f"angles last dim {angles.shape[-1]} != len(order) {len(order)}")
    cos, sin = torch.cos(angles), torch.sin(angles)
    R = _axis_entries(order[0], cos[..., 0], sin[..., 0])
    for i in range(1, len(order)):
        R = _entry_product(R, _axis_entries(order[i], cos[..., i], sin[..., i]))
    shape = (*angles.shape[:-1], 3, 3)
    zero = torch.zeros(angles.shape[:-1], dtype=angles.dtype, device=angles.device)
    entries = [e if isinstance(e, Tensor) else zero + e for row in R for e in row]
    return torch.stack(entries, dim=-1).reshape(shape)


# A 3 x 3 matrix as its entries, each a tensor or an exact constant (0 or 1).
_Entries = list[list["Tensor | float"]]


def _axis_entries(axis: str, c: Tensor, s: Tensor) -> _Entries:
    """:func:`axis_rotation`'s entries for cosines ``c`` and sines ``s``."""
    if axis == "X":
        return [[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]]
    if axis == "Y":
        return [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]
    return [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]


def _is_one(entry: Tensor | float) -> bool:
    return not isinstance(entry, Tensor) and entry == 1.0


def _is_zero(entry: Tensor | float) -> bool:
    return not isinstance(entry, Tensor) and entry == 0.0


def _entry_product(A: _Entries, B: _Entries) -> _Entries:
    """``A @ B`` entry by entry, skipping products with an exact 0 and multiplications
    by an exact 1."""

    def entry(i: int, j: int) -> Tensor | float:
        total: Tensor | float = 0.0
        for k in range(3):
            a, b = A[i][k], B[k][j]
            if _is_zero(a) or _is_zero(b):
                continue
            term = b if _is_one(a) else a if _is_one(b) else a * b
            total = term if _is_zero(total) else total + term
        return total

    return [[entry(i, j) for j in range(3)] for i in range(3)]


def _parity(order: str) -> float:
    """+1 when the axis order is a cyclic (even) permutation of XYZ, else -1."""
    i, j = AXES.index(order[0]), AXES.index(order[1])
    return 1.0 if (j - i) % 3 == 1 else -1.0


def matrix_to_euler(R: Tensor, order: str) -> Tensor:
    """Inverse of :func:`euler_to_matrix` for three distinct axes.

    R: ``(..., 3, 3)`` -> ``(..., 3)`` radians with the middle angle in
    ``[-pi/2, pi/2]`` and the outer two in ``(-pi, pi]``. At gimbal lock (middle angle
    ``±pi/2``) the last angle is set to zero.
    """
    order = check_order(order)
    if len(order) != 3:
        raise ValueError(f"matrix_to_euler needs a 3-axis order, got {order!r}")
    i, j, k = (AXES.index(a) for a in order)
    sign = _parity(order)
    # R = Ri(a) Rj(b) Rk(c): R[i, k] = sign * sin(b); the rest follows by cofactors.
    sin_b = (sign * R[..., i, k]).clamp(-1.0, 1.0)
    b = torch.asin(sin_b)
    cos_b = torch.sqrt((1.0 - sin_b * sin_b).clamp_min(0.0))
    locked = cos_b < 1e-9
    a = torch.atan2(-sign * R[..., j, k], R[..., k, k])
    c = torch.atan2(-sign * R[..., i, j], R[..., i, i])
    # At gimbal lock only a + c (or a - c) is defined: put it all in a.
    a_locked = torch.atan2(sign * R[..., k, j], R[..., j, j])
    a = torch.where(locked, a_locked, a)
    c = torch.where(locked, torch.zeros_like(c), c)
    return torch.stack((_half_open(a), b, _half_open(c)), dim=-1)


def euler_alternative(angles: Tensor, order: str) -> Tensor:
    """The other Euler triple of the same rotation: ``(a + pi, pi - b, c + pi)``.

    angles: ``(..., 3)`` radians -> ``(..., 3)``. Valid for every three-distinct-axis
    order, since ``Ri(a+pi) Rj(pi-b) Rk(c+pi) = Ri(a) Rj(b) Rk(c)``.
    """
    order = check_order(order)
    if len(order) != 3 or angles.shape[-1] != 3:
        raise ValueError(
            f"euler_alternative needs a 3-axis order and (..., 3) angles, "
            f"got {order!r} and last dim {angles.shape[-1]}"
        )
    shift = torch.tensor([math.pi, 0.0, math.pi], dtype=angles.dtype, device=angles.device)
    flip = torch.tensor([1.0, -1.0, 1.0], dtype=angles.dtype, device=angles.device)
    base = torch.tensor([0.0, math.pi, 0.0], dtype=angles.dtype, device=angles.device)
    return base + flip * angles + shift


def continuous_euler(R: Tensor, order: str) -> Tensor:
    """``(T, ..., 3)`` Euler angles in ``order`` of a path of rotations ``R (T, ..., 3,
    3)``: each frame's triple, of its two (:func:`euler_alternative`) shifted by whole
    turns, the nearest the previous frame's, so that no angle jumps by a turn."""
    angles = matrix_to_euler(R, order)
    candidates = torch.stack((angles, euler_alternative(angles, order)), dim=-2)
    out = angles.clone()
    two_pi = 2 * math.pi
    for t in range(1, R.shape[0]):
        previous = out[t - 1].unsqueeze(-2)
        shifted = candidates[t] + two_pi * torch.round((previous - candidates[t]) / two_pi)
        pick = (shifted - previous).abs().sum(-1).argmin(-1, keepdim=True)
        out[t] = torch.take_along_dim(shifted, pick[..., None], dim=-2).squeeze(-2)
    return out


def wrap_angle(angle: Tensor) -> Tensor:
    """Map angles to ``(-pi, pi]``. angle: ``(...)`` radians."""
    return _half_open(math.pi - torch.remainder(math.pi - angle, 2.0 * math.pi))


def _half_open(angle: Tensor) -> Tensor:
    """Move ``-pi`` to ``pi``: atan2 returns ``-pi`` for ``y = -0.0`` (or ``y`` below half an
    ulp of pi), and ``remainder`` can round up to ``2 pi``; both break ``(-pi, pi]``."""
    return torch.where(angle <= -math.pi, angle + 2.0 * math.pi, angle)


def matrix_to_quaternion(R: Tensor) -> Tensor:
    """Rotation matrices ``(..., 3, 3)`` -> unit quaternions ``(..., 4)``, ``w >= 0``.

    Shepperd's method: take the largest of the four squared-component candidates so
    the division is never by a small number.
    """
    m = R
    trace = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    cand = torch.stack(
        (
            1.0 + trace,
            1.0 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
            1.0 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2],
            1.0 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2],
        ),
        dim=-1,
    )
    best = cand.argmax(dim=-1, keepdim=True)
    s = torch.sqrt(cand.gather(-1, best).clamp_min(1e-300)).squeeze(-1) * 2.0  # 4|q_best|
    d21, d02, d10 = (
        m[..., 2, 1] - m[..., 1, 2],
        m[..., 0, 2] - m[..., 2, 0],
        m[..., 1, 0] - m[..., 0, 1],
    )
    s21, s02, s10 = (
        m[..., 2, 1] + m[..., 1, 2],
        m[..., 0, 2] + m[..., 2, 0],
        m[..., 1, 0] + m[..., 0, 1],
    )
    options = torch.stack(
        (
            torch.stack((s / 4.0, d21 / s, d02 / s, d10 / s), dim=-1),
            torch.stack((d21 / s, s / 4.0, s10 / s, s02 / s), dim=-1),
            torch.stack((d02 / s, s10 / s, s / 4.0, s21 / s), dim=-1),
            torch.stack((d10 / s, s02 / s, s21 / s, s / 4.0), dim=-1),
        ),
        dim=-2,
    )
    idx = best.unsqueeze(-1).expand((*best.shape[:-1], 1, 4))
    q = options.gather(-2, idx).squeeze(-2)
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0.0, -q, q)


def quaternion_to_matrix(q: Tensor) -> Tensor:
    """Unit quaternions ``(..., 4)`` (w, x, y, z) -> rotation matrices ``(..., 3, 3)``."""
    w, x, y, z = q.unbind(-1)
    rows = (
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    )  # fmt: skip
    return torch.stack(rows, dim=-1).reshape((*q.shape[:-1], 3, 3))


def quaternion_power(q: Tensor, t: Tensor) -> Tensor:
    """``q^t``: the rotation of unit quaternion ``q`` scaled to ``t`` of its angle about
    the same axis (``slerp(1, q, t)`` along the shorter arc), differentiable at ``q = 1``.

    q: ``(..., 4)``; t: ``(...)`` -> ``(..., 4)``. The half angle comes from ``atan2``,
    well conditioned at small angles where ``acos`` of the scalar part is not.
    """
    q = torch.where(q[..., :1] < 0.0, -q, q)
    w, v = q[..., 0], q[..., 1:]
    sin_half = torch.sqrt((v * v).sum(-1).clamp_min(1e-300))
    half = torch.atan2(sin_half, w)
    small = half < 1e-6
    safe = torch.where(small, torch.ones_like(half), half)
    # sin(t phi) / sin(phi) -> t at phi = 0, to O(phi^2)
    ratio = torch.where(small, t, torch.sin(t * safe) / torch.sin(safe))
    return torch.cat((torch.cos(t * half)[..., None], ratio[..., None] * v), dim=-1)


def quaternion_slerp(q0: Tensor, q1: Tensor, t: Tensor) -> Tensor:
    """Spherical linear interpolation along the shorter arc.

    q0, q1: ``(..., 4)``; t: ``(...)`` in ``[0, 1]`` -> ``(..., 4)``.
    """
    dot = (q0 * q1).sum(-1)
    q1 = torch.where(dot.unsqueeze(-1) < 0.0, -q1, q1)
    dot = dot.abs().clamp(max=1.0)
    theta = torch.acos(dot)
    sin_theta = torch.sin(theta)
    near = sin_theta < 1e-9
    safe = torch.where(near, torch.ones_like(sin_theta), sin_theta)
    w0 = torch.where(near, 1.0 - t, torch.sin((1.0 - t) * theta) / safe)
    w1 = torch.where(near, t, torch.sin(t * theta) / safe)
    q = w0.unsqueeze(-1) * q0 + w1.unsqueeze(-1) * q1
    return torch.div(q, q.norm(dim=-1, keepdim=True))


def heading_angle(R: Tensor) -> Tensor:
    """Yaw about +Y of the frame's local +Z axis, zero when it points along world +Z.

    R: ``(..., 3, 3)`` -> ``(...)`` radians in ``(-pi, pi]``.
    """
    forward = R[..., :, 2]
    return _half_open(torch.atan2(forward[..., 0], forward[..., 2]))


def without_heading(R: Tensor) -> tuple[Tensor, Tensor]:
    """``R (..., 3, 3)`` as ``Ry(h) @ R_free``: returns ``R_free`` (its heading zero) and
    ``h = heading_angle(R)`` ``(...)``. Left-multiplying a rotation about +Y turns the
    local +Z axis about the vertical, so ``R_free`` keeps the pitch and roll of ``R``."""
    h = heading_angle(R)
    return axis_rotation("Y", -h) @ R, h


def lateral_heading_angle(R: Tensor) -> Tensor:
    """Yaw about +Y of the frame's local +X (lateral) axis, zero when it points along
    world +X: the heading of a body turning head over heels about that axis, whose
    forward axis sweeps through the vertical while its lateral axis stays level.

    R: ``(..., 3, 3)`` -> ``(...)`` radians in ``(-pi, pi]``; equal to
    :func:`heading_angle` for rotations about +Y alone.
    """
    lateral = R[..., :, 0]
    return _half_open(torch.atan2(-lateral[..., 2], lateral[..., 0]))


# The tumble's axes: the body's lateral one (+X: back and front flips, head over heels)
# and its forward one (+Z: side flips and cartwheels).
TUMBLE_AXES = {"lateral": "X", "forward": "Z"}


def without_heading_and_tumble(R: Tensor, axis: str = "lateral") -> tuple[Tensor, Tensor, Tensor]:
    """``R (..., 3, 3)`` as ``Ry(h) @ Ra(p) @ R_free`` for the tumble ``axis`` ``a``
    (:data:`TUMBLE_AXES`), ``h`` and ``p`` ``(...)`` in ``(-pi, pi]``; returns ``(R_free,
    h, p)``. About the lateral axis (+X): the heading ``h`` of that axis
    (:func:`lateral_heading_angle`), then the tumble ``p`` about it, the angle of the
    local +Y axis of ``Ry(-h) R`` about +X (zero upright, positive pitching forward). About
    the forward axis (+Z): the heading of the forward axis (:func:`heading_angle`), then
    the roll about it (positive tipping the local +Y towards -X, the body's right). A
    flip's root turns a full circle in ``p`` while ``R_free`` stays near upright."""
    if axis not in TUMBLE_AXES:
        raise ValueError(f"tumble axis must be one of {sorted(TUMBLE_AXES)}, got {axis!r}")
    if axis == "lateral":
        h = lateral_heading_angle(R)
        level = axis_rotation("Y", -h) @ R
        up = level[..., :, 1]
        p = _half_open(torch.atan2(up[..., 2], up[..., 1]))
        return axis_rotation("X", -p) @ level, h, p
    h = heading_angle(R)
    level = axis_rotation("Y", -h) @ R
    up = level[..., :, 1]
    p = _half_open(torch.atan2(-up[..., 0], up[..., 1]))
    return axis_rotation("Z", -p) @ level, h, p


def rotation_vector_to_matrix(v: Tensor) -> Tensor:
    """The rotation by ``|v|`` radians about ``v / |v|`` (the exponential map), ``v
    (..., 3)`` -> ``(..., 3, 3)``; smooth through ``v = 0``:
    ``I + sinc(t) [v]x + sinc(t / 2)^2 / 2 [v]x^2`` with ``t = |v|``."""
    t = torch.sqrt((v * v).sum(-1) + 1e-300)[..., None, None]
    x, y, z = v.unbind(-1)
    zero = torch.zeros_like(x)
    K = torch.stack((zero, -z, y, z, zero, -x, -y, x, zero), dim=-1).reshape((*v.shape[:-1], 3, 3))
    eye = torch.eye(3, dtype=v.dtype, device=v.device)
    half = torch.sinc(t / (2 * math.pi))
    return eye + torch.sinc(t / math.pi) * K + 0.5 * half * half * (K @ K)


def rotate_by_vector(a: Tensor, v: Tensor) -> Tensor:
    """``(..., 3)``: ``v (..., 3)`` turned by the rotation vector ``a (..., 3)``, what
    ``rotation_vector_to_matrix(a) @ v`` gives, with no matrix."""
    t = torch.sqrt((a * a).sum(-1, keepdim=True) + 1e-300)
    half = torch.sinc(t / (2 * math.pi))
    av: Tensor = torch.linalg.cross(a, v, dim=-1)
    aav: Tensor = torch.linalg.cross(a, av, dim=-1)
    return v + torch.sinc(t / math.pi) * av + 0.5 * half * half * aav


def matrix_to_rotation_vector(R: Tensor) -> Tensor:
    """``(..., 3)`` the rotation vector (angle times unit axis, angle in ``[0, pi)``) of
    ``R (..., 3, 3)``, the inverse of :func:`rotation_vector_to_matrix`; smooth through
    the identity, not at half turns."""
    s = _vee_of_skew_part(R)  # sin(angle) axis
    c = 0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0)
    n = torch.sqrt((s * s).sum(-1) + 1e-300)
    return s * (torch.atan2(n, c) / n)[..., None]


def _vee_of_skew_part(M: Tensor) -> Tensor:
    """``(..., 3)`` vector of the skew-symmetric part of ``M (..., 3, 3)``."""
    return 0.5 * torch.stack(
        (M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]),
        dim=-1,
    )


def rotation_rates(R: Tensor, R_dot: Tensor, R_ddot: Tensor) -> tuple[Tensor, Tensor]:
    """Angular velocity and acceleration ``(..., 3)`` of a path of rotations ``R(t)``
    ``(..., 3, 3)`` from its time derivatives ``R'`` and ``R''`` (same shape), in the
    frame ``R`` maps into: ``[omega]x = R' R^T`` and ``[alpha]x`` the skew part of
    ``R'' R^T`` (its other part, ``R' R'^T``, is symmetric).

    The entries of ``R`` are smooth wherever the rotation is, so derivatives taken by
    finite differences of them stay accurate where Euler angles lock (a hip flexed to
    90 degrees in a ZXY order swings its other two angles by pi in an instant); the skew
    parts discard what such differences leave of the non-rotational directions.
    """
    Rt = R.transpose(-1, -2)
    return _vee_of_skew_part(R_dot @ Rt), _vee_of_skew_part(R_ddot @ Rt)
