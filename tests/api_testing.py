"""Shared helpers of the daemon/API tests: an emulated station as a process of its own
(``mocapbench emulate station``), a lab profile that reaches it, ``mocapbench serve`` as a
subprocess on a free loopback port, ``mocapbench adapter`` publishing the station's stream on
the ZeroMQ bus (a remote mocap PC), and a look at the belt over its own protocol."""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx

from mocapbench.daemon.emulated import free_port

TIME_SCALE = 4.0
CLI = [sys.executable, "-c", "from mocapbench.daemon.cli import main; main()"]
START_TIMEOUT_S = 60.0


@dataclass
class Station:
    source: dict[str, Any]
    treadmill: dict[str, Any]
    system: dict[str, Any]
    proc: subprocess.Popen[bytes]


@contextlib.contextmanager
def emulated_station(
    system: str = "optitrack", belt: str = "modbus-tcp", time_scale: float = TIME_SCALE
) -> Iterator[Station]:
    proc = subprocess.Popen(
        [
            *CLI,
            "emulate",
            "station",
            "--system",
            system,
            "--belt",
            belt,
            "--time-scale",
            str(time_scale),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        if not line:
            err = proc.stderr.read().decode(errors="replace") if proc.stderr else ""
            raise AssertionError(f"emulate station did not start: {err}")
        ready = json.loads(line)
        yield Station(ready["source"], ready["treadmill"], ready["system"], proc)
    finally:
        stop_process(proc)


def stop_process(proc: subprocess.Popen[bytes], timeout_s: float = 10.0) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


def _toml(value: Any) -> str:
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{k} = {_toml(v)}" for k, v in value.items()) + " }"
    return json.dumps(value)  # JSON scalars and strings are valid TOML


def lab_profile(
    tmp_path: Path,
    station: Station | None,
    *,
    source: dict[str, Any] | None = None,
    url: str | None = None,
    extra_session: str = "",
) -> Path:
    """A lab TOML reaching ``station`` (or ``source``), data and SQLite under ``tmp_path``."""
    src = source or (station.source if station else {"name": "natnet", "options": {}})
    treadmill = station.treadmill if station else {"driver": "sim", "connection": {}}
    system = station.system if station else {"name": "OptiTrack", "frame_rate_hz": 120.0}
    database = url or f"sqlite:///{tmp_path / 'lab.db'}"
    lines = [
        f"data_dir = {_toml(str(tmp_path / 'data'))}",
        'log_level = "INFO"',
        "[storage]",
        f"url = {_toml(database)}",
        "[system]",
        *(f"{k} = {_toml(v)}" for k, v in system.items() if v is not None),
        "[source]",
        f"name = {_toml(src['name'])}",
        f"options = {_toml(src.get('options', {}))}",
        "[treadmill]",
        f"driver = {_toml(treadmill['driver'])}",
        *([f"profile = {_toml(treadmill['profile'])}"] if treadmill.get("profile") else []),
        f"connection = {_toml(treadmill.get('connection', {}))}",
        "[bus]",  # serve republishes its stream here (a free port: tests run side by side)
        f"serve_publish = {_toml(f'tcp://127.0.0.1:{free_port()}')}",
        "[session]",
        'protocol = "short"',
        f"time_scale = {TIME_SCALE}",
        # a loaded shared machine: a daemon, a station and the suite on 2 CPUs catch up in
        # bursts; the 5 % rate check and the step gap are tested on their own in protocol/
        "rate_tolerance = 0.5",
        "check_duration_s = 3.0",
        "max_step_gap_s = 6.0",
        extra_session,
    ]
    path = tmp_path / "lab.toml"
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


@dataclass
class DaemonProcess:
    url: str
    token: str
    proc: subprocess.Popen[bytes]
    log: Path

    @property
    def auth(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.token}"}

    def children(self) -> list[int]:
        """The pids of serve's child processes (its HTTP process), from Linux's /proc."""
        path = Path(f"/proc/{self.proc.pid}/task/{self.proc.pid}/children")
        return [int(pid) for pid in path.read_text().split()] if path.exists() else []

    def stderr(self) -> str:
        return self.log.read_text(encoding="utf-8", errors="replace")


@contextlib.contextmanager
def daemon_process(
    lab: Path,
    tmp_path: Path,
    *args: str,
    env: dict[str, str] | None = None,
    start_timeout_s: float = START_TIMEOUT_S,
) -> Iterator[DaemonProcess]:
    """``mocapbench --config LAB serve --port P`` until /health answers."""
    port = free_port()
    log = tmp_path / f"serve-{port}.log"
    with log.open("wb") as stream:
        proc = subprocess.Popen(
            [*CLI, "--config", str(lab), "serve", "--port", str(port), *args],
            stdout=stream,
            stderr=subprocess.STDOUT,
            env={**os.environ, **(env or {}), "COLUMNS": "200"},
        )
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + start_timeout_s
        while True:
            if proc.poll() is not None:
                raise AssertionError(f"serve ended ({proc.returncode}): {log.read_text()}")
            try:
                if httpx.get(f"{url}/api/v1/health", timeout=2.0).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                raise AssertionError(f"serve did not answer: {log.read_text()}")
            time.sleep(0.1)
        token = (tmp_path / "data" / "api-token").read_text().strip()
        yield DaemonProcess(url, token, proc, log)
    finally:
        stop_process(proc, 20.0)


@dataclass
class AdapterProcess:
    endpoint: str  # the bound bus endpoint, tcp://127.0.0.1:PORT
    proc: subprocess.Popen[bytes]
    log: Path

    def stderr(self) -> str:
        return self.log.read_text(encoding="utf-8", errors="replace")


@contextlib.contextmanager
def adapter_process(source: dict[str, Any], tmp_path: Path, *args: str) -> Iterator[AdapterProcess]:
    """``mocapbench adapter NAME -o KEY=VALUE ... --publish tcp://127.0.0.1:*`` for ``source``
    (a station's ``[source]`` settings) until it announces its bound endpoint (it does once
    its source streams)."""
    options = [f"-o{key}={value}" for key, value in source.get("options", {}).items()]
    log = tmp_path / f"adapter-{source['name']}-{time.monotonic_ns()}.log"
    with log.open("wb") as stream:
        proc = subprocess.Popen(
            [*CLI, "adapter", source["name"], *options, "--publish", "tcp://127.0.0.1:*", *args],
            stdout=stream,
            stderr=subprocess.STDOUT,
            env={**os.environ, "COLUMNS": "200"},  # the announcement on one line
        )
    try:

        def announced() -> str | None:
            if proc.poll() is not None:
                raise AssertionError(f"adapter ended ({proc.returncode}): {log.read_text()}")
            found = re.search(r"on (tcp://127\.0\.0\.1:\d+) ", log.read_text(errors="replace"))
            return found.group(1) if found else None

        endpoint = wait_for(announced, START_TIMEOUT_S, "the adapter to publish")
        yield AdapterProcess(endpoint, proc, log)
    finally:
        stop_process(proc)


def belt_status(treadmill: dict[str, Any]) -> Any:
    """The emulated drive's state, read over its own protocol by a driver of our own connected
    read-only: it writes nothing, so polling it never feeds the drive's comm-loss watchdog."""
    import asyncio

    from mocapbench.adapters.treadmill.registry import load_profile, open_treadmill

    async def read() -> Any:
        driver = open_treadmill(
            treadmill["driver"], load_profile(treadmill["profile"]), **treadmill["connection"]
        )
        await driver.connect_read_only()
        try:
            return await driver.status()
        finally:
            await driver.close()

    return asyncio.run(read())


def wait_for(predicate: Any, timeout_s: float, what: str, period_s: float = 0.1) -> Any:
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(period_s)


def belt_stopped(treadmill: dict[str, Any]) -> bool:
    status = belt_status(treadmill)
    return bool(status.state.value == "stopped" and status.actual_kmh == 0.0)


def source_status(daemon: DaemonProcess) -> dict[str, Any]:
    """The daemon's one source as ``GET /api/v1/sources`` shows it."""
    return dict(httpx.get(daemon.url + "/api/v1/sources", timeout=10.0).json()[0])


def wait_for_stream(daemon: DaemonProcess, timeout_s: float = 30.0) -> dict[str, Any]:
    """The hub holds the stream before any session: wait until it delivers frames."""
    return dict(
        wait_for(
            lambda: (
                (s := source_status(daemon))["connected"]
                and (s["health"] or {}).get("frames")
                and s
            ),
            timeout_s,
            "the stream",
        )
    )


class Operator:
    """The web page's side: holds the lease (renewed on every call) and the token."""

    def __init__(self, daemon: DaemonProcess, name: str = "e2e operator") -> None:
        self.http = httpx.Client(base_url=daemon.url, timeout=30.0)
        self.auth = daemon.auth
        response = self.http.post("/api/v1/control", json={"client": name}, headers=self.auth)
        assert response.status_code == 200, response.text
        self.headers = {**self.auth, "X-Control-Lease": response.json()["lease"]}

    def post(self, path: str, **kwargs: Any) -> httpx.Response:
        self.http.post("/api/v1/control/renew", headers=self.headers).raise_for_status()
        return self.http.post(path, headers=self.headers, **kwargs)

    def detail(self, session: int) -> dict[str, Any]:
        response = self.http.get(f"/api/v1/sessions/{session}")
        assert response.status_code == 200, response.text
        return dict(response.json())

    def create_and_start(self) -> int:
        created = self.post("/api/v1/sessions", json={"subject": "S01", "operator": "e2e"})
        assert created.status_code == 201, created.text
        session = int(created.json()["id"])
        started = self.post(f"/api/v1/sessions/{session}/start")
        assert started.status_code == 200, started.text
        return session

    def wait_state(self, session: int, states: set[str], timeout_s: float) -> dict[str, Any]:
        def reached() -> dict[str, Any] | None:
            self.http.post("/api/v1/control/renew", headers=self.headers)
            detail = self.detail(session)
            ended = not detail["active"]
            return detail if detail["state"] in states or ended else None

        return dict(wait_for(reached, timeout_s, f"session {session} in {states}", 0.2))

    def run_to_recording(self, session: int) -> dict[str, Any]:
        ready = self.wait_state(session, {"ready"}, 60)
        assert ready["state"] == "ready", ready["journal"][-1]
        assert self.post(f"/api/v1/sessions/{session}/confirm").status_code == 200
        return self.wait_state(session, {"recording"}, 60)


def read_response(sock: socket.socket, timeout_s: float = 10.0) -> bytes:
    """What the server sends until it closes the connection (or ``timeout_s`` passes)."""
    sock.settimeout(timeout_s)
    chunks = []
    deadline = time.monotonic() + timeout_s
    with contextlib.suppress(OSError):
        while time.monotonic() < deadline:
            chunk = sock.recv(65536)
            if not chunk:
                break
            chunks.append(chunk)
    return b"".join(chunks)


def status_of(response: bytes) -> int:
    """The status code of a raw HTTP/1.1 response."""
    assert response.startswith(b"HTTP/1.1 "), response[:200]
    return int(response.split(b" ", 2)[1])


def closed_by_server(sock: socket.socket) -> bool:
    """Whether the server closed this non-blocking socket (what it sent first is read)."""
    try:
        while True:
            if not sock.recv(65536):
                return True
    except BlockingIOError:
        return False
    except OSError:
        return True
