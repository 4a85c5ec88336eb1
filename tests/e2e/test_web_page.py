"""The operator web page in real headless Chromium (Debian's, driven by Playwright) against a
real daemon (``mocapbench serve``) and an emulated station in a process of its own (OptiTrack
over NatNet, a Modbus TCP belt, 4x time scale, the short protocol).

One daemon for the module; the sessions run in order: a whole session from the page with a
reload while it records (the state comes back), Stop (the Escape key) in the middle of a stage
(the belt stops, the page says aborted), a session from a "remote" browser that has to paste
the token, then the results and comparison pages with their figures. Screenshots go to
``test-artifacts/web/`` (git-ignored).
"""

from __future__ import annotations

import os
import re
import shutil
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import pytest
from api_testing import (
    DaemonProcess,
    Station,
    belt_status,
    daemon_process,
    emulated_station,
    lab_profile,
    wait_for,
)

ARTIFACTS = Path(__file__).resolve().parents[2] / "test-artifacts" / "web"
CHROMIUM = os.environ.get("MOCAPBENCH_CHROMIUM") or shutil.which("chromium") or "/usr/bin/chromium"
#: what the probe found Chromium needs here: no sandbox as root, no calls home
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
GAP_SETTINGS = "stream_lost_s = 3.0"
SESSION_TIMEOUT_MS = 240_000  # a whole short session at 4x on a loaded machine, generously
STATE_TIMEOUT_MS = 90_000


def _need_browser() -> Any:
    reason = None
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        reason = "playwright is not installed (make install)"
    else:
        if not Path(CHROMIUM).is_file():
            reason = f"no Chromium at {CHROMIUM} (apt-get install chromium; make install does)"
    if reason is not None:
        if os.environ.get("CI"):
            pytest.fail(f"{reason}: CI must run the browser tests")
        pytest.skip(reason)
    return sync_playwright


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Station, DaemonProcess]]:
    tmp = tmp_path_factory.mktemp("web")
    with emulated_station("optitrack", "modbus-tcp") as station:
        # Chromium shares the two cores with the station and the daemon: on top of the room
        # the shared lab profile gives a loaded machine (step gaps, rate), the stream may
        # stall a little longer while the browser renders.
        lab = lab_profile(tmp, station, extra_session=GAP_SETTINGS)
        with daemon_process(lab, tmp) as daemon:
            yield station, daemon


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    sync_playwright = _need_browser()
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    with sync_playwright() as p:
        chromium = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield chromium
        chromium.close()


@pytest.fixture
def page(browser: Any) -> Iterator[Any]:
    context = browser.new_context(viewport={"width": 1100, "height": 900})
    page = context.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    yield page
    page.goto("about:blank")  # leaving the page hands the control lease back
    context.close()
    assert not errors, f"JavaScript errors on the page: {errors}"


def belt(station: Station) -> Any:
    """The emulated drive's state over its own protocol, from a thread of its own (Playwright's
    sync API keeps an event loop running in this one)."""
    with ThreadPoolExecutor(1) as pool:
        return pool.submit(belt_status, station.treadmill).result(timeout=30)


def shot(page: Any, name: str) -> None:
    page.screenshot(path=str(ARTIFACTS / f"{name}.png"), full_page=True)


def expect_state(page: Any, state: str, timeout_ms: int = STATE_TIMEOUT_MS) -> None:
    from playwright.sync_api import expect

    try:
        expect(page.locator("#state")).to_have_text(state, timeout=timeout_ms)
    except AssertionError as exc:
        journal = page.locator("#journal").inner_text()
        raise AssertionError(f"{exc}\njournal on the page:\n{journal}") from None


def fill_and_start(page: Any, subject: str, system: str | None = None) -> None:
    from playwright.sync_api import expect

    page.fill("#subject", subject)
    page.fill("#operator", "web tester")
    if system is not None:
        page.fill("#system", system)
    checklist = page.locator("#checklist li.ok")
    expect(checklist).to_have_count(8, timeout=30_000)  # every item green
    expect(page.locator("#start")).to_be_enabled(timeout=30_000)
    page.click("#start")


def until_ready(page: Any, attempts: int = 3) -> None:
    """Wait for READY. On a loaded machine the emulator can fall behind and catch up in a
    burst, so the daemon's own rate check may fail: the page must then say why and what to
    do, and the operator starts again (as in the lab)."""
    from playwright.sync_api import expect

    for attempt in range(attempts):
        expect(page.locator("#state")).to_have_text(
            re.compile("^(ready|aborted)$"), timeout=STATE_TIMEOUT_MS
        )
        if page.locator("#state").inner_text() == "ready":
            return
        failures = page.locator("#check-failures")
        expect(failures).to_be_visible()
        expect(failures).to_contain_text("What to do")
        shot(page, f"checks-failed-{attempt}")
        if "frame rate" not in failures.inner_text() or attempt == attempts - 1:
            raise AssertionError(f"checks failed: {failures.inner_text()}")
        expect(page.locator("#start")).to_be_enabled(timeout=60_000)
        failed = page.locator("#live-id").inner_text()
        page.click("#start")
        expect(page.locator("#live-id")).not_to_have_text(failed, timeout=30_000)
        expect(failures).to_be_hidden()


