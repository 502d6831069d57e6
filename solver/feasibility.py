"""What a spec asks that no body can do, found before optimizing.

The optimizer can only say that its violation stalled; a contradiction in the sketch
itself has a plain reason, and finding it costs nothing. Every test here is a sound
bound from the skeleton's segment lengths alone (never a guess about strength), so a
spec it rejects is infeasible for any pose, and one it passes may still be:

- a foot that stays down from one phase to the next cannot move (contacts are met
  exactly, Section 4.2): its targets in the two phases must agree;
- two feet down together are at most as far apart as the legs reach plus the path
  between the hips through the skeleton;
- the start and end poses fix the root (Section 4.3): each foot down in the first or
  last phase must be within reach of it;
- across a flight the centre of mass moves over the ground at its lift-off velocity:
  the feet down before it and after it are at most the legs' reach from the root on
  either side, the root at most the skeleton's extent from the centre of mass, and the
  centre of mass at most :data:`HUMAN_TOP_SPEED` x the flight's longest duration from
  where it was (the one bound here that is a record, not a length);
- the feet are the only contacts, so the root turns over by more than half a circle
  (``controls.tumble_deg``) only in the air: a flip needs a flight phase.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from schemas.spec import ContactTarget, JobSpec
from solver.ground import FootGeometry
from solver.ik import LegChain
from solver.problem import Problem
from solver.skeleton import Skeleton
from solver.sketch import FLIP_TUMBLE_DEG

# A foot that stays down may be re-stated between phases with rounding, not moved.
MOVE_TOLERANCE_M = 0.01
TURN_TOLERANCE_DEG = 5.0
SIDES = ("left_foot", "right_foot")
# Metres per second: the fastest a human has moved over the ground (12.4 m/s, Usain
# Bolt's peak in the 2009 Berlin 100 m final), rounded up.
HUMAN_TOP_SPEED = 12.5


@dataclass(frozen=True)
class Conflict:
    """One thing a spec asks that cannot be met.

    family: the constraint family it belongs to (``contact``, ``start_pose``,
    ``end_pose``, ``travel``, ``tumble``); phase: the phase index it is found in;
    message: why, in numbers.
    """

    family: str
    phase: int
    message: str


@dataclass(frozen=True)
class Reach:
    """Upper bounds on distances of the skeleton, metres.

    leg: per side, hip to a foot's support centre (thigh + shank + ankle to centre);
    root_to_hip: per side, the root's origin to the hip through the skeleton; hips: one
    hip to the other through the skeleton; extent: the root's origin to the farthest
    joint or end site through the skeleton (every segment's mass lies within it).
    """

    leg: tuple[float, float]
    root_to_hip: tuple[float, float]
    hips: float
    extent: float


def _path_to(skeleton: Skeleton, joint: int, ancestor: int) -> float:
    """Summed bone lengths from ``joint`` up to ``ancestor`` (excluded)."""
    total = 0.0
    while joint != ancestor:
        total += float(np.linalg.norm(skeleton.offsets[joint]))
        joint = skeleton.parents[joint]
        if joint < 0:
            raise ValueError(f"joint {ancestor} is not an ancestor")
    return total


def _ancestors(skeleton: Skeleton, joint: int) -> list[int]:
    out = []
    while joint >= 0:
        out.append(joint)
        joint = skeleton.parents[joint]
    return out


def skeleton_reach(
    skeleton: Skeleton, legs: tuple[LegChain, LegChain], feet: tuple[FootGeometry, FootGeometry]
) -> Reach:
    """The :class:`Reach` of a skeleton with its leg chains and feet (left, right)."""
    leg = tuple(
        chain.reach
        + _path_to(skeleton, foot.joint, chain.ankle)
        + float(np.linalg.norm(foot.centre))
        for chain, foot in zip(legs, feet, strict=True)
    )
    left, right = legs[0].hip, legs[1].hip
    common = next(j for j in _ancestors(skeleton, left) if j in _ancestors(skeleton, right))
    tips = [_path_to(skeleton, j, 0) for j in range(skeleton.num_joints)]
    tips += [
        _path_to(skeleton, e.parent, 0) + float(np.linalg.norm(e.offset))
        for e in skeleton.end_sites
    ]
    return Reach(
        leg=(leg[0], leg[1]),
        root_to_hip=(_path_to(skeleton, left, 0), _path_to(skeleton, right, 0)),
        hips=_path_to(skeleton, left, common) + _path_to(skeleton, right, common),
        extent=max(tips),
    )


def _feet_down(contacts: list[ContactTarget]) -> dict[int, ContactTarget]:
    return {SIDES.index(c.limb): c for c in contacts if c.limb in SIDES}


def _ground_point(contact: ContactTarget) -> np.ndarray:
    assert contact.position is not None
    return np.array([contact.position[0], 0.0, contact.position[1]])


def _turn_deg(a: ContactTarget, b: ContactTarget) -> float:
    if a.facing_deg is None or b.facing_deg is None:
        return 0.0
    return abs(math.degrees(math.remainder(math.radians(b.facing_deg - a.facing_deg), math.tau)))


def contact_conflicts(spec: JobSpec, reach: Reach) -> list[Conflict]:
    """Feet that move while down, and feet down together beyond the legs' span."""
    out = []
    previous: dict[int, ContactTarget] = {}
    for i, phase in enumerate(spec.phases):
        down = _feet_down(phase.contacts)
        for side, contact in down.items():
            before = previous.get(side)
            if before is None or before.position is None or contact.position is None:
                continue
            moved = float(np.linalg.norm(_ground_point(contact) - _ground_point(before)))
            turned = _turn_deg(before, contact)
            if moved > MOVE_TOLERANCE_M or turned > TURN_TOLERANCE_DEG:
                out.append(
                    Conflict(
                        "contact",
                        i,
                        f"phase {i}: {SIDES[side]} stays down from phase {i - 1} but its target "
                        f"moves {moved:.3f} m and turns {turned:.1f} deg: a foot in contact "
                        "cannot move (put a phase without it in between)",
                    )
                )
        if len(down) == 2 and all(c.position is not None for c in down.values()):
            apart = float(np.linalg.norm(_ground_point(down[0]) - _ground_point(down[1])))
            span = reach.leg[0] + reach.leg[1] + reach.hips
            if apart > span:
                out.append(
                    Conflict(
                        "contact",
                        i,
                        f"phase {i}: the feet's targets are {apart:.2f} m apart, beyond what "
                        f"the legs span ({span:.2f} m at most)",
                    )
                )
        previous = down
    return out


def pose_conflicts(
    spec: JobSpec, reach: Reach, start_root: np.ndarray, end_root: np.ndarray
) -> list[Conflict]:
    """Feet down in the first (last) phase out of reach of the start (end) pose's root.

    start_root, end_root: ``(3,)`` metres, the poses' root positions (ground y = 0).
    """
    out = []
    last = len(spec.phases) - 1
    for family, index, root in (("start_pose", 0, start_root), ("end_pose", last, end_root)):
        for side, contact in _feet_down(spec.phases[index].contacts).items():
            if contact.position is None:
                continue
            distance = float(np.linalg.norm(_ground_point(contact) - root))
            limit = reach.root_to_hip[side] + reach.leg[side]
            if distance > limit:
                out.append(
                    Conflict(
                        family,
                        index,
                        f"{family}: its root is {distance:.2f} m from the {SIDES[side]} target "
                        f"of phase {index}, beyond the leg's reach ({limit:.2f} m at most)",
                    )
                )
    return out


def travel_conflicts(spec: JobSpec, reach: Reach) -> list[Conflict]:
    """Feet down before and after a flight farther apart than the body can carry itself
    in the flight's longest duration (module doc)."""
    out = []
    phases = spec.phases
    for i in range(1, len(phases) - 1):
        flight = phases[i]
        if not flight.is_flight:
            continue
        longest = flight.duration if flight.duration is not None else flight.max_duration
        before, after = _feet_down(phases[i - 1].contacts), _feet_down(phases[i + 1].contacts)
        for a_side, a in before.items():
            for b_side, b in after.items():
                if a.position is None or b.position is None:
                    continue
                apart = float(np.linalg.norm(_ground_point(b) - _ground_point(a)))
                limit = (
                    reach.root_to_hip[a_side]
                    + reach.leg[a_side]
                    + reach.root_to_hip[b_side]
                    + reach.leg[b_side]
                    + 2.0 * reach.extent
                    + HUMAN_TOP_SPEED * longest
                )
                if apart > limit:
                    out.append(
                        Conflict(
                            "travel",
                            i,
                            f"phase {i}: the {SIDES[a_side]} target before the flight and the "
                            f"{SIDES[b_side]} target after it are {apart:.2f} m apart, beyond "
                            f"what a body covers in {longest:g} s of flight ({limit:.2f} m at "
                            f"most, at {HUMAN_TOP_SPEED:g} m/s)",
                        )
                    )
    return out


def tumble_conflicts(spec: JobSpec) -> list[Conflict]:
    """A tumble of more than half a circle without a flight (module doc)."""
    tumble = spec.controls.tumble_deg
    if tumble is None or abs(tumble) <= FLIP_TUMBLE_DEG:
        return []
    if any(p.is_flight for p in spec.phases):
        return []
    return [
        Conflict(
            "tumble",
            0,
            f"controls.tumble_deg {tumble:g}: turning over by more than "
            f"{FLIP_TUMBLE_DEG:g} degrees needs a flight phase (the feet are the only "
            "contacts), and the spec has none",
        )
    ]


def spec_conflicts(
    spec: JobSpec,
    skeleton: Skeleton,
    legs: tuple[LegChain, LegChain],
    feet: tuple[FootGeometry, FootGeometry],
    start_root: np.ndarray,
    end_root: np.ndarray,
) -> tuple[Conflict, ...]:
    """Everything of the module doc that the spec violates (empty: none found)."""
    reach = skeleton_reach(skeleton, legs, feet)
    return (
        *contact_conflicts(spec, reach),
        *pose_conflicts(spec, reach, start_root, end_root),
        *travel_conflicts(spec, reach),
        *tumble_conflicts(spec),
    )


def problem_conflicts(problem: Problem) -> tuple[Conflict, ...]:
    """:func:`spec_conflicts` of one job's problem (``B' = 1``)."""
    if problem.jobs != 1:
        raise ValueError(f"one job's problem expected, got a stack of {problem.jobs}")
    xyz = problem.skeleton.position_channel_indices(0)
    index = [xyz[axis] for axis in "XYZ"]
    return spec_conflicts(
        problem.spec,
        problem.skeleton,
        problem.legs,
        problem.feet,
        problem.start[0, index].numpy(),
        problem.end[0, index].numpy(),
    )
