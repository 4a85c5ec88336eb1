"""The pages in process, through the real API (create_app over a real Daemon and SQLite): what
each page shows from stored sessions, the token only for a loopback client, the static files,
and clear errors. The source points at a port nobody serves; the treadmill is ``sim``."""

from __future__ import annotations

import re
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient

from mocapbench.daemon.api import Daemon, create_app
from mocapbench.daemon.emulated import free_port
from mocapbench.daemon.settings import Settings, SourceSettings, StorageSettings, TreadmillSettings
from mocapbench.daemon.storage import Database, MocapSystemInfo, ScoreRow, StepRow
from mocapbench.daemon.web import web_router

TOKEN = "a-web-test-token-of-enough-length"
LOOPBACK = ("127.0.0.1", 50123)
REMOTE = ("192.0.2.44", 50123)  # TEST-NET-1: never a real host
PARAMS = {"n_components": 10, "entropy_reading": "pooled-joint-mm"}


def settings_for(tmp_path: Path) -> Settings:
    return Settings(
        data_dir=tmp_path / "data",
        storage=StorageSettings(url=f"sqlite:///{tmp_path / 'web.db'}"),
        source=SourceSettings(
            name="natnet", options={"server": "127.0.0.1", "command_port": free_port()}
        ),
        treadmill=TreadmillSettings(driver="sim"),
    )


def stored_session(
    db: Database, system: str, subject: str, pca: tuple[float, float], state: str = "done"
) -> int:
    """A finished session as the runner leaves it: stages, steps, journal, a score set."""
    station = db.ensure_station("station-1", "host")
    system_id = db.ensure_mocap_system(MocapSystemInfo(name=system, vendor="v", cameras=8))
    session = db.create_session(
        station_id=station,
        system_id=system_id,
        subject_id=db.ensure_subject(subject),
        operator="op",
        protocol={"name": "short", "stages": [{"name": "4kmh", "speed_kmh": 4.0, "steps": 4}]},
        config={"session": {"time_scale": 4.0}, "station": {"name": "station-1"}},
        software_version="0.1.0",
    )
    stage = db.add_stage(session, 0, "4kmh", 4.0, 4, 1)
    db.update_stage(stage, steps_recorded=4, belt_kmh_mean=4.01, state="completed")
    db.add_steps(
        session,
        stage,
        [
            StepRow("left", 0, 60, 0.0, 0.5, 4.0),
            StepRow("right", 60, 126, 0.5, 1.05, 4.0),
            StepRow("left", 126, 186, 1.05, 1.55, 4.0),
            StepRow("right", 186, 250, 1.55, 2.08, 4.0),
        ],
    )
    at = datetime.now(UTC)
    for i, (source, target, reason) in enumerate(
        [("idle", "checking", "session started"), ("checking", "ready", "checks passed")]
    ):
        db.add_journal(
            session,
            at=at + timedelta(seconds=i),
            source=source,
            target=target,
            reason=reason,
            stage=None,
        )
    rows = [
        ScoreRow("pca_efficiency", "left", pca[0], None, PARAMS, "0.1.0"),
        ScoreRow("pca_efficiency", "right", pca[1], None, PARAMS, "0.1.0"),
        ScoreRow("pca_efficiency", "mean", sum(pca) / 2, None, PARAMS, "0.1.0"),
        ScoreRow("entropy_bits", "left", 15.3, None, PARAMS, "0.1.0"),
        ScoreRow("entropy_bits", "right", 15.4, None, PARAMS, "0.1.0"),
        ScoreRow("steps", "left", 2.0, None, PARAMS, "0.1.0"),
        ScoreRow("pca_efficiency", "left", 0.97, stage, PARAMS, "0.1.0"),
    ]
    db.add_scores(session, rows, origin="live", parameters=PARAMS)
    db.set_session_state(session, state, ended=True)
    return session


@pytest.fixture
def daemon(tmp_path: Path) -> Iterator[Daemon]:
    settings = settings_for(tmp_path)
    db = Database.from_url(settings.storage.url)
    db.upgrade()
    yield Daemon(settings, db, token=TOKEN, source_retry_s=0.5)
    db.close()


@pytest.fixture
def app(daemon: Daemon) -> FastAPI:
    return create_app(daemon, manage=False)


