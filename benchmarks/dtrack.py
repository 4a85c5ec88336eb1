"""DTrack: mutation fuzzing of the codec and the client, decode speed, 1 kHz loopback stream.

* Fuzz: >= 100 000 mutated datagrams seeded with the published DTrack2 example and emulator
  output; nothing but DTrackDecodeError may escape ``decode``, and the client's datagram path
  counts every bad one and goes on. (No public DTrack decoder is on PyPI to compare against;
  the numbers are absolute.)
* Decode: one ART-Human frame (19 joints), datagram to Frame, per-frame microseconds.
* Stream: emulator (own process) -> client on loopback at 1 kHz: loss, and p50/p99 of the
  latency from the send time in the datagram's ``ts2`` to the Frame leaving the client.
Run: ``python -m benchmarks dtrack [--cases=N] [--seconds=S]``.
"""

from __future__ import annotations

import asyncio
import logging
import random
import sys
import time
from pathlib import Path

import numpy as np

from mocapbench.adapters.mocap.dtrack import DTrackSource, load_body
from mocapbench.adapters.mocap.dtrack.codec import DTrackDecodeError, decode, encode
from mocapbench.adapters.mocap.dtrack.emulator import dtrack_message
from mocapbench.motion import Frame

PUBLISHED_EXAMPLE = (
    b"fr 3823\r\nts 44597.741924\r\n6dcal 1\r\n"
    b"6df2 1 1 [0 -1.000 8 3][0.000 0.000 0.000][0.000000 0.000000 0.000000 0.000000 0.000000 "
    b"0.000000 0.000000 0.000000 0.000000][0 0.00 0.00 0.00]\r\n"
    b"6d 1 [0 1.000][84.203 37.681 172.102 99.1970 6.7130 9.6575][0.979069 0.086946 0.184021 "
    b"-0.166608 -0.176923 0.970021 0.116897 -0.980377 -0.158734]\r\n3d 0\r\n\0"
)
ALPHABET = b"0123456789 .-+e[]\r\n\0frtsdj6ilgcaxn"
BODY = load_body()


def moving_frames(n: int, rate_hz: float) -> list[Frame]:
    j = BODY.skeleton.n_joints
    rng = np.random.default_rng(0)
    out = []
    for k in range(n):
        quat = rng.normal(size=(j, 4))
        quat /= np.linalg.norm(quat, axis=1, keepdims=True)
        out.append(Frame(k, k / rate_hz, 0, rng.normal(size=(j, 3)), quat, np.ones(j, bool)))
    return out


def mutate(seed: bytes, rng: random.Random) -> bytes:
    data = bytearray(seed)
    for _ in range(rng.randint(1, 8)):
        op, pos = rng.randrange(5), rng.randrange(len(data) + 1)
        if op == 0 and data:
            del data[pos : pos + rng.randint(1, 16)]
        elif op == 1:
            data[pos:pos] = bytes(rng.choice(ALPHABET) for _ in range(rng.randint(1, 6)))
        elif op == 2 and data:
            data[min(pos, len(data) - 1)] = rng.randrange(256)
        elif op == 3 and data:
            start = rng.randrange(len(data))
            data[pos:pos] = data[start : start + rng.randint(1, 64)]  # duplicate a piece
        else:
            del data[pos:]
    return bytes(data)


def fuzz(cases: int) -> None:
    # the client's receive path runs on an event loop (its reorder window sets timers there)
    asyncio.run(_fuzz(cases))


