"""The daemon end to end: ``mocapbench serve`` as a process, an emulated station as another
(``mocapbench emulate station``: NatNet server + Modbus TCP drive), driven over HTTP with httpx
as the web page would: control, create, start, confirm, live events over the WebSocket and as
server-sent events, results, figures and the report; an abort mid-stage and a SIGTERM of the
daemon mid-session both leave the belt stopped (read back over Modbus) and the session aborted
in the database."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import signal
import threading
import time
import tomllib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
from api_testing import (
    DaemonProcess,
    Operator,
    belt_status,
    belt_stopped,
    daemon_process,
    emulated_station,
    lab_profile,
    wait_for,
    wait_for_stream,
)
from websockets.sync.client import connect as ws_connect

from mocapbench.adapters.capture.framefile import read_frame_file
from mocapbench.daemon.recording import file_sha256
from mocapbench.daemon.storage import Database

SESSION_TIMEOUT_S = 180.0


class Listener(threading.Thread):
    """Collects the live events until the session's ``finished`` event (WebSocket or SSE)."""

    def __init__(self, url: str, sse: bool) -> None:
        super().__init__(daemon=True)
        self.url, self.sse = url, sse
        self.messages: list[dict[str, Any]] = []
        self.connected = threading.Event()
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            self._sse() if self.sse else self._websocket()
        except BaseException as exc:  # handed to the test
            self.error = exc

    def _keep(self, message: dict[str, Any]) -> bool:
        self.messages.append(message)
        data = message.get("data") or {}
        return not (message["kind"] == "session" and data.get("event") == "finished")

    def _websocket(self) -> None:
        with ws_connect(self.url.replace("http", "ws", 1) + "/api/v1/events") as ws:
            self.connected.set()
            while self._keep(json.loads(ws.recv(timeout=SESSION_TIMEOUT_S))):
                pass

    def _sse(self) -> None:
        timeout = httpx.Timeout(30.0, read=SESSION_TIMEOUT_S)
        with httpx.stream("GET", self.url + "/api/v1/events/stream", timeout=timeout) as stream:
            assert stream.headers["content-type"].startswith("text/event-stream")
            kind = None
            for line in stream.iter_lines():
                self.connected.set()
                if line.startswith("event: "):
                    kind = line[len("event: ") :]
                elif line.startswith("data: "):
                    message = json.loads(line[len("data: ") :])
                    assert message["kind"] == kind
                    if not self._keep(message):
                        return

    def of(self, kind: str) -> list[dict[str, Any]]:
        return [m for m in self.messages if m["kind"] == kind]


@contextlib.contextmanager
def station_daemon(tmp_path: Path) -> Iterator[tuple[Any, DaemonProcess]]:
    with emulated_station() as station:
        lab = lab_profile(tmp_path, station)
        with daemon_process(lab, tmp_path) as daemon:
            wait_for_stream(daemon)
            yield station, daemon


