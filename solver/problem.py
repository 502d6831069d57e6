"""The low-dimensional motion problem of a job spec (the paper's Sections 4.1-4.2).

A motion is sampled on a uniform grid of ``S`` times over its phases. Its unknowns, per
job, are the B-spline control points of

* the pose's coordinates in the space ``C(t) = m + A(t)`` (``K x d``), with the PCA
  coefficients ``A(t)`` and ``Q(t) = Qm + B A(t)`` (Equation 1), where
* the mean pose ``Qm`` is not an unknown (``Qm(t) = P Q_pose(t) + B m``, held at the
  basis mean when the spec asks), where ``P = I - B B^T`` and ``Q_pose(t)`` moves
  linearly in time from the start pose to the end pose: the mean's part outside the
  space reaches no objective term but the small torque one and drifts when unknown (52
  degrees off the start and end poses in a long solve), one constant mean misses one of
  the two poses by half their difference outside the space (8 degrees RMS on a forward
  jump), and this one meets both in the full space where the pose constraints of
  Section 4.3 hold inside it; it has no acceleration. Inside the space only the prior
  (Equation 8) sees ``m``: the motion is the same for ``(m + e, A - e)``. So ``m`` is
  solved in closed form, the time average of the coordinates ``C(t)`` (the prior's
  minimizer over ``m``): the same optimum as with ``m`` unknown, without the seven
  directions of nearly zero curvature that stalled L-BFGS,
* the root position ``p(t)`` (``K x 3``),
* the knee swivel of each leg ``P(t)`` (``K x 2``, Section 4.2),
* with ``basis.heading: separate``, the root's heading ``h(t)`` (``K``): Section 4.1
  suggests taking the root orientation out of the space for large yaw changes; the
  basis then holds every pose with its root turned to face +Z, and the root's rotation
  is ``Ry(h(t)) R_free(t)`` (:func:`turned_root`), so that a space of turns up to 180
  degrees serves a full turn, which no interpolation inside it reaches.
* with ``basis.tumble: separate`` as well, the root's tumble ``p(t)`` (``K``): the
  rotation is ``Ry(h(t)) Rx(p(t)) R_free(t)``, the heading then that of the lateral
  axis (:func:`solver.rotation.without_heading_and_tumble`), so that a back flip's full
  circle wraps no angle of the space or the splines; with ``basis.tumble_axis:
  forward`` ``Ry(h(t)) Rz(p(t)) R_free(t)``, the heading that of the forward axis, for
  a side flip's.

At the samples where a foot is on the ground its leg's hip, knee and ankle angles are not
taken from the PCA space but from analytic IK (:mod:`solver.ik`) to the contact target,
so contacts hold exactly and the motion may leave the space there (Equations 3-4).

As in the paper, the root spline ``p(t)`` only counts in stance: in flight the centre of
mass follows a ballistic parabola and the root follows from that centre of mass and the
angles, so linear momentum changes by gravity alone by construction. The parabola is the
one through the stance motion's centre of mass at lift-off and at touchdown (which fixes
the lift-off velocity), so the motion's position is continuous by construction; its
velocity is continuous where the constraints say so (the stance centre of mass moves at
the parabola's velocity at lift-off and touchdown, :mod:`solver.constraints`): a jump
has no impulse at lift-off. In the second stage the root's rotation in flight is not its
splines' either: it keeps the stance's angular momentum at lift-off, integrated from the
lift-off rotation (:mod:`solver.flight`), and the constraints ask it to meet the stance's
rotation and angular momentum at touchdown; the first stage, free of the aggregate-force
constraints as Section 4.3 has it, follows the splines.

The samples divide every phase evenly at about ``sample_fps``, so that lift-off and
touchdown fall on samples; a sample on a phase boundary is in contact with every foot that
is down in either phase (the instant of lift-off or touchdown). Two more stance samples lie
:data:`PROBE_STEP` and twice that before each lift-off and after each touchdown: the
stance centre of mass's velocity there is then a derivative in time (to ~1e-4 m/s), not a
difference over a 30 Hz step, which a 120 fps motion showed as an impulse of up to
0.3 m/s.

Velocities and accelerations are finite differences on this grid, exact on quadratics,
for every channel alike (IK-driven and PCA-driven samples share one derivative rule)
and within one contact regime: the stencil of a stance sample never reaches into a flight,
so the acceleration at a lift-off or touchdown sample is the stance motion's own (the
ground force may drop to nothing at lift-off: acceleration is discontinuous there) and
the flight's stencils end on the boundary samples, whose positions the flights share.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace

import numpy as np
import torch
from torch import Tensor

from schemas.spec import ContactTarget, JobSpec
from solver.body import Body, build_body
from solver.check import PoseSource, database_poses, resolve_pose
from solver.database import MotionDatabase
from solver.differences import TIME_EPS, difference_weights
from solver.dynamics import GRAVITY, RelativeMotion, center_of_mass, dynamics_layout
from solver.flight import conserved_rotations, root_frame_momentum, world_angular_momentum
from solver.ground import HEEL, PART_CODES, FootGeometry, foot_geometry, foot_pitch
from solver.ik import (
    LegChain,
    ReachLimit,
    estimate_hinge_axis,
    knee_angle,
    leg_chain,
    leg_swivel,
    rodrigues,
    snap_axis,
    solve_leg,
)
from solver.kinematics import forward_kinematics, local_rotations
from solver.limits import TorqueLimits, torque_limits
from solver.motion import Motion
from solver.pca import Basis, build_basis, root_without_heading
from solver.rotation import (
    TUMBLE_AXES,
    axis_rotation,
    euler_alternative,
    euler_to_matrix,
    matrix_to_euler,
    matrix_to_quaternion,
    matrix_to_rotation_vector,
    quaternion_power,
    quaternion_to_matrix,
    rotation_rates,
    rotation_vector_to_matrix,
)
from solver.selection import select_basis_clips
from solver.skeleton import Skeleton
from solver.spline import UniformBSpline
from solver.timing import (
    Timing,
    key_rows,
    nominal_timing,
    warp_matrices,
    warped_timing,
)

SIDES = ("left", "right")
# Seconds over which a leg's IK correction fades after lift-off and before touchdown, so
# that leg angles do not jump where IK hands over to the PCA space.
BLEND_TIME = 0.1
# Radians of knee flexion allowed beyond the deepest of the basis clips.
KNEE_MARGIN = math.radians(10.0)
# Stance knees stay 10 degrees from straight (the captured jumps, walks and runs never
# straighten them further: 12-19 degrees at the least), with 1 mm of smoothing; near
# straight the knee angle is so sensitive to the hip-ankle distance (1/sin) that it
# makes the root unknowns some 10^4 times stiffer than the rest (solver.ik.ReachLimit).
REACH_LIMIT = ReachLimit(min_flexion=math.radians(10.0), softness=1e-3)


def blend_layout(times: np.ndarray, down: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """How the legs' IK corrections reach the samples where a foot is up.

    Returns each sample's nearest stance sample of each foot ``(S, 2)`` (where its
    targets come from), and ``index, weight (2, S, 2)``: the foot's last stance sample
    at or before the sample and its first at or after, with the weights of their IK
    corrections. In stance the sample itself with weights 1 and 0; in the air each
    stance's correction fades as ``g(dt) = exp(-(dt / BLEND_TIME)^2)`` from its end,
    and across a gap between two stances a quintic smoothstep ``s(u)`` of the gap's
    fraction ``u`` hands the one over to the other (``g (1 - s)`` and ``g s``), so the
    correction moves with two continuous derivatives through the air. (Taking the
    nearest stance's correction alone switched it in mid-flight: a step of ``g`` at half
    the gap, 0.8 % of the correction in a 0.44 s flight, a leg's angular momentum
    jumping by about 1 % of body weight x 1 m there, and 78 % in a run's 0.1 s flight.)
    Before a foot's first stance and after its last, the one neighbour's fade alone."""
    S = len(times)
    samples = np.arange(S)
    nearest = np.tile(samples[:, None], (1, 2))
    index = np.tile(samples[None, :, None], (2, 1, 2))
    weight = np.zeros((2, S, 2))
    for side in range(2):
        stance = np.flatnonzero(down[:, side])
        if stance.size == 0:
            continue
        nearest[:, side] = stance[np.abs(times[:, None] - times[stance][None, :]).argmin(axis=1)]
        before = np.searchsorted(stance, samples, side="right") - 1
        after = np.searchsorted(stance, samples, side="left")
        has_before, has_after = before >= 0, after < stance.size
        prev = stance[before.clip(min=0)]
        following = stance[after.clip(max=stance.size - 1)]
        fade_prev = np.where(has_before, np.exp(-(((times - times[prev]) / BLEND_TIME) ** 2)), 0.0)
        fade_next = np.where(
            has_after, np.exp(-(((times[following] - times) / BLEND_TIME) ** 2)), 0.0
        )
        gap = times[following] - times[prev]
        both = has_before & has_after & (gap > 0)
        u = np.where(both, (times - times[prev]) / np.where(both, gap, 1.0), 0.0)
        handed = u**3 * (10.0 - 15.0 * u + 6.0 * u**2)
        index[0, :, side], index[1, :, side] = prev, following
        weight[0, :, side] = fade_prev * np.where(both, 1.0 - handed, 1.0)
        weight[1, :, side] = fade_next * np.where(both, handed, np.where(has_before, 0.0, 1.0))
    return nearest, index, weight


@dataclass(frozen=True, eq=False)
class Problem:
    """Everything constant about one job, built once (see module doc).

    times: ``(S,)`` seconds on the nominal grid (every open phase at its nominal
    duration); clock, rate, rate_slope: ``(S, P)`` the linear maps from the phases'
    durations to each sample's physical time, ``dt/dtau`` and ``d2t/dtau2``, and
    node_rates: ``(P, P)`` to the rates at the phase centres (:mod:`solver.timing`);
    quadrature: ``(S,)`` trapezoid weights (seconds) of the integrals of Equations 6-8
    on the nominal grid; d1, d2: ``(S, S)`` first and second difference matrices on
    ``times``; down: ``(S, 2)`` bool, feet in contact per sample; contact_part: ``(S, 2)``
    the part of each foot down (:data:`solver.ground.PART_CODES`: whole, toe or heel);
    flight: ``(S,)`` bool, no foot down; flight_phase: ``(S,)`` the flight (``0..F-1``) each flight
    sample is in, -1 elsewhere; flight_window: ``(F, 2)`` seconds of lift-off and
    touchdown; lift_off, touchdown: ``(F,)`` their samples; velocity_stencil,
    velocity_weights: ``(F, 2, 3)`` the stance samples of the one-sided velocity
    differences ending at each lift-off and starting at each touchdown, and their
    weights; spline: ``(S, K)``
    evaluation matrix; targets: ``(B', S, 2, 3)`` world support centres of the feet (where a
    foot is up: those of its nearest stance sample); facing: ``(B', S, 2)`` radians;
    blend_index, blend_weight: ``(2, S, 2)`` each sample's last stance sample of each
    foot before it and first after it, and the weights of those stances' IK corrections
    there (:func:`blend_layout`: 1 and 0 in stance, fading over :data:`BLEND_TIME` in the
    air); start, end: ``(B', C)`` channels of the start and end
    poses (metres, radians); end_legs: ``(B', 2, 4)`` the start and end poses' knee
    swivels and heel lifts (left, right); initial: ``(B', N)`` the initial guesses;
    knee_limit: radians of each knee's largest stance flexion; mean_outside: ``(B', n)``
    the mean pose outside the space halfway through the motion, outside_drift:
    ``(B', n)`` its change from the start to the end (module doc); torque_limits: the
    limited joints and their limits; key_poses: ``(B', P, C)`` channels of the spec's
    key poses; key_spline: ``(P, K)`` the spline's evaluation rows at their times;
    jump_height: ``(B',)`` metres, the requested peak COM height (NaN: none);
    headings: ``(B', 2 + P)`` radians, the root headings of the start, end and key poses,
    unwrapped along the motion (used when the basis takes the heading out: then
    ``start``, ``end`` and ``key_poses`` hold the poses without it); tumbles: ``(B', 2 +
    P)`` radians, their tumbles the same way (zero unless the basis takes it out).

    ``B'`` is 1 for one job's problem and B for a stack of jobs of one structure
    (:func:`stack_problems`), which differ only in those per-job fields; everything else
    is shared.
    """

    spec: JobSpec
    skeleton: Skeleton
    body: Body
    basis: Basis
    feet: tuple[FootGeometry, FootGeometry]
    legs: tuple[LegChain, LegChain]
    times: Tensor
    clock: Tensor
    rate: Tensor
    rate_slope: Tensor
    node_rates: Tensor
    quadrature: Tensor
    d1: Tensor
    d2: Tensor
    down: Tensor
    contact_part: Tensor
    flight: Tensor
    flight_phase: Tensor
    flight_window: Tensor
    lift_off: Tensor
    touchdown: Tensor
    velocity_stencil: Tensor
    velocity_weights: Tensor
    spline: Tensor
    targets: Tensor
    facing: Tensor
    blend_index: Tensor
    blend_weight: Tensor
    start: Tensor
    end: Tensor
    initial: Tensor
    fixed_mean: bool
    knee_limit: tuple[float, float]
    end_legs: Tensor
    mean_outside: Tensor
    outside_drift: Tensor
    torque_limits: TorqueLimits
    key_poses: Tensor
    key_spline: Tensor
    jump_height: Tensor
    headings: Tensor
    tumbles: Tensor

    @property
    def separate_heading(self) -> bool:
        """Whether the root's heading is an unknown spline of its own (the basis holds
        poses without it)."""
        return self.basis.separate_heading

    @property
    def separate_tumble(self) -> bool:
        """Whether the root's tumble (its turn about the level lateral axis, or about the
        forward axis: ``basis.tumble_axis``) is an unknown spline of its own too."""
        return self.basis.separate_tumble

    @property
    def jobs(self) -> int:
        """B': 1 for one job's problem, B for a stack of jobs (:func:`stack_problems`)."""
        return int(self.initial.shape[0])

    @property
    def samples(self) -> int:
        return int(self.times.shape[0])

    @property
    def control_points(self) -> int:
        return int(self.spline.shape[1])

    @property
    def flights(self) -> int:
        return int(self.flight_window.shape[0])

    @property
    def d(self) -> int:
        return self.basis.d

    @property
    def n(self) -> int:
        return len(self.basis.channel_index)

    def sizes(self) -> dict[str, int]:
        """Unknown block sizes, in the order of the unknown vector."""
        K = self.control_points
        sizes = {
            "coefficients": K * self.d,
            "root": K * 3,
            "swivel": K * 2,
            "pitch": K * 2,
        }
        if self.separate_heading:
            sizes["heading"] = K
        if self.separate_tumble:
            sizes["tumble"] = K
        if self.open_phases:
            sizes["durations"] = len(self.open_phases)
        return sizes

    @property
    def open_phases(self) -> tuple[int, ...]:
        """The phases whose durations are unknowns (:func:`open_phases`)."""
        return open_phases(self.spec)

    @property
    def num_unknowns(self) -> int:
        return sum(self.sizes().values())


@dataclass(frozen=True)
class Unknowns:
    """The unknown vector split into its blocks, batched: coefficients ``(B, K, d)`` (the
    control points of ``A(t)``), mean ``(B, n)`` (``Qm`` halfway through the motion),
    root ``(B, K, 3)``, swivel ``(B, K, 2)``, pitch ``(B, K, 2)`` (the feet's heel lift
    about the toe, radians, >= 0: :func:`lower_bounds`), heading ``(B, K)`` radians (empty
    ``(B, 0)`` when the basis holds the heading), tumble ``(B, K)`` radians (empty when
    the basis holds it), durations ``(B, P)`` seconds of every
    phase (the spec's where fixed); timing: the samples' physical time under them."""

    coefficients: Tensor
    mean: Tensor
    root: Tensor
    swivel: Tensor
    pitch: Tensor
    heading: Tensor
    tumble: Tensor
    durations: Tensor
    timing: Timing


def split_unknowns(problem: Problem, x: Tensor) -> Unknowns:
    """``x: (B, N)`` -> :class:`Unknowns`.

    With the mean unknown, the coefficient block holds the control points of the pose's
    coordinates in the space ``C(t) = m + A(t)`` and the mean's part ``m`` is their
    time average (the module doc says why)."""
    sizes = problem.sizes()
    parts = dict(zip(sizes, torch.split(x, list(sizes.values()), dim=-1), strict=True))
    B, K = x.shape[0], problem.control_points
    durations, timing = phase_timing(problem, parts.get("durations", x.new_zeros(B, 0)))
    coefficients = parts["coefficients"].reshape(B, K, problem.d)
    if problem.fixed_mean:
        mean = torch.tensor(problem.basis.mean, dtype=x.dtype).expand(B, -1)
    else:
        if timing.warped:
            weights = time_average(problem, timing)
            average = (weights[:, None, :] @ coefficients)[:, 0]  # (B, d)
        else:
            average = time_average(problem).to(x.dtype) @ coefficients  # (B, d)
        coefficients = coefficients - average[:, None, :]
        mean = (
            problem.mean_outside.to(x.dtype)
            + average @ torch.tensor(problem.basis.B, dtype=x.dtype).T
        )
    return Unknowns(
        coefficients=coefficients,
        mean=mean,
        root=parts["root"].reshape(B, K, 3),
        swivel=parts["swivel"].reshape(B, K, 2),
        pitch=parts["pitch"].reshape(B, K, 2),
        heading=parts["heading"] if "heading" in parts else x.new_zeros(B, 0),
        tumble=parts["tumble"] if "tumble" in parts else x.new_zeros(B, 0),
        durations=durations,
        timing=timing,
    )


def phase_timing(problem: Problem, open_durations: Tensor) -> tuple[Tensor, Timing]:
    """Every phase's duration ``(B, P)`` (the open ones from ``open_durations (B, P_open)``)
    and the samples' physical time under them (:mod:`solver.timing`)."""
    B = open_durations.shape[0]
    nominal = torch.tensor(nominal_durations(problem.spec), dtype=open_durations.dtype)
    durations = nominal.expand(B, -1)
    if not problem.open_phases:
        return durations, nominal_timing(problem.times.to(open_durations.dtype), B)
    durations = durations.index_copy(1, torch.tensor(problem.open_phases), open_durations)
    return durations, warped_timing(problem.clock, problem.rate, problem.rate_slope, durations)


def key_pose_rows(problem: Problem, durations: Tensor) -> Tensor:
    """``(B, P, K)`` the spline's rows at the key poses' times under the phases'
    ``durations (B, phases)``: fixed ones without open phases, else moving with the
    warp (:func:`solver.timing.key_rows`)."""
    B = durations.shape[0]
    fixed = problem.key_spline.to(durations.dtype)
    if not problem.open_phases or fixed.shape[0] == 0:
        return fixed.expand(B, -1, -1)
    spline = UniformBSpline(problem.control_points, 0.0, float(problem.times[-1]))
    times = np.array([k.time for k in problem.spec.key_poses], dtype=np.float64)
    rows, _ = key_rows(spline, phase_bounds(problem.spec), times, durations)
    return rows


def sample_weights(problem: Problem, timing: Timing) -> Tensor:
    """``(B, S)`` seconds: the trapezoid weights of the integrals in physical time."""
    return problem.quadrature.to(timing.rate.dtype) * timing.rate


def time_average(problem: Problem, timing: Timing | None = None) -> Tensor:
    """Weights of the spline's control points in its average over the motion (the
    trapezoid rule on the samples, in physical time under ``timing``), summing to 1:
    ``(K,)``, or ``(B, K)`` with a timing."""
    if timing is None:
        weights = problem.quadrature @ problem.spline
        return weights / weights.sum()
    batched = sample_weights(problem, timing) @ problem.spline.to(timing.rate.dtype)
    return batched / batched.sum(-1, keepdim=True)


def _block_bounds(
    problem: Problem, durations: list[float], fill: Mapping[str, float | Tensor]
) -> Tensor:
    """``(N,)``: ``durations`` for the open phases' block, ``fill[name]`` for each other
    block (one number for all its entries, or the block's own values)."""
    blocks = []
    for name, size in problem.sizes().items():
        value = fill[name]
        if name == "durations":
            blocks.append(float_tensor(durations))
        elif isinstance(value, Tensor):
            blocks.append(value.to(torch.float64))
        else:
            blocks.append(torch.full((size,), float(value), dtype=torch.float64))
    return torch.cat(blocks)


def heel_contact_feet(problem: Problem) -> tuple[bool, bool]:
    """Whether each foot (left, right) has a heel contact somewhere in the motion."""
    on_heel = (problem.contact_part == HEEL).any(0)
    return bool(on_heel[0]), bool(on_heel[1])


def heel_lift_floors(problem: Problem) -> tuple[float, float]:
    """The lowest heel lift of each foot's control points (left, right): 0 (the heel never
    below the toe's level) for a foot without heel contacts, unbounded for one with them
    (there the sign is a constraint per sample)."""
    left, right = (-math.inf if heel else 0.0 for heel in heel_contact_feet(problem))
    return left, right


def lower_bounds(problem: Problem) -> Tensor:
    """``(N,)`` lower bounds of the unknowns: the pitch block's control points >= 0 (a
    B-spline lies in the hull of its control points, so the heel never goes below the
    toe's level) for a foot without heel contacts (with them the sign is a constraint
    per sample, :func:`solver.constraints.pitch_sign_constraints`), the swivel block's
    >= minus :func:`swivel_limits`, the open phases' ``min_duration``, -inf elsewhere."""
    fill: dict[str, float | Tensor] = dict.fromkeys(problem.sizes(), -math.inf)
    floors = heel_lift_floors(problem)
    fill["pitch"] = torch.tensor(floors, dtype=torch.float64).repeat(problem.control_points)
    fill["swivel"] = -swivel_limits(problem).repeat(problem.control_points)
    phases = problem.spec.phases
    return _block_bounds(problem, [phases[i].min_duration for i in problem.open_phases], fill)


# Radians: the most a foot in contact lifts its heel. The captured jumps lift theirs at
# most 42 deg while the toes are down (13_11, 13_13, 13_39-13_42; 28 deg at the 99th
# percentile); without a bound a stage 1 of the 2 s jump landed on both toe tips at
# 90 deg, the soles seen edge-on, which stage 2's ground and torque rows must undo.
MAX_HEEL_LIFT = math.radians(60.0)


def upper_bounds(problem: Problem) -> Tensor:
    """``(N,)`` upper bounds of the unknowns: the pitch block's control points <=
    :data:`MAX_HEEL_LIFT` (the spline stays in their hull), the swivel block's <=
    :func:`swivel_limits`, the open phases' ``max_duration``, +inf elsewhere."""
    fill: dict[str, float | Tensor] = dict.fromkeys(problem.sizes(), math.inf)
    fill["pitch"] = MAX_HEEL_LIFT
    fill["swivel"] = swivel_limits(problem).repeat(problem.control_points)
    phases = problem.spec.phases
    return _block_bounds(problem, [phases[i].max_duration for i in problem.open_phases], fill)


# Radians: the most a knee swivels either way about its hip-ankle axis. The captured
# clips of the examples swivel theirs at most 50 deg (jumps, turning jumps, runs, walks,
# the leap and its jump-overs, the back flip: every fourth frame measured); without a
# bound the leap's stage 2 swung both knees past 180 deg, pointing backward, with an
# ankle corrected by 167 deg at lift-off and the hips at 1637 N m.
MAX_SWIVEL = math.radians(90.0)
# Radians: the room left beyond a start or end pose's own swivel where that is wider.
SWIVEL_MARGIN = math.radians(10.0)


def swivel_limits(problem: Problem) -> Tensor:
    """``(2,)`` radians, left and right: how far each knee's swivel control points may
    go either way, :data:`MAX_SWIVEL` or, where a start or end pose of the problem's
    jobs swivels that leg farther (the side flip 90_08 reads up to 179 deg, its knees
    nearly straight, where the swivel is barely defined), that pose's swivel and
    :data:`SWIVEL_MARGIN`: one limit for a stack of jobs, as they share their bounds."""
    widest = problem.end_legs[..., :2].abs().amax(dim=(0, 1))  # (2,)
    return torch.clamp(widest + SWIVEL_MARGIN, min=MAX_SWIVEL).to(torch.float64)


# -- building a problem ---------------------------------------------------------------

# Seconds between the stance samples next to a lift-off or touchdown (module doc).
PROBE_STEP = 1.0 / 600.0


def nominal_durations(spec: JobSpec) -> np.ndarray:
    """``(P,)`` seconds: each phase's duration, an open one's the middle of its bounds
    (the grid the problem is built on; :mod:`solver.timing`)."""
    return np.array(
        [
            0.5 * (p.min_duration + p.max_duration) if p.duration is None else float(p.duration)
            for p in spec.phases
        ],
        dtype=np.float64,
    )


def open_phases(spec: JobSpec) -> tuple[int, ...]:
    """The phases whose durations are unknowns of the solve."""
    return tuple(i for i, p in enumerate(spec.phases) if p.duration is None)


def phase_bounds(spec: JobSpec) -> np.ndarray:
    """``(P + 1,)`` start times of the phases and the end time, seconds, on the nominal
    grid (:func:`nominal_durations`)."""
    return np.cumsum(np.concatenate(([0.0], nominal_durations(spec))))


def phase_samples(spec: JobSpec) -> np.ndarray:
    """Sample times ``(S,)``: every phase divided evenly at about ``spec.solver.sample_fps``
    (a flight into at least two steps, so it has an inner sample), boundaries included,
    and on the stance side of every lift-off and touchdown the probe samples
    :data:`PROBE_STEP` and twice that away (module doc)."""
    bounds = phase_bounds(spec)
    pieces = [np.zeros(1)]
    for i, (phase, t0, t1) in enumerate(zip(spec.phases, bounds[:-1], bounds[1:], strict=True)):
        steps = max(round((t1 - t0) * spec.solver.sample_fps), 2 if phase.is_flight else 1)
        pieces.append(np.linspace(t0, t1, steps + 1)[1:])
        if phase.is_flight:
            continue
        probes = PROBE_STEP * np.array([1.0, 2.0])
        probes = probes[probes < 0.5 * (t1 - t0)]
        if i > 0 and spec.phases[i - 1].is_flight:
            pieces.append(t0 + probes)
        if i + 1 < len(spec.phases) and spec.phases[i + 1].is_flight:
            pieces.append(t1 - probes)
    times = np.unique(np.concatenate(pieces))
    if len(times) < 4:
        times = np.linspace(0.0, bounds[-1], 4)
    return times


def flight_windows(spec: JobSpec) -> np.ndarray:
    """``(F, 2)`` lift-off and touchdown times of the flight phases. A motion may begin
    or end in the air (a run): that flight's parabola starts from the start pose's
    centre of mass, or ends at the end pose's; it needs a phase on the ground somewhere."""
    if all(p.is_flight for p in spec.phases):
        raise ValueError("a motion needs a phase on the ground (every phase is a flight)")
    bounds = phase_bounds(spec)
    windows = []
    for i, phase in enumerate(spec.phases):
        if not phase.is_flight:
            continue
        neighbours = spec.phases[max(i - 1, 0) : i] + spec.phases[i + 1 : i + 2]
        if any(p.is_flight for p in neighbours):
            raise ValueError(f"phase {i}: two flight phases in a row make one flight")
        windows.append((bounds[i], bounds[i + 1]))
    return np.array(windows, dtype=np.float64).reshape(-1, 2)


def _check_contact(i: int, contact: ContactTarget) -> None:
    if contact.limb not in ("left_foot", "right_foot"):
        raise ValueError(f"phase {i}: hand contacts ({contact.limb}) are not solved yet")
    if contact.position is None or contact.facing_deg is None:
        raise ValueError(f"phase {i}: {contact.limb} needs a position and a facing_deg")


def contact_layout(
    spec: JobSpec, times: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """At ``times (S,)``: feet down ``(S, 2)``, support-centre targets ``(S, 2, 3)``,
    facing ``(S, 2)`` radians and the contacts' parts ``(S, 2)``
    (:data:`solver.ground.PART_CODES`; the flat foot's support centre is the target for
    every part: the IK keeps the toe, or for a heel contact the heel, where the flat
    foot's would be). A time on a phase boundary belongs to both phases; its target and
    part are the earlier phase's."""
    bounds = phase_bounds(spec)
    S = len(times)
    down = np.zeros((S, 2), dtype=bool)
    part = np.zeros((S, 2), dtype=np.int64)
    targets = np.zeros((S, 2, 3))
    facing = np.zeros((S, 2))
    for i in reversed(range(len(spec.phases))):
        rows = (times >= bounds[i] - TIME_EPS) & (times <= bounds[i + 1] + TIME_EPS)
        for contact in spec.phases[i].contacts:
            _check_contact(i, contact)
            assert contact.position is not None and contact.facing_deg is not None
            side = 0 if contact.limb == "left_foot" else 1
            down[rows, side] = True
            part[rows, side] = PART_CODES[contact.part]
            targets[rows, side] = (contact.position[0], 0.0, contact.position[1])
            facing[rows, side] = math.radians(contact.facing_deg)
    return down, targets, facing, part


def choose_basis(db: MotionDatabase, spec: JobSpec) -> Basis:
    """The spec's basis: its clips, or the automatic selection of Section 6
    (:func:`solver.selection.select_basis_clips`)."""
    choice = spec.basis
    if choice.clips == "auto":
        clips = select_basis_clips(db, spec)
    else:
        clips = [c for c in choice.clips if c not in choice.exclude]
    return build_basis(
        db,
        clips,
        energy=choice.energy,
        dims=choice.dims,
        separate_heading=choice.heading == "separate",
        separate_tumble=choice.tumble == "separate",
        tumble_axis=choice.tumble_axis,
    )


def initial_root_path(
    spec: JobSpec, times: np.ndarray, start: np.ndarray, end: np.ndarray
) -> np.ndarray:
    """``(S, 3)`` metres: the root's initial path over the feet.

    Its height moves linearly from the start pose's to the end pose's. Over the ground
    it keeps, in every stance phase, the start pose's offset from the centre of the
    first stance's contact targets blending linearly into the end pose's offset from the
    last stance's, about that phase's own centre; across a flight it moves linearly.
    (Moving it linearly from start to end over the whole motion put it half a metre
    from the planted feet of a 2 s first stance: an infeasible first guess.)
    """
    bounds = phase_bounds(spec)
    total = float(bounds[-1])
    centres = [
        (i, np.mean([c.position for c in p.contacts if c.position is not None], axis=0))
        for i, p in enumerate(spec.phases)
        if any(c.position is not None for c in p.contacts)
    ]
    w = times / total
    out = np.empty((len(times), 3))
    out[:, 1] = (1 - w) * start[1] + w * end[1]
    if not centres:
        out[:, [0, 2]] = (1 - w)[:, None] * start[[0, 2]] + w[:, None] * end[[0, 2]]
        return out
    first, last = start[[0, 2]] - centres[0][1], end[[0, 2]] - centres[-1][1]
    anchor_t, anchor_xz = [], []
    for i, centre in centres:
        for t in (bounds[i], bounds[i + 1]):
            u = t / total
            anchor_t.append(t)
            anchor_xz.append(centre + (1 - u) * first + u * last)
    xz = np.array(anchor_xz)
    for column, axis in ((0, 0), (2, 1)):
        out[:, column] = np.interp(times, anchor_t, xz[:, axis])
    return out


def initial_heading_path(spec: JobSpec, times: np.ndarray, start: float, end: float) -> np.ndarray:
    """``(S,)`` radians: the root's initial heading when it is an unknown of its own, the
    way :func:`initial_root_path` places the root: in every stance phase the start
    pose's heading offset from the mean facing of the first stance's targets (as the
    spec writes them, unwrapped) blending linearly into the end pose's offset from the
    last stance's, about that phase's own facing; across a flight it turns linearly.
    A jump turns in the air, not over the standing before it."""
    bounds = phase_bounds(spec)
    total = float(bounds[-1])
    facings = [
        (i, float(np.mean([c.facing_deg for c in p.contacts if c.facing_deg is not None])))
        for i, p in enumerate(spec.phases)
        if any(c.facing_deg is not None for c in p.contacts)
    ]
    w = times / total
    if not facings:
        return (1 - w) * start + w * end
    first = start - math.radians(facings[0][1])
    last = end - math.radians(facings[-1][1])
    anchor_t, anchor_h = [], []
    for i, facing in facings:
        for t in (bounds[i], bounds[i + 1]):
            u = t / total
            anchor_t.append(t)
            anchor_h.append(math.radians(facing) + (1 - u) * first + u * last)
    path: np.ndarray = np.interp(times, anchor_t, anchor_h)
    return path


def initial_tumble_path(spec: JobSpec, times: np.ndarray, start: float, end: float) -> np.ndarray:
    """``(S,)`` radians: the root's initial tumble when it is an unknown of its own: the
    start pose's until the first flight, turning across the flights in proportion to
    their time in the air, the end pose's after the last (a flip turns in the air); a
    motion without a flight turns linearly."""
    bounds = phase_bounds(spec)
    airborne = [not p.contacts for p in spec.phases]
    if not any(airborne):
        w = times / float(bounds[-1])
        return (1 - w) * start + w * end
    air = np.array(
        [
            float(b - a) if up else 0.0
            for a, b, up in zip(bounds[:-1], bounds[1:], airborne, strict=True)
        ]
    )
    elapsed = np.concatenate(([0.0], np.cumsum(air)))
    share: np.ndarray = np.interp(times, bounds, elapsed) / elapsed[-1]
    return start + share * (end - start)


def _initial_guess(
    basis: Basis,
    spline: UniformBSpline,
    times: np.ndarray,
    start: np.ndarray,
    end: np.ndarray,
    legs: np.ndarray,
    fixed_mean: bool,
    root_path: np.ndarray,
    heading_path: np.ndarray | None = None,
    tumble_path: np.ndarray | None = None,
) -> np.ndarray:
    """Section 5: the parameters of the start and end poses, linearly interpolated, the
    root on ``root_path (S, 3)`` (:func:`initial_root_path`); ``legs (2, 4)``: their
    :func:`pose_leg_parameters`; ``heading_path (S,)``: the root's heading when it is an
    unknown of its own (:func:`initial_heading_path`), ``tumble_path (S,)`` its tumble
    (:func:`initial_tumble_path`)."""
    index = list(basis.channel_index)
    a0, a1 = basis.project(start[index]), basis.project(end[index])
    if not fixed_mean:  # the coordinates C = m + A, about the basis mean at first
        a0, a1 = a0 + basis.mean @ basis.B, a1 + basis.mean @ basis.B
    w = (times / times[-1])[:, None]
    coefficients = spline.fit(times, (1 - w) * a0 + w * a1)
    root = spline.fit(times, root_path)
    root[0], root[-1] = root_path[0], root_path[-1]  # clamped: the ends are the poses' roots
    swivel = spline.fit(times, (1 - w) * legs[0, :2] + w * legs[1, :2])
    pitch = spline.fit(times, (1 - w) * legs[0, 2:] + w * legs[1, 2:])
    pitch = pitch.clip(min=0.0, max=MAX_HEEL_LIFT)
    parts = [coefficients.ravel(), root.ravel(), swivel.ravel(), pitch.ravel()]
    for path in (heading_path, tumble_path):
        if path is not None:
            turn = spline.fit(times, path[:, None]).ravel()
            turn[0], turn[-1] = path[0], path[-1]  # clamped: the poses'
            parts.append(turn)
    return np.concatenate(parts)


def pose_leg_parameters(
    skeleton: Skeleton,
    legs: tuple[LegChain, LegChain],
    feet: tuple[FootGeometry, FootGeometry],
    pose: np.ndarray,
) -> np.ndarray:
    """``(4,)`` a full pose's ``(C,)`` knee swivels and heel lifts (radians; left, right)."""
    fk = forward_kinematics(skeleton, torch.tensor(pose, dtype=torch.float64))
    swivels = [
        float(
            leg_swivel(
                leg,
                fk.position[leg.hip],
                fk.rotation[skeleton.parents[leg.hip]],
                fk.position[leg.knee],
                fk.position[leg.ankle],
            )
        )
        for leg in legs
    ]
    pitches = foot_pitch(feet, fk.rotation[[f.joint for f in feet]]).numpy()
    return np.concatenate((swivels, pitches))


def fill_targets(
    targets: np.ndarray, facing: np.ndarray, index: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Targets and facing ``(S, 2, ...)`` where each foot is up taken from its nearest
    stance sample, so IK is well defined at every sample."""
    sides = np.arange(2)[None, :]
    return targets[index, sides], facing[index, sides]


def difference_matrices(
    times: np.ndarray, segments: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """``(S, S)`` first and second differences on ``times (S,)``, ``S >= 4``: three-point
    central stencils inside, three- and four-point one-sided ones at the ends; both exact
    on quadratics (the second differences of a parabola are its acceleration).

    segments: ``(S, 2)`` the first and last sample of each sample's contact regime
    (:func:`regime_segments`); its stencil stays inside them (where a regime has too few
    samples, it reaches out). None: one regime."""
    S = len(times)
    if segments is None:
        segments = np.tile([0, S - 1], (S, 1))
    d1, d2 = np.zeros((S, S)), np.zeros((S, S))
    for i in range(S):
        first, last = int(segments[i, 0]), int(segments[i, 1])
        lo = min(max(i - 1, first), last - 2)
        lo = min(max(lo, 0), S - 3)
        d1[i, lo : lo + 3] = difference_weights(times[lo : lo + 3], times[i], 1)
        if first < i < last or (0 < i < S - 1 and last - first < 3):
            d2[i, i - 1 : i + 2] = difference_weights(times[i - 1 : i + 2], times[i], 2)
        else:
            lo = min(max(first if i == first else last - 3, 0), S - 4)
            d2[i, lo : lo + 4] = difference_weights(times[lo : lo + 4], times[i], 2)
    return d1, d2


def regime_segments(flight_phase: np.ndarray) -> np.ndarray:
    """``(S, 2)`` first and last sample of each sample's contact regime: a flight runs
    from its lift-off sample to its touchdown sample; a stance over its samples, the
    boundary samples included (they are on the ground)."""
    S = len(flight_phase)
    segments = np.zeros((S, 2), dtype=np.int64)
    in_flight = flight_phase >= 0
    i = 0
    while i < S:
        j = i
        while (
            j + 1 < S
            and in_flight[j + 1] == in_flight[i]
            and (not in_flight[i] or flight_phase[j + 1] == flight_phase[i])
        ):
            j += 1
        first, last = (i - 1, j + 1) if in_flight[i] else (i, j)
        segments[i : j + 1] = (max(first, 0), min(last, S - 1))
        i = j + 1
    return segments


def velocity_stencils(
    times: np.ndarray, lift_off: np.ndarray, touchdown: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``(F, 2, 3)`` sample indices of the one-sided three-point velocity stencils over
    the stance samples before each lift-off (ending at it) and after each touchdown
    (starting at it), and their weights (zero where a flight begins or ends the motion:
    no stance there, the pose's sample itself three times)."""
    S = len(times)
    before = np.clip(lift_off[:, None] + np.arange(-2, 1)[None, :], 0, S - 1)
    after = np.clip(touchdown[:, None] + np.arange(0, 3)[None, :], 0, S - 1)
    stencil = np.stack((before, after), axis=1)
    ends = np.stack((lift_off, touchdown), axis=1)
    weights = np.zeros(stencil.shape)
    for f, side in np.ndindex(*ends.shape):
        at_an_end = (side == 0 and ends[f, side] == 0) or (side == 1 and ends[f, side] == S - 1)
        if at_an_end:  # a flight at the motion's start or end: no stance on that side
            continue
        weights[f, side] = difference_weights(times[stencil[f, side]], times[ends[f, side]], 1)
    return stencil, weights


def trapezoid_weights(times: np.ndarray) -> np.ndarray:
    """``(S,)`` weights of the trapezoid rule on ``times``."""
    steps = np.diff(times)
    return np.concatenate(([0.0], steps)) / 2 + np.concatenate((steps, [0.0])) / 2


def grid_fields(spec: JobSpec, times: np.ndarray, control_points: int) -> dict[str, Tensor]:
    """The :class:`Problem` fields that depend on the sample times ``(S,)``: contacts,
    flights, targets, IK blending, differences and the spline matrix."""
    down, targets, facing, part = contact_layout(spec, times)
    nearest_stance, blend_index, blend_weight = blend_layout(times, down)
    targets, facing = fill_targets(targets, facing, nearest_stance)
    windows = flight_windows(spec)
    flight = ~down.any(axis=1)
    inside = (times[:, None] > windows[None, :, 0]) & (times[:, None] < windows[None, :, 1])
    flight_phase = np.full(len(times), -1)
    if windows.size:  # argmax of no flights is undefined: a motion on the ground has none
        flight_phase = np.where(flight & inside.any(axis=1), inside.argmax(axis=1), -1)
    spline = UniformBSpline(control_points, 0.0, float(times[-1]))
    d1, d2 = difference_matrices(times, regime_segments(flight_phase))
    nearest = np.abs(times[None, None, :] - windows[:, :, None]).argmin(axis=-1)
    if windows.size and np.abs(times[nearest] - windows).max() > TIME_EPS:
        raise ValueError("the sample times must include every lift-off and touchdown")
    stencil, weights = velocity_stencils(times, nearest[:, 0], nearest[:, 1])
    warp = warp_matrices(phase_bounds(spec), times)
    return {
        "times": float_tensor(times),
        "clock": float_tensor(warp.clock),
        "rate": float_tensor(warp.rate),
        "rate_slope": float_tensor(warp.slope),
        "node_rates": float_tensor(warp.node_rates),
        "quadrature": float_tensor(trapezoid_weights(times)),
        "d1": float_tensor(d1),
        "d2": float_tensor(d2),
        "down": torch.tensor(down),
        "contact_part": torch.tensor(part),
        "flight": torch.tensor(flight),
        "flight_phase": torch.tensor(flight_phase),
        "flight_window": float_tensor(windows),
        "lift_off": torch.tensor(nearest[:, 0]),
        "touchdown": torch.tensor(nearest[:, 1]),
        "velocity_stencil": torch.tensor(stencil),
        "velocity_weights": float_tensor(weights),
        "spline": float_tensor(spline.basis(times, 0)),
        "targets": float_tensor(targets)[None],
        "facing": float_tensor(facing)[None],
        "blend_index": torch.tensor(blend_index),
        "blend_weight": float_tensor(blend_weight),
    }


PER_JOB_FIELDS = (
    "targets",
    "facing",
    "start",
    "end",
    "initial",
    "end_legs",
    "mean_outside",
    "outside_drift",
    "key_poses",
    "jump_height",
    "headings",
    "tumbles",
)


def stack_problems(problems: list[Problem]) -> Problem:
    """One problem of B jobs for one batched solve: the per-job fields
    (:data:`PER_JOB_FIELDS`) stacked, the rest shared. The jobs must have one structure
    (:func:`structure_key` of their specs), else ``ValueError``."""
    if not problems:
        raise ValueError("stack_problems needs at least one problem")
    first = problems[0]
    keys = {structure_key(p.spec) for p in problems}
    if len(keys) != 1:
        raise ValueError("only jobs of one structure (structure_key) can share a solve")
    if len(problems) == 1:
        return first

    def cat(field: str) -> Tensor:
        return torch.cat([getattr(p, field) for p in problems])

    return replace(
        first,
        targets=cat("targets"),
        facing=cat("facing"),
        start=cat("start"),
        end=cat("end"),
        initial=cat("initial"),
        end_legs=cat("end_legs"),
        mean_outside=cat("mean_outside"),
        outside_drift=cat("outside_drift"),
        key_poses=cat("key_poses"),
        jump_height=cat("jump_height"),
        headings=cat("headings"),
        tumbles=cat("tumbles"),
    )


def structure_key(spec: JobSpec) -> str:
    """Specs with one key build problems that differ only in :data:`PER_JOB_FIELDS`
    (foot targets and facing, start and end poses): the character and its mass, the
    basis, the contact schedule with its durations, whether a jump height is asked (its
    value is per job), the obstacles, weights and solver options but the time limit. (The jump's
    length and turn are not solver inputs: the contacts and poses carry them.)"""
    structure = {
        "character": spec.character.model_dump(mode="json"),
        "basis": spec.basis.model_dump(mode="json"),
        "phases": [
            [[c.limb, c.part] for c in p.contacts] + [p.duration, p.min_duration, p.max_duration]
            for p in spec.phases
        ],
        "key_poses": [k.time for k in spec.key_poses],
        "jump_height": spec.controls.jump_height_m is not None,
        "obstacles": [o.model_dump(mode="json") for o in spec.obstacles],
        "weights": spec.weights.model_dump(mode="json"),
        "solver": spec.solver.model_dump(mode="json", exclude={"time_limit_s"}),
    }
    text = json.dumps(structure, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def with_times(problem: Problem, times: np.ndarray) -> Problem:
    """The same problem sampled at other ``times (S',)`` seconds (e.g. output frames)."""
    if problem.jobs != 1:
        raise ValueError("with_times needs the problem of one job, not a stack")
    fields = grid_fields(problem.spec, times, problem.control_points)
    return replace(problem, **fields)  # type: ignore[arg-type]


def float_tensor(values: object) -> Tensor:
    """A float64 tensor copy of an array-like."""
    return torch.tensor(np.asarray(values), dtype=torch.float64)


def build_problem(db: MotionDatabase, spec: JobSpec) -> Problem:
    """The :class:`Problem` of a spec (validated already by its schema)."""
    record = db.get(spec.character.clip)
    character = db.load(spec.character.clip)
    skeleton = character.skeleton
    if (
        sorted(skeleton.position_channel_indices(0)) != ["X", "Y", "Z"]
        or skeleton.channel_starts[0] != 0
    ):
        raise ValueError("the character's root must start the frame with X, Y, Z position channels")
    body = build_body(skeleton, record.convention, total_mass=spec.character.mass_kg)
    basis = choose_basis(db, spec)
    basis.check_skeleton(skeleton, spec.character.clip)
    times = phase_samples(spec)
    grid = grid_fields(spec, times, spec.solver.control_points)
    spline = UniformBSpline(spec.solver.control_points, 0.0, float(times[-1]))
    poses = database_poses(db)
    start = resolve_pose(spec.start_pose, skeleton, poses, "start_pose")
    end = resolve_pose(spec.end_pose, skeleton, poses, "end_pose")
    probe = tuple(leg_chain(skeleton, side) for side in SIDES)
    motions = [db.load(c) for c in basis.clips]
    legs = tuple(
        leg_chain(skeleton, side, knee_axis=snap_axis(estimate_hinge_axis(motions, chain.knee)))
        for side, chain in zip(SIDES, probe, strict=True)
    )
    feet = foot_geometry(skeleton)
    leg_parameters = np.stack(
        [pose_leg_parameters(skeleton, legs, feet, pose) for pose in (start, end)]  # type: ignore[arg-type]
    )
    key_fields = _key_pose_fields(spec, skeleton, poses, spline)
    tumble, axis = basis.separate_tumble, basis.tumble_axis
    headings, tumbles = pose_turns(
        spec, skeleton, start, end, key_fields["key_poses"][0].numpy(), tumble, axis
    )
    if basis.separate_heading:
        start = pose_without_heading(skeleton, start, tumble, axis)
        end = pose_without_heading(skeleton, end, tumble, axis)
        key_fields["key_poses"] = float_tensor(
            [
                pose_without_heading(skeleton, k, tumble, axis)
                for k in key_fields["key_poses"][0].numpy()
            ]
        ).reshape(key_fields["key_poses"].shape)
    start, end = on_basis_branch(basis, start), on_basis_branch(basis, end)
    key_fields["key_poses"] = float_tensor(
        [on_basis_branch(basis, k) for k in key_fields["key_poses"][0].numpy()]
    ).reshape(key_fields["key_poses"].shape)
    initial = _initial_guess(
        basis,
        spline,
        times,
        start,
        end,
        leg_parameters,
        spec.solver.fixed_mean,
        initial_root_path(spec, times, start[:3], end[:3]),
        initial_heading_path(spec, times, float(headings[0]), float(headings[1]))
        if basis.separate_heading
        else None,
        initial_tumble_path(spec, times, float(tumbles[0]), float(tumbles[1])) if tumble else None,
    )
    if open_phases(spec):
        initial = np.concatenate((initial, nominal_durations(spec)[list(open_phases(spec))]))
    return Problem(
        spec=spec,
        skeleton=skeleton,
        body=body,
        basis=basis,
        feet=feet,
        end_legs=float_tensor(leg_parameters)[None],
        legs=legs,  # type: ignore[arg-type]
        **grid,
        start=float_tensor(start)[None],
        end=float_tensor(end)[None],
        initial=float_tensor(initial)[None],
        fixed_mean=spec.solver.fixed_mean,
        knee_limit=tuple(knee_limit(leg, skeleton, motions) for leg in legs),  # type: ignore[arg-type]
        mean_outside=float_tensor(outside_part(basis, 0.5 * (start + end)))[None],
        outside_drift=float_tensor(outside_part(basis, end - start))[None],
        torque_limits=torque_limits(skeleton, record.convention, spec.character.mass_kg),
        jump_height=float_tensor(
            [math.nan if spec.controls.jump_height_m is None else spec.controls.jump_height_m]
        ),
        headings=float_tensor(headings)[None],
        tumbles=float_tensor(tumbles)[None],
        **key_fields,
    )


def on_basis_branch(basis: Basis, pose: np.ndarray) -> np.ndarray:
    """``pose (C,)`` with the basis' angles on the Euler branch nearest its mean (the same
    rotations): what its projection reads (:meth:`solver.pca.Basis.project`), so that the
    pose constraints and the initial guess agree where a pose holds an angle a turn away
    (a back flip's foot near +-180 degrees)."""
    out = np.array(pose, dtype=np.float64, copy=True)
    index = list(basis.channel_index)
    out[index] = basis.align(out[index])
    return out


def pose_without_heading(
    skeleton: Skeleton, pose: np.ndarray, tumble: bool = False, tumble_axis: str = "lateral"
) -> np.ndarray:
    """``pose (C,)`` channels with the root's heading (and with ``tumble`` its tumble
    about ``tumble_axis``) taken out of its rotation, as the basis of
    :func:`solver.pca.without_root_heading` holds poses."""
    free, _, _ = root_without_heading(skeleton, pose[None], tumble, tumble_axis)
    out: np.ndarray = free[0]
    return out


def pose_turns(
    spec: JobSpec,
    skeleton: Skeleton,
    start: np.ndarray,
    end: np.ndarray,
    keys: np.ndarray,
    tumble: bool = False,
    tumble_axis: str = "lateral",
) -> tuple[np.ndarray, np.ndarray]:
    """``(2 + P,)`` radians each: the root headings and tumbles of the start, end and key
    poses (``keys (P, C)``; :func:`solver.pca.root_without_heading`), unwrapped along the
    motion: the end's by the spec's ``controls.turn_deg`` and ``controls.tumble_deg``
    where given (a full turn ends facing where it began, a back flip upright again),
    else the nearest; each key pose's nearest the start-to-end interpolation at its
    time. The tumbles are zero without ``tumble``."""

    def turns(pose: np.ndarray) -> tuple[float, float]:
        _, h, p = root_without_heading(skeleton, pose[None], tumble, tumble_axis)
        return float(h[0]), float(p[0])

    total = float(phase_bounds(spec)[-1])
    weights = [min(max(k.time / total, 0.0), 1.0) for k in spec.key_poses]
    poses = [turns(pose) for pose in (start, end, *keys)]
    controls = (spec.controls.turn_deg, spec.controls.tumble_deg)
    out = []
    for axis, control in enumerate(controls):
        angles = [pose[axis] for pose in poses]
        first = angles[0]
        last = _nearest_turn(angles[1], first + (0.0 if control is None else math.radians(control)))
        along = [first, last]
        along += [
            _nearest_turn(a, (1 - w) * first + w * last)
            for a, w in zip(angles[2:], weights, strict=True)
        ]
        out.append(np.array(along, dtype=np.float64))
    return out[0], out[1]


def _nearest_turn(angle: float, reference: float) -> float:
    """``angle`` plus the whole turns that bring it nearest ``reference`` (radians)."""
    return angle + 2 * math.pi * round((reference - angle) / (2 * math.pi))


def _key_pose_fields(
    spec: JobSpec, skeleton: Skeleton, poses: PoseSource, spline: UniformBSpline
) -> dict[str, Tensor]:
    """``key_poses (1, P, C)`` and ``key_spline (P, K)`` of the spec's key poses (at the
    nominal durations; :func:`key_pose_rows` moves them with open ones)."""
    total = sum(p.max_duration if p.duration is None else p.duration for p in spec.phases)
    channels = [
        resolve_pose(key, skeleton, poses, f"key_poses[{k}]")
        for k, key in enumerate(spec.key_poses)
    ]
    for k, key in enumerate(spec.key_poses):
        if key.time > total + 1e-9:
            raise ValueError(
                f"key_poses[{k}] at {key.time} s is after the motion's end ({total:g} s)"
            )
    times = np.array([min(key.time, spline.t1) for key in spec.key_poses], dtype=np.float64)
    rows = spline.basis(times, 0) if len(times) else np.zeros((0, spline.K))
    values = np.stack(channels) if channels else np.zeros((0, skeleton.num_channels))
    return {"key_poses": float_tensor(values)[None], "key_spline": float_tensor(rows)}


def outside_part(basis: Basis, pose: np.ndarray) -> np.ndarray:
    """``(n,)`` the part of the basis channels of ``pose (C,)`` outside the space,
    ``P pose`` (module doc)."""
    values = np.asarray(pose[list(basis.channel_index)], dtype=np.float64)
    B = np.asarray(basis.B, dtype=np.float64)
    outside: np.ndarray = values - B @ (B.T @ values)
    return outside


def knee_limit(leg: LegChain, skeleton: Skeleton, motions: list[Motion]) -> float:
    """The knee's flexion limit, radians: the deepest flexion of the basis clips (as the
    IK angle of their hip-ankle distances) plus :data:`KNEE_MARGIN`. Without one the
    solver folds the legs past any human knee to crouch the pelvis to the floor."""
    deepest = -math.inf
    for motion in motions:
        fk = forward_kinematics(skeleton, motion.channels_tensor())
        distance = (fk.position[:, leg.ankle] - fk.position[:, leg.hip]).norm(dim=-1)
        theta, _ = knee_angle(leg, distance)
        deepest = max(deepest, float(theta.max()))
    return deepest + KNEE_MARGIN


# -- the motion of an unknown vector --------------------------------------------------


@dataclass(frozen=True)
class Trajectory:
    """The sampled motion of a batch of unknowns.

    coefficients: ``(B, S, d)``; q, qd, qdd: ``(B, S, C)`` channels and their finite
    differences (the rotation channels' are not used: near gimbal lock they swing);
    relative: the moving joints' relative rotations ``(B, S, R, 3, 3)`` with their
    angular velocities and accelerations ``(B, S, R, 3)`` from finite differences of the
    rotation matrices (:func:`relative_motion`), what the dynamics and the objective
    read; reach_excess: ``(B, S, 2)`` metres the IK target is beyond the leg's reach in
    stance (negative: within it; -1 where the foot is up);
    knee_excess: ``(B, S, 2)`` radians of IK knee flexion beyond the knee limit in stance
    (negative: within it; 0 where the foot is up); velocity_gap: ``(B, F, 2, 3)`` m/s,
    the stance centre of mass's velocity (one-sided differences over stance samples) less
    the parabola's, at lift-off and touchdown; spin_gap: ``(B, F, 2, 3)`` where the
    flight's rotation conserves angular momentum, at each touchdown its rotation's
    difference from the stance's (radians) and the stance's angular momentum less the
    flight's (BW m s), ``(B, 0, 2, 3)`` where it follows the splines
    (:func:`_conserved_flight`); pitch: ``(B, S, 2)`` radians of heel lift;
    durations: ``(B, P)`` seconds of the phases; timing: the samples' physical time
    (:mod:`solver.timing`), which the differences above are taken in.
    """

    coefficients: Tensor
    q: Tensor
    qd: Tensor
    qdd: Tensor
    relative: RelativeMotion
    reach_excess: Tensor
    knee_excess: Tensor
    velocity_gap: Tensor
    spin_gap: Tensor
    pitch: Tensor
    durations: Tensor
    timing: Timing

    @property
    def reach_violation(self) -> Tensor:
        """``(B, S, 2)`` metres a stance foot's target is out of reach (zero: reached)."""
        return self.reach_excess.clamp_min(0.0)


def finite_differences(problem: Problem, x: Tensor, timing: Timing) -> tuple[Tensor, Tensor]:
    """First and second time derivatives of ``x (B, S, ...)`` by differences along the
    nominal samples and the chain rule of ``timing`` (:mod:`solver.timing`)."""
    flat = x.flatten(2)
    d1 = torch.einsum("ts,bsc->btc", problem.d1.to(x.dtype), flat).reshape(x.shape)
    d2 = torch.einsum("ts,bsc->btc", problem.d2.to(x.dtype), flat).reshape(x.shape)
    return timing.derivatives(d1, d2)


def _nearest_euler(angles: Tensor, reference: Tensor, order: str) -> Tensor:
    """Of the two Euler triples of each rotation, each shifted by multiples of 2 pi, the
    one nearest ``reference`` (all ``(..., 3)``)."""
    two_pi = 2 * math.pi

    def shifted(a: Tensor) -> Tensor:
        return a + two_pi * torch.round((reference - a) / two_pi).detach()

    a, b = shifted(angles), shifted(euler_alternative(angles, order))
    closer = (b - reference).abs().sum(-1, keepdim=True) < (a - reference).abs().sum(
        -1, keepdim=True
    )
    return torch.where(closer, b, a)


def trajectory(problem: Problem, x: Tensor, conserve_momentum: bool = False) -> Trajectory:
    """The sampled motion of unknowns ``x (B, N)`` (module doc); with
    ``conserve_momentum`` the root's rotation in flight conserves the lift-off's angular
    momentum (:mod:`solver.flight`) instead of following its splines."""
    u = split_unknowns(problem, x)
    M = problem.spline.to(x.dtype)
    A = M @ u.coefficients  # (B, S, d)
    B_ = torch.tensor(problem.basis.B, dtype=x.dtype)
    Q = u.mean[:, None, :] + A @ B_.T  # (B, S, n)
    if not problem.fixed_mean:
        progress = (problem.times / problem.times[-1] - 0.5).to(x.dtype)
        Q = Q + progress[None, :, None] * problem.outside_drift.to(x.dtype)[:, None, :]
    S, C = problem.samples, problem.skeleton.num_channels
    q = torch.zeros((x.shape[0], S, C), dtype=x.dtype)
    basis = problem.basis
    q = q.index_copy(-1, torch.tensor(basis.channel_index), Q)
    if basis.held_index:
        held = torch.tensor(basis.held_values, dtype=x.dtype).expand(x.shape[0], S, -1)
        q = q.index_copy(-1, torch.tensor(basis.held_index), held)
    q = q.index_copy(-1, torch.arange(3), M @ u.root)
    if problem.separate_heading:
        tumble = u.tumble @ M.T if problem.separate_tumble else None
        q = turned_root(problem.skeleton, q, u.heading @ M.T, tumble, problem.basis.tumble_axis)
    swivel = M @ u.swivel  # (B, S, 2)
    pitch = M @ u.pitch  # (B, S, 2)
    q, violation, excess = _legs_by_ik(problem, q, swivel, pitch)
    relative = relative_motion(problem, q, u.timing)
    spin_gap = q.new_zeros((x.shape[0], 0, 2, 3))
    if conserve_momentum and problem.flights:
        q, relative, spin_gap = _conserved_flight(problem, q, relative, u.timing)
    q, gap = _ballistic_flight(problem, q, u.timing)
    qd, qdd = finite_differences(problem, q, u.timing)
    return Trajectory(
        A,
        q,
        qd,
        qdd,
        relative,
        violation,
        excess,
        gap,
        spin_gap,
        pitch,
        u.durations,
        u.timing,
    )


def turned_root(
    skeleton: Skeleton,
    q: Tensor,
    heading: Tensor,
    tumble: Tensor | None = None,
    tumble_axis: str = "lateral",
) -> Tensor:
    """Channels ``q (B, S, C)`` whose root rotation ``R_free`` (without heading) is turned
    to ``Ry(heading) R_free``, ``heading (B, S)`` radians, or with ``tumble (B, S)`` to
    ``Ry(heading) Ra(tumble) R_free`` about the ``tumble_axis`` ``a`` (X lateral, Z
    forward: :data:`solver.rotation.TUMBLE_AXES`): the root's Euler triple of the
    product, on the branch nearest ``R_free``'s angles with the heading added to the Y
    channel and the tumble to that axis' channel (continuous through any number of turns
    where Y is the order's first or last axis; with Y in the middle an upright root
    turning past 90 degrees passes the order's gimbal lock and its triple jumps, as the
    captured clips' do, and a tumbling root's triple jumps as well; the dynamics take the
    root's rates from its rotation matrices, not these angles)."""
    index = list(skeleton.rotation_channel_indices(0))
    order = skeleton.rotation_order(0)
    free = q[..., index]
    turn = axis_rotation("Y", heading)
    tumbling = TUMBLE_AXES[tumble_axis]
    if tumble is not None:
        turn = turn @ axis_rotation(tumbling, tumble)
    R = turn @ euler_to_matrix(free, order)
    on_y = torch.tensor([1.0 if axis == "Y" else 0.0 for axis in order], dtype=q.dtype)
    reference = free + heading[..., None] * on_y
    if tumble is not None:
        on_axis = torch.tensor([1.0 if a == tumbling else 0.0 for a in order], dtype=q.dtype)
        reference = reference + tumble[..., None] * on_axis
    reference = reference.detach()
    turned = _nearest_euler(matrix_to_euler(R, order), reference, order)
    return q.index_copy(-1, torch.tensor(index), turned)


def moving_joints(problem: Problem) -> tuple[int, ...]:
    """The joints the dynamics needs and those the PCA space moves (the others' angles
    are held constant: no velocity, no acceleration)."""
    channels = set(problem.basis.channel_index)
    skeleton = problem.skeleton
    moved = {
        j
        for j in range(skeleton.num_joints)
        if channels.intersection(skeleton.rotation_channel_indices(j))
    }
    return tuple(sorted(moved.union(dynamics_layout(problem.body).joints)))


def relative_motion(problem: Problem, q: Tensor, timing: Timing) -> RelativeMotion:
    """The moving joints' relative motions of channels ``q (B, S, C)``: rotations and
    their finite differences in the time of ``timing``
    (:func:`solver.rotation.rotation_rates`)."""
    joints = moving_joints(problem)
    R = local_rotations(problem.skeleton, q, joints)  # (B, S, R, 3, 3)
    R_dot, R_ddot = finite_differences(problem, R, timing)
    return RelativeMotion(joints, R, *rotation_rates(R, R_dot, R_ddot))


def flight_nodes(problem: Problem, flight: int) -> tuple[list[int], bool]:
    """The samples of flight ``flight`` from its lift-off to its touchdown, both
    included, and whether a stance follows it (no: it ends the motion)."""
    inside = torch.nonzero(problem.flight_phase == flight).flatten().tolist()
    ends = [int(problem.lift_off[flight]), int(problem.touchdown[flight])]
    landed = bool((problem.velocity_weights[flight, 1] != 0).any())
    return sorted(set(inside + ends)), landed


def _flight_side_rates(
    problem: Problem, relative: RelativeMotion, timing: Timing, nodes: list[int]
) -> Tensor:
    """``(B, 2, R, 3)`` the joints' relative angular velocities at a flight's lift-off
    and touchdown samples ``nodes[0]``, ``nodes[-1]`` from one-sided differences over the
    flight's own samples (the trajectory's are the stances')."""
    # Not .numpy(): under torch.func's transforms (the finish's Jacobians) no tensor
    # hands out its storage.
    tau = np.asarray(problem.times.tolist())
    rates = []
    for ends, at in ((nodes[:3], nodes[0]), (nodes[-3:], nodes[-1])):
        weights = torch.tensor(
            difference_weights(tau[ends], tau[at], 1), dtype=relative.rotation.dtype
        )
        R = relative.rotation[:, ends]  # (B, 3, R, 3, 3)
        R_dot = torch.einsum("k,bkrij->brij", weights, R) / timing.rate[:, at, None, None, None]
        rates.append(rotation_rates(relative.rotation[:, at], R_dot, R_dot)[0])
    return torch.stack(rates, dim=1)


def _smoothstep(times: Tensor) -> Tensor:
    """``(B, N)`` ``3 s^2 - 2 s^3`` of each time's fraction ``s`` of its row's span."""
    s = (times - times[:, :1]) / (times[:, -1:] - times[:, :1])
    return s * s * (3.0 - 2.0 * s)


def _short_of_half_turn(mismatch: Tensor) -> Tensor:
    """The part ``(B, 3)`` of a touchdown mismatch ``(B, 3)`` (rotation vectors) that its
    flight spreads: all of it up to :data:`HALF_TURN_FADE`, fading to none by a half
    turn.

    Why: the rotation vector flips from ``pi n`` to ``-pi n`` where the mismatch passes a
    half turn, and a flight spread by the whole of it jumped there from turning one way
    to the other: the whole 13_11 jump's stage 2 drove its mismatch to that point, where
    no line search found a step (its objective, torque limits and ground clearance
    jumping by about 1 there), and ended `infeasible`. Faded, the spread is continuously
    differentiable everywhere; past the fade's start the flight lands off the stance's
    rotation, which the constraints (`flight_rotation`, `flight_rotation_bound`) forbid.
    """
    angle = torch.sqrt((mismatch * mismatch).sum(-1) + 1e-300)
    return mismatch * _fade_near_half_turn(angle)[..., None]


# Where the rotations of the flight's spread and the IK's corrections in the air begin to
# fade before a half turn (radians). At a quarter turn the back flip's stage 2, whose
# start lands its flight farther off, ended at 1.05e-2 instead of 8.3e-4.
HALF_TURN_FADE = 0.9 * math.pi


def _fade_near_half_turn(angle: Tensor) -> Tensor:
    """1 up to :data:`HALF_TURN_FADE`, a smoothstep down to 0 at a half turn, of ``angle
    (...)`` radians in ``[0, pi]``: scaling a rotation by it keeps it continuously
    differentiable where its axis flips at the half turn."""
    u = ((angle - HALF_TURN_FADE) / (math.pi - HALF_TURN_FADE)).clamp(0.0, 1.0)
    return 1.0 - u * u * (3.0 - 2.0 * u)


def _conserved_flight(
    problem: Problem, q: Tensor, relative: RelativeMotion, timing: Timing
) -> tuple[Tensor, RelativeMotion, Tensor]:
    """Channels ``q (B, S, C)`` and relative motions whose root rotation in each flight
    conserves the stance's angular momentum at lift-off (:mod:`solver.flight`), and at
    each touchdown ``(B, F, 2, 3)`` the rotation vector (radians) from the conserved
    rotation there to the stance's, and the stance's angular momentum less the flight's
    (body weight x 1 m x 1 s); zero after a flight that ends the motion (its rotation
    runs to the end).

    The mismatch is spread over the flight, turning the conserved rotation by its
    smoothstep fraction (``R(t) exp(w(t) phi)``, ``w`` from 0 at lift-off to 1 at
    touchdown with zero slope at both), so that the rotation is continuous at touchdown
    whatever the unknowns (short of a half turn: :func:`_short_of_half_turn`), as the
    parabola makes the position: the flight's residual
    torque is then a smooth one, as large as the mismatch, which the constraints drive
    to zero. (Without the spread, the 2 s jump's stage-1 motion, whose flight turns
    otherwise than its momentum says, jumped in rotation between the last two flight
    samples: after 50 iterations stage 2 stood at 5.7 times the violation and 2.6 times
    the objective of the splines' flight at that point, and ended worse.)

    The joints' rates at the lift-off and touchdown samples are the flight's own there
    (one-sided differences over its samples): the joints' velocities may jump at a
    regime's boundary, and the root's then jumps so that the momentum does not."""
    root = relative.joints.index(0)
    R_root = relative.rotation[:, :, root]  # (B, S, 3, 3)
    samples: list[int] = []
    rotations, gaps = [], []
    for f in range(problem.flights):
        nodes, R, gap = _one_flight(problem, relative, timing, f)
        samples.extend(nodes)
        rotations.append(R)
        gaps.append(gap)
    gap = torch.stack(gaps, dim=1)
    if not samples:
        return q, relative, gap
    where = torch.tensor(samples)
    conserved = torch.cat(rotations, dim=1)  # (B, len(samples), 3, 3)
    R_root = R_root.index_copy(1, where, conserved)
    R_dot, R_ddot = finite_differences(problem, R_root, timing)
    omega, alpha = rotation_rates(R_root, R_dot, R_ddot)
    row = torch.tensor([root])
    relative = RelativeMotion(
        relative.joints,
        relative.rotation.index_copy(2, row, R_root[:, :, None]),
        relative.omega.index_copy(2, row, omega[:, :, None]),
        relative.alpha.index_copy(2, row, alpha[:, :, None]),
    )
    channel = list(problem.skeleton.rotation_channel_indices(0))
    order = problem.skeleton.rotation_order(0)
    spline_angles = q[:, where][..., channel]
    angles = _nearest_euler(matrix_to_euler(conserved, order), spline_angles.detach(), order)
    channels = q[:, where].index_copy(-1, torch.tensor(channel), angles)
    return q.index_copy(1, where, channels), relative, gap


def _one_flight(
    problem: Problem, relative: RelativeMotion, timing: Timing, flight: int
) -> tuple[list[int], Tensor, Tensor]:
    """Flight ``flight`` of :func:`_conserved_flight`: the samples whose root rotation it
    replaces, those rotations ``(B, n, 3, 3)`` and its touchdown rows ``(B, 2, 3)``."""
    root = relative.joints.index(0)
    R_root = relative.rotation[:, :, root]  # (B, S, 3, 3)
    nodes, landed = flight_nodes(problem, flight)
    n, ends = len(nodes), [nodes[0], nodes[-1]]
    index = torch.tensor(nodes + ends)
    flight_side = _flight_side_rates(problem, relative, timing, nodes)
    omega = relative.omega[:, index]
    omega = torch.cat(
        (flight_side[:, :1], omega[:, 1 : n - 1], flight_side[:, 1:], omega[:, n:]), 1
    )
    # Momentum needs no accelerations.
    at = RelativeMotion(
        relative.joints, relative.rotation[:, index], omega, torch.zeros_like(omega)
    )
    inertia, own = root_frame_momentum(problem.body, at)
    stance = world_angular_momentum(
        R_root[:, ends], relative.omega[:, ends, root], inertia[:, -2:], own[:, -2:]
    )  # (B, 2, 3) at lift-off and touchdown, the stances' rates
    times = timing.times[:, nodes]
    R = conserved_rotations(R_root[:, nodes[0]], stance[:, 0], inertia[:, :n], own[:, :n], times)
    mismatch = matrix_to_rotation_vector(R[:, -1].transpose(-1, -2) @ R_root[:, nodes[-1]])
    if not landed:  # it ends the motion: nothing to meet, its rotation runs to the end
        return nodes[1:], R[:, 1:], torch.zeros_like(stance)
    spread = _short_of_half_turn(mismatch)
    R = R @ rotation_vector_to_matrix(_smoothstep(times)[..., None] * spread[:, None])
    weight_metre_second = problem.body.total_mass * float(-GRAVITY[1])
    gap = torch.stack((mismatch, (stance[:, 1] - stance[:, 0]) / weight_metre_second), dim=1)
    return nodes[1:-1], R[:, 1:-1], gap


def _ballistic_flight(problem: Problem, q: Tensor, timing: Timing) -> tuple[Tensor, Tensor]:
    """Root positions at flight samples from the parabola through the stance centres of
    mass at lift-off and touchdown, and the angles; and the stance velocities less the
    parabola's ``(B, F, 2, 3)``; in the physical time of ``timing``."""
    F, B = problem.flights, q.shape[0]
    if F == 0:
        return q, q.new_zeros((B, 0, 2, 3))
    ends = torch.stack((problem.lift_off, problem.touchdown), dim=1)  # (F, 2)
    window = (
        timing.times[:, ends]
        if timing.warped
        else problem.flight_window.to(q.dtype).expand(B, -1, -1)
    )  # (B, F, 2)
    duration = (window[..., 1] - window[..., 0])[:, :, None]
    gravity = torch.tensor(GRAVITY, dtype=q.dtype)
    samples = torch.nonzero(problem.flight_phase >= 0).flatten()
    stencil = problem.velocity_stencil.flatten()  # (6F,)
    # One pass of the kinematics for the stance stencils and the flight samples.
    poses = q[:, torch.cat((stencil, samples))]
    com = center_of_mass(problem.body, poses)
    stance = com[:, : stencil.numel()].reshape(B, F, 2, 3, 3)
    lift_off, touchdown = stance[:, :, 0, 2], stance[:, :, 1, 0]
    velocity = (touchdown - lift_off) / duration - 0.5 * gravity * duration
    parabola = torch.stack((velocity, velocity + gravity * duration), dim=2)  # (B, F, 2, 3)
    weights = problem.velocity_weights.to(q.dtype)[None, :, :, :, None]
    if timing.warped:  # the stencils differentiate in tau: d/dt = d/dtau / r
        weights = weights / timing.rate[:, ends][..., None, None]
    # No stance before a flight that begins the motion or after one that ends it.
    has_stance = (problem.velocity_weights != 0).any(-1)[None, :, :, None]  # (1, F, 2, 1)
    gap = torch.where(has_stance, (weights * stance).sum(-2) - parabola, 0.0)
    if samples.numel() == 0:
        return q, gap
    flight = problem.flight_phase[samples]
    tau = (timing.times[:, samples] - window[:, flight, 0])[:, :, None]
    path = lift_off[:, flight] + velocity[:, flight] * tau + 0.5 * gravity * tau * tau
    offset = com[:, stencil.numel() :] - poses[:, stencil.numel() :, :3]
    q = q.clone()
    q[:, samples, :3] = path - offset
    return q, gap


def ancestor_transforms(
    skeleton: Skeleton, q: Tensor, joints: list[int]
) -> dict[int, tuple[Tensor, Tensor]]:
    """World rotation ``(..., 3, 3)`` and origin ``(..., 3)`` of ``joints`` and their
    ancestors only (forward kinematics of the few joints IK needs)."""
    needed: set[int] = set()
    for j in joints:
        while j >= 0 and j not in needed:
            needed.add(j)
            j = skeleton.parents[j]
    R_local = local_rotations(skeleton, q)
    offsets = torch.tensor(skeleton.offsets, dtype=q.dtype)
    out: dict[int, tuple[Tensor, Tensor]] = {}
    for j in sorted(needed):
        if j == 0:
            out[0] = (R_local[..., 0, :, :], q[..., :3] + offsets[0])
            continue
        R_p, x_p = out[skeleton.parents[j]]
        out[j] = (R_p @ R_local[..., j, :, :], x_p + (R_p @ offsets[j][:, None])[..., 0])
    return out


def _unwrap_in_time(angles: Tensor) -> Tensor:
    """Remove 2 pi jumps between consecutive samples of ``angles (B, S, ..., 3)``, keeping the
    first sample: an angle crossing +-pi must not read as a turn the other way."""
    two_pi = 2 * math.pi
    step = angles[:, 1:] - angles[:, :-1]
    jumps = two_pi * torch.round(step / two_pi).detach()
    return angles - torch.cat((torch.zeros_like(jumps[:, :1]), jumps.cumsum(dim=1)), dim=1)


def _hinge_channels(
    order: str, channel: str, axis: tuple[float, float, float], flexion: Tensor
) -> Tensor:
    """Euler channels ``(..., 3)`` of a hinge about coordinate ``channel``: the flexion
    (signed by the axis direction) on that channel, zero on the others."""
    sign = float(np.sign(axis["XYZ".index(channel)]))
    zero = torch.zeros_like(flexion)
    return torch.stack([sign * flexion if a == channel else zero for a in order], dim=-1)


def foot_frames(
    problem: Problem, side: int, pitch: Tensor, dtype: torch.dtype
) -> tuple[Tensor, Tensor]:
    """Where the ankle goes and how it turns so that the foot stands on its target,
    facing its way, with its heel lifted ``pitch (B, S)`` radians about the toe: world
    ankle position ``(B, S, 3)`` and rotation ``(B, S, 3, 3)``. At zero pitch the support
    centre is on the target; lifting the heel keeps the toe where it was (a foot rolls
    onto its toes before lift-off, which lengthens the leg by up to its length). In a
    heel contact the heel stays where the flat foot's was and a negative pitch raises
    the toes about it (a heel strike)."""
    foot = problem.feet[side]
    R_yaw = axis_rotation("Y", problem.facing[..., side]).to(dtype)  # (B', S, 3, 3)
    heel, toe = (torch.tensor(v, dtype=dtype) for v in (foot.heel, foot.toe))
    centre = 0.5 * (heel + toe)
    up = torch.tensor([0.0, 1.0, 0.0], dtype=dtype)
    lateral = torch.linalg.cross(up, toe - heel)
    lateral = lateral / lateral.norm()
    R_lift = rodrigues(lateral.expand(*pitch.shape, 3), pitch)  # (B, S, 3, 3)
    R_foot = R_yaw @ R_lift
    on_heel = problem.contact_part[:, side] == HEEL  # (S,)
    if not bool(on_heel.any()):
        toe_world = problem.targets[..., side, :] + (R_yaw @ (toe - centre)[:, None])[..., 0]
        return toe_world - (R_foot @ toe[:, None])[..., 0], R_foot
    # A heel contact turns the foot about its heel (negative pitch: the toes rise).
    pivot = torch.where(on_heel[:, None], heel, toe)[..., None]  # (S, 3, 1)
    pivot_world = problem.targets[..., side, :] + (R_yaw @ (pivot - centre[:, None]))[..., 0]
    return pivot_world - (R_foot @ pivot)[..., 0], R_foot


def _faded(problem: Problem, sides: list[int], stance: Tensor, end: int) -> tuple[Tensor, Tensor]:
    """What each sample takes of the stance ``end`` (0: before, 1: after) of the legs
    ``sides`` (one per column ``J`` of ``stance (B, S, J, ...)``): that stance sample's
    values ``(B, S, J, ...)`` and the fade weights ``(S, J)`` (:func:`blend_layout`)."""
    index = problem.blend_index[end][:, sides]  # (S, J)
    shape = (stance.shape[0], *index.shape, *stance.shape[3:])
    spread = index.reshape(1, *index.shape, *([1] * (stance.dim() - 3))).expand(shape)
    weight = problem.blend_weight[end][:, sides].to(stance.dtype)
    return stance.gather(1, spread), weight


def _blended_angles(problem: Problem, sides: list[int], pca: Tensor, ik: Tensor) -> Tensor:
    """Hinges' angles ``(B, S, J, 3)``: the IK's ``ik`` in stance, in the air the space's
    ``pca`` plus the stances' corrections faded (:func:`blend_layout`)."""
    blended = pca
    for end in range(2):  # the stances before and after
        stance, weight = _faded(problem, sides, ik - pca, end)
        blended = blended + weight[..., None] * stance
    return blended


def _blended_rotations(problem: Problem, sides: list[int], pca: Tensor, ik: Tensor) -> Tensor:
    """Joints' rotations ``(B, S, J, 3, 3)``: the IK's ``ik`` in stance, in the air the
    space's ``pca`` turned by the stances' corrections ``pca^T ik``, each scaled to its
    fade weight (:func:`blend_layout`) about its own axis.

    Why in rotations, not Euler angles: the IK's triple is the one nearest the space's,
    and where the two triples of a rotation are about as near (a hip flexed to its
    order's gimbal lock) the choice flips, which the stance sample does not feel (the
    same rotation) but a fraction of the difference carried into the air does: on the 2 s
    jump a flip at touchdown turned the flight's last samples' thigh and moved the root's
    residual torque there by 523 N m under a change of 1e-8 in one unknown, and stage 2's
    line search stalled.
    """
    correction = matrix_to_quaternion(pca.transpose(-1, -2) @ ik)
    blended = pca
    for end in range(2):  # the stances before and after
        stance, weight = _faded(problem, sides, correction, end)
        blended = blended @ quaternion_to_matrix(
            quaternion_power(stance, _in_the_air(stance, weight))
        )
    return blended


def _in_the_air(correction: Tensor, weight: Tensor) -> Tensor:
    """``(B, S, J)`` powers of the corrections ``(B, S, J, 4)`` (unit quaternions): the
    fade ``weight (S, J)``, and in the air (weights below 1) less of a correction near a
    half turn, none of a half turn: ``weight ** (1 / f)`` with ``f`` the
    :func:`_fade_near_half_turn` of the correction's angle (1 short of
    :data:`HALF_TURN_FADE`, where the power is the weight itself).

    Why: a fraction of a half turn about ``n`` differs from the same fraction about
    ``-n``, the same half turn, so where a correction passed it the air's legs jumped:
    stage 2 of the whole 13_11 jump, with the flight's spread faded as well, stalled
    there (a thigh's rotation at a flight sample jumping by 1.9 under changes of 1e-8).
    In stance (weight 1) the correction is whole, whatever its angle, and the power
    tends to it as the weight does: faded as ``f weight`` instead, the leap's ankle,
    corrected by 167 deg at its lift-off, jumped by 0.63 rad between the lift-off sample
    and one 0.2 us later (3e6 rad/s, which turned the output's flight 80 deg in 8 ms).
    The weight's slope is zero where a stance ends, so the power's is too.
    """
    v = correction[..., 1:]
    half = torch.atan2(torch.sqrt((v * v).sum(-1) + 1e-300), correction[..., 0].abs())
    fade = _fade_near_half_turn(2.0 * half)
    in_air = weight < 1.0
    # Safe values off the branch each sample takes keep the gradients finite: a zero
    # weight's logarithm, and a half turn's zero fade (1e-100 squared stays normal).
    log_weight = torch.log(torch.where(in_air, weight, 1.0).clamp_min(1e-300))
    faded = torch.exp(log_weight / fade.clamp_min(1e-100))
    return torch.where(in_air & (fade < 1.0), faded, weight)


@dataclass(frozen=True)
class _LegJoints:
    """IK-driven joints of the legs down, gathered to be blended in one pass: per joint
    its leg, its channel indices ``(3,)`` and the IK's rotation ``(B, S, 3, 3)`` or, for
    a hinge knee, channels ``(B, S, 3)``."""

    sides: list[int] = field(default_factory=list)
    channels: list[list[int]] = field(default_factory=list)
    targets: list[Tensor] = field(default_factory=list)


def _blend_legs(problem: Problem, q: Tensor, joints: _LegJoints, order: str | None) -> Tensor:
    """``q (B, S, C)`` with the ``joints``' channels blended: hinges (``order`` None) or
    rotations whose channels are in Euler ``order``."""
    if not joints.sides:
        return q
    idx = torch.tensor(joints.channels)  # (J, 3)
    pca = q[..., idx]  # (B, S, J, 3)
    ik = torch.stack(joints.targets, dim=2)
    if order is None:
        blended = _blended_angles(problem, joints.sides, pca, ik)
    else:
        rotation = _blended_rotations(problem, joints.sides, euler_to_matrix(pca, order), ik)
        blended = _unwrap_in_time(_nearest_euler(matrix_to_euler(rotation, order), pca, order))
    return q.index_copy(-1, idx.flatten(), blended.flatten(-2))


def _legs_by_ik(
    problem: Problem, q: Tensor, swivel: Tensor, pitch: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """Leg angles by IK where the foot is down (Section 4.2), and the IK corrections of
    the stances before and after fading out in the air (:data:`BLEND_TIME`)."""
    skeleton = problem.skeleton
    hips = ancestor_transforms(skeleton, q, [leg.hip for leg in problem.legs])
    violations, excesses = [], []
    hinges = _LegJoints()
    rotations: dict[str, _LegJoints] = {}
    for side, leg in enumerate(problem.legs):
        down = problem.down[:, side]
        if not bool(down.any()):
            violations.append(-torch.ones(q.shape[:2], dtype=q.dtype))
            excesses.append(torch.zeros(q.shape[:2], dtype=q.dtype))
            continue
        ankle, R_foot = foot_frames(problem, side, pitch[..., side], q.dtype)
        parent = skeleton.parents[leg.hip]
        solution = solve_leg(
            leg, hips[leg.hip][1], hips[parent][0], ankle, R_foot, swivel[..., side], REACH_LIMIT
        )
        for joint, R in (
            (leg.hip, solution.hip),
            (leg.knee, solution.knee),
            (leg.ankle, solution.ankle),
        ):
            order = skeleton.rotation_order(joint)
            if joint == leg.knee and leg.knee_channel is not None:
                group = hinges
                R = _hinge_channels(order, leg.knee_channel, leg.knee_axis, solution.flexion)
            else:
                group = rotations.setdefault(order, _LegJoints())
            group.sides.append(side)
            group.channels.append(list(skeleton.rotation_channel_indices(joint)))
            group.targets.append(R)
        violations.append(
            torch.where(
                down[None, :], solution.reach_excess, -torch.ones_like(solution.reach_excess)
            )
        )
        excess = solution.flexion - problem.knee_limit[side]
        excesses.append(torch.where(down[None, :], excess, torch.zeros_like(excess)))
    q = _blend_legs(problem, q, hinges, None)
    for order, group in rotations.items():
        q = _blend_legs(problem, q, group, order)
    return q, torch.stack(violations, dim=-1), torch.stack(excesses, dim=-1)
