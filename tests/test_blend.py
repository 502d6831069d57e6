"""How the legs' IK corrections reach the air (:func:`solver.problem.blend_layout`):
exact in stance, and continuous with two derivatives from one stance to the next, in a
run's short flight as in a jump's long one."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import solver.problem
from schemas.spec import JobSpec
from solver.database import MotionDatabase
from solver.problem import BLEND_TIME, blend_layout, build_problem, trajectory
from solver.rotation import euler_alternative

RATE = 2000.0  # Hz: fine enough that a step shows against the smooth change


def schedule(flight_s: float) -> tuple[np.ndarray, np.ndarray]:
    """0.3 s on the left foot, a flight of ``flight_s``, 0.3 s on it again; the right
    foot down only in the second stance (its first stance comes after the flight)."""
    times = np.arange(0.0, 0.6 + flight_s + 1e-9, 1.0 / RATE)
    down = np.zeros((len(times), 2), dtype=bool)
    down[:, 0] = (times <= 0.3) | (times >= 0.3 + flight_s)
    down[:, 1] = times >= 0.3 + flight_s
    return times, down


def carried(index: np.ndarray, weight: np.ndarray, correction: np.ndarray) -> np.ndarray:
    """``(S, 2)`` the correction each sample receives, for per-sample corrections
    ``correction (S, 2)``."""
    sides = np.arange(2)[None, :]
    out: np.ndarray = (
        weight[0] * correction[index[0], sides] + weight[1] * correction[index[1], sides]
    )
    return out


@pytest.mark.parametrize("flight_s", [0.1, 0.44])
def test_the_correction_is_exact_in_stance_and_smooth_in_the_air(flight_s: float) -> None:
    times, down = schedule(flight_s)
    nearest, index, weight = blend_layout(times, down)
    # stance samples carry their own correction, wholly
    rows, sides = np.nonzero(down)
    assert (index[:, rows, sides] == rows).all()
    assert (weight[0][down] == 1.0).all() and (weight[1][down] == 0.0).all()
    # corrections that differ between the stances: the carried one moves smoothly
    correction = np.where(times[:, None] < 0.3 + flight_s / 2, 1.0, -1.0) * np.ones((1, 2))
    path = carried(index, weight, correction)[:, 0]
    step = 1.0 / RATE
    assert np.abs(np.diff(path)).max() < 2.0 * 2.5 * step / BLEND_TIME  # no jump
    second = np.abs(np.diff(path, 2)).max() / step**2
    assert second < 40.0 / BLEND_TIME**2  # bounded acceleration, no impulse
    # the old rule, the nearest stance's correction alone, steps in mid-flight
    middle = np.argmin(np.abs(times - (0.3 + flight_s / 2)))
    fade = np.exp(-((flight_s / 2 / BLEND_TIME) ** 2))
    assert abs(path[middle + 1] - path[middle - 1]) < 0.05 * 2 * fade
    # the targets come from the nearest stance
    air = ~down[:, 0]
    assert (np.abs(times[nearest[air, 0]] - times[air]) <= flight_s / 2 + step).all()


def test_before_a_feet_first_stance_only_that_stance_fades_in() -> None:
    times, down = schedule(0.2)
    _, index, weight = blend_layout(times, down)
    first = np.flatnonzero(down[:, 1])[0]
    before = np.arange(first)
    assert (index[1, before, 1] == first).all() and (weight[0, before, 1] == 0.0).all()
    expected = np.exp(-(((times[first] - times[before]) / BLEND_TIME) ** 2))
    np.testing.assert_allclose(weight[1, before, 1], expected, rtol=0, atol=1e-15)


def test_the_legs_rotations_do_not_depend_on_the_euler_triple_the_ik_reads(
    db: MotionDatabase, jump_spec: JobSpec, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Every rotation of the motion is the same whichever of a rotation's two Euler triples
    the IK's angles take (near a gimbal lock the nearest one flips): the corrections
    reach the air as rotations. Fading the triples' difference instead turned the
    thighs of the samples beside a stance by up to pi times the fade weight."""
    problem = build_problem(db, jump_spec)
    generator = torch.Generator().manual_seed(1)
    x = problem.initial + 0.02 * torch.randn(
        problem.num_unknowns, generator=generator, dtype=torch.float64
    )
    near = trajectory(problem, x)
    nearest = solver.problem._nearest_euler

    def other(angles: torch.Tensor, reference: torch.Tensor, order: str) -> torch.Tensor:
        return euler_alternative(nearest(angles, reference, order), order)

    monkeypatch.setattr(solver.problem, "_nearest_euler", other)
    far = trajectory(problem, x)
    assert float((far.q - near.q).abs().max()) > 1.0  # the channels did change branch
    torch.testing.assert_close(far.relative.rotation, near.relative.rotation, rtol=0, atol=1e-12)
    torch.testing.assert_close(far.relative.alpha, near.relative.alpha, rtol=0, atol=1e-6)


