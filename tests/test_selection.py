"""Automatic basis selection (Section 6): distances, clip directions, ranking, evaluation."""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError
from typer.testing import CliRunner

from schemas.selection import SelectionQuerySpec
from schemas.spec import BasisChoice
from service.cli import app
from service.cli_basis import query_from_spec
from service.config import get_settings
from solver.database import MotionDatabase
from solver.preprocess import face_positive_z
from solver.problem import choose_basis
from solver.selection import (
    ClipDescription,
    QueryPhase,
    SelectionQuery,
    clip_direction,
    contact_distance,
    describe_database,
    direction_distance,
    evaluate_selection,
    job_query,
    phases_from_contacts,
    rank_clips,
    select_basis_clips,
)
from tests.specs import sketch_13_11

BOTH = frozenset({"left", "right"})
LEFT, RIGHT, NONE = frozenset({"left"}), frozenset({"right"}), frozenset[str]()


def schedule(*phases: tuple[frozenset[str], float]) -> tuple[QueryPhase, ...]:
    return tuple(QueryPhase(c, d) for c, d in phases)


JUMP = schedule((BOTH, 1.0), (NONE, 0.45), (BOTH, 1.0))
HIGH_JUMP = schedule((BOTH, 1.2), (NONE, 0.6), (BOTH, 0.9))
WALK = schedule(*[(LEFT if i % 4 == 0 else RIGHT if i % 4 == 2 else BOTH, 0.4) for i in range(9)])
RUN = schedule(*[(LEFT if i % 4 == 0 else RIGHT if i % 4 == 2 else NONE, 0.18) for i in range(9)])


def test_contact_distance_is_zero_for_equal_schedules_and_symmetric() -> None:
    for a in (JUMP, WALK, RUN):
        assert contact_distance(a, a) == 0.0
        for b in (JUMP, HIGH_JUMP, WALK, RUN):
            assert contact_distance(a, b) == pytest.approx(contact_distance(b, a))


def test_contact_distance_tells_behaviours_apart() -> None:
    assert contact_distance(JUMP, HIGH_JUMP) < contact_distance(JUMP, WALK)
    assert contact_distance(JUMP, HIGH_JUMP) < contact_distance(JUMP, RUN)
    assert contact_distance(WALK, RUN) > 1.0
    # Mirror images are the same pattern; a short phase at either end is ignored.
    mirrored = tuple(
        QueryPhase(BOTH - p.contacts if len(p.contacts) == 1 else p.contacts, p.duration)
        for p in WALK
    )
    assert contact_distance(WALK, mirrored) == pytest.approx(0.0)
    assert contact_distance(JUMP, (QueryPhase(NONE, 0.05), *JUMP)) == pytest.approx(0.0)


def test_direction_distance() -> None:
    q = SelectionQuery(JUMP, (0.0, 1.2), 0.0)
    assert direction_distance(q, q) == 0.0
    turned = SelectionQuery(JUMP, (0.0, 1.2), math.pi / 2)
    assert direction_distance(q, turned) == pytest.approx(1.0)
    vertical = SelectionQuery(JUMP, (0.0, 0.1), 0.0)
    assert direction_distance(q, vertical) == pytest.approx(1.1 / 1.8)


def test_queries_validate_their_fields() -> None:
    with pytest.raises(ValueError, match="duration"):
        QueryPhase(BOTH, 0.0)
    with pytest.raises(ValueError, match="'left' and/or 'right'"):
        QueryPhase(frozenset({"tail"}), 0.5)
    with pytest.raises(ValueError, match="at least one contact phase"):
        SelectionQuery(())
    with pytest.raises(ValueError, match="k must be at least 1"):
        rank_clips(SelectionQuery(JUMP), [], k=0)


