"""Contacts by the toe or the heel alone (``part: "toe"`` / ``"heel"``): that strip of the
sole supports the foot in the solve, and a heel contact turns the foot about the heel
(the check's side: ``tests/test_check.py``)."""

from __future__ import annotations

import math

import pytest
import torch

from schemas.spec import JobSpec
from solver.database import MotionDatabase
from solver.ground import HEEL, TOE, TOE_STRIP, WHOLE, foot_geometry, heel_lift_support
from solver.kinematics import forward_kinematics
from solver.problem import build_problem, heel_contact_feet, lower_bounds, trajectory
from solver.synthesis import StageEvaluator


@pytest.fixture(scope="module")
def whole(jump_spec: JobSpec) -> JobSpec:
    return jump_spec


def with_part(spec: JobSpec, phase: int, part: str) -> JobSpec:
    phases = list(spec.phases)
    contacts = [c.model_copy(update={"part": part}) for c in phases[phase].contacts]
    phases[phase] = phases[phase].model_copy(update={"contacts": contacts})
    return spec.model_copy(update={"phases": phases})


def test_a_toe_contact_is_the_toe_strip_at_any_pitch(db: MotionDatabase) -> None:
    """On its toe alone a foot is supported as a flat foot's heel raised without end
    (``tanh -> 1``); without the flag the support follows the heel lift."""
    foot = foot_geometry(db.load("13_11").skeleton)[0]
    pitch = torch.tensor([0.0, 0.05, 0.4], dtype=torch.float64)
    centre, polygon = heel_lift_support(foot, pitch, torch.full((3,), TOE))
    high_centre, high_polygon = heel_lift_support(foot, torch.full_like(pitch, 100.0))
    torch.testing.assert_close(centre, high_centre, rtol=0, atol=1e-12)
    torch.testing.assert_close(polygon, high_polygon, rtol=0, atol=1e-12)
    plain = heel_lift_support(foot, pitch)
    for a, b in zip(heel_lift_support(foot, pitch, torch.full((3,), WHOLE)), plain, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    heel_side = polygon[:, 0] - torch.tensor(foot.polygon[0])
    length = float(torch.tensor(foot.polygon[3] - foot.polygon[0]).norm())
    assert float(heel_side.norm(dim=-1).min()) == pytest.approx(TOE_STRIP * length, rel=1e-9)


def test_a_spec_with_a_toe_phase_supports_its_feet_on_the_toes(
    db: MotionDatabase, whole: JobSpec
) -> None:
    """The first stance on the toes: its samples are marked, and only the constraints
    and objective of that stance change (the centre of pressure must lie in the toe
    strip, the ground's split moves toward the toes)."""
    toes = with_part(whole, 0, "toe")
    flat, tiptoe = build_problem(db, whole), build_problem(db, toes)
    first_end = float(whole.phases[0].duration or 0.0)
    in_first = tiptoe.times <= first_end + 1e-9
    on_toe = tiptoe.contact_part == TOE
    assert bool(on_toe[in_first].all()) and not bool(on_toe[~in_first].any())
    assert not bool(flat.contact_part.any())
    with torch.no_grad():
        _, _, flat_terms, flat_cons = StageEvaluator(flat, 2).evaluate(flat.initial)
        _, _, toe_terms, toe_cons = StageEvaluator(tiptoe, 2).evaluate(tiptoe.initial)
    assert flat_cons.ineq_families == toe_cons.ineq_families
    cop = torch.tensor([f == "cop_in_support" for f in toe_cons.ineq_families])
    changed = (flat_cons.ineq - toe_cons.ineq).abs()[0] > 1e-9
    assert bool(changed[cop].any())
    # standing on the toes, a flat stance's centre of pressure falls outside the strip
    assert float(toe_cons.ineq[0, cop].max()) > float(flat_cons.ineq[0, cop].max())
    assert float(toe_terms.total) != pytest.approx(float(flat_terms.total), rel=1e-9)


def test_a_heel_contact_is_the_heel_strip(db: MotionDatabase) -> None:
    """On its heel alone a foot is supported by the heel strip: the toe corners move
    toward the heel by ``TOE_STRIP`` of the foot, the heel corners stay."""
    foot = foot_geometry(db.load("13_11").skeleton)[0]
    pitch = torch.tensor([0.0, -0.05, -0.4], dtype=torch.float64)
    centre, polygon = heel_lift_support(foot, pitch, torch.full((3,), HEEL))
    corners = torch.tensor(foot.polygon)
    torch.testing.assert_close(polygon[:, :2], corners[:2].expand(3, 2, 3), rtol=0, atol=0)
    expected = corners[[2, 3]] - TOE_STRIP * (corners[[2, 3]] - corners[[1, 0]])
    torch.testing.assert_close(polygon[:, 2:], expected.expand(3, 2, 3), rtol=0, atol=1e-12)
    heel, toe = torch.tensor(foot.heel), torch.tensor(foot.toe)
    strip_centre = heel + 0.5 * (1 - TOE_STRIP) * (toe - heel)
    torch.testing.assert_close(centre, strip_centre.expand(3, 3), rtol=0, atol=1e-12)


def foot_points(problem, motion, side: int) -> tuple[torch.Tensor, torch.Tensor]:  # type: ignore[no-untyped-def]
    """World heel and toe points ``(S, 3)`` of foot ``side`` in the sampled motion."""
    foot = problem.feet[side]
    fk = forward_kinematics(problem.skeleton, motion.q[0])
    R, origin = fk.rotation[:, foot.joint], fk.position[:, foot.joint]
    heel = origin + (R @ torch.tensor(foot.heel))
    toe = origin + (R @ torch.tensor(foot.toe))
    return heel, toe


def test_a_heel_strike_turns_the_foot_about_its_heel(db: MotionDatabase, whole: JobSpec) -> None:
    """The last stance on the heels: those feet's pitch loses its bound and gains a sign
    constraint per sample; a negative pitch keeps each heel where the flat foot's was
    and raises the toes, and a positive one violates the constraint."""
    last = len(whole.phases) - 1
    problem = build_problem(db, with_part(whole, last, "heel"))
    assert heel_contact_feet(problem) == (True, True)
    sizes = problem.sizes()
    start = sum(v for k, v in sizes.items() if k in ("coefficients", "root", "swivel"))
    pitch_bounds = lower_bounds(problem)[start : start + sizes["pitch"]]
    assert bool(torch.isinf(pitch_bounds).all())
    flat = build_problem(db, whole)
    assert bool((lower_bounds(flat)[start : start + sizes["pitch"]] == 0).all())

    x = problem.initial.clone()
    on_heel = problem.contact_part[:, 0] == HEEL
    with torch.no_grad():
        level = trajectory(problem, x)
        x[0, start : start + sizes["pitch"]] = -0.3
        raised = trajectory(problem, x)
    reached = on_heel & (raised.reach_excess[0, :, 0] < 0) & (level.reach_excess[0, :, 0] < 0)
    assert int(reached.sum()) > 3
    heel_level, _ = foot_points(problem, level, 0)
    heel_raised, toe_raised = foot_points(problem, raised, 0)
    # the IK meets its targets to its 1 mm knee smoothing's few micrometres
    torch.testing.assert_close(heel_raised[reached], heel_level[reached], rtol=0, atol=2e-5)
    rise = toe_raised[reached, 1] - heel_raised[reached, 1]
    length = float((torch.tensor(problem.feet[0].toe) - torch.tensor(problem.feet[0].heel)).norm())
    assert float(rise.min()) == pytest.approx(length * math.sin(0.3), rel=0.05)

    def sign_rows(values: torch.Tensor) -> torch.Tensor:
        cons = StageEvaluator(problem, 1).evaluate(values)[3]
        keep = torch.tensor([f == "pitch_sign" for f in cons.ineq_families])
        return cons.ineq[0, keep]

    heels = problem.contact_part == HEEL
    heel_rows = sum(int(heels[problem.down[:, side], side].sum()) for side in range(2))
    stance_rows = int(problem.down.sum())
    with torch.no_grad():
        toes_up = sign_rows(x)  # the toes raised everywhere: wrong where not on the heel
        x[0, start : start + sizes["pitch"]] = 0.3
        heels_up = sign_rows(x)  # the heels raised everywhere: wrong on the heel
    assert toes_up.numel() == stance_rows
    assert int((toes_up > 0).sum()) == stance_rows - heel_rows
    assert int((heels_up > 0).sum()) == heel_rows > 0


def test_a_foot_in_the_air_keeps_its_heel_and_toe_above_the_ground(
    db: MotionDatabase, whole: JobSpec
) -> None:
    """The ``swing_foot`` rows are minus the heights of the heel and toe of every foot in
    the air, as forward kinematics of the sampled channels puts them."""
    problem = build_problem(db, whole)
    x = problem.initial.clone()
    with torch.no_grad():
        motion = trajectory(problem, x)
        cons = StageEvaluator(problem, 1).evaluate(x)[3]
    rows = cons.ineq[0, torch.tensor([f == "swing_foot" for f in cons.ineq_families])]
    expected = []
    for side in range(2):
        up = ~problem.down[:, side]
        heel, toe = foot_points(problem, motion, side)
        expected += [-heel[up, 1], -toe[up, 1]]
    torch.testing.assert_close(rows, torch.cat(expected), rtol=0, atol=1e-10)
    assert rows.numel() == 2 * int((~problem.down).sum())
