"""``mocapbench treadmill`` as a real subprocess against an emulated Modbus drive on loopback.

Includes the ``kill -9`` test: the controlling process dies mid-run and the *drive's* watchdog
must stop the belt.
"""

from __future__ import annotations

import asyncio
import os
import signal
import sys
import time
from pathlib import Path

import pytest

from mocapbench.adapters.treadmill.belt_model import BeltModel
from mocapbench.adapters.treadmill.modbus_emulator import ModbusDriveEmulator
from mocapbench.adapters.treadmill.modbus_map import ModbusRegisterMap
from mocapbench.adapters.treadmill.registry import load_profile
from mocapbench.config import config_path

WATCHDOG_S = 0.3
CLI = [sys.executable, "-c", "from mocapbench.daemon.cli import main; main()"]


def _short_watchdog_profile(tmp_path: Path) -> Path:
    text = config_path("treadmill/generic-kmh.toml").read_text(encoding="utf-8")
    assert "timeout_s = 1.0" in text
    path = tmp_path / "generic-short-watchdog.toml"
    path.write_text(text.replace("timeout_s = 1.0", f"timeout_s = {WATCHDOG_S}"), encoding="utf-8")
    return path


async def _emulator(profile: Path) -> tuple[ModbusDriveEmulator, int]:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    emulator = ModbusDriveEmulator(
        ModbusRegisterMap.from_profile(load_profile(profile)), BeltModel(accel_mps2=8.0)
    )
    await emulator.start_tcp("127.0.0.1", port)
    return emulator, port


async def _cli(*args: str) -> asyncio.subprocess.Process:
    return await asyncio.create_subprocess_exec(
        *CLI, "--log-level", "WARNING", "treadmill", *args,
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
    )  # fmt: skip


async def _wait(condition: object, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():  # type: ignore[operator]
        if time.monotonic() > deadline:
            raise AssertionError("condition not met in time")
        await asyncio.sleep(0.005)


def test_kill_9_mid_run_the_drive_stops_the_belt_within_its_watchdog(tmp_path: Path) -> None:
    profile = _short_watchdog_profile(tmp_path)

    async def scenario() -> float:
        emulator, port = await _emulator(profile)
        try:
            proc = await _cli(
                "set-speed", "4", "--profile", str(profile), "--port", str(port), "--accel", "2"
            )
            await _wait(lambda: emulator.belt.actual_kmh >= 4.0, timeout_s=60.0)
            await asyncio.sleep(2 * WATCHDOG_S)  # held by heartbeats beyond a watchdog period
            assert emulator.belt.running
            os.kill(proc.pid, signal.SIGKILL)
            killed_at = time.monotonic()
            await proc.wait()
            await _wait(lambda: not emulator.belt.running, timeout_s=3.0)
            stopped_after = time.monotonic() - killed_at
            assert emulator.belt.watchdog_tripped
            return stopped_after
        finally:
            await emulator.stop()

    assert asyncio.run(scenario()) <= WATCHDOG_S + 0.05


def test_set_speed_holds_then_ramps_down_and_stops(tmp_path: Path) -> None:
    profile = _short_watchdog_profile(tmp_path)

    async def scenario() -> None:
        emulator, port = await _emulator(profile)
        try:
            proc = await _cli(
                "set-speed", "6", "--hold", "0.5", "--profile", str(profile),
                "--port", str(port), "--accel", "4",
            )  # fmt: skip
            _, err = await asyncio.wait_for(proc.communicate(), timeout=60)
            assert proc.returncode == 0, err.decode()
            text = err.decode()
            assert "reached 6.000 km/h" in text
            assert "stopped" in text
            assert not emulator.belt.running
            assert not emulator.belt.watchdog_tripped  # a clean stop, not the watchdog
            assert max(v for a, v in emulator.writes if a == 1) == 600
        finally:
            await emulator.stop()

    asyncio.run(scenario())


def test_ctrl_c_ramps_down_and_stops(tmp_path: Path) -> None:
    profile = _short_watchdog_profile(tmp_path)

    async def scenario() -> None:
        emulator, port = await _emulator(profile)
        try:
            proc = await _cli(
                "set-speed", "4", "--profile", str(profile), "--port", str(port), "--accel", "4"
            )
            await _wait(lambda: emulator.belt.actual_kmh >= 4.0, timeout_s=60.0)
            proc.send_signal(signal.SIGINT)
            _, err = await asyncio.wait_for(proc.communicate(), timeout=60)
            assert proc.returncode == 0, err.decode()
            assert "ramping down" in err.decode()
            assert not emulator.belt.running
            assert not emulator.belt.watchdog_tripped
            setpoints = [v for a, v in emulator.writes if a == 1]
            assert setpoints[-1] == 0 and len(set(setpoints)) > 3  # ramped, not dropped
        finally:
            await emulator.stop()

    asyncio.run(scenario())


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["set-speed", "9"], "above the speed cap of 8 km/h"),
        (["status", "--port", "1"], "cannot connect"),
        (["status", "--profile", "no-such-profile"], "no treadmill profile"),
    ],
)
def test_user_errors_exit_2_with_one_line_and_never_start_the_belt(
    tmp_path: Path, args: list[str], message: str
) -> None:
    profile = _short_watchdog_profile(tmp_path)

    async def scenario() -> None:
        emulator, port = await _emulator(profile)
        try:
            full = [*args]
            if "--port" not in full:
                full += ["--port", str(port)]
            if "--profile" not in full:
                full += ["--profile", str(profile)]
            proc = await _cli(*full)
            _, err = await asyncio.wait_for(proc.communicate(), timeout=60)
            assert proc.returncode == 2
            assert message in err.decode()
            assert "Traceback" not in err.decode()
            assert (0, 1) not in emulator.writes  # the run command was never sent
        finally:
            await emulator.stop()

    asyncio.run(scenario())


