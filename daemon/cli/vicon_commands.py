"""``mocapbench emulate vicon``: an emulated Vicon DataStream server streaming the walker."""

from __future__ import annotations

import asyncio
from typing import TYPE_CHECKING, Annotated

import typer

from mocapbench.motion import MocapbenchError
from mocapbench.motion.degrade import profile_names
from mocapbench.motion.skeletons import skeleton_names

from . import TimeScaleOption, emulate_app, err_console

if TYPE_CHECKING:
    from mocapbench.adapters.mocap.vicon import ViconEmulator

DATASTREAM_PORT = 801  # repeated here so the CLI starts without importing the adapter (scipy)


@emulate_app.command("vicon")
def emulate_vicon(
    host: Annotated[str, typer.Option(help="Address to serve on.")] = "127.0.0.1",
    port: Annotated[int, typer.Option(help="DataStream TCP port.")] = DATASTREAM_PORT,
    rate: Annotated[float, typer.Option("--rate", help="Frames per second.", min=1.0)] = 100.0,
    skeleton: Annotated[
        str, typer.Option(help=f"Walker skeleton template ({', '.join(skeleton_names())}).")
    ] = "vicon",
    profile: Annotated[
        str, typer.Option(help=f"Walker degradation profile ({', '.join(profile_names())}).")
    ] = "ideal",
    speed: Annotated[float, typer.Option(help="Walking speed in km/h.")] = 4.0,
    seed: Annotated[int, typer.Option(help="Walker random seed.")] = 0,
    time_scale: TimeScaleOption = 1.0,
    subject: Annotated[str, typer.Option(help="Subject name the server reports.")] = "Walker",
) -> None:
    """Emulated Nexus/Tracker/Shōgun: DataStream (server push and client pull) of the
    synthetic walker as one subject, until Ctrl-C."""
    from mocapbench.adapters.mocap.vicon import ViconEmulator
    from mocapbench.motion.walker import skeleton_template, stream_frames  # (imports scipy)

    # the walker raises its own MocapbenchError for an unknown skeleton or profile
    frames = stream_frames(speed, skeleton=skeleton, rate_hz=rate, seed=seed, profile=profile)
    emulator = ViconEmulator(
        skeleton_template(skeleton),
        frames,
        host=host,
        port=port,
        rate_hz=rate,
        subject_name=subject,
        time_scale=time_scale,
    )
    try:
        asyncio.run(_serve(emulator))
    except KeyboardInterrupt:
        err_console.print(f"stopped after {emulator.produced} frames")
    except OSError as exc:
        hint = " (ports below 1024 need privileges: try --port 8801)" if port < 1024 else ""
        raise MocapbenchError(f"cannot serve DataStream on {host}:{port}: {exc}{hint}") from None


async def _serve(emulator: ViconEmulator) -> None:
    await emulator.start()
    host, port = emulator.address
    err_console.print(
        f"Vicon DataStream emulator on {host}:{port}, {emulator.rate_hz:g} Hz; Ctrl-C to stop",
        highlight=False,
    )
    await emulator.run()


TRACKER_UDP_PORT = 51001


@emulate_app.command("vicon-tracker")
def emulate_vicon_tracker(
    host: Annotated[
        str, typer.Option(help="Receiver address (unicast, broadcast or multicast group).")
    ] = "127.0.0.1",
    port: Annotated[int, typer.Option(help="Receiver UDP port.")] = TRACKER_UDP_PORT,
    rate: Annotated[float, typer.Option("--rate", help="Frames per second.", min=1.0)] = 100.0,
    skeleton: Annotated[
        str, typer.Option(help=f"Walker skeleton template ({', '.join(skeleton_names())}).")
    ] = "vicon",
    profile: Annotated[
        str, typer.Option(help=f"Walker degradation profile ({', '.join(profile_names())}).")
    ] = "ideal",
    speed: Annotated[float, typer.Option(help="Walking speed in km/h.")] = 4.0,
    seed: Annotated[int, typer.Option(help="Walker random seed.")] = 0,
    time_scale: TimeScaleOption = 1.0,
    interface: Annotated[
        str | None, typer.Option(help="Local address for multicast sending.")
    ] = None,
    count: Annotated[int | None, typer.Option(help="Stop after N frames.")] = None,
) -> None:
    """Emulated Vicon Tracker UDP object stream: one object per walker joint, named after
    it, until Ctrl-C."""
    from mocapbench.adapters.mocap.vicon import ViconTrackerEmulator
    from mocapbench.motion.walker import skeleton_template, stream_frames  # (imports scipy)

    frames = stream_frames(speed, skeleton=skeleton, rate_hz=rate, seed=seed, profile=profile)
    emulator = ViconTrackerEmulator(
        skeleton_template(skeleton),
        frames,
        target=(host, port),
        rate_hz=rate,
        interface=interface,
        time_scale=time_scale,
    )
    err_console.print(
        f"Vicon Tracker UDP object stream to {host}:{port}, {rate:g} Hz; Ctrl-C to stop",
        highlight=False,
    )
    try:
        asyncio.run(emulator.run(count))
    except KeyboardInterrupt:
        pass
    except OSError as exc:
        raise MocapbenchError(f"cannot send to {host}:{port}: {exc}") from None
    err_console.print(f"sent {emulator.sent_frames} frames")
