"""Constraints of the paper's Section 4.3, batched: ``c_E(x) = 0`` and ``c_I(x) <= 0``.

User constraints: start and end poses, projected into the space (``A(0)`` and ``A(T)``
equal the projections of the poses, the root at their positions, the knee swivels and
heel lifts the poses'), contacts (met
exactly by IK; what IK cannot reach is an inequality), the peak height of the centre of
mass in flight, the centre of mass's velocity continuous at lift-off and touchdown (its
position is, by construction). Physics: in flight the angular momentum about the centre
of mass is conserved (second stage only; by construction, :mod:`solver.flight`: the
flight's rotation must meet the stance's at touchdown with the same angular momentum); in stance the
ground force of each foot after the Ko-Badler split pushes and stays in the friction cone,
and the total centre of pressure lies inside the support polygon of the feet down (the
aggregate-force constraints of Fang and Pollard 2003, which the paper follows; second
stage, or both with ``stage1_ground_forces``); and (second stage) every limited joint's
torque magnitude stays within :mod:`solver.limits`. The body stays above the ground:
every joint above the ankles keeps its centre :data:`CLEARANCE` above it (without this,
a long stance sank the pelvis 26 cm through the floor, the legs folded above the feet).
Forces are scaled by body weight, torques by body weight x 1 m (the limits by
themselves), lengths are metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from solver.dynamics import InverseDynamicsResult, dynamics_layout, momentum
from solver.ground import (
    HEEL,
    above_feet,
    direction_margins,
    heel_lift_support,
    pressure_moment,
    support_points,
)
from solver.objective import G, StanceGround, actuated_torques, stance_ground
from solver.obstacles import leg_points, obstacle_boxes, signed_distance
from solver.problem import (
    HALF_TURN_FADE,
    MAX_HEEL_LIFT,
    Problem,
    Trajectory,
    heel_contact_feet,
    heel_lift_floors,
    key_pose_rows,
    split_unknowns,
)
from solver.timing import MIN_RATE

SOFTMAX_SHARPNESS = 200.0  # 1/m: the soft maximum of COM height is within ~5 mm of the max
# Metres: a joint's centre lies inside the body, this far at least from its surface.
CLEARANCE = 0.05


@dataclass(frozen=True)
class Constraints:
    """``(B, m)`` each: equalities and inequalities, with family names per column."""

    eq: Tensor
    ineq: Tensor
    eq_families: tuple[str, ...]
    ineq_families: tuple[str, ...]


def _pose_coefficients(problem: Problem, mean: Tensor, pose: Tensor) -> Tensor:
    """``B^T (Q_pose - Qm)``: ``(B, d)`` of poses ``(B', C)`` and means ``(B, n)``."""
    index = torch.tensor(problem.basis.channel_index)
    B_ = torch.tensor(problem.basis.B, dtype=mean.dtype)
    return (pose[:, index] - mean) @ B_


def pose_leg_targets(problem: Problem, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
    """The start and end poses' knee swivels and heel lifts ``(B', 2, 4)`` (left, right)
    held within the heel lifts' bounds, and how much each of the four counts there
    ``(2, 4)``: the share of the legs' IK correction at the first and last sample (1 on
    a foot down, fading to 0 in the air, :func:`solver.problem.blend_layout`).

    Why: a foot in the air takes its angles from the space, and its IK parameters from
    the last stance fade out; a run sketched from 09_01 ends with its left foot up and
    its heel 86 deg above its toe, past the 60 deg bound on the heel lift's control
    points, and the row asking for it stayed 0.46 rad violated through stage 1."""
    ends = problem.end_legs.to(dtype).clone()
    for side, floor in enumerate(heel_lift_floors(problem)):
        ends[..., 2 + side] = ends[..., 2 + side].clamp(min=floor, max=MAX_HEEL_LIFT)
    share = problem.blend_weight.sum(0)[[0, -1]].to(dtype)  # (2 ends, 2 sides)
    return ends, share.repeat(1, 2)


def pose_constraints(problem: Problem, x: Tensor, motion: Trajectory) -> tuple[Tensor, list[str]]:
    u = split_unknowns(problem, x)
    M = problem.spline.to(x.dtype)
    legs = torch.cat((u.swivel, u.pitch), dim=-1)  # (B, K, 4)
    ends, share = pose_leg_targets(problem, x.dtype)
    parts = [
        motion.coefficients[:, 0] - _pose_coefficients(problem, u.mean, problem.start),
        motion.coefficients[:, -1] - _pose_coefficients(problem, u.mean, problem.end),
        motion.q[:, 0, :3] - problem.start[:, :3],
        motion.q[:, -1, :3] - problem.end[:, :3],
        share[0] * (M[0] @ legs - ends[:, 0]),
        share[1] * (M[-1] @ legs - ends[:, 1]),
    ]
    names = (
        ["start_pose"] * problem.d
        + ["end_pose"] * problem.d
        + ["start_root"] * 3
        + ["end_root"] * 3
        + ["start_pose"] * 4
        + ["end_pose"] * 4
    )
    if problem.separate_heading:  # the root's heading at the ends, radians
        ends_heading = u.heading @ M[[0, -1]].T - problem.headings[:, :2].to(x.dtype)
        parts.append(ends_heading)
        names += ["start_pose", "end_pose"]
    if problem.separate_tumble:  # and its tumble, radians
        parts.append(u.tumble @ M[[0, -1]].T - problem.tumbles[:, :2].to(x.dtype))
        names += ["start_pose", "end_pose"]
    return torch.cat(parts, dim=-1), names


def key_pose_constraints(problem: Problem, x: Tensor) -> tuple[Tensor, list[str]]:
    """The PCA coefficients at each key pose's time equal its pose's (Section 4.3):
    ``(B, P d)``."""
    u = split_unknowns(problem, x)
    P = problem.key_spline.shape[0]
    if P == 0:
        return x.new_zeros((x.shape[0], 0)), []
    spline_rows = key_pose_rows(problem, u.durations)  # (B, P, K)
    at_keys = spline_rows @ u.coefficients  # (B, P, d)
    index = torch.tensor(problem.basis.channel_index)
    B_ = torch.tensor(problem.basis.B, dtype=x.dtype)
    wanted = (problem.key_poses[:, :, index].to(x.dtype) - u.mean[:, None]) @ B_
    rows, names = (at_keys - wanted).flatten(1), ["key_pose"] * (P * problem.d)
    if problem.separate_heading:  # the root's heading at each key time, radians
        heading = (spline_rows @ u.heading[..., None])[..., 0] - problem.headings[:, 2:]
        rows, names = torch.cat((rows, heading), -1), names + ["key_pose"] * P
    if problem.separate_tumble:
        tumble = (spline_rows @ u.tumble[..., None])[..., 0] - problem.tumbles[:, 2:]
        rows, names = torch.cat((rows, tumble), -1), names + ["key_pose"] * P
    return rows, names


def continuity_constraints(motion: Trajectory) -> tuple[Tensor, list[str]]:
    """The stance centre of mass moves at its flight parabola's velocity at lift-off and
    touchdown (m/s): no impulse there."""
    gap = motion.velocity_gap.flatten(1)
    return gap, ["flight_velocity"] * gap.shape[1]


def spin_constraints(problem: Problem, motion: Trajectory) -> tuple[Tensor, list[str]]:
    """At each touchdown the flight's rotation, which conserves the lift-off's angular
    momentum (:mod:`solver.flight`), meets the stance's (radians), and the stance goes
    on with that angular momentum (body weight x 1 m x 1 s): no impulse there."""
    if problem.flights and motion.spin_gap.shape[1] != problem.flights:
        raise ValueError("the flight constraints need the trajectory's conserved flights")
    names = (["flight_rotation"] * 3 + ["flight_angular_momentum"] * 3) * problem.flights
    return motion.spin_gap.flatten(1), names


def spin_bound_constraints(problem: Problem, motion: Trajectory) -> tuple[Tensor, list[str]]:
    """Each touchdown's rotation mismatch short of :data:`solver.problem.HALF_TURN_FADE`
    (``(angle^2 - fade^2) / (2 fade) <= 0``, radians near the bound; smooth where the
    angle is, unlike the angle itself at zero): beyond it the flight spreads only part
    of the mismatch (:func:`solver.problem._short_of_half_turn`), and the rotation
    vector, hence the `flight_rotation` rows, flips at a half turn."""
    squared = (motion.spin_gap[:, :, 0] ** 2).sum(-1)  # (B, F)
    bound = (squared - HALF_TURN_FADE**2) / (2.0 * HALF_TURN_FADE)
    return bound, ["flight_rotation_bound"] * bound.shape[1]


def height_constraint(
    problem: Problem, dynamics: InverseDynamicsResult
) -> tuple[Tensor, list[str]]:
    # One structure asks a height of every job or of none (solver.problem.structure_key).
    if problem.spec.controls.jump_height_m is None or not bool(problem.flight.any()):
        return dynamics.root_force[:, :0, 0], []
    height = momentum(problem.body, dynamics.kinematics).com[:, problem.flight, 1]
    soft_max = torch.logsumexp(SOFTMAX_SHARPNESS * height, dim=-1) / SOFTMAX_SHARPNESS
    return (soft_max - problem.jump_height.to(soft_max.dtype))[:, None], ["jump_height"]


def ground_constraints(
    problem: Problem, dynamics: InverseDynamicsResult, ground: StanceGround
) -> tuple[Tensor, list[str]]:
    """Per stance sample: each foot down pushes and stays in the friction cone (feet in
    the air get inactive values, -1), and the ground's total centre of pressure lies
    inside the support polygon, the convex hull of the soles down: one row per normal
    direction of a pair of the 8 corners and per fixed direction
    (:func:`solver.ground.direction_margins`, continuous where the hull's choice of
    edges is not), blended toward the inactive value as far as the row does not count
    (pairs with a corner of a foot in the air, vanishing pairs). ``(B, S_stance (4 +
    72))``."""
    stance = problem.down.any(-1)
    split = ground.wrenches
    weight = problem.body.total_mass * G
    fy = split.force[..., 1] / weight
    ft2 = (split.force[..., [0, 2]] / weight).pow(2).sum(-1)
    mu = problem.spec.solver.friction
    down = problem.down[None]
    inactive = -torch.ones_like(fy)
    feet = torch.cat(
        [torch.where(down, -fy, inactive), torch.where(down, ft2 - mu * mu * fy * fy, inactive)],
        dim=-1,
    )  # (B, S, 4)
    corners = _support_corners(problem, dynamics, ground)
    points, valid = support_points(corners, down)
    moment, normal = pressure_moment(split, ground.centre)
    margins, counts = direction_margins(moment, normal, points, valid)
    cop = counts * (-margins / weight) - (1.0 - counts)  # (B, S, 56 + 16), inactive -1
    stacked = torch.cat([feet, cop], dim=-1)[:, stance]
    names = ["ground_push"] * 2 + ["friction_cone"] * 2 + ["cop_in_support"] * cop.shape[-1]
    return stacked.flatten(1), names * stacked.shape[1]


def _support_corners(
    problem: Problem, dynamics: InverseDynamicsResult, ground: StanceGround
) -> Tensor:
    """World corners ``(B, S, 2, 4, 3)`` of both feet's support polygons at their heel
    lifts and contact parts."""
    k = dynamics.kinematics
    out = []
    for side, foot in enumerate(problem.feet):
        row = k.joints.index(foot.joint)
        _, local = heel_lift_support(
            foot, ground.pitch[..., side].to(k.origin.dtype), problem.contact_part[:, side]
        )
        out.append(
            k.origin[..., row, None, :]
            + (k.rotation[..., row, None, :, :] @ local[..., None])[..., 0]
        )
    return torch.stack(out, dim=-3)


# The solve holds joint torques to this fraction of their limits: a landing's knee torque
# peaks between samples (measured on a 30 Hz grid: 254 N m at 120 fps where the samples on
# either side held 220 and the 240 N m limit).
TORQUE_MARGIN = 0.9


def torque_constraints(
    problem: Problem, dynamics: InverseDynamicsResult, ground: StanceGround
) -> tuple[Tensor, list[str]]:
    """``|tau_j| / (m L_j) - 1 <= 0`` at every sample for every limited joint, with
    the ground's reaction on the feet (the torques of Equation 6), ``m`` the
    :data:`TORQUE_MARGIN`: ``(B, S L)`` (:func:`torque_excess`)."""
    limits = problem.torque_limits
    joints = list(dynamics_layout(problem.body).joints)[1:]
    columns = [joints.index(j) for j in limits.joints]
    torque = actuated_torques(problem, dynamics, ground.wrenches)[..., columns, :]
    bound = TORQUE_MARGIN * torch.tensor(limits.limits, dtype=torque.dtype)
    excess = torque_excess(torque, bound).flatten(1)
    return excess, ["torque_limit"] * excess.shape[1]


def torque_excess(torque: Tensor, bound: Tensor) -> Tensor:
    """``|tau| / bound - 1`` of torques ``(..., L, 3)`` N m against ``bound (L,)`` N m:
    ``(..., L)``, <= 0 within the limit, growing linearly beyond it.

    Linear, not the squared ratio: the augmented Lagrangian squares a violated row, so a
    squared ratio grew as the fourth power of the torque: the 2 s jump's stage 2
    starts from a landing with the ankles at 6.3 times their limit, a row of 39 instead
    of 5.3. On that stage (from one stage-1 solution, 3000 iterations) the linear rows
    ended at violation 8.0e-4, objective 324, stationarity 27; the squared ones at
    1.15e-3, 378, 116. The epsilon keeps the gradient finite at zero torque."""
    ratio = torque / bound[:, None]
    return torch.sqrt((ratio * ratio).sum(-1) + 1e-12) - 1.0


def clearance_constraints(
    problem: Problem, dynamics: InverseDynamicsResult
) -> tuple[Tensor, list[str]]:
    """``CLEARANCE - y <= 0`` for every joint above the ankles at every sample (m)."""
    k = dynamics.kinematics
    rows = above_feet(problem.skeleton, problem.feet, k.joints)
    gap = CLEARANCE - k.origin[..., rows, 1]  # (B, S, R')
    return gap.flatten(1), ["ground_clearance"] * gap[0].numel()


def swing_foot_constraints(
    problem: Problem, dynamics: InverseDynamicsResult
) -> tuple[Tensor, list[str]]:
    """``-y <= 0`` for the heel and the toe of every foot in the air (m): a swinging foot
    does not pass through the ground (a foot down stands on it by its IK)."""
    k = dynamics.kinematics
    heights = []
    for side, foot in enumerate(problem.feet):
        up = ~problem.down[:, side]
        if not bool(up.any()):
            continue
        row = k.joints.index(foot.joint)
        R, origin = k.rotation[:, up, row], k.origin[:, up, row]  # (B, S_up, 3, 3), (B, S_up, 3)
        for point in (foot.heel, foot.toe):
            local = torch.tensor(point, dtype=origin.dtype)
            heights.append((origin + (R @ local[:, None])[..., 0])[..., 1])
    if not heights:
        return k.origin[:, :, 0, 0][:, :0], []
    values = -torch.cat(heights, dim=-1)
    return values, ["swing_foot"] * values.shape[1]


def obstacle_constraints(
    problem: Problem, dynamics: InverseDynamicsResult
) -> tuple[Tensor, list[str]]:
    """``clearance - distance <= 0`` (m) for the legs' points (:func:`solver.obstacles.
    leg_points`) and every obstacle at every sample: the legs step over the boxes."""
    obstacles = problem.spec.obstacles
    k = dynamics.kinematics
    if not obstacles:
        return k.origin[:, :, 0, 0][:, :0], []
    boxes = obstacle_boxes(obstacles, k.origin.dtype)
    points = leg_points(problem.skeleton, problem.feet, k.joints, k.rotation, k.origin)
    gap = problem.spec.solver.obstacle_clearance_m - signed_distance(points, boxes)
    return gap.flatten(1), ["obstacle"] * gap[0].numel()


def reach_constraints(motion: Trajectory) -> tuple[Tensor, list[str]]:
    flat = motion.reach_excess.flatten(1)
    return flat, ["contact_reach"] * flat.shape[1]


def clock_rate_constraints(problem: Problem, motion: Trajectory) -> tuple[Tensor, list[str]]:
    """With open phase durations, the warp's clock rates at the phase centres stay at
    least :data:`~solver.timing.MIN_RATE` (time runs forward; :mod:`solver.timing`),
    and every key pose's time falls within the motion (seconds)."""
    if not problem.open_phases:
        return motion.durations[:, :0], []
    rates = motion.durations @ problem.node_rates.to(motion.durations.dtype).T  # (B, P)
    keys = torch.tensor([k.time for k in problem.spec.key_poses], dtype=rates.dtype)
    late = keys[None, :] - motion.durations.sum(-1, keepdim=True)  # (B, P_keys)
    return (
        torch.cat((MIN_RATE - rates, late), -1),
        ["clock_rate"] * rates.shape[1] + ["key_time"] * late.shape[1],
    )


def pitch_sign_constraints(problem: Problem, motion: Trajectory) -> tuple[Tensor, list[str]]:
    """For a foot with heel contacts (its pitch has no bound, :func:`lower_bounds`): at
    its stance samples the heel is not below the toe (pitch >= 0) in whole and toe
    contacts, and the toes are not below the heel (pitch <= 0) in heel contacts."""
    rows = []
    for side, heel_contacts in enumerate(heel_contact_feet(problem)):
        if not heel_contacts:
            continue
        down = problem.down[:, side]
        on_heel = (problem.contact_part[:, side] == HEEL)[down]
        pitch = motion.pitch[:, down, side]
        rows.append(torch.where(on_heel, pitch, -pitch))
    values = torch.cat(rows, -1) if rows else motion.pitch[:, :0, 0]
    return values, ["pitch_sign"] * values.shape[1]


def knee_constraints(motion: Trajectory) -> tuple[Tensor, list[str]]:
    """Joint-angle limit of the stance knees (radians beyond the limit <= 0)."""
    flat = motion.knee_excess.flatten(1)
    return flat, ["knee_limit"] * flat.shape[1]


def constraints(
    problem: Problem,
    x: Tensor,
    motion: Trajectory,
    dynamics: InverseDynamicsResult,
    stage: int,
    ground: StanceGround | None = None,
) -> Constraints:
    """All constraints of a stage: 1 without, 2 with the torque limits and the
    aggregate-force constraints (flight momentum, ground forces), as the paper's Section
    4.3 found best; with the spec's ``solver.stage1_ground_forces`` the ground-force
    constraints are already in stage 1 and stage 2 adds the torque limits and the
    flight's momentum (``ground``: :func:`solver.objective.stance_ground` of the
    motions, when already computed). Stage 1's constraints come first in stage 2's, in
    the same order, so that stage 2 starts from stage 1's multipliers."""
    eq_parts = [
        pose_constraints(problem, x, motion),
        key_pose_constraints(problem, x),
        continuity_constraints(motion),
        height_constraint(problem, dynamics),
    ]
    ineq_parts = [
        reach_constraints(motion),
        knee_constraints(motion),
        clearance_constraints(problem, dynamics),
        clock_rate_constraints(problem, motion),
        pitch_sign_constraints(problem, motion),
        swing_foot_constraints(problem, dynamics),
        obstacle_constraints(problem, dynamics),
    ]
    early_ground = problem.spec.solver.stage1_ground_forces
    if stage == 2 or early_ground:
        ground = stance_ground(problem, dynamics, motion.pitch) if ground is None else ground
        ineq_parts.append(ground_constraints(problem, dynamics, ground))
    if stage == 2:
        assert ground is not None
        eq_parts.append(spin_constraints(problem, motion))
        ineq_parts.append(torque_constraints(problem, dynamics, ground))
        ineq_parts.append(spin_bound_constraints(problem, motion))
    return Constraints(
        eq=torch.cat([v for v, _ in eq_parts], -1),
        ineq=torch.cat([v for v, _ in ineq_parts], -1),
        eq_families=tuple(n for _, names in eq_parts for n in names),
        ineq_families=tuple(n for _, names in ineq_parts for n in names),
    )
