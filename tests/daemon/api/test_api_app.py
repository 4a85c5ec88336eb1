"""The API in process (starlette's TestClient runs the app's lifespan, so the daemon starts
and stops as under ``mocapbench serve``): open reads, the token on every mutating endpoint,
the control lease, validation, one active session. The source points at a port nobody
serves (the hub keeps retrying, as with a mocap PC that is off); the treadmill is ``sim``.

Every test runs twice: over the Daemon itself, and as ``mocapbench serve`` splits it — the
Daemon and its StationServer on a loop of their own (a thread in place of the station
process), the app over a RemoteStation reaching it through the real loopback ZeroMQ link."""

from __future__ import annotations

import sqlite3
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from link_testing import LinkedStation

from mocapbench.daemon.api import Daemon, create_app
from mocapbench.daemon.api.state import StationView
from mocapbench.daemon.emulated import free_port
from mocapbench.daemon.settings import (
    Settings,
    SourceSettings,
    StorageSettings,
    TreadmillSettings,
)
from mocapbench.daemon.storage import Database

TOKEN = "a-test-token-of-enough-length"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
#: every endpoint that changes something: (method, path, JSON body)
MUTATING = [
    ("POST", "/api/v1/control", {"client": "x"}),
    ("POST", "/api/v1/control/renew", None),
    ("DELETE", "/api/v1/control", None),
    ("POST", "/api/v1/sessions", {"subject": "S01", "operator": "o"}),
    ("POST", "/api/v1/sessions/1/start", None),
    ("POST", "/api/v1/sessions/1/confirm", None),
    ("POST", "/api/v1/sessions/1/pause", None),
    ("POST", "/api/v1/sessions/1/resume", None),
    ("POST", "/api/v1/sessions/1/abort", {"reason": "test"}),
]


def station_settings(tmp_path: Path) -> Settings:
    return Settings(
        data_dir=tmp_path / "data",
        storage=StorageSettings(url=f"sqlite:///{tmp_path / 'api.db'}"),
        source=SourceSettings(
            name="natnet", options={"server": "127.0.0.1", "command_port": free_port()}
        ),
        treadmill=TreadmillSettings(driver="sim"),
    )


