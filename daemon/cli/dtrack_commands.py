"""``mocapbench emulate dtrack``: an emulated A.R.T. DTrack streaming the synthetic walker."""

from __future__ import annotations

import asyncio
import contextlib
import importlib
from typing import Annotated

import typer

from mocapbench.adapters.net import parse_udp_url
from mocapbench.daemon.cli import TimeScaleOption, emulate_app, err_console
from mocapbench.motion import MocapbenchError


@emulate_app.command("dtrack")
def emulate_dtrack(
    to: Annotated[
        str, typer.Option("--to", help="udp://HOST:PORT of the receiver (or a multicast group).")
    ] = "udp://127.0.0.1:5000",
    rate: Annotated[float, typer.Option("--rate", help="Frames per second.")] = 60.0,
    skeleton: Annotated[str, typer.Option("--skeleton", help="Walker skeleton template.")] = "art",
    profile: Annotated[
        str, typer.Option("--profile", help="Walker degradation profile.")
    ] = "ideal",
    speed: Annotated[float, typer.Option("--speed", help="Walking speed in km/h.")] = 4.0,
    seed: Annotated[int, typer.Option("--seed", help="Walker random seed.")] = 0,
    time_scale: TimeScaleOption = 1.0,
    interface: Annotated[
        str | None, typer.Option("--interface", help="Local address for multicast sending.")
    ] = None,
    count: Annotated[int | None, typer.Option("--count", help="Stop after N frames.")] = None,
    clock_drift_ppm: Annotated[
        float,
        typer.Option("--clock-drift-ppm", help="The controller's clock runs this much fast."),
    ] = 0.0,
    clock_jump_ms: Annotated[
        float, typer.Option("--clock-jump-ms", help="Step every timestamp by this much...")
    ] = 0.0,
    clock_jump_at: Annotated[
        int | None, typer.Option("--clock-jump-at", help="...from this datagram on.")
    ] = None,
    delay_ms: Annotated[
        float, typer.Option("--delay-ms", help="Hold each datagram this long after its time.")
    ] = 0.0,
    delay_jitter_ms: Annotated[
        float, typer.Option("--delay-jitter-ms", help="Plus a uniform random 0..this.")
    ] = 0.0,
) -> None:
    """Stream the synthetic walker as DTrack ASCII output (6dj ART-Human) until Ctrl-C."""
    # imported here: every command pays for the imports of every command module
    from mocapbench.adapters.mocap.dtrack import DTrackEmulator
    from mocapbench.adapters.mocap.dtrack.body import body_for_skeleton

    if rate <= 0:
        raise MocapbenchError("--rate must be positive")
    if delay_ms < 0 or delay_jitter_ms < 0:
        raise MocapbenchError("--delay-ms and --delay-jitter-ms must be >= 0")
    if not -1e5 < clock_drift_ppm < 1e5:
        raise MocapbenchError("--clock-drift-ppm must be within +-100000")
    target = parse_udp_url(to)
    try:  # imported by name: the walker is another module's work, typed there
        walker = importlib.import_module("mocapbench.motion.walker")
    except ImportError:
        raise MocapbenchError(
            "the synthetic walker (mocapbench.motion.walker) is missing"
        ) from None
    try:
        template = walker.skeleton_template(skeleton)
        frames = walker.stream_frames(
            speed, skeleton=skeleton, rate_hz=rate, seed=seed, profile=profile
        )
    except (KeyError, ValueError) as exc:
        raise MocapbenchError(f"walker: {exc}") from None
    emulator = DTrackEmulator(
        target,
        body_for_skeleton(template),
        frames,
        rate_hz=rate,
        interface=interface,
        time_scale=time_scale,
        clock_drift_ppm=clock_drift_ppm,
        clock_jump_s=clock_jump_ms * 1e-3,
        clock_jump_at=clock_jump_at,
        delay_s=delay_ms * 1e-3,
        delay_jitter_s=delay_jitter_ms * 1e-3,
        seed=seed,
    )
    with contextlib.suppress(KeyboardInterrupt):
        asyncio.run(emulator.run(count))
    err_console.print(f"sent {emulator.sent} frames")
