"""Vicon DataStream: decode cost, mutation fuzzing, 1 kHz emulator -> client on loopback TCP.

* Decode: one frame packet of the 24-segment Vicon walker subject (global + local segments,
  frame info, timecode, latency, frame rate), bytes to objects and on to a Frame. The
  official ``vicon_dssdk`` is not on PyPI and does not run here, so there is no ratio; the
  numbers are absolute.
* Fuzz: mutated frame and description packets; nothing but ViconDecodeError may escape the
  codec, and the client's packet path (merge, skeleton, Frame) stays up.
* Stream: emulator in its own process -> ViconSource (server push) at 1 kHz: loss, and the
  latency from the emulator's send to the consumer holding the Frame; the same for the
  Tracker UDP object stream (loss only).

Run: ``python -m benchmarks vicon [--quick]`` (``--quick``: 20k fuzz cases, 10 s of stream).
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
import multiprocessing as mp
import sys
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from mocapbench.adapters.mocap.vicon import ViconEmulator, ViconSource
from mocapbench.adapters.mocap.vicon.codec import ViconDecodeError, decode, encode
from mocapbench.adapters.mocap.vicon.emulator import timecode_at
from mocapbench.adapters.mocap.vicon.frames import frame_to_segments, subject_objects
from mocapbench.motion import Frame, Skeleton


def walker_frames(n: int, rate_hz: float) -> tuple[Skeleton, list[Frame]]:
    from mocapbench.motion.walker import skeleton_template, stream_frames

    skeleton = skeleton_template("vicon")
    return skeleton, list(
        itertools.islice(stream_frames(4.0, skeleton="vicon", rate_hz=rate_hz), n)
    )


def cycled(frames: list[Frame], count: int) -> Iterator[Frame]:
    """``count`` frames numbered 0.. from a precomputed cycle (the walker's own cost stays
    out of the emulator's 1 ms budget)."""
    for i, frame in zip(range(count), itertools.cycle(frames), strict=False):
        yield Frame(i, i / 1000.0, 0, frame.position, frame.orientation, frame.valid)


def sample_packets() -> tuple[bytes, bytes]:
    from mocapbench.adapters.mocap.vicon.codec import (
        Contents,
        FrameInfo,
        FrameRateInfo,
        LatencyInfo,
        StreamInfo,
    )

    skeleton, frames = walker_frames(5, 1000.0)
    info, topology = subject_objects(skeleton, 1, "Walker")
    glob, local = frame_to_segments(frames[3], skeleton, 1)
    description = encode([Contents(), StreamInfo.for_rate(1000.0), info, topology])
    frame = encode(
        [
            Contents(((5, 1), (9, 1), (8, 1)), frozenset({1, 2, 28})),
            FrameInfo(1234),
            timecode_at(1.234, 1000.0),
            LatencyInfo((("Processing", 0.0025),)),
            FrameRateInfo((("Frame", 1000.0),)),
            glob,
            local,
        ]
    )
    return description, frame


def best_us(fn: Callable[[], Any], rounds: int = 21, inner: int = 200) -> float:
    best = float("inf")
    for _ in range(rounds):
        started = time.perf_counter()
        for _ in range(inner):
            fn()
        best = min(best, (time.perf_counter() - started) / inner)
    return best * 1e6


def decode_speed() -> list[str]:
    description, frame = sample_packets()
    source = ViconSource()
    source.merge_packet(decode(description))
    source.rate_hz = 1000.0
    assert source.model is not None
    model = source.model

    def to_frame() -> Frame:
        from mocapbench.adapters.mocap.vicon.frames import segments_to_frame

        packet = source.merge_packet(decode(frame))
        assert packet is not None
        return segments_to_frame(packet.global_segments[1], model, packet.frame_number, 0.0, 0)

    decode_us = best_us(lambda: decode(frame))
    frame_us = best_us(to_frame)
    return [
        "| packet | bytes | decode (µs) | decode + Frame (µs) | official client |",
        "|---|---|---|---|---|",
        f"| 24-segment subject: global + local segments, frame info, timecode, latency, rate "
        f"| {len(frame)} | {decode_us:.1f} | {frame_us:.1f} | not runnable here (no ratio) |",
    ]


def mutate(packet: bytes, rng: np.random.Generator) -> bytes:
    data = bytearray(packet)
    for _ in range(int(rng.integers(1, 8))):
        op, pos = int(rng.integers(4)), int(rng.integers(len(data)))
        if op == 0:
            data[pos] = int(rng.integers(256))
        elif op == 1:
            del data[pos : pos + int(rng.integers(1, 16))]
        elif op == 2:
            data[pos:pos] = rng.bytes(int(rng.integers(1, 8)))
        else:
            data[pos : pos + 4] = int(rng.integers(2**32)).to_bytes(4, "little")  # a count/length
        if not data:
            data = bytearray(b"\0")
    return bytes(data)


def fuzz(cases: int) -> list[str]:
    description, frame = sample_packets()
    body = description[8:] + frame[8:]  # both in one packet, as a client's first frame
    both = (0x1A2B0001).to_bytes(4, "little") + len(body).to_bytes(4, "little") + body
    seeds = [description, frame, both]
    rng = np.random.default_rng(2016)
    logging.getLogger("mocapbench").setLevel(logging.ERROR)
    source = ViconSource()
    outcomes = {"decoded": 0, "ViconDecodeError": 0}
    escaped: list[str] = []
    started = time.perf_counter()
    for k in range(cases):
        wire = mutate(seeds[k % len(seeds)], rng)
        try:
            objects = decode(wire)
        except ViconDecodeError:
            outcomes["ViconDecodeError"] += 1
            continue
        except Exception as exc:
            escaped.append(f"{type(exc).__name__}: {exc}")
            continue
        outcomes["decoded"] += 1
        try:
            source._handle_packet(objects, time.monotonic_ns())
        except Exception as exc:
            escaped.append(f"client {type(exc).__name__}: {exc}")
    elapsed = time.perf_counter() - started
    return [
        f"{cases} mutated packets from {len(seeds)} seeds (description, frame, both in one) "
        f"in {elapsed:.1f} s: {outcomes['decoded']} decoded (and fed to the client), "
        f"{outcomes['ViconDecodeError']} ViconDecodeError, **{len(escaped)} other exceptions**"
        + (f" (first: {escaped[0]})" if escaped else "")
    ]


def _serve(port: Any, sent_ns: Any, count: int, rate_hz: float) -> None:
    skeleton, frames = walker_frames(400, rate_hz)

    def remember(frame_number: int, now_ns: int) -> None:
        sent_ns[frame_number - 1] = now_ns

    async def serve() -> None:
        emulator = ViconEmulator(
            skeleton, cycled(frames, count), port=0, rate_hz=rate_hz, on_frame_sent=remember
        )
        await emulator.start()
        port.value = emulator.address[1]
        while not emulator._clients:  # start the clock when the client is there
            await asyncio.sleep(0.01)
        await emulator.run()

    asyncio.run(serve())


async def _receive(
    port: int, count: int, timeout_s: float
) -> tuple[list[int], list[int], ViconSource]:
    numbers: list[int] = []
    yielded_ns: list[int] = []
    source = ViconSource("127.0.0.1", port, reconnect=False)
    async with source:

        async def consume() -> None:
            async for frame in source.frames():
                yielded_ns.append(time.monotonic_ns())
                numbers.append(frame.frame_number)
                if frame.frame_number == count:
                    return

        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(consume(), timeout_s)
    return numbers, yielded_ns, source


def loopback(seconds: float, rate_hz: float = 1000.0) -> list[str]:
    count = int(seconds * rate_hz)
    ctx = mp.get_context("spawn")
    port = ctx.Value("i", 0)
    sent_ns = ctx.Array("q", count, lock=False)
    server = ctx.Process(target=_serve, args=(port, sent_ns, count, rate_hz), daemon=True)
    server.start()
    deadline = time.monotonic() + 30
    while port.value == 0 and time.monotonic() < deadline:
        time.sleep(0.05)
    numbers, yielded_ns, source = asyncio.run(_receive(port.value, count, seconds + 15))
    server.join(10)
    if server.is_alive():
        server.kill()
    sent = np.frombuffer(sent_ns, dtype=np.int64)
    got = np.array(numbers, dtype=np.int64)
    # the first packet (description) was read inside __aenter__, before the consumer ran
    valid = got >= 2
    latency_us = (np.array(yielded_ns, dtype=np.int64)[valid] - sent[got[valid] - 1]) / 1e3
    health = source.health.snapshot()
    lost = count - len(set(numbers))

    def pct(q: float) -> str:
        return f"{np.percentile(latency_us, q):.0f}" if len(latency_us) else "n/a"

    return [
        f"{rate_hz:g} Hz for {seconds:g} s, 24-segment Vicon walker subject (global + local "
        "segments), server push over loopback TCP, emulator in its own process:",
        "",
        "| frames sent | received | lost | dropped (gaps) | malformed | queue overflows "
        "| send→Frame p50 / p99 / max (µs) |",
        "|---|---|---|---|---|---|---|",
        f"| {count} | {len(numbers)} | {lost} | {health.dropped} | {health.malformed} "
        f"| {source.queue_overflows} | {pct(50)} / {pct(99)} / {pct(100)} |",
    ]


def _send_tracker(port: int, count: int, rate_hz: float) -> None:
    from mocapbench.adapters.mocap.vicon import ViconTrackerEmulator

    skeleton, frames = walker_frames(400, rate_hz)
    emulator = ViconTrackerEmulator(
        skeleton, cycled(frames, count), target=("127.0.0.1", port), rate_hz=rate_hz
    )
    asyncio.run(emulator.run())


def tracker_loopback(seconds: float, rate_hz: float = 1000.0) -> list[str]:
    from mocapbench.adapters.mocap.vicon import ViconTrackerSource

    count = int(seconds * rate_hz)

    async def receive() -> tuple[list[int], ViconTrackerSource]:
        numbers: list[int] = []
        source = ViconTrackerSource("udp://127.0.0.1:0", skeleton="vicon", rate_hz=rate_hz)
        async with source:
            ctx = mp.get_context("spawn")
            sender = ctx.Process(
                target=_send_tracker, args=(source.local_address[1], count, rate_hz), daemon=True
            )
            sender.start()

            async def consume() -> None:
                async for frame in source.frames():
                    numbers.append(frame.frame_number)
                    if frame.frame_number == count - 1:
                        return

            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(consume(), seconds + 30)
            sender.join(10)
        return numbers, source

    numbers, source = asyncio.run(receive())
    health = source.health.snapshot()
    return [
        f"{rate_hz:g} Hz for {seconds:g} s (Tracker itself streams at most 100 Hz), 24 objects "
        "per frame in 2 datagrams, emulator in its own process:",
        "",
        "| frames sent | received | lost | dropped (gaps) | malformed |",
        "|---|---|---|---|---|",
        f"| {count} | {len(numbers)} | {count - len(set(numbers))} | {health.dropped} "
        f"| {health.malformed} |",
    ]


def main(argv: list[str] | None = None) -> None:
    args = sys.argv[1:] if argv is None else argv
    quick = "--quick" in args
    print("### Decode cost (per frame, best of 21 rounds)\n")
    print("\n".join(decode_speed()))
    print("\n### Mutation fuzzing\n")
    print("\n".join(fuzz(20_000 if quick else 100_000)))
    print("\n### Emulator → client on loopback\n")
    print("\n".join(loopback(10.0 if quick else 60.0)))
    print("\n### Tracker UDP object stream: emulator → client on loopback\n")
    print("\n".join(tracker_loopback(10.0 if quick else 30.0)))


if __name__ == "__main__":
    main()