def confirm(page: Any) -> None:
    from playwright.sync_api import expect

    until_ready(page)
    expect(page.locator("#confirm-panel")).to_be_visible()
    expect(page.locator("#confirm")).to_be_disabled()  # not before the box is ticked
    page.check("#secured")
    expect(page.locator("#confirm")).to_be_enabled()
    page.click("#confirm")


def session_id(page: Any) -> int:
    return int(page.locator("#live-id").inner_text())


def test_a_whole_session_from_the_page_with_a_reload_while_recording(
    stack: tuple[Station, DaemonProcess], page: Any
) -> None:
    from playwright.sync_api import expect

    station, daemon = stack
    page.goto(daemon.url + "/")
    expect(page.locator("#stop")).to_be_disabled()  # no session: nothing to stop
    shot(page, "01-setup-checklist")
    fill_and_start(page, "S01")
    confirm(page)
    # the belt must not move before the confirmation; now it does
    expect_state(page, "recording")
    expect(page.locator("#stop")).to_be_enabled()
    wait_for(lambda: int(page.locator("#steps-counted").inner_text()) >= 3, 60, "steps")
    wait_for(lambda: int(page.get_attribute("#stick", "data-frames") or 0) > 10, 30, "skeleton")
    shot(page, "02-recording")
    sid = session_id(page)
    before = page.locator("#belt-target").inner_text()
    assert float(before) == pytest.approx(4.0)

    page.reload()  # the operator's tablet reloads (or reconnects) mid-stage
    expect(page.locator("#live")).to_be_visible()
    assert session_id(page) == sid
    expect(page.locator("#state")).to_have_text(
        re.compile("ramping|settling|recording"), timeout=10_000
    )
    expect(page.locator("#belt-target")).not_to_have_text("—", timeout=10_000)
    expect(page.locator("#journal li")).not_to_have_count(0)
    expect(page.locator("#setup")).to_be_hidden()
    shot(page, "03-after-reload")

    expect_state(page, "done", SESSION_TIMEOUT_MS)
    expect(page.locator("#results-link")).to_be_visible()
    expect(page.locator("#stop")).to_be_disabled()
    expect(page.locator("#setup")).to_be_visible()  # ready for the next session, once
    page.fill("#subject", "S09")  # (the reload emptied the form; the operator is remembered)
    expect(page.locator("#operator")).to_have_value("web tester")
    expect(page.locator("#start")).to_be_enabled(timeout=60_000)  # ... the results are stored
    expect(page.locator("#announce")).to_contain_text(f"Session {sid}")  # for screen readers
    shot(page, "04-done")
    assert belt(station).state.value == "stopped"


def test_stop_mid_stage_stops_the_belt_and_shows_aborted(
    stack: tuple[Station, DaemonProcess], page: Any
) -> None:
    import httpx
    from playwright.sync_api import expect

    station, daemon = stack
    page.goto(daemon.url + "/")
    fill_and_start(page, "S02")
    confirm(page)
    expect_state(page, "recording")
    wait_for(lambda: int(page.locator("#steps-counted").inner_text()) >= 2, 60, "steps")
    assert belt(station).actual_kmh > 3.0
    page.locator("body").press("Escape")  # the documented shortcut of the Stop button
    expect_state(page, "aborted")
    expect(page.locator("#state-reason")).to_contain_text("Stop on the web page")
    shot(page, "05-stopped")
    wait_for(
        lambda: belt(station).state.value == "stopped",
        30,
        "the belt to stop",
    )
    # the page shows the belt as the daemon reads it back, down to standing still
    expect(page.locator("#belt-state")).to_have_text("stopped", timeout=30_000)
    expect(page.locator("#belt-actual")).to_have_text("0.00", timeout=60_000)
    expect(page.locator('#checklist li[data-key="belt"]')).to_have_class("ok", timeout=60_000)
    sid = session_id(page)
    detail = httpx.get(f"{daemon.url}/api/v1/sessions/{sid}").json()
    assert detail["state"] == "aborted"
    assert "operator abort" in detail["journal"][-1]["reason"]


