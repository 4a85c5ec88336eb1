"""``mocapbench adapter`` as a lab runs it: a real emulator, the adapter process, and a
ZmqSource in the test; the adapter killed with SIGKILL must be noticed within the silence."""

from __future__ import annotations

import asyncio
import os
import queue
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

import pytest
import zmq

from mocapbench.adapters.mocap.source import SourceError, source_factory
from mocapbench.adapters.mocap.zmq import ZmqSource
from mocapbench.daemon.cli.adapter_commands import parse_options
from mocapbench.motion import MocapbenchError

CLI = [sys.executable, "-c", "from mocapbench.daemon.cli import main; main()"]


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def run_cli(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=timeout)


class Process:
    """A CLI process whose stderr is read line by line in a thread (never blocks the test)."""

    def __init__(self, *args: str) -> None:
        self.popen = subprocess.Popen(
            [*CLI, *args], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True
        )
        self.lines: queue.Queue[str] = queue.Queue()
        self.seen: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.popen.stderr is not None
        for line in self.popen.stderr:
            self.lines.put(line)

    def wait_for(self, pattern: str, timeout: float = 30.0) -> re.Match[str]:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=0.2)
            except queue.Empty:
                if self.popen.poll() is not None and self.lines.empty():
                    break
                continue
            self.seen.append(line)
            found = re.search(pattern, line)
            if found:
                return found
        raise AssertionError(f"no line matching {pattern!r}; stderr so far: {''.join(self.seen)}")

    def rest(self) -> str:
        while not self.lines.empty():
            self.seen.append(self.lines.get())
        return "".join(self.seen)

    def stop(self) -> None:
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGINT)
            try:
                self.popen.wait(10)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait(10)


@contextmanager
def processes() -> Iterator[list[Process]]:
    started: list[Process] = []
    try:
        yield started
    finally:
        for process in reversed(started):
            process.stop()


def emulator_and_adapter(
    vendor: str, started: list[Process], extra: tuple[str, ...] = ()
) -> tuple[Process, str]:
    """A real vendor emulator and ``mocapbench adapter`` for it (with ``extra`` arguments);
    returns the bus endpoint."""
    if vendor == "dtrack":
        port = free_udp_port()
        started.append(
            Process("emulate", "dtrack", "--to", f"udp://127.0.0.1:{port}", "--rate", "250")
        )
        options = ["-o", f"listen=udp://127.0.0.1:{port}"]
    else:
        command, data = free_udp_port(), free_udp_port()
        ports = ["--command-port", str(command), "--data-port", str(data)]
        started.append(Process("emulate", "natnet", "--unicast", *ports, "--rate", "240"))
        started[-1].wait_for("NatNet .* emulator on")
        options = ["-o", f"command_port={command}", "-o", "timeout_s=5"]
    adapter = Process(
        "adapter",
        vendor,
        *options,
        "--publish",
        "tcp://127.0.0.1:*",
        "--status-every",
        "0.2",
        *extra,
    )
    started.append(adapter)
    found = adapter.wait_for(r"on (tcp://127\.0\.0\.1:\d+)")
    return adapter, found.group(1)


@pytest.mark.parametrize("vendor", ["dtrack", "natnet"])
def test_a_killed_adapter_is_reported_lost_within_the_silence_timeout(vendor):
    with processes() as started:
        adapter, endpoint = emulator_and_adapter(vendor, started)

        async def receive_then_kill() -> tuple[list[int], ZmqSource, float, str]:
            source = ZmqSource(endpoint, vendor, silence_s=1.0, connect_timeout_s=30.0)
            numbers: list[int] = []
            async with source:
                killed_at = 0.0
                with pytest.raises(SourceError) as raised:
                    async for frame in source.frames():
                        numbers.append(frame.frame_number)
                        if len(numbers) == 100:
                            os.kill(adapter.popen.pid, signal.SIGKILL)
                            killed_at = time.monotonic()
                noticed = time.monotonic() - killed_at
            return numbers, source, noticed, str(raised.value)

        numbers, source, noticed, message = asyncio.run(asyncio.wait_for(receive_then_kill(), 60))
        assert adapter.popen.wait(10) == -signal.SIGKILL
    assert source.skeleton is not None and source.skeleton.n_joints > 1
    assert source.skeleton_info["source_kind"] == vendor
    assert len(numbers) >= 100 and numbers == sorted(numbers)  # vendor frame numbers kept
    assert source.remote_status is not None and source.remote_status["state"] == "streaming"
    assert source.remote_status["health"]["frames"] > 0
    assert "went silent" in message and "1 s" in message
    assert noticed < 1.0 + 10.0  # the silence timeout plus generous scheduling slack


