"""Timed replay accuracy at 1x: mocapbench's replay against the usual sleep-per-gap replayer.

Both send the same capture (DTrack datagrams at 200 Hz, synthetic ART-Human walker-like
payloads) to a UDP socket on loopback. The timing error of a packet is its send time minus its
scheduled time (capture offset from the first packet, from the replay start), measured on the
same monotonic clock; the receiving socket is drained afterwards to check every datagram
arrived. The peer is the pattern of most pcap replay scripts (and of python-can's player
before MessageSync): ``time.sleep`` of each inter-packet gap, whose errors add up; a fairer
second peer sleeps to each absolute deadline without our final 50 µs wait. The replayers take
turns over several rounds so that each sees the same machine load.
Run: ``python -m benchmarks capture [--seconds=S] [--rounds=N]``.
"""

from __future__ import annotations

import os
import socket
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


def measure(
    run: Callable[[Sequence[UdpDatagram], Address], list[int]], datagrams: list[UdpDatagram]
) -> tuple[list[int], int]:
    """Timing errors (ns) of one replay, and how many datagrams did not arrive.

    The sink's buffer holds the whole round and is drained afterwards: a receiving thread in
    this process would compete with the replayer for the GIL and measure that instead.
    """
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sink:
        sink.bind(("127.0.0.1", 0))
        sink.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 16 << 20)
        errors = run(datagrams, sink.getsockname())
        sink.setblocking(False)
        received = 0
        try:
            while True:
                sink.recv(65535)
                received += 1
        except BlockingIOError:
            pass
    return errors, len(datagrams) - received


REPLAYERS: dict[str, Callable[[Sequence[UdpDatagram], Address], list[int]]] = {
    "mocapbench replay": ours,
    "peer: sleep per gap": sleep_per_gap,
    "peer: sleep to deadline": sleep_to_deadline,
}


def main(argv: list[str]) -> None:
    seconds, rounds = 10.0, 3
    for arg in argv:
        if arg.startswith("--seconds="):
            seconds = float(arg.split("=", 1)[1])
        if arg.startswith("--rounds="):
            rounds = int(arg.split("=", 1)[1])
    datagrams = capture(seconds / rounds)
    print(f"replay at 1x of DTrack datagrams at 200 Hz to loopback: {rounds} rounds of "
          f"{len(datagrams)} datagrams, the replayers taking turns (same load for each); "
          f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")  # fmt: skip
    errors: dict[str, list[int]] = {name: [] for name in REPLAYERS}
    lost = dict.fromkeys(REPLAYERS, 0)
    for _ in range(rounds):
        for name, run in REPLAYERS.items():
            round_errors, round_lost = measure(run, datagrams)
            errors[name] += round_errors
            lost[name] += round_lost
    print(f"{'':24} {'p50 ms':>8} {'p99 ms':>8} {'max ms':>8} {'lost':>5}")
    p99 = {}
    for name, values in errors.items():
        ms = np.abs(np.array(values)) / 1e6
        p99[name] = float(np.percentile(ms, 99))
        print(f"{name:24} {np.percentile(ms, 50):8.3f} {p99[name]:8.3f} {ms.max():8.3f} "
              f"{lost[name]:5d}")  # fmt: skip
    ours_p99 = p99["mocapbench replay"]
    for name in list(REPLAYERS)[1:]:
        print(f"p99 timing error, {name} / ours: {p99[name] / ours_p99:.1f}x")
    print(f"target p99 < 1 ms at 1x: {'met' if ours_p99 < 1.0 else 'NOT met'}")


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