def client(app: FastAPI, address: tuple[str, int] = LOOPBACK) -> TestClient:
    return TestClient(app, client=address, base_url="http://localhost")


def test_the_token_is_in_the_page_for_loopback_only(app: FastAPI) -> None:
    local = client(app).get("/")
    assert local.status_code == 200
    assert f'<meta name="mocapbench-token" content="{TOKEN}">' in local.text
    assert local.headers["cache-control"] == "no-store"
    remote = client(app, REMOTE).get("/")
    assert remote.status_code == 200
    assert TOKEN not in remote.text and "mocapbench-token" not in remote.text
    assert 'id="token-panel"' in remote.text  # where a remote operator pastes it
    for page in ("/sessions", "/compare"):
        assert TOKEN not in client(app, REMOTE).get(page).text
        assert TOKEN in client(app).get(page).text


def test_the_token_can_be_given_to_the_router() -> None:
    app = FastAPI()
    app.include_router(web_router(token=lambda: "from-a-function"))
    page = TestClient(app, client=("::1", 1)).get("/static/app.css")
    assert page.status_code == 200  # no API needed for static files
    assert "--bad" in page.text


def test_guided_page_lists_protocols_profiles_and_a_stop_button(app: FastAPI) -> None:
    text = client(app).get("/").text
    assert re.search(r'<option value="short"[^>]*>short —', text)
    assert re.search(r'<option value="paper" selected', text)  # the station's protocol
    for profile in ("optitrack-modbus", "vicon-trackmaster", "art-canopen", "captury-sim"):
        assert f'value="{profile}"' in text
    assert 'id="stop"' in text and 'aria-keyshortcuts="Escape Space"' in text
    assert 'aria-live="assertive"' in text and "<kbd>Esc</kbd>" in text
    assert 'for="subject"' in text and 'for="operator"' in text and 'for="secured"' in text
    assert '<script type="application/json" id="initial">' in text


def test_preflight_json_from_the_api(app: FastAPI) -> None:
    answer = client(app).get("/web/preflight").json()
    items = {i["key"]: i for i in answer["items"]}
    assert answer["all_green"] is False and "stream" in answer["blocking"]
    assert items["stream"]["ok"] is False and items["stream"]["fix"]
    # not started (manage=False): the treadmill has not been connected
    assert items["treadmill"]["ok"] is False and answer["treadmill"]["driver"] == "sim"


def test_history_filters_and_links(app: FastAPI, daemon: Daemon) -> None:
    first = stored_session(daemon.db, "Vicon", "S01", (0.987, 0.986))
    second = stored_session(daemon.db, "OptiTrack", "S01", (0.981, 0.98))
    third = stored_session(daemon.db, "OptiTrack", "S02", (0.97, 0.96), state="aborted")
    page = client(app).get("/sessions").text
    rows = re.findall(r'<a href="/sessions/(\d+)">', page)
    assert rows == [str(third), str(second), str(first)]  # newest first
    assert f'href="/api/v1/sessions/{first}/report"' in page
    assert f'value="{third}" id="cmp-{third}" disabled' in page  # not scored: not comparable
    only = client(app).get("/sessions", params={"system": "OptiTrack", "state": "done"}).text
    assert re.findall(r'<a href="/sessions/(\d+)">', only) == [str(second)]
    assert "<option selected>OptiTrack</option>" in only
    tomorrow = (datetime.now(UTC) + timedelta(days=1)).date().isoformat()
    none = client(app).get("/sessions", params={"since": tomorrow}).text
    assert "No session matches." in none
    bad = client(app).get("/sessions", params={"since": "not-a-date"})
    assert bad.status_code == 422 and "since" in bad.text