def test_a_whole_session_over_http_with_live_events(tmp_path: Path) -> None:
    with station_daemon(tmp_path) as (_, daemon):
        sources = httpx.get(daemon.url + "/api/v1/sources").json()
        assert sources[0]["connected"] and sources[0]["skeleton"] is not None
        parents = sources[0]["skeleton"]["parents"]
        listeners = [Listener(daemon.url, sse=False), Listener(daemon.url, sse=True)]
        for listener in listeners:
            listener.start()
            assert listener.connected.wait(10), "event stream did not open"
        operator = Operator(daemon)
        session = operator.create_and_start()
        operator.run_to_recording(session)
        live = operator.detail(session)["live"]
        assert live["state"] in ("recording", "ramping", "settling")
        assert live["health"]["nominal_rate_hz"] == 120.0
        detail = operator.wait_state(session, {"done", "aborted"}, SESSION_TIMEOUT_S)
        wait_for(lambda: not operator.detail(session)["active"], 60, "the scores")
        for listener in listeners:
            listener.join(30)
            assert listener.error is None, listener.error
        detail = operator.detail(session)
        log = daemon.stderr()

    assert detail["state"] == "done", (detail["journal"][-1], log[-3000:])
    assert detail["live"] is None
    journal = [(j["source"], j["target"]) for j in detail["journal"]]
    assert journal[0] == ("idle", "checking") and journal[-1] == ("scoring", "done")
    assert ("ready", "ramping") in journal and ("recording", "ramping") in journal
    websocket = listeners[0]
    for listener in listeners:
        kinds = {m["kind"] for m in listener.messages}
        assert {"transition", "progress", "step", "stage", "health", "session"} <= kinds
        assert {m["session"] for m in listener.of("step")} == {session}
        targets = [m["data"]["target"] for m in listener.of("transition")]
        assert targets == [target for _, target in journal]  # every transition, in order
        counted = [m for m in listener.of("step") if not m["data"]["warmup"]]
        assert len(counted) >= 40  # 20 + 20 steps of the short protocol
        assert [m["data"]["stage"] for m in listener.of("stage")] == [0, 1]
        finished = listener.of("session")[-1]["data"]
        assert finished["event"] == "finished" and finished["state"] == "done"
        assert finished["scored"] is True
    skeletons = websocket.of("skeleton")
    assert len(skeletons) > 50  # decimated to ~30 Hz over a session of several seconds
    assert all(len(m["data"]["joints"]) == len(parents) for m in skeletons[:20])
    assert skeletons[0]["data"]["parents"] == parents
    seconds = (
        time.mktime(time.strptime(skeletons[-1]["at"][:19], "%Y-%m-%dT%H:%M:%S"))
        - time.mktime(time.strptime(skeletons[0]["at"][:19], "%Y-%m-%dT%H:%M:%S"))
    ) or 1.0
    assert len(skeletons) / seconds < 45  # decimated, not every frame (480 frames/s)

    # results, the figures, the report, a comparison: after the daemon stopped, from the files
    with station_daemon(tmp_path) as (_, daemon):
        http = httpx.Client(base_url=daemon.url, timeout=120.0)
        results = http.get(f"/api/v1/sessions/{session}/results").json()
        scores = results["score_sets"][0]["scores"]
        pooled = {(s["measure"], s["side"]): s["value"] for s in scores if s["stage_id"] is None}
        assert 0.3 < pooled[("pca_efficiency", "mean")] <= 1.0
        assert {s["stage_index"] for s in scores if s["stage_id"] is not None} == {0, 1}
        for name in ("pca", "entropy", "durations"):
            figure = http.get(f"/api/v1/sessions/{session}/figures/{name}.svg")
            assert figure.status_code == 200
            assert figure.headers["content-type"] == "image/svg+xml"
            assert figure.text.startswith("<svg")
        report = http.get(f"/api/v1/sessions/{session}/report")
        assert report.status_code == 200 and report.headers["content-type"].startswith("text/html")
        assert "attachment" in report.headers["content-disposition"]
        assert "OptiTrack" in report.text and "<svg" in report.text
        compare = http.get("/api/v1/results/compare", params={"sessions": [session, session]})
        assert compare.status_code == 200, compare.text
        assert set(compare.json()["ranking"]) and len(compare.json()["systems"]) == 2


def test_abort_mid_stage_stops_the_belt(tmp_path: Path) -> None:
    with station_daemon(tmp_path) as (station, daemon):
        operator = Operator(daemon)
        session = operator.create_and_start()
        recording = operator.run_to_recording(session)
        assert recording["state"] == "recording"
        assert belt_status(station.treadmill).state.value == "running"
        # any authorised client may abort, lease or not
        aborted = operator.http.post(
            f"/api/v1/sessions/{session}/abort",
            json={"reason": "subject stumbled"},
            headers=daemon.auth,
        )
        assert aborted.status_code == 200, aborted.text
        detail = operator.wait_state(session, {"aborted"}, 30)
        wait_for(lambda: belt_stopped(station.treadmill), 10, "the belt to stop")
        treadmill = httpx.get(daemon.url + "/api/v1/treadmill").json()
        assert treadmill["connected"] and treadmill["latched"] is None
    assert detail["state"] == "aborted"
    assert "subject stumbled" in detail["journal"][-1]["reason"]
    assert detail["journal"][-1]["source"] in ("recording", "ramping", "settling")


def test_sigterm_mid_session_aborts_it_with_thebelt_stopped(tmp_path: Path) -> None:
    with station_daemon(tmp_path) as (station, daemon):
        operator = Operator(daemon)
        session = operator.create_and_start()
        operator.run_to_recording(session)
        assert belt_status(station.treadmill).state.value == "running"
        daemon.proc.send_signal(signal.SIGTERM)
        code = daemon.proc.wait(30)
        # the daemon stopped the belt itself before exiting (not the drive's watchdog)
        assert belt_stopped(station.treadmill)
        log = daemon.stderr()
    assert code == 0, log[-3000:]
    assert "Traceback" not in log
    db = Database.from_url(f"sqlite:///{tmp_path / 'lab.db'}")
    detail = db.session_detail(session)
    db.close()
    assert detail["state"] == "aborted"
    assert detail["journal"][-1]["reason"] == "daemon stopped (SIGTERM)"
    assert detail["ended_at"] is not None
    mcf = next(r for r in detail["recordings"] if r["format"] == "mcf")
    assert file_sha256(Path(mcf["path"])) == mcf["sha256"]  # closed and checksummed
    assert not read_frame_file(Path(mcf["path"])).truncated


