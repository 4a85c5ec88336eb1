"""Treadmill command-to-readback latency per driver on loopback, beside the raw vendor library.

For each driver: send a new setpoint, then read the device's state back (our ``set_speed`` +
``status``, which is what SafeTreadmill does per ramp step), against the peer doing the least
the wire allows with the same library on the same connection (one setpoint write + one read of
it), on the same emulated device, in alternating blocks so both see the same machine load.
Reported: median and 95th percentile, and ours/peer.

Run: ``python -m benchmarks.treadmill [--rounds N]``
"""

from __future__ import annotations

import argparse
import asyncio
import os
import socket
import statistics
import time
import tty
import uuid
from collections.abc import Awaitable, Callable

from mocapbench.adapters.treadmill import trackmaster_codec as codec
from mocapbench.adapters.treadmill.belt_model import BeltModel
from mocapbench.adapters.treadmill.contract import Treadmill
from mocapbench.adapters.treadmill.registry import load_profile, open_treadmill

SPEEDS = (4.0, 6.0)


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


async def _time(rounds: int, step: Callable[[float], Awaitable[None]]) -> list[float]:
    samples = []
    for i in range(rounds):
        t0 = time.perf_counter()
        await step(SPEEDS[i % 2])
        samples.append(time.perf_counter() - t0)
    return samples


