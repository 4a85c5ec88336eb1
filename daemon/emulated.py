"""An emulated station: a vendor server streaming the synthetic walker on loopback, and an
emulated belt drive speaking its real protocol (Modbus TCP, Trackmaster serial on a pty pair,
CiA 402 on python-can's virtual bus, or the in-process sim).

The walker follows the emulated belt's actual speed, and both run ``time_scale`` times faster
than the wall clock, so the whole measuring protocol runs through the real clients, drivers
and safety layer in a fraction of its real time. The demo and the end-to-end tests use it;
what they get back are ordinary source and treadmill settings, opened by registry name.
"""

from __future__ import annotations

import contextlib
import importlib
import itertools
import os
import socket
import tty
import uuid
from collections.abc import AsyncIterator, Callable, Iterator
from contextlib import asynccontextmanager
from dataclasses import dataclass
from typing import Any

from mocapbench.adapters.treadmill.belt_model import BeltModel
from mocapbench.adapters.treadmill.registry import load_profile
from mocapbench.motion import Frame, MocapbenchError, Skeleton

from .settings import SourceSettings, SystemSettings, TreadmillSettings

#: acceleration of the emulated drives' own motors (m/s², session time): quicker than the
#: software ramp, so the ramp the session sees is SafeTreadmill's
DRIVE_ACCEL_MPS2 = 1.0


@dataclass(frozen=True)
class PaperSystem:
    """A system as the demo and the tests emulate it (the paper's four, and Qualisys)."""

    key: str
    source: str  # mocapbench source (registry name) of its vendor's stream
    system: SystemSettings
    skeleton: str = ""  # walker skeleton template (default: key)
    profile: str = ""  # walker degradation profile (default: key)

    @property
    def walker_skeleton(self) -> str:
        return self.skeleton or self.key

    @property
    def walker_profile(self) -> str:
        return self.profile or self.key


PAPER_SYSTEMS: dict[str, PaperSystem] = {
    "art": PaperSystem(
        "art",
        "dtrack",
        SystemSettings(
            name="A.R.T.",
            vendor="Advanced Realtime Tracking",
            model="ARTTRACK (emulated)",
            frame_rate_hz=250.0,
            post_processing="none (live stream, emulated)",
        ),
    ),
    "vicon": PaperSystem(
        "vicon",
        "vicon",
        SystemSettings(
            name="Vicon",
            vendor="Vicon Motion Systems",
            model="DataStream (emulated)",
            frame_rate_hz=150.0,
            post_processing="none (live stream, emulated)",
        ),
    ),
    "optitrack": PaperSystem(
        "optitrack",
        "natnet",
        SystemSettings(
            name="OptiTrack",
            vendor="NaturalPoint",
            model="Motive NatNet (emulated)",
            frame_rate_hz=120.0,
            post_processing="none (live stream, emulated)",
        ),
    ),
    "captury": PaperSystem(
        "captury",
        "captury",
        SystemSettings(
            name="The Captury",
            vendor="The Captury",
            model="CapturyLive (emulated)",
            frame_rate_hz=50.0,
            post_processing="none (live stream, emulated)",
        ),
    ),
    # beyond the paper: a marker-based system like Vicon's, on Qualisys' RT protocol
    "qualisys": PaperSystem(
        "qualisys",
        "qualisys",
        SystemSettings(
            name="Qualisys",
            vendor="Qualisys",
            model="QTM RT (emulated)",
            frame_rate_hz=100.0,
            post_processing="none (live stream, emulated)",
        ),
        skeleton="vicon",
        profile="vicon",
    ),
}


@dataclass
class EmulatedBelt:
    settings: TreadmillSettings
    belt: BeltModel
    emulator: Any

    def actual_kmh(self) -> float:
        reading: float = self.emulator.actual_kmh()
        return reading


