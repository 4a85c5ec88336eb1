"""mocapbench doctor on loopback: each vendor's emulated server (real protocol, real socket)
is found green; a wrong port, a wrong protocol version, no server, a port held by another
process are red, with the cause named and the fix that matches it."""

from __future__ import annotations

import asyncio
import contextlib
import json
import socket
import subprocess
import sys
from collections.abc import AsyncIterator, Iterator

import pytest
from fixture_paths import SHARED_FIXTURES, require_fixtures

from mocapbench.adapters.netcheck.doctor import Diagnosis, diagnose
from mocapbench.daemon.emulated import emulated_mocap, free_port, walker_frames

VENDORS = {  # source: (walker system, rate)
    "natnet": ("optitrack", 120.0),
    "vicon": ("vicon", 100.0),
    "qualisys": ("qualisys", 100.0),
    "captury": ("captury", 50.0),
    "dtrack": ("art", 60.0),
}


@contextlib.asynccontextmanager
async def emulated(source: str) -> AsyncIterator[dict[str, object]]:
    system, rate = VENDORS[source]
    skeleton, frames = walker_frames(system, lambda: 0.0, rate)
    async with emulated_mocap(source, skeleton, frames, rate_hz=rate) as server:
        yield dict(server.settings.options)


def steps(diagnosis: Diagnosis) -> dict[str, tuple[bool | None, str, str]]:
    return {s.key: (s.ok, s.detail, s.fix) for s in diagnosis.steps}


@pytest.mark.parametrize("source", sorted(VENDORS))
def test_each_emulated_vendor_server_is_green(source: str) -> None:
    async def run() -> Diagnosis:
        async with emulated(source) as options:
            return await diagnose(source, options, timeout_s=2.0, stream_s=1.5)

    diagnosis = asyncio.run(run())
    red = [s for s in diagnosis.steps if s.ok is not True]
    assert diagnosis.ok, red
    assert {"route", "subnet", "hello", "frames", "skeleton"} <= set(steps(diagnosis))


def test_no_natnet_server_is_red_with_the_command_port_fix() -> None:
    port = free_port(socket.SOCK_DGRAM)
    diagnosis = asyncio.run(
        diagnose("natnet", {"server": "127.0.0.1", "command_port": port}, timeout_s=1.0)
    )
    ok, detail, fix = steps(diagnosis)["hello"]
    assert ok is False
    assert f"udp://127.0.0.1:{port}" in detail and "nothing listens" in detail
    assert "Motive" in fix and "command_port" in fix
    assert steps(diagnosis)["frames"][0] is None  # not checked after a red hello
    assert not diagnosis.ok


def test_no_vicon_server_names_the_datastream_port() -> None:
    port = free_port()
    diagnosis = asyncio.run(diagnose("vicon", {"host": "127.0.0.1", "port": port}, timeout_s=1.0))
    ok, detail, fix = steps(diagnosis)["hello"]
    assert ok is False and "nothing listens" in detail
    assert "801" in fix


def test_a_server_that_accepts_and_stays_silent_is_told_from_one_that_refuses() -> None:
    """A TCP port that accepts and never answers (a hung server, or something else holding the
    port): "silent", not "nothing listens", with the time waited."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as listener:
        listener.bind(("127.0.0.1", 0))
        listener.listen()
        port = listener.getsockname()[1]
        diagnosis = asyncio.run(
            diagnose("vicon", {"host": "127.0.0.1", "port": port}, timeout_s=0.5)
        )
    ok, detail, _fix = steps(diagnosis)["hello"]
    assert ok is False
    assert "accepted the connection but sent nothing in 0.5 s" in detail
    assert "nothing listens" not in detail


def test_wrong_port_another_vendors_server_is_not_datastream() -> None:
    """Vicon's client pointed at a QTM RT port (a real server of another protocol)."""

    async def run() -> Diagnosis:
        async with emulated("qualisys") as qtm:
            return await diagnose(
                "vicon", {"host": "127.0.0.1", "port": qtm["port"]}, timeout_s=2.0
            )

    ok, detail, fix = steps(asyncio.run(run()))["hello"]
    assert ok is False
    # QTM greets first, so its answer is read and is no DataStream packet
    assert "does not speak Vicon DataStream" in detail and "not a DataStream packet" in detail
    assert "801" in fix