def test_spec_schema_and_its_conversion() -> None:
    spec = SelectionQuerySpec.model_validate(
        {
            "phases": [
                {"contacts": ["left", "right"], "duration": 0.5},
                {"contacts": [], "duration": 0.4},
                {"contacts": ["right", "left"], "duration": 0.5},
            ],
            "displacement": [0.0, 1.2],
            "turn_deg": 90,
        }
    )
    query = query_from_spec(spec)
    assert query.phases == schedule((BOTH, 0.5), (NONE, 0.4), (BOTH, 0.5))
    assert query.turn == pytest.approx(math.pi / 2) and query.displacement == (0.0, 1.2)
    bad = [
        {"phases": []},
        {"phases": [{"contacts": ["left", "left"], "duration": 0.5}]},
        {"phases": [{"contacts": ["left"], "duration": 0.0}]},
        {"phases": [{"contacts": ["hand"], "duration": 0.5}]},
        {"phases": [{"contacts": [], "duration": 0.5}], "speed": 3},
        {"phases": [{"contacts": [], "duration": 0.5}], "displacement": [1.0]},
    ]
    for data in bad:
        with pytest.raises(ValidationError):
            SelectionQuerySpec.model_validate(data)


# -- on the database -------------------------------------------------------------------------


@pytest.fixture(scope="module")
def db(mocap_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> MotionDatabase:
    # One index cache for the session: indexing the database costs seconds.
    return MotionDatabase(mocap_dir, cache_dir=tmp_path_factory.getbasetemp() / "index-cache")


@pytest.fixture(scope="module")
def described(db: MotionDatabase) -> list[ClipDescription]:
    return describe_database(db)


def test_clip_direction_is_measured_in_the_start_facing_frame(db: MotionDatabase) -> None:
    for clip in ("13_11", "91_58", "07_01"):
        full = db.load(clip)
        motion = full.replace(channels=full.channels[::6])  # 20 fps is plenty here
        displacement, turn = clip_direction(motion)
        turned_displacement, turned_turn = clip_direction(face_positive_z(motion))
        np.testing.assert_allclose(displacement, turned_displacement, atol=1e-9)
        assert turn == pytest.approx(turned_turn, abs=1e-9)
    (x, z), turn = clip_direction(db.load("13_11"))
    assert 1.0 < z < 1.5 and abs(x) < 0.3 and abs(math.degrees(turn)) < 10
    # The mocap README measures 91_58 turning +265 degrees.
    assert math.degrees(clip_direction(db.load("91_58"))[1]) == pytest.approx(265, abs=10)


def test_a_forward_jump_query_finds_the_jumps(described: list[ClipDescription]) -> None:
    spec = SelectionQuerySpec.model_validate(
        {
            "phases": [
                {"contacts": ["left", "right"], "duration": 0.6},
                {"contacts": [], "duration": 0.45},
                {"contacts": ["left", "right"], "duration": 0.6},
            ],
            "displacement": [0.0, 1.2],
        }
    )
    top = rank_clips(query_from_spec(spec), described, k=5)
    # The database's five forward jumps: 13_11 and 13_13 as BVH and as DeepMimic
    # retargets, and 16_07.
    assert {s.behavior for s in top} == {"jump_forward", "jump_forward_deepmimic"}
    assert {"13_11", "13_13"} <= {s.clip_id for s in top}
    assert [s.distance for s in top] == sorted(s.distance for s in top)
    daz = rank_clips(
        SelectionQuery(query_from_spec(spec).phases, (0.0, 1.2), 0.0, "cgspeed-daz"), described
    )
    assert {s.clip_id for s in daz[:2]} == {"13_11", "13_13"}
    only = rank_clips(
        SelectionQuery(query_from_spec(spec).phases, (0.0, 1.2), 0.0, "cmu-31"), described
    )
    assert {s.convention for s in only} == {"cmu-31"}


def test_leave_one_out_precision_on_the_database(described: list[ClipDescription]) -> None:
    table = {row.behavior: row for row in evaluate_selection(described, k=5)}
    assert table["walk"].precision == 1.0 and table["run"].precision == 1.0
    for behavior in ("jump_forward", "jump_vertical"):
        assert table[behavior].precision == table[behavior].best  # as good as possible
    assert table["jump_forward"].best == pytest.approx(0.2)  # only two forward jumps
    for row in table.values():
        assert 0.0 <= row.precision <= row.best + 1e-12 <= 1.0 + 1e-12
        assert row.precision <= row.precision_same_convention + 1e-12


# -- the command line --------------------------------------------------------------------


runner = CliRunner()


@pytest.fixture
def cli_env(mocap_dir: Path, db: MotionDatabase, monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    monkeypatch.setenv("LOWDIM_MOCAP_DIR", str(mocap_dir))
    monkeypatch.setenv("LOWDIM_CACHE_DIR", str(db.cache_dir))  # the index is built already
    get_settings.cache_clear()
    yield
    get_settings.cache_clear()


@pytest.mark.usefixtures("cli_env")
def test_cli_suggest(tmp_path: Path) -> None:
    spec = tmp_path / "run.json"
    phases = [{"contacts": [side], "duration": 0.2} for side in ("left", "right") * 3]
    flights = [{"contacts": [], "duration": 0.17}] * 6
    interleaved = [p for pair in zip(phases, flights, strict=True) for p in pair]
    spec.write_text(json.dumps({"phases": interleaved, "displacement": [0, 2.0], "turn_deg": 0}))
    result = runner.invoke(app, ["basis", "suggest", str(spec), "--k", "3", "--json"])
    assert result.exit_code == 0, result.output
    top = json.loads(result.output)
    assert len(top) == 3 and {s["behavior"] for s in top} == {"run"}
    result = runner.invoke(app, ["basis", "suggest", str(spec)])
    assert result.exit_code == 0 and result.output.count("run") >= 5
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"phases": [{"contacts": ["left"], "duration": 0}]}))
    result = runner.invoke(app, ["basis", "suggest", str(bad)])
    assert result.exit_code == 1 and "phases.0.duration" in result.output
    result = runner.invoke(app, ["basis", "suggest", str(tmp_path / "missing.json")])
    assert result.exit_code == 1 and "missing.json" in result.output