def test_a_remote_browser_pastes_the_token(
    stack: tuple[Station, DaemonProcess], browser: Any
) -> None:
    """The page as the daemon serves it to a non-loopback client (without the token meta),
    then a whole second session to compare with."""
    from playwright.sync_api import expect

    _, daemon = stack
    context = browser.new_context(viewport={"width": 820, "height": 1180})  # a tablet
    page = context.new_page()

    def as_remote(route: Any) -> None:
        response = route.fetch()
        body = response.text()
        assert daemon.token in body  # this browser is local; a remote one gets no token:
        stripped = "\n".join(
            line for line in body.splitlines() if 'name="mocapbench-token"' not in line
        )
        route.fulfill(response=response, body=stripped)

    page.route(daemon.url + "/", as_remote)
    page.goto(daemon.url + "/")
    expect(page.locator("#token-panel")).to_be_visible()
    shot(page, "06-remote-token-panel")
    page.fill("#token-input", "not-the-token")
    page.click("#token-form button")
    fill_and_start(page, "S01", system="OptiTrack-B")
    expect(page.locator("#start-why")).to_contain_text("could not start", timeout=10_000)
    expect(page.locator("#token-panel")).to_be_visible()  # refused: asked again
    page.fill("#token-input", daemon.token)
    page.click("#token-form button")
    expect(page.locator("#token-panel")).to_be_hidden()
    page.fill("#system", "OptiTrack-B")
    expect(page.locator("#start")).to_be_enabled(timeout=10_000)
    page.click("#start")
    confirm(page)
    expect_state(page, "done", SESSION_TIMEOUT_MS)
    shot(page, "07-remote-done-tablet")
    page.goto("about:blank")
    context.close()


def test_results_and_comparison_pages_with_figures(
    stack: tuple[Station, DaemonProcess], page: Any
) -> None:
    import httpx
    from playwright.sync_api import expect

    _, daemon = stack
    sessions = httpx.get(f"{daemon.url}/api/v1/sessions", params={"state": "done"}).json()
    assert len(sessions) >= 2, sessions
    first, second = sessions[0]["id"], sessions[-1]["id"]
    wait_for(
        lambda: httpx.get(f"{daemon.url}/api/v1/sessions/{second}").json()["score_sets"],
        60,
        "the scores of the last session",
    )

    every = httpx.get(f"{daemon.url}/api/v1/sessions").json()
    aborted = [s for s in every if s["state"] == "aborted"]  # the Stop (and failed checks)
    assert aborted and len(every) == len(sessions) + len(aborted)
    page.goto(f"{daemon.url}/sessions")
    expect(page.locator("#sessions tbody tr")).to_have_count(len(every))
    page.select_option("#f-state", "aborted")
    page.click("form.filters button[type=submit]")
    expect(page.locator("#sessions tbody tr")).to_have_count(len(aborted))
    expect(page.locator("#sessions tbody tr[data-state=done]")).to_have_count(0)
    shot(page, "08-history-filtered")

    page.goto(f"{daemon.url}/sessions/{first}")
    expect(page.locator("table.measures").first).to_contain_text("PCA efficiency")
    for name in ("pca", "entropy", "durations"):
        image = page.locator(f'img[src$="/figures/{name}.svg"]')
        image.scroll_into_view_if_needed()
        wait_for(
            lambda image=image: image.evaluate("i => i.complete && i.naturalWidth > 100"),
            120,
            f"the {name} figure",
        )
    expect(page.locator("#journal ~ .table-wrap")).to_contain_text("scored")
    with page.expect_download() as download:
        page.click("text=Download the report (HTML)")
    assert download.value.suggested_filename == f"mocapbench-session-{first:06d}.html"
    shot(page, "09-results")

    page.goto(f"{daemon.url}/sessions")
    page.check(f"#cmp-{first}")
    page.check(f"#cmp-{second}")
    page.click("text=Compare the ticked sessions")
    expect(page.locator("#ranking-table")).to_contain_text("OptiTrack", timeout=120_000)
    expect(page.locator("#ranking-table")).to_contain_text("OptiTrack-B")
    expect(page.locator("#selectivity-table tbody tr")).not_to_have_count(0)
    # the paper's selectivity (2 systems x 4 measures) and who beats whom (2 ordered pairs x 4)
    expect(page.locator("#selectivity-paper-table tbody tr")).to_have_count(8)
    expect(page.locator("#superiority-table tbody tr")).to_have_count(8)
    pca = page.locator("table.measures tbody tr").first.locator("td").first
    expect(pca).to_have_text(re.compile(r"^\d+\.\d\d \[\d+\.\d\d, \d+\.\d\d\]$"))
    for figure in page.locator("figure img").all():  # ours, and Fig. 1 of each session
        figure.scroll_into_view_if_needed()
        wait_for(
            lambda figure=figure: figure.evaluate("i => i.complete && i.naturalWidth > 100"),
            120,
            "a figure",
        )
    assert page.locator("figure img").count() == 3
    shot(page, "10-compare")


def test_the_why_is_nothing_arriving_panel_diagnoses_the_station(
    stack: tuple[Station, DaemonProcess], page: Any
) -> None:
    """The emulated station streams: the panel's network steps and its stream are green."""
    from playwright.sync_api import expect

    _, daemon = stack
    page.goto(daemon.url + "/")
    page.click("#diagnosis-panel summary")
    page.click("#diagnose")
    expect(page.locator('#diagnosis li[data-key="hello"]')).to_have_class("ok", timeout=30_000)
    expect(page.locator('#diagnosis li[data-key="stream"]')).to_have_class("ok", timeout=30_000)
    expect(page.locator("#diagnosis li.bad")).to_have_count(0)
    expect(page.locator("#diagnosis-state")).to_have_text("every step is green")
