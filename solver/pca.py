"""Behaviour-specific low-dimensional spaces: PCA over the joint angles of chosen clips.

The paper's Section 4.1: each frame's angles ``Q(t)`` (root orientation included, root
translation not) are approximated in a ``d``-dimensional affine subspace,
``Q'(t) = Qm + B1 A1(t) + ... + Bd Ad(t)`` (Equation 1), with ``Qm`` the mean pose and
``B1..Bd`` the principal components of the poses of the clips an animator picked; ``d`` is
the smallest with retained energy ``Er >= 0.9`` (Equation 2), and the eigenvalues are the
variances the pose prior ``GP`` divides by (Equation 8). A basis over all angles except
those of chosen limbs is the variant of Equation 3, for limbs that IK drives.

Choices made here, and why:

* **Clips are preprocessed** as Section 4.1 asks (:func:`prepare_clip`): single-frame
  rotation spikes repaired, one frame rate, the character turned to face +Z at frame 0
  with continuous Euler angles.
* **Channels.** A basis covers the rotation channels of every joint except fingers,
  thumbs and eyes (they barely move in the CMU conversions; :func:`default_excluded_joints`)
  and except the limbs of Equation 3; it records exactly which channels it covers
  (``channel_names``) and holds the others at their mean (``held_names``, ``held_values``).
  In the 43-joint cgspeed files that is 21 joints, 63 angles; the collars and buttocks
  among them never move in those files and add nothing to the variance.
* **Euler branches.** The same rotation has two Euler triples, each up to multiples of
  2*pi per angle. Clips disagree on the branch (a knee flexed past 90 degrees in a ZXY
  joint is written ``(±180, 180 - b, ∓180)`` by the converter, and a continuous clip may
  stay on that branch after the knee straightens). Every pose is therefore expressed by
  the triple, and the 2*pi shift of each angle, nearest the mean pose (:meth:`Basis.align`);
  the mean is found by iterating alignment and averaging from the rest pose
  (:func:`aligned_poses`). Projection aligns the same way, so residuals are wrapped.
  Euler-angle PCA still cannot hold a turn of more than 180 degrees about the mean without
  a seam; the paper notes the same limit for motions with large yaw.
* **Eigenvalues** are population variances (``S**2 / N`` for ``N`` frames), the
  variance of the data along each component, consistent with ``Qm = (1/T) sum Q(t)``.
"""

from __future__ import annotations

import io
import json
import math
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from solver.contacts import foot_models
from solver.database import ClipNotFoundError, MotionDatabase
from solver.motion import Motion
from solver.preprocess import (
    closest_euler,
    continuous_euler,
    face_positive_z,
    remove_rotation_spikes,
    resample,
)
from solver.rotation import (
    euler_to_matrix,
    matrix_to_euler,
    without_heading,
    without_heading_and_tumble,
)
from solver.skeleton import ROTATION_CHANNELS, FloatArray, Skeleton

TWO_PI = 2.0 * math.pi
FORMAT_VERSION = 1
DEFAULT_ENERGY = 0.9
DEFAULT_FPS = 30.0

IntArray = NDArray[np.int64]

# Joints left out of the angle vector by default: fingers, thumbs and eyes.
_DEFAULT_EXCLUDE = re.compile(r"eye|thumb|index\d|mid\d|ring\d|pinky|finger", re.IGNORECASE)

# The end joint of each limb: the ankle of a leg is the heel joint of solver.contacts (as in
# solver.ik.leg_chain); the wrist of an arm is one of these, by skeleton convention.
LIMBS = ("left_leg", "right_leg", "left_arm", "right_arm")
ARM_END_JOINTS: Mapping[str, tuple[str, ...]] = {
    "left_arm": ("lHand", "lwrist", "LeftWrist", "LeftHand"),
    "right_arm": ("rHand", "rwrist", "RightWrist", "RightHand"),
}


# -- channels ----------------------------------------------------------------------------


def channel_name(skeleton: Skeleton, index: int) -> str:
    """``joint.Channel`` name of frame-vector channel ``index``, e.g. ``"lShin.Xrotation"``."""
    for j, start in enumerate(skeleton.channel_starts):
        if start <= index < start + len(skeleton.channels[j]):
            return f"{skeleton.names[j]}.{skeleton.channels[j][index - start]}"
    raise ValueError(f"channel {index} is not in a skeleton of {skeleton.num_channels} channels")


def default_excluded_joints(skeleton: Skeleton) -> tuple[str, ...]:
    """Joints whose angles a basis leaves out by default: fingers, thumbs, eyes."""
    return tuple(n for n in skeleton.names if _DEFAULT_EXCLUDE.search(n))


