"""Automatic choice of basis clips from a job's contacts and direction (the paper's Section 6).

The paper's authors "implemented a simpler algorithm that looks only at contact
information and the overall direction of the motion to select motions from the
database". This is such an algorithm. A :class:`SelectionQuery` is the contact schedule
(which feet are down in each phase and for how long) and the overall direction
(displacement in the start facing frame and turn); every database clip is described the
same way from its detected contacts and its root path; clips are ranked by

``distance = w_contact * contact_distance + w_direction * direction_distance``

* contact_distance = Jaccard distance of the sets of phase kinds (double support, single
  support, flight) + Jaccard distance of the sets of transitions between kinds (a single
  support followed by one on the other foot is its own kind of transition) + the mean
  ``|ln(duration ratio)|`` of the mean duration of each kind both have. Left and right
  are mirror images and are not told apart. Phases under ``edge_min`` seconds at either
  end are dropped (contact detection labels the first ~50 ms of cgspeed clips as flight),
  and mean durations use interior phases where there are any, since a clip's first and
  last phases are cut by its ends.
* direction_distance = ``|dp_q - dp_c| / (|dp_q| + |dp_c| + scale)`` for the horizontal
  displacements ``dp`` (metres) plus ``|turn_q - turn_c| / (pi/2)`` (radians).

A basis must hold clips of one skeleton convention; a query may name one, and the
ranking then keeps only clips of it.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable, Sequence
from collections.abc import Set as AbstractSet
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from schemas.spec import ContactTarget, JobSpec
from solver.contacts import SIDES, ContactPhase
from solver.database import ClipNotFoundError, MotionDatabase
from solver.motion import Motion
from solver.rotation import euler_to_matrix, heading_angle

PhaseKind = Literal["double", "single", "flight"]


@dataclass(frozen=True)
class QueryPhase:
    """One phase of a contact schedule: the feet on the ground and for how long.

    contacts: a subset of ``{"left", "right"}`` (empty: flight); duration: seconds > 0.
    """

    contacts: frozenset[str]
    duration: float

    def __post_init__(self) -> None:
        bad = set(self.contacts) - set(SIDES)
        if bad:
            raise ValueError(f"contacts must be 'left' and/or 'right', got {sorted(bad)}")
        if not (math.isfinite(self.duration) and self.duration > 0):
            raise ValueError(f"phase duration must be positive seconds, got {self.duration}")

    @property
    def kind(self) -> PhaseKind:
        kinds: tuple[PhaseKind, PhaseKind, PhaseKind] = ("flight", "single", "double")
        return kinds[len(self.contacts)]


@dataclass(frozen=True)
class SelectionQuery:
    """What a job asks for, as far as basis selection looks.

    phases: the contact schedule in order; displacement: ``(x, z)`` metres of the root
    over the motion, in the frame where the character starts facing +Z; turn: radians of
    heading change about +Y (the sense of :func:`solver.rotation.heading_angle`);
    convention: keep only clips of this skeleton convention (None: any).
    """

    phases: tuple[QueryPhase, ...]
    displacement: tuple[float, float] = (0.0, 0.0)
    turn: float = 0.0
    convention: str | None = None

    def __post_init__(self) -> None:
        if not self.phases:
            raise ValueError("a query needs at least one contact phase")
        if not all(math.isfinite(v) for v in (*self.displacement, self.turn)):
            raise ValueError("displacement and turn must be finite")


@dataclass(frozen=True)
class SelectionWeights:
    """Weights and scales of the ranking distance (see the module notes).

    contact, direction: weights; displacement_scale: metres added to the displacement
    normaliser so that near-zero displacements compare gently; turn_scale: radians that
    count as distance 1; edge_min: seconds below which a first or last phase is ignored.
    """

    contact: float = 1.0
    direction: float = 1.0
    displacement_scale: float = 0.5
    turn_scale: float = math.pi / 2
    edge_min: float = 0.1


@dataclass(frozen=True)
class ClipDescription:
    """A database clip described like a query: id, behaviour label, convention, query."""

    clip_id: str
    behavior: str
    convention: str
    query: SelectionQuery


@dataclass(frozen=True)
class Suggestion:
    """One ranked clip: its total distance and the two parts of it (before weights)."""

    clip_id: str
    behavior: str
    convention: str
    distance: float
    contact_distance: float
    direction_distance: float


# -- describing clips --------------------------------------------------------------------


def phases_from_contacts(contacts: Iterable[ContactPhase]) -> tuple[QueryPhase, ...]:
    """Detected contact phases as query phases (which feet are down, seconds)."""
    return tuple(
        QueryPhase(
            frozenset(
                s for s, state in zip(SIDES, (p.left, p.right), strict=True) if state != "none"
            ),
            p.end_time - p.start_time,
        )
        for p in contacts
        if p.end_time > p.start_time
    )


def clip_direction(motion: Motion) -> tuple[tuple[float, float], float]:
    """Overall direction of a clip: root displacement ``(x, z)`` metres from the first to
    the last frame in the frame where the root faces +Z at frame 0, and the heading change
    in radians (unwrapped over every frame, so a 270 degree turn reads 4.71)."""
    if motion.num_frames < 2:
        raise ValueError(f"a clip's direction needs 2 frames, got {motion.num_frames}")
    skeleton = motion.skeleton
    root_angles = motion.channels[:, list(skeleton.rotation_channel_indices(0))]
    R = euler_to_matrix(torch.from_numpy(root_angles.copy()), skeleton.rotation_order(0))
    yaw = np.unwrap(heading_angle(R).numpy())
    root = motion.root_position()
    dx, dz = root[-1, 0] - root[0, 0], root[-1, 2] - root[0, 2]
    # Rotate by -yaw0 about +Y: the start heading becomes +Z.
    c, s = math.cos(yaw[0]), math.sin(yaw[0])
    x, z = c * dx - s * dz, s * dx + c * dz
    return (float(x), float(z)), float(yaw[-1] - yaw[0])


def job_query(spec: JobSpec, convention: str | None = None) -> SelectionQuery:
    """A job spec as a query: its phases' feet (hands do not count) and durations (the
    middle of the allowed range where a duration is left open), and its direction from
    the contact targets: the displacement from the centre of the first stance's targets
    to the last one's, in the frame of the first stance's facing, and the turn (the
    spec's ``controls.turn_deg`` where given, else the change of the targets' facing)."""
    phases = []
    for phase in spec.phases:
        feet = frozenset(
            c.limb.removesuffix("_foot") for c in phase.contacts if c.limb.endswith("_foot")
        )
        duration = phase.duration
        if duration is None:
            duration = 0.5 * (phase.min_duration + phase.max_duration)
        phases.append(QueryPhase(feet, duration))
    stances = [_placement(phase.contacts) for phase in spec.phases]
    placed = [stance for stance in stances if stance is not None]
    displacement, turn = (0.0, 0.0), 0.0
    if placed:
        (start, heading), (end, last_heading) = placed[0], placed[-1]
        dx, dz = end - start
        c, s = math.cos(heading), math.sin(heading)
        displacement = (float(c * dx - s * dz), float(s * dx + c * dz))
        turn = last_heading - heading
    if spec.controls.turn_deg is not None:
        turn = math.radians(spec.controls.turn_deg)
    return SelectionQuery(tuple(phases), displacement, turn, convention)


def _placement(contacts: Sequence[ContactTarget]) -> tuple[np.ndarray, float] | None:
    """Centre ``(x, z)`` of a phase's placed contacts and their mean facing in radians (as
    written, not wrapped: a spec may count a full turn as 360 degrees); None without a
    contact with both a position and a facing."""
    positions, headings = [], []
    for contact in contacts:
        if contact.position is not None and contact.facing_deg is not None:
            positions.append(contact.position)
            headings.append(math.radians(contact.facing_deg))
    if not positions:
        return None
    heading = sum(headings) / len(headings)
    return np.mean(np.array(positions, dtype=np.float64), axis=0), heading


def select_basis_clips(db: MotionDatabase, spec: JobSpec) -> list[str]:
    """The spec's ``basis.auto_k`` clips nearest the job (:func:`job_query`, ranked by
    :func:`rank_clips`) among the clips of its character's convention, without
    ``basis.exclude``; ValueError when none remains."""
    convention = db.get(spec.character.clip).convention
    same = [r.id for r in db.index() if r.convention == convention]
    ranked = rank_clips(
        job_query(spec, convention),
        describe_clips(db, same),
        spec.basis.auto_k,
        exclude=spec.basis.exclude,
    )
    if not ranked:
        raise ValueError(f"basis 'auto' found no clip of convention {convention!r} to use")
    return [s.clip_id for s in ranked]


def describe_clips(db: MotionDatabase, clip_ids: Iterable[str]) -> list[ClipDescription]:
    """Database clips as :class:`ClipDescription`: detected contacts and root direction
    (loads each clip once); ValueError naming an unknown id."""
    out = []
    for clip_id in clip_ids:
        try:
            record = db.get(clip_id)
        except ClipNotFoundError:
            raise ValueError(f"unknown clip id {clip_id!r} (see `lowdim db list`)") from None
        displacement, turn = clip_direction(db.load(record.id))
        query = SelectionQuery(phases_from_contacts(record.contacts), displacement, turn)
        out.append(ClipDescription(record.id, record.behavior, record.convention, query))
    return out


def describe_database(db: MotionDatabase) -> list[ClipDescription]:
    """Every clip of the database as a :class:`ClipDescription`."""
    return describe_clips(db, [r.id for r in db.index()])


# -- distances ---------------------------------------------------------------------------


def _trimmed(phases: Sequence[QueryPhase], edge_min: float) -> list[QueryPhase]:
    """Phases without short first/last ones, adjacent phases of one kind and side merged."""
    kept = list(phases)
    while len(kept) > 1 and kept[0].duration < edge_min:
        kept.pop(0)
    while len(kept) > 1 and kept[-1].duration < edge_min:
        kept.pop()
    merged: list[QueryPhase] = []
    for p in kept:
        if merged and merged[-1].contacts == p.contacts:
            merged[-1] = QueryPhase(p.contacts, merged[-1].duration + p.duration)
        else:
            merged.append(p)
    return merged


def _transition(a: QueryPhase, b: QueryPhase) -> str:
    if a.kind == "single" and b.kind == "single":
        return "single>other-single"
    return f"{a.kind}>{b.kind}"


def _jaccard(a: AbstractSet[str], b: AbstractSet[str]) -> float:
    union = a | b
    return 0.0 if not union else 1.0 - len(a & b) / len(union)


def _mean_durations(phases: Sequence[QueryPhase]) -> dict[PhaseKind, float]:
    """Mean seconds of each phase kind, over interior phases where the kind has any."""
    interior = phases[1:-1]
    out: dict[PhaseKind, float] = {}
    for kind in {p.kind for p in phases}:
        chosen = [p.duration for p in interior if p.kind == kind] or [
            p.duration for p in phases if p.kind == kind
        ]
        out[kind] = float(np.mean(chosen))
    return out


def contact_distance(
    a: Sequence[QueryPhase], b: Sequence[QueryPhase], weights: SelectionWeights = SelectionWeights()
) -> float:
    """Distance of two contact schedules (see the module notes); 0 for equal schedules."""
    pa, pb = _trimmed(a, weights.edge_min), _trimmed(b, weights.edge_min)
    kinds_a, kinds_b = {p.kind for p in pa}, {p.kind for p in pb}
    trans_a = {_transition(x, y) for x, y in itertools.pairwise(pa)}
    trans_b = {_transition(x, y) for x, y in itertools.pairwise(pb)}
    da, db = _mean_durations(pa), _mean_durations(pb)
    common = kinds_a & kinds_b
    durations = float(np.mean([abs(math.log(da[k] / db[k])) for k in common])) if common else 1.0
    return _jaccard(kinds_a, kinds_b) + _jaccard(trans_a, trans_b) + durations


def direction_distance(
    a: SelectionQuery, b: SelectionQuery, weights: SelectionWeights = SelectionWeights()
) -> float:
    """Distance of two overall directions (see the module notes); 0 for equal ones."""
    pa, pb = np.asarray(a.displacement), np.asarray(b.displacement)
    norm = float(np.linalg.norm(pa) + np.linalg.norm(pb)) + weights.displacement_scale
    return float(np.linalg.norm(pa - pb)) / norm + abs(a.turn - b.turn) / weights.turn_scale


def rank_clips(
    query: SelectionQuery,
    clips: Sequence[ClipDescription],
    k: int = 5,
    exclude: Iterable[str] = (),
    weights: SelectionWeights = SelectionWeights(),
) -> list[Suggestion]:
    """The ``k`` clips nearest the query (ties broken by clip id), skipping ``exclude``
    and, when the query names a convention, clips of other conventions; fewer (maybe
    none) when fewer remain."""
    if k < 1:
        raise ValueError(f"k must be at least 1, got {k}")
    skip = set(exclude)
    ranked = []
    for clip in clips:
        if clip.clip_id in skip:
            continue
        if query.convention is not None and clip.convention != query.convention:
            continue
        c = contact_distance(query.phases, clip.query.phases, weights)
        d = direction_distance(query, clip.query, weights)
        total = weights.contact * c + weights.direction * d
        ranked.append(Suggestion(clip.clip_id, clip.behavior, clip.convention, total, c, d))
    ranked.sort(key=lambda s: (s.distance, s.clip_id))
    return ranked[:k]


# -- evaluation --------------------------------------------------------------------------


@dataclass(frozen=True)
class BehaviorPrecision:
    """Leave-one-out precision at k of one behaviour.

    clips: how many clips carry the label; precision: mean fraction of the top k sharing
    the label; best: the most any ranking could reach, ``min(k, clips - 1) / k``.
    """

    behavior: str
    convention: str
    clips: int
    precision: float
    best: float
    precision_same_convention: float


def _share_of_label(
    clip: ClipDescription,
    clips: Sequence[ClipDescription],
    k: int,
    convention: str | None,
    weights: SelectionWeights,
) -> float:
    """Fraction of the top ``k`` for ``clip``'s own query (itself left out) that carry
    its behaviour label."""
    q = clip.query
    query = SelectionQuery(q.phases, q.displacement, q.turn, convention)
    top = rank_clips(query, clips, k, exclude=[clip.clip_id], weights=weights)
    return sum(s.behavior == clip.behavior for s in top) / k


def evaluate_selection(
    clips: Sequence[ClipDescription], k: int = 5, weights: SelectionWeights = SelectionWeights()
) -> list[BehaviorPrecision]:
    """Leave-one-out precision at ``k`` per behaviour: each clip queries with its own
    contacts and direction, is left out, and counts how many of the top ``k`` share its
    label; once over the whole database and once within the clip's convention."""
    out = []
    for behavior in sorted({c.behavior for c in clips}):
        members = [c for c in clips if c.behavior == behavior]
        anywhere = [_share_of_label(c, clips, k, None, weights) for c in members]
        same = [_share_of_label(c, clips, k, c.convention, weights) for c in members]
        out.append(
            BehaviorPrecision(
                behavior=behavior,
                convention=members[0].convention,
                clips=len(members),
                precision=float(np.mean(anywhere)),
                best=min(k, len(members) - 1) / k,
                precision_same_convention=float(np.mean(same)),
            )
        )
    return out
