"""``mocapbench emulate captury`` received by the Captury client, as an integrator would use it."""

from __future__ import annotations

import asyncio
import re
import socket
import subprocess
import sys

import numpy as np

from mocapbench.adapters.mocap.captury import CapturySource

CLI = [sys.executable, "-c", "from mocapbench.daemon.cli import main; main()"]


def test_emulate_captury_streams_the_walker_to_the_client() -> None:
    async def main() -> tuple[list, int, str]:
        emulator = await asyncio.create_subprocess_exec(
            *CLI, "emulate", "captury", "--port", "0", "--rate", "120", "--count", "360",
            stderr=asyncio.subprocess.PIPE,
        )  # fmt: skip
        assert emulator.stderr is not None
        banner, found = "", None
        while found is None:  # log lines may come first
            line = (await asyncio.wait_for(emulator.stderr.readline(), 30)).decode()
            assert line, banner
            banner += line
            found = re.search(r"CapturyLive emulator on 127\.0\.0\.1:(\d+)", line)
        port = int(found.group(1))
        frames = []
        async with CapturySource("127.0.0.1", port) as source:
            async for frame in source.frames():
                frames.append(frame)
                if len(frames) == 60:
                    break
        _, rest = await asyncio.wait_for(emulator.communicate(), 30)
        return frames, emulator.returncode or 0, banner + rest.decode()

    frames, status, stderr = asyncio.run(asyncio.wait_for(main(), 60))
    assert status == 0, stderr
    assert "produced 360 poses" in stderr
    numbers = [f.frame_number for f in frames]
    assert numbers == list(range(numbers[0], numbers[0] + 60))
    pelvis_height = np.array([f.position[0, 2] for f in frames])
    assert np.all((pelvis_height > 0.8) & (pelvis_height < 1.2))  # metres, Z up


def test_emulate_captury_rejects_a_bad_layout_and_a_busy_port() -> None:
    result = subprocess.run(
        [*CLI, "emulate", "captury", "--joint-layout", "4", "--count", "1"],
        capture_output=True, text=True, timeout=30,
    )  # fmt: skip
    assert result.returncode == 2 and "--joint-layout" in result.stderr
    assert "Traceback" not in result.stderr
    with socket_in_use() as port:
        result = subprocess.run(
            [*CLI, "emulate", "captury", "--port", str(port), "--count", "1"],
            capture_output=True, text=True, timeout=30,
        )  # fmt: skip
    assert result.returncode == 2 and "cannot serve RemoteCaptury" in result.stderr
    assert "Traceback" not in result.stderr


class socket_in_use:
    """A listening TCP socket on a free port, for the duration of a ``with``."""

    def __enter__(self) -> int:
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen()
        return int(self.sock.getsockname()[1])

    def __exit__(self, *exc: object) -> None:
        self.sock.close()
