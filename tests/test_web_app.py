"""The app in a real headless Chromium: what an operator sees and clicks, against a real Viser server.

Screenshots of every view are saved under build/test-artifacts/ (VTAM_ARTIFACTS overrides it).
"""

from __future__ import annotations

import re
import socket
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from playwright.sync_api import expect

from collect.recorder.episode import read_sidecar
from collect.recorder.recorder import RecorderSettings
from dataset.curation import delete
from tests.browser import button, chromium, field, open_app, screenshot
from tests.conftest import FAILED
from tests.waiting import Lines, wait_for
from web.app import App, AppOptions
from web.paths import AREAS
from web.record import Setup

pytestmark = pytest.mark.timeout(1200)
REC = re.compile(r"● REC \d\d:")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def app(tmp_path_factory: pytest.TempPathFactory) -> Iterator[App]:
    options = AppOptions(
        data=tmp_path_factory.mktemp("app") / "data",
        port=free_port(),
        settings=RecorderSettings(min_free_bytes=1 << 20, planned_margin=0, reserve_bytes=1 << 20),
        setup=Setup(countdown_s=0, operator="ada"),
    )
    with App(options) as running:
        yield running


@pytest.fixture(autouse=True)
def idle_afterwards(request: pytest.FixtureRequest) -> Iterator[None]:
    """Each test that used the module's app leaves it idle, so a test that fails mid-recording fails alone
    instead of handing its recording to the next test (the session is the module's, its tests run in any order)."""
    yield
    if "app" not in request.fixturenames:
        return
    app: App = request.getfixturevalue("app")
    _idle(app)
    if request.node.stash.get(FAILED, False) and "page" in request.fixturenames:
        # the module's page may be left mid-dialog or on another tab: the next test starts from a fresh load
        page = request.getfixturevalue("page")
        page.reload()
        button(page, "Start").wait_for()


def _idle(app: App) -> None:
    session = app.session
    status = session.status()
    if status.state == "idle":
        return
    me = status.controller or "test-teardown"  # the tab in control, or (none holds it) the teardown itself
    session.claim(me)
    if status.state in ("countdown", "recording"):
        session.stop(me)
    wait_for(lambda: session.status().state in ("idle", "review"), 60, what="the stopped recording's review")
    if session.status().state == "review":
        session.discard(me)
    wait_for(lambda: session.status().state == "idle", 60, what="the app back to idle")
    if me == "test-teardown":
        session.release(me)


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    with chromium() as context:
        yield context


@pytest.fixture(scope="module")
def page(app: App, browser: Any) -> Any:
    return open_app(browser, app.url)


def _text(page: Any, text: str | re.Pattern[str]) -> Any:
    return page.get_by_text(text).filter(visible=True).first


def choose(page: Any, current: str, option: str) -> None:
    """Pick `option` in the dropdown now showing `current` (viser's inputs carry no label to find them by)."""
    page.locator(f"input[value='{current}']").first.click()
    page.locator(f"[role=option][value='{option}']").click()


def away(page: Any, done: Callable[[], bool], timeout_s: float) -> None:
    """Leave the app until `done()` holds on the server, then open it again in the same tab."""
    url = page.url
    page.goto("about:blank")
    wait_for(done, timeout_s, what="the server's job to end while the page was away")
    page.goto(url)
    button(page, "Start").wait_for()


