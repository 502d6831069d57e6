"""The rigid-body model of a skeleton: segment masses, centres of mass, inertias, feet.

Segment parameters are de Leva's adjustments of Zatsiorsky-Seluyanov's data:
P. de Leva, "Adjustments to Zatsiorsky-Seluyanov's segment inertia parameters",
J. Biomechanics 29(9):1223-1230, 1996, Table 4 (males): mass as a fraction of body mass,
centre of mass as a fraction of the segment length from the first of its two endpoints,
and radii of gyration about the sagittal, transverse and longitudinal axes as fractions
of the segment length.

Each segment rides on one joint (the joint whose rotation moves it) and spans two
points of the rest pose (joint origins or end sites). At rest every joint frame is
aligned with the world (all angles zero), so centres of mass and inertia axes found in
the rest pose are directly the segment's constants in its joint frame. Joints without a
segment (the CMU hip and collar joints, fingers, eyes) carry no mass; fingers and eyes
barely move, and their mass is part of the hand and head.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from solver.kinematics import end_site_positions, forward_kinematics
from solver.skeleton import FloatArray, Skeleton

DEFAULT_MASS = 70.0  # kg


@dataclass(frozen=True)
class DeLevaSegment:
    """One row of de Leva (1996), Table 4, males."""

    mass: float
    com: float
    r_sagittal: float
    r_transverse: float
    r_longitudinal: float


# de Leva (1996), Table 4, males. Trunk segments: com from the cranial endpoint
# (SUPR for UPT, XYPH for MPT, OMPH for LPT); head from the vertex; limbs from the
# proximal joint; hand from the wrist to MET3; foot from the heel to the toe tip.
DE_LEVA = {
    "head": DeLevaSegment(0.0694, 0.5976, 0.362, 0.376, 0.312),
    "upper_trunk": DeLevaSegment(0.1596, 0.2999, 0.716, 0.454, 0.659),
    "middle_trunk": DeLevaSegment(0.1633, 0.4502, 0.482, 0.383, 0.468),
    "lower_trunk": DeLevaSegment(0.1117, 0.6115, 0.615, 0.551, 0.587),
    "upper_arm": DeLevaSegment(0.0271, 0.5772, 0.285, 0.269, 0.158),
    "forearm": DeLevaSegment(0.0162, 0.4574, 0.276, 0.265, 0.121),
    "hand": DeLevaSegment(0.0061, 0.7900, 0.628, 0.513, 0.401),
    "thigh": DeLevaSegment(0.1416, 0.4095, 0.329, 0.329, 0.149),
    "shank": DeLevaSegment(0.0433, 0.4459, 0.255, 0.249, 0.103),
    "foot": DeLevaSegment(0.0137, 0.4415, 0.257, 0.245, 0.124),
}
# de Leva has no toe segment. Where a skeleton has toes they take this share of the
# foot's mass (an assumption of lowdim, not a measured value), centred on the toe bone.
TOE_SHARE = 0.15


@dataclass(frozen=True)
class SegmentSpec:
    """Where a de Leva segment sits on a skeleton.

    kind: key of :data:`DE_LEVA`; joint: the joint that carries it; start, end: rest-pose
    points, the segment's endpoints with de Leva's centre-of-mass fraction measured from
    ``start``. A point is a joint name (its origin), ``"end:J"`` (J's first end site),
    ``"mid:A,B"`` (the midpoint of two joint origins) or ``"along:P,Q,F"`` (``P + F (Q -
    P)`` for points P and Q). share: fraction of the row's mass.
    """

    kind: str
    joint: str
    start: str
    end: str
    share: float = 1.0
    com: float | None = None  # overrides de Leva's fraction (toes)


def _limbs(side: str, names: dict[str, str]) -> list[SegmentSpec]:
    """Arm and leg segments of one side from a name map (role -> joint name)."""
    n = {k: v.format(s=side) for k, v in names.items()}
    specs = [
        SegmentSpec("upper_arm", n["shoulder"], n["shoulder"], n["elbow"]),
        SegmentSpec("forearm", n["elbow"], n["elbow"], n["wrist"]),
        SegmentSpec("hand", n["hand"], n["hand"], n["met3"]),
        SegmentSpec("thigh", n["hip"], n["hip"], n["knee"]),
        SegmentSpec("shank", n["knee"], n["knee"], n["ankle"]),
    ]
    if "toe" in n:
        specs += [
            SegmentSpec("foot", n["ankle"], n["ankle"], f"end:{n['toe']}", share=1 - TOE_SHARE),
            SegmentSpec("foot", n["toe"], n["toe"], f"end:{n['toe']}", share=TOE_SHARE, com=0.5),
        ]
    else:
        specs.append(SegmentSpec("foot", n["ankle"], n["ankle"], f"end:{n['ankle']}"))
    return specs


BODY_LAYOUTS: dict[str, tuple[SegmentSpec, ...]] = {
    "cgspeed-daz": (
        SegmentSpec("lower_trunk", "hip", "abdomen", "mid:lThigh,rThigh"),
        SegmentSpec("middle_trunk", "abdomen", "chest", "abdomen"),
        SegmentSpec("upper_trunk", "chest", "neck", "chest"),
        # No vertex point: the head is taken as the span from the neck to the eyes,
        # doubled (eye height is about half the C7-vertex height).
        SegmentSpec("head", "head", "head-top", "neck"),
        *[
            s
            for side in "lr"
            for s in _limbs(
                side,
                {
                    "shoulder": "{s}Shldr",
                    "elbow": "{s}ForeArm",
                    "wrist": "{s}Hand",
                    "hand": "{s}Hand",
                    "met3": "{s}Mid1",
                    "hip": "{s}Thigh",
                    "knee": "{s}Shin",
                    "ankle": "{s}Foot",
                },
            )
        ],
    ),
    "cmu-asf-bvh": (
        SegmentSpec("lower_trunk", "hip", "hip", "mid:lfemur,rfemur"),
        SegmentSpec("middle_trunk", "lowerback", "upperback", "lowerback"),
        SegmentSpec("upper_trunk", "upperback", "thorax", "upperback"),
        SegmentSpec("head", "head", "end:head", "lowerneck"),
        *[
            s
            for side in "lr"
            for s in _limbs(
                side,
                {
                    "shoulder": "{s}humerus",
                    "elbow": "{s}radius",
                    "wrist": "{s}wrist",
                    "hand": "{s}hand",
                    "met3": "{s}fingers",
                    "hip": "{s}femur",
                    "knee": "{s}tibia",
                    "ankle": "{s}foot",
                    "toe": "{s}toes",
                },
            )
        ],
    ),
    "cmu-31": (
        SegmentSpec("lower_trunk", "Hips", "Hips", "mid:LeftHip,RightHip"),
        SegmentSpec("middle_trunk", "lowerback", "Chest", "lowerback"),
        SegmentSpec("upper_trunk", "Chest", "Chest2", "Chest"),
        SegmentSpec("head", "Head", "end:Head", "lowerneck"),
        *[
            s
            for side, S in (("l", "Left"), ("r", "Right"))
            for s in _limbs(
                side,
                {
                    "shoulder": f"{S}Shoulder",
                    "elbow": f"{S}Elbow",
                    "wrist": f"{S}Wrist",
                    "hand": "{s}hand",
                    "met3": f"{S[0]}Fingers",
                    "hip": f"{S}Hip",
                    "knee": f"{S}Knee",
                    "ankle": f"{S}Ankle",
                    "toe": f"{S}Toe",
                },
            )
        ],
    ),
    "cgspeed-mb": (
        SegmentSpec("lower_trunk", "Hips", "Hips", "mid:LeftUpLeg,RightUpLeg"),
        SegmentSpec("middle_trunk", "LowerBack", "Spine", "LowerBack"),
        SegmentSpec("upper_trunk", "Spine", "Spine1", "Spine"),
        SegmentSpec("head", "Head", "end:Head", "Neck"),
        *[
            s
            for side, S in (("l", "Left"), ("r", "Right"))
            for s in _limbs(
                side,
                {
                    "shoulder": f"{S}Arm",
                    "elbow": f"{S}ForeArm",
                    "wrist": f"{S}Hand",
                    "hand": f"{S}Hand",
                    "met3": f"{S}HandIndex1",
                    "hip": f"{S}UpLeg",
                    "knee": f"{S}Leg",
                    "ankle": f"{S}Foot",
                    "toe": f"{S}ToeBase",
                },
            )
        ],
    ),
}
# The ASF/AMC originals have the joints of the ASF-named BVH release.
BODY_LAYOUTS["cmu-asf-amc"] = BODY_LAYOUTS["cmu-asf-bvh"]

# de Leva's (male) hand length, wrist to third metacarpale, over his forearm length,
# elbow to wrist: 8.62 / 26.89 cm. The DeepMimic hand is fixed to the forearm and has
# no point of its own beyond the wrist.
HAND_PER_FOREARM = 8.62 / 26.89


def _humanoid3d_limbs(side: str) -> list[SegmentSpec]:
    """One side of the DeepMimic humanoid3d: revolute elbows and knees, the hand fixed to
    the forearm (carried by the elbow, from the wrist's end site on along the forearm)."""
    shoulder, elbow, hip, knee, ankle = (
        f"{side}_{joint}" for joint in ("shoulder", "elbow", "hip", "knee", "ankle")
    )
    wrist = f"end:{elbow}"
    return [
        SegmentSpec("upper_arm", shoulder, shoulder, elbow),
        SegmentSpec("forearm", elbow, elbow, wrist),
        SegmentSpec("hand", elbow, wrist, f"along:{elbow},{wrist},{1 + HAND_PER_FOREARM}"),
        SegmentSpec("thigh", hip, hip, knee),
        SegmentSpec("shank", knee, knee, ankle),
        SegmentSpec("foot", ankle, ankle, f"end:{ankle}"),
    ]


# The humanoid3d's pelvis (its root body) reaches up to the chest joint, and its chest
# body from there to the neck: de Leva's lower trunk on the root, his middle and upper
# trunk on the chest, split halfway between the chest and neck joints (the xiphoid's
# place in his proportions: upper trunk 24.3 cm, middle 21.5 cm, male).
BODY_LAYOUTS["deepmimic-humanoid3d"] = (
    SegmentSpec("lower_trunk", "root", "chest", "mid:left_hip,right_hip"),
    SegmentSpec("middle_trunk", "chest", "mid:chest,neck", "chest"),
    SegmentSpec("upper_trunk", "chest", "neck", "mid:chest,neck"),
    SegmentSpec("head", "neck", "end:neck", "neck"),
    *_humanoid3d_limbs("left"),
    *_humanoid3d_limbs("right"),
)


@dataclass(frozen=True, eq=False)
class Body:
    """Mass properties of a skeleton, one rigid segment per joint (possibly massless).

    mass: ``(J,)`` kg; com: ``(J, 3)`` metres, each segment's centre of mass in its joint
    frame; inertia: ``(J, 3, 3)`` kg m^2 about that centre of mass, in the joint frame;
    total_mass: kg.
    """

    skeleton: Skeleton
    mass: FloatArray
    com: FloatArray
    inertia: FloatArray

    @property
    def total_mass(self) -> float:
        return float(self.mass.sum())

    def tensors(self, dtype: torch.dtype = torch.float64) -> tuple[torch.Tensor, ...]:
        """``(mass (J,), com (J, 3), inertia (J, 3, 3))`` as tensors."""
        return tuple(torch.tensor(a, dtype=dtype) for a in (self.mass, self.com, self.inertia))


def _rest_points(skeleton: Skeleton) -> tuple[dict[str, FloatArray], dict[str, FloatArray]]:
    pose = forward_kinematics(skeleton, torch.zeros(skeleton.num_channels, dtype=torch.float64))
    origins = {n: pose.position[j].numpy() for j, n in enumerate(skeleton.names)}
    sites = end_site_positions(skeleton, pose).numpy()
    ends: dict[str, FloatArray] = {}
    for site, point in zip(skeleton.end_sites, sites, strict=True):
        ends.setdefault(skeleton.names[site.parent], point)
    return origins, ends


def _point(name: str, origins: dict[str, FloatArray], ends: dict[str, FloatArray]) -> FloatArray:
    if name.startswith("end:"):
        return ends[name[4:]]
    if name.startswith("mid:"):
        a, b = name[4:].split(",")
        return 0.5 * (origins[a] + origins[b])
    if name.startswith("along:"):
        a, b, fraction = name[6:].split(",")
        first, second = _point(a, origins, ends), _point(b, origins, ends)
        along: FloatArray = first + float(fraction) * (second - first)
        return along
    if name == "head-top":
        eyes = np.stack([p for n, p in origins.items() if n.lower().endswith("eye")])
        neck = origins["neck"]
        top: FloatArray = neck + 2.0 * (eyes.mean(axis=0) - neck)
        return top
    return origins[name]


def _principal_axes(longitudinal: FloatArray) -> FloatArray:
    """Columns (sagittal, transverse, longitudinal) of a right-handed frame.

    The sagittal axis (flexion-extension) is taken mediolateral: world X made
    orthogonal to the segment, or world Z for segments lying along X (arms at rest).
    """
    reference = (
        np.array([1.0, 0.0, 0.0]) if abs(longitudinal[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
    )
    sagittal = reference - reference.dot(longitudinal) * longitudinal
    sagittal /= np.linalg.norm(sagittal)
    transverse = np.cross(longitudinal, sagittal)
    return np.stack((sagittal, transverse, longitudinal), axis=1)


def segment_inertia(
    spec: SegmentSpec, total_mass: float, start: FloatArray, end: FloatArray
) -> tuple[float, FloatArray, FloatArray]:
    """Mass (kg), centre of mass (world rest pose, metres) and inertia about it (kg m^2)."""
    row = DE_LEVA[spec.kind]
    mass = total_mass * row.mass * spec.share
    axis = end - start
    length = float(np.linalg.norm(axis))
    if length <= 0:
        raise ValueError(f"segment {spec.kind} on {spec.joint} has zero length")
    com = start + (row.com if spec.com is None else spec.com) * axis
    radii = np.array([row.r_sagittal, row.r_transverse, row.r_longitudinal]) * length
    R = _principal_axes(axis / length)
    return mass, com, R @ np.diag(mass * radii**2) @ R.T


def build_body(skeleton: Skeleton, convention: str, total_mass: float = DEFAULT_MASS) -> Body:
    """The de Leva body of ``skeleton`` (a skeleton of ``convention``), ``total_mass`` kg."""
    if not (np.isfinite(total_mass) and total_mass > 0):
        raise ValueError(f"total_mass must be positive, got {total_mass}")
    if convention not in BODY_LAYOUTS:
        raise ValueError(
            f"no body layout for convention {convention!r}; known: {', '.join(BODY_LAYOUTS)}"
        )
    J = skeleton.num_joints
    mass, first_moment, inertia = np.zeros(J), np.zeros((J, 3)), np.zeros((J, 3, 3))
    origins, ends = _rest_points(skeleton)
    pieces: list[tuple[int, float, FloatArray, FloatArray]] = []
    for spec in BODY_LAYOUTS[convention]:
        try:
            j = skeleton.index(spec.joint)
            start, end = _point(spec.start, origins, ends), _point(spec.end, origins, ends)
        except KeyError as exc:
            raise ValueError(f"skeleton lacks a joint of the {convention} layout: {exc}") from None
        m, c, I = segment_inertia(spec, total_mass, start, end)
        pieces.append((j, m, c, I))
        mass[j] += m
        first_moment[j] += m * c
    com_world = first_moment / np.where(mass > 0, mass, 1.0)[:, None]
    for j, m, c, I in pieces:
        d = c - com_world[j]  # parallel-axis shift when two segments share a joint
        inertia[j] += I + m * (d.dot(d) * np.eye(3) - np.outer(d, d))
    com_local = np.where(
        mass[:, None] > 0, com_world - np.array([origins[n] for n in skeleton.names]), 0.0
    )
    return Body(skeleton=skeleton, mass=mass, com=com_local, inertia=inertia)
