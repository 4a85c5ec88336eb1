"""ZeroMQ frame bus: frame -> subscriber latency with four 250 Hz sources on one publisher.

Four paced sources (21 joints, 250 Hz each, 1000 frames/s in all) publish through one
``FramePublisher`` on loopback TCP; a subscriber in its own process stamps each message on
receipt (``time.monotonic_ns()``, one clock for both processes on Linux) against the frame's
``host_time_ns``, set just before ``publish_frame``. The peer is raw pyzmq: the same pacing,
the same header fields (``json.dumps``) and array bytes sent with ``send_multipart`` on a
plain PUB socket — what ``FramePublisher`` costs on top of ZeroMQ itself. Rounds alternate
(ours, peer, ours, ...) so machine load falls on both alike; the first second of every round
is warm-up and not counted.
Run: ``python -m benchmarks zmq_latency [--seconds=S] [--rounds=N]``.
"""

from __future__ import annotations

import asyncio
import json
import multiprocessing as mp
import time
from collections.abc import Awaitable, Callable
from multiprocessing.connection import Connection
from multiprocessing.synchronize import Event
from typing import Any

import numpy as np
import zmq

from benchmarks import best_of
from mocapbench.adapters.mocap.zmq import FramePublisher
from mocapbench.motion import Frame, Skeleton

SOURCES = ("s0", "s1", "s2", "s3")
RATE_HZ = 250.0
JOINTS = 21
WARMUP_S = 1.0


def subscriber(endpoint: str, stop: Event, results: Connection) -> None:
    """Receive every ``frames.*`` message until ``stop``; send back (source, seq, latency)."""
    sock = zmq.Context().socket(zmq.SUB)
    sock.setsockopt(zmq.RCVHWM, 100_000)
    sock.connect(endpoint)
    sock.setsockopt(zmq.SUBSCRIBE, b"frames.")
    rows: list[tuple[int, int, int]] = []
    results.send("ready")
    while not stop.is_set():
        if not sock.poll(100):
            continue
        parts = sock.recv_multipart()
        now = time.monotonic_ns()
        header = json.loads(parts[1])
        rows.append((SOURCES.index(header["source"]), header["seq"], now - header["host_time_ns"]))
    results.send(np.array(rows, dtype=np.int64).reshape(-1, 3))
    sock.close(0)


def chain(n: int) -> Skeleton:
    rows = [("j0", None, [0.0, 0.0, 1.0])]
    rows += [(f"j{k}", f"j{k - 1}", [0.0, 0.0, 0.05]) for k in range(1, n)]
    return Skeleton.from_edges(rows)


async def paced(seconds: float, send: Callable[[str, Frame], Awaitable[None] | None]) -> int:
    """Four sources, each sending frame k at start + k / 250 s; returns frames sent."""
    rng = np.random.default_rng(0)
    position, orientation = rng.normal(size=(JOINTS, 3)), rng.normal(size=(JOINTS, 4))
    valid = np.ones(JOINTS, bool)
    count = int(seconds * RATE_HZ)
    start = time.monotonic() + 0.05

    async def one(index: int, name: str) -> None:
        offset = index / (RATE_HZ * len(SOURCES))  # interleaved, as independent systems are
        for k in range(count):
            delay = start + offset + k / RATE_HZ - time.monotonic()
            if delay > 0:
                await asyncio.sleep(delay)
            frame = Frame(k, k / RATE_HZ, time.monotonic_ns(), position, orientation, valid)
            maybe = send(name, frame)
            if maybe is not None:
                await maybe

    await asyncio.gather(*(one(i, n) for i, n in enumerate(SOURCES)))
    return count * len(SOURCES)


async def run_ours(seconds: float, endpoint_box: list[str], ready: Callable[[], None]) -> int:
    publisher = FramePublisher("tcp://127.0.0.1:*", hwm=100_000)
    endpoint_box.append(publisher.endpoint)
    skeleton = chain(JOINTS)
    for name in SOURCES:
        await publisher.publish_skeleton(name, skeleton, rate_hz=RATE_HZ)
    ready()
    await asyncio.sleep(0.5)  # the subscriber's subscription reaches the publisher
    try:
        return await paced(seconds, publisher.publish_frame)
    finally:
        await asyncio.sleep(0.2)
        publisher.close()


def raw_send(sock: zmq.Socket[bytes], name: str, seq: int, frame: Frame) -> None:
    """The peer: the same header fields through ``json.dumps``, the same array bytes."""
    header = {
        "v": 1,
        "kind": "frame",
        "source": name,
        "publisher": "peer",
        "seq": seq,
        "frame_number": frame.frame_number,
        "source_time": frame.source_time,
        "host_time_ns": frame.host_time_ns,
        "publish_time_ns": time.time_ns(),
        "age_ns": 0,
        "skeleton": "peer",
        "arrays": [
            {"name": "position", "shape": [JOINTS, 3], "dtype": "<f8"},
            {"name": "orientation", "shape": [JOINTS, 4], "dtype": "<f8"},
            {"name": "valid", "shape": [JOINTS], "dtype": "|u1"},
        ],
    }
    sock.send_multipart(
        [
            f"frames.{name}".encode(),
            json.dumps(header).encode(),
            frame.position.tobytes(),
            frame.orientation.tobytes(),
            frame.valid.astype(np.uint8).tobytes(),
        ]
    )