@dataclass
class EmulatedMocap:
    settings: SourceSettings
    emulator: Any


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A loopback port nobody uses right now (bound and released)."""
    with socket.socket(socket.AF_INET, kind) as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


@asynccontextmanager
async def emulated_belt(
    kind: str = "modbus-tcp", *, time_scale: float = 1.0
) -> AsyncIterator[EmulatedBelt]:
    """An emulated drive of ``kind`` (modbus-tcp, trackmaster, canopen, sim) on this machine."""
    belt = BeltModel(accel_mps2=DRIVE_ACCEL_MPS2)
    if kind == "modbus-tcp":
        async with _modbus_belt(belt, time_scale) as emulated:
            yield emulated
    elif kind == "trackmaster":
        async with _trackmaster_belt(belt, time_scale) as emulated:
            yield emulated
    elif kind == "canopen":
        async with _canopen_belt(belt, time_scale) as emulated:
            yield emulated
    else:
        raise MocapbenchError(
            f"no emulated belt {kind!r}: choose modbus-tcp, trackmaster or canopen"
        )


@asynccontextmanager
async def _modbus_belt(belt: BeltModel, time_scale: float) -> AsyncIterator[EmulatedBelt]:
    from mocapbench.adapters.treadmill.modbus_emulator import ModbusDriveEmulator
    from mocapbench.adapters.treadmill.modbus_map import ModbusRegisterMap

    register_map = ModbusRegisterMap.from_profile(load_profile("generic-kmh"))
    emulator = ModbusDriveEmulator(register_map, belt, time_scale=time_scale)
    port = free_port()
    await emulator.start_tcp("127.0.0.1", port)
    settings = TreadmillSettings(
        driver="modbus-tcp", profile="generic-kmh", connection={"host": "127.0.0.1", "port": port}
    )
    try:
        yield EmulatedBelt(settings, belt, emulator)
    finally:
        await emulator.stop()


@asynccontextmanager
async def _trackmaster_belt(belt: BeltModel, time_scale: float) -> AsyncIterator[EmulatedBelt]:
    from mocapbench.adapters.treadmill.trackmaster_emulator import TrackmasterEmulator

    device_end, host_end = os.openpty()
    tty.setraw(device_end)
    tty.setraw(host_end)  # or the line discipline mangles 0x0D and high-bit bytes
    emulator = TrackmasterEmulator(belt, time_scale=time_scale)
    emulator.attach(device_end)
    settings = TreadmillSettings(
        driver="trackmaster", profile="trackmaster", connection={"serial": os.ttyname(host_end)}
    )
    try:
        yield EmulatedBelt(settings, belt, emulator)
    finally:
        await emulator.detach()
        os.close(device_end)
        os.close(host_end)


@asynccontextmanager
async def _canopen_belt(belt: BeltModel, time_scale: float) -> AsyncIterator[EmulatedBelt]:
    import canopen

    from mocapbench.adapters.treadmill.canopen_emulator import Cia402DriveEmulator

    profile = load_profile("canopen-vl").section("canopen")
    channel = f"mocapbench-{uuid.uuid4().hex[:8]}"  # a virtual bus of its own
    network = canopen.Network()
    network.NOTIFIER_CYCLE = 0.05  # quick shutdown
    network.connect(interface="virtual", channel=channel)
    emulator = Cia402DriveEmulator(
        int(profile.get("node_id", 5)),
        rpm_per_kmh=float(profile.get("rpm_per_kmh", 300.0)),
        belt=belt,
        time_scale=time_scale,
    )
    emulator.attach(network)
    settings = TreadmillSettings(
        driver="canopen",
        profile="canopen-vl",
        connection={"can_interface": "virtual", "can_channel": channel},
    )
    try:
        yield EmulatedBelt(settings, belt, emulator)
    finally:
        emulator.detach()
        network.disconnect()


def walker_frames(
    key: str, read_belt_kmh: Callable[[], float], rate_hz: float, seed: int = 0
) -> tuple[Skeleton, Iterator[Frame]]:
    """The synthetic subject as system ``key`` captures it, walking on the emulated belt."""
    from mocapbench.motion.walker import belt_follower, skeleton_template, stream_frames

    emulated = PAPER_SYSTEMS.get(key)
    skeleton_name = emulated.walker_skeleton if emulated else key
    profile = emulated.walker_profile if emulated else key
    skeleton = skeleton_template(skeleton_name)
    frames = stream_frames(
        belt_follower(read_belt_kmh),
        skeleton=skeleton_name,
        rate_hz=rate_hz,
        seed=seed,
        profile=profile,
    )
    # the first frame pays for imports and the gait plan (a second or two): pay it now, not
    # inside an emulator's send loop, where it would stall every socket of the event loop
    first = next(frames)
    return skeleton, itertools.chain([first], frames)


@asynccontextmanager
async def emulated_mocap(
    vendor: str,
    skeleton: Skeleton,
    frames: Iterator[Frame],
    *,
    rate_hz: float,
    time_scale: float = 1.0,
) -> AsyncIterator[EmulatedMocap]:
    """The vendor's emulated server on loopback, streaming ``frames``; the source settings that
    reach it."""
    opener = _MOCAP.get(vendor)
    if opener is None:
        raise MocapbenchError(f"no emulated server for {vendor!r}: choose {', '.join(_MOCAP)}")
    async with opener(skeleton, frames, rate_hz, time_scale) as emulated:
        yield emulated


@asynccontextmanager
async def _natnet(
    skeleton: Skeleton, frames: Iterator[Frame], rate_hz: float, time_scale: float
) -> AsyncIterator[EmulatedMocap]:
    from mocapbench.adapters.mocap.natnet.emulator import NatNetEmulator

    emulator = NatNetEmulator(
        skeleton,
        frames,
        rate_hz=rate_hz,
        command_port=0,
        multicast_group=None,
        time_scale=time_scale,
    )
    async with emulator:
        options = {"server": "127.0.0.1", "command_port": emulator.command_port}
        yield EmulatedMocap(SourceSettings(name="natnet", options=options), emulator)


@asynccontextmanager
async def _dtrack(
    skeleton: Skeleton, frames: Iterator[Frame], rate_hz: float, time_scale: float
) -> AsyncIterator[EmulatedMocap]:
    import asyncio

    from mocapbench.adapters.mocap.dtrack.body import body_for_skeleton
    from mocapbench.adapters.mocap.dtrack.emulator import DTrackEmulator

    port = free_port(socket.SOCK_DGRAM)
    body = body_for_skeleton(skeleton)
    emulator = DTrackEmulator(
        ("127.0.0.1", port), body, frames, rate_hz=rate_hz, time_scale=time_scale
    )
    sender = asyncio.create_task(emulator.run(), name="dtrack-emulator")
    try:
        options = {"listen": f"udp://127.0.0.1:{port}"}
        yield EmulatedMocap(SourceSettings(name="dtrack", options=options), emulator)
    finally:
        sender.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await sender


@dataclass(frozen=True)
class _TcpServer:
    """A vendor emulator that serves TCP clients on a port of its own."""

    module: str
    cls: str
    streams_itself: bool  # start() paces frames itself (else run() is the streaming task)
    rate_option: bool = False  # the client takes the rate as an option (not announced)


_TCP_SERVERS = {
    "vicon": _TcpServer("mocapbench.adapters.mocap.vicon.emulator", "ViconEmulator", False),
    "captury": _TcpServer(
        "mocapbench.adapters.mocap.captury.emulator", "CapturyEmulator", False, True
    ),
    "qualisys": _TcpServer("mocapbench.adapters.mocap.qualisys.emulator", "QtmEmulator", True),
}


def _tcp_opener(vendor: str) -> Any:
    spec = _TCP_SERVERS[vendor]

    @asynccontextmanager
    async def opener(
        skeleton: Skeleton, frames: Iterator[Frame], rate_hz: float, time_scale: float
    ) -> AsyncIterator[EmulatedMocap]:
        emulator_class = getattr(importlib.import_module(spec.module), spec.cls)
        emulator = emulator_class(skeleton, frames, port=0, rate_hz=rate_hz, time_scale=time_scale)
        async with _serving(emulator, streams_itself=spec.streams_itself):
            options: dict[str, Any] = {"host": "127.0.0.1", "port": emulator.address[1]}
            if spec.rate_option:
                options["rate_hz"] = rate_hz
            yield EmulatedMocap(SourceSettings(name=vendor, options=options), emulator)

    return opener


@asynccontextmanager
async def _serving(emulator: Any, *, streams_itself: bool) -> AsyncIterator[None]:
    """start(); the streaming task unless start() paces by itself; close() at the end."""
    import asyncio

    await emulator.start()
    streaming = None if streams_itself else asyncio.create_task(emulator.run())
    try:
        yield
    finally:
        if streaming is not None:
            streaming.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await streaming
        await emulator.close()


_MOCAP = {
    "natnet": _natnet,
    "dtrack": _dtrack,
    **{vendor: _tcp_opener(vendor) for vendor in _TCP_SERVERS},
}