def test_a_job_spec_reads_as_the_query_of_the_clip_it_was_sketched_from(
    db: MotionDatabase,
) -> None:
    """``job_query`` of 13_11's sketch against ``clip_direction`` and the detected
    contacts of the clip itself (an independent path: the root's path over the frames,
    not the contact targets): the same kinds of phase in the same order, the same forward
    displacement within 15 cm, no turn."""
    spec = sketch_13_11(db)
    query = job_query(spec, "cgspeed-daz")
    (x, z), turn = clip_direction(db.load("13_11"))
    assert query.convention == "cgspeed-daz"
    assert [p.kind for p in query.phases] == [
        p.kind for p in phases_from_contacts(db.get("13_11").contacts)
    ]
    assert sum(p.duration for p in query.phases) == pytest.approx(
        sum(p.duration or 0.0 for p in spec.phases)
    )
    assert query.displacement[1] == pytest.approx(z, abs=0.15)
    assert query.displacement[0] == pytest.approx(x, abs=0.15)
    assert abs(query.turn - turn) < math.radians(10)
    turned = spec.model_copy(update={"controls": spec.controls.model_copy(update={"turn_deg": 90})})
    assert job_query(turned).turn == pytest.approx(math.pi / 2)


def test_basis_auto_picks_jumps_of_the_characters_convention_without_the_excluded(
    db: MotionDatabase,
) -> None:
    spec = sketch_13_11(db)
    auto = spec.model_copy(
        update={"basis": BasisChoice(clips="auto", exclude=["13_11"], auto_k=4, dims=5)}
    )
    clips = select_basis_clips(db, auto)
    assert len(clips) == 4 and "13_11" not in clips
    assert {db.get(c).convention for c in clips} == {"cgspeed-daz"}
    assert sum(db.get(c).behavior.startswith("jump") for c in clips) >= 3
    basis = choose_basis(db, auto)
    assert list(basis.clips) == clips and basis.d == 5
    everything = [r.id for r in db.index() if r.convention == "cgspeed-daz"]
    nothing_left = auto.model_copy(update={"basis": BasisChoice(clips="auto", exclude=everything)})
    with pytest.raises(ValueError, match="found no clip"):
        select_basis_clips(db, nothing_left)
