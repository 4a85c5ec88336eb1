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
from recorded_session import walked_recording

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


def test_results_page_shows_table_1_measured_from_the_frames_recording(
    app: FastAPI, daemon: Daemon
) -> None:
    without = stored_session(daemon.db, "ART", "S02", (0.987, 0.986))
    assert "No timing table stored" in client(app).get(f"/sessions/{without}").text
    session = stored_session(daemon.db, "Vicon", "S01", (0.987, 0.986))
    timing = {
        "frames": 1000, "duration_s": 10.0, "clock": "frame_number", "nominal_rate_hz": 100.0,
        "source_period_s": 0.01, "drift_ppm": 12.5, "residual_mad_ms": 0.01,
        "residual_max_ms": 0.05, "segments": [], "jumps": 0, "resets": 0,
        "transport_jitter": None, "latency": None, "latency_floor_ms": None,
        "latency_note": "no common epoch", "inter_arrival": None, "frames_per_wakeup_mean": 1.0,
        "frames_per_wakeup_max": 1, "frames_in_bursts": 0.0, "measured_rate_hz": 100.00125,
        "delivered_rate_hz": 100.0, "dropped": 3, "duplicated": 0, "out_of_order": 0,
        "longest_gap_s": 0.04, "longest_gap_frames": 3, "notes": [],
    }  # fmt: skip
    row = daemon.db.add_recording(session, path="/data/frames.mcf", format="mcf")
    daemon.db.finish_recording(
        row, sha256="0" * 64, bytes=1, frames=1000, health={"frames": 1000, "timing": timing}
    )
    page = client(app).get(f"/sessions/{session}").text
    section = page.split('<h2 id="timing">Table 1 (measured)</h2>')[1].split("<h2")[0]
    assert '<th scope="row">drift (source vs host monotonic)</th><td>+12.50 ppm</td>' in section
    assert "3 / 0 / 0" in section  # dropped / duplicated / out of order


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
    # sets stored without a document (as before revision 0004) and without a recording to
    # score again: a clear 409
    second = stored_session(daemon.db, "OptiTrack", "S01", (0.981, 0.98))
    response = client(app).get("/compare", params={"sessions": [first, second]})
    assert response.status_code == 409
    assert "cannot be scored again as it predates stored documents" in response.text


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


def _cells(page: str, row_marker: str) -> list[str]:
    row = page.split(row_marker)[1].split("</tr>")[0]
    return re.findall(r"<td>([^<]*)</td>", row)


def test_results_and_compare_pages_show_intervals_and_the_comparison_statistics(
    app: FastAPI, daemon: Daemon, tmp_path: Path
) -> None:
    """Two recorded systems, scored by salvage: the results page shows each stored measure
    with its stored interval; the compare page shows the paper's selectivity, the
    superiority of each pair and the intervals, as the API's comparison JSON has them."""
    from mocapbench.daemon.salvage import salvage_recording
    from mocapbench.daemon.web.data import fmt

    ids = {}
    for system, profile in (("ART", "art"), ("Captury", "captury")):
        folder = walked_recording(tmp_path / "sessions" / system, system, profile)
        ids[system] = salvage_recording(daemon.db, folder).session_id
    http = client(app)
    detail = http.get(f"/api/v1/sessions/{ids['ART']}").json()
    stored = {
        (s["measure"], s["side"]): s
        for s in detail["score_sets"][-1]["scores"]
        if s["stage_id"] is None
    }
    pca = stored[("pca_efficiency", "left")]
    assert pca["low"] < pca["value"] < pca["high"]
    page = http.get(f"/sessions/{ids['ART']}").text
    pooled = page.split("<caption>all stages (pooled)</caption>")[1].split("</table>")[0]
    left = _cells(pooled, 'data-measure="pca_efficiency">')[0]
    assert (
        left == f"{fmt(pca['value'], 'pct')} [{fmt(pca['low'], 'pct')}, {fmt(pca['high'], 'pct')}]"
    )

    sessions = [ids["ART"], ids["Captury"]]
    comparison = http.get("/api/v1/results/compare", params={"sessions": sessions}).json()
    page = http.get("/compare", params={"sessions": sessions}).text
    for measure in ("pca_efficiency", "entropy_bits"):
        for system in ("ART", "Captury"):
            paper = comparison["selectivity_paper"][measure][system]
            cells = _cells(page, f'data-measure="{measure}" data-system="{system}">')
            low, high = paper["ratio_interval"]
            assert cells[0] == system and cells[1] == paper["closest"]
            assert cells[4] == f"{fmt(paper['ratio'])} [{fmt(low)}, {fmt(high)}]"
            assert cells[6] == ("yes" if paper["selective"] else "no")
        pair = comparison["superiority"][measure]["ART"]["Captury"]
        cells = _cells(page, f'data-measure="{measure}" data-a="ART" data-b="Captury">')
        assert cells[2] == fmt(pair["probability"])
        low, high = pair["difference_interval"]
        assert cells[3] == f"{fmt(pair['difference'])} [{fmt(low)}, {fmt(high)}]"
    assert "Pair statistic (ours)" in page and "Selectivity (the paper's statistic)" in page
    # Table 1 side by side: these recordings were written without receive times, which it says
    timing = page.split('<h2 id="timing">Table 1 (measured)</h2>')[1].split("<h2")[0]
    for system in ("ART", "Captury"):
        assert f'<th scope="col">{system} (session {ids[system]})</th>' in timing
    assert timing.count("the host receive times do not advance") == 2
    # the figure's error bars: one per bar, left and right, both measures, both systems
    figure = http.get("/compare/figure.svg", params={"sessions": sessions}).text
    assert figure.count('id="LineCollection_') >= 4


