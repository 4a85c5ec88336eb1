"""Qualisys QTM RT: decode cost against Qualisys' own qtm-rt, and clients keeping up with the
emulated QTM at 1 kHz.

* Decode: one data packet of the walker (24-segment ``Skeleton:global`` + 24 ``6DRes``
  bodies) to values; ours is packet body -> Frame (segments matched to the skeleton by id, mm
  to m, validity) plus the 6D arrays; qtm-rt's is ``QRTPacket(body)`` + ``get_skeletons()`` +
  ``get_6d_residual()`` (tuples of namedtuples, no conversion). Best of interleaved rounds.
* Stream: the emulator runs in a process of its own at 1 kHz; our client (TCP, then UDP) and
  qtm-rt's client (TCP, decoding the skeleton of every packet) take the stream side by side in
  the same run; loss = frames the emulator sent after the client's first frame that never
  reached it, and for ours p50/p99 of data received -> Frame out of the client.
* Fuzz: mutated data packets of the walker (every component the emulator sends, alone and
  together), an event and an XML parameters packet, through what the client runs on them: the
  TCP packet splitter, the packet and data decoders and the conversion to Frame and 6D poses;
  nothing but QtmDecodeError may escape.
Run: ``python -m benchmarks qualisys [--seconds=S] [--cases=N] [--quick]`` (60 s per client
and 100k fuzz cases by default, 5 s and 20k with ``--quick``).
"""

from __future__ import annotations

import asyncio
import itertools
import logging
import sys
import time
from pathlib import Path

import numpy as np

from mocapbench.adapters.mocap.qualisys import QualisysSource, codec
from mocapbench.adapters.mocap.qualisys.codec import SixDComponent, SkeletonComponent, decode_data
from mocapbench.adapters.mocap.qualisys.emulator import QtmEmulator
from mocapbench.adapters.mocap.qualisys.frames import SegmentIndex, segments_to_frame, six_d_poses
from mocapbench.adapters.mocap.qualisys.parameters import parse_parameters

RATE_HZ = 1000.0

EMULATOR = """
import asyncio, itertools, sys
from mocapbench.adapters.mocap.qualisys.emulator import QtmEmulator
from mocapbench.motion.walker import skeleton_template, stream_frames
port, count, rate = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3])
# one walker cycle, repeated: generating the walker live would share this process's core
cycle = list(itertools.islice(stream_frames(4.0, skeleton="vicon", rate_hz=rate), 2000))
frames = (f for _ in itertools.count() for f in cycle)
print("ready", flush=True)
emulator = QtmEmulator(skeleton_template("vicon"), frames, rate_hz=rate, port=port)
asyncio.run(emulator.serve_forever(count))
"""


def walker_packets(count: int) -> tuple[QtmEmulator, list[bytes]]:
    from mocapbench.motion.walker import skeleton_template, stream_frames

    frames = list(itertools.islice(stream_frames(4.0, skeleton="vicon", rate_hz=RATE_HZ), count))
    emulator = QtmEmulator(skeleton_template("vicon"), iter(frames), rate_hz=RATE_HZ)
    packets = []
    while emulator._advance():
        packets.append(emulator.data_packet(("global", "6dres"))[8:])
    return emulator, packets


