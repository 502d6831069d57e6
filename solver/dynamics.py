"""Floating-base inverse dynamics: recursive Newton-Euler in the world frame.

The paper computes joint torques from the motion by inverse dynamics in the full space
(Sections 4, 4.3, 4.4). This is Featherstone's recursive Newton-Euler algorithm
(Rigid Body Dynamics Algorithms, 2008, Section 5.3, Table 5.1) written with 3-vectors in
world coordinates: an outward pass propagates velocities and accelerations from the
root, an inward pass accumulates forces from the leaves. With a floating base the root
is driven by the 6-D *residual wrench* that the environment must supply (ground
contact) or that must vanish (flight).

Coordinates are the skeleton's channels: ``q`` (metres, radians), ``qd`` and ``qdd``
their first and second time derivatives. Euler rates map to angular velocity by
``omega = sum_m rate_m * u_m`` with ``u_m`` the m-th rotation axis after the rotations
before it (:func:`euler_axes`); :func:`generalized_forces` applies the dual map.

Frames of the results (all world-frame vectors):

* ``root_force``, ``root_torque``: the residual wrench on the root, torque about the
  root's origin;
* ``joint_torque[j]``: the torque the parent applies to joint ``j``'s subtree about
  ``j``'s origin, minus the rest of the wrench of the subtree (row 0 repeats the root
  torque); ``joint_force[j]`` the matching force.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import torch
from torch import Tensor

from solver.body import Body
from solver.rotation import axis_rotation
from solver.skeleton import Skeleton

GRAVITY = (0.0, -9.81, 0.0)  # m/s^2, Y up


@dataclass(frozen=True)
class ExternalForces:
    """Point forces on segments, e.g. ground reactions.

    joints: ``(P,)`` joint indices; points: ``(..., P, 3)`` world application points,
    metres; forces: ``(..., P, 3)`` world forces, newtons.
    """

    joints: tuple[int, ...]
    points: Tensor
    forces: Tensor


@dataclass(frozen=True)
class Kinematics:
    """World-frame motion of the joint frames and segments that matter for dynamics.

    joints: the skeleton joint of each of the R rows (see :class:`DynamicsLayout`);
    rotation: ``(..., R, 3, 3)``; origin, velocity, acceleration: ``(..., R, 3)`` of joint
    origins; omega, alpha: ``(..., R, 3)`` angular velocity and acceleration; com,
    com_velocity, com_acceleration: ``(..., R, 3)`` of segment centres of mass.
    """

    joints: tuple[int, ...]
    rotation: Tensor
    origin: Tensor
    velocity: Tensor
    acceleration: Tensor
    omega: Tensor
    alpha: Tensor
    com: Tensor
    com_velocity: Tensor
    com_acceleration: Tensor


@dataclass(frozen=True)
class RelativeMotion:
    """Joints' rotations relative to their parents, with their angular velocities and
    accelerations relative to the parents in the parents' frames.

    joints: the skeleton joint of each of the R rows; rotation: ``(..., R, 3, 3)``;
    omega, alpha: ``(..., R, 3)``. Given to :func:`body_kinematics` in place of the Euler
    channels' rates (its rows must cover the :func:`dynamics_layout`), e.g. from finite
    differences of sampled rotations (:func:`solver.rotation.rotation_rates`), which stay
    smooth where the Euler angles lock.
    """

    joints: tuple[int, ...]
    rotation: Tensor
    omega: Tensor
    alpha: Tensor


@dataclass(frozen=True)
class InverseDynamicsResult:
    """Residual wrench on the root and joint torques, world frame (see module doc).

    root_force, root_torque: ``(..., 3)``; joint_force, joint_torque: ``(..., J, 3)``.
    """

    root_force: Tensor
    root_torque: Tensor
    joint_force: Tensor
    joint_torque: Tensor
    kinematics: Kinematics


def check_finite(name: str, value: Tensor) -> None:
    """``ValueError`` naming ``name`` and the first non-finite index."""
    if bool(torch.isfinite(value).all()):
        return
    bad = ~torch.isfinite(value)
    if bool(bad.any()):
        index = tuple(int(i) for i in torch.nonzero(bad)[0])
        raise ValueError(f"{name} is not finite at index {index}: {value[index].item()}")


def _check_state(skeleton: Skeleton, q: Tensor, qd: Tensor, qdd: Tensor) -> None:
    C = skeleton.num_channels
    for name, value in (("q", q), ("qd", qd), ("qdd", qdd)):
        if value.shape[-1:] != (C,):
            raise ValueError(f"{name} must have shape (..., {C}), got {tuple(value.shape)}")
        check_finite(name, value)
    if q.shape != qd.shape or q.shape != qdd.shape:
        raise ValueError(f"q, qd, qdd shapes differ: {q.shape}, {qd.shape}, {qdd.shape}")
    root = skeleton.position_channel_indices(0)
    if sorted(root) != ["X", "Y", "Z"]:
        raise ValueError("inverse dynamics needs X, Y and Z position channels on the root")
    for j in range(1, skeleton.num_joints):
        if skeleton.position_channel_indices(j):
            raise ValueError(f"joint {skeleton.names[j]} has position channels; only the root may")


def euler_axes(angles: Tensor, order: str) -> tuple[Tensor, Tensor]:
    """Rotation and rotation axes of one joint's Euler channels.

    angles: ``(..., k)`` radians for a k-axis ``order``. Returns ``R (..., 3, 3)`` and
    ``U (..., 3, k)``: column m is the m-th axis after the rotations before it, in the
    parent frame, so that the angular velocity in the parent frame is ``U @ rates``.
    """
    eye = torch.eye(3, dtype=angles.dtype, device=angles.device)
    R = eye.expand((*angles.shape[:-1], 3, 3))
    columns = []
    for m, axis in enumerate(order):
        columns.append(R[..., :, "XYZ".index(axis)])
        R = R @ axis_rotation(axis, angles[..., m])
    return R, torch.stack(columns, dim=-1)


@dataclass(frozen=True, eq=False)
class DynamicsLayout:
    """The joints that matter for dynamics, grouped by depth for vectorized passes.

    Joints whose whole subtree is massless (fingers, eyes) cannot change any force and
    are left out. ``joints`` lists the kept joints level by level (root first); a
    :class:`Kinematics` row ``r`` is joint ``joints[r]``.
    """

    joints: tuple[int, ...]
    levels: tuple[tuple[int, int], ...]  # (first row, row count) of each depth level
    parent_rows: Tensor  # (R,) row of each row's parent (-1 for the root)
    offsets: Tensor  # (R, 3)
    order_groups: tuple[tuple[str, Tensor, Tensor], ...]  # (order, rows, channel idx (n, k))
    group_unsort: Tensor  # (R,) rows of the groups' concatenation, back in row order
    position_channels: tuple[int, int, int]

    def row(self, joint: int) -> int:
        """Row of a skeleton joint; ``ValueError`` for a joint left out."""
        try:
            return self.joints.index(joint)
        except ValueError:
            raise ValueError(
                f"joint {joint} carries no mass in its subtree and has no dynamics"
            ) from None


def _massive_subtree(body: Body) -> list[bool]:
    parents = body.skeleton.parents
    keep = [bool(m > 0) for m in body.mass]
    for j in range(len(keep) - 1, 0, -1):
        keep[parents[j]] = keep[parents[j]] or keep[j]
    keep[0] = True
    return keep


@lru_cache(maxsize=64)
def dynamics_layout(body: Body) -> DynamicsLayout:
    """The :class:`DynamicsLayout` of a body (cached per body)."""
    skeleton = body.skeleton
    keep = _massive_subtree(body)
    depth = skeleton.depth
    joints = sorted((j for j in range(skeleton.num_joints) if keep[j]), key=lambda j: (depth[j], j))
    row_of = {j: r for r, j in enumerate(joints)}
    levels, start = [], 0
    for d in sorted({depth[j] for j in joints}):
        count = sum(1 for j in joints if depth[j] == d)
        levels.append((start, count))
        start += count
    groups: dict[str, list[int]] = {}
    for r, j in enumerate(joints):
        order = skeleton.rotation_order(j)
        if len(order) != 3:
            raise ValueError(
                f"joint {skeleton.names[j]} needs three rotation channels for dynamics"
            )
        groups.setdefault(order, []).append(r)
    order_groups = tuple(
        (
            order,
            torch.tensor(rows),
            torch.tensor([skeleton.rotation_channel_indices(joints[r]) for r in rows]),
        )
        for order, rows in groups.items()
    )
    pos = skeleton.position_channel_indices(0)
    return DynamicsLayout(
        joints=tuple(joints),
        levels=tuple(levels),
        parent_rows=torch.tensor([row_of[skeleton.parents[j]] if j else -1 for j in joints]),
        offsets=torch.tensor(skeleton.offsets[joints]),
        order_groups=order_groups,
        group_unsort=torch.argsort(torch.cat([rows for _, rows, _ in order_groups])),
        position_channels=(pos["X"], pos["Y"], pos["Z"]),
    )


def _euler_motion(order: str, q: Tensor, qd: Tensor, qdd: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Rotation ``(..., 3, 3)``, angular velocity and acceleration ``(..., 3)`` relative to
    the parent, in the parent frame, of Euler angles ``q (..., k)`` and their rates."""
    R, U = euler_axes(q, order)
    omega = torch.zeros_like(U[..., 0])
    alpha = torch.zeros_like(U[..., 0])
    # d/dt u_m = omega_{<m} x u_m: each axis turns with the rotations before it.
    for m in range(len(order)):
        u = U[..., m]
        alpha = alpha + qdd[..., m, None] * u + qd[..., m, None] * _cross(omega, u)
        omega = omega + qd[..., m, None] * u
    return R, omega, alpha