def test_record_an_episode_curate_convert_and_train_with_the_buttons(app: App, page: Any) -> None:
    """The whole loop in one story (its steps need each other, and the module's tests run in any order): an
    episode recorded with the buttons and kept, found in Curate, converted with a progress bar, then a tiny
    training run."""
    demos = app.data.root / "recordings" / "demos"
    before = set(demos.glob("*.mcap"))  # another test of the module may have kept one first
    _text(page, "Ready to record").wait_for()
    page.locator("img[src^='blob:']").first.wait_for()
    screenshot(page, "record-idle")
    button(page, "Start").click()
    _text(page, REC).wait_for()
    page.locator("audio[autoplay]").first.wait_for(state="attached")  # the start cue
    # long enough for the tiny trainer's windows (memory frames + a 9-frame future): 3 s of every camera
    wait_for(
        lambda: min(app.session.status().counts.get(v, 0) for v in ("front", "wrist", "tactile")) >= 90,
        120,
        what="90 frames of every camera",
    )
    screenshot(page, "record-recording")
    button(page, "Stop").click()
    _text(page, "Review the episode").wait_for()
    button(page, "Success").click()
    _text(page, "label: success").wait_for()
    screenshot(page, "record-review")
    button(page, "Keep").click()
    _text(page, "Ready to record").wait_for()
    episodes = sorted(set(demos.glob("*.mcap")) - before)
    assert len(episodes) == 1
    sidecar = read_sidecar(episodes[0])
    assert sidecar is not None and sidecar["outcome"]["success"] is True
    assert sidecar["episode"]["operator"] == "ada"

    page.get_by_role("tab", name="Curate").click()
    _text(page, f"{len(before) + 1} episodes").wait_for()
    _text(page, "✓ success").wait_for()
    screenshot(page, "curate-recordings")
    button(page, "Convert").click()
    _text(page, re.compile(r"^converting")).wait_for()
    screenshot(page, "curate-converting")
    # while the conversion runs the page goes away (software WebGL costs this 2-core machine more than a
    # core) and comes back to the truth: the job is the server's, not the page's
    away(
        page, lambda: all(j["state"] not in ("starting", "running") for j in app.curation.conversions()), 300
    )
    page.get_by_role("tab", name="Curate").click()
    _text(page, re.compile(r"^(done|failed|cancelled)")).wait_for()
    (job,) = app.curation.conversions()
    assert job["state"] == "done", job
    stats = app.curation.stats("datasets", "demos")
    assert stats["episodes"] >= 1 and stats["duration_s"] > 2.0
    # the dataset is a new source now; the reloaded page shows the first source (another test of the module may
    # have made a recording set that sorts before `demos`)
    choose(page, field(page, "Source").input_value(), "datasets/demos")
    _text(page, f"{stats['episodes']} episodes").wait_for()  # the dataset's statistics, not the recordings'
    assert page.locator("input[value='datasets/demos']").first.is_visible()
    screenshot(page, "curate-dataset")
    page.get_by_role("tab", name="Train").click()
    steps = page.locator("input[value='200']").first  # the Steps field (viser's inputs carry no label)
    steps.fill("12")
    page.keyboard.press("Tab")
    button(page, "Start training").click()
    _text(page, re.compile(r"step \d+/12")).wait_for(timeout=120_000)
    screenshot(page, "train-running")
    away(page, lambda: all(j.status != "running" for j in app.jobs.jobs()), 600)
    page.get_by_role("tab", name="Train").click()
    _text(page, re.compile(r"^finished · step 12/12")).wait_for()
    (run,) = app.jobs.jobs()
    assert run.status == "finished" and app.jobs.checkpoints(run.name)
    screenshot(page, "train-finished")
    page.get_by_role("tab", name="Record").click()


def test_a_second_tab_watches_and_a_reload_shows_the_recording(app: App, page: Any) -> None:
    page.get_by_role("tab", name="Record").click()
    # the second tab is a second browser: a background tab of the same one gets no animation frames
    with chromium() as other:
        watcher = open_app(other, app.url)
        _text(watcher, "Watching").wait_for()
        assert button(watcher, "Start").is_disabled()
        button(page, "Start").click()
        _text(watcher, REC).wait_for()  # the watcher sees the recording the other tab started
        page.reload()
        _text(page, REC).wait_for()  # the reloaded tab finds the recording still running ...
        status = app.session.status()
        assert status.state == "recording" and status.counts["front"] > 0  # ... which never stopped
        screenshot(watcher, "record-watcher")
    # (closed now: two pages rendering WebGL in software starve each other on this machine)
    # the reloaded tab is a new client: it holds control only if the old connection had closed when it came
    # up, otherwise it watches until the operator takes control
    take = button(page, "Take control")
    if take.is_visible():
        take.click()
    _text(page, "You have control").wait_for()
    button(page, "Stop").click()
    _text(page, "Review the episode").wait_for()
    button(page, "Discard").click()
    _text(page, "Ready to record").wait_for()
    assert app.session.status().state == "idle"


def test_the_app_does_not_import_torch() -> None:
    code = (
        "import sys, web.app, web.curate, web.train; print('torch' in sys.modules, 'lerobot' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["False", "False"]


def test_vtam_app_serves_on_loopback_and_prints_its_url(tmp_path: Path) -> None:
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "vtam", "app", "--port", str(port), "--data", str(tmp_path / "d")],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        assert proc.stdout is not None
        line = Lines(proc.stdout).first("running at", timeout_s=120)
        assert f"http://127.0.0.1:{port}" in line
        with socket.create_connection(("127.0.0.1", port), timeout=5):
            pass
        assert (tmp_path / "d" / "recordings").is_dir()
    finally:
        proc.terminate()
        proc.wait(timeout=90)
    assert proc.returncode == 0


def _refused(page: Any, problem: str, *, shot: str | None = None) -> None:
    """A red notification naming `problem` is on the page (then `shot` is taken); closing it makes room for
    the next one."""
    alert = page.get_by_role("alert").filter(has_text=problem).first
    alert.wait_for()
    assert "red" in (alert.get_attribute("style") or ""), alert.get_attribute("style")
    if shot is not None:
        screenshot(page, shot)
    page.evaluate(  # by hand: it may close by itself (after 6 s) before a click lands
        "text => document.querySelectorAll('[role=alert]').forEach("
        "a => a.innerText.includes(text) && a.querySelector('button')?.click())",
        problem,
    )


def _shows(input_: Any, value: str) -> None:
    expect(input_).to_have_value(value, timeout=60_000)  # the server's answer, through a loaded machine


