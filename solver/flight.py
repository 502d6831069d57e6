"""Flight: the root's rotation that conserves angular momentum.

In flight only gravity acts on the body, and through its centre of mass: the linear
momentum changes by gravity alone (the ballistic parabola of :mod:`solver.problem`) and
the angular momentum about the centre of mass, ``L``, keeps its value at lift-off (the
aggregate-force constraints of the paper's Section 4.3). Given the joints' motion
relative to the root (the space's splines), ``L`` fixes the root's rotation ``R(t)``, as
a diver's tuck speeds up a somersault. In the root's frame

    R^T L = I(q) omega + h(q, q')

with ``I`` the whole body's inertia about its centre of mass and ``h`` the angular
momentum of the joints' motion with the root held still (:func:`root_frame_momentum`),
so the root turns at ``omega = I^-1 (R^T L - h)``, its angular velocity in its own frame
(``R' = R [omega]x``). :func:`conserved_rotations` integrates that from the lift-off
rotation across the flight's samples.

The root rotation's splines then count only in stance, as its position's do; the flight
asks of them that the rotation arrive at touchdown where the stance's takes over, with
the stance's angular momentum: 6 equality rows per flight in place of 3 per flight
sample, which a spline with a few control points in the flight cannot meet pointwise
(on the 2 s jump those 75 rows have rank 61).

Integration: Runge-Kutta-Munthe-Kaas of fourth order (Iserles, Munthe-Kaas, Norsett and
Zanna 2000, "Lie-group methods"): the classical stages in the exponential coordinates
of each step, ``R_{k+1} = R_k exp(theta)``, their rates corrected by the inverse of the
exponential map's derivative to two brackets; ``I^-1`` and ``h`` linear between samples.
On a free body tumbling at 9 rad/s it is SciPy's ``solve_ivp`` to 3e-5 rad after 1 s at
60 samples per second, 16 times closer at 120 (tests/test_flight.py). On a body whose
joints move, the samples' linear ``h`` and the inverse dynamics' finite differences
that measure the result are of second order: a run's flight at its initial guess keeps
a residual torque about its centre of mass of 3.2 % of body weight x 1 m at 60 samples
per second, 0.83 % at 120 and 0.21 % at 240, where the splines' rotation keeps 24-28 %.
"""

from __future__ import annotations

import torch
from torch import Tensor

from solver.body import Body
from solver.dynamics import RelativeMotion, body_kinematics, momentum
from solver.rotation import rotate_by_vector, rotation_vector_to_matrix


def _mv(M: Tensor, v: Tensor) -> Tensor:
    return (M @ v[..., None])[..., 0]


def root_frame_momentum(body: Body, relative: RelativeMotion) -> tuple[Tensor, Tensor]:
    """The body's inertia about its centre of mass ``(..., 3, 3)`` (kg m^2) and the
    angular momentum about it of the joints' motion with the root held still ``(...,
    3)`` (kg m^2/s), both in the root's frame, from the joints' relative motions
    ``relative`` (rows ``(..., R, ...)``; the root's own row is not read)."""
    root = torch.tensor([j == 0 for j in relative.joints], device=relative.rotation.device)
    if not bool(root.any()):
        raise ValueError("the relative motions lack the root's row")
    eye = torch.eye(3, dtype=relative.rotation.dtype, device=relative.rotation.device)
    held = RelativeMotion(
        relative.joints,
        torch.where(root[:, None, None], eye, relative.rotation),
        torch.where(root[:, None], 0.0, relative.omega),
        torch.where(root[:, None], 0.0, relative.alpha),
    )
    channels = body.skeleton.num_channels
    still = relative.omega.new_zeros((*relative.omega.shape[:-2], channels))
    k = body_kinematics(body, still, still, still, held)
    joints = list(k.joints)
    mass = torch.tensor(body.mass[joints], dtype=still.dtype, device=still.device)
    inertia = torch.tensor(body.inertia[joints], dtype=still.dtype, device=still.device)
    com = (mass[:, None] * k.com).sum(-2) / mass.sum()
    d = k.com - com[..., None, :]
    spread = (d * d).sum(-1)[..., None, None] * eye - d[..., :, None] * d[..., None, :]
    segments = k.rotation @ inertia @ k.rotation.transpose(-1, -2)
    total = (segments + mass[:, None, None] * spread).sum(-3)
    return total, momentum(body, k).angular


def world_angular_momentum(rotation: Tensor, omega: Tensor, inertia: Tensor, own: Tensor) -> Tensor:
    """``(..., 3)`` angular momentum about the centre of mass, world frame, of a body whose
    root has ``rotation (..., 3, 3)`` and world angular velocity ``omega (..., 3)``, with
    the root-frame ``inertia (..., 3, 3)`` and ``own`` momentum ``(..., 3)``
    (:func:`root_frame_momentum`): ``R (I R^T omega + h)``."""
    body_omega = _mv(rotation.transpose(-1, -2), omega)
    return _mv(rotation, _mv(inertia, body_omega) + own)


def conserved_rotations(
    start: Tensor, angular_momentum: Tensor, inertia: Tensor, own: Tensor, times: Tensor
) -> Tensor:
    """Root rotations ``(B, N, 3, 3)`` at ``times (B, N)`` of a body in flight that keeps
    ``angular_momentum (B, 3)`` (world frame, about its centre of mass), starting at
    rotation ``start (B, 3, 3)`` at ``times[:, 0]``, with the root-frame ``inertia (B, N,
    3, 3)`` and ``own`` momentum ``(B, N, 3)`` at the times (:func:`root_frame_momentum`;
    module doc for the integration)."""
    # The stages need only R^T L, the momentum in the stage's root frame: turning it by
    # the stage's rotation vector costs a few vector products, where the stage's matrix
    # and its product cost twice that (the steps' rotations are the integrator's cost).
    inverse = torch.linalg.inv(inertia)
    inverse_mid = (0.5 * (inverse[:, 1:] + inverse[:, :-1])).unbind(1)
    own_mid = (0.5 * (own[:, 1:] + own[:, :-1])).unbind(1)
    steps = (times[:, 1:] - times[:, :-1])[:, :, None].unbind(1)
    inverses, owns = inverse.unbind(1), own.unbind(1)

    def rate(local: Tensor, inv: Tensor, h: Tensor) -> Tensor:
        return (inv @ (local - h)[..., None])[..., 0]

    def corrected(theta: Tensor, local: Tensor, inv: Tensor, h: Tensor) -> Tensor:
        # The stage's rate in the step's exponential coordinates: the inverse of the
        # exponential map's derivative, to the two brackets a fourth order needs.
        w = rate(rotate_by_vector(-theta, local), inv, h)
        twist: Tensor = torch.linalg.cross(theta, w, dim=-1)
        bracket: Tensor = torch.linalg.cross(theta, twist, dim=-1)
        return w + 0.5 * twist + bracket / 12.0

    rotations = [start]
    for k, step in enumerate(steps):
        R = rotations[-1]
        local = (angular_momentum[:, None, :] @ R)[:, 0]  # R^T L
        k1 = rate(local, inverses[k], owns[k])
        k2 = corrected(0.5 * step * k1, local, inverse_mid[k], own_mid[k])
        k3 = corrected(0.5 * step * k2, local, inverse_mid[k], own_mid[k])
        k4 = corrected(step * k3, local, inverses[k + 1], owns[k + 1])
        increment = step * (k1 + 2.0 * k2 + 2.0 * k3 + k4) / 6.0
        rotations.append(R @ rotation_vector_to_matrix(increment))
    return torch.stack(rotations, dim=1)