def limb_joints(skeleton: Skeleton, limb: str) -> tuple[str, ...]:
    """The three joints of ``limb`` (``left_leg``, ``right_leg``, ``left_arm``,
    ``right_arm``) whose angles IK computes in Equation 4: hip, knee and ankle of a leg
    (e.g. lThigh, lShin, lFoot, the chain of :func:`solver.ik.leg_chain`), shoulder, elbow
    and wrist of an arm (e.g. rShldr, rForeArm, rHand). Collars, hip joints, toes and
    fingers stay with the basis."""
    if limb not in LIMBS:
        raise ValueError(f"unknown limb {limb!r}; limbs are {', '.join(LIMBS)}")
    if limb.endswith("_leg"):
        side = limb.removesuffix("_leg")
        end = next(f.heel_joint for f in foot_models(skeleton) if f.side == side)
    else:
        found = [n for n in ARM_END_JOINTS[limb] if n in skeleton.names]
        if not found:
            names = ", ".join(ARM_END_JOINTS[limb])
            raise ValueError(f"no wrist joint of {limb} ({names}) in this skeleton")
        end = skeleton.index(found[0])
    middle = skeleton.parents[end]
    top = skeleton.parents[middle] if middle > 0 else -1
    if top <= 0:
        raise ValueError(
            f"{limb} needs three joints below the root ending at {skeleton.names[end]}"
        )
    return (skeleton.names[top], skeleton.names[middle], skeleton.names[end])


@dataclass(frozen=True)
class ChannelSelection:
    """Which rotation channels a basis covers, and which it holds fixed.

    index: ``(n,)`` frame-vector indices of the covered angles; held: ``(h,)`` indices of
    the other rotation channels outside the limbs (held at their mean); limb_joints: the
    joints of Equation 3's excluded limbs (their angles come from IK).
    """

    index: tuple[int, ...]
    held: tuple[int, ...]
    limb_joints: tuple[str, ...]
    excluded_joints: tuple[str, ...]


def select_channels(
    skeleton: Skeleton,
    exclude_joints: Sequence[str] | None = None,
    limbs: Sequence[str] = (),
) -> ChannelSelection:
    """The basis's angle vector: rotation channels of every joint except ``exclude_joints``
    (default :func:`default_excluded_joints`) and the joints of ``limbs`` (Equation 3)."""
    excluded = tuple(
        default_excluded_joints(skeleton) if exclude_joints is None else exclude_joints
    )
    for name in excluded:
        skeleton.index(name)  # KeyError naming the known joints
    limb_names = tuple(n for limb in limbs for n in limb_joints(skeleton, limb))
    index: list[int] = []
    held: list[int] = []
    for j, name in enumerate(skeleton.names):
        rot = skeleton.rotation_channel_indices(j)
        if name in limb_names:
            continue
        (held if name in excluded else index).extend(rot)
    if not index:
        raise ValueError("the channel selection leaves no angle to build a basis over")
    return ChannelSelection(tuple(index), tuple(held), limb_names, excluded)


def _euler_groups(names: Sequence[str]) -> tuple[list[tuple[str, IntArray]], IntArray]:
    """Split ``joint.Channel`` names of an angle vector into Euler triples (joints with all
    three rotation channels, consecutive) grouped by order, and single angles.

    Returns ``[(order, (J_o, 3) column indices)], (s,) single column indices``."""
    by_joint: dict[str, list[int]] = {}
    for col, name in enumerate(names):
        joint, _, channel = name.rpartition(".")
        if channel not in ROTATION_CHANNELS:
            raise ValueError(f"channel {name!r} is not a rotation channel")
        by_joint.setdefault(joint, []).append(col)
    triples: dict[str, list[list[int]]] = {}
    singles: list[int] = []
    for cols in by_joint.values():
        axes = "".join(names[c].rpartition(".")[2][0] for c in cols)
        if len(cols) == 3 and len(set(axes)) == 3 and cols == list(range(cols[0], cols[0] + 3)):
            triples.setdefault(axes, []).append(cols)
        else:
            singles.extend(cols)
    groups = [(order, np.asarray(c, dtype=np.int64)) for order, c in triples.items()]
    return groups, np.asarray(sorted(singles), dtype=np.int64)


def nearest_branch(Q: FloatArray, reference: FloatArray, names: Sequence[str]) -> FloatArray:
    """Each pose re-expressed by the Euler triple and 2*pi shifts nearest ``reference``.

    Q: ``(..., n)`` radians; reference: ``(n,)`` radians; names: the ``n`` channel names
    (``joint.Zrotation``), which tell the Euler triples and their orders. Rotations are
    unchanged (:func:`solver.preprocess.closest_euler`); single angles shift by 2*pi.
    """
    Q = np.asarray(Q, dtype=np.float64)
    reference = np.asarray(reference, dtype=np.float64)
    if Q.shape[-1] != len(names) or reference.shape != (len(names),):
        raise ValueError(
            f"poses (..., {len(names)}) and reference ({len(names)},) expected, "
            f"got {Q.shape} and {reference.shape}"
        )
    groups, singles = _euler_groups(names)
    out = Q.copy()
    for order, cols in groups:
        out[..., cols] = closest_euler(Q[..., cols], reference[cols], order)
    if singles.size:
        s = Q[..., singles]
        out[..., singles] = s + TWO_PI * np.round((reference[singles] - s) / TWO_PI)
    return out


