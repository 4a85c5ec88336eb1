"""The Captury: client keeping up with the emulated CapturyLive, side by side with The Captury's
own client (``remotecaptury``, C++ library + Python callback) on the same stream.

Three processes: the emulator (precomputed walker frames, 29 joints, paced at ``--rate``
against the monotonic clock, starting when a client asks for poses), and one receiver at a
time — ours (``CapturySource``) or the official one. Each receiver reports the poses it got, the
gaps (dropped), its process CPU time per pose (all threads, so the official client's C++
receive thread counts too) and the latency from the pose's scheduled send time to the moment
the pose is in Python (the clocks agree: CLOCK_MONOTONIC is system-wide).
Run: ``python -m benchmarks captury [--quick] [--seconds=S] [--rate=HZ]``.
"""

from __future__ import annotations

import asyncio
import itertools
import json
import subprocess
import sys
import threading
import time
from typing import Any

import numpy as np

SERVE = "--serve"
RECEIVE = "--receive"


def _option(argv: list[str], name: str, default: float) -> float:
    for arg in argv:
        if arg.startswith(f"--{name}="):
            return float(arg.split("=", 1)[1])
    return default


# ---------------------------------------------------------------- emulator process


async def _serve(rate_hz: float, count: int) -> None:
    from mocapbench.adapters.mocap.captury import CapturyEmulator
    from mocapbench.motion.walker import skeleton_template, stream_frames

    frames = list(itertools.islice(stream_frames(4.0, skeleton="captury", rate_hz=rate_hz), 1000))
    emulator = CapturyEmulator(
        skeleton_template("captury"), itertools.cycle(frames), port=0, rate_hz=rate_hz
    )
    async with emulator:
        print(emulator.address[1], flush=True)
        while not any(c.streaming for c in emulator.clients):
            await asyncio.sleep(0.001)
        print(time.monotonic_ns(), flush=True)  # frame 0 is scheduled now
        await emulator.run(count)
        await asyncio.sleep(0.5)


# ---------------------------------------------------------------- receivers


def _stats(latencies_ms: list[float]) -> tuple[float, float]:
    if not latencies_ms:
        return float("nan"), float("nan")
    return float(np.percentile(latencies_ms, 50)), float(np.percentile(latencies_ms, 99))


def _receive_ours(port: int, count: int, rate_hz: float) -> dict[str, Any]:
    from mocapbench.adapters.mocap.captury import CapturySource

    arrivals: list[tuple[int, int]] = []

    async def main() -> CapturySource:
        async with CapturySource("127.0.0.1", port) as source:
            deadline = time.monotonic() + count / rate_hz + 10
            async for frame in source.frames():
                arrivals.append((frame.frame_number, time.monotonic_ns()))
                if frame.frame_number >= count - 1 or time.monotonic() > deadline:
                    break
        return source

    cpu = time.process_time()
    source = asyncio.run(main())
    cpu = time.process_time() - cpu
    health = source.health.snapshot()
    return {"frames": health.frames, "dropped": health.dropped, "cpu_s": cpu, "at": arrivals}


def _receive_official(port: int, count: int, rate_hz: float) -> dict[str, Any]:
    import remotecaptury

    arrivals: list[tuple[int, int]] = []
    done = threading.Event()

    def on_pose(actor_id: int, pose: dict[str, Any]) -> None:
        number = round(pose["timestamp"] * rate_hz * 1e-6)
        arrivals.append((number, time.monotonic_ns()))
        if number >= count - 1:
            done.set()

    cpu = time.process_time()
    client = remotecaptury.RemoteCaptury()
    client.connect("127.0.0.1", port)
    client.register_pose_callback(on_pose)
    while not client.get_actors():
        time.sleep(0.001)
    client.start_streaming(client.CAPTURY_STREAM_POSES)
    done.wait(count / rate_hz + 10)
    client.stop_streaming()
    client.disconnect()
    cpu = time.process_time() - cpu
    unique = sorted({number for number, _ in arrivals})
    dropped = (unique[-1] - unique[0] + 1 - len(unique)) if unique else 0
    return {"frames": len(unique), "dropped": dropped, "cpu_s": cpu, "at": arrivals}


# ---------------------------------------------------------------- driver


def _run_pair(which: str, rate_hz: float, count: int) -> dict[str, Any]:
    serve = subprocess.Popen(
        [sys.executable, "-m", "benchmarks.captury", SERVE, str(rate_hz), str(count)],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    assert serve.stdout is not None
    try:
        port = int(serve.stdout.readline())
        args = [RECEIVE, which, str(port), str(count), str(rate_hz)]
        receive = subprocess.Popen(
            [sys.executable, "-m", "benchmarks.captury", *args],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
        )
        start_ns = serve.stdout.readline().strip()
        out, _ = receive.communicate(start_ns + "\n", timeout=count / rate_hz + 60)
        lines = [line for line in out.splitlines() if line.startswith("{")]
        return dict(json.loads(lines[-1]))
    finally:
        serve.kill()
        serve.wait()


def _report(which: str, result: dict[str, Any], count: int) -> tuple[float, float]:
    p50, p99 = _stats(result["lat"])
    per_frame_us = result["cpu_s"] / max(result["frames"], 1) * 1e6
    lost = count - result["frames"]
    print(
        f"| {which} | {result['frames']} / {count} | {result['dropped']} | {lost} | "
        f"{per_frame_us:.1f} | {p50:.2f} | {p99:.2f} |"
    )
    return per_frame_us, p99


def main(argv: list[str]) -> None:
    quick = "--quick" in argv
    rate_hz = _option(argv, "rate", 1000.0)
    seconds = _option(argv, "seconds", 5.0 if quick else 60.0)
    count = int(rate_hz * seconds)
    print(f"emulator -> client on loopback, 29-joint actor, {rate_hz:g} Hz for {seconds:g} s")
    print("| client | poses received | gaps (dropped) | missing | CPU µs/pose | p50 ms | p99 ms |")
    print("|---|---|---|---|---|---|---|")
    ours = _report("mocapbench CapturySource", _run_pair("ours", rate_hz, count), count)
    try:
        import remotecaptury  # noqa: F401
    except ImportError:
        print("(remotecaptury not installed: no side-by-side run)")
        return
    theirs = _report("remotecaptury 1.1.0", _run_pair("official", rate_hz, count), count)
    print(f"\nCPU per pose, ours / official: {ours[0] / theirs[0]:.2f}")


def _child(argv: list[str]) -> None:
    if argv[0] == SERVE:
        asyncio.run(_serve(float(argv[1]), int(argv[2])))
        return
    which, port, count, rate_hz = argv[1], int(argv[2]), int(argv[3]), float(argv[4])
    receive = _receive_ours if which == "ours" else _receive_official
    result = receive(port, count, rate_hz)
    start_ns = int(sys.stdin.readline())  # when the emulator scheduled frame 0
    arrivals = result.pop("at")
    result["lat"] = [(t - start_ns - n * 1e9 / rate_hz) * 1e-6 for n, t in arrivals]
    print(json.dumps(result), flush=True)


if __name__ == "__main__":
    _child(sys.argv[1:])
