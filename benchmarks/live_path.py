"""CPU per frame of the whole live path — client -> source hub -> live step counter ->
recorder — with four sources of one vendor, side by side with the codec alone and the bare
clients in the same run.

A child process runs four emulators of the vendor (the hardware's side), streaming one walker
cycle over and over at ``--rate`` Hz each; this process runs four clients. Three rows, one run:

* **codec only (the peer)**: the vendor's decoder on one frame's wire bytes, in a loop (no
  sockets, no Frame): what decoding costs on this machine at this moment;
* **bare clients**: every frame received, handed out and discarded;
* **whole live path**: each client read through a :class:`SourceHub` (the daemon's fan-out)
  into a view, whose frames go to a :class:`LiveStepCounter` and to the session recorder
  (frames file, and pcapng through the datagram tap for UDP vendors), as a session does.

CPU is this process's user + system time over a pass, divided by the frames received.

``python -m benchmarks live_path [--quick] [--vendor=natnet|dtrack|vicon|qualisys|captury|all]
[--rate=HZ] [--seconds=S] [--sources=N]``: 10 s per pass with ``--quick``, else 30 s.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import json
import multiprocessing as mp
import resource
import socket
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

VENDORS = ("natnet", "dtrack", "vicon", "qualisys", "captury")
SKELETON = {
    "natnet": "optitrack",
    "dtrack": "art",
    "vicon": "vicon",
    "qualisys": "vicon",
    "captury": "captury",
}


def _option(argv: list[str], name: str, default: str) -> str:
    for arg in argv:
        if arg.startswith(f"--{name}="):
            return arg.split("=", 1)[1]
    return default


def _cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def _free_udp_ports(count: int) -> list[int]:
    sockets = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(count)]
    for sock in sockets:
        sock.bind(("127.0.0.1", 0))
    ports = [sock.getsockname()[1] for sock in sockets]
    for sock in sockets:
        sock.close()
    return ports


# -- the hardware's side (child process) --------------------------------------------------------


def _walker_cycle(vendor: str, rate_hz: float, seed: int) -> Iterator[Any]:
    """One walker cycle (generated once), repeated: generating it live would cost the child
    more than serving it."""
    from mocapbench.motion import Frame
    from mocapbench.motion.walker import stream_frames

    walker = stream_frames(4.0, skeleton=SKELETON[vendor], rate_hz=rate_hz, seed=seed)
    cycle = list(itertools.islice(walker, 2000))
    for k, f in enumerate(itertools.cycle(cycle)):  # numbered on: no restart seen at the seam
        yield Frame(k, k / rate_hz, 0, f.position, f.orientation, f.valid)


def _emulator(vendor: str, rate_hz: float, seed: int, target_port: int | None) -> Any:
    from mocapbench.motion.walker import skeleton_template

    skeleton = skeleton_template(SKELETON[vendor])
    frames = _walker_cycle(vendor, rate_hz, seed)
    if vendor == "natnet":
        from mocapbench.adapters.mocap.natnet.emulator import NatNetEmulator

        return NatNetEmulator(
            skeleton, frames, rate_hz=rate_hz, command_port=0, multicast_group=None
        )
    if vendor == "dtrack":
        from mocapbench.adapters.mocap.dtrack import DTrackEmulator, load_body

        assert target_port is not None
        return DTrackEmulator(("127.0.0.1", target_port), load_body(), frames, rate_hz=rate_hz)
    if vendor == "vicon":
        from mocapbench.adapters.mocap.vicon.emulator import ViconEmulator

        return ViconEmulator(skeleton, frames, port=0, rate_hz=rate_hz)
    if vendor == "qualisys":
        from mocapbench.adapters.mocap.qualisys.emulator import QtmEmulator

        return QtmEmulator(skeleton, frames, rate_hz=rate_hz, port=0)
    from mocapbench.adapters.mocap.captury import CapturyEmulator

    return CapturyEmulator(skeleton, frames, port=0, rate_hz=rate_hz)


async def _start(vendor: str, emulator: Any) -> tuple[int, asyncio.Task[Any] | None]:
    """Start one emulator; its port (0 for DTrack, which sends) and its streaming task."""
    if vendor == "natnet":
        await emulator.start()
        return emulator.command_port, None
    if vendor == "dtrack":
        return 0, asyncio.create_task(emulator.run())
    await emulator.start()
    if vendor == "qualisys":
        return emulator.address[1], None  # streams to each client on its request
    return emulator.address[1], asyncio.create_task(emulator.run())


def _serve(vendor: str, rate_hz: float, targets: list[int | None], ports: Any, stop: Any) -> None:
    async def main() -> None:
        emulators = [_emulator(vendor, rate_hz, i, t) for i, t in enumerate(targets)]
        started = [await _start(vendor, e) for e in emulators]
        ports.put([port for port, _ in started])
        while not stop.is_set():
            await asyncio.sleep(0.1)
        for _, task in started:
            if task is not None:
                task.cancel()

    asyncio.run(main())


# -- this process's side ------------------------------------------------------------------------


def _client(vendor: str, port: int, rate_hz: float) -> Any:
    from mocapbench.adapters.mocap.source import open_source

    options: dict[str, Any] = {
        "natnet": {"command_port": port},
        "dtrack": {"listen": f"udp://127.0.0.1:{port}", "rate_hz": rate_hz},
        "vicon": {"host": "127.0.0.1", "port": port, "reconnect": False},
        "qualisys": {"host": "127.0.0.1", "port": port, "reconnect": False},
        "captury": {"host": "127.0.0.1", "port": port},
    }[vendor]
    return open_source(vendor, **options)


async def _consume(
    vendor: str, ports: list[int], rate_hz: float, seconds: float, live: bool, folder: Path
) -> dict[str, Any]:
    from mocapbench.daemon.api.hub import SourceHub
    from mocapbench.daemon.recording import SessionRecorder
    from mocapbench.protocol.steps import LiveStepCounter

    counts = [0] * len(ports)
    steps = [0] * len(ports)
    recorders: list[SessionRecorder] = []
    sources: list[Any] = []

    async def bare(i: int, port: int) -> None:
        source = _client(vendor, port, rate_hz)
        sources.append(source)
        async with source:
            async for batch in source.frame_batches():
                counts[i] += len(batch)

    async def whole(i: int, port: int) -> None:
        def opener() -> Any:
            source = _client(vendor, port, rate_hz)
            sources.append(source)
            return source

        hub = SourceHub(f"s{i}", opener)
        hub.add_listener(lambda batch: None)  # the operator page's preview, as a listener
        hub.start()
        try:
            view = hub.view()
            while hub.source is None or hub.source.skeleton is None:
                await asyncio.sleep(0.05)
            recorder = SessionRecorder(folder / f"s{i}", view, {"benchmark": True})
            recorders.append(recorder)
            counter = None
            async with view:
                async for batch in view.frame_batches():
                    counts[i] += len(batch)
                    if counter is None:
                        assert view.skeleton is not None
                        counter = LiveStepCounter(view.skeleton, rate_hz)
                    # as the session engine: the counter per batch, the recorder per frame
                    steps[i] += len(counter.push_batch(batch))
                    for frame in batch:
                        recorder.on_frame(frame, None)
        finally:
            await hub.stop()

    pump = whole if live else bare
    tasks = [asyncio.create_task(pump(i, port)) for i, port in enumerate(ports)]
    await asyncio.sleep(2.0)  # connected, described, streaming steadily
    start_counts, start_cpu, start_wall = sum(counts), _cpu_s(), time.monotonic()
    start_health = [s.health.snapshot() for s in sources]
    await asyncio.sleep(seconds)
    frames = sum(counts) - start_counts
    cpu = _cpu_s() - start_cpu
    wall = time.monotonic() - start_wall
    windows = [s.health.snapshot().since(h) for s, h in zip(sources, start_health, strict=False)]
    for task in tasks:
        task.cancel()
    for task in tasks:
        with contextlib.suppress(asyncio.CancelledError):
            await task
    for recorder in recorders:
        recorder.close()
    return {
        "frames": frames,
        "fps": frames / wall,
        "cpu_us_per_frame": 1e6 * cpu / frames if frames else float("nan"),
        "cpu_share": cpu / wall,
        "lost": sum(w.dropped + w.queue_overflows for w in windows),
        "dropped": [w.dropped for w in windows],
        "queue_overflows": [w.queue_overflows for w in windows],
        "socket_overflows": [w.socket_overflows for w in windows],
        "sources_opened": len(sources),
        "steps": sum(steps),
    }


# -- the peer: the codec alone ------------------------------------------------------------------


def _codec_decoder(vendor: str) -> Callable[[], Any]:
    """Decoding one frame's wire bytes (the vendor codec, bytes to wire values)."""
    from mocapbench.motion.walker import skeleton_template, stream_frames

    frame = next(stream_frames(4.0, skeleton=SKELETON[vendor], rate_hz=250.0))
    skeleton = skeleton_template(SKELETON[vendor])
    if vendor == "natnet":
        from mocapbench.adapters.mocap.natnet import codec
        from mocapbench.adapters.mocap.natnet.emulator import NatNetEmulator

        emulator = NatNetEmulator(skeleton, iter([frame]), command_port=0)
        version = emulator.bitstream
        datagram = codec.encode(emulator.frame_of_data(frame, 10**9), version)
        return lambda: codec.decode_frame(codec.split_header(datagram)[1], version)
    if vendor == "dtrack":
        from mocapbench.adapters.mocap.dtrack import load_body
        from mocapbench.adapters.mocap.dtrack.codec import decode, encode
        from mocapbench.adapters.mocap.dtrack.emulator import dtrack_message

        data = encode(dtrack_message(frame, load_body(), 1, 1.7e9))
        return lambda: decode(data)
    if vendor == "vicon":
        from benchmarks.vicon import sample_packets
        from mocapbench.adapters.mocap.vicon.codec import decode as vicon_decode

        packet = sample_packets()[1]
        return lambda: vicon_decode(packet)
    if vendor == "qualisys":
        from benchmarks.qualisys import walker_packets
        from mocapbench.adapters.mocap.qualisys.codec import decode_data

        body = walker_packets(2)[1][0]
        return lambda: decode_data(body)
    from mocapbench.adapters.mocap.captury import codec as captury_codec
    from mocapbench.adapters.mocap.captury.frames import pose_values

    pose = captury_codec.encode(captury_codec.Pose(1000, 10_000, pose_values(frame)))
    return lambda: captury_codec.decode(pose)


