"""``mocapbench emulate captury``: an emulated CapturyLive streaming the synthetic walker."""

from __future__ import annotations

import asyncio
from typing import TYPE_CHECKING, Annotated

import typer

from mocapbench.motion import MocapbenchError

from . import TimeScaleOption, emulate_app, err_console

if TYPE_CHECKING:
    from mocapbench.adapters.mocap.captury import CapturyEmulator

DEFAULT_PORT = 2101  # CapturyLive's RemoteCaptury port (the adapter's DEFAULT_PORT)


@emulate_app.command("captury")
def emulate_captury(
    host: Annotated[str, typer.Option(help="Address to serve on.")] = "127.0.0.1",
    port: Annotated[int, typer.Option(help="RemoteCaptury TCP port (UDP too).")] = DEFAULT_PORT,
    rate: Annotated[float, typer.Option("--rate", help="Frames per second.", min=1.0)] = 100.0,
    skeleton: Annotated[str, typer.Option(help="Walker skeleton template.")] = "captury",
    profile: Annotated[str, typer.Option(help="Walker degradation profile.")] = "captury",
    speed: Annotated[float, typer.Option(help="Walking speed in km/h.")] = 4.0,
    seed: Annotated[int, typer.Option(help="Walker random seed.")] = 0,
    time_scale: TimeScaleOption = 1.0,
    joint_layout: Annotated[
        int, typer.Option(help="Actor packet layout: 1 (actor), 2 (actor2) or 3 (actor3).")
    ] = 3,
    count: Annotated[int | None, typer.Option(help="Stop after N frames.")] = None,
) -> None:
    """Emulated CapturyLive: RemoteCaptury on TCP (actors, stream requests) and UDP (poses)
    from the same port, the synthetic walker as one actor, until Ctrl-C."""
    if joint_layout not in (1, 2, 3):
        raise MocapbenchError("--joint-layout must be 1, 2 or 3")
    # imported here: every command pays for the imports of every command module
    from mocapbench.adapters.mocap.captury import CapturyEmulator
    from mocapbench.motion.walker import skeleton_template, stream_frames

    # the walker raises its own MocapbenchError for an unknown skeleton or profile
    frames = stream_frames(speed, skeleton=skeleton, rate_hz=rate, seed=seed, profile=profile)
    emulator = CapturyEmulator(
        skeleton_template(skeleton),
        frames,
        host=host,
        port=port,
        rate_hz=rate,
        joint_layout=joint_layout,
        time_scale=time_scale,
    )
    try:
        asyncio.run(_serve(emulator, count))
    except KeyboardInterrupt:
        pass
    except OSError as exc:
        raise MocapbenchError(f"cannot serve RemoteCaptury on {host}:{port}: {exc}") from None
    err_console.print(f"produced {emulator.sent} poses")


async def _serve(emulator: CapturyEmulator, count: int | None) -> None:
    async with emulator:
        err_console.print(
            f"CapturyLive emulator on {emulator.host}:{emulator.address[1]} (tcp+udp), "
            f"{emulator.rate_hz:g} Hz; Ctrl-C to stop",
            highlight=False,
        )
        await emulator.run(count)