def _gather_channels(x: Tensor, channels: Tensor) -> Tensor:
    """``x[..., channels]`` for an ``(n, k)`` index: ``(..., n, k)``."""
    picked: Tensor = x.index_select(-1, channels.flatten())
    return picked.reshape((*x.shape[:-1], *channels.shape))


def _relative_motions(
    layout: DynamicsLayout, q: Tensor, qd: Tensor, qdd: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """Relative rotation, angular velocity and acceleration of every row: ``(..., R, 3, 3)``,
    ``(..., R, 3)``, ``(..., R, 3)``; joints sharing an Euler order are done together."""
    parts = [
        _euler_motion(order, *(_gather_channels(x, channels) for x in (q, qd, qdd)))
        for order, _, channels in layout.order_groups
    ]
    if len(parts) == 1:
        return parts[0]
    unsort = layout.group_unsort
    return (
        torch.cat([p[0] for p in parts], -3).index_select(-3, unsort),
        torch.cat([p[1] for p in parts], -2).index_select(-2, unsort),
        torch.cat([p[2] for p in parts], -2).index_select(-2, unsort),
    )


def _mv(R: Tensor, v: Tensor) -> Tensor:
    return (R @ v[..., None])[..., 0]


def _cross(a: Tensor, b: Tensor) -> Tensor:
    out: Tensor = torch.linalg.cross(a, b, dim=-1)
    return out


def _layout_rows(layout: DynamicsLayout, relative: RelativeMotion) -> tuple[Tensor, Tensor, Tensor]:
    missing = set(layout.joints) - set(relative.joints)
    if missing:
        raise ValueError(f"the relative motions lack joints {sorted(missing)} of the layout")
    rows = torch.tensor(
        [relative.joints.index(j) for j in layout.joints], device=relative.rotation.device
    )
    return (
        relative.rotation.index_select(-3, rows),
        relative.omega.index_select(-2, rows),
        relative.alpha.index_select(-2, rows),
    )


def body_kinematics(
    body: Body, q: Tensor, qd: Tensor, qdd: Tensor, relative: RelativeMotion | None = None
) -> Kinematics:
    """Outward pass: world-frame motion of every kept joint and segment centre of mass.

    q, qd, qdd: ``(..., C)`` channels and their time derivatives. relative: the joints'
    relative motions; when given, the rotation channels of ``q``, ``qd``, ``qdd`` are not
    read (the root's position channels are). Rows follow :func:`dynamics_layout`
    (``Kinematics.joints``).
    """
    _check_state(body.skeleton, q, qd, qdd)
    layout = dynamics_layout(body)
    if relative is None:
        R_rel, w_rel, a_rel = _relative_motions(layout, q, qd, qdd)
    else:
        R_rel, w_rel, a_rel = _layout_rows(layout, relative)
    p = list(layout.position_channels)
    offsets = layout.offsets.to(q.dtype)
    R = [R_rel[..., :1, :, :]]
    x = [(q[..., p] + offsets[0])[..., None, :]]
    v, acc = [qd[..., p][..., None, :]], [qdd[..., p][..., None, :]]
    w, alpha = [w_rel[..., :1, :]], [a_rel[..., :1, :]]
    for start, n in layout.levels[1:]:
        rows = slice(start, start + n)
        prev_start = layout.levels[len(R) - 1][0]
        pr = layout.parent_rows[rows] - prev_start
        Rp = R[-1].index_select(-3, pr)
        xp, vp, ap, wp, alp = (t[-1].index_select(-2, pr) for t in (x, v, acc, w, alpha))
        r = _mv(Rp, offsets[rows])
        w_world = _mv(Rp, w_rel[..., rows, :])
        R.append(Rp @ R_rel[..., rows, :, :])
        x.append(xp + r)
        wr = _cross(wp, r)
        v.append(vp + wr)
        acc.append(ap + _cross(alp, r) + _cross(wp, wr))
        w.append(wp + w_world)
        alpha.append(alp + _mv(Rp, a_rel[..., rows, :]) + _cross(wp, w_world))
    Rt, xt, vt, at = torch.cat(R, -3), torch.cat(x, -2), torch.cat(v, -2), torch.cat(acc, -2)
    wt, alt = torch.cat(w, -2), torch.cat(alpha, -2)
    com_local = torch.tensor(body.com[list(layout.joints)], dtype=q.dtype, device=q.device)
    s = _mv(Rt, com_local)
    ws = _cross(wt, s)
    return Kinematics(
        joints=layout.joints,
        rotation=Rt,
        origin=xt,
        velocity=vt,
        acceleration=at,
        omega=wt,
        alpha=alt,
        com=xt + s,
        com_velocity=vt + ws,
        com_acceleration=at + _cross(alt, s) + _cross(wt, ws),
    )


def _segment_arrays(body: Body, joints: tuple[int, ...], like: Tensor) -> tuple[Tensor, Tensor]:
    rows = list(joints)
    mass = torch.tensor(body.mass[rows], dtype=like.dtype, device=like.device)
    inertia = torch.tensor(body.inertia[rows], dtype=like.dtype, device=like.device)
    return mass, inertia


def _world_inertia(inertia: Tensor, R: Tensor) -> Tensor:
    return R @ inertia @ R.transpose(-1, -2)


def inverse_dynamics(
    body: Body,
    q: Tensor,
    qd: Tensor,
    qdd: Tensor,
    external: ExternalForces | None = None,
    gravity: tuple[float, float, float] = GRAVITY,
    relative: RelativeMotion | None = None,
) -> InverseDynamicsResult:
    """Recursive Newton-Euler inverse dynamics of a floating-base body.

    q, qd, qdd: ``(..., C)`` channels (metres, radians) and their time derivatives;
    external: optional point forces (world frame) on segments; relative: the joints'
    relative motions in place of the rotation channels' (:func:`body_kinematics`).
    Returns the root's residual wrench and joint torques in the world frame (module
    doc); joints left out of the layout (massless subtrees) get zero force and torque.
    """
    k = body_kinematics(body, q, qd, qdd, relative)
    layout = dynamics_layout(body)
    mass, inertia = _segment_arrays(body, layout.joints, q)
    g = torch.tensor(gravity, dtype=q.dtype, device=q.device)
    I = _world_inertia(inertia, k.rotation)
    f = mass[:, None] * (k.com_acceleration - g)
    n = _mv(I, k.alpha) + _cross(k.omega, _mv(I, k.omega))
    moment = n + _cross(k.com - k.origin, f)  # about each joint origin
    if external is not None:
        f, moment = _apply_external(layout, external, f, moment, k.origin)
    force, torque = _inward_pass(layout, f, moment, k.origin)
    J = body.skeleton.num_joints
    rows = torch.tensor(layout.joints, device=q.device)
    full_shape = (*q.shape[:-1], J, 3)
    joint_force = torch.zeros(full_shape, dtype=q.dtype, device=q.device).index_copy(
        -2, rows, force
    )
    joint_torque = torch.zeros(full_shape, dtype=q.dtype, device=q.device).index_copy(
        -2, rows, torque
    )
    return InverseDynamicsResult(
        root_force=force[..., 0, :],
        root_torque=torque[..., 0, :],
        joint_force=joint_force,
        joint_torque=joint_torque,
        kinematics=k,
    )


def _inward_pass(
    layout: DynamicsLayout, f: Tensor, moment: Tensor, origin: Tensor
) -> tuple[Tensor, Tensor]:
    """Accumulate subtree forces and moments (about each joint origin) from the deepest
    level up: ``(..., R, 3)`` each."""
    levels = layout.levels
    forces = [f[..., s : s + n, :] for s, n in levels]
    moments = [moment[..., s : s + n, :] for s, n in levels]
    origins = [origin[..., s : s + n, :] for s, n in levels]
    for level in range(len(levels) - 1, 0, -1):
        start, n = levels[level]
        parents = layout.parent_rows[start : start + n] - levels[level - 1][0]
        arm = origins[level] - origins[level - 1].index_select(-2, parents)
        carried = moments[level] + _cross(arm, forces[level])
        forces[level - 1] = forces[level - 1].index_add(-2, parents, forces[level])
        moments[level - 1] = moments[level - 1].index_add(-2, parents, carried)
    return torch.cat(forces, -2), torch.cat(moments, -2)


def _apply_external(
    layout: DynamicsLayout, external: ExternalForces, f: Tensor, moment: Tensor, origin: Tensor
) -> tuple[Tensor, Tensor]:
    """Subtract applied forces: the joints need to supply that much less."""
    rows = torch.tensor([layout.row(j) for j in external.joints], device=f.device)
    arm = external.points - origin[..., rows, :]
    f = f.index_add(-2, rows, -external.forces)
    moment = moment.index_add(-2, rows, -_cross(arm, external.forces))
    return f, moment


def generalized_forces(body: Body, q: Tensor, result: InverseDynamicsResult) -> Tensor:
    """Forces conjugate to the channels: ``(..., C)``.

    Position channel of the root: the residual force along its axis; rotation channel
    m of joint j: the joint torque along that channel's axis ``u_m`` (world frame), the
    dual of ``omega = sum_m rate_m u_m``. These are what an Euler-angle (3-hinge) model
    in Pinocchio or MuJoCo reports. Channels of joints left out of the layout get 0.
    """
    layout = dynamics_layout(body)
    k = result.kinematics
    torque = result.joint_torque[..., list(layout.joints), :]
    identity = torch.eye(3, dtype=q.dtype, device=q.device).expand((*q.shape[:-1], 1, 3, 3))
    parent_R = torch.cat((identity, k.rotation[..., layout.parent_rows[1:], :, :]), dim=-3)
    out = torch.zeros_like(q)
    p = list(layout.position_channels)
    out = out.index_copy(-1, torch.tensor(p), result.root_force)
    for order, rows, channels in layout.order_groups:
        _, U = euler_axes(q[..., channels], order)
        U_world = parent_R[..., rows, :, :] @ U
        tau = (U_world * torque[..., rows, :, None]).sum(-2)  # (..., n, k)
        out = out.index_copy(-1, channels.flatten(), tau.flatten(-2))
    return out


@dataclass(frozen=True)
class Momentum:
    """Whole-body centre of mass and momenta, world frame.

    com, com_velocity, com_acceleration: ``(..., 3)``; linear, linear_rate: ``(..., 3)``
    (kg m/s, N); angular, angular_rate: ``(..., 3)`` about the centre of mass.
    """

    com: Tensor
    com_velocity: Tensor
    com_acceleration: Tensor
    linear: Tensor
    linear_rate: Tensor
    angular: Tensor
    angular_rate: Tensor


def center_of_mass(body: Body, q: Tensor) -> Tensor:
    """Whole-body centre of mass ``(..., 3)`` of poses ``q (..., C)``."""
    zero = torch.zeros_like(q)
    k = body_kinematics(body, q, zero, zero)
    mass = torch.tensor(body.mass[list(k.joints)], dtype=q.dtype, device=q.device)
    return (mass[:, None] * k.com).sum(-2) / mass.sum()


def momentum(body: Body, kinematics: Kinematics) -> Momentum:
    """Centre of mass, linear momentum and angular momentum about the centre of mass,
    with their time derivatives, from the segments' motion."""
    k = kinematics
    mass, inertia = _segment_arrays(body, k.joints, k.com)
    M = mass.sum()
    w = mass[:, None]
    com = (w * k.com).sum(-2) / M
    vcom = (w * k.com_velocity).sum(-2) / M
    acom = (w * k.com_acceleration).sum(-2) / M
    I = _world_inertia(inertia, k.rotation)
    d = k.com - com[..., None, :]
    Iw = _mv(I, k.omega)
    L = (Iw + _cross(d, w * (k.com_velocity - vcom[..., None, :]))).sum(-2)
    L_rate = (
        _mv(I, k.alpha)
        + _cross(k.omega, Iw)
        + _cross(d, w * (k.com_acceleration - acom[..., None, :]))
    ).sum(-2)
    return Momentum(com, vcom, acom, M * vcom, M * acom, L, L_rate)
