"""The live demo: the whole measuring protocol, for each of the paper's four systems in turn,
through the real code path — an emulated vendor server and an emulated Modbus belt drive on
loopback, the vendor client, SafeTreadmill, the session engine, the recorder and SQLite.

Only two things are simulated: the subject (the synthetic walker, following the belt) and the
hardware behind the wire protocols. Everything runs ``time_scale`` times faster than real time.
"""

from __future__ import annotations

import asyncio
import json
import logging
import sys
from collections.abc import AsyncIterator, Callable, Sequence
from contextlib import asynccontextmanager
from pathlib import Path

from mocapbench.motion import MocapbenchError
from mocapbench.protocol.engine import SessionEngine
from mocapbench.protocol.states import SessionState, Transition

from .emulated import (
    PAPER_SYSTEMS,
    EmulatedBelt,
    EmulatedMocap,
    emulated_belt,
    emulated_mocap,
    walker_frames,
)
from .runner import SessionReport, SessionRequest, SessionRunner
from .settings import Settings, SourceSettings, StorageSettings, TreadmillSettings
from .storage import Database

logger = logging.getLogger(__name__)

DEMO_SYSTEMS = ("art", "vicon", "optitrack", "captury")
#: the station imports numpy/scipy and plans the gait before it says it is ready: about 2 s of
#: CPU, which a machine loaded 13 on 2 cores (other test runs) stretched to 40 s (measured)
STATION_START_TIMEOUT_S = 120.0
#: the session process decodes, counts steps and records every frame in Python (about 0.55 ms
#: of CPU per DTrack frame, 0.4 of it decoding), the station makes and encodes it (0.45 ms): at
#: 800 frames/s the session needed 44 % of a core, all it gets beside two busy processes on two
#: cores, and fell behind until its receive buffer overflowed. 400/s leaves it half its share.
DEMO_MAX_FRAMES_PER_S = 400.0


def system_time_scale(key: str, time_scale: float) -> float:
    """The demo's time scale for system ``key``: ``time_scale``, capped by the frame budget."""
    rate = float(PAPER_SYSTEMS[key].system.frame_rate_hz or 120.0)
    return min(time_scale, DEMO_MAX_FRAMES_PER_S / rate)


def demo_settings(base: Settings, out: Path, time_scale: float, protocol: str) -> Settings:
    return base.model_copy(
        update={
            "data_dir": out / "data",
            "storage": StorageSettings(url=f"sqlite:///{out / 'mocapbench.db'}"),
            "session": base.session.model_copy(
                # a 1 s check at 5x real time still watches 5 s of stream
                update={"time_scale": time_scale, "protocol": protocol, "check_duration_s": 1.0}
            ),
        }
    )


def confirm_when_ready(engine: SessionEngine) -> None:
    """The demo's operator: confirms "subject on the belt and secured" as soon as asked."""
    loop = asyncio.get_running_loop()

    def on_transition(transition: Transition) -> None:
        if transition.target is SessionState.READY:
            loop.call_soon(engine.confirm)

    engine.machine.add_listener(on_transition)


CLI = (sys.executable, "-m", "mocapbench.daemon.cli")


@asynccontextmanager
async def station_process(
    key: str, *, belt_kind: str, time_scale: float, seed: int = 1, vendor: str | None = None
) -> AsyncIterator[tuple[SourceSettings, TreadmillSettings, asyncio.subprocess.Process]]:
    """``mocapbench emulate station`` as a process of its own; the settings that reach it."""
    args = [*CLI, "emulate", "station", "--system", key, "--belt", belt_kind,
            "--time-scale", str(time_scale), "--seed", str(seed)]  # fmt: skip
    if vendor is not None:
        args += ["--vendor", vendor]
    proc = await asyncio.create_subprocess_exec(
        *args, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE
    )
    try:
        assert proc.stdout is not None and proc.stderr is not None
        line = await asyncio.wait_for(proc.stdout.readline(), STATION_START_TIMEOUT_S)
        if not line:
            error = (await proc.stderr.read()).decode(errors="replace").strip()
            raise MocapbenchError(f"the emulated {key} station did not start: {error}")
        ready = json.loads(line)
        yield (
            SourceSettings(**ready["source"]),
            TreadmillSettings(**ready["treadmill"]),
            proc,
        )
    finally:
        if proc.returncode is None:
            proc.terminate()
            try:
                await asyncio.wait_for(proc.wait(), 5.0)
            except TimeoutError:
                proc.kill()
                await proc.wait()


async def run_system(
    key: str,
    settings: Settings,
    db: Database,
    *,
    seed: int = 1,
    belt_kind: str = "modbus-tcp",
    on_engine: Callable[[SessionEngine], None] | None = None,
    on_station: Callable[[EmulatedBelt, EmulatedMocap], None] | None = None,
    in_process: bool = True,
    vendor: str | None = None,
) -> SessionReport:
    """One whole session of system ``key`` on an emulated station, in this process
    (``on_station`` sees the emulated hardware, for tests that make it misbehave) or in a
    process of its own (``in_process=False``, as the demo runs it)."""
    paper = PAPER_SYSTEMS[key]
    time_scale = settings.session.time_scale
    if not in_process:
        async with station_process(
            key, belt_kind=belt_kind, time_scale=time_scale, seed=seed, vendor=vendor
        ) as (source, treadmill, _):
            return await _session(key, settings, db, source, treadmill, seed, on_engine)
    rate = float(paper.system.frame_rate_hz or 120.0)
    async with emulated_belt(belt_kind, time_scale=time_scale) as belt:
        skeleton, frames = walker_frames(key, belt.actual_kmh, rate, seed)
        async with emulated_mocap(
            vendor or paper.source,
            skeleton,
            frames,
            rate_hz=rate,
            time_scale=time_scale,
        ) as mocap:
            if on_station is not None:
                on_station(belt, mocap)
            return await _session(key, settings, db, mocap.settings, belt.settings, seed, on_engine)


async def _session(
    key: str,
    settings: Settings,
    db: Database,
    source: SourceSettings,
    treadmill: TreadmillSettings,
    seed: int,
    on_engine: Callable[[SessionEngine], None] | None,
) -> SessionReport:
    paper = PAPER_SYSTEMS[key]
    station = settings.model_copy(
        update={"source": source, "treadmill": treadmill, "system": paper.system}
    )
    request = SessionRequest(
        subject=f"demo-S{seed:02d}",
        operator="mocapbench demo",
        system=paper.system,
        protocol=settings.session.protocol,
    )
    runner = SessionRunner(station, request, db)

    def attach(engine: SessionEngine) -> None:
        confirm_when_ready(engine)
        if on_engine is not None:
            on_engine(engine)

    return await runner.run(on_engine=attach)


async def run_demo(
    settings: Settings,
    systems: Sequence[str] = DEMO_SYSTEMS,
    *,
    seed: int = 1,
    on_engine: Callable[[str, SessionEngine], None] | None = None,
) -> dict[str, SessionReport]:
    db = Database.from_url(settings.storage.url)
    db.upgrade()
    reports: dict[str, SessionReport] = {}
    for key in systems:

        def attach(engine: SessionEngine, key: str = key) -> None:
            if on_engine is not None:
                on_engine(key, engine)

        scale = system_time_scale(key, settings.session.time_scale)
        session = settings.session.model_copy(update={"time_scale": scale})
        reports[key] = await run_system(
            key,
            settings.model_copy(update={"session": session}),
            db,
            seed=seed,
            on_engine=attach,
            in_process=False,
        )
    return reports
