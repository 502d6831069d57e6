"""Specs no body can do: the bounds hold on every captured frame (so a real motion is
never rejected), each contradiction is named, and synthesis reports it without
optimizing."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from schemas.spec import BasisChoice, JobSpec
from solver.database import MotionDatabase
from solver.feasibility import (
    problem_conflicts,
    skeleton_reach,
    travel_conflicts,
    tumble_conflicts,
)
from solver.ground import foot_geometry
from solver.ik import leg_chain
from solver.kinematics import forward_kinematics
from solver.problem import build_problem
from solver.sketch import foot_centres, spec_from_clip
from solver.synthesis import synthesize
from tests.specs import sketch_13_11


@pytest.fixture(scope="module")
def db(mocap_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> MotionDatabase:
    return MotionDatabase(mocap_dir, cache_dir=tmp_path_factory.mktemp("cache"))


@pytest.fixture(scope="module")
def spec(db: MotionDatabase) -> JobSpec:
    return sketch_13_11(db, sample_fps=15.0, control_points=8)


def _edited(spec: JobSpec, edit: Any) -> JobSpec:
    data = spec.model_dump()
    edit(data)
    return JobSpec.model_validate(data)


@pytest.mark.parametrize("clip", ["13_11", "13_13", "13_39", "13_40", "13_41", "13_42"])
def test_the_reach_bounds_hold_on_every_captured_frame(db: MotionDatabase, clip: str) -> None:
    motion = db.load(clip)
    skeleton = motion.skeleton
    legs = (leg_chain(skeleton, "left"), leg_chain(skeleton, "right"))
    reach = skeleton_reach(skeleton, legs, foot_geometry(skeleton))
    centres = foot_centres(motion)  # (T, 2, 3)
    pose = forward_kinematics(skeleton, motion.channels_tensor())
    root = pose.position[:, 0].numpy()
    apart = np.linalg.norm(centres[:, 0] - centres[:, 1], axis=-1)
    assert apart.max() <= reach.leg[0] + reach.leg[1] + reach.hips
    for side in range(2):
        to_root = np.linalg.norm(centres[:, side] - root, axis=-1)
        assert to_root.max() <= reach.root_to_hip[side] + reach.leg[side]
        # tight enough to matter: a captured frame comes within 20 % of the bound
        assert to_root.max() > 0.8 * (reach.root_to_hip[side] + reach.leg[side])


def test_a_real_clips_spec_has_no_conflict(db: MotionDatabase, spec: JobSpec) -> None:
    assert problem_conflicts(build_problem(db, spec)) == ()


def test_a_foot_that_moves_while_down_is_a_contact_conflict(
    db: MotionDatabase, spec: JobSpec
) -> None:
    def split_first_stance(data: dict[str, Any]) -> None:
        first = data["phases"][0]
        moved = {
            **first,
            "duration": first["duration"] / 2,
            "contacts": [dict(c) for c in first["contacts"]],
        }
        moved["contacts"][0]["position"] = (
            first["contacts"][0]["position"][0],
            first["contacts"][0]["position"][1] + 0.3,
        )
        first["duration"] = first["duration"] / 2
        data["phases"].insert(1, moved)

    conflicts = problem_conflicts(build_problem(db, _edited(spec, split_first_stance)))
    assert [(c.family, c.phase) for c in conflicts] == [("contact", 1)]
    assert "left_foot stays down from phase 0" in conflicts[0].message
    assert "moves 0.300 m" in conflicts[0].message


def test_feet_beyond_the_legs_span_and_poses_out_of_reach_are_named(
    db: MotionDatabase, spec: JobSpec
) -> None:
    def spread(data: dict[str, Any]) -> None:
        data["phases"][0]["contacts"][1]["position"] = (-2.5, 0.0)
        data["phases"][-1]["contacts"][0]["position"] = (0.3, 4.0)

    conflicts = problem_conflicts(build_problem(db, _edited(spec, spread)))
    families = sorted((c.family, c.phase) for c in conflicts)
    last = len(spec.phases) - 1
    assert families == [("contact", 0), ("contact", last), ("end_pose", last), ("start_pose", 0)]
    assert any("beyond what the legs span" in c.message for c in conflicts)


def test_synthesis_of_a_contradiction_ends_infeasible_without_optimizing(
    db: MotionDatabase, spec: JobSpec
) -> None:
    def far_end(data: dict[str, Any]) -> None:
        data["end_pose"]["channels"][2] += 3.0  # the root 3 m past the landing

    bad = _edited(spec, far_end)
    good = spec.model_copy(update={"solver": spec.solver.model_copy(update={"max_iterations": 3})})
    results = synthesize([bad, good], db)
    assert [s.status for s in results[0].stages] == ["infeasible", "infeasible"]
    assert [s.iterations for s in results[0].stages] == [0, 0]
    assert [c.family for c in results[0].conflicts] == ["end_pose", "end_pose"]
    assert results[0].stages[-1].max_violation > 0
    assert results[0].motion.num_frames > 1 and torch.isfinite(results[0].unknowns).all()
    assert results[1].conflicts == () and results[1].stages[0].iterations == 3


@pytest.mark.parametrize("clip", ["09_01", "09_05", "13_11", "88_01", "90_08"])
def test_real_runs_jumps_and_flips_travel_within_the_bound(db: MotionDatabase, clip: str) -> None:
    """Every flight of captured runs, jumps and flips, sketched, passes the travel and
    tumble tests; the centre of mass does cover at most the top speed's distance."""
    motion = db.load(clip)
    record = db.get(clip)
    made = spec_from_clip(motion, record, BasisChoice(clips=[_other(db, record.id)]), clip)
    skeleton = motion.skeleton
    legs = (leg_chain(skeleton, "left"), leg_chain(skeleton, "right"))
    reach = skeleton_reach(skeleton, legs, foot_geometry(skeleton))
    assert any(p.is_flight for p in made.phases)
    assert travel_conflicts(made, reach) == [] and tumble_conflicts(made) == []
    assert reach.extent > max(reach.leg)


