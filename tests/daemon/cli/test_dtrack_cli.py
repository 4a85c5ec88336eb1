"""``mocapbench emulate dtrack`` received by the DTrack client, as an integrator would use it."""

from __future__ import annotations

import asyncio
import subprocess
import sys

import numpy as np
import pytest

from mocapbench.adapters.mocap.dtrack import DTrackSource

CLI = [sys.executable, "-c", "from mocapbench.daemon.cli import main; main()"]


def test_emulate_dtrack_streams_the_walker_to_the_client() -> None:
    async def main() -> tuple[list, int, str]:
        async with DTrackSource("udp://127.0.0.1:0") as source:
            port = source.local_address[1]
            emulator = await asyncio.create_subprocess_exec(
                *CLI, "emulate", "dtrack", "--to", f"udp://127.0.0.1:{port}",
                "--rate", "120", "--count", "60", "--profile", "ideal",
                stderr=asyncio.subprocess.PIPE,
            )  # fmt: skip
            frames = []
            async for frame in source.frames():
                frames.append(frame)
                if len(frames) == 60:
                    break
            _, stderr = await asyncio.wait_for(emulator.communicate(), 30)
            return frames, emulator.returncode or 0, stderr.decode()

    frames, status, stderr = asyncio.run(asyncio.wait_for(main(), 60))
    assert status == 0, stderr
    assert "sent 60 frames" in stderr
    assert [f.frame_number for f in frames] == list(range(1, 61))
    pelvis_height = np.array([f.position[0, 2] for f in frames])
    assert np.all((pelvis_height > 0.8) & (pelvis_height < 1.2))  # metres, Z up
    assert all(f.valid.all() for f in frames)


def test_emulate_dtrack_rejects_a_bad_target() -> None:
    result = subprocess.run(
        [*CLI, "emulate", "dtrack", "--to", "udp://127.0.0.1", "--count", "1"],
        capture_output=True, text=True, timeout=30,
    )  # fmt: skip
    assert result.returncode == 2 and "Traceback" not in result.stderr


def test_injected_clock_faults_are_measured_back_by_record_and_timing(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """The operator's path: `emulate dtrack` with a fast clock, a jump and a delay,
    `record --source dtrack`, then `timing FILE.mcf --json` gives them back (docs/timing.md)."""
    import json
    import socket
    import time

    from mocapbench.daemon.emulated import free_port

    port = free_port(socket.SOCK_DGRAM)
    out = tmp_path / "dtrack.mcf"
    recorder = subprocess.Popen(
        [*CLI, "record", "--source", "dtrack", "-O", f"listen=udp://127.0.0.1:{port}",
         "-O", "rate_hz=200", "--duration", "30", "--count", "2000", "-o", str(out)],
        stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        time.sleep(3.0)  # the recorder's socket is open (frames before it are simply not seen)
        emulator = subprocess.run(
            [*CLI, "emulate", "dtrack", "--to", f"udp://127.0.0.1:{port}", "--rate", "200",
             "--count", "2600", "--clock-drift-ppm", "1000", "--clock-jump-ms", "100",
             "--clock-jump-at", "1800", "--delay-ms", "3"],
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert emulator.returncode == 0, emulator.stderr
        _, stderr = recorder.communicate(timeout=30)
    finally:
        recorder.kill()
    assert recorder.returncode == 0, stderr
    result = subprocess.run(
        [*CLI, "timing", str(out), "--json"], capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 0, result.stderr
    timing = json.loads(result.stdout)
    assert timing["frames"] == 2000 and timing["clock"] == "timestamp"
    assert timing["drift_ppm"] == pytest.approx(1000.0, abs=30.0)
    assert timing["jumps"] == 1
    assert timing["segments"][1]["jump_s"] == pytest.approx(0.1, abs=1e-4)
    assert 3.0 <= timing["latency_floor_ms"] < 4.0  # the hold, plus loopback
