"""The job spec: an animator's sparse sketch of a motion (the paper's Sections 4.3 and 5).

Units are SI (metres, seconds, kilograms); angles typed by people are degrees and say
so in their names. The ground is the plane ``y = 0`` (Y up) and a character starts
facing +Z. Validation errors name the field and the reason.
"""

from __future__ import annotations

import math
from typing import Literal, Self

from pydantic import BaseModel, ConfigDict, Field, model_validator

Limb = Literal["left_foot", "right_foot", "left_hand", "right_hand"]
ContactPart = Literal["heel", "toe", "whole"]

MIN_FLIGHT = 0.05  # seconds; shorter flights cannot be resolved at 30 samples per second


class _Model(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class ContactTarget(_Model):
    """One limb on the ground during a phase."""

    limb: Limb
    part: ContactPart = Field(default="whole", description="which part of the foot is down")
    position: tuple[float, float] | None = Field(
        default=None,
        description="(x, z) metres of the support centre on the ground; omit to let it move",
    )
    facing_deg: float | None = Field(
        default=None, ge=-720, le=720, description="yaw of the foot about +Y, 0 = facing +Z"
    )


class Phase(_Model):
    """A stretch of constant contact. No contacts means flight."""

    contacts: list[ContactTarget] = Field(default_factory=list, max_length=4)
    duration: float | None = Field(
        default=None, gt=0, le=30, description="seconds; omit to make it an unknown of the solve"
    )
    min_duration: float = Field(default=MIN_FLIGHT, gt=0, le=30)
    max_duration: float = Field(default=3.0, gt=0, le=30)

    @property
    def is_flight(self) -> bool:
        return not self.contacts

    @model_validator(mode="after")
    def _check(self) -> Self:
        limbs = [c.limb for c in self.contacts]
        if len(set(limbs)) != len(limbs):
            raise ValueError(f"a limb appears twice in one phase: {limbs}")
        if self.min_duration > self.max_duration:
            raise ValueError(
                f"min_duration {self.min_duration} s exceeds max_duration {self.max_duration} s"
            )
        if self.duration is not None and self.is_flight and self.duration < MIN_FLIGHT:
            raise ValueError(
                f"flight duration {self.duration} s is too short; flights need >= {MIN_FLIGHT} s"
            )
        return self


class PoseRef(_Model):
    """A full-body pose: a frame of a database clip, or explicit channel values.

    ``channels`` follows the character skeleton's BVH channel order with positions in
    metres and rotations in degrees.
    """

    clip: str | None = None
    frame: int | None = Field(default=None, ge=0)
    channels: list[float] | None = Field(default=None, max_length=1024)

    @model_validator(mode="after")
    def _one_source(self) -> Self:
        from_clip = self.clip is not None
        if from_clip == (self.channels is not None):
            raise ValueError("give either clip (with frame) or channels, not both and not neither")
        if from_clip and self.frame is None:
            raise ValueError("a pose from a clip needs its frame")
        return self


class KeyPose(PoseRef):
    """A pose the motion must pass through at a given time."""

    time: float = Field(ge=0, le=60, description="seconds from the start of the motion")


class Obstacle(_Model):
    """A box standing on the ground that the body must stay out of (a step-over)."""

    center: tuple[float, float] = Field(description="(x, z) metres of the box's centre")
    size: tuple[float, float] = Field(
        description="(width, depth) metres along the box's own x and z axes"
    )
    height: float = Field(gt=0, le=2.0, description="metres above the ground")
    yaw_deg: float = Field(default=0.0, ge=-360, le=360, description="turn about +Y")

    @model_validator(mode="after")
    def _check(self) -> Self:
        if not all(0 < extent <= 10 for extent in self.size):
            raise ValueError(f"size must be two lengths in (0, 10] m, got {list(self.size)}")
        return self

    def covers(self, x: float, z: float) -> bool:
        """Whether the ground point ``(x, z)`` lies in the box's footprint."""
        angle = math.radians(self.yaw_deg)
        dx, dz = x - self.center[0], z - self.center[1]
        # The world offset in the box's axes (the inverse of its yaw).
        local_x = math.cos(angle) * dx - math.sin(angle) * dz
        local_z = math.sin(angle) * dx + math.cos(angle) * dz
        return abs(local_x) <= 0.5 * self.size[0] and abs(local_z) <= 0.5 * self.size[1]


class Character(_Model):
    """The skeleton (that of a database clip) and its mass."""

    clip: str = Field(description="database clip whose skeleton the motion uses")
    mass_kg: float = Field(default=70.0, gt=20, le=300)


class BasisChoice(_Model):
    """The clips that span the low-dimensional space (Section 4.1)."""

    clips: list[str] | Literal["auto"] = Field(description="clip ids, or 'auto' to select them")
    energy: float = Field(default=0.9, gt=0, le=1, description="retained energy of Equation 2")
    dims: int | None = Field(default=None, ge=1, le=100, description="fixed d instead of energy")
    exclude: list[str] = Field(default_factory=list, description="clips never to use")
    auto_k: int = Field(default=5, ge=1, le=20)
    heading: Literal["in_basis", "separate"] = Field(
        default="in_basis",
        description="the root's heading (yaw about +Y) as part of the PCA space, or taken "
        "out of it and solved as its own spline (Section 4.1: for turns larger than the "
        "basis clips')",
    )
    tumble: Literal["in_basis", "separate"] = Field(
        default="in_basis",
        description="the root's tumble (its turn head over heels about its level lateral "
        "axis) in the PCA space, or taken out with the heading and solved as its own "
        "spline: a flip's full circle then wraps no angle of the space (needs heading "
        "'separate'; the heading is then the lateral axis', which a flip keeps level)",
    )
    tumble_axis: Literal["lateral", "forward"] = Field(
        default="lateral",
        description="the body axis a separate tumble turns about: 'lateral' head over heels "
        "(back and front flips; the heading is the lateral axis'), 'forward' sideways (side "
        "flips and cartwheels; the heading is the forward axis')",
    )

    @model_validator(mode="after")
    def _check(self) -> Self:
        if self.tumble == "separate" and self.heading != "separate":
            raise ValueError("basis.tumble 'separate' needs basis.heading 'separate' too")
        if isinstance(self.clips, list):
            if not self.clips:
                raise ValueError("basis.clips needs at least one clip id (or 'auto')")
            clash = sorted(set(self.clips) & set(self.exclude))
            if clash:
                raise ValueError(f"clips both used and excluded: {clash}")
        return self


class Controls(_Model):
    """High-level controls of the motion (Section 4.3)."""

    jump_height_m: float | None = Field(
        default=None, gt=0, le=5, description="peak COM height above ground"
    )
    jump_length_m: float | None = Field(default=None, ge=0, le=20)
    turn_deg: float | None = Field(default=None, ge=-1080, le=1080)
    tumble_deg: float | None = Field(
        default=None,
        ge=-1080,
        le=1080,
        description="the root's tumble from the start pose to the end pose, degrees, "
        "about basis.tumble_axis (positive pitching forward: a back flip is -360; about "
        "the forward axis positive tipping to the right); with basis.tumble 'separate'",
    )


class Weights(_Model):
    """wT, wA, wP of Equation 5."""

    torque: float = Field(default=1.0, ge=0)
    acceleration: float = Field(default=1.0, ge=0)
    prior: float = Field(default=1.0, ge=0)


class SolverOptions(_Model):
    """Discretization and solver limits."""

    control_points: int = Field(default=16, ge=4, le=200, description="K of the B-splines")
    sample_fps: float = Field(
        default=60.0,
        gt=0,
        le=240,
        description="rate of the constraint samples (at 30 a landing's centre of pressure "
        "left the foot between them)",
    )
    max_iterations: int = Field(default=3000, ge=1, le=1_000_000)
    time_limit_s: float = Field(default=600.0, gt=0, le=86_400)
    friction: float = Field(default=1.0, gt=0, le=10, description="friction coefficient mu")
    feasibility_tolerance: float = Field(
        default=1e-4,
        gt=0,
        le=1,
        description="largest constraint violation accepted: metres, radians of PCA "
        "coefficients, and body weight (x 1 m for torques)",
    )
    optimality_tolerance: float = Field(
        default=1e-4,
        gt=0,
        le=1,
        description="projected gradient of the scaled Lagrangian accepted as stationary",
    )
    inner_solver: Literal["lbfgs", "newton-cg", "gauss-newton-cg"] = Field(
        default="lbfgs",
        description="subproblem solver: projected L-BFGS, truncated Newton on exact "
        "Hessian-vector products, or on their Gauss-Newton part (solver.minimize)",
    )
    max_cg_iterations: int = Field(
        default=20, ge=1, le=1000, description="conjugate-gradient steps per Newton step"
    )
    memory: int | None = Field(
        default=None,
        ge=1,
        le=5000,
        description="curvature pairs the quasi-Newton steps keep (the Newton solvers' "
        "preconditioner); default: for L-BFGS as many as the job has unknowns (10, the "
        "usual memory, left a 2 s jump's stages unconverged after 3000 iterations each), "
        "for the Newton solvers 10",
    )
    penalty_per_row: bool = Field(
        default=False,
        description="a penalty for every constraint (only the rows whose violation lags "
        "grow; stage 2's added rows start at the initial penalty, not stage 1's) instead "
        "of one per job; on the 2 s jump's stage 2 it left the violation higher after "
        "3000 iterations (1e-2 against 6e-4)",
    )
    obstacle_clearance_m: float = Field(
        default=0.03,
        ge=0,
        le=0.5,
        description="how far the legs' points stay outside every obstacle",
    )
    two_stages: bool = Field(default=True, description="first without torque and force constraints")
    stage1_ground_forces: bool = Field(
        default=False,
        description="the ground-force constraints (pushing, friction cone, centre of "
        "pressure) already in the first stage, the torque limits and flight momentum "
        "left for the second (default: the paper's split, every aggregate-force "
        "constraint in the second)",
    )
    fixed_mean: bool = Field(
        default=False, description="keep Qm at the basis mean instead of solving it"
    )
    scale_unknowns: bool = Field(
        default=True,
        description="solve for the unknowns divided by typical magnitudes from their "
        "curvature at the initial guess, so that none is much stiffer than the median "
        "(solver.synthesis.unknown_scale)",
    )
    sqp_iterations: int = Field(
        default=60,
        ge=0,
        le=1000,
        description="iterations of the SQP finish of each stage where the augmented "
        "Lagrangian ends at its iteration limit within sqp_start_violation (solver.sqp: "
        "each one linearizes every constraint, about 25 s for a 2 s jump; within the "
        "job's time limit); 0 turns it off",
    )
    sqp_start_violation: float = Field(
        default=0.05,
        gt=0,
        description="the largest violation from which the SQP finish starts",
    )
    sqp_hessian: Literal["exact", "bfgs"] = Field(
        default="exact",
        description="the SQP's quadratic model: the Lagrangian's Hessian by differences "
        "of its gradient, made positive definite, at every point, or only at the first "
        "and damped BFGS updates after it",
    )
    sqp_merit: Literal["l1", "augmented"] = Field(
        default="augmented",
        description="how the SQP finish keeps a step: by the l1 merit f + nu |c|_1 "
        "alone, or also where the augmented Lagrangian with the step's multipliers falls "
        "enough (no Maratos effect; the 2 s jump's stage 2 finish converged with it and "
        "stalled without)",
    )


class JobSpec(_Model):
    """A motion to synthesize."""

    version: Literal[1] = 1
    name: str = Field(default="motion", min_length=1, max_length=200)
    character: Character
    basis: BasisChoice
    phases: list[Phase] = Field(min_length=1, max_length=64)
    start_pose: PoseRef
    end_pose: PoseRef
    key_poses: list[KeyPose] = Field(default_factory=list, max_length=32)
    controls: Controls = Field(default_factory=Controls)
    obstacles: list[Obstacle] = Field(default_factory=list, max_length=16)
    weights: Weights = Field(default_factory=Weights)
    solver: SolverOptions = Field(default_factory=SolverOptions)
    output_fps: float = Field(default=120.0, gt=0, le=480)

    @property
    def fixed_duration(self) -> float | None:
        """Total seconds when every phase has a fixed duration, else None."""
        durations = [p.duration for p in self.phases]
        return (
            None
            if any(d is None for d in durations)
            else sum(d for d in durations if d is not None)
        )

    @model_validator(mode="after")
    def _check(self) -> Self:
        for i, (a, b) in enumerate(zip(self.phases, self.phases[1:], strict=False)):
            if [c.limb for c in a.contacts] == [c.limb for c in b.contacts] and a.is_flight:
                raise ValueError(f"phases {i} and {i + 1} are both flights; merge them")
        total = self.fixed_duration
        for k, key in enumerate(self.key_poses):
            if total is not None and key.time > total:
                raise ValueError(
                    f"key_poses[{k}] at {key.time} s is after the motion's end ({total:g} s)"
                )
        if self.controls.jump_height_m is not None and not any(p.is_flight for p in self.phases):
            raise ValueError("controls.jump_height_m needs a flight phase")
        if self.controls.tumble_deg is not None and self.basis.tumble != "separate":
            raise ValueError(
                "controls.tumble_deg needs basis.tumble 'separate' (the tumble is then a "
                "spline of its own; inside the space it has no angle to unwrap)"
            )
        for i, phase in enumerate(self.phases):
            for j, contact in enumerate(phase.contacts):
                for k, obstacle in enumerate(self.obstacles):
                    if contact.position is not None and obstacle.covers(*contact.position):
                        raise ValueError(
                            f"phases[{i}].contacts[{j}] at {list(contact.position)} stands "
                            f"on obstacles[{k}]; contact targets are on the ground"
                        )
        return self
