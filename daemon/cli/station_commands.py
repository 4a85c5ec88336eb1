"""``mocapbench emulate station``: one emulated station (vendor server + belt drive) on loopback.

It prints one JSON line — the ``[source]`` and ``[treadmill]`` settings that reach it — once
both are serving, then runs until Ctrl-C or SIGTERM. The demo and the process tests run it as a
process of its own, as the real hardware would be: the session's process then pays only for
what a station's computer pays for.
"""

from __future__ import annotations

import asyncio
import json
import signal
import sys
from typing import Annotated

import typer

from mocapbench.daemon.cli import emulate_app
from mocapbench.motion import MocapbenchError


@emulate_app.command("station")
def emulate_station(
    system: Annotated[
        str, typer.Option("--system", help="art, vicon, optitrack or captury (the paper's four).")
    ] = "optitrack",
    vendor: Annotated[
        str | None,
        typer.Option("--vendor", help="Vendor server (default: the system's own; or qualisys)."),
    ] = None,
    belt: Annotated[
        str, typer.Option("--belt", help="Emulated drive: modbus-tcp or trackmaster.")
    ] = "modbus-tcp",
    time_scale: Annotated[
        float, typer.Option("--time-scale", help="How much faster than real time.")
    ] = 1.0,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the simulated subject.")] = 1,
) -> None:
    """Serve the synthetic subject on an emulated belt, as SYSTEM would capture it."""
    from mocapbench.daemon.emulated import PAPER_SYSTEMS

    if system not in PAPER_SYSTEMS:
        raise MocapbenchError(f"--system must be one of {', '.join(PAPER_SYSTEMS)}")
    if belt == "canopen":
        raise MocapbenchError(
            "the virtual CAN bus exists inside one process only: an emulated CANopen drive "
            "cannot be served to another process (use a real bus, or the in-process station)"
        )
    if time_scale <= 0:
        raise MocapbenchError("--time-scale must be positive")
    asyncio.run(_serve(system, vendor, belt, time_scale, seed))


async def _serve(
    system: str, vendor: str | None, belt_kind: str, time_scale: float, seed: int
) -> None:
    from mocapbench.daemon.emulated import (
        PAPER_SYSTEMS,
        emulated_belt,
        emulated_mocap,
        walker_frames,
    )

    paper = PAPER_SYSTEMS[system]
    rate = float(paper.system.frame_rate_hz or 120.0)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    async with emulated_belt(belt_kind, time_scale=time_scale) as belt:
        skeleton, frames = walker_frames(system, belt.actual_kmh, rate, seed)
        async with emulated_mocap(
            vendor or paper.source,
            skeleton,
            frames,
            rate_hz=rate,
            time_scale=time_scale,
        ) as mocap:
            ready = {
                "source": mocap.settings.model_dump(mode="json"),
                "treadmill": belt.settings.model_dump(mode="json"),
                "system": paper.system.model_dump(mode="json"),
            }
            sys.stdout.write(json.dumps(ready) + "\n")
            sys.stdout.flush()
            await stop.wait()
