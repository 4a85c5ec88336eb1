"""The Captury: client keeping up with the emulated CapturyLive, side by side with The Captury's
own client (``remotecaptury``, C++ library + Python callback) on the same stream.

Three processes: the emulator (precomputed walker frames, 29 joints, paced at ``--rate``
against the monotonic clock, starting when a client asks for poses), and one receiver at a
time — ours (``CapturySource``) or the official one. Each receiver reports the poses it got, the
gaps (dropped), its process CPU time per pose (all threads, so the official client's C++
receive thread counts too) and the latency from the pose's scheduled send time to the moment
the pose is in Python (the clocks agree: CLOCK_MONOTONIC is system-wide).
Also: the cost of our decode alone (packet bytes -> canonical Frame, best of 7 rounds) and
mutation fuzzing of the codec (nothing but CapturyDecodeError may escape).
Run: ``python -m benchmarks captury [--quick] [--seconds=S] [--rate=HZ] [--cases=N]``.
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


def _seed_packets() -> list[bytes]:
    from mocapbench.adapters.mocap.captury import codec
    from mocapbench.adapters.mocap.captury.frames import actor_from_skeleton, pose_values
    from mocapbench.motion.walker import skeleton_template, stream_frames

    skeleton = skeleton_template("captury")
    frame = next(stream_frames(4.0, skeleton="captury", rate_hz=100.0))
    actor = actor_from_skeleton(skeleton, 1000, "walker")
    return [
        codec.encode(codec.Pose(1000, 10_000, pose_values(frame))),
        codec.encode(codec.Pose(1000, 10_000, pose_values(frame), version=1)),
        codec.encode(actor),
        codec.encode(codec.Actor(1000, "w", actor.joints, actor.num_joints, 1)),
        codec.encode(codec.StreamRequest(1, -1, ("127.0.0.1", 4000), (1, 2))),
        codec.encode(codec.Framerate(100, 1)),
    ]


def decode_cost() -> None:
    from mocapbench.adapters.mocap.captury import codec
    from mocapbench.adapters.mocap.captury.frames import pose_to_frame

    packet = _seed_packets()[0]
    rounds = []
    for _ in range(7):
        started = time.perf_counter()
        for _ in range(2000):
            pose = codec.decode(packet)
            assert isinstance(pose, codec.Pose)
            pose_to_frame(pose, 29, 1, 0)
        rounds.append((time.perf_counter() - started) / 2000 * 1e6)
    print(f"\ndecode, 29-joint capturyPose2 -> canonical Frame: {min(rounds):.1f} µs per pose")


def fuzz(cases: int) -> None:
    import random

    from mocapbench.adapters.mocap.captury import codec

    rng = random.Random(2016)
    seeds = _seed_packets()
    decoded = rejected = 0
    started = time.perf_counter()
    for _ in range(cases):
        data = bytearray(rng.choice(seeds))
        for _ in range(rng.randint(1, 6)):
            position = rng.randrange(len(data) + 1)
            operation = rng.randrange(4)
            if operation == 0 and data:
                data[min(position, len(data) - 1)] = rng.randrange(256)
            elif operation == 1:
                del data[position : position + rng.randint(1, 32)]
            elif operation == 2:
                data[position:position] = bytes(rng.randrange(256) for _ in range(4))
            else:
                del data[position:]
        if len(data) >= 8 and rng.random() < 0.5:  # a consistent size reaches the body decoders
            data[4:8] = len(data).to_bytes(4, "little")
        try:
            codec.decode(bytes(data))
            decoded += 1
        except codec.CapturyDecodeError:
            rejected += 1
    elapsed = time.perf_counter() - started
    print(
        f"fuzz: {cases} mutated packets, {decoded} decoded, {rejected} CapturyDecodeError, "
        f"nothing else escaped ({elapsed:.1f} s)"
    )


def main(argv: list[str]) -> None:
    quick = "--quick" in argv
    decode_cost()
    fuzz(int(_option(argv, "cases", 10_000 if quick else 100_000)))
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
