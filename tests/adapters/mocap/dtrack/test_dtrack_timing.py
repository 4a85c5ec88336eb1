"""Table 1's timing measured back over a real socket: the DTrack emulator's controller clock
runs +50 ppm fast, jumps once, and each datagram is held a known delay plus a known uniform
jitter; the client records to a frames file and the timing of that file must give them back."""

from __future__ import annotations

import asyncio
import itertools
import socket

import numpy as np
import pytest
from dtrack_motion import swinging_frames

from mocapbench.adapters.capture.framefile import read_frame_file
from mocapbench.adapters.capture.source_recorder import SourceRecorder
from mocapbench.adapters.mocap.dtrack import DTrackEmulator, DTrackSource, load_body
from mocapbench.daemon.emulated import free_port
from mocapbench.daemon.timing import recording_timing, timing_text

BODY = load_body()
RATE = 200.0
FRAMES = 7000  # 35 s: at a load of 8 on 2 cores, 25 s once read +27 ppm
DELAY_S, JITTER_S, JUMP_S, JUMP_AT = 0.005, 0.003, 0.2, 2000


def test_drift_jump_delay_and_jitter_of_an_emulated_controller_are_measured_back(
    tmp_path,  # type: ignore[no-untyped-def]
) -> None:
    poses = list(itertools.islice(swinging_frames(BODY.skeleton), 50))
    path = tmp_path / "dtrack.mcf"

    async def main() -> list[tuple[int, int]]:
        port = free_port(socket.SOCK_DGRAM)
        source = DTrackSource(f"udp://127.0.0.1:{port}", rate_hz=RATE)
        recorder = SourceRecorder(source, path)
        recording = asyncio.create_task(recorder.run(max_frames=FRAMES))
        await asyncio.sleep(0.3)  # the socket is open
        emulator = DTrackEmulator(
            ("127.0.0.1", port),
            BODY,
            itertools.cycle(poses),
            rate_hz=RATE,
            clock_drift_ppm=50.0,
            clock_jump_s=JUMP_S,
            clock_jump_at=JUMP_AT,
            delay_s=DELAY_S,
            delay_jitter_s=JITTER_S,
            log_sends=True,
        )
        await emulator.run(max_frames=FRAMES)
        await asyncio.wait_for(recording, 5.0)
        assert emulator.send_log is not None
        return emulator.send_log

    log = np.array(asyncio.run(main()), dtype=np.int64)
    # the oracle: when each datagram was due (its frame's time on the drifting clock) and
    # when it really left, the injected hold plus the emulator's own lateness on this host
    held = (log[:, 1] - log[:, 0]) * 1e-9
    assert held.min() >= DELAY_S
    timing = recording_timing(read_frame_file(path))
    print(timing_text(timing))
    assert timing["frames"] == FRAMES and timing["dropped"] == 0
    assert timing["clock"] == "timestamp"
    # the injected truth, within what a loaded 2-core loopback allows (docs/timing.md)
    assert timing["drift_ppm"] == pytest.approx(50.0, abs=20.0)
    assert timing["jumps"] == 1 and timing["resets"] == 0
    jump = timing["segments"][1]
    assert jump["first_frame"] == 1 + JUMP_AT  # DTrack's frame counter starts at 1
    assert jump["jump_s"] == pytest.approx(JUMP_S, abs=1e-4)
    # same machine, same wall clock: the least latency is the least hold plus loopback
    floor = held[:JUMP_AT].min() * 1e3
    assert floor <= timing["latency_floor_ms"] < floor + 0.3
    # the latency of each frame is how long it was held (plus loopback, tens of us)
    held_ms = held[:JUMP_AT] * 1e3
    truth = np.percentile(held_ms, [50, 95, 99])
    latency = timing["latency"]
    measured = [latency["p50_ms"], latency["p95_ms"], latency["p99_ms"]]
    print("held p50/p95/p99 ms:", truth, "latency measured:", measured)
    assert measured == pytest.approx(truth, abs=0.3)
    # the jitter is the delay above the envelope, which runs through the window minima
    jitter = timing["transport_jitter"]
    truth = np.percentile((held - held.min()) * 1e3, [50, 95, 99])
    measured = [jitter["p50_ms"], jitter["p95_ms"], jitter["p99_ms"]]
    print("held above the least p50/p95/p99 ms:", truth, "jitter measured:", measured)
    assert measured == pytest.approx(truth, abs=0.4)
    assert timing["measured_rate_hz"] == pytest.approx(RATE * (1 + 50e-6), rel=2e-5)
