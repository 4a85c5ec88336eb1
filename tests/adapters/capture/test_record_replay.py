"""Recorder and timed replay on loopback, through the real DTrack client stack."""

from __future__ import annotations

import asyncio
import socket
import threading
import time
from pathlib import Path

import numpy as np

from mocapbench.adapters.capture.packets import UdpDatagram
from mocapbench.adapters.capture.pcap import read_udp
from mocapbench.adapters.capture.recorder import UdpRecorder
from mocapbench.adapters.capture.replay import replay
from mocapbench.adapters.mocap.dtrack import DTrackEmulator, DTrackSource, load_body
from mocapbench.adapters.net import open_udp_sender
from mocapbench.motion import Frame

BODY = load_body()


def body_frames(n: int) -> list[Frame]:
    """Frames of the body at rest, moving along X (enough to tell frames apart)."""
    frames = []
    for k in range(n):
        position = np.tile([0.01 * k, 0.0, 1.0], (BODY.skeleton.n_joints, 1))
        orientation = np.tile([0.0, 0.0, 0.0, 1.0], (BODY.skeleton.n_joints, 1))
        frames.append(Frame(k, k / 100, 0, position, orientation, np.ones(len(position), bool)))
    return frames


def test_record_emulator_then_replay_into_the_client(tmp_path: Path) -> None:
    path = tmp_path / "session.pcapng"
    n = 40

    async def record() -> tuple[str, int]:
        async with UdpRecorder(path, ("127.0.0.1", 0)) as recorder:
            emulator = DTrackEmulator(
                recorder.local_address, BODY, iter(body_frames(n)), rate_hz=100
            )
            await asyncio.gather(emulator.run(), recorder.run(duration_s=5, max_packets=n))
            return recorder.local_address

    recorded_to = asyncio.run(record())
    capture = read_udp(path)
    assert len(capture.datagrams) == n and not capture.truncated
    assert {d.destination for d in capture.datagrams} == {recorded_to}
    gaps = np.diff([d.timestamp_ns for d in capture.datagrams]) / 1e6
    assert 5 < float(np.median(gaps)) < 15  # recorded at 100 Hz

    async def consume() -> tuple[list[Frame], float]:
        async with DTrackSource("udp://127.0.0.1:0") as source:
            report_box = []
            sender = threading.Thread(
                target=lambda: report_box.append(
                    replay(capture.datagrams, source.local_address, speed=2.0)
                )
            )
            start = time.monotonic()
            sender.start()
            frames = [f async for f in _take(source, n)]
            elapsed = time.monotonic() - start
            sender.join()
            assert report_box[0].sent == n
            return frames, elapsed

    frames, elapsed = asyncio.run(consume())
    assert [f.frame_number for f in frames] == list(range(1, n + 1))
    np.testing.assert_allclose([f.position[0, 0] for f in frames], 0.01 * np.arange(n), atol=1e-6)
    assert 0.18 < elapsed < 2.0  # 0.39 s of capture at 2x: 0.195 s, plus a loaded machine


async def _take(source: DTrackSource, n: int):  # type: ignore[no-untyped-def]
    async for frame in source.frames():
        yield frame
        n -= 1
        if n == 0:
            return


def test_replay_keeps_the_original_timing_within_a_millisecond() -> None:
    datagrams = [
        UdpDatagram(1_000_000_000 + k * 2_000_000, ("10.0.0.1", 1), ("10.0.0.2", 2), b"x")
        for k in range(200)
    ]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sink:
        sink.bind(("127.0.0.1", 0))
        report = replay(datagrams, sink.getsockname())
    assert report.sent == 200
    # Generous bounds for shared CI cores (benchmarks/capture.py measures the tail): sleeping
    # gap by gap instead of to each deadline drifts by ~0.1 ms a packet, 20 ms by the end.
    assert report.error_percentile_ms(50) < 1.0
    assert report.error_percentile_ms(99) < 10.0


def test_loop_replays_the_capture_again_until_stopped() -> None:
    datagrams = [
        UdpDatagram(k * 1_000_000, ("10.0.0.1", 1), ("10.0.0.2", 2), bytes([k])) for k in range(5)
    ]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sink:
        sink.bind(("127.0.0.1", 0))
        sink.settimeout(2)
        report = replay(datagrams, sink.getsockname(), loop=True, max_loops=3)
        received = [sink.recv(10) for _ in range(15)]
    assert (report.sent, report.loops) == (15, 3)
    assert received == [bytes([k]) for k in range(5)] * 3


def test_recorder_joins_a_multicast_group_and_keeps_the_group_as_destination(
    tmp_path: Path,
) -> None:
    group = "239.255.42.78"
    path = tmp_path / "group.pcapng"

    async def record() -> int:
        async with UdpRecorder(path, (group, 0), interface="127.0.0.1") as recorder:
            port = recorder.local_address[1]
            with open_udp_sender((group, port), "127.0.0.1") as sender:
                for k in range(5):
                    sender.sendto(bytes([k]), (group, port))
            await recorder.run(duration_s=3, max_packets=5)
            return port

    port = asyncio.run(record())
    capture = read_udp(path)
    assert [d.payload for d in capture.datagrams] == [bytes([k]) for k in range(5)]
    assert {d.destination for d in capture.datagrams} == {(group, port)}