def test_results_page_shows_measures_durations_health_and_journal(
    app: FastAPI, daemon: Daemon
) -> None:
    session = stored_session(daemon.db, "Vicon", "S01", (0.987, 0.986))
    page = client(app).get(f"/sessions/{session}").text
    assert "Session 1: Vicon, subject S01" in page
    pooled = page.split("<caption>all stages (pooled)</caption>")[1].split("</table>")[0]
    assert re.search(
        r'data-measure="pca_efficiency"><th scope="row">PCA efficiency \(%\)</th>'
        r"<td>98.70</td><td>98.60</td><td>98.65</td>",
        pooled,
    )
    assert "<caption>4kmh</caption>" in page  # the per-stage table
    for figure in ("pca", "entropy", "durations"):
        assert f'src="/api/v1/sessions/{session}/figures/{figure}.svg" alt="' in page
    assert f'href="/api/v1/sessions/{session}/report" download' in page
    # step durations per speed and side: 0.5 and 0.5 s left, 0.55 and 0.53 s right
    assert "<td>4</td><td>left</td><td>2</td><td>0.500</td>" in page
    assert "<td>4</td><td>right</td><td>2</td><td>0.540</td>" in page
    assert "checks passed" in page and "entropy_reading" in page and "cameras" in page


def test_results_page_sets_live_and_post_processed_side_by_side(
    app: FastAPI, daemon: Daemon
) -> None:
    session = stored_session(daemon.db, "Vicon", "S01", (0.90, 0.88))
    post = [
        ScoreRow("pca_efficiency", "left", 0.95, None, PARAMS, "0.1.0"),
        ScoreRow("pca_efficiency", "right", 0.94, None, PARAMS, "0.1.0"),
    ]
    daemon.db.add_scores(session, post, origin="post-processed", parameters=PARAMS)
    page = client(app).get(f"/sessions/{session}").text
    table = page.split('<table class="data side-by-side">')[1].split("</table>")[0]
    row = table.split('data-measure="pca_efficiency" data-side="left"')[1].split("</tr>")[0]
    assert "<td>0.9000</td>" in row and "<td>0.9500</td>" in row and "<td>+0.0500</td>" in row
    # a session with live scores only has no such table
    alone = stored_session(daemon.db, "Vicon", "S02", (0.90, 0.88))
    assert "side-by-side" not in client(app).get(f"/sessions/{alone}").text


def test_results_of_an_unknown_session_is_a_404_page(app: FastAPI) -> None:
    response = client(app).get("/sessions/999")
    assert response.status_code == 404
    assert "Not found" in response.text and "999" in response.text


def test_compare_page_lists_candidates_and_names_errors(app: FastAPI, daemon: Daemon) -> None:
    first = stored_session(daemon.db, "Vicon", "S01", (0.987, 0.986))
    page = client(app).get("/compare").text
    assert f'id="c-{first}"' in page
    # stored scores without recordings cannot be rescored for the ranking: a clear 409
    second = stored_session(daemon.db, "OptiTrack", "S01", (0.981, 0.98))
    response = client(app).get("/compare", params={"sessions": [first, second]})
    assert response.status_code == 409 and "cannot be scored" in response.text


def test_comparison_figure_from_stored_measures(app: FastAPI, daemon: Daemon) -> None:
    first = stored_session(daemon.db, "Vicon", "S01", (0.987, 0.986))
    second = stored_session(daemon.db, "Vicon", "S02", (0.981, 0.98))
    response = client(app).get("/compare/figure.svg", params={"sessions": [first, second]})
    assert response.status_code == 200 and response.headers["content-type"] == "image/svg+xml"
    assert response.text.startswith("<svg") and "PCA efficiency" in response.text
    assert f"Vicon (session {second})" in response.text  # two sessions of one system told apart
    missing = client(app).get("/compare/figure.svg", params={"sessions": [77]})
    assert missing.status_code == 404


def test_static_files_and_no_path_escape(app: FastAPI) -> None:
    for name in ("common.js", "session.js", "app.css"):
        assert client(app).get(f"/static/{name}").status_code == 200
    assert client(app).get("/static/..%2Frouter.py").status_code == 404
    assert client(app).get("/static/nothing.js").status_code == 404


def test_a_lab_can_bring_its_own_templates(tmp_path: Path, daemon: Daemon) -> None:
    own = tmp_path / "templates"
    own.mkdir()
    (own / "history.html").write_text("our own history: {{ sessions | length }}", encoding="utf-8")
    custom = FastAPI()
    custom.include_router(web_router(own))
    custom.mount("/", create_app(daemon, manage=False))  # the API (and the shipped pages)
    assert TestClient(custom, client=LOOPBACK).get("/sessions").text == "our own history: 0"