def _around(root: Path) -> set[Path]:
    """The data root's siblings and what lies in it and in its areas: where a name with `..` would land."""
    areas = [root / area for area in AREAS]
    return {p for folder in (root.parent, root, *areas) for p in folder.iterdir()}


def test_typed_values_that_are_refused_leave_the_page_showing_what_is_in_force(
    app: App, page: Any, tmp_path: Path
) -> None:
    """Names that would leave the data root and numbers out of range, typed into the page (issues 5 and 8):
    each gets a red notification that names the problem, a Setup field shows the value in force again, and
    nothing changes in the session or on disk."""
    status = app.session.status()
    me, setup = status.controller, status.setup
    assert me is not None and status.state == "idle"
    demos = app.data.resolve("recordings", setup.recordings)
    stand_in_episode = None
    if not any(demos.glob("*.mcap")):  # an episode for Convert to refuse (the story test's, when it ran)
        app.session.start(me)
        wait_for(lambda: app.session.status().counts.get("front", 0) > 0, 60, what="a front frame")
        app.session.stop(me)
        stand_in_episode = app.session.keep(me)
    stand_in = app.data.area("datasets") / "typed"
    if not app.data.names("datasets"):  # Train lists every folder there and checks the run name first
        stand_in.mkdir()
    before, conversions, runs = _around(app.data.root), app.curation.conversions(), app.jobs.jobs()
    absolute = str(tmp_path / "abs")

    page.get_by_role("tab", name="Record").click()
    if not field(page, "Recording set").is_visible():
        page.get_by_text("Setup", exact=True).click()  # a folder closed by default
    recordings = field(page, "Recording set")
    for typed in ("../outside", absolute):
        recordings.click()
        page.keyboard.press("Control+A")
        recordings.press_sequentially(typed)  # key by key: the page sends every keystroke
        button(page, "Apply names").click()
        _refused(page, f"recording set {typed!r} is not allowed", shot="record-setup-refused")
        _shows(recordings, setup.recordings)
    task = field(page, "Task")
    task.fill("")
    button(page, "Apply names").click()
    _refused(page, "the task needs a name")
    _shows(task, setup.task)
    for label, typed, problem, shown in (
        ("Countdown (s)", "-5", "countdown must be between 0 and 60 seconds", "0"),
        ("Max length (s)", "0", "the maximum episode length must be between 1 s and 1 hour", "300"),
    ):
        number = field(page, label)
        number.fill(typed)  # a number is sent, and refused, as it is typed
        _refused(page, problem)
        _shows(number, shown)
    assert app.session.status().setup == setup

    page.get_by_role("tab", name="Curate").click()
    source = field(page, "Source")
    if source.input_value() != f"recordings/{setup.recordings}":
        choose(page, source.input_value(), f"recordings/{setup.recordings}")
    _text(page, re.compile(r"^[1-9]\d* episodes")).wait_for()
    dataset = field(page, "Dataset name")
    for typed in ("../outside", str(tmp_path / "dataset")):
        dataset.fill(typed)
        button(page, "Convert").click()
        _refused(page, f"dataset name {typed!r} is not allowed")
    assert app.curation.conversions() == conversions
    dataset.fill("demos")  # the name the story test converts into (the page keeps what was typed, to correct)

    page.get_by_role("tab", name="Train").click()
    run = field(page, "Run name")
    for typed in ("stage1/../../outside", "a/b"):
        run.fill(typed)
        button(page, "Start training").click()
        _refused(page, f"run name {typed!r} is not allowed", shot="train-run-name-refused")
    assert [j.name for j in app.jobs.jobs()] == [j.name for j in runs]
    run.fill("")  # back to the default (a name from the time), for the story test's run

    assert app.session.status().setup == setup
    assert _around(app.data.root) == before
    assert not (app.data.root / "outside").exists() and not (app.data.root.parent / "outside").exists()
    assert not any(tmp_path.iterdir())  # nothing at the absolute paths typed

    # a good name typed key by key takes effect whole when applied: one new recording set, not one per prefix
    page.get_by_role("tab", name="Record").click()
    recordings.click()
    page.keyboard.press("Control+A")
    recordings.press_sequentially("bench2")
    button(page, "Apply names").click()
    wait_for(lambda: app.session.status().setup.recordings == "bench2", 60, what="the recording set bench2")
    assert _around(app.data.root) - before == {app.data.area("recordings") / "bench2"}
    recordings.fill(setup.recordings)
    button(page, "Apply names").click()
    wait_for(lambda: app.session.status().setup == setup, 60, what="the recording set in force again")
    # the stand-ins go: the story test's Train view lists the datasets it made, and its Convert would take
    # this fraction-of-a-second episode too (and refuse it as too short)
    if stand_in.is_dir():
        stand_in.rmdir()
    if stand_in_episode is not None:
        delete(demos, stand_in_episode.name)  # to the trash, which Convert leaves alone
