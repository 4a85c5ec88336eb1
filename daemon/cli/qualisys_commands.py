"""``mocapbench emulate qualisys``: an emulated QTM RT server streaming the synthetic walker."""

from __future__ import annotations

import asyncio
from typing import TYPE_CHECKING, Annotated

import typer

from mocapbench.motion import MocapbenchError

from . import TimeScaleOption, emulate_app, err_console

if TYPE_CHECKING:
    from mocapbench.adapters.mocap.qualisys.emulator import QtmEmulator

DEFAULT_PORT = 22223  # QTM's little-endian RT port


@emulate_app.command("qualisys")
def emulate_qualisys(
    host: Annotated[str, typer.Option(help="Address to serve on.")] = "127.0.0.1",
    port: Annotated[int, typer.Option(help="TCP port (QTM's little-endian RT port).")] = (
        DEFAULT_PORT
    ),
    rate: Annotated[float, typer.Option("--rate", help="Frames per second.", min=1.0)] = 100.0,
    skeleton: Annotated[str, typer.Option(help="Walker skeleton template.")] = "vicon",
    profile: Annotated[str, typer.Option(help="Walker degradation profile.")] = "ideal",
    speed: Annotated[float, typer.Option(help="Walking speed in km/h.")] = 4.0,
    seed: Annotated[int, typer.Option(help="Walker random seed.")] = 0,
    time_scale: TimeScaleOption = 1.0,
    count: Annotated[int | None, typer.Option(help="Stop after N frames.")] = None,
) -> None:
    """Emulated QTM: RT protocol 1.25 on TCP (frames over TCP or UDP), the synthetic walker
    as a skeleton and one 6DOF body per segment, until Ctrl-C."""
    # imported here: every command pays for the imports of every command module
    from mocapbench.adapters.mocap.qualisys.emulator import QtmEmulator
    from mocapbench.motion.walker import skeleton_template, stream_frames

    # the walker raises its own MocapbenchError for an unknown skeleton or profile
    frames = stream_frames(speed, skeleton=skeleton, rate_hz=rate, seed=seed, profile=profile)
    emulator = QtmEmulator(
        skeleton_template(skeleton),
        frames,
        rate_hz=rate,
        host=host,
        port=port,
        skeleton_name=skeleton,
        time_scale=time_scale,
    )
    try:
        asyncio.run(_serve(emulator, count))
    except KeyboardInterrupt:
        pass
    except OSError as exc:
        raise MocapbenchError(f"cannot serve QTM RT on {host}:{port}: {exc}") from None
    err_console.print(f"stopped after {emulator.sent_frames} frames")


async def _serve(emulator: QtmEmulator, count: int | None) -> None:
    async with emulator:
        host, port = emulator.address
        err_console.print(
            f"QTM RT emulator on {host}:{port}, {emulator.rate_hz:g} Hz, "
            f"skeleton {emulator.definition.name!r}; Ctrl-C to stop",
            highlight=False,
        )
        await emulator.wait(count)
