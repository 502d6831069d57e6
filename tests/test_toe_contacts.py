"""Contacts by the toe alone (``part: "toe"``): the toe strip supports the foot in the
solve (the check's side: ``tests/test_check.py``)."""

from __future__ import annotations

import pytest
import torch

from schemas.spec import JobSpec
from solver.database import MotionDatabase
from solver.ground import TOE_STRIP, foot_geometry, heel_lift_support
from solver.problem import build_problem
from solver.synthesis import StageEvaluator
from tests.specs import sketch_13_11


@pytest.fixture(scope="module")
def db(mocap_dir, tmp_path_factory) -> MotionDatabase:
    return MotionDatabase(mocap_dir, cache_dir=tmp_path_factory.mktemp("cache"))


@pytest.fixture(scope="module")
def whole(db: MotionDatabase) -> JobSpec:
    return sketch_13_11(db, sample_fps=15.0, control_points=10)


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
    on_toe = torch.ones(3, dtype=torch.bool)
    centre, polygon = heel_lift_support(foot, pitch, on_toe)
    high_centre, high_polygon = heel_lift_support(foot, torch.full_like(pitch, 100.0))
    torch.testing.assert_close(centre, high_centre, rtol=0, atol=1e-12)
    torch.testing.assert_close(polygon, high_polygon, rtol=0, atol=1e-12)
    plain = heel_lift_support(foot, pitch)
    for a, b in zip(heel_lift_support(foot, pitch, ~on_toe), plain, strict=True):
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
    assert bool(tiptoe.on_toe[in_first].all()) and not bool(tiptoe.on_toe[~in_first].any())
    assert not bool(flat.on_toe.any())
    with torch.no_grad():
        _, _, flat_terms, flat_cons = StageEvaluator(flat, 2).evaluate(flat.initial)
        _, _, toe_terms, toe_cons = StageEvaluator(tiptoe, 2).evaluate(tiptoe.initial)
    assert flat_cons.ineq_families == toe_cons.ineq_families
    cop = torch.tensor([f == "cop_in_foot" for f in toe_cons.ineq_families])
    changed = (flat_cons.ineq - toe_cons.ineq).abs()[0] > 1e-9
    assert bool(changed[cop].any())
    # standing on the toes, a flat stance's centre of pressure falls outside the strip
    assert float(toe_cons.ineq[0, cop].max()) > float(flat_cons.ineq[0, cop].max())
    assert float(toe_terms.total) != pytest.approx(float(flat_terms.total), rel=1e-9)


def test_heel_contacts_are_refused_with_the_reason(db: MotionDatabase, whole: JobSpec) -> None:
    with pytest.raises(ValueError, match="heel contacts are not solved yet"):
        build_problem(db, with_part(whole, 0, "heel"))