def aligned_poses(
    Q: FloatArray, names: Sequence[str], max_iterations: int = 50
) -> tuple[FloatArray, FloatArray]:
    """Poses on one Euler branch, and their mean.

    Q: ``(N, n)`` radians from any number of clips. Starting from the rest pose (all
    zeros), every pose is moved to the branch nearest the current mean and the mean is
    recomputed, until no pose changes branch. Returns ``(N, n)`` aligned poses and the
    ``(n,)`` mean ``Qm`` with every aligned pose on the branch nearest ``Qm``.
    """
    mean = np.zeros(Q.shape[1])
    aligned = nearest_branch(Q, mean, names)
    for _ in range(max_iterations):
        mean = aligned.mean(axis=0)
        again = nearest_branch(aligned, mean, names)
        if np.array_equal(again, aligned):
            return aligned, mean
        aligned = again
    raise ValueError(f"Euler branch alignment did not settle in {max_iterations} iterations")


# -- clips -------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class PreparedClip:
    """A clip after Section 4.1's preprocessing.

    clip_id: its name; convention: the skeleton convention (``solver.database``);
    motion: spikes repaired, at the basis frame rate, facing +Z at frame 0, continuous
    Euler angles (``(T, C)`` metres and radians).
    """

    clip_id: str
    convention: str
    motion: Motion

    @property
    def num_frames(self) -> int:
        return self.motion.num_frames


def prepare_clip(
    clip_id: str, motion: Motion, convention: str, fps: float = DEFAULT_FPS
) -> PreparedClip:
    """Section 4.1 preprocessing: repair single-frame rotation spikes, bring the clip to
    ``fps`` (every n-th frame when the rate divides evenly, else slerp resampling), and
    turn it to face +Z at frame 0 with continuous angles."""
    if not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be positive, got {fps}")
    if motion.num_frames < 2:
        raise ValueError(f"clip {clip_id} has {motion.num_frames} frame(s); a basis needs more")
    motion = remove_rotation_spikes(motion)
    step = motion.fps / fps
    if round(step) >= 1 and abs(step - round(step)) < 1e-4 * step:
        # The frames at the new rate are existing frames: take them. BVH frame times are
        # printed to 8 digits (0.00833333), so the rate asked for is the exact one.
        n = round(step)
        motion = motion.replace(channels=motion.channels[::n], frame_time=1.0 / fps)
    else:
        motion = resample(motion, fps)
    return PreparedClip(clip_id, convention, face_positive_z(motion))


