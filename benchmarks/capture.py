"""Timed replay accuracy at 1x: mocapbench's replay against the usual sleep-per-gap replayer.

Both send the same capture (DTrack datagrams at 200 Hz, synthetic ART-Human walker-like
payloads) to a UDP socket on loopback. The timing error of a packet is its send time minus its
scheduled time (capture offset from the first packet, from the replay start), measured on the
same monotonic clock; a receiver thread checks every datagram arrived. The peer is the pattern
of most pcap replay scripts (and of python-can's player before MessageSync): ``time.sleep`` of
each inter-packet gap, whose errors add up; a fairer second peer sleeps to each absolute
deadline without our final spin. Run: ``python -m benchmarks capture [--seconds S]``.
"""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Callable, Sequence

import numpy as np

from mocapbench.adapters.capture.packets import Address, UdpDatagram
from mocapbench.adapters.capture.replay import replay
from mocapbench.adapters.mocap.dtrack import load_body
from mocapbench.adapters.mocap.dtrack.codec import encode
from mocapbench.adapters.mocap.dtrack.emulator import dtrack_message
from mocapbench.motion import Frame


def capture(seconds: float, rate_hz: float = 200.0) -> list[UdpDatagram]:
    body = load_body()
    n_joints = body.skeleton.n_joints
    out = []
    for k in range(round(seconds * rate_hz)):
        position = np.tile([0.001 * k, 0.0, 1.0], (n_joints, 1))
        orientation = np.tile([0.0, 0.0, 0.0, 1.0], (n_joints, 1))
        frame = Frame(k, k / rate_hz, 0, position, orientation, np.ones(n_joints, bool))
        payload = encode(dtrack_message(frame, body, k + 1, 1.7e9 + k / rate_hz))
        stamp = 1_700_000_000_000_000_000 + round(k * 1e9 / rate_hz)
        out.append(UdpDatagram(stamp, ("10.0.0.1", 50107), ("10.0.0.2", 5000), payload))
    return out


def sleep_per_gap(datagrams: Sequence[UdpDatagram], target: Address) -> list[int]:
    """The peer: sleep for each gap, then send; returns send-minus-schedule errors (ns)."""
    errors = []
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        start = time.monotonic_ns()
        previous = datagrams[0].timestamp_ns
        for datagram in datagrams:
            time.sleep((datagram.timestamp_ns - previous) * 1e-9)
            previous = datagram.timestamp_ns
            now = time.monotonic_ns()
            sock.sendto(datagram.payload, target)
            errors.append(now - start - (datagram.timestamp_ns - datagrams[0].timestamp_ns))
    return errors


def sleep_to_deadline(datagrams: Sequence[UdpDatagram], target: Address) -> list[int]:
    """A fairer peer: an absolute schedule (no drift) but plain ``time.sleep`` to each time."""
    errors = []
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        start = time.monotonic_ns()
        for datagram in datagrams:
            scheduled = start + datagram.timestamp_ns - datagrams[0].timestamp_ns
            time.sleep(max(scheduled - time.monotonic_ns(), 0) * 1e-9)
            now = time.monotonic_ns()
            sock.sendto(datagram.payload, target)
            errors.append(now - scheduled)
    return errors


def ours(datagrams: Sequence[UdpDatagram], target: Address) -> list[int]:
    return replay(datagrams, target).timing_errors_ns


def measure(name: str, run: Callable[[Sequence[UdpDatagram], Address], list[int]],
            datagrams: list[UdpDatagram]) -> dict[str, float]:  # fmt: skip
    received = []
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sink:
        sink.bind(("127.0.0.1", 0))
        sink.settimeout(2.0)

        def receive() -> None:
            try:
                while len(received) < len(datagrams):
                    received.append(sink.recv(65535))
            except TimeoutError:
                pass

        receiver = threading.Thread(target=receive)
        receiver.start()
        errors = np.abs(np.array(run(datagrams, sink.getsockname()))) / 1e6
        receiver.join()
    return {
        "name": name,  # type: ignore[dict-item]
        "p50": float(np.percentile(errors, 50)),
        "p99": float(np.percentile(errors, 99)),
        "max": float(errors.max()),
        "lost": len(datagrams) - len(received),
    }


def main(argv: list[str]) -> None:
    seconds = 10.0
    for arg in argv:
        if arg.startswith("--seconds="):
            seconds = float(arg.split("=", 1)[1])
    datagrams = capture(seconds)
    print(f"replay at 1x of {len(datagrams)} DTrack datagrams (200 Hz, {seconds:g} s), loopback")
    rows = [measure("mocapbench replay", ours, datagrams),
            measure("peer: sleep per gap", sleep_per_gap, datagrams),
            measure("peer: sleep to deadline", sleep_to_deadline, datagrams)]  # fmt: skip
    print(f"{'':24} {'p50 ms':>8} {'p99 ms':>8} {'max ms':>8} {'lost':>5}")
    for row in rows:
        print(
            f"{row['name']:24} {row['p50']:8.3f} {row['p99']:8.3f} {row['max']:8.3f} "
            f"{row['lost']:5.0f}"
        )
    for peer in rows[1:]:
        print(f"p99 timing error, {peer['name']} / ours: {peer['p99'] / rows[0]['p99']:.1f}x")
    print(f"target p99 < 1 ms at 1x: {'met' if rows[0]['p99'] < 1.0 else 'NOT met'}")


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