def _codec_us(vendor: str, seconds: float = 2.0) -> float:
    decode = _codec_decoder(vendor)
    best = float("inf")
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        start = _cpu_s()
        for _ in range(200):
            decode()
        best = min(best, (_cpu_s() - start) / 200)
    return best * 1e6


# -- the run ------------------------------------------------------------------------------------


def run_vendor(
    vendor: str,
    rate_hz: float,
    seconds: float,
    n_sources: int,
    passes: tuple[str, ...] = ("codec", "bare", "whole"),
    serve: Callable[[float, Any, Any], None] | None = None,
) -> dict[str, Any]:
    """``serve(rate_hz, ports queue, stop event)``, when given, is the server side instead of
    the vendor's emulators (a child process that puts the ports it serves on)."""
    ctx = mp.get_context("spawn")
    ports_queue = ctx.Queue()
    stop = ctx.Event()
    targets: list[int | None] = (
        list(_free_udp_ports(n_sources)) if vendor == "dtrack" else [None] * n_sources
    )
    if serve is None:
        server = ctx.Process(
            target=_serve, args=(vendor, rate_hz, targets, ports_queue, stop), daemon=True
        )
    else:
        server = ctx.Process(target=serve, args=(rate_hz, ports_queue, stop), daemon=True)
    server.start()
    results: dict[str, Any] = {}
    try:
        ports = ports_queue.get(timeout=120)
        if vendor == "dtrack":
            ports = [p for p in targets if p is not None]
        if "codec" in passes:
            results["codec only (peer)"] = {"cpu_us_per_frame": _codec_us(vendor)}
        with tempfile.TemporaryDirectory() as tmp:
            for name, live in (("bare clients", False), ("whole live path", True)):
                if ("whole" if live else "bare") not in passes:
                    continue
                results[name] = asyncio.run(
                    _consume(vendor, ports, rate_hz, seconds, live, Path(tmp))
                )
    finally:
        stop.set()
        server.join(10)
        if server.is_alive():
            server.kill()
    return results


