"""``mocapbench emulate dtrack`` received by the DTrack client, as an integrator would use it."""

from __future__ import annotations

import asyncio
import subprocess
import sys

import numpy as np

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