def test_two_clients_racing_for_control(tmp_path: Path) -> None:
    lab = lab_profile(tmp_path, None)
    with daemon_process(lab, tmp_path, "--lease-s", "1.5") as daemon:
        barrier = threading.Barrier(8)
        answers: dict[str, httpx.Response] = {}

        def claim(name: str) -> None:
            with httpx.Client(base_url=daemon.url, timeout=30) as http:
                barrier.wait()
                answers[name] = http.post(
                    "/api/v1/control", json={"client": name}, headers=daemon.auth
                )

        threads = [threading.Thread(target=claim, args=(f"client-{i}",)) for i in range(8)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(30)
        codes = sorted(r.status_code for r in answers.values())
        assert codes == [200] + [409] * 7
        winner = next(name for name, r in answers.items() if r.status_code == 200)
        lease = {**daemon.auth, "X-Control-Lease": answers[winner].json()["lease"]}
        loser = next(name for name in answers if name != winner)
        assert winner in answers[loser].json()["detail"]
        http = httpx.Client(base_url=daemon.url, timeout=30)
        # the winner's lease works; the loser's token alone does not
        created = http.post(
            "/api/v1/sessions", json={"subject": "S1", "operator": "w"}, headers=lease
        )
        assert created.status_code == 201, created.text
        session = created.json()["id"]
        refused = http.post(f"/api/v1/sessions/{session}/start", headers=daemon.auth)
        assert refused.status_code == 409
        assert http.get("/api/v1/treadmill").json()["controller"] == winner
        # the winner stops renewing: after expiry the loser takes control
        taken = wait_for(
            lambda: (
                r
                if (
                    r := http.post("/api/v1/control", json={"client": loser}, headers=daemon.auth)
                ).status_code
                == 200
                else None
            ),
            10,
            "the lease to lapse",
            0.25,
        )
        assert taken.json()["client"] == loser
        assert http.post("/api/v1/control/renew", headers=lease).status_code == 409
        abort = http.post(f"/api/v1/sessions/{session}/abort", headers=daemon.auth)
        assert abort.status_code == 200 and abort.json()["state"] == "aborted"


# -- the two processes of serve ----------------------------------------------------------------


def _gone(pid: int) -> bool:
    """The process ended (a zombie not yet reaped counts as ended)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return True
    return stat.rsplit(")", 1)[1].split()[0] == "Z"


def test_the_http_process_can_die_and_the_session_goes_on(tmp_path: Path) -> None:
    with station_daemon(tmp_path) as (station, daemon):
        (http_process,) = daemon.children()
        command = Path(f"/proc/{http_process}/cmdline").read_bytes().split(b"\0")
        assert b"mocapbench.daemon.api.worker" in command
        operator = Operator(daemon)
        session = operator.create_and_start()
        operator.run_to_recording(session)
        os.kill(http_process, signal.SIGKILL)
        wait_for(lambda: _gone(http_process), 10, "the HTTP process to end")
        # the station restarts its HTTP process; the session never noticed
        wait_for(lambda: daemon.children() and daemon.children() != [http_process], 30,
                 "a new HTTP process")  # fmt: skip
        # the new HTTP process's imports take seconds on a slow PC: the session may end first
        wait_for(lambda: _health(daemon) is not False, 60, "the API to answer again")
        operator = Operator(daemon, "after the restart")  # leases lived in the old process
        # still walking (read before and after the belt): the belt never stopped for it. An
        # active session may be past its stages already (ramp down, scoring: belt stopped)
        before = (operator.detail(session).get("live") or {}).get("state")
        belt = belt_status(station.treadmill).state.value
        after = (operator.detail(session).get("live") or {}).get("state")
        if before == after and before in ("ramping", "settling", "recording"):
            assert belt == "running", before
        detail = operator.wait_state(session, {"done", "aborted"}, SESSION_TIMEOUT_S)
        log = daemon.stderr()
    assert detail["state"] == "done", (detail["journal"][-1], log[-3000:])
    assert "aborted" not in [j["target"] for j in detail["journal"]]
    assert "the HTTP API process ended (exit -9) while the station runs: restarting it" in log


def test_the_http_process_ends_with_the_station(tmp_path: Path) -> None:
    lab = lab_profile(tmp_path, None)
    with daemon_process(lab, tmp_path) as daemon:
        (http_process,) = daemon.children()
        daemon.proc.kill()
        daemon.proc.wait(10)
        # an orphaned HTTP process would hold the port and answer for a station that is gone
        wait_for(lambda: _gone(http_process), 10, "the orphaned HTTP process to end")
        assert _health(daemon) is False


def _health(daemon: DaemonProcess) -> int | bool | None:
    """The active session's id from /health (None: no session); False: no answer."""
    try:
        response = httpx.get(daemon.url + "/api/v1/health", timeout=2.0)
    except httpx.HTTPError:
        return False
    return response.json()["session"] if response.status_code == 200 else False


def test_serve_republishes_its_stream_and_the_session_events_on_the_frame_bus(
    tmp_path: Path,
) -> None:
    with station_daemon(tmp_path) as (_, daemon):
        endpoint = tomllib.loads((tmp_path / "lab.toml").read_text())["bus"]["serve_publish"]
        operator = Operator(daemon)
        seen = asyncio.run(_listen_to_the_bus(endpoint, operator.create_and_start))
    numbers = [f.frame_number for f in seen["frames"]]
    assert len(numbers) == 200 and numbers == sorted(set(numbers))
    assert seen["skeleton_joints"] > 10 and seen["dropped"] == 0
    assert {b"frames", b"skeleton", b"status", b"events"} <= seen["topics"]
    kinds = [e["event"]["kind"] for e in seen["events"]]
    assert "session" in kinds and "transition" in kinds  # created and started: idle -> checking


async def _listen_to_the_bus(endpoint: str, act: Any) -> dict[str, Any]:
    """200 frames through our own subscriber (as a second station would read them), then
    every topic on a raw SUB socket until the session's first transition and a status."""
    import zmq
    import zmq.asyncio

    from mocapbench.adapters.mocap.zmq import ZmqSource

    context = zmq.asyncio.Context()
    raw = context.socket(zmq.SUB)
    raw.setsockopt(zmq.SUBSCRIBE, b"")
    raw.connect(endpoint)
    seen: dict[str, Any] = {"frames": [], "topics": set(), "events": []}
    try:
        async with ZmqSource(endpoint, "natnet", connect_timeout_s=20.0) as source:
            assert source.skeleton is not None
            seen["skeleton_joints"] = source.skeleton.n_joints
            await asyncio.to_thread(act)
            async for frame in source.frames():
                seen["frames"].append(frame)
                if len(seen["frames"]) == 200:
                    break
            seen["dropped"] = source.health.snapshot().dropped
        deadline = time.monotonic() + 30
        while b"status" not in seen["topics"] or "transition" not in [
            e["event"]["kind"] for e in seen["events"]
        ]:
            assert time.monotonic() < deadline, seen["topics"]
            topic, body, *_ = await asyncio.wait_for(raw.recv_multipart(), 10)
            seen["topics"].add(topic.split(b".")[0])
            if topic == b"events":
                seen["events"].append(json.loads(body))
    finally:
        raw.close(linger=0)
        context.term()
    return seen


def test_a_belt_drive_that_dies_shows_as_gone_not_as_its_last_reading(tmp_path: Path) -> None:
    """The drive's process is killed while the belt runs: the daemon's treadmill status turns
    to not connected and unknown within seconds, instead of "running at 4 km/h" until the next
    session (issue 14)."""
    with station_daemon(tmp_path) as (station, daemon):
        operator = Operator(daemon)
        session = operator.create_and_start()
        operator.run_to_recording(session)
        before = httpx.get(daemon.url + "/api/v1/treadmill").json()
        assert before["connected"] and before["state"] == "running", before
        assert before["status_age_s"] is not None and before["status_age_s"] < 2.0
        station.proc.kill()  # the belt drive (and the mocap server) die with their process
        station.proc.wait()

        def gone() -> dict[str, Any] | None:
            now = httpx.get(daemon.url + "/api/v1/treadmill").json()
            return now if not now["connected"] and now["state"] == "unknown" else None

        after = wait_for(gone, 10, "the treadmill status to admit the drive is gone")
        assert after["actual_kmh"] is None
        detail = operator.wait_state(session, {"aborted"}, 30)
    assert detail["state"] == "aborted"
