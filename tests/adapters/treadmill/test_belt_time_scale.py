"""``time_scale``: emulated belts run k times faster, their watchdogs stay in wall seconds."""

from __future__ import annotations

import asyncio
import dataclasses
import math
import os
import time
import tty
import uuid

import canopen
import pytest
from treadmill_helpers import free_tcp_port, wait_for

from mocapbench.adapters.treadmill.belt_model import BeltModel
from mocapbench.adapters.treadmill.canopen_emulator import Cia402DriveEmulator
from mocapbench.adapters.treadmill.contract import TreadmillError
from mocapbench.adapters.treadmill.modbus_emulator import ModbusDriveEmulator
from mocapbench.adapters.treadmill.modbus_map import ModbusRegisterMap
from mocapbench.adapters.treadmill.registry import load_profile, open_treadmill
from mocapbench.adapters.treadmill.sim import SimTreadmill
from mocapbench.adapters.treadmill.trackmaster_emulator import TrackmasterEmulator

K = 4.0
# 1 m/s² nominal: 0 -> 7.2 km/h takes 2 s of session time, 0.5 s of wall time at k = 4
ACCEL = 1.0
TARGET = 7.2
SESSION_RAMP_S = 2.0


class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def assert_ramp_took_a_quarter(wall_s: float) -> None:
    # the model cannot be faster than k x nominal; "clearly less than the nominal 2 s" above
    assert SESSION_RAMP_S / K * 0.9 <= wall_s < SESSION_RAMP_S * 0.75


@pytest.mark.parametrize("bad", [0.0, -1.0, math.nan, math.inf])
def test_time_scale_must_be_positive_and_finite(bad: float) -> None:
    with pytest.raises(TreadmillError, match="time_scale must be > 0"):
        BeltModel(time_scale=bad)
    with pytest.raises(TreadmillError, match="sim treadmill"):
        SimTreadmill(time_scale=bad)
    with pytest.raises(TreadmillError, match="Modbus drive emulator"):
        ModbusDriveEmulator(
            ModbusRegisterMap.from_profile(load_profile("generic-kmh")), time_scale=bad
        )
    with pytest.raises(TreadmillError, match="Trackmaster emulator"):
        TrackmasterEmulator(time_scale=bad)
    with pytest.raises(TreadmillError, match="CiA 402"):
        Cia402DriveEmulator(5, rpm_per_kmh=300.0, time_scale=bad)


def test_the_model_ramps_k_times_faster_but_the_watchdog_counts_wall_seconds() -> None:
    belt = BeltModel(accel_mps2=ACCEL, stop_decel_mps2=0.5, watchdog_s=0.5, time_scale=K)
    belt.start(0.0)
    belt.set_target(TARGET, 0.0)
    belt.advance(0.25)  # a quarter second of wall time = 1 s of belt time
    assert belt.actual_kmh == pytest.approx(3.6)
    belt.advance(0.4)
    assert belt.running and not belt.watchdog_tripped  # 0.4 s wall < 0.5 s, whatever k is
    belt.advance(0.6)
    assert belt.watchdog_tripped and not belt.running
    # it reached 7.2 at 0.5 s wall; braking from the trip at 0.5 s: 0.1 s wall x 4 x 0.5 m/s²
    assert belt.actual_kmh == pytest.approx(TARGET - 0.1 * K * 0.5 * 3.6)


def test_sim_treadmill_ramps_k_times_faster_and_trips_after_its_wall_timeout() -> None:
    clock = FakeClock()
    sim = SimTreadmill(accel_mps2=ACCEL, watchdog_s=1.0, clock=clock, time_scale=K)
    assert sim.time_scale == K

    async def scenario() -> None:
        await sim.connect()
        await sim.start()
        await sim.set_speed(TARGET)
        clock.now += 0.25
        assert sim.actual_kmh() == pytest.approx(3.6)
        clock.now += 0.25
        assert await sim.read_speed() == pytest.approx(TARGET)  # 0.5 s wall = 2 s of ramp
        clock.now += 0.9  # no word for 0.9 s: still under the 1 s wall watchdog
        assert sim.actual_kmh() == pytest.approx(TARGET)  # looking is not talking
        assert sim.belt.running
        clock.now += 0.2
        assert sim.actual_kmh() < TARGET and sim.belt.watchdog_tripped

    asyncio.run(scenario())


