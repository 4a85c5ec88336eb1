"""``mocapbench record``, ``replay`` and ``decode``: raw UDP captures (pcapng) and their content."""

from __future__ import annotations

import asyncio
import contextlib
import importlib
import json
import os
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import typer

from mocapbench.adapters.capture.pcap import (
    PCAP_MAGIC_NS,
    PCAP_MAGIC_US,
    PCAPNG_SHB,
    read_udp,
)
from mocapbench.adapters.capture.recorder import UdpRecorder
from mocapbench.adapters.capture.replay import replay as replay_datagrams
from mocapbench.adapters.net import parse_udp_url
from mocapbench.daemon.cli import app, err_console
from mocapbench.motion import MocapbenchError

VENDORS = ("natnet", "dtrack")


@app.command()
def record(
    listen: Annotated[
        str, typer.Option("--listen", help="udp://GROUP_OR_HOST:PORT to receive on.")
    ],
    output: Annotated[Path, typer.Option("-o", "--output", help="The pcapng file to write.")],
    interface: Annotated[
        str | None, typer.Option("--interface", help="Local address to join a multicast group on.")
    ] = None,
    duration: Annotated[
        float | None, typer.Option("--duration", help="Stop after this many seconds.")
    ] = None,
    count: Annotated[int | None, typer.Option("--count", help="Stop after N datagrams.")] = None,
) -> None:
    """Record raw UDP datagrams to pcapng (flushed per datagram) until Ctrl-C."""
    host, port = parse_udp_url(listen)
    recorder = UdpRecorder(output, (host, port), interface)

    async def run() -> None:
        async with recorder:  # it logs where it listens
            await recorder.run(duration, count)

    with contextlib.suppress(KeyboardInterrupt):
        asyncio.run(run())
    err_console.print(f"{recorder.packets} datagrams ({recorder.bytes} bytes) in {output}")


@app.command()
def replay(
    capture: Annotated[Path, typer.Argument(help="A .pcap or .pcapng capture.")],
    to: Annotated[str, typer.Option("--to", help="udp://HOST:PORT to send to.")],
    speed: Annotated[float, typer.Option("--speed", help="Time factor (2 = twice as fast).")] = 1.0,
    loop: Annotated[
        bool, typer.Option("--loop", help="Start again at the end, until Ctrl-C.")
    ] = False,
    port: Annotated[
        int | None, typer.Option("--port", help="Only datagrams sent to this port.")
    ] = None,
    interface: Annotated[
        str | None, typer.Option("--interface", help="Local address for multicast sending.")
    ] = None,
) -> None:
    """Re-send the UDP payloads of a capture with their original timing."""
    if speed <= 0:
        raise MocapbenchError("--speed must be positive")
    target = parse_udp_url(to)
    content = read_udp(capture, port)
    if not content.datagrams:
        raise MocapbenchError(f"{capture}: no UDP datagrams to replay")
    stop = threading.Event()
    reports = []
    worker = threading.Thread(
        target=lambda: reports.append(
            replay_datagrams(
                content.datagrams, target, speed=speed, loop=loop, stop=stop, interface=interface
            )
        ),
        daemon=True,
    )
    err_console.print(
        f"replaying {len(content.datagrams)} datagrams to udp://{target[0]}:{target[1]}"
    )
    worker.start()
    try:
        while worker.is_alive():
            worker.join(0.2)
    except KeyboardInterrupt:
        stop.set()
        worker.join()
    if reports:
        r = reports[0]
        err_console.print(
            f"sent {r.sent} datagrams in {r.loops} pass(es); timing error p50 "
            f"{r.error_percentile_ms(50):.3f} ms, p99 {r.error_percentile_ms(99):.3f} ms"
        )


def _is_capture(head: bytes) -> bool:
    if len(head) < 4:
        return False
    magics = {int.from_bytes(head[:4], "little"), int.from_bytes(head[:4], "big")}
    return bool(magics & {PCAPNG_SHB, PCAP_MAGIC_US, PCAP_MAGIC_NS})


def _wire_decoder(vendor: str) -> Any:
    try:
        module = importlib.import_module(f"mocapbench.adapters.mocap.{vendor}")
        return module.WireDecoder()
    except (ImportError, AttributeError):
        raise MocapbenchError(f"no wire decoder for vendor {vendor!r} in this build") from None


@app.command()
def decode(
    file: Annotated[
        Path, typer.Argument(help="A payload (.bin), a capture, or a DTrack text file.")
    ],
    vendor: Annotated[str, typer.Option("--vendor", help="natnet or dtrack.")],
    jsonl: Annotated[
        bool, typer.Option("--jsonl", help="One compact JSON object per line.")
    ] = False,
) -> None:
    """Print decoded messages as JSON, values as on the wire; a summary goes to stderr."""
    if vendor not in VENDORS:
        raise MocapbenchError(f"--vendor must be one of {', '.join(VENDORS)}, not {vendor!r}")
    decoder = _wire_decoder(vendor)
    try:
        with file.open("rb") as stream:
            head = stream.read(4)
    except OSError as exc:
        raise MocapbenchError(f"cannot read {file}: {exc.strerror}") from None

    def emit(obj: dict[str, Any]) -> None:
        text = json.dumps(obj) if jsonl else json.dumps(obj, indent=2)
        sys.stdout.write(text + "\n")

    extra: dict[str, Any] = {}
    try:
        if _is_capture(head):
            extra = _decode_capture(file, decoder, emit)
        else:
            for message in decoder.feed(file.read_bytes()):
                emit(message)
        sys.stdout.flush()
    except BrokenPipeError:  # the reader stopped early (``| head``): as other tools, quietly
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        extra["output"] = "stopped by the reader"
    sys.stderr.write(json.dumps({**decoder.summary(), **extra}) + "\n")  # plain: no markup


def _decode_capture(
    file: Path, decoder: Any, emit: Callable[[dict[str, Any]], None]
) -> dict[str, Any]:
    """Feeds every UDP payload of a capture; returns what the summary adds for captures."""
    content = read_udp(file)
    undecodable = 0
    for datagram in content.datagrams:
        try:
            messages = decoder.feed(datagram.payload)
        except MocapbenchError:
            undecodable += 1
            continue
        for message in messages:
            emit(message)
    return {
        "capture_format": content.format,
        "udp_datagrams": len(content.datagrams),
        "not_udp": content.not_udp,
        "undecodable": undecodable,
        "truncated": content.truncated,
    }