async def _side_by_side(
    rounds: int,
    ours: Callable[[float], Awaitable[None]],
    peer: Callable[[float], Awaitable[None]],
    blocks: int = 10,
) -> tuple[list[float], list[float]]:
    """Alternate blocks of ours and peer, so both see the same load on a shared machine."""
    await _time(5, ours)  # warm-up
    await _time(5, peer)
    ours_samples: list[float] = []
    peer_samples: list[float] = []
    per_block = max(1, rounds // blocks)
    for _ in range(blocks):
        ours_samples += await _time(per_block, ours)
        peer_samples += await _time(per_block, peer)
    return ours_samples, peer_samples


def _ours(driver: Treadmill) -> Callable[[float], Awaitable[None]]:
    async def step(kmh: float) -> None:
        commanded = await driver.set_speed(kmh)
        status = await driver.status()
        assert status.target_kmh is None or abs(status.target_kmh - commanded) < 1e-6

    return step


async def bench_modbus(rounds: int, rtu: bool) -> tuple[list[float], list[float]]:
    from mocapbench.adapters.treadmill.modbus import ModbusTreadmill
    from mocapbench.adapters.treadmill.modbus_emulator import ModbusDriveEmulator
    from mocapbench.adapters.treadmill.modbus_map import ModbusRegisterMap

    profile = load_profile("generic-kmh")
    port = _free_port()
    emulator = ModbusDriveEmulator(ModbusRegisterMap.from_profile(profile), BeltModel())
    url = f"socket://127.0.0.1:{port}"
    if rtu:
        await emulator.start_rtu(url)
        driver = open_treadmill("modbus-rtu", profile, serial=url)
    else:
        await emulator.start_tcp("127.0.0.1", port)
        driver = open_treadmill("modbus-tcp", profile, host="127.0.0.1", port=port)
    assert isinstance(driver, ModbusTreadmill)
    client = driver.client  # the peer: the same pymodbus client, called directly

    async def raw(kmh: float) -> None:
        await client.write_register(1, round(kmh * 100), device_id=1)
        reply = await client.read_holding_registers(1, count=1, device_id=1)
        assert reply.registers[0] == round(kmh * 100)

    try:
        await driver.connect()
        return await _side_by_side(rounds, _ours(driver), raw)
    finally:
        await driver.close()
        await emulator.stop()


async def bench_trackmaster(rounds: int) -> tuple[list[float], list[float]]:
    from mocapbench.adapters.treadmill.trackmaster import TrackmasterTreadmill
    from mocapbench.adapters.treadmill.trackmaster_emulator import TrackmasterEmulator

    device_end, host_end = os.openpty()
    tty.setraw(device_end)
    tty.setraw(host_end)
    emulator = TrackmasterEmulator(BeltModel())
    emulator.attach(device_end)
    driver = open_treadmill("trackmaster", load_profile("trackmaster"), serial=os.ttyname(host_end))
    assert isinstance(driver, TrackmasterTreadmill)

    def exchange(kmh: float) -> None:
        link = driver._serial  # the peer: the same pyserial port, bytes by hand
        link.write(bytes([codec.SET_SPEED]) + codec.encode_speed(kmh))
        assert link.read(1) == bytes([codec.reply_byte(codec.SET_SPEED)])
        link.write(bytes([codec.SET_SPEED_READBACK]))
        assert len(link.read(5)) == 5

    async def raw(kmh: float) -> None:
        await asyncio.to_thread(exchange, kmh)

    try:
        await driver.connect()
        return await _side_by_side(rounds, _ours(driver), raw)
    finally:
        await driver.close()
        await emulator.detach()
        os.close(device_end)
        os.close(host_end)


async def bench_canopen(rounds: int) -> tuple[list[float], list[float]]:
    import canopen

    from mocapbench.adapters.treadmill.canopen import VL_TARGET, CanopenTreadmill
    from mocapbench.adapters.treadmill.canopen_emulator import Cia402DriveEmulator

    channel = f"bench-{uuid.uuid4().hex[:6]}"
    drive_net = canopen.Network()
    drive_net.NOTIFIER_CYCLE = 0.05
    drive_net.connect(interface="virtual", channel=channel)
    emulator = Cia402DriveEmulator(5, rpm_per_kmh=300.0)
    emulator.attach(drive_net)
    profile = load_profile("canopen-vl")
    driver = open_treadmill("canopen", profile, can_interface="virtual", can_channel=channel)
    assert isinstance(driver, CanopenTreadmill)

    def exchange(kmh: float) -> None:
        node = driver.node  # the peer: the same canopen RemoteNode, SDO by hand
        assert node is not None
        node.sdo[VL_TARGET].raw = round(kmh * 300)
        assert node.sdo[VL_TARGET].raw == round(kmh * 300)

    async def raw(kmh: float) -> None:
        await asyncio.to_thread(exchange, kmh)

    try:
        await driver.connect()
        return await _side_by_side(rounds, _ours(driver), raw)
    finally:
        await driver.close()
        emulator.detach()
        drive_net.disconnect()


def _ms(samples: list[float]) -> tuple[float, float]:
    ordered = sorted(samples)
    return statistics.median(ordered) * 1e3, ordered[int(0.95 * (len(ordered) - 1))] * 1e3


async def run(rounds: int) -> list[str]:
    cases: list[tuple[str, str, Callable[[], Awaitable[tuple[list[float], list[float]]]]]] = [
        ("modbus-tcp", "pymodbus write+read", lambda: bench_modbus(rounds, rtu=False)),
        ("modbus-rtu (socket://)", "pymodbus write+read", lambda: bench_modbus(rounds, rtu=True)),
        ("trackmaster (pty)", "pyserial A3+C3", lambda: bench_trackmaster(rounds)),
        ("canopen (virtual bus)", "canopen SDO write+read", lambda: bench_canopen(rounds)),
    ]
    lines = [
        "| driver | ours median / p95 (ms) | peer | peer median / p95 (ms) | ours/peer (median) |",
        "|---|---|---|---|---|",
    ]
    for name, peer_name, case in cases:
        ours, theirs = await case()
        (om, op), (tm, tp) = _ms(ours), _ms(theirs)
        lines.append(
            f"| {name} | {om:.2f} / {op:.2f} | {peer_name} | {tm:.2f} / {tp:.2f} | {om / tm:.2f} |"
        )
    return lines


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--rounds", type=int, default=200)
    args, _ = parser.parse_known_args(argv)  # tolerate other benchmarks' options
    for line in asyncio.run(run(args.rounds)):
        print(line)


if __name__ == "__main__":
    main()
