"""The ``lowdim`` command line, run in-process on the real database."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import pytest
from typer.testing import CliRunner

from service.cli import app
from service.config import get_settings

runner = CliRunner()


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("cache")


@pytest.fixture(autouse=True)
def settings_env(
    mocap_dir: Path, cache_dir: Path, monkeypatch: pytest.MonkeyPatch
) -> Iterator[None]:
    monkeypatch.setenv("LOWDIM_MOCAP_DIR", str(mocap_dir))
    monkeypatch.setenv("LOWDIM_CACHE_DIR", str(cache_dir))
    get_settings.cache_clear()
    yield
    get_settings.cache_clear()


def test_help_lists_every_subcommand() -> None:
    result = runner.invoke(app, ["--help"])
    assert result.exit_code == 0
    assert "db" in result.output
    result = runner.invoke(app, ["db", "--help"])
    for command in ("list", "show", "fetch-cmu"):
        assert command in result.output
    for command in ("list", "show", "fetch-cmu"):
        sub = runner.invoke(app, ["db", command, "--help"])
        assert sub.exit_code == 0 and "Example: lowdim db" in sub.output


def test_db_list_prints_the_database(mocap_dir: Path) -> None:
    result = runner.invoke(app, ["db", "list"])
    assert result.exit_code == 0, result.output
    # 35 BVH files, 3 AMC files and 8 DeepMimic clips.
    assert "46 clips" in result.output
    assert "13_11" in result.output and "double" in result.output


def test_db_list_filters_by_behaviour_as_json() -> None:
    result = runner.invoke(app, ["db", "list", "--behavior", "run", "--json"])
    assert result.exit_code == 0
    clips = json.loads(result.output)
    assert len(clips) == 9 and {c["behavior"] for c in clips} == {"run"}


def test_db_list_with_mocap_dir_option(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("LOWDIM_MOCAP_DIR", str(tmp_path / "nowhere"))
    get_settings.cache_clear()
    result = runner.invoke(app, ["db", "list"])
    assert result.exit_code == 1
    assert "no motion database" in result.output and "fetch-cmu" in result.output


def test_db_show_by_id_and_by_path(mocap_dir: Path) -> None:
    result = runner.invoke(app, ["db", "show", "16_01"])
    assert result.exit_code == 0
    assert "120.000 (file header: 30.000)" in result.output
    assert "flight" in result.output
    result = runner.invoke(
        app, ["db", "show", str(mocap_dir / "jump_forward" / "13_11.bvh"), "--json"]
    )
    assert result.exit_code == 0
    shown = json.loads(result.output)
    assert [p["label"] for p in shown["contacts"]] == ["double", "flight", "double"]


def test_db_show_unknown_clip_and_broken_file(tmp_path: Path) -> None:
    result = runner.invoke(app, ["db", "show", "99_99"])
    assert result.exit_code == 1 and "no clip '99_99'" in result.output
    broken = tmp_path / "broken.bvh"
    broken.write_text("HIERARCHY\nROOT hip\n{\n  OFFSET 0 0\n")
    result = runner.invoke(app, ["db", "show", str(broken)])
    assert result.exit_code == 1 and "broken.bvh:4" in result.output


def test_synth_progress_prints_a_line_every_few_seconds(capsys: pytest.CaptureFixture[str]) -> None:
    """The first event and then one per interval, whatever the events' rate: the fast
    augmented-Lagrangian iterations thinned, every slow SQP iteration shown."""
    from service.cli_synth import progress_printer
    from solver.optimizer import Progress
    from solver.synthesis import JobProgress

    times = iter([0.0, 1.0, 4.9, 5.0, 5.1, 12.0, 30.0])
    printer = progress_printer(every=5.0, clock=lambda: next(times))
    for k in range(7):
        printer(JobProgress(0, 2, 2, Progress(0, 1, k + 1, k + 1, 10.0 - k, 0.1, 0.01)))
    lines = capsys.readouterr().err.splitlines()
    assert [line.split()[5] for line in lines] == ["1", "4", "6", "7"]
    assert lines[0].startswith("stage 2 outer   1 inner    1 objective")
    assert lines[0].split()[-2:] == ["step", "0.01"]