def root_without_heading(
    skeleton: Skeleton, channels: FloatArray, tumble: bool = False, tumble_axis: str = "lateral"
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Channels ``(T, C)`` with the root's heading taken out of its rotation (``Ry(h)
    R_free`` keeps ``R_free``, each frame's Euler triple nearest zero), the headings
    ``h (T,)`` and the tumbles ``p (T,)`` radians in ``(-pi, pi]``. With ``tumble`` the
    root's turn head over heels comes out too (``Ry(h) Rx(p) R_free``,
    :func:`solver.rotation.without_heading_and_tumble`, the heading then that of the
    lateral axis, which a flip keeps level; about ``tumble_axis`` 'forward' ``Ry(h)
    Rz(p) R_free``, a side flip's, the heading that of the forward axis); without, ``p``
    is zero."""
    order = skeleton.rotation_order(0)
    if len(order) != 3:
        raise ValueError(f"the root needs three rotation channels, has {order!r}")
    index = list(skeleton.rotation_channel_indices(0))
    values = np.array(channels, dtype=np.float64, copy=True)
    R = euler_to_matrix(torch.from_numpy(values[:, index]), order)
    if tumble:
        free, heading, pitch = without_heading_and_tumble(R, tumble_axis)
    else:
        free, heading = without_heading(R)
        pitch = torch.zeros_like(heading)
    values[:, index] = closest_euler(matrix_to_euler(free, order).numpy(), np.zeros(3), order)
    return values, heading.numpy(), pitch.numpy()


def without_root_heading(
    motion: Motion, tumble: bool = False, tumble_axis: str = "lateral"
) -> tuple[Motion, FloatArray, FloatArray]:
    """The motion with its root's heading (and with ``tumble`` its tumble) taken out of
    every frame (:func:`root_without_heading`, continuous in time), and the headings
    ``h (T,)`` and tumbles ``p (T,)`` radians, unwrapped: the root orientation split as
    Section 4.1 suggests for large yaw changes, so that a space of turns up to 180
    degrees can serve a full turn, and a back flip's full circle never wraps an angle
    of the space."""
    skeleton = motion.skeleton
    values, heading, pitch = root_without_heading(skeleton, motion.channels, tumble, tumble_axis)
    index = list(skeleton.rotation_channel_indices(0))
    values[:, index] = continuous_euler(values[:, index], skeleton.rotation_order(0))
    return motion.replace(channels=values), np.unwrap(heading), np.unwrap(pitch)


def angle_vectors(motion: Motion, index: Sequence[int]) -> FloatArray:
    """``(T, n)`` radians: the channels ``index`` of every frame of ``motion``."""
    return np.array(motion.channels[:, list(index)], dtype=np.float64)


# -- the basis ---------------------------------------------------------------------------


def choose_dims(eigenvalues: FloatArray, energy: float = DEFAULT_ENERGY) -> int:
    """Equation 2: the smallest ``d`` with ``sum(lambda[:d]) / sum(lambda) >= energy``.

    eigenvalues: ``(r,)`` variances sorted in decreasing order; energy in ``(0, 1]``.
    """
    if not 0.0 < energy <= 1.0:
        raise ValueError(f"energy threshold must be in (0, 1], got {energy}")
    ratio = retained_energy(eigenvalues)
    # A ratio one rounding error below the threshold counts as reaching it.
    return int(np.searchsorted(ratio, energy - 1e-12, side="left")) + 1


def retained_energy(eigenvalues: FloatArray) -> FloatArray:
    """``(r,)``: ``E_r(d) = sum(lambda[:d]) / sum(lambda)`` for ``d = 1..r`` (Equation 2)."""
    lam = np.asarray(eigenvalues, dtype=np.float64)
    total = float(lam.sum())
    if not total > 0:
        raise ValueError("the poses do not vary: every eigenvalue is zero")
    return np.minimum(np.cumsum(lam) / total, 1.0)


def principal_components(X: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """PCA of poses ``X: (N, n)``: mean ``(n,)``, components ``(n, r)`` (orthonormal
    columns, sign fixed so each column's largest entry is positive) and population
    variances ``(r,)`` in decreasing order, ``r = min(n, N - 1)``."""
    N, n = X.shape
    if N < 2:
        raise ValueError(f"PCA needs at least 2 poses, got {N}")
    mean = X.mean(axis=0)
    _, S, Vt = np.linalg.svd(X - mean, full_matrices=False)
    r = min(n, N - 1)
    V = Vt[:r].T.copy()
    lam = (S[:r] ** 2) / N
    big = np.abs(V).argmax(axis=0)
    V *= np.sign(V[big, np.arange(r)])
    return mean, np.ascontiguousarray(V), lam


@dataclass(frozen=True, eq=False)
class Basis:
    """A low-dimensional space of poses (Equations 1-3, 8).

    mean: ``(n,)`` radians, ``Qm``; components: ``(n, r)`` orthonormal principal directions
    in decreasing variance; eigenvalues: ``(r,)`` rad^2, the variance along each; d: the
    dimension in use (``B = components[:, :d]``); channel_names / channel_index: the ``n``
    covered angles (``joint.Zrotation``) and their frame-vector indices; held_*: the other
    rotation channels outside the limbs, fixed at ``held_values`` ``(h,)`` radians;
    limb_joints: Equation 3's limbs left to IK. Provenance: clips and their frame counts
    at ``fps``, the skeleton signature and convention, the energy threshold that chose d
    (None when d was fixed), separate_heading: the poses were fitted with the root's
    heading taken out (:func:`without_root_heading`), which the motion then carries on
    its own; separate_tumble: its tumble as well (implies separate_heading), about
    tumble_axis ('lateral' or 'forward', :data:`solver.rotation.TUMBLE_AXES`).
    """

    mean: FloatArray
    components: FloatArray
    eigenvalues: FloatArray
    d: int
    channel_names: tuple[str, ...]
    channel_index: tuple[int, ...]
    held_names: tuple[str, ...]
    held_index: tuple[int, ...]
    held_values: FloatArray
    limb_joints: tuple[str, ...]
    excluded_joints: tuple[str, ...]
    clips: tuple[str, ...]
    clip_frames: tuple[int, ...]
    fps: float
    skeleton_signature: str
    convention: str
    energy_threshold: float | None = None
    separate_heading: bool = False
    separate_tumble: bool = False
    tumble_axis: str = "lateral"

    def __post_init__(self) -> None:
        n = len(self.channel_names)
        arrays = {
            "mean": (self.mean, (n,)),
            "components": (self.components, None),
            "eigenvalues": (self.eigenvalues, None),
            "held_values": (self.held_values, (len(self.held_names),)),
        }
        for name, (value, shape) in arrays.items():
            a = np.asarray(value, dtype=np.float64)
            if shape is not None and a.shape != shape:
                raise ValueError(f"{name} must have shape {shape}, got {a.shape}")
            if not np.isfinite(a).all():
                raise ValueError(f"{name} must be finite")
            a = a.copy()
            a.setflags(write=False)
            object.__setattr__(self, name, a)
        r = self.eigenvalues.shape[0] if self.eigenvalues.ndim == 1 else -1
        if self.components.shape != (n, r) or r < 1:
            raise ValueError(
                f"components ({self.components.shape}) and eigenvalues "
                f"({self.eigenvalues.shape}) must be (n={n}, r) and (r,) with r >= 1"
            )
        if not 1 <= self.d <= r:
            raise ValueError(f"d={self.d} must be between 1 and the basis rank {r}")
        if len(self.channel_index) != n or len(self.held_index) != len(self.held_names):
            raise ValueError("channel names and indices must have the same length")
        if len(self.clips) != len(self.clip_frames):
            raise ValueError("clips and clip_frames must have the same length")
        _euler_groups(self.channel_names)  # ValueError for names that are not rotations

    # -- sizes and the space -------------------------------------------------------------

    @property
    def n(self) -> int:
        """Number of covered angles."""
        return len(self.channel_names)

    @property
    def rank(self) -> int:
        """Number of stored components ``r`` (``min(n, frames - 1)``)."""
        return int(self.eigenvalues.shape[0])

    @property
    def B(self) -> FloatArray:  # noqa: N802 (the paper's symbol)
        """``(n, d)``: the basis vectors ``B1..Bd`` as columns."""
        return self.components[:, : self.d]

    @property
    def variances(self) -> FloatArray:
        """``(d,)`` rad^2: ``lambda_1..lambda_d``, the variances along ``B1..Bd``."""
        return self.eigenvalues[: self.d]

    @cached_property
    def energy(self) -> FloatArray:
        """``(r,)``: retained energy of ``k = 1..r`` components (Equation 2)."""
        return retained_energy(self.eigenvalues)

    @property
    def retained(self) -> float:
        """Retained energy at the basis's ``d``."""
        return float(self.energy[self.d - 1])

    def with_dims(self, d: int) -> Basis:
        """The same space truncated (or widened) to ``d`` components."""
        if not 1 <= d <= self.rank:
            raise ValueError(
                f"d={d} is not available: basis from {', '.join(self.clips)} has rank "
                f"{self.rank} ({sum(self.clip_frames)} frames, {self.n} angles)"
            )
        return _replace(self, d=d, energy_threshold=None)

    def with_energy(self, energy: float) -> Basis:
        """The same space with ``d`` chosen by Equation 2 at threshold ``energy``."""
        return _replace(self, d=choose_dims(self.eigenvalues, energy), energy_threshold=energy)

    # -- poses in and out ----------------------------------------------------------------

    def check_skeleton(self, skeleton: Skeleton, clip: str) -> None:
        """ValueError naming ``clip`` unless its skeleton is the basis's (same signature)."""
        if skeleton.signature != self.skeleton_signature:
            raise ValueError(
                f"clip {clip} has skeleton signature {skeleton.signature}, but the basis was "
                f"built from {self.convention} clips (signature {self.skeleton_signature}); "
                "a basis covers clips of one skeleton convention only"
            )

    def pose_vectors(self, motion: Motion, clip: str = "<motion>") -> FloatArray:
        """``(T, n)`` radians: the covered angles of every frame of a motion of the
        basis's skeleton (preprocess it with :func:`prepare_clip` first)."""
        self.check_skeleton(motion.skeleton, clip)
        return angle_vectors(motion, self.channel_index)

    def align(self, Q: FloatArray) -> FloatArray:
        """``(..., n)`` -> ``(..., n)`` radians: each pose on the Euler branch nearest the
        mean (same rotations; see the module notes)."""
        return nearest_branch(self._check(Q), self.mean, self.channel_names)

    def project(self, Q: FloatArray, d: int | None = None) -> FloatArray:
        """Coefficients ``A: (..., d)`` of full poses ``Q: (..., n)`` radians:
        ``A = B^T (align(Q) - Qm)``, the least-squares inverse of Equation 1 (used for the
        pose constraints of Section 4.3)."""
        d = self.dims_or_default(d)
        return (self.align(Q) - self.mean) @ self.components[:, :d]

    def reconstruct(self, A: FloatArray) -> FloatArray:
        """Equation 1: ``Q' = Qm + sum_i B_i A_i``. A: ``(..., k)``, ``k <= rank``
        -> ``(..., n)`` radians."""
        A = np.asarray(A, dtype=np.float64)
        k = self.dims_or_default(A.shape[-1])
        return self.mean + A @ self.components[:, :k].T

    def tensors(self, d: int | None = None) -> tuple[Tensor, Tensor]:
        """``(Qm (n,), B (n, d))`` as float64 tensors, for ``Q = Qm + A @ B.T`` in torch."""
        d = self.dims_or_default(d)
        return torch.from_numpy(self.mean.copy()), torch.from_numpy(self.components[:, :d].copy())

    def pose_prior(self, A: Tensor) -> Tensor:
        """The integrand of ``GP`` (Equation 8): ``sum_i A_i(t)^2 / lambda_i``.

        A: ``(..., k)`` coefficients, ``k <= rank`` -> ``(...)``; differentiable.
        """
        k = self.dims_or_default(A.shape[-1])
        lam = self.eigenvalues[:k]
        if not (lam > 0).all():
            raise ValueError(f"component {int(np.argmin(lam > 0)) + 1} has zero variance")
        inv = torch.from_numpy(1.0 / lam).to(A.dtype)
        return (A * A * inv).sum(-1)

    def reconstruction_mse(self, Q: FloatArray, ks: Sequence[int]) -> FloatArray:
        """``(len(ks),)`` rad^2: mean squared angle error of poses ``Q: (T, n)`` in the first
        ``k`` components, for each ``k`` in ``ks`` (0 means the mean pose alone; ``k``
        beyond the rank uses the rank). Non-increasing in ``k`` by construction."""
        requested = np.asarray(ks, dtype=np.int64)
        if requested.ndim != 1 or (requested < 0).any():
            raise ValueError(f"ks must be a sequence of integers >= 0, got {list(ks)}")
        e = self.align(Q) - self.mean
        if e.ndim != 2 or e.shape[0] == 0:
            raise ValueError(f"poses must have shape (T, {self.n}) with T > 0, got {e.shape}")
        A = e @ self.components
        # Orthonormal components: the residual energy is the total minus what the first k
        # capture, which makes the curve exactly non-increasing in k.
        captured = np.concatenate(([0.0], np.cumsum((A * A).sum(axis=0))))
        total = float((e * e).sum())
        k = np.minimum(requested, self.rank)
        return np.asarray(np.maximum(total - captured[k], 0.0) / e.size, dtype=np.float64)

    def dims_or_default(self, d: int | None) -> int:
        """``d``, or the basis's own when None; ValueError beyond the rank."""
        d = self.d if d is None else int(d)
        if not 1 <= d <= self.rank:
            raise ValueError(f"d={d} is not available: the basis has rank {self.rank}")
        return d

    def _check(self, Q: FloatArray) -> FloatArray:
        Q = np.asarray(Q, dtype=np.float64)
        if Q.ndim < 1 or Q.shape[-1] != self.n:
            raise ValueError(f"poses must have shape (..., {self.n}), got {Q.shape}")
        return Q

    # -- files ---------------------------------------------------------------------------

    def provenance(self) -> dict[str, object]:
        """The JSON part of a saved basis: everything but the arrays."""
        return {
            "format": "lowdim-basis",
            "version": FORMAT_VERSION,
            "d": self.d,
            "retained_energy": self.retained,
            "energy_threshold": self.energy_threshold,
            "clips": list(self.clips),
            "clip_frames": list(self.clip_frames),
            "fps": self.fps,
            "skeleton_signature": self.skeleton_signature,
            "convention": self.convention,
            "channel_names": list(self.channel_names),
            "channel_index": list(self.channel_index),
            "held_names": list(self.held_names),
            "held_index": list(self.held_index),
            "limb_joints": list(self.limb_joints),
            "excluded_joints": list(self.excluded_joints),
            "separate_heading": self.separate_heading,
            "separate_tumble": self.separate_tumble,
            "tumble_axis": self.tumble_axis,
        }

    def save(self, path: str | os.PathLike[str]) -> None:
        """One ``.npz`` file: the arrays (float64, exact) plus ``provenance`` as UTF-8 JSON."""
        meta = json.dumps(self.provenance(), indent=1).encode("utf-8")
        buffer = io.BytesIO()
        np.savez(
            buffer,
            mean=self.mean,
            components=self.components,
            eigenvalues=self.eigenvalues,
            held_values=self.held_values,
            provenance=np.frombuffer(meta, dtype=np.uint8),
        )
        Path(path).write_bytes(buffer.getvalue())

    @staticmethod
    def load(path: str | os.PathLike[str]) -> Basis:
        """Read a file written by :meth:`save`; arrays come back bit-identical."""
        try:
            with np.load(Path(path), allow_pickle=False) as data:
                arrays = {k: np.array(data[k]) for k in data.files}
        except (OSError, ValueError) as exc:
            raise ValueError(f"{path}: not a readable basis file ({exc})") from None
        missing = {"mean", "components", "eigenvalues", "held_values", "provenance"} - set(arrays)
        if missing:
            raise ValueError(f"{path}: not a lowdim basis (missing {', '.join(sorted(missing))})")
        try:
            meta = json.loads(arrays["provenance"].astype(np.uint8).tobytes().decode("utf-8"))
            if meta.get("format") != "lowdim-basis" or meta.get("version") != FORMAT_VERSION:
                raise ValueError(f"format {meta.get('format')} version {meta.get('version')}")
            return Basis(
                mean=arrays["mean"],
                components=arrays["components"],
                eigenvalues=arrays["eigenvalues"],
                d=int(meta["d"]),
                channel_names=tuple(meta["channel_names"]),
                channel_index=tuple(int(i) for i in meta["channel_index"]),
                held_names=tuple(meta["held_names"]),
                held_index=tuple(int(i) for i in meta["held_index"]),
                held_values=arrays["held_values"],
                limb_joints=tuple(meta["limb_joints"]),
                excluded_joints=tuple(meta["excluded_joints"]),
                clips=tuple(meta["clips"]),
                clip_frames=tuple(int(f) for f in meta["clip_frames"]),
                fps=float(meta["fps"]),
                skeleton_signature=str(meta["skeleton_signature"]),
                convention=str(meta["convention"]),
                energy_threshold=meta["energy_threshold"],
                separate_heading=bool(meta.get("separate_heading", False)),
                separate_tumble=bool(meta.get("separate_tumble", False)),
                tumble_axis=str(meta.get("tumble_axis", "lateral")),
            )
        except (KeyError, TypeError, ValueError, UnicodeDecodeError) as exc:
            raise ValueError(f"{path}: malformed basis file ({exc})") from None


def _replace(basis: Basis, **changes: object) -> Basis:
    values = {
        name: getattr(basis, name)
        for name in Basis.__dataclass_fields__
        if Basis.__dataclass_fields__[name].init
    }
    values.update(changes)
    return Basis(**values)


# -- building ----------------------------------------------------------------------------


def check_same_skeleton(clips: Sequence[PreparedClip]) -> None:
    """ValueError naming the first clip whose skeleton differs from the first clip's."""
    if not clips:
        raise ValueError("a basis needs at least one clip")
    first = clips[0]
    for clip in clips[1:]:
        sk = clip.motion.skeleton
        if sk.signature != first.motion.skeleton.signature or clip.convention != first.convention:
            raise ValueError(
                f"clip {clip.clip_id} ({clip.convention}, skeleton {sk.signature}) cannot share "
                f"a basis with {first.clip_id} ({first.convention}, skeleton "
                f"{first.motion.skeleton.signature}): a basis mixes clips of one convention only"
            )
    rates = {c.motion.fps for c in clips}
    if max(rates) - min(rates) > 1e-6 * max(rates):
        raise ValueError(f"clips have different frame rates {sorted(rates)}; prepare them at one")


def fit_basis(
    clips: Sequence[PreparedClip],
    *,
    energy: float = DEFAULT_ENERGY,
    dims: int | None = None,
    exclude_joints: Sequence[str] | None = None,
    limbs: Sequence[str] = (),
    separate_heading: bool = False,
    separate_tumble: bool = False,
    tumble_axis: str = "lateral",
) -> Basis:
    """PCA over the poses of prepared clips (Section 4.1): mean, components, eigenvalues,
    and ``d`` by Equation 2 at ``energy`` unless ``dims`` fixes it. ``limbs`` leaves the
    angles of those limbs out (Equation 3); ``exclude_joints`` defaults to the fingers,
    thumbs and eyes; ``separate_heading`` fits the poses with the root's heading taken
    out (:func:`without_root_heading`), ``separate_tumble`` with its tumble about
    ``tumble_axis`` as well."""
    check_same_skeleton(clips)
    separate_heading = separate_heading or separate_tumble
    if separate_heading:
        clips = [
            PreparedClip(
                c.clip_id,
                c.convention,
                without_root_heading(c.motion, separate_tumble, tumble_axis)[0],
            )
            for c in clips
        ]
    skeleton = clips[0].motion.skeleton
    selection = select_channels(skeleton, exclude_joints, limbs)
    names = tuple(channel_name(skeleton, i) for i in selection.index)
    Q = np.concatenate([angle_vectors(c.motion, selection.index) for c in clips])
    frames = tuple(c.num_frames for c in clips)
    described = ", ".join(f"{c.clip_id} ({c.num_frames} frames)" for c in clips)
    if dims is not None and not 1 <= dims <= min(len(names), Q.shape[0] - 1):
        limit = min(len(names), Q.shape[0] - 1)
        raise ValueError(
            f"d={dims} is not available from clips {described} at {clips[0].motion.fps:g} fps: "
            f"{Q.shape[0]} frames of {len(names)} angles give at most {limit} components"
        )
    if Q.shape[0] < 2:
        raise ValueError(f"too few frames for a basis: clips {described}")
    aligned, _ = aligned_poses(Q, names)
    mean, components, eigenvalues = principal_components(aligned)
    d = dims if dims is not None else choose_dims(eigenvalues, energy)
    held = held_channel_values(clips, selection.held)
    return Basis(
        mean=mean,
        components=components,
        eigenvalues=eigenvalues,
        d=d,
        channel_names=names,
        channel_index=selection.index,
        held_names=tuple(channel_name(skeleton, i) for i in selection.held),
        held_index=selection.held,
        held_values=held,
        limb_joints=selection.limb_joints,
        excluded_joints=selection.excluded_joints,
        clips=tuple(c.clip_id for c in clips),
        clip_frames=frames,
        fps=float(clips[0].motion.fps),
        skeleton_signature=skeleton.signature,
        convention=clips[0].convention,
        energy_threshold=None if dims is not None else energy,
        separate_heading=separate_heading,
        separate_tumble=separate_tumble,
        tumble_axis=tumble_axis if separate_tumble else "lateral",
    )


def held_channel_values(clips: Sequence[PreparedClip], index: Sequence[int]) -> FloatArray:
    """``(len(index),)`` radians in ``(-pi, pi]``: the circular mean of channels ``index``
    over every frame of the clips (the values a basis holds its uncovered channels at)."""
    if not index:
        return np.zeros(0)
    Q = np.concatenate([angle_vectors(c.motion, index) for c in clips])
    return np.asarray(np.arctan2(np.sin(Q).mean(axis=0), np.cos(Q).mean(axis=0)), np.float64)


def reconstruction_rms_deg(basis: Basis, Q: FloatArray, d: int | None = None) -> float:
    """RMS angle error in degrees of poses ``Q: (T, n)`` represented with ``d``
    components (default the basis's ``d``), over the basis's covered angles."""
    k = basis.dims_or_default(d)
    return math.degrees(math.sqrt(float(basis.reconstruction_mse(Q, [k])[0])))


def load_prepared(
    db: MotionDatabase, clip_ids: Sequence[str], fps: float = DEFAULT_FPS
) -> list[PreparedClip]:
    """The database clips ``clip_ids`` prepared at ``fps`` (:func:`prepare_clip`);
    ValueError naming an unknown id or a repeated one."""
    seen: set[str] = set()
    for clip_id in clip_ids:
        if clip_id in seen:
            raise ValueError(f"clip {clip_id} is listed twice")
        seen.add(clip_id)
        try:
            db.get(clip_id)
        except ClipNotFoundError:
            raise ValueError(f"unknown clip id {clip_id!r} (see `lowdim db list`)") from None
    return [prepare_clip(c, db.load(c), db.get(c).convention, fps) for c in clip_ids]


def build_basis(
    db: MotionDatabase,
    clip_ids: Sequence[str],
    *,
    fps: float = DEFAULT_FPS,
    energy: float = DEFAULT_ENERGY,
    dims: int | None = None,
    exclude_joints: Sequence[str] | None = None,
    limbs: Sequence[str] = (),
    separate_heading: bool = False,
    separate_tumble: bool = False,
    tumble_axis: str = "lateral",
) -> Basis:
    """:func:`fit_basis` over database clips, loaded and prepared at ``fps``. Clips of
    different conventions are refused before any is loaded."""
    if not clip_ids:
        raise ValueError("a basis needs at least one clip id")
    records = []
    for clip_id in clip_ids:
        try:
            records.append(db.get(clip_id))
        except ClipNotFoundError:
            raise ValueError(f"unknown clip id {clip_id!r} (see `lowdim db list`)") from None
    for record in records[1:]:
        if record.skeleton_signature != records[0].skeleton_signature:
            raise ValueError(
                f"clip {record.id} ({record.convention}) cannot share a basis with "
                f"{records[0].id} ({records[0].convention}): a basis mixes clips of one "
                "convention only"
            )
    clips = load_prepared(db, clip_ids, fps)
    return fit_basis(
        clips,
        energy=energy,
        dims=dims,
        exclude_joints=exclude_joints,
        limbs=limbs,
        separate_heading=separate_heading,
        separate_tumble=separate_tumble,
        tumble_axis=tumble_axis,
    )