def test_a_correction_past_a_half_turn_fades_continuously_in_the_air() -> None:
    """The powers of the IK's corrections in the air (``_in_the_air``): the fade weight
    itself short of ``HALF_TURN_FADE`` and in stance, whatever the angle; across a half turn
    (``n`` becomes ``-n``) the faded rotations agree where the plain powers are apart."""
    from solver.problem import HALF_TURN_FADE, _in_the_air
    from solver.rotation import (
        matrix_to_quaternion,
        quaternion_power,
        quaternion_to_matrix,
        rotation_vector_to_matrix,
    )

    generator = torch.Generator().manual_seed(2)
    axes = torch.randn(5, 3, generator=generator, dtype=torch.float64)
    axes = axes / axes.norm(dim=-1, keepdim=True)
    weights = torch.tensor([0.0, 0.25, 0.5, 0.9, 1.0], dtype=torch.float64)

    def corrections(angle: float) -> torch.Tensor:
        return matrix_to_quaternion(rotation_vector_to_matrix(angle * axes))

    short = corrections(HALF_TURN_FADE - 1e-3)
    assert torch.equal(_in_the_air(short, weights), weights)
    assert torch.equal(_in_the_air(corrections(3.0), weights)[-1:], weights[-1:])

    def turned(angle: float, faded: bool) -> torch.Tensor:
        q = corrections(angle)
        power = _in_the_air(q, weights) if faded else weights
        return quaternion_to_matrix(quaternion_power(q, power))[:-1]  # the air's

    eps = 1e-5
    gap = (turned(np.pi - eps, True) - turned(np.pi + eps, True)).abs().max()
    plain = (turned(np.pi - eps, False) - turned(np.pi + eps, False)).abs().max()
    assert float(gap) < 1e-6 and float(plain) > 0.5


def test_a_correction_near_a_half_turn_leaves_a_stance_continuously() -> None:
    """Where a correction is past ``HALF_TURN_FADE`` its power still tends to the
    stance's whole correction as the weight tends to 1 (faded as ``f weight`` it fell
    from 1 to 0.78 at once: the leap's ankle jumped 0.63 rad at its lift-off), falls
    below the weight in the air, and its gradient is finite at weights 0 and 1 and at
    a half turn itself."""
    from solver.problem import _in_the_air
    from solver.rotation import matrix_to_quaternion, rotation_vector_to_matrix

    weights = torch.tensor([0.0, 0.5, 1.0 - 1e-9, 1.0], dtype=torch.float64)
    angles = torch.tensor([2.9, 3.0, 3.1, np.pi], dtype=torch.float64, requires_grad=True)
    axis = torch.tensor([0.0, 0.6, 0.8], dtype=torch.float64)
    q = matrix_to_quaternion(rotation_vector_to_matrix(angles[:, None, None] * axis))
    power = _in_the_air(q, weights)  # (4 angles, 4 weights)
    assert torch.all((power[:3, 2] - 1.0).abs() < 1e-6)
    assert torch.all(power[:, 3] == 1.0)
    assert torch.all(power[:, 1] < 0.5) and torch.all(power[:, 0] == 0.0)
    assert float(power[3, 1].detach()) == 0.0  # none of a half turn in the air
    power.sum().backward()
    assert angles.grad is not None and torch.isfinite(angles.grad).all()