def test_emulate_treadmill_serves_a_drive_the_cli_can_drive() -> None:
    import socket

    async def scenario() -> None:
        with socket.socket() as sock:
            sock.bind(("127.0.0.1", 0))
            port = sock.getsockname()[1]
        server = await asyncio.create_subprocess_exec(
            *CLI, "emulate", "treadmill", "--port", str(port), "--accel", "5",
            stderr=asyncio.subprocess.PIPE,
        )  # fmt: skip
        try:
            assert server.stderr is not None
            while (
                f"127.0.0.1:{port}"
                not in (await asyncio.wait_for(server.stderr.readline(), timeout=20)).decode()
            ):
                pass  # log lines before the banner
            proc = await _cli(
                "set-speed", "4", "--hold", "0.2", "--driver", "modbus-tcp",
                "--port", str(port), "--accel", "4",
            )  # fmt: skip
            _, err = await asyncio.wait_for(proc.communicate(), timeout=60)
            assert proc.returncode == 0, err.decode()
            assert "reached 4.000 km/h" in err.decode()
        finally:
            server.send_signal(signal.SIGINT)
            assert await asyncio.wait_for(server.wait(), timeout=10) == 0

    asyncio.run(scenario())


def test_stop_ramps_a_running_belt_down(tmp_path: Path) -> None:
    profile = _short_watchdog_profile(tmp_path)

    async def scenario() -> None:
        emulator, port = await _emulator(profile)
        try:
            # a belt left running at 4 km/h by another master
            await emulator.write_holding(1, [400])
            await emulator.write_holding(0, [1])
            await _wait(lambda: emulator.belt.actual_kmh >= 4.0, timeout_s=2.0)
            proc = await _cli(
                "stop", "--profile", str(profile), "--port", str(port), "--accel", "4"
            )
            _, err = await asyncio.wait_for(proc.communicate(), timeout=60)
            assert proc.returncode == 0, err.decode()
            assert not emulator.belt.running
            setpoints = [v for a, v in emulator.writes if a == 1][1:]
            assert setpoints[-1] == 0
            assert setpoints == sorted(setpoints, reverse=True) and len(setpoints) > 3
        finally:
            await emulator.stop()

    asyncio.run(scenario())


def test_kill_9_of_a_serial_controller_the_trackmaster_watchdog_stops_the_belt() -> None:
    import tty

    from mocapbench.adapters.treadmill import trackmaster_codec as codec
    from mocapbench.adapters.treadmill.trackmaster_emulator import TrackmasterEmulator

    async def scenario() -> float:
        device_end, host_end = os.openpty()
        tty.setraw(device_end)
        tty.setraw(host_end)
        emulator = TrackmasterEmulator(BeltModel(accel_mps2=8.0))
        emulator.attach(device_end)
        try:
            proc = await _cli(
                "set-speed", "4", "--driver", "trackmaster", "--serial", os.ttyname(host_end),
                "--accel", "4",
            )  # fmt: skip
            await _wait(lambda: emulator.belt.actual_kmh >= 4.0, timeout_s=60.0)
            await asyncio.sleep(2 * codec.WATCHDOG_S)
            assert emulator.belt.running
            os.kill(proc.pid, signal.SIGKILL)
            killed_at = time.monotonic()
            await proc.wait()
            await _wait(lambda: not emulator.belt.running, timeout_s=3.0)
            assert emulator.belt.watchdog_tripped
            return time.monotonic() - killed_at
        finally:
            await emulator.detach()
            os.close(device_end)
            os.close(host_end)

    assert asyncio.run(scenario()) <= 0.5 + 0.05


def test_ctrl_c_during_the_ramp_up_ramps_down_without_a_quick_stop(tmp_path: Path) -> None:
    profile = _short_watchdog_profile(tmp_path)

    async def scenario() -> None:
        emulator, port = await _emulator(profile)
        try:
            proc = await _cli(
                "set-speed", "6", "--profile", str(profile), "--port", str(port), "--accel", "1"
            )
            await _wait(lambda: emulator.belt.actual_kmh >= 2.0, timeout_s=60.0)
            proc.send_signal(signal.SIGINT)  # mid-ramp (0 -> 6 km/h takes 1.7 s)
            _, err = await asyncio.wait_for(proc.communicate(), timeout=60)
            text = err.decode()
            assert proc.returncode == 0, text
            assert (
                "ramping down" in text and "held" not in text and "stop(success=False)" not in text
            )
            assert not emulator.belt.running and not emulator.belt.watchdog_tripped
            setpoints = [v for a, v in emulator.writes if a == 1]
            peak = setpoints.index(max(setpoints))
            assert max(setpoints) < 600  # it never reached the target
            assert setpoints[peak:] == sorted(setpoints[peak:], reverse=True)
            assert setpoints[-1] == 0
        finally:
            await emulator.stop()

    asyncio.run(scenario())