def test_qtm_refusing_the_protocol_version_is_red_with_the_version_fix() -> None:
    async def run() -> Diagnosis:
        async with emulated("qualisys") as options:
            return await diagnose("qualisys", {**options, "version": "1.99"}, timeout_s=2.0)

    diagnosis = asyncio.run(run())
    ok, detail, fix = steps(diagnosis)["hello"]
    assert ok is False and "refused RT protocol 1.99" in detail
    assert "version=1.25" in fix


@contextlib.contextmanager
def replaying_server_info(payload: bytes) -> Iterator[int]:
    """A UDP server that answers any datagram with ``payload`` (Motive's real server info)."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.1)
    stop = False

    def serve() -> None:
        while not stop:
            try:
                _, peer = sock.recvfrom(2048)
            except TimeoutError:
                continue
            sock.sendto(payload, peer)

    import threading

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    try:
        yield sock.getsockname()[1]
    finally:
        stop = True
        thread.join()
        sock.close()


def _server_info_fixture() -> bytes:
    require_fixtures()
    return (SHARED_FIXTURES / "natnet" / "serverinfo_packet_v3.bin").read_bytes()


def test_real_motive_server_info_is_read_as_natnet_3() -> None:
    with replaying_server_info(_server_info_fixture()) as port:
        diagnosis = asyncio.run(
            diagnose("natnet", {"server": "127.0.0.1", "command_port": port}, timeout_s=1.0)
        )
    ok, detail, _ = steps(diagnosis)["hello"]
    # PROVENANCE.txt: Motive 2.1.0.0, bitstream 3.0, multicast 239.255.42.99:1511
    assert ok is True
    assert "Motive 2.1.0.0" in detail and "NatNet 3.0" in detail
    assert "239.255.42.99:1511" in detail


def test_a_natnet_version_we_do_not_speak_is_red() -> None:
    packet = bytearray(_server_info_fixture())
    packet[4 + 260 : 4 + 264] = bytes([5, 0, 0, 0])  # sSender.NatNetVersion, after the header
    with replaying_server_info(bytes(packet)) as port:
        diagnosis = asyncio.run(
            diagnose("natnet", {"server": "127.0.0.1", "command_port": port}, timeout_s=1.0)
        )
    ok, detail, fix = steps(diagnosis)["hello"]
    assert ok is False
    assert "NatNet 5.0" in detail and "speaks NatNet 2.0 to 4.1" in detail
    assert "NatNet version" in fix


def test_a_port_held_by_another_process_names_it() -> None:
    port = free_port(socket.SOCK_DGRAM)
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import socket, sys, time; s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM); "
            f"s.bind(('127.0.0.1', {port})); print('bound', flush=True); time.sleep(60)",
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "bound"
        diagnosis = asyncio.run(
            diagnose("dtrack", {"listen": f"udp://127.0.0.1:{port}"}, timeout_s=0.5)
        )
    finally:
        holder.kill()
        holder.wait()
    ok, detail, fix = steps(diagnosis)[f"port_{port}"]
    assert ok is False
    assert f"pid {holder.pid}" in detail and "python" in detail
    assert f"pid {holder.pid}" in fix and "-o listen=" in fix


def test_cli_json_and_exit_status(tmp_path: object) -> None:
    port = free_port(socket.SOCK_DGRAM)
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "mocapbench.daemon.cli",
            "doctor",
            "natnet",
            "-o",
            "server=127.0.0.1",
            "-o",
            f"command_port={port}",
            "--timeout",
            "0.5",
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert run.returncode == 1, run.stderr
    report = json.loads(run.stdout)
    assert report["ok"] is False
    hello = next(s for s in report["steps"] if s["key"] == "hello")
    assert hello["ok"] is False and hello["fix"]


def test_cli_user_error_is_one_line_without_traceback() -> None:
    run = subprocess.run(
        [sys.executable, "-m", "mocapbench.daemon.cli", "doctor", "natnet", "-o", "nonsense=1"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert run.returncode == 2
    assert "Traceback" not in run.stderr and "nonsense" in run.stderr