def test_sim_treadmill_from_a_profile_takes_the_time_scale() -> None:
    sim = open_treadmill("sim", load_profile("sim"), time_scale=K)
    assert isinstance(sim, SimTreadmill) and sim.time_scale == K


def test_modbus_drive_ramps_k_times_faster_and_its_watchdog_trips_in_wall_time() -> None:
    profile = load_profile("generic-kmh")
    register_map = dataclasses.replace(ModbusRegisterMap.from_profile(profile), watchdog_s=1.0)

    async def scenario() -> None:
        port = free_tcp_port()
        emulator = ModbusDriveEmulator(register_map, BeltModel(accel_mps2=ACCEL), time_scale=K)
        assert emulator.time_scale == K
        await emulator.start_tcp("127.0.0.1", port)
        driver = open_treadmill("modbus-tcp", profile, host="127.0.0.1", port=port)
        driver.map = register_map  # type: ignore[attr-defined]
        try:
            await driver.connect()
            await driver.start()
            begun = time.monotonic()
            await driver.set_speed(TARGET)
            last_word = time.monotonic()
            took = await wait_for(lambda: emulator.actual_kmh() >= TARGET - 1e-6, 3.0, 0.002)
            assert_ramp_took_a_quarter(took + (last_word - begun))
            # nobody writes any more: the drive stops after 1 s of WALL time, not 1 s / k
            await wait_for(lambda: emulator.belt.watchdog_tripped, 3.0, 0.002)
            assert time.monotonic() - last_word >= 1.0
        finally:
            await driver.close()
            await emulator.stop()

    asyncio.run(scenario())


def test_trackmaster_emulator_ramps_k_times_faster() -> None:
    async def scenario() -> None:
        device_end, host_end = os.openpty()
        tty.setraw(device_end)
        tty.setraw(host_end)
        emulator = TrackmasterEmulator(BeltModel(accel_mps2=ACCEL), watchdog_s=1.0, time_scale=K)
        emulator.attach(device_end)
        profile = load_profile("trackmaster")
        driver = open_treadmill("trackmaster", profile, serial=os.ttyname(host_end))
        try:
            await driver.connect()
            await driver.start()
            began = time.monotonic()
            commanded = await driver.set_speed(TARGET)
            await wait_for(lambda: emulator.actual_kmh() >= commanded - 1e-6, 3.0, 0.002)
            took = time.monotonic() - began
            nominal = commanded / 3.6 / ACCEL
            assert nominal / K * 0.9 <= took < nominal * 0.75
            # the Communication Disconnect Stop stays in wall seconds
            await wait_for(lambda: emulator.belt.watchdog_tripped, 3.0, 0.002)
            assert time.monotonic() - began >= 1.0
        finally:
            await driver.close()
            await emulator.detach()
            os.close(device_end)
            os.close(host_end)

    asyncio.run(scenario())


def test_cia402_drive_ramps_k_times_faster_and_its_heartbeat_consumer_counts_wall_time() -> None:
    async def scenario() -> None:
        channel = f"ts-{uuid.uuid4().hex[:8]}"
        network = canopen.Network()
        network.NOTIFIER_CYCLE = 0.05
        network.connect(interface="virtual", channel=channel)
        emulator = Cia402DriveEmulator(
            5, rpm_per_kmh=300.0, belt=BeltModel(accel_mps2=ACCEL), time_scale=K
        )
        emulator.attach(network)
        driver = open_treadmill(
            "canopen", load_profile("canopen-vl"), can_interface="virtual", can_channel=channel
        )
        driver.heartbeat_consumer_ms = 1000  # type: ignore[attr-defined]
        try:
            await driver.connect()
            await driver.start()
            emulator.belt.accel_mps2 = ACCEL  # whatever ramp the driver configured
            began = time.monotonic()
            await driver.set_speed(TARGET)
            await driver.heartbeat()
            last_heartbeat = time.monotonic()
            took = await wait_for(lambda: emulator.actual_kmh() >= TARGET - 0.01, 3.0, 0.002)
            assert_ramp_took_a_quarter(took + (last_heartbeat - began))
            await wait_for(lambda: emulator.heartbeat_lost, 3.0, 0.002)
            assert time.monotonic() - last_heartbeat >= emulator.consumer_ms / 1000.0
        finally:
            await driver.close()
            emulator.detach()
            network.disconnect()

    asyncio.run(scenario())