def test_ctrl_c_ends_the_subscribers_stream_cleanly_and_exits_0():
    with processes() as started:
        adapter, endpoint = emulator_and_adapter("dtrack", started)

        async def receive_then_interrupt() -> int:
            n = 0
            async with ZmqSource(endpoint, "dtrack", silence_s=30.0, connect_timeout_s=30) as src:
                async for _ in src.frames():
                    n += 1
                    if n == 20:
                        adapter.popen.send_signal(signal.SIGINT)
            return n  # the stream ended (source_ended event), no silence needed

        n = asyncio.run(asyncio.wait_for(receive_then_interrupt(), 25))
        assert adapter.popen.wait(10) == 0
        adapter.wait_for(r"stopped after \d+ frames \(the adapter was stopped\)")
    assert n >= 20
    assert "Traceback" not in adapter.rest()


def test_an_endpoint_in_use_is_one_line_and_exit_2():
    holder = zmq.Context.instance().socket(zmq.PUB)
    holder.bind("tcp://127.0.0.1:*")
    try:
        endpoint = holder.getsockopt_string(zmq.LAST_ENDPOINT)
        done = run_cli("adapter", "dtrack", "-o", "listen=udp://127.0.0.1:0", "--publish", endpoint)
    finally:
        holder.close(0)
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert f"cannot publish on {endpoint}: Address already in use" in done.stderr


def test_a_source_that_cannot_connect_is_one_line_and_exit_2():
    done = run_cli(
        "adapter",
        "natnet",
        "-o",
        f"command_port={free_udp_port()}",
        "-o",
        "timeout_s=0.5",
        "--publish",
        "tcp://127.0.0.1:*",
    )
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert "error: no server info from NatNet server" in done.stderr
    assert "publishing" not in done.stderr  # announced only once the source streams


def test_a_bad_option_is_one_line_and_exit_2():
    done = run_cli("adapter", "dtrack", "-o", "colour=red", "--publish", "tcp://127.0.0.1:*")
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert "--option colour: not an option of this source; it takes body," in done.stderr


def test_options_are_typed_by_the_source_signature():
    dtrack = source_factory("dtrack")
    assert parse_options(dtrack, ["listen=udp://1.2.3.4:5", "human_id=2", "queue-size=8"]) == {
        "listen": "udp://1.2.3.4:5",
        "human_id": 2,
        "queue_size": 8,
    }
    natnet = source_factory("natnet")
    typed = parse_options(natnet, ["timeout_s=2", "multicast=false", "server=10.0.0.1"])
    assert typed == {"timeout_s": 2.0, "multicast": False, "server": "10.0.0.1"}
    assert isinstance(typed["timeout_s"], float)
    for pairs, says in [
        (["human_id=abc"], "--option value 'abc': expected int"),
        (["listen"], "--option 'listen': expected KEY=VALUE"),
        (["colour=red"], "--option colour: not an option of this source"),
    ]:
        with pytest.raises(MocapbenchError, match=re.escape(says)):
            parse_options(dtrack, pairs)


def test_an_unknown_source_lists_the_known_ones():
    done = run_cli("adapter", "nonsense", "--publish", "tcp://127.0.0.1:*")
    assert done.returncode == 2
    assert "unknown mocap source 'nonsense'; known sources:" in done.stderr
    assert "dtrack" in done.stderr and "zmq" in done.stderr


def test_source_options_come_from_the_lab_profile_and_the_flags_override_them(tmp_path):
    profile = tmp_path / "lab.toml"
    profile.write_text('[sources.dtrack]\nlisten = "udp://10.255.255.1:5000"\n')
    done = run_cli("adapter", "dtrack", "--config", str(profile), "--publish", "tcp://127.0.0.1:*")
    assert done.returncode == 2 and "cannot listen on udp://10.255.255.1:5000" in done.stderr
    done = run_cli(
        "adapter",
        "dtrack",
        "--config",
        str(profile),
        "-o",
        "listen=udp://10.255.255.2:5001",
        "--publish",
        "tcp://127.0.0.1:*",
    )
    assert done.returncode == 2 and "cannot listen on udp://10.255.255.2:5001" in done.stderr
