"""``mocapbench emulate natnet``: an emulated Motive streaming the synthetic walker."""

from __future__ import annotations

import asyncio
from typing import Annotated

import typer

from mocapbench.adapters.mocap.natnet.codec import SUPPORTED_BITSTREAMS, Version
from mocapbench.adapters.mocap.natnet.emulator import (
    DEFAULT_COMMAND_PORT,
    DEFAULT_DATA_PORT,
    DEFAULT_MULTICAST_GROUP,
    NatNetEmulator,
)
from mocapbench.motion import MocapbenchError
from mocapbench.motion.degrade import profile_names
from mocapbench.motion.skeletons import skeleton_names

from . import TimeScaleOption, emulate_app, err_console

BITSTREAM_CHOICES = ", ".join(str(v) for v in SUPPORTED_BITSTREAMS)


@emulate_app.command("natnet")
def emulate_natnet(
    bitstream: Annotated[
        str, typer.Option(help=f"NatNet bitstream version ({BITSTREAM_CHOICES}).")
    ] = "4.1",
    rate: Annotated[float, typer.Option("--rate", help="Frames per second.", min=1.0)] = 120.0,
    multicast: Annotated[
        str, typer.Option("--multicast", metavar="GROUP", help="Multicast group for data.")
    ] = DEFAULT_MULTICAST_GROUP,
    unicast: Annotated[
        bool, typer.Option("--unicast", help="Send data to each connected client instead.")
    ] = False,
    command_port: Annotated[int, typer.Option(help="Command port.")] = DEFAULT_COMMAND_PORT,
    data_port: Annotated[int, typer.Option(help="Data port (multicast).")] = DEFAULT_DATA_PORT,
    host: Annotated[str, typer.Option(help="Address to serve on.")] = "127.0.0.1",
    skeleton: Annotated[
        str, typer.Option(help=f"Walker skeleton template ({', '.join(skeleton_names())}).")
    ] = "optitrack",
    profile: Annotated[
        str, typer.Option(help=f"Walker degradation profile ({', '.join(profile_names())}).")
    ] = "ideal",
    speed: Annotated[float, typer.Option(help="Walking speed in km/h.")] = 4.0,
    seed: Annotated[int, typer.Option(help="Walker random seed.")] = 0,
    time_scale: TimeScaleOption = 1.0,
) -> None:
    """Emulated Motive: NatNet command and data ports, the synthetic walker as a skeleton
    plus labeled markers, until Ctrl-C."""
    version = Version.parse(bitstream)
    if version not in SUPPORTED_BITSTREAMS:
        raise MocapbenchError(f"--bitstream must be one of {BITSTREAM_CHOICES}, got {bitstream}")
    from mocapbench.motion.walker import skeleton_template, stream_frames  # (imports scipy)

    # the walker raises its own MocapbenchError for an unknown skeleton or profile
    frames = stream_frames(speed, skeleton=skeleton, rate_hz=rate, seed=seed, profile=profile)
    emulator = NatNetEmulator(
        skeleton_template(skeleton),
        frames,
        bitstream=version,
        rate_hz=rate,
        host=host,
        command_port=command_port,
        data_port=data_port,
        multicast_group=None if unicast else multicast,
        skeleton_name=skeleton,
        time_scale=time_scale,
    )
    try:
        asyncio.run(_serve(emulator))
    except KeyboardInterrupt:
        err_console.print(f"stopped after {emulator.frames_sent} frames")
    except OSError as exc:
        raise MocapbenchError(f"cannot serve NatNet on {host}:{command_port}: {exc}") from None


async def _serve(emulator: NatNetEmulator) -> None:
    async with emulator:
        data = (
            "unicast to connected clients"
            if emulator.multicast_group is None
            else f"multicast {emulator.multicast_group}:{emulator.data_port}"
        )
        err_console.print(
            f"NatNet {emulator.bitstream} emulator on {emulator.host}:{emulator.command_port}, "
            f"{data}, {emulator.rate_hz:g} Hz; Ctrl-C to stop",
            highlight=False,
        )
        await emulator.serve_forever()