async def _fuzz(cases: int) -> None:
    seeds = [PUBLISHED_EXAMPLE] + [
        encode(dtrack_message(f, BODY, k, 1.7e9 + k)) for k, f in enumerate(moving_frames(3, 60))
    ]
    rng = random.Random(2016)
    source = DTrackSource("udp://127.0.0.1:0")
    logging.getLogger("mocapbench").setLevel(logging.ERROR)  # the client warns once; expected
    decoded = rejected = 0
    started = time.perf_counter()
    for _ in range(cases):
        datagram = mutate(rng.choice(seeds), rng)
        try:
            decode(datagram)
            decoded += 1
        except DTrackDecodeError:
            rejected += 1
        source.on_datagram(datagram, time.monotonic_ns())  # the client's receive path
    elapsed = time.perf_counter() - started
    health = source.health.snapshot()
    print(
        f"fuzz: {cases} mutated datagrams in {elapsed:.1f} s: {decoded} decoded, {rejected} "
        f"rejected with DTrackDecodeError, 0 other exceptions; client counted "
        f"{health.malformed} malformed and went on"
    )
    assert health.malformed == rejected


def decode_speed() -> None:
    source = DTrackSource("udp://127.0.0.1:0")
    datagrams = [
        encode(dtrack_message(f, BODY, k + 1, 1.7e9 + k))
        for k, f in enumerate(moving_frames(200, 60))
    ]
    best = float("inf")
    for _ in range(5):
        started = time.perf_counter()
        for datagram in datagrams:
            source.frame_from_message(decode(datagram), 0)
        best = min(best, (time.perf_counter() - started) / len(datagrams))
    size = len(datagrams[0])
    print(f"decode: {BODY.skeleton.n_joints}-joint 6dj datagram ({size} B) to Frame: "
          f"{best * 1e6:.0f} us per frame ({1 / best:.0f} frames/s)")  # fmt: skip


SENDER = """
import asyncio, sys
import benchmarks.dtrack as b
from mocapbench.adapters.mocap.dtrack import DTrackEmulator
port, n, rate = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3])
frames = b.moving_frames(500, rate)
emulator = DTrackEmulator(("127.0.0.1", port), b.BODY, iter(frames * (n // 500 + 1)), rate_hz=rate)
asyncio.run(emulator.run(n))
"""


async def stream(seconds: float, rate_hz: float = 1000.0) -> None:
    """The emulator runs in a process of its own; latency = Frame out of the client minus the
    send time the emulator wrote into ``ts2`` (both from the system's wall clock)."""
    n = round(seconds * rate_hz)
    latencies_us: list[int] = []
    in_client_ns: list[int] = []
    async with DTrackSource("udp://127.0.0.1:0") as source:
        sender = await asyncio.create_subprocess_exec(
            sys.executable, "-c", SENDER, str(source.local_address[1]), str(n), str(rate_hz),
            cwd=Path(__file__).resolve().parents[1],
        )  # fmt: skip

        async def consume() -> None:
            async for frame in source.frames():
                latencies_us.append(time.time_ns() // 1000 - round(frame.source_time * 1e6))
                in_client_ns.append(time.monotonic_ns() - frame.host_time_ns)
                if frame.frame_number >= n:
                    return

        consumer = asyncio.create_task(consume())
        started = time.perf_counter()
        await sender.wait()
        try:
            await asyncio.wait_for(consumer, 2.0)
        except TimeoutError:
            consumer.cancel()
        elapsed = time.perf_counter() - started
        health = source.health.snapshot()
    lat, inside = np.array(latencies_us) / 1e3, np.array(in_client_ns) / 1e6
    print(f"stream: {n} frames at {rate_hz:g} Hz over {elapsed:.1f} s: received {health.frames}, "
          f"dropped {health.dropped}, lost {n - health.frames}\n"
          f"  ts2 stamp to Frame: p50 {np.percentile(lat, 50):.3f} ms, p99 "
          f"{np.percentile(lat, 99):.3f} ms\n"
          f"  datagram received to Frame: p50 {np.percentile(inside, 50):.3f} ms, p99 "
          f"{np.percentile(inside, 99):.3f} ms")  # fmt: skip


def main(argv: list[str]) -> None:
    options = dict(a.lstrip("-").split("=", 1) for a in argv if "=" in a)
    fuzz(int(options.get("cases", 100_000)))
    decode_speed()
    asyncio.run(stream(float(options.get("seconds", 10))))


if __name__ == "__main__":
    main(sys.argv[1:])
