"""``mocapbench emulate natnet`` as a user runs it: a process serving until Ctrl-C."""

from __future__ import annotations

import asyncio
import re
import signal
import socket
import subprocess
import sys

import pytest

from mocapbench.adapters.mocap.natnet.client import NatNetSource

CLI = [sys.executable, "-c", "from mocapbench.daemon.cli import main; main()"]


def wait_for_banner(server: subprocess.Popen[str], pattern: str) -> str:
    """Read the process's stderr up to the line that says it serves (start-up takes seconds
    on a loaded machine; a fixed sleep would race it)."""
    assert server.stderr is not None
    seen = ""
    while not re.search(pattern, seen):
        line = server.stderr.readline()
        assert line, f"the emulator ended before serving: {seen}"
        seen += line
    return seen


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def test_an_unknown_walker_profile_is_one_line_and_exit_2():
    done = subprocess.run(
        [*CLI, "emulate", "natnet", "--profile", "nonsense", "--command-port", str(free_port())],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert "nonsense" in done.stderr


def test_an_unsupported_bitstream_is_one_line_and_exit_2():
    done = subprocess.run(
        [*CLI, "emulate", "natnet", "--bitstream", "2.9"],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert done.returncode == 2
    assert "--bitstream must be one of 2.10, 3.0, 3.1, 4.0, 4.1" in done.stderr
    assert "Traceback" not in done.stderr


@pytest.mark.parametrize("mode", [["--unicast"], ["--multicast", "239.255.42.98"]])
def test_emulate_natnet_streams_the_walker_until_ctrl_c(mode):
    command_port, data_port = free_port(), free_port()
    args = ["--command-port", str(command_port), "--data-port", str(data_port), "--rate", "240"]
    server = subprocess.Popen(
        [*CLI, "emulate", "natnet", *args, *mode], stderr=subprocess.PIPE, text=True
    )
    try:
        banner = wait_for_banner(server, r"NatNet .* emulator on")

        async def receive() -> tuple[int, int]:
            async with NatNetSource(command_port=command_port, timeout_s=5) as src:
                assert src.skeleton is not None
                n = 0
                async for frame in src.frames():
                    assert frame.position.shape == (src.skeleton.n_joints, 3)
                    n += 1
                    if n == 48:
                        return n, src.skeleton.n_joints
            return n, 0

        n, joints = asyncio.run(asyncio.wait_for(receive(), 20))
        assert n == 48 and joints > 1
    finally:
        server.send_signal(signal.SIGINT)
        _, rest = server.communicate(timeout=10)
    stderr = banner + rest
    assert server.returncode == 0, stderr
    assert "stopped after" in stderr and "Traceback" not in stderr
