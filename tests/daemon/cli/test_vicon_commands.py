"""``mocapbench emulate vicon`` as a user runs it: a process serving until Ctrl-C."""

from __future__ import annotations

import asyncio
import signal
import socket
import subprocess
import sys
import time

from mocapbench.adapters.mocap.vicon import ViconSource

CLI = [sys.executable, "-c", "from mocapbench.daemon.cli import main; main()"]


def free_tcp_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def test_an_unknown_walker_skeleton_is_one_line_and_exit_2() -> None:
    done = subprocess.run(
        [*CLI, "emulate", "vicon", "--skeleton", "nonsense", "--port", str(free_tcp_port())],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert "nonsense" in done.stderr


def test_a_port_in_use_is_one_line_and_exit_2() -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        done = subprocess.run(
            [*CLI, "emulate", "vicon", "--port", str(port)],
            capture_output=True,
            text=True,
            timeout=30,
        )
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert f"cannot serve DataStream on 127.0.0.1:{port}" in done.stderr


def test_emulate_vicon_streams_the_walker_until_ctrl_c() -> None:
    port = free_tcp_port()
    server = subprocess.Popen(
        [*CLI, "emulate", "vicon", "--port", str(port), "--rate", "200", "--subject", "Ann"],
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 20

        async def receive() -> tuple[list[str], int, int]:
            while True:  # the process needs a moment for its imports
                try:
                    async with ViconSource("127.0.0.1", port) as source:
                        count = 0
                        async for _ in source.frames():
                            count += 1
                            if count == 50:
                                break
                        assert source.skeleton is not None
                        return source.subjects, source.skeleton.n_joints, count
                except Exception:
                    if time.monotonic() > deadline:
                        raise
                    await asyncio.sleep(0.2)

        subjects, joints, count = asyncio.run(receive())
        assert subjects == ["Ann"] and joints > 10 and count == 50
    finally:
        server.send_signal(signal.SIGINT)
        _, stderr = server.communicate(timeout=20)
    assert server.returncode == 0, stderr
    assert "Vicon DataStream emulator on 127.0.0.1" in stderr and "stopped after" in stderr


def test_emulate_vicon_tracker_sends_the_requested_frames() -> None:
    from mocapbench.adapters.mocap.vicon import ViconTrackerSource

    async def main() -> tuple[int, str]:
        async with ViconTrackerSource("udp://127.0.0.1:0", skeleton="vicon") as source:
            port = source.local_address[1]
            args = ["--port", str(port), "--rate", "100", "--count", "30"]
            process = await asyncio.create_subprocess_exec(
                *CLI, "emulate", "vicon-tracker", *args, stderr=asyncio.subprocess.PIPE
            )
            got = 0

            async def gather() -> None:
                nonlocal got
                async for frame in source.frames():
                    got += 1
                    assert frame.valid.all()
                    if frame.frame_number == 29:
                        return

            await asyncio.wait_for(gather(), 30)
            _, stderr = await process.communicate()
            assert process.returncode == 0
            return got, stderr.decode()

    got, stderr = asyncio.run(main())
    assert got == 30 and "sent 30 frames" in stderr