def decode_cost(rounds: int = 21) -> None:
    emulator, bodies = walker_packets(300)
    index = SegmentIndex(emulator.definition)

    def ours() -> None:
        for body in bodies:
            packet = decode_data(body)
            skeleton = packet.first(SkeletonComponent)
            six_d = packet.first(SixDComponent)
            assert isinstance(skeleton, SkeletonComponent) and isinstance(six_d, SixDComponent)
            segments_to_frame(skeleton.skeletons[0], index, packet.frame_number, 0.0, 0)
            six_d_poses(six_d)

    def ours_frame_only() -> None:
        for body in bodies:
            packet = decode_data(body)
            skeleton = packet.first(SkeletonComponent)
            assert isinstance(skeleton, SkeletonComponent)
            segments_to_frame(skeleton.skeletons[0], index, packet.frame_number, 0.0, 0)

    try:
        from qtm_rt.packet import QRTPacket
    except ImportError:
        QRTPacket = None

    def theirs() -> None:
        for body in bodies:
            packet = QRTPacket(body)
            packet.get_skeletons()
            packet.get_6d_residual()

    candidates = {"ours (Frame + 6D poses)": ours, "ours (Frame only)": ours_frame_only}
    if QRTPacket is not None:
        candidates["qtm-rt 3.1.0"] = theirs
    best = dict.fromkeys(candidates, float("inf"))
    for _ in range(rounds):
        for name, run in candidates.items():
            started = time.perf_counter()
            run()
            best[name] = min(best[name], (time.perf_counter() - started) / len(bodies))
    print(f"decode: {len(bodies[0]) + 8} B data packet, 24 segments + 24 6DRes bodies, "
          f"best of {rounds} interleaved rounds")  # fmt: skip
    for name, seconds in best.items():
        line = f"  {name}: {seconds * 1e6:.1f} us per packet"
        if "qtm-rt 3.1.0" in best and name != "qtm-rt 3.1.0":
            line += f" ({seconds / best['qtm-rt 3.1.0']:.2f}x qtm-rt)"
        print(line)
    if QRTPacket is None:
        print("  qtm-rt not installed: no peer to compare with (pip install qtm-rt)")


async def start_emulator(count: int) -> tuple[asyncio.subprocess.Process, int]:
    import socket

    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    process = await asyncio.create_subprocess_exec(
        sys.executable, "-c", EMULATOR, str(port), str(count), str(RATE_HZ),
        cwd=Path(__file__).resolve().parents[1], stdout=asyncio.subprocess.PIPE,
    )  # fmt: skip
    assert process.stdout is not None
    await process.stdout.readline()  # "ready": the frames are made, the server is starting
    await asyncio.sleep(0.3)
    return process, port


async def ours(seconds: float, udp: bool) -> str:
    count = round(seconds * RATE_HZ)
    process, port = await start_emulator(count)
    inside_ns: list[int] = []
    first = last = None
    source = QualisysSource("127.0.0.1", port, udp_port=0 if udp else None, reconnect=False)
    async with source:

        async def consume() -> None:
            nonlocal first, last
            async for frame in source.frames():
                inside_ns.append(time.monotonic_ns() - frame.host_time_ns)
                first = frame.frame_number if first is None else first
                last = frame.frame_number
                if last >= count:
                    return

        consumer = asyncio.create_task(consume())
        await process.wait()
        try:
            await asyncio.wait_for(consumer, 2.0)
        except TimeoutError:
            consumer.cancel()
        health = source.health.snapshot()
    assert first is not None
    expected = count - first + 1
    inside = np.array(inside_ns) / 1e6
    return (
        f"  mocapbench {'UDP' if udp else 'TCP'}: {expected} frames sent after its first, "
        f"received {health.frames}, lost {expected - health.frames}, dropped (gaps) "
        f"{health.dropped}, malformed {health.malformed}; data received -> Frame p50 "
        f"{np.percentile(inside, 50):.3f} ms, p99 {np.percentile(inside, 99):.3f} ms"
    )


async def qtm_rt_client(seconds: float) -> str:
    try:
        import qtm_rt
    except ImportError:
        return "  qtm-rt not installed: no peer in this run"
    count = round(seconds * RATE_HZ)
    process, port = await start_emulator(count)
    numbers: list[int] = []

    def on_packet(packet: object) -> None:
        packet.get_skeletons()  # type: ignore[attr-defined]
        numbers.append(packet.framenumber)  # type: ignore[attr-defined]

    connection = await qtm_rt.connect("127.0.0.1", port=port, version="1.25")
    if connection is None:
        return "  qtm-rt could not connect"
    await connection.stream_frames(components=["skeleton:global"], on_packet=on_packet)
    await process.wait()
    await asyncio.sleep(0.5)
    if connection.has_transport():  # the emulator has closed it when it stopped
        connection.disconnect()
    expected = count - numbers[0] + 1
    received = len(set(numbers))
    return (
        f"  qtm-rt 3.1.0 TCP: {expected} frames sent after its first, received {received}, "
        f"lost {expected - received}"
    )


