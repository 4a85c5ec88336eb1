"""``mocapbench emulate qualisys`` received by the ``qualisys`` source, as a lab would use it."""

from __future__ import annotations

import asyncio
import socket
import subprocess
import sys

import numpy as np

from mocapbench.adapters.mocap.qualisys import QualisysSource
from mocapbench.adapters.mocap.source import SourceError
from mocapbench.motion.walker import skeleton_template

CLI = [sys.executable, "-c", "from mocapbench.daemon.cli import main; main()"]


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


async def connect_when_up(port: int) -> QualisysSource:
    for _ in range(100):  # the command imports the walker before it listens
        source = QualisysSource("127.0.0.1", port, reconnect=False)
        try:
            return await source.__aenter__()
        except SourceError:
            await asyncio.sleep(0.1)
    raise AssertionError("the emulator never listened")


def test_emulate_qualisys_streams_the_walker_to_the_client() -> None:
    port = free_port()

    async def main() -> tuple[list, object, int, str]:
        emulator = await asyncio.create_subprocess_exec(
            *CLI, "emulate", "qualisys", "--port", str(port), "--rate", "200",
            "--count", "600", "--skeleton", "vicon", stderr=asyncio.subprocess.PIPE,
        )  # fmt: skip
        source = await connect_when_up(port)
        frames = []
        async for frame in source.frames():
            frames.append(frame)
            if len(frames) == 60:
                break
        skeleton = source.skeleton
        await source.__aexit__(None, None, None)
        _, stderr = await asyncio.wait_for(emulator.communicate(), 30)
        return frames, skeleton, emulator.returncode or 0, stderr.decode()

    frames, skeleton, status, stderr = asyncio.run(asyncio.wait_for(main(), 60))
    assert status == 0, stderr
    assert "stopped after 600 frames" in stderr
    assert skeleton.same_structure(skeleton_template("vicon"))
    numbers = [f.frame_number for f in frames]
    assert numbers == list(range(numbers[0], numbers[0] + 60))
    pelvis_height = np.array([f.position[0, 2] for f in frames])
    assert np.all((pelvis_height > 0.8) & (pelvis_height < 1.2))  # metres, Z up
    assert all(f.valid.all() for f in frames)


def test_emulate_qualisys_on_a_busy_port_says_so_in_one_line() -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        result = subprocess.run(
            [*CLI, "emulate", "qualisys", "--port", str(port), "--count", "1"],
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip
    assert result.returncode == 2
    assert f"cannot serve QTM RT on 127.0.0.1:{port}" in result.stderr
    assert "Traceback" not in result.stderr
