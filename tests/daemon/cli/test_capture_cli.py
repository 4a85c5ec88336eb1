"""``mocapbench record | replay | decode`` as a user runs them (real processes and sockets)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mocapbench.adapters.capture.pcap import PcapngWriter, read_udp
from mocapbench.adapters.mocap.dtrack.codec import DTrackFrame, Marker, encode

CLI = [sys.executable, "-c", "from mocapbench.daemon.cli import main; main()"]


def run_cli(*args: str, timeout: float = 30) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=timeout)


def dtrack_payload(counter: int) -> bytes:
    return encode(
        DTrackFrame(
            frame_counter=counter,
            timestamp=10.0 + counter,
            markers=(Marker(1, 1.0, (1.0, 2.0, 3.0)),),
        )
    )


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def test_decode_a_dtrack_text_file_prints_one_object_per_frame(tmp_path: Path) -> None:
    text = tmp_path / "frames.txt"
    text.write_bytes(b"fr 1\nts 1.5\n3d 0\nfr 2\nts 1.6\nst [st] [/]\n3d 0\nfr 4\n6dcal 0\n")
    result = run_cli("decode", "--vendor", "dtrack", str(text), "--jsonl")
    assert result.returncode == 0, result.stderr
    objects = [json.loads(line) for line in result.stdout.splitlines()]
    assert [o["frame_counter"] for o in objects] == [1, 2, 4]
    assert objects[0] == {"frame_counter": 1, "timestamp": 1.5, "markers": []}
    summary = json.loads(result.stderr.strip().splitlines()[-1])
    assert (summary["messages"], summary["dropped"]) == (3, 1)
    assert summary["ignored_lines"] == {"st": 1}
    assert objects[1]["ignored_lines"] == ["st"]


def test_decode_a_single_payload_keeps_wire_units(tmp_path: Path) -> None:
    payload = tmp_path / "one.bin"
    payload.write_bytes(dtrack_payload(9))
    result = run_cli("decode", "--vendor", "dtrack", str(payload), "--jsonl")
    (obj,) = [json.loads(line) for line in result.stdout.splitlines()]
    assert obj["markers"] == [{"id": 1, "quality": 1.0, "position": [1.0, 2.0, 3.0]}]  # mm


def test_decode_a_capture_skips_and_counts_what_is_not_dtrack(tmp_path: Path) -> None:
    path = tmp_path / "mixed.pcapng"
    with open(path, "wb") as stream:
        writer = PcapngWriter(stream)
        writer.write_udp(dtrack_payload(1), ("10.0.0.1", 50107), ("10.0.0.2", 5000), 1)
        writer.write_packet(bytes(12) + b"\x08\x06" + bytes(28), 2)  # ARP: not UDP
        writer.write_udp(b"6d 1 [broken", ("10.0.0.1", 50107), ("10.0.0.2", 5000), 3)
        writer.write_udp(dtrack_payload(2), ("10.0.0.1", 50107), ("10.0.0.2", 5000), 4)
    result = run_cli("decode", "--vendor", "dtrack", str(path), "--jsonl")
    assert result.returncode == 0, result.stderr
    assert [json.loads(x)["frame_counter"] for x in result.stdout.splitlines()] == [1, 2]
    summary = json.loads(result.stderr.strip().splitlines()[-1])
    assert (summary["not_udp"], summary["undecodable"], summary["messages"]) == (1, 1, 2)


def test_a_malformed_payload_is_one_line_and_exit_2(tmp_path: Path) -> None:
    bad = tmp_path / "bad.bin"
    bad.write_bytes(b"6d 1 [0 1.0][1 2 3]\n")
    result = run_cli("decode", "--vendor", "dtrack", str(bad))
    assert result.returncode == 2
    assert "fewer blocks" in result.stderr and "Traceback" not in result.stderr
    unknown = run_cli("decode", "--vendor", "nosuch", str(bad))
    assert unknown.returncode == 2 and "natnet, dtrack" in unknown.stderr


def test_kill_9_of_the_recorder_loses_nothing_that_had_arrived(tmp_path: Path) -> None:
    port = free_udp_port()
    output = tmp_path / "live.pcapng"
    recorder = subprocess.Popen(
        [*CLI, "record", "--listen", f"udp://127.0.0.1:{port}", "-o", str(output)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        deadline = time.monotonic() + 20
        while not (output.exists() and output.stat().st_size > 0):
            assert time.monotonic() < deadline, "recorder did not start"
            assert recorder.poll() is None, recorder.stderr.read() if recorder.stderr else ""
            time.sleep(0.05)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sender:
            for k in range(200):
                sender.sendto(dtrack_payload(k), ("127.0.0.1", port))
                time.sleep(0.001)
        time.sleep(0.5)  # well under the one second that may be lost
    finally:
        os.kill(recorder.pid, signal.SIGKILL)
        recorder.wait(10)
        if recorder.stderr:
            recorder.stderr.close()
    capture = read_udp(output)
    assert not capture.truncated
    assert [d.payload for d in capture.datagrams] == [dtrack_payload(k) for k in range(200)]
    if shutil.which("tshark"):  # tshark reads the file a kill -9 left behind
        shown = subprocess.run(
            ["tshark", "-r", str(output)], capture_output=True, text=True, timeout=60, check=True
        )
        assert len(shown.stdout.splitlines()) == 200


def test_replay_command_sends_the_capture_to_an_address(tmp_path: Path) -> None:
    path = tmp_path / "short.pcapng"
    with open(path, "wb") as stream:
        writer = PcapngWriter(stream)
        for k in range(20):
            writer.write_udp(dtrack_payload(k), ("10.0.0.1", 1), ("10.0.0.2", 5000), k * 2_000_000)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sink:
        sink.bind(("127.0.0.1", 0))
        sink.settimeout(10)
        port = sink.getsockname()[1]
        result = run_cli("replay", str(path), "--to", f"udp://127.0.0.1:{port}", "--speed", "2")
        assert result.returncode == 0, result.stderr
        received = [sink.recv(2048) for _ in range(20)]
    assert received == [dtrack_payload(k) for k in range(20)]
    assert "sent 20 datagrams" in result.stderr and "p99" in result.stderr


@pytest.mark.parametrize("url", ["tcp://x:1", "udp://host", "udp://host:99999"])
def test_bad_addresses_are_user_errors(tmp_path: Path, url: str) -> None:
    result = run_cli("record", "--listen", url, "-o", str(tmp_path / "x.pcapng"), "--count", "1")
    assert result.returncode == 2 and "Traceback" not in result.stderr


def test_decode_stops_quietly_when_the_reader_does(tmp_path: Path) -> None:
    path = tmp_path / "long.pcapng"
    with open(path, "wb") as stream:
        writer = PcapngWriter(stream)
        for k in range(3000):  # far more output than a pipe buffers
            writer.write_udp(dtrack_payload(k), ("10.0.0.1", 1), ("10.0.0.2", 5000), k)
    process = subprocess.Popen(
        [*CLI, "decode", "--vendor", "dtrack", str(path), "--jsonl"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    assert process.stdout is not None and process.stderr is not None
    first = json.loads(process.stdout.readline())
    process.stdout.close()  # as `| head -1` does
    stderr = process.stderr.read().decode()
    assert process.wait(30) == 0, stderr
    assert first["frame_counter"] == 0
    assert "Traceback" not in stderr and "stopped by the reader" in stderr


@pytest.mark.fixtures
def test_decode_natnet_capture_of_the_real_motive_packets(tmp_path: Path) -> None:
    from fixture_paths import SHARED_FIXTURES, require_fixtures

    natnet = require_fixtures(SHARED_FIXTURES / "natnet")
    path = tmp_path / "motive.pcapng"
    with open(path, "wb") as stream:
        writer = PcapngWriter(stream)
        server_info = (natnet / "serverinfo_packet_v3.bin").read_bytes()
        frame = (natnet / "mocapframe_packet_v3.bin").read_bytes()
        writer.write_udp(server_info, ("192.168.0.106", 1510), ("192.168.0.10", 51000), 1)
        writer.write_packet(bytes(12) + b"\x08\x06" + bytes(28), 2)  # ARP: not UDP
        writer.write_udp(b"\x07\x00\xff\xff", ("192.168.0.106", 1511), ("239.255.42.99", 1511), 3)
        writer.write_udp(frame, ("192.168.0.106", 1511), ("239.255.42.99", 1511), 4)
    result = run_cli("decode", "--vendor", "natnet", str(path), "--jsonl")
    assert result.returncode == 0, result.stderr
    frames = [o for o in map(json.loads, result.stdout.splitlines()) if o.get("frame") == 162734]
    (decoded,) = frames
    (body,) = decoded["rigid_bodies"]
    assert body["id"] == 2 and body["tracking_valid"]
    assert body["position"] == pytest.approx([0.1744466, 1.4471314, -0.7343040], abs=1e-7)
    # PROVENANCE: transmit 1416497748722, received 1416497745808, clock 3 312 787 Hz
    assert decoded["software_latency_ms"] == pytest.approx(2914 / 3312787 * 1000)
    summary = json.loads(result.stderr.strip().splitlines()[-1])
    assert (summary["not_udp"], summary["undecodable"]) == (1, 1)