def _print_table(vendor: str, rate_hz: float, n_sources: int, results: dict[str, Any]) -> None:
    codec = results["codec only (peer)"]["cpu_us_per_frame"]
    print(f"\n### {vendor}: {n_sources} sources at {rate_hz:g} Hz\n")
    print("| pass | frames/s | CPU per frame (µs) | × codec | CPU share of a core | lost | steps |")
    print("|---|---|---|---|---|---|---|")
    print(f"| codec only (peer) | | {codec:.1f} | 1.0 | | | |")
    for name in ("bare clients", "whole live path"):
        r = results[name]
        print(
            f"| {name} | {r['fps']:.0f} | {r['cpu_us_per_frame']:.1f} | "
            f"{r['cpu_us_per_frame'] / codec:.1f} | {100 * r['cpu_share']:.0f} % | "
            f"{r['lost']} | {r['steps']} |"
        )


def main(argv: list[str]) -> None:
    vendor = _option(argv, "vendor", "all")
    rate_hz = float(_option(argv, "rate", "250"))
    n_sources = int(_option(argv, "sources", "4"))
    seconds = float(_option(argv, "seconds", "10" if "--quick" in argv else "30"))
    vendors = VENDORS if vendor == "all" else (vendor,)
    everything = {}
    for name in vendors:
        results = everything[name] = run_vendor(name, rate_hz, seconds, n_sources)
        _print_table(name, rate_hz, n_sources, results)
    json.dump(everything, sys.stderr)
    sys.stderr.write("\n")


if __name__ == "__main__":
    main(sys.argv[1:])
