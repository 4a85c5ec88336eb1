"""``mocapbench emulate <vendor> --time-scale K``: faster than real time, refused when not > 0."""

from __future__ import annotations

import asyncio
import subprocess
import sys

import numpy as np
import pytest

from mocapbench.adapters.mocap.dtrack import DTrackSource

CLI = [sys.executable, "-c", "from mocapbench.daemon.cli import main; main()"]


@pytest.mark.parametrize(
    "vendor", ["dtrack", "natnet", "vicon", "vicon-tracker", "qualisys", "captury", "treadmill"]
)
def test_a_time_scale_that_is_not_positive_is_one_clear_line(vendor: str) -> None:
    result = subprocess.run(
        [*CLI, "emulate", vendor, "--time-scale", "0"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert result.returncode == 2, result.stderr
    assert "time_scale must be > 0" in result.stderr and "Traceback" not in result.stderr


def test_emulate_dtrack_four_times_faster_than_real_time() -> None:
    async def main() -> tuple[list, int, str]:
        async with DTrackSource("udp://127.0.0.1:0") as source:
            port = source.local_address[1]
            emulator = await asyncio.create_subprocess_exec(
                *CLI, "emulate", "dtrack", "--to", f"udp://127.0.0.1:{port}",
                "--rate", "50", "--count", "101", "--time-scale", "4",
                stderr=asyncio.subprocess.PIPE,
            )  # fmt: skip
            frames = []
            async for frame in source.frames():
                frames.append(frame)
                if len(frames) == 101:
                    break
            _, stderr = await asyncio.wait_for(emulator.communicate(), 30)
            return frames, emulator.returncode or 0, stderr.decode()

    frames, status, stderr = asyncio.run(asyncio.wait_for(main(), 60))
    assert status == 0, stderr
    assert [f.frame_number for f in frames] == list(range(1, 102))
    np.testing.assert_allclose(np.diff([f.source_time for f in frames]), 0.02, atol=2e-6)
    wall_s = (frames[-1].host_time_ns - frames[0].host_time_ns) * 1e-9
    assert wall_s < 1.2  # 2 s of session time