def _other(db: MotionDatabase, clip: str) -> str:
    """A clip of the same convention, for a basis that is not the clip itself."""
    record = db.get(clip)
    return next(r.id for r in db.index() if r.id != clip and r.convention == record.convention)


def test_stances_no_flight_can_bridge_are_named(db: MotionDatabase, spec: JobSpec) -> None:
    flight = next(i for i, p in enumerate(spec.phases) if p.is_flight)

    def far(data: dict[str, Any]) -> None:
        for c in data["phases"][flight + 1]["contacts"]:
            c["position"] = (c["position"][0], c["position"][1] + 15.0)

    conflicts = problem_conflicts(build_problem(db, _edited(spec, far)))
    travel = [c for c in conflicts if c.family == "travel"]
    assert len(travel) == 4 and {c.phase for c in travel} == {flight}
    assert "beyond what a body covers in" in travel[0].message

    def far_and_long(data: dict[str, Any]) -> None:
        far(data)
        data["phases"][flight]["duration"] = 1.2

    # 15 m is out of reach in this 0.4 s flight, not in one of 1.2 s (at most 12.5 m/s).
    assert travel_conflicts(_edited(spec, far_and_long), _reach(db)) == []


def _reach(db: MotionDatabase) -> Any:
    skeleton = db.load("13_11").skeleton
    legs = (leg_chain(skeleton, "left"), leg_chain(skeleton, "right"))
    return skeleton_reach(skeleton, legs, foot_geometry(skeleton))


def test_a_flip_without_a_flight_ends_infeasible(db: MotionDatabase) -> None:
    flip = JobSpec.model_validate_json(
        (Path(__file__).parent.parent / "examples" / "back_flip_88_01.json").read_text()
    )
    take_off = next(p for p in flip.phases if not p.is_flight)
    grounded = flip.model_copy(update={"phases": [take_off.model_copy(update={"duration": 1.6})]})
    (result,) = synthesize([grounded], db)
    (tumble,) = [c for c in result.conflicts if c.family == "tumble"]
    assert "needs a flight phase" in tumble.message
    assert [s.status for s in result.stages] == ["infeasible", "infeasible"]
    assert tumble_conflicts(flip) == []
