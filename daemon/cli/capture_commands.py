"""``mocapbench record``, ``replay``, ``decode`` and ``timing``: raw UDP captures (pcapng),
frames files and their content."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import importlib
import inspect
import json
import os
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer

from mocapbench.adapters.capture.framefile import is_frame_file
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

VENDORS = ("natnet", "dtrack", "vicon", "qualisys", "captury")


@app.command()
def record(
    output: Annotated[
        Path, typer.Option("-o", "--output", help="pcapng (--listen) or .mcf (--source) to write.")
    ],
    listen: Annotated[
        str | None,
        typer.Option("--listen", help="udp://GROUP_OR_HOST:PORT: raw datagrams to pcapng."),
    ] = None,
    source: Annotated[
        str | None,
        typer.Option("--source", help="A registered mocap source: decoded frames to .mcf."),
    ] = None,
    option: Annotated[
        list[str] | None,
        typer.Option(
            "--option", "-O", help="key=value for the source (repeatable; JSON values: 801, true)."
        ),
    ] = None,
    interface: Annotated[
        str | None, typer.Option("--interface", help="Local address to join a multicast group on.")
    ] = None,
    duration: Annotated[
        float | None, typer.Option("--duration", help="Stop after this many seconds.")
    ] = None,
    count: Annotated[
        int | None, typer.Option("--count", help="Stop after N datagrams (frames with --source).")
    ] = None,
) -> None:
    """Record raw UDP datagrams to pcapng (--listen), or the decoded frames of any mocap
    source to a frames file (--source); flushed per datagram/frame, until Ctrl-C."""
    if (listen is None) == (source is None):
        raise MocapbenchError(
            "give either --listen udp://HOST:PORT (raw datagrams to pcapng) or --source NAME "
            "(decoded frames to a .mcf frames file), " + ("not both" if listen else "one of them")
        )
    if source is not None:
        if interface is not None:
            raise MocapbenchError("--interface belongs to --listen; give a source its own option")
        _record_source(source, option or [], output, duration, count)
        return
    if option:
        raise MocapbenchError("--option configures a --source; --listen takes none")
    assert listen is not None
    host, port = parse_udp_url(listen)
    recorder = UdpRecorder(output, (host, port), interface)

    async def run() -> None:
        async with recorder:  # it logs where it listens
            await recorder.run(duration, count)

    with contextlib.suppress(KeyboardInterrupt):
        asyncio.run(run())
    err_console.print(f"{recorder.packets} datagrams ({recorder.bytes} bytes) in {output}")


def parse_source_options(pairs: list[str]) -> dict[str, Any]:
    """``key=value`` pairs; a value that reads as JSON (``801``, ``1.5``, ``true``, ``null``,
    ``[0.2, 5]``, ``"123"``) is that value, anything else is the text itself."""
    options: dict[str, Any] = {}
    for pair in pairs:
        key, sep, text = pair.partition("=")
        key = key.strip().replace("-", "_")
        if not sep or not key.isidentifier():
            raise MocapbenchError(f"--option {pair!r}: expected key=value")
        try:
            options[key] = json.loads(text)
        except json.JSONDecodeError:
            options[key] = text
    return options


def _check_options(name: str, factory: Callable[..., Any], options: dict[str, Any]) -> None:
    try:
        parameters = inspect.signature(factory).parameters
    except (TypeError, ValueError):  # not introspectable: let the factory judge
        return
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters.values()):
        return
    accepted = [n for n, p in parameters.items() if p.kind is not inspect.Parameter.VAR_POSITIONAL]
    unknown = sorted(set(options) - set(accepted))
    if unknown:
        raise MocapbenchError(
            f"source {name!r} has no option {', '.join(unknown)}; its options: "
            f"{', '.join(accepted) or 'none'}"
        )


def _record_source(
    name: str, pairs: list[str], output: Path, duration: float | None, count: int | None
) -> None:
    from mocapbench.adapters.capture.source_recorder import SourceRecorder
    from mocapbench.adapters.mocap.source import open_source, source_factory

    options = parse_source_options(pairs)
    _check_options(name, source_factory(name), options)
    try:
        mocap_source = open_source(name, **options)
    except TypeError as exc:
        raise MocapbenchError(f"source {name!r}: {exc}") from None
    recorder = SourceRecorder(
        mocap_source, output, meta={"options": options, "recorded_by": "mocapbench record"}
    )
    err_console.print(f"recording source {name} to {output}; Ctrl-C to stop", highlight=False)
    with contextlib.suppress(KeyboardInterrupt):
        asyncio.run(recorder.run(duration, count))
    health = mocap_source.health.snapshot()
    err_console.print(
        f"{recorder.frames} frames ({recorder.bytes} bytes) in {output}; dropped "
        f"{health.dropped}, malformed {health.malformed}",
        highlight=False,
    )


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
        Path,
        typer.Argument(help="A frames file (.mcf), a payload (.bin), a capture, or DTrack text."),
    ],
    vendor: Annotated[
        str | None,
        typer.Option("--vendor", help=f"{', '.join(VENDORS)} (not needed for a .mcf file)."),
    ] = None,
    jsonl: Annotated[
        bool, typer.Option("--jsonl", help="One compact JSON object per line.")
    ] = False,
) -> None:
    """Print decoded messages as JSON, values as on the wire (a frames file: its header,
    frames and marks in canonical units); a summary goes to stderr."""
    try:
        with file.open("rb") as stream:
            head = stream.read(16)
    except OSError as exc:
        raise MocapbenchError(f"cannot read {file}: {exc.strerror}") from None

    def emit(obj: dict[str, Any]) -> None:
        text = json.dumps(obj) if jsonl else json.dumps(obj, indent=2)
        sys.stdout.write(text + "\n")

    if is_frame_file(head):
        _finish_output(lambda: _decode_frame_file(file, emit))
        return
    if vendor is None:
        raise MocapbenchError(
            f"{file} is not a frames file: say which protocol it holds with --vendor "
            f"({', '.join(VENDORS)})"
        )
    if vendor not in VENDORS:
        raise MocapbenchError(f"--vendor must be one of {', '.join(VENDORS)}, not {vendor!r}")
    decoder = _wire_decoder(vendor)

    def run() -> dict[str, Any]:
        if _is_capture(head):
            extra = _decode_capture(file, decoder, emit)
        else:
            for message in decoder.feed(file.read_bytes()):
                emit(message)
            extra = {}
        return {**decoder.summary(), **extra}

    _finish_output(run)


def _finish_output(run: Callable[[], dict[str, Any]]) -> None:
    """Runs ``run`` (which writes to stdout) and prints its summary on stderr; a reader that
    stops early (``| head``) ends the output quietly, as other tools do."""
    summary: dict[str, Any] = {}
    try:
        summary = run()
        sys.stdout.flush()
    except BrokenPipeError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        summary["output"] = "stopped by the reader"
    sys.stderr.write(json.dumps(summary) + "\n")  # plain: no markup


@app.command()
def timing(
    file: Annotated[Path, typer.Argument(help="A frames file (.mcf), e.g. a session's.")],
    as_json: Annotated[bool, typer.Option("--json", help="The table as JSON.")] = False,
) -> None:
    """Table 1 (measured) of a frames file: the source clock against the host (drift,
    jumps, residual), latency and jitter, arrivals, rate, drops (docs/timing.md); the same
    table a session stores for its recording."""
    from mocapbench.daemon.timing import frames_file_timing, timing_text

    try:
        with file.open("rb") as stream:
            head = stream.read(16)
    except OSError as exc:
        raise MocapbenchError(f"cannot read {file}: {exc.strerror}") from None
    if not is_frame_file(head):
        raise MocapbenchError(f"{file} is not a frames file (.mcf)")
    document = frames_file_timing(file)
    if as_json:
        sys.stdout.write(json.dumps(document, indent=2, allow_nan=False) + "\n")
    else:
        sys.stdout.write(timing_text(document) + "\n")
    if "error" in document:
        raise MocapbenchError(f"{file}: {document['error']}")


def _json_floats(values: Any) -> Any:
    """Nested lists of floats with NaN/inf as null (JSON has no NaN)."""
    array = np.asarray(values, dtype=np.float64)
    out = array.astype(object)
    out[~np.isfinite(array)] = None
    return out.tolist()


def _decode_frame_file(file: Path, emit: Callable[[dict[str, Any]], None]) -> dict[str, Any]:
    from mocapbench.adapters.capture.framefile import read_frame_file

    content = read_frame_file(file)
    emit({"type": "header", "skeleton": content.skeleton.to_dict(), "meta": content.meta})
    marks = iter(content.marks)
    mark = next(marks, None)
    numbers = np.array([f.frame_number for f in content.frames], dtype=np.int64)

    def emit_marks_before(index: int | None) -> None:
        nonlocal mark
        while mark is not None and (index is None or mark.frame_index <= index):
            emit({"type": "mark", **dataclasses.asdict(mark)})
            mark = next(marks, None)

    for index, frame in enumerate(content.frames):
        emit_marks_before(index)
        emit(
            {
                "type": "frame",
                "frame_number": frame.frame_number,
                "source_time": _json_floats(frame.source_time),
                "host_time_ns": frame.host_time_ns,
                "position": _json_floats(frame.position),
                "orientation": _json_floats(frame.orientation),
                "valid": np.asarray(frame.valid, dtype=bool).tolist(),
            }
        )
    emit_marks_before(None)
    steps = np.diff(numbers)
    return {
        "format": "mocapbench-frames",
        "source": content.meta.get("source"),
        "rate_hz": content.meta.get("rate_hz"),
        "joints": content.skeleton.n_joints,
        "frames": len(content.frames),
        "marks": len(content.marks),
        "first_frame": int(numbers[0]) if len(numbers) else None,
        "last_frame": int(numbers[-1]) if len(numbers) else None,
        "dropped": int(steps[steps > 1].sum() - (steps > 1).sum()),
        "out_of_order": int((steps <= 0).sum()),
        "truncated": content.truncated,
    }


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
