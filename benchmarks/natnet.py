"""NatNet benchmarks: decode speed vs PyPI ``natnet`` 0.3.0, a mutation fuzz run, and the
emulator -> client loopback stream at 1 kHz (loss and datagram-to-Frame latency).

``python -m benchmarks natnet`` (or ``python -m benchmarks.natnet``); ``--quick`` shortens the
loopback run to 10 s and the fuzz run to 20k cases (the full run: 60 s and 100k cases).
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import multiprocessing as mp
import sys
import time
import timeit
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from mocapbench.adapters.mocap.natnet import NatNetError, codec
from mocapbench.adapters.mocap.natnet.client import NatNetSource
from mocapbench.adapters.mocap.natnet.codec import FrameOfData, Version
from mocapbench.adapters.mocap.natnet.emulator import NatNetEmulator
from mocapbench.adapters.mocap.natnet.wire import frame_to_json
from mocapbench.motion import Frame, Skeleton

FIXTURES = Path(__file__).resolve().parents[1] / ".." / "shared" / "fixtures" / "natnet"
V41 = Version(4, 1)
V30 = Version(3, 0)


# -- decode speed ------------------------------------------------------------------------------
def skeleton_frame_4_1() -> bytes:
    """NatNet 4.1 frame: one 21-bone skeleton and 50 labeled markers (the issue's case)."""
    rng = np.random.default_rng(0)
    bones = codec.rigid_body_records(
        (1 << 16) | np.arange(1, 22), rng.normal(size=(21, 3)), rng.normal(size=(21, 4))
    )
    markers = codec.labeled_marker_records([1] * 50, range(1, 51), rng.normal(size=(50, 3)))
    frame = FrameOfData(
        123456,
        skeletons=[codec.SkeletonData(1, bones)],
        labeled_markers=markers,
        timestamp=1029.5,
        camera_mid_exposure=1,
        camera_data_received=2,
        transmit_timestamp=3,
        precision_timestamp_seconds=0,
        precision_timestamp_fraction=0,
    )
    return codec.encode(frame, V41)


def natnet_0_3_decoder(version: Version) -> Callable[[bytes], Any]:
    import natnet  # test-only peer

    peer_version = natnet.Version(*version)
    read_frame = natnet.DataFrame.read_from_buffer

    def decode(datagram: bytes) -> Any:
        buffer = natnet.packet_buffer.PacketBuffer(datagram)
        buffer.read_uint16(), buffer.read_uint16()  # message id, size: as its client does
        return read_frame(buffer, peer_version)

    return decode


def best_us(fns: list[Callable[[], Any]], rounds: int = 21) -> list[float]:
    """Per-call time of each function: the best of ``rounds`` interleaved rounds.

    Interleaving gives every contender the same share of a busy machine's good moments;
    the minimum is the least disturbed estimate.
    """
    timers = [timeit.Timer(fn) for fn in fns]
    numbers = [max(1, t.autorange()[0] // 4) for t in timers]
    best = [float("inf")] * len(fns)
    for _ in range(rounds):
        for i, (timer, number) in enumerate(zip(timers, numbers, strict=True)):
            best[i] = min(best[i], timer.timeit(number) / number * 1e6)
    return best


def decode_speed() -> list[str]:
    cases = [("NatNet 4.1: 21-bone skeleton + 50 labeled markers", skeleton_frame_4_1(), V41)]
    fixture = FIXTURES / "mocapframe_packet_v3.bin"
    if fixture.is_file():
        cases.append(("NatNet 3.0: real Motive 2.1 frame (fixture)", fixture.read_bytes(), V30))
    else:
        print(f"(skipping the fixture frame: {fixture} not found)")
    rows = [
        "| frame | bytes | mocapbench decode (µs) | + to Python objects (µs) "
        "| natnet 0.3.0 (µs) | ratio decode | ratio with objects |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, datagram, version in cases:
        peer = natnet_0_3_decoder(version)
        ours_us, objects_us, peer_us = best_us(
            [
                lambda d=datagram, v=version: codec.decode(d, v),
                lambda d=datagram, v=version: frame_to_json(codec.decode(d, v), None, v),  # type: ignore[arg-type]
                lambda d=datagram, p=peer: p(d),
            ]
        )
        rows.append(
            f"| {name} | {len(datagram)} | {ours_us:.1f} | {objects_us:.1f} | {peer_us:.1f} "
            f"| {peer_us / ours_us:.1f}× | {peer_us / objects_us:.1f}× |"
        )
    return rows


# -- fuzzing -----------------------------------------------------------------------------------
def mutate(packet: bytes, rng: np.random.Generator) -> bytes:
    """Flip bits, write an extreme int32, truncate, insert or delete bytes."""
    data = bytearray(packet)
    kind = int(rng.integers(5))
    if kind == 0 and data:
        for _ in range(int(rng.integers(1, 4))):
            data[int(rng.integers(len(data)))] ^= 1 << int(rng.integers(8))
    elif kind == 1 and len(data) >= 4:
        at = int(rng.integers(len(data) - 3))
        value = int(rng.choice([0, 1, -1, 0x7FFFFFFF, -0x80000000, 0xFFFF, 65536]))
        data[at : at + 4] = (value & 0xFFFFFFFF).to_bytes(4, "little")
    elif kind == 2:
        del data[int(rng.integers(len(data) + 1)) :]
    elif kind == 3:
        at = int(rng.integers(len(data) + 1))
        data[at:at] = rng.bytes(int(rng.integers(1, 16)))
    elif len(data) > 1:
        at = int(rng.integers(len(data)))
        del data[at : at + int(rng.integers(1, 16))]
    if len(data) >= 4 and rng.random() < 0.5:  # often keep the size field consistent
        data[2:4] = ((len(data) - 4) & 0xFFFF).to_bytes(2, "little")
    return bytes(data)


def fuzz(cases: int) -> list[str]:
    seeds = [p.read_bytes() for p in sorted(FIXTURES.glob("*.bin"))] if FIXTURES.is_dir() else []
    seeds.append(skeleton_frame_4_1())
    versions = [Version(2, 10), V30, Version(4, 0), V41]
    rng = np.random.default_rng(4)
    outcomes = {"decoded": 0, "NatNetError": 0}
    escaped: list[str] = []
    started = time.perf_counter()
    for i in range(cases):
        datagram = mutate(seeds[i % len(seeds)], rng)
        try:
            codec.decode(datagram, versions[i % len(versions)])
            outcomes["decoded"] += 1
        except NatNetError:
            outcomes["NatNetError"] += 1
        except Exception as exc:  # anything else is a bug
            escaped.append(f"{type(exc).__name__}: {exc}")
    elapsed = time.perf_counter() - started
    return [
        f"{cases} mutated datagrams from {len(seeds)} seeds ({len(seeds) - 1} real captures) in "
        f"{elapsed:.1f} s: {outcomes['decoded']} decoded, {outcomes['NatNetError']} NatNetError, "
        f"**{len(escaped)} other exceptions**" + (f" (first: {escaped[0]})" if escaped else ""),
    ]


# -- loopback stream ---------------------------------------------------------------------------
N_JOINTS = 21


def bench_skeleton() -> Skeleton:
    rng = np.random.default_rng(1)
    parents = [-1] + [int(rng.integers(j)) for j in range(1, N_JOINTS)]
    return Skeleton(
        tuple(f"Bone{j}" for j in range(N_JOINTS)), tuple(parents), rng.normal(size=(N_JOINTS, 3))
    )


def bench_frames(count: int, rate_hz: float) -> Iterator[Frame]:
    rng = np.random.default_rng(2)
    poses = [
        (rng.normal(size=(N_JOINTS, 3)), Rotation.random(N_JOINTS, random_state=k).as_quat())
        for k in range(16)
    ]
    valid = np.ones(N_JOINTS, dtype=bool)
    for i, (positions, rotations) in zip(range(count), itertools.cycle(poses)):
        yield Frame(i, i / rate_hz, 0, positions, rotations, valid)


def _serve(command_port: Any, sent_ns: Any, count: int, rate_hz: float) -> None:
    def remember(frame_number: int, now_ns: int) -> None:
        sent_ns[frame_number] = now_ns

    async def serve() -> None:
        emulator = NatNetEmulator(
            bench_skeleton(),
            bench_frames(count, rate_hz),
            rate_hz=rate_hz,
            command_port=0,
            multicast_group=None,
            on_frame_sent=remember,
        )
        emulator.playing = False  # until the client sends TimelinePlay
        async with emulator:
            command_port.value = emulator.command_port
            await emulator.serve_forever()
            await asyncio.sleep(1.0)  # let the last datagrams drain

    asyncio.run(serve())


async def _receive(
    command_port: int, count: int, timeout_s: float
) -> tuple[list[int], list[int], list[int], NatNetSource]:
    numbers: list[int] = []
    received_ns: list[int] = []
    yielded_ns: list[int] = []
    src = NatNetSource(command_port=command_port, timeout_s=5.0)
    async with src:
        await src.send_command("TimelinePlay")

        async def consume() -> None:
            async for frame in src.frames():
                yielded_ns.append(time.monotonic_ns())
                numbers.append(frame.frame_number)
                received_ns.append(frame.host_time_ns)
                if frame.frame_number == count - 1:
                    return

        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(consume(), timeout_s)
    return numbers, received_ns, yielded_ns, src


def loopback(seconds: float, rate_hz: float = 1000.0) -> list[str]:
    count = int(seconds * rate_hz)
    ctx = mp.get_context("spawn")
    command_port = ctx.Value("i", 0)
    sent_ns = ctx.Array("q", count, lock=False)
    server = ctx.Process(target=_serve, args=(command_port, sent_ns, count, rate_hz), daemon=True)
    server.start()
    deadline = time.monotonic() + 20
    while command_port.value == 0 and time.monotonic() < deadline:
        time.sleep(0.05)
    numbers, received_ns, yielded_ns, src = asyncio.run(
        _receive(command_port.value, count, seconds + 10)
    )
    server.join(10)
    if server.is_alive():
        server.kill()
    sent = np.frombuffer(sent_ns, dtype=np.int64)
    got = np.array(numbers, dtype=np.int64)
    yielded = np.array(yielded_ns, dtype=np.int64)
    to_frame_us = (yielded - np.array(received_ns, dtype=np.int64)) / 1e3
    end_to_end_us = (yielded - sent[got]) / 1e3
    lost = count - len(set(numbers))
    health = src.health.snapshot()

    def pct(values: np.ndarray, q: float) -> str:
        return f"{np.percentile(values, q):.0f}" if len(values) else "n/a"

    return [
        f"{rate_hz:g} Hz for {seconds:g} s, {N_JOINTS}-bone skeleton + {N_JOINTS} labeled markers, "
        f"NatNet 4.1 unicast, emulator in its own process:",
        "",
        "| frames sent | received | lost | dropped (gaps) | malformed "
        "| datagram→Frame p50 / p99 / max (µs) | send→Frame p50 / p99 / max (µs) |",
        "|---|---|---|---|---|---|---|",
        f"| {count} | {len(numbers)} | {lost} | {health.dropped} | {health.malformed} "
        f"| {pct(to_frame_us, 50)} / {pct(to_frame_us, 99)} / {pct(to_frame_us, 100)} "
        f"| {pct(end_to_end_us, 50)} / {pct(end_to_end_us, 99)} / {pct(end_to_end_us, 100)} |",
    ]


def main(argv: list[str] | None = None) -> None:
    args = sys.argv[1:] if argv is None else argv
    quick = "--quick" in args
    print("### Decode speed (per frame, best of 21 interleaved rounds)\n")
    print("\n".join(decode_speed()))
    print("\n### Mutation fuzzing\n")
    print("\n".join(fuzz(20_000 if quick else 100_000)))
    print("\n### Emulator → client on loopback\n")
    print("\n".join(loopback(10.0 if quick else 60.0)))


if __name__ == "__main__":
    main()
