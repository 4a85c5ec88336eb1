"""CPU per frame of the whole live path — decode -> fan-out -> live step counter -> recorder —
with four sources at 250 Hz, side by side with the bare clients (decode only) in the same run.

Four NatNet emulators stream the synthetic walker at 250 Hz from a child process (the hardware's
side); this process runs four NatNetSource clients. The bare pass discards every frame; the live
pass gives each frame to a LiveStepCounter and to the session recorder (frames file, flushed per
frame; the NatNet datagrams to pcapng through the tap), as a session does. CPU time is this
process's (user + system) over the run, divided by the frames received.

``python -m benchmarks live_path [--quick]`` (10 s per pass; the full run 30 s).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import multiprocessing as mp
import resource
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from mocapbench.adapters.mocap.natnet.client import NatNetSource

RATE_HZ = 250.0
SOURCES = 4


def _cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def _serve(ports: Any, stop: Any) -> None:
    """Child process: four NatNet emulators (unicast) streaming the walker at 250 Hz."""
    from mocapbench.adapters.mocap.natnet.emulator import NatNetEmulator
    from mocapbench.motion.walker import skeleton_template, stream_frames

    async def main() -> None:
        emulators = [
            NatNetEmulator(
                skeleton_template("optitrack"),
                stream_frames(4.0, skeleton="optitrack", rate_hz=RATE_HZ, seed=i),
                rate_hz=RATE_HZ,
                command_port=0,
                multicast_group=None,
            )
            for i in range(SOURCES)
        ]
        async with contextlib.AsyncExitStack() as stack:
            for emulator in emulators:
                await stack.enter_async_context(emulator)
            ports.put([e.command_port for e in emulators])
            while not stop.is_set():
                await asyncio.sleep(0.1)

    asyncio.run(main())


async def _consume(ports: list[int], seconds: float, live: bool, folder: Path) -> dict[str, Any]:
    from mocapbench.daemon.recording import SessionRecorder
    from mocapbench.protocol.steps import LiveStepCounter

    sources = [NatNetSource(command_port=port) for port in ports]
    async with contextlib.AsyncExitStack() as stack:
        for source in sources:
            await stack.enter_async_context(source)
        counts = [0] * len(sources)
        steps = [0] * len(sources)
        recorders: list[SessionRecorder] = []

        async def pump(i: int, source: NatNetSource) -> None:
            counter = None
            recorder = None
            if live:
                recorder = SessionRecorder(folder / f"s{i}", source, {"benchmark": True})
                recorders.append(recorder)
            async for frame in source.frames():
                counts[i] += 1
                if not live or recorder is None:
                    continue
                if counter is None:
                    assert source.skeleton is not None
                    counter = LiveStepCounter(source.skeleton, RATE_HZ)
                steps[i] += len(counter.push(frame))
                recorder.on_frame(frame, None)

        await asyncio.sleep(1.0)  # the clients have their descriptions; the stream is steady
        tasks = [asyncio.create_task(pump(i, s)) for i, s in enumerate(sources)]
        await asyncio.sleep(0.5)
        start_counts, start_cpu, start_wall = sum(counts), _cpu_s(), time.monotonic()
        await asyncio.sleep(seconds)
        frames = sum(counts) - start_counts
        cpu = _cpu_s() - start_cpu
        wall = time.monotonic() - start_wall
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await task
        for recorder in recorders:
            recorder.close()
        dropped = sum(s.health.snapshot().dropped for s in sources)
    return {
        "frames": frames,
        "fps": frames / wall,
        "cpu_us_per_frame": 1e6 * cpu / frames if frames else float("nan"),
        "cpu_share": cpu / wall,
        "dropped": dropped,
        "steps": sum(steps),
    }


def main(argv: list[str]) -> None:
    seconds = 10.0 if "--quick" in argv else 30.0
    ctx = mp.get_context("spawn")
    ports_queue = ctx.Queue()
    stop = ctx.Event()
    server = ctx.Process(target=_serve, args=(ports_queue, stop), daemon=True)
    server.start()
    try:
        ports = ports_queue.get(timeout=60)
        results = {}
        with tempfile.TemporaryDirectory() as tmp:
            for name, live in (("bare clients (decode only)", False), ("whole live path", True)):
                results[name] = asyncio.run(_consume(ports, seconds, live, Path(tmp)))
    finally:
        stop.set()
        server.join(10)
    print(f"four NatNet sources at {RATE_HZ:g} Hz, {seconds:g} s per pass\n")
    print("| pass | frames/s | CPU per frame (us) | CPU share of one core | dropped | steps |")
    print("|---|---|---|---|---|---|")
    for name, r in results.items():
        print(
            f"| {name} | {r['fps']:.0f} | {r['cpu_us_per_frame']:.0f} | "
            f"{100 * r['cpu_share']:.0f} % | {r['dropped']} | {r['steps']} |"
        )
    bare, whole = results.values()
    ratio = whole["cpu_us_per_frame"] / bare["cpu_us_per_frame"]
    print(f"\nwhole live path / bare clients: {ratio:.2f}x CPU per frame")
    json.dump(results, sys.stderr)
    sys.stderr.write("\n")


if __name__ == "__main__":
    main(sys.argv[1:])
