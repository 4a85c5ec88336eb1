"""A belt drive that disappears, times out or answers garbage while the belt runs, injected for
real between each driver and its emulated drive: a TCP relay in front of the pymodbus server, a
pty relay on the Trackmaster serial line, a relay between two python-can virtual channels in
front of the CiA 402 node. Whatever the fault, the belt ends stopped (by our stop command or by
the drive's own watchdog when nothing gets through), SafeTreadmill says in words what failed,
and nothing escapes as anything but a TreadmillError."""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import os
import time
import tty
import uuid
from collections.abc import AsyncIterator, Callable
from contextlib import AsyncExitStack, asynccontextmanager
from dataclasses import dataclass
from typing import Any

import canopen
import pytest
from drive_links import CanRelay, SerialRelay
from tcp_relay import TcpRelay
from treadmill_helpers import free_tcp_port, wait_for

from mocapbench.adapters.treadmill.belt_model import BeltModel
from mocapbench.adapters.treadmill.canopen_emulator import Cia402DriveEmulator
from mocapbench.adapters.treadmill.contract import TreadmillError
from mocapbench.adapters.treadmill.modbus_emulator import ModbusDriveEmulator
from mocapbench.adapters.treadmill.modbus_map import ModbusRegisterMap
from mocapbench.adapters.treadmill.registry import load_profile, open_treadmill
from mocapbench.adapters.treadmill.safety import SafeTreadmill, SafetyLimits
from mocapbench.adapters.treadmill.trackmaster_emulator import TrackmasterEmulator

FAST = SafetyLimits(accel_mps2=8.0, ramp_tick_s=0.02)
MODBUS_WATCHDOG_S = 0.3


@dataclass
class Drive:
    """An emulated drive behind a fault layer, and what the test reads of it."""

    driver: Any
    belt: BeltModel
    #: inject the fault
    fail: Callable[[], None]
    #: the drive's own comm-loss watchdog (s)
    watchdog_s: float


@asynccontextmanager
async def modbus_drive(fault: str) -> AsyncIterator[Drive]:
    profile = load_profile("generic-kmh")
    register_map = dataclasses.replace(
        ModbusRegisterMap.from_profile(profile), watchdog_s=MODBUS_WATCHDOG_S
    )
    emulator = ModbusDriveEmulator(register_map, BeltModel(accel_mps2=8.0))
    port = free_tcp_port()
    await emulator.start_tcp("127.0.0.1", port)
    try:
        with TcpRelay(("127.0.0.1", port)) as relay:
            driver = open_treadmill("modbus-tcp", profile, host="127.0.0.1", port=relay.port)
            driver.map = register_map
            driver.watchdog_s = MODBUS_WATCHDOG_S
            fail = {"hang": relay.hang, "cut": relay.cut, "garbage": relay.garble}[fault]
            yield Drive(driver, emulator.belt, fail, MODBUS_WATCHDOG_S)
    finally:
        await emulator.stop()


@asynccontextmanager
async def serial_drive(fault: str) -> AsyncIterator[Drive]:
    device_end, host_end = os.openpty()
    tty.setraw(device_end)
    tty.setraw(host_end)
    emulator = TrackmasterEmulator(BeltModel(accel_mps2=8.0))
    emulator.attach(device_end)
    try:
        with SerialRelay(os.ttyname(host_end)) as relay:
            driver = open_treadmill(
                "trackmaster", load_profile("trackmaster"), serial=relay.host_port
            )
            fail = {"silent": relay.silence, "garbage": relay.garble}[fault]
            yield Drive(driver, emulator.belt, fail, driver.watchdog_s)
    finally:
        await emulator.detach()
        os.close(device_end)
        os.close(host_end)


@asynccontextmanager
async def canopen_drive(fault: str) -> AsyncIterator[Drive]:
    channel = f"tm-{uuid.uuid4().hex[:8]}"
    drive_network = canopen.Network()
    drive_network.NOTIFIER_CYCLE = 0.05
    drive_network.connect(interface="virtual", channel=channel)
    emulator = Cia402DriveEmulator(5, rpm_per_kmh=300.0, belt=BeltModel(accel_mps2=8.0))
    emulator.attach(drive_network)
    try:
        with CanRelay(channel, node_id=5) as relay:
            driver = open_treadmill(
                "canopen",
                load_profile("canopen-vl"),
                can_interface="virtual",
                can_channel=relay.host_channel,
            )
            fail = {"silent": relay.silence, "malformed-sdo": relay.garble}[fault]
            yield Drive(driver, emulator.belt, fail, driver.watchdog_s)
    finally:
        emulator.detach()
        drive_network.disconnect()


DRIVES = {"modbus": modbus_drive, "serial": serial_drive, "canopen": canopen_drive}
FAULTS = [
    ("modbus", "hang"),
    ("modbus", "cut"),
    ("modbus", "garbage"),
    ("serial", "silent"),
    ("serial", "garbage"),
    ("canopen", "silent"),
    ("canopen", "malformed-sdo"),
]


@pytest.mark.parametrize(("link", "fault"), FAULTS, ids=[f"{a}-{b}" for a, b in FAULTS])
def test_a_failing_drive_ends_with_the_belt_stopped_and_a_reason_in_words(
    link: str, fault: str, caplog: pytest.LogCaptureFixture
) -> None:
    async def scenario() -> tuple[float, str, BaseException | None]:
        async with AsyncExitStack() as stack:
            drive = await stack.enter_async_context(DRIVES[link](fault))
            belt = SafeTreadmill(drive.driver, FAST)
            await belt.connect()
            stack.push_async_callback(belt.close)
            await belt.start()
            await belt.set_speed(4.0)
            await wait_for(lambda: drive.belt.actual_kmh >= 4.0 - 0.05, timeout_s=2.0)
            await asyncio.sleep(2 * drive.watchdog_s)  # running on heartbeats alone
            assert drive.belt.running
            drive.fail()
            failed_at = time.monotonic()
            await wait_for(lambda: not drive.belt.running, timeout_s=5.0)
            safe_after = time.monotonic() - failed_at
            await wait_for(lambda: bool(belt.contact_lost or belt.latched), timeout_s=5.0)
            with pytest.raises(TreadmillError) as refused:
                await belt.status()
                await belt.start()
            task = belt._heartbeat_task
            assert task is not None
            await asyncio.sleep(0.1)
            escaped = task.exception() if task.done() and not task.cancelled() else None
            return safe_after, str(refused.value), escaped

    with caplog.at_level(logging.WARNING):
        safe_after, refusal, escaped = asyncio.run(scenario())
    print(f"{link} {fault}: belt stopped {safe_after:.2f} s after the fault; {refusal}")
    assert escaped is None, f"the heartbeat died of {escaped!r}"
    # the drive's watchdog, plus the heartbeats our contact check waits for, plus load
    assert safe_after < 2.0
    assert refusal.startswith("the belt drive ") and "check the " in refusal
    assert not [r for r in caplog.records if r.exc_info], "a traceback was logged"
