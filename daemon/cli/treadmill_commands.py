"""``mocapbench treadmill status|set-speed|stop`` (bring-up) and ``mocapbench emulate treadmill``.

Everything goes through SafeTreadmill: speed cap, ramp, the device's own watchdog armed,
heartbeats. ``set-speed`` starts the belt if needed, ramps, holds until Ctrl-C (or SIGTERM, or
``--hold`` seconds), then ramps down and stops: a belt is never left running by a process that
has exited (and if it is killed, the device watchdog stops the belt).
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import time
from collections.abc import Awaitable, Callable, Coroutine
from dataclasses import dataclass
from typing import Annotated, Any

import typer

from mocapbench.adapters.treadmill.contract import KMH_PER_MPS, Treadmill, TreadmillError
from mocapbench.adapters.treadmill.registry import (
    TreadmillProfile,
    load_profile,
    open_treadmill,
)
from mocapbench.adapters.treadmill.safety import SafeTreadmill, SafetyLimits
from mocapbench.adapters.treadmill.steady import SteadyStateDetector

from . import app, emulate_app, err_console

treadmill_app = typer.Typer(help="Drive a treadmill by hand (bring-up), through the safety layer.")
app.add_typer(treadmill_app, name="treadmill")

DEFAULT_PROFILE = {
    "modbus-tcp": "generic-kmh",
    "modbus-rtu": "generic-kmh",
    "canopen": "canopen-vl",
}

DriverOpt = Annotated[
    str | None,
    typer.Option("--driver", help="modbus-tcp, modbus-rtu, trackmaster, woodway, canopen, sim."),
]
ProfileOpt = Annotated[
    str | None, typer.Option("--profile", help="Shipped profile name or a TOML file path.")
]
HostOpt = Annotated[str | None, typer.Option("--host", help="Modbus TCP host.")]
PortOpt = Annotated[int | None, typer.Option("--port", help="Modbus TCP port.")]
SerialOpt = Annotated[
    str | None, typer.Option("--serial", help="Serial device (or socket:// URL for Modbus RTU).")
]
BaudOpt = Annotated[int | None, typer.Option("--baud", help="Serial baud rate.")]
CanInterfaceOpt = Annotated[
    str | None, typer.Option("--can-interface", help="python-can interface.")
]
CanChannelOpt = Annotated[str | None, typer.Option("--can-channel", help="python-can channel.")]
NodeIdOpt = Annotated[int | None, typer.Option("--node-id", help="CANopen node id of the drive.")]
MaxKmhOpt = Annotated[
    float | None, typer.Option("--max-kmh", help="Speed cap (default: profile, else 8).")
]
AccelOpt = Annotated[
    float | None, typer.Option("--accel", help="Acceleration limit, m/s² (default 0.2).")
]


@dataclass
class Connection:
    driver: str | None
    profile: str | None
    options: dict[str, Any]
    max_kmh: float | None = None
    accel_mps2: float | None = None

    def resolve(self) -> tuple[str, TreadmillProfile]:
        if self.driver is None and self.profile is None:
            raise TreadmillError("give --driver, --profile, or both")
        profile = load_profile(
            self.profile or DEFAULT_PROFILE.get(self.driver or "", self.driver or "")
        )
        driver = self.driver
        if driver is None:
            if profile.protocol == "modbus":
                driver = "modbus-rtu" if self.options.get("serial") else "modbus-tcp"
            else:
                driver = profile.protocol
        return driver, profile

    def open_driver(self) -> Treadmill:
        driver, profile = self.resolve()
        return open_treadmill(driver, profile, **self.options)

    def limits(self) -> SafetyLimits:
        _, profile = self.resolve()
        section = profile.section("limits")
        return SafetyLimits(
            max_kmh=float(self.max_kmh or section.get("max_kmh", 8.0)),
            accel_mps2=float(self.accel_mps2 or section.get("accel_mps2", 0.2)),
        )


def _connection(
    driver: str | None,
    profile: str | None,
    host: str | None,
    port: int | None,
    serial: str | None,
    baud: int | None,
    can_interface: str | None,
    can_channel: str | None,
    node_id: int | None,
    max_kmh: float | None = None,
    accel: float | None = None,
) -> Connection:
    options = {
        "host": host,
        "port": port,
        "serial": serial,
        "baud": baud,
        "can_interface": can_interface,
        "can_channel": can_channel,
        "node_id": node_id,
    }
    return Connection(
        driver, profile, {k: v for k, v in options.items() if v is not None}, max_kmh, accel
    )


def _say(message: str) -> None:
    err_console.print(message, highlight=False)


def _run(main: Callable[[], Coroutine[Any, Any, None]]) -> None:
    asyncio.run(main())


def _stop_requested() -> asyncio.Event:
    """Set on Ctrl-C or SIGTERM, so the command can ramp down instead of dying mid-ramp."""
    event = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, event.set)
    return event


async def _until(
    event: asyncio.Event, work: Awaitable[Any], timeout_s: float | None = None
) -> bool:
    """Run ``work`` unless ``event`` fires first (then cancel it); True when the work finished."""
    task = asyncio.ensure_future(work)
    waiter = asyncio.ensure_future(event.wait())
    done, _ = await asyncio.wait(
        {task, waiter}, timeout=timeout_s, return_when=asyncio.FIRST_COMPLETED
    )
    waiter.cancel()
    if task in done:
        task.result()
        return True
    task.cancel()
    with contextlib.suppress(asyncio.CancelledError):
        await task
    return False


async def _report_until_reached(belt: SafeTreadmill, target: float, stop: asyncio.Event) -> bool:
    """Live read-back on stderr until the belt runs at ``target`` (or the operator stops)."""
    detector = SteadyStateDetector(
        target, tolerance_kmh=max(0.05, belt.driver.resolution_kmh), hold_s=0.5
    )
    started = time.monotonic()
    timeout_s = (
        abs(target - (belt.last_status.actual_kmh if belt.last_status else 0.0))
        / (belt.limits.accel_mps2 * KMH_PER_MPS)
        + 10.0
    )
    last_print = 0.0
    while not stop.is_set():
        status = await belt.status()
        now = time.monotonic()
        if now - last_print >= 0.5:
            _say(
                f"  belt {status.actual_kmh:6.3f} km/h  (target {target:.3f})  {status.state.value}"
            )
            last_print = now
        if detector.update(now, status.actual_kmh):
            _say(f"reached {status.actual_kmh:.3f} km/h after {now - started:.1f} s")
            return True
        if now - started > timeout_s:
            raise TreadmillError(
                f"belt reads {status.actual_kmh:.3f} km/h after {timeout_s:.0f} s, "
                f"not {target:.3f}: the device does not follow the command"
            )
        await asyncio.sleep(0.1)
    return False


async def _report_stopped(belt: SafeTreadmill, timeout_s: float = 15.0) -> None:
    """Wait (briefly) for the belt to come to rest, so the last line tells the truth."""
    deadline = time.monotonic() + timeout_s
    while (status := await belt.status()).actual_kmh > 0.05 and time.monotonic() < deadline:
        await asyncio.sleep(0.1)
    _say(f"stopped; belt {status.state.value}, reads {status.actual_kmh:.3f} km/h")


@treadmill_app.command("status")
def status_command(
    driver: DriverOpt = None,
    profile: ProfileOpt = None,
    host: HostOpt = None,
    port: PortOpt = None,
    serial: SerialOpt = None,
    baud: BaudOpt = None,
    can_interface: CanInterfaceOpt = None,
    can_channel: CanChannelOpt = None,
    node_id: NodeIdOpt = None,
) -> None:
    """Read the belt state back from the device (writes nothing: a belt another program
    drives keeps its watchdog counting)."""
    conn = _connection(
        driver, profile, host, port, serial, baud, can_interface, can_channel, node_id
    )

    async def main() -> None:
        device = conn.open_driver()
        await device.connect_read_only()
        try:
            status = await device.status()
        finally:
            await device.close()
        typer.echo(f"driver        {device.name}")
        typer.echo(
            f"state         {status.state.value}" + (f" ({status.detail})" if status.detail else "")
        )
        typer.echo(f"actual        {status.actual_kmh:.3f} km/h")
        if status.target_kmh is not None:
            typer.echo(f"setpoint      {status.target_kmh:.3f} km/h")
        watchdog = f"{device.watchdog_s:g} s" if device.watchdog_s else "none"
        typer.echo(f"watchdog      {watchdog}")
        typer.echo(
            f"resolution    {device.resolution_kmh:.4f} km/h "
            f"(4 km/h runs at {device.quantise(4.0):.3f}, 6 km/h at {device.quantise(6.0):.3f})"
        )

    _run(main)


@treadmill_app.command("set-speed")
def set_speed_command(
    kmh: Annotated[float, typer.Argument(help="Belt speed in km/h.")],
    hold: Annotated[
        float | None,
        typer.Option("--hold", help="Seconds to hold, then ramp down (default: until Ctrl-C)."),
    ] = None,
    driver: DriverOpt = None,
    profile: ProfileOpt = None,
    host: HostOpt = None,
    port: PortOpt = None,
    serial: SerialOpt = None,
    baud: BaudOpt = None,
    can_interface: CanInterfaceOpt = None,
    can_channel: CanChannelOpt = None,
    node_id: NodeIdOpt = None,
    max_kmh: MaxKmhOpt = None,
    accel: AccelOpt = None,
) -> None:
    """Start the belt if needed, ramp to KMH and hold it; then ramp down and stop."""
    conn = _connection(
        driver,
        profile,
        host,
        port,
        serial,
        baud,
        can_interface,
        can_channel,
        node_id,
        max_kmh,
        accel,
    )

    async def main() -> None:
        stop = _stop_requested()
        async with SafeTreadmill(conn.open_driver(), conn.limits()) as belt:
            target = belt.check_speed(kmh)  # refuse before the belt moves at all
            _say(f"starting; ramping to {kmh:g} km/h (device commands {target:.3f} km/h)")
            await belt.start()
            ramped = await _until(stop, belt.set_speed(kmh))
            reached = ramped and await _report_until_reached(belt, belt.commanded_kmh, stop)
            if reached:
                _say(
                    "holding; Ctrl-C ramps down and stops"
                    if hold is None
                    else f"holding {hold:g} s"
                )
                await _until(stop, asyncio.sleep(hold if hold is not None else float("inf")))
            _say("ramping down")
            await belt.stop(success=True)
            await _report_stopped(belt)

    _run(main)


@treadmill_app.command("stop")
def stop_command(
    driver: DriverOpt = None,
    profile: ProfileOpt = None,
    host: HostOpt = None,
    port: PortOpt = None,
    serial: SerialOpt = None,
    baud: BaudOpt = None,
    can_interface: CanInterfaceOpt = None,
    can_channel: CanChannelOpt = None,
    node_id: NodeIdOpt = None,
    accel: AccelOpt = None,
) -> None:
    """Ramp the belt down and stop it."""
    conn = _connection(
        driver, profile, host, port, serial, baud, can_interface, can_channel, node_id, None, accel
    )

    async def main() -> None:
        async with SafeTreadmill(conn.open_driver(), conn.limits()) as belt:
            await belt.stop(success=True)
            await _report_stopped(belt)

    _run(main)


@emulate_app.command("treadmill")
def emulate_treadmill(
    profile: Annotated[
        str, typer.Option("--profile", help="Modbus or Trackmaster profile.")
    ] = "generic-kmh",
    host: Annotated[str, typer.Option("--host")] = "127.0.0.1",
    port: Annotated[int, typer.Option("--port", help="Modbus TCP port.")] = 5020,
    rtu: Annotated[
        bool, typer.Option("--rtu", help="Modbus RTU framing on socket://host:port.")
    ] = False,
    accel: Annotated[
        float, typer.Option("--accel", help="The belt's own acceleration, m/s².")
    ] = 1.0,
    time_scale: Annotated[
        float,
        typer.Option(
            "--time-scale",
            help="Motor K times faster than the wall clock (demo); watchdogs stay wall time.",
        ),
    ] = 1.0,
) -> None:
    """An emulated treadmill: a Modbus drive (TCP, RTU on socket://) or a Trackmaster on a pty."""
    from mocapbench.adapters.treadmill.belt_model import BeltModel, check_time_scale

    loaded = load_profile(profile)
    scale = check_time_scale(time_scale, "emulate treadmill")

    async def main() -> None:
        stop = _stop_requested()
        belt = BeltModel(accel_mps2=accel, time_scale=scale)
        if loaded.protocol == "modbus":
            from mocapbench.adapters.treadmill.modbus_emulator import ModbusDriveEmulator
            from mocapbench.adapters.treadmill.modbus_map import ModbusRegisterMap

            emulator = ModbusDriveEmulator(ModbusRegisterMap.from_profile(loaded), belt)
            if rtu:
                await emulator.start_rtu(f"socket://{host}:{port}")
                _say(f"emulated {loaded.name} drive, Modbus RTU on socket://{host}:{port}")
            else:
                await emulator.start_tcp(host, port)
                _say(f"emulated {loaded.name} drive, Modbus TCP on {host}:{port}")
            await stop.wait()
            await emulator.stop()
        elif loaded.protocol in ("trackmaster", "woodway"):
            import tty

            from mocapbench.adapters.treadmill.trackmaster_emulator import TrackmasterEmulator

            device_end, host_end = os.openpty()
            tty.setraw(device_end)
            tty.setraw(host_end)
            tm = TrackmasterEmulator(belt)
            tm.attach(device_end)
            _say(f"emulated Trackmaster controller on {os.ttyname(host_end)}")
            await stop.wait()
            await tm.detach()
        else:
            raise TreadmillError(
                f"no emulator for protocol {loaded.protocol!r} (modbus, trackmaster)"
            )

    _run(main)
