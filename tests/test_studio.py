"""The studio in a real browser (Debian's Chromium, driven by Playwright) against a real
``lowdim serve`` with a worker running the real solver: load the page, submit a job,
watch progress arrive, play the result, look at the plots and the database browser.
Screenshots go to ``tests/artifacts/``."""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from pathlib import Path

import pytest
from playwright.sync_api import Page, sync_playwright

from solver.database import MotionDatabase
from tests.service_fixtures import Service, quick_jump

pytestmark = pytest.mark.slow
ARTIFACTS = Path(__file__).parent / "artifacts"
STUDIO = Path(__file__).parents[1] / "studio" / "dist" / "index.html"


def chromium() -> str:
    found = shutil.which("chromium")
    if found is None:
        raise RuntimeError("the studio tests need Debian's chromium (apt install chromium)")
    return found


@pytest.fixture(scope="module")
def service(mocap_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Service]:
    if not STUDIO.is_file():
        raise RuntimeError("the studio is not built: make studio")
    folder = tmp_path_factory.mktemp("studio")
    env = {
        "LOWDIM_MOCAP_DIR": str(mocap_dir),
        "LOWDIM_CACHE_DIR": str(folder / "cache"),
        "LOWDIM_PROGRESS_SECONDS": "0.1",
    }
    running = Service(folder / "var", env, workers=1).start()
    yield running
    running.stop()


@pytest.fixture
def page(service: Service) -> Iterator[tuple[Page, list[str]]]:
    ARTIFACTS.mkdir(exist_ok=True)
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(
            executable_path=chromium(),
            args=["--enable-unsafe-swiftshader", "--use-angle=swiftshader", "--no-sandbox"],
        )
        tab = browser.new_page(viewport={"width": 1280, "height": 800})
        errors: list[str] = []
        tab.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        tab.on("pageerror", lambda e: errors.append(str(e)))
        tab.goto(f"{service.url}/")
        assert service.admin_token is not None
        tab.fill("#api-key", service.admin_token)
        tab.press("#api-key", "Tab")
        # The first listings index the database: slow on a loaded 2-core machine.
        tab.wait_for_function(
            "document.querySelector('#examples').options.length > 0", timeout=90_000
        )
        yield tab, errors
        browser.close()


def test_a_job_submitted_in_the_studio_solves_and_plays(
    page: tuple[Page, list[str]], mocap_dir: Path, tmp_path: Path
) -> None:
    tab, errors = page
    # 20 s, not 4: the progress events come with iterations, and under 4 s a worker on a
    # loaded machine once ended the job before the first (stage 1 had 0.8 s of it).
    spec = quick_jump(MotionDatabase(mocap_dir, cache_dir=tmp_path), 20.0)
    tab.click("details summary")
    tab.fill("#spec-json", spec.model_dump_json(indent=1))
    tab.dispatch_event("#spec-json", "change")
    assert tab.input_value("#spec-name") == "quick jump"
    tab.click("#submit")
    # Generous: the worker builds the job's problem first, which took over a minute on a
    # loaded machine (the studio is tested here, its speed in the benchmarks).
    tab.wait_for_function("window.__studio.progressEvents() > 0", timeout=240_000)
    tab.wait_for_function("window.__studio.duration() > 0", timeout=240_000)
    assert tab.evaluate("window.__studio.job().state") == "succeeded"
    before = tab.evaluate("[window.__studio.time(), window.__studio.box()]")
    tab.wait_for_timeout(600)
    after = tab.evaluate("[window.__studio.time(), window.__studio.box()]")
    assert after[0] != before[0], "the animation clock does not advance"
    assert len(after[1]) == 6 and after[1] != before[1], "the skeleton does not move"
    assert tab.locator("#convergence canvas").count() >= 1
    assert tab.locator("#torque-plot canvas").count() >= 1
    assert tab.locator("#force-plot canvas").count() >= 1
    assert tab.locator("#validity tbody tr").count() >= 5
    assert tab.locator("#download-bvh").get_attribute("href", timeout=5_000) != "#"
    tab.check("#show-basis")
    tab.wait_for_function("window.__studio.figures() === 4", timeout=30_000)  # + 3 basis clips
    tab.click("#play")  # pause, then scrub to the flight
    tab.fill("#scrub", "1.1")
    tab.dispatch_event("#scrub", "input")
    assert abs(tab.evaluate("window.__studio.time()") - 1.1) < 1e-6
    tab.screenshot(path=str(ARTIFACTS / "studio-player.png"), full_page=True)
    assert errors == []


def test_the_database_browser_shows_a_basis_energy_curve(page: tuple[Page, list[str]]) -> None:
    tab, errors = page
    tab.click("#tab-database")
    tab.select_option("#behavior", "jump_forward")
    assert tab.locator("#clips li").count() >= 2
    tab.select_option("#behavior", "")
    for clip in ("13_13", "13_39", "13_40"):
        tab.check(f"#clips input[value='{clip}']")
    tab.click("#energy-button")
    tab.wait_for_selector("#energy-plot canvas", timeout=60_000)
    assert "d = " in tab.inner_text("#energy-note")
    tab.locator("#clips li", has=tab.locator("input[value='13_11']")).get_by_role("button").click()
    tab.wait_for_function("document.querySelector('#clip-timeline').width > 0")
    tab.wait_for_timeout(300)
    tab.evaluate("document.querySelector('#database .panel').scrollTop = 0")
    tab.screenshot(path=str(ARTIFACTS / "studio-database.png"), full_page=True)
    assert errors == []


def test_footsteps_are_dragged_on_the_ground(page: tuple[Page, list[str]]) -> None:
    tab, errors = page
    tab.select_option("#examples", "jump_forward_2s")
    tab.click("#load-example")
    before = tab.evaluate("window.__studio.spec().phases[0].contacts[0].position")
    x, y = tab.evaluate("window.__studio.footstep(0)")
    tab.mouse.move(x, y)
    tab.mouse.down()
    tab.mouse.move(x - 60, y + 40, steps=8)
    tab.mouse.up()
    after = tab.evaluate("window.__studio.spec().phases[0].contacts[0].position")
    assert after != before
    assert abs(after[0] - before[0]) + abs(after[1] - before[1]) > 0.1  # metres on the ground
    typed = tab.input_value("#phases input[data-phase='0'][data-contact='0'][data-axis='0']")
    assert float(typed) == after[0]
    assert "footstep moved" in tab.inner_text("#message")
    tab.click("#add-key")
    tab.fill("#key-poses input[data-field='frame']", "200")
    tab.dispatch_event("#key-poses input[data-field='frame']", "change")
    tab.click("#add-key")  # a second one; the first keeps its frame
    keys = tab.evaluate("window.__studio.spec().key_poses")
    assert [k["frame"] for k in keys] == [200, 0] and keys[0]["clip"] == "13_11"
    tab.click("#key-poses button[data-remove='1']")
    assert len(tab.evaluate("window.__studio.spec().key_poses")) == 1
    assert errors == []