def fuzz_seeds() -> tuple[QtmEmulator, list[bytes]]:
    """Whole packets (header included): data packets with each component set the emulator
    streams, an event and the XML parameters answer."""
    from mocapbench.adapters.mocap.qualisys.parameters import parameters_xml

    emulator, _ = walker_packets(3)
    component_sets = [("global",), ("skeleton",), ("6d",), ("6dres",), ("global", "6dres")]
    data = [emulator.data_packet(c) for c in component_sets]
    xml = parameters_xml(
        frequency_hz=RATE_HZ,
        body_names=list(emulator.skeleton.names),
        skeletons=[emulator.definition],
    )
    extra = [codec.encode_event(1), codec.encode_text(codec.PacketType.XML, xml)]
    return emulator, data + extra


def mutate(packet: bytes, rng: np.random.Generator) -> bytes:
    data = bytearray(packet)
    for _ in range(int(rng.integers(1, 7))):
        where = int(rng.integers(len(data) + 1))
        operation = int(rng.integers(5))
        if operation == 0 and data:
            data[min(where, len(data) - 1)] = int(rng.integers(256))
        elif operation == 1:
            del data[where : where + int(rng.integers(1, 24))]
        elif operation == 2:
            data[where:where] = rng.bytes(int(rng.integers(1, 9)))
        elif operation == 3:  # a count, size or component type gone wild
            data[where : where + 4] = int(rng.integers(2**32)).to_bytes(4, "little")
        else:
            del data[where:]
    if len(data) >= 4 and rng.random() < 0.5:  # a consistent size reaches the body decoders
        data[0:4] = len(data).to_bytes(4, "little")
    return bytes(data)


def _decode_as_the_client_does(packet: bytes, index: SegmentIndex) -> None:
    """The TCP path (framing by the splitter) and the UDP path (one datagram, one packet),
    then the body by its type, as far as the client takes it (Frame, 6D poses, parameters)."""
    codec.PacketSplitter().feed(packet)
    received = codec.decode_packet(packet)
    if received.type == codec.PacketType.DATA:
        decoded = decode_data(received.body)
        skeleton = decoded.first(SkeletonComponent)
        if skeleton is not None and skeleton.skeletons:
            segments_to_frame(skeleton.skeletons[0], index, decoded.frame_number, 0.0, 0)
        six_d = decoded.first(SixDComponent)
        if six_d is not None:
            six_d_poses(six_d)
    elif received.type == codec.PacketType.EVENT:
        codec.decode_event(received.body)
    elif received.type == codec.PacketType.XML:
        for skeleton_definition in parse_parameters(codec.decode_text(received.body)).skeletons:
            skeleton_definition.to_skeleton()
    else:
        codec.decode_text(received.body)


def fuzz(cases: int) -> str:
    emulator, seeds = fuzz_seeds()
    index = SegmentIndex(emulator.definition)
    rng = np.random.default_rng(2016)
    decoded = rejected = 0
    escaped: list[str] = []
    started = time.perf_counter()
    for k in range(cases):
        packet = mutate(seeds[k % len(seeds)], rng)
        try:
            _decode_as_the_client_does(packet, index)
            decoded += 1
        except codec.QtmDecodeError:
            rejected += 1
        except Exception as exc:  # the finding this run exists for
            escaped.append(f"{type(exc).__name__}: {exc}")
    elapsed = time.perf_counter() - started
    first = f" (first: {escaped[0]})" if escaped else ""
    return (
        f"fuzz: {cases} mutated packets from {len(seeds)} seeds in {elapsed:.1f} s: {decoded} "
        f"decoded, {rejected} QtmDecodeError, **{len(escaped)} other exceptions**{first}"
    )


def main(argv: list[str]) -> None:
    options = dict(a.lstrip("-").split("=", 1) for a in argv if "=" in a)
    quick = "--quick" in argv
    seconds = float(options.get("seconds", 5 if quick else 60))
    logging.getLogger("mocapbench").setLevel(logging.ERROR)
    print(fuzz(int(options.get("cases", 20_000 if quick else 100_000))), flush=True)
    decode_cost()
    print(f"stream: emulated QTM (own process) at {RATE_HZ:g} Hz for {seconds:g} s per client")
    print(asyncio.run(ours(seconds, udp=False)), flush=True)
    print(asyncio.run(ours(seconds, udp=True)), flush=True)
    print(asyncio.run(qtm_rt_client(seconds)), flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