async def run_peer(seconds: float, endpoint_box: list[str], ready: Callable[[], None]) -> int:
    sock = zmq.Context.instance().socket(zmq.PUB)
    sock.setsockopt(zmq.SNDHWM, 100_000)
    sock.bind("tcp://127.0.0.1:*")
    endpoint_box.append(sock.getsockopt_string(zmq.LAST_ENDPOINT))
    ready()
    await asyncio.sleep(0.5)
    sequence = dict.fromkeys(SOURCES, 0)

    def send(name: str, frame: Frame) -> None:
        raw_send(sock, name, sequence[name], frame)
        sequence[name] += 1

    try:
        return await paced(seconds, send)
    finally:
        await asyncio.sleep(0.2)
        sock.close(0)


def one_round(kind: str, seconds: float) -> tuple[np.ndarray, int]:
    """Latencies (ns) after warm-up, and frames lost, of one round of ``kind``."""
    ctx = mp.get_context("spawn")
    stop = ctx.Event()
    mine, theirs = ctx.Pipe()
    endpoint_box: list[str] = []
    process: Any = None

    def ready() -> None:
        nonlocal process
        process = ctx.Process(target=subscriber, args=(endpoint_box[0], stop, theirs))
        process.start()
        assert mine.recv() == "ready"

    runner = run_ours if kind == "ours" else run_peer
    sent = asyncio.run(runner(seconds + WARMUP_S, endpoint_box, ready))
    stop.set()
    rows: np.ndarray = mine.recv()
    process.join(10)
    counted = rows[rows[:, 1] >= int(WARMUP_S * RATE_HZ)]
    expected = sent - int(WARMUP_S * RATE_HZ) * len(SOURCES)
    return counted[:, 2], expected - len(counted)


def send_cost_us(n: int = 5000) -> tuple[float, float]:
    """Microseconds per frame to hand one frame to ZeroMQ, unpaced, best of 5: ours, raw."""
    rng = np.random.default_rng(0)
    frame = Frame(
        0,
        0.0,
        time.monotonic_ns(),
        rng.normal(size=(JOINTS, 3)),
        rng.normal(size=(JOINTS, 4)),
        np.ones(JOINTS, bool),
    )
    publisher = FramePublisher("tcp://127.0.0.1:*")
    asyncio.run(publisher.publish_skeleton("s0", chain(JOINTS)))

    async def ours() -> None:
        for _ in range(n):
            await publisher.publish_frame("s0", frame)

    raw = zmq.Context.instance().socket(zmq.PUB)
    raw.bind("tcp://127.0.0.1:*")

    def peer() -> None:
        for k in range(n):
            raw_send(raw, "s0", k, frame)

    try:
        mine = best_of(5, lambda: asyncio.run(ours())) / n * 1e6
        theirs = best_of(5, peer) / n * 1e6
    finally:
        publisher.close()
        raw.close(0)
    return mine, theirs


def main(argv: list[str]) -> None:
    options = dict(a.lstrip("-").split("=", 1) for a in argv if "=" in a)
    seconds = float(options.get("seconds", 5))
    rounds = int(options.get("rounds", 3))
    pooled: dict[str, list[np.ndarray]] = {"ours": [], "peer": []}
    lost = {"ours": 0, "peer": 0}
    for _ in range(rounds):
        for kind in ("ours", "peer"):
            latencies, missing = one_round(kind, seconds)
            pooled[kind].append(latencies)
            lost[kind] += missing
    stats = {}
    for kind, parts in pooled.items():
        values = np.concatenate(parts) * 1e-3  # microseconds
        stats[kind] = (len(values), *np.percentile(values, [50, 99]), values.max())
    print(
        f"4 sources x {RATE_HZ:g} Hz, {JOINTS} joints, loopback TCP, "
        f"{rounds} rounds x {seconds:g} s each (after {WARMUP_S:g} s warm-up)\n"
    )
    print("| publisher | frames | p50 µs | p99 µs | max µs | lost |")
    print("|---|---|---|---|---|---|")
    names = {"ours": "FramePublisher", "peer": "raw pyzmq send_multipart"}
    for kind in ("ours", "peer"):
        n, p50, p99, worst = stats[kind]
        print(f"| {names[kind]} | {n} | {p50:.0f} | {p99:.0f} | {worst:.0f} | {lost[kind]} |")
    ours, peer = stats["ours"], stats["peer"]
    print(f"\nratio FramePublisher / raw: p50 {ours[1] / peer[1]:.2f}, p99 {ours[2] / peer[2]:.2f}")
    mine, theirs = send_cost_us()
    print(
        f"\nsend cost per frame, unpaced (no subscriber), best of 5 x 5000: FramePublisher "
        f"{mine:.1f} µs, raw pyzmq {theirs:.1f} µs"
    )


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