def test_the_report_reads_the_stored_set_and_verify_says_whether_it_reproduces_it(
    app: FastAPI, daemon: Daemon, tmp_path: Path
) -> None:
    """By default the report reads the newest stored set; ``verify`` scores the recording
    again and says whether that reproduces the set, naming each measure that does not (here:
    a set stored with another value, and without a document, so read by scoring again)."""
    from mocapbench.daemon.salvage import salvage_recording
    from mocapbench.daemon.stored_scores import PREDATES_DOCUMENTS

    folder = walked_recording(tmp_path / "sessions" / "one", "ART", "art")
    salvaged = salvage_recording(daemon.db, folder)
    http = client(app)
    url = f"/api/v1/sessions/{salvaged.session_id}/report"
    assert f"read from stored score set {salvaged.score_set} (salvage)" in http.get(url).text
    report = http.get(url, params={"verify": True}).text
    assert f"reproduces stored score set {salvaged.score_set} (salvage)" in report
    stored = http.get(f"/api/v1/sessions/{salvaged.session_id}").json()["score_sets"][-1]
    parameters = stored["scores"][0]["parameters"]
    pooled = [s for s in stored["scores"] if s["stage_id"] is None and s["measure"] != "steps"]
    rows = [
        ScoreRow(s["measure"], s["side"], s["value"], None, parameters, "0.1.0")
        for s in pooled
        if (s["measure"], s["side"]) != ("pca_efficiency", "left")
    ]
    rows.append(ScoreRow("pca_efficiency", "left", 0.5, None, parameters, "0.1.0"))
    other = daemon.db.add_scores(salvaged.session_id, rows, origin="rescore", parameters=parameters)
    assert PREDATES_DOCUMENTS in http.get(url).text
    report = http.get(url, params={"verify": True}).text
    assert (
        f"differs from stored score set {other} (rescore): pca_efficiency left: stored 0.5,"
        in report
    )
    assert "entropy_bits" not in report.split("differs from stored score set")[1].split("</td>")[0]
    picked = http.get(url, params={"score_set": salvaged.score_set}).text
    assert f"read from stored score set {salvaged.score_set} (salvage)" in picked


def test_step_durations_group_the_measured_speeds_by_their_stage() -> None:
    from mocapbench.daemon.web.data import step_durations

    stages = [{"id": 1, "speed_kmh": 4.0}, {"id": 2, "speed_kmh": 6.0}]
    steps = [
        {"stage_id": 1, "side": "left", "start_s": 0.0, "stop_s": 0.5, "belt_kmh": 3.97},
        {"stage_id": 1, "side": "left", "start_s": 0.5, "stop_s": 1.1, "belt_kmh": 4.02},
        {"stage_id": 2, "side": "left", "start_s": 9.0, "stop_s": 9.4, "belt_kmh": 6.01},
    ]
    rows = step_durations(steps, stages)
    assert [(r["speed_kmh"], r["side"], r["n"], r["mean"]) for r in rows] == [
        ("4", "left", 2, "0.550"),
        ("6", "left", 1, "0.400"),
    ]