@pytest.fixture(params=["one process", "linked"])
def station(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[StationView]:
    """What the app runs over: the Daemon, or a RemoteStation linked to one."""
    settings = station_settings(tmp_path)
    db = Database.from_url(settings.storage.url)
    db.upgrade()
    daemon = Daemon(settings, db, token=TOKEN, lease_s=30.0, source_retry_s=0.2)
    if request.param == "one process":
        yield daemon
    else:
        linked = LinkedStation(daemon)
        remote = linked.start()
        yield remote
        linked.stop()
        remote.db.close()
    db.close()


@pytest.fixture
def client(station: StationView) -> Iterator[TestClient]:
    with TestClient(create_app(station), base_url="http://127.0.0.1:8765") as test_client:
        yield test_client


def take_control(client: TestClient, name: str = "tester") -> dict[str, str]:
    response = client.post("/api/v1/control", json={"client": name}, headers=AUTH)
    assert response.status_code == 200, response.text
    return {**AUTH, "X-Control-Lease": response.json()["lease"]}


def test_read_only_endpoints_are_open(client: TestClient) -> None:
    health = client.get("/api/v1/health").json()
    assert health["status"] == "ok" and health["session"] is None
    sources = client.get("/api/v1/sources").json()
    assert [s["name"] for s in sources] == ["natnet"] and sources[0]["connected"] is False
    treadmill = client.get("/api/v1/treadmill").json()
    assert treadmill["driver"] == "sim" and treadmill["connected"] is True
    assert treadmill["state"] == "stopped" and treadmill["controller"] is None  # not started
    names = [p["name"] for p in client.get("/api/v1/protocols").json()]
    assert {"paper", "short"} <= set(names)
    short = client.get("/api/v1/protocols/short").json()
    assert [s["steps"] for s in short["stages"]] == [20, 20]
    assert client.get("/api/v1/sessions").json() == []
    assert client.get("/api/v1/control").json() == {"controller": None, "expires_s": 0.0}
    schema = client.get("/api/v1/openapi.json").json()
    assert "/api/v1/sessions/{session_id}/confirm" in schema["paths"]
    assert client.get("/api/v1/docs").status_code == 200


@pytest.mark.parametrize(("method", "path", "body"), MUTATING)
def test_every_mutating_endpoint_needs_the_token(
    client: TestClient, method: str, path: str, body: object
) -> None:
    missing = client.request(method, path, json=body)
    assert missing.status_code == 401
    assert missing.headers["WWW-Authenticate"] == "Bearer"
    assert "Bearer" in missing.json()["detail"]
    wrong = client.request(method, path, json=body, headers={"Authorization": "Bearer nope"})
    assert wrong.status_code == 403 and wrong.json() == {"detail": "wrong token"}
    basic = client.request(method, path, json=body, headers={"Authorization": "Basic eDp5"})
    assert basic.status_code == 401


def test_one_controlling_client_and_its_lease(client: TestClient, station: StationView) -> None:
    station.control.duration_s = 0.5  # lapses quickly here
    first = take_control(client, "first")
    refused = client.post("/api/v1/control", json={"client": "second"}, headers=AUTH)
    assert refused.status_code == 409 and "'first'" in refused.json()["detail"]
    assert client.get("/api/v1/treadmill").json()["controller"] == "first"
    # the token alone does not make a controller
    no_lease = client.post(
        "/api/v1/sessions", json={"subject": "S1", "operator": "o"}, headers=AUTH
    )
    assert no_lease.status_code == 409 and "X-Control-Lease" in no_lease.json()["detail"]
    forged = {**AUTH, "X-Control-Lease": "not-the-lease"}
    assert client.post("/api/v1/control/renew", headers=forged).status_code == 409
    renewed = client.post("/api/v1/control/renew", headers=first)
    assert renewed.status_code == 200 and renewed.json()["client"] == "first"
    # a lease that is not renewed lapses; then another client can take control
    time.sleep(station.control.duration_s + 0.3)
    second = take_control(client, "second")
    assert client.post("/api/v1/control/renew", headers=first).status_code == 409
    assert client.delete("/api/v1/control", headers=second).status_code == 204
    assert client.get("/api/v1/control").json()["controller"] is None


def test_invalid_input_gets_a_clear_4xx(client: TestClient) -> None:
    lease = take_control(client)

    def create(body: object) -> dict[str, object]:
        response = client.post("/api/v1/sessions", json=body, headers=lease)
        assert response.status_code == 422, response.text
        detail = response.json()["detail"]
        assert isinstance(detail, str)
        return {"detail": detail}

    assert "body.subject: Field required" in str(create({"operator": "o"})["detail"])
    assert "Extra inputs" in str(create({"subject": "S", "operator": "o", "belt_kmh": 9})["detail"])
    assert "pattern" in str(create({"subject": "S\x00", "operator": "o"})["detail"])
    unknown = create({"subject": "S", "operator": "o", "protocol": "../../etc/passwd"})
    assert "no protocol" in str(unknown["detail"]) and "short" in str(unknown["detail"])
    assert client.get("/api/v1/sessions/0").status_code == 422
    missing = client.get("/api/v1/sessions/99")
    assert missing.status_code == 404 and missing.json() == {"detail": "no session 99"}
    assert client.get("/api/v1/sessions/99/report").status_code == 404
    assert client.get("/api/v1/sessions/1/figures/nope.svg").status_code == 404
    assert client.get("/api/v1/results/compare?sessions=1").status_code == 422
    assert client.get("/api/v1/events/stream?kinds=nope").status_code == 400


def test_one_active_session_at_a_time(client: TestClient) -> None:
    lease = take_control(client)
    body = {"subject": "S01", "operator": "op", "system": "Renamed", "protocol": "short"}
    created = client.post("/api/v1/sessions", json=body, headers=lease)
    assert created.status_code == 201 and created.json()["state"] == "idle"
    session = created.json()["id"]
    assert client.get("/api/v1/health").json()["session"] == session
    again = client.post("/api/v1/sessions", json=body, headers=lease)
    assert again.status_code == 409 and f"session {session} is active" in again.json()["detail"]
    detail = client.get(f"/api/v1/sessions/{session}").json()
    assert detail["system"] == "Renamed" and detail["protocol"]["name"] == "short"
    assert detail["active"] is True and detail["live"] is None  # created, not started
    # confirm before start: refused with the reason
    early = client.post(f"/api/v1/sessions/{session}/confirm", headers=lease)
    assert early.status_code == 409 and "not started" in early.json()["detail"]
    # abort needs the token only: any authorised client can stop the station
    aborted = client.post(f"/api/v1/sessions/{session}/abort", json={"reason": "x"}, headers=AUTH)
    assert aborted.status_code == 200 and aborted.json()["state"] == "aborted"
    journal = client.get(f"/api/v1/sessions/{session}/journal").json()
    assert journal[-1]["target"] == "aborted" and journal[-1]["reason"].endswith(": x")
    assert client.get(f"/api/v1/sessions/{session}").json()["state"] == "aborted"
    late = client.post(f"/api/v1/sessions/{session}/start", headers=lease)
    assert late.status_code == 409 and "not active (state aborted)" in late.json()["detail"]
    assert client.post("/api/v1/sessions", json=body, headers=lease).status_code == 201
    listed = client.get("/api/v1/sessions", params={"state": "aborted"}).json()
    assert [s["id"] for s in listed] == [session]
    future = client.get("/api/v1/sessions", params={"since": "2999-01-01T00:00:00"}).json()
    assert future == []


def test_a_session_without_a_stream_fails_its_checks_and_the_belt_never_starts(
    client: TestClient,
) -> None:
    lease = take_control(client)
    created = client.post("/api/v1/sessions", json={"subject": "S", "operator": "o"}, headers=lease)
    session = created.json()["id"]
    started = client.post(f"/api/v1/sessions/{session}/start", headers=lease)
    assert started.status_code == 200 and started.json()["state"] == "checking"
    deadline = time.monotonic() + 30
    while client.get(f"/api/v1/sessions/{session}").json()["active"]:
        assert time.monotonic() < deadline
        time.sleep(0.1)
    detail = client.get(f"/api/v1/sessions/{session}").json()
    assert detail["state"] == "aborted"
    assert "no stream" in detail["journal"][-1]["reason"]
    assert client.get("/api/v1/treadmill").json()["state"] == "stopped"


def test_a_new_session_right_after_the_last_one_ended_waits_for_its_results(
    tmp_path: Path,
) -> None:
    """An ended session (its engine aborted or done) still closes its recording and writes its
    results; a client that asks for the next session meanwhile gets it once they are written,
    not a 409 naming a session that reads as over. The writes are held back by another
    connection's lock on the SQLite file (a busy database), taken before the abort and
    released 2 s later."""
    settings = station_settings(tmp_path)
    db = Database.from_url(settings.storage.url)
    db.upgrade()
    daemon = Daemon(settings, db, token=TOKEN, lease_s=30.0, source_retry_s=0.2)
    locker = sqlite3.connect(
        tmp_path / "api.db", timeout=10.0, isolation_level=None, check_same_thread=False
    )
    release = threading.Timer(2.0, locker.execute, args=("COMMIT",))
    with TestClient(create_app(daemon), base_url="http://127.0.0.1:8765") as client:
        lease = take_control(client)
        body = {"subject": "S", "operator": "o"}
        session = client.post("/api/v1/sessions", json=body, headers=lease).json()["id"]
        assert client.post(f"/api/v1/sessions/{session}/start", headers=lease).status_code == 200
        active = daemon.active
        assert active is not None
        while active.engine is None:
            time.sleep(0.001)
        ended = threading.Event()
        active.engine.add_listener(
            lambda event: ended.set() if event.data.get("target") == "aborted" else None
        )
        locker.execute("BEGIN EXCLUSIVE")  # what the ending session writes must wait
        release.start()
        try:
            client.post(f"/api/v1/sessions/{session}/abort", json={"reason": "x"}, headers=AUTH)
            assert ended.wait(10) and not active.finished
            created = client.post("/api/v1/sessions", json=body, headers=lease)
        finally:
            release.join()
            locker.close()
    db.close()
    assert created.status_code == 201, created.text
    assert created.json()["id"] != session


@pytest.mark.parametrize("layout", ["one process", "linked"])
def test_a_held_belt_is_reset_by_the_operator_only(layout: str, tmp_path: Path) -> None:
    """A latched belt (here the sim's e-stop) stays held between sessions until an operator
    with the lease resets it: POST /treadmill/reset (issue 14: resuming needs the operator)."""
    settings = station_settings(tmp_path)
    db = Database.from_url(settings.storage.url)
    db.upgrade()
    daemon = Daemon(settings, db, token=TOKEN, lease_s=30.0, source_retry_s=0.2)
    linked = LinkedStation(daemon) if layout == "linked" else None
    station: StationView = linked.start() if linked is not None else daemon
    try:
        with TestClient(create_app(station), base_url="http://127.0.0.1:8765") as client:
            assert client.get("/api/v1/treadmill").json()["connected"]
            assert daemon.treadmill is not None
            sim = daemon.treadmill.driver
            sim.belt.trip(time.monotonic(), estop=True)  # type: ignore[attr-defined]

            def held() -> dict[str, object] | None:
                status = client.get("/api/v1/treadmill").json()
                return status if status["latched"] else None

            deadline = time.monotonic() + 5.0
            while (status := held()) is None:
                assert time.monotonic() < deadline, "the e-stop was never latched"
                time.sleep(0.05)
            assert "estop" in str(status["latched"])
            # the token alone is not enough: the reset needs the control lease
            refused = client.post("/api/v1/treadmill/reset", headers=AUTH)
            assert refused.status_code == 409, refused.text
            reset = client.post("/api/v1/treadmill/reset", headers=take_control(client))
            assert reset.status_code == 200, reset.text
            assert reset.json()["latched"] is None
            assert client.get("/api/v1/treadmill").json()["latched"] is None
    finally:
        if linked is not None:
            linked.stop()
            station.db.close()
        db.close()


def test_the_diagnosis_says_why_nothing_arrives(client: TestClient) -> None:
    """The source points at a port nobody serves: the NatNet hello is red with its fix, the
    network steps before it are green, and the station's stream is not present."""
    answer = client.get("/api/v1/sources/diagnosis").json()
    steps = {step["key"]: step for step in answer["steps"]}
    assert answer["source"] == "natnet" and answer["ok"] is False
    assert steps["route"]["ok"] is True and steps["subnet"]["ok"] is True
    assert steps["hello"]["ok"] is False and "nothing listens" in steps["hello"]["detail"]
    assert "command_port" in steps["hello"]["fix"]
    assert steps["stream"]["ok"] is False
