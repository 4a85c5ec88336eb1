"""Timed replay: re-sends captured UDP payloads to an address with their original spacing
(divided by a speed factor), like python-can's ``MessageSync``.

Runs on a thread of its own, not on the event loop (asyncio's timer rounds to milliseconds).
Every packet has an absolute deadline from the start, so errors never add up; the thread
sleeps until 50 µs before it (``time.sleep`` overshoots by about the kernel's timer slack) and
yields on the clock for the rest. A longer spin measured better on an idle machine but worse
on a busy one, where the scheduler makes a spinning thread wait a whole time slice.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from mocapbench.adapters.net import open_udp_sender

from .packets import Address, UdpDatagram

logger = logging.getLogger(__name__)

SPIN_NS = 50_000  # about the kernel's default timer slack


@dataclass
class ReplayReport:
    """What a replay sent and how far each send was from its schedule (ns, late positive)."""

    sent: int = 0
    loops: int = 0
    timing_errors_ns: list[int] = field(default_factory=list)

    def error_percentile_ms(self, q: float) -> float:
        if not self.timing_errors_ns:
            return 0.0
        return float(np.percentile(np.abs(self.timing_errors_ns), q)) / 1e6


def wait_until(deadline_ns: int, spin_ns: int = SPIN_NS) -> int:
    """Sleep, then spin, until the monotonic clock reaches ``deadline_ns``; returns the time."""
    now = time.monotonic_ns()
    if deadline_ns - now > spin_ns:
        time.sleep((deadline_ns - now - spin_ns) * 1e-9)
    while (now := time.monotonic_ns()) < deadline_ns:
        time.sleep(0)  # lets other threads (a receiver, the event loop) have the GIL meanwhile
    return now


def replay(
    datagrams: Sequence[UdpDatagram],
    target: Address,
    *,
    speed: float = 1.0,
    loop: bool = False,
    max_loops: int | None = None,
    stop: threading.Event | None = None,
    interface: str | None = None,
    spin_ns: int = SPIN_NS,
) -> ReplayReport:
    """Send every payload of ``datagrams`` to ``target`` at its capture time / ``speed``.

    With ``loop`` the capture starts again one mean packet interval after its last packet,
    until ``stop`` is set (or ``max_loops`` passes were made). A multicast ``target`` leaves
    through ``interface`` (a local address).
    """
    if speed <= 0:
        raise ValueError("speed must be positive")
    report = ReplayReport()
    if not datagrams:
        return report
    offsets = [d.timestamp_ns - datagrams[0].timestamp_ns for d in datagrams]
    gap = offsets[-1] // (len(offsets) - 1) if len(offsets) > 1 else 0
    loop_ns = offsets[-1] + gap
    with open_udp_sender(target, interface) as sock:
        sock.setblocking(True)
        start = time.monotonic_ns()
        while True:
            base = start + round(report.loops * loop_ns / speed)
            for offset, datagram in zip(offsets, datagrams, strict=True):
                if stop is not None and stop.is_set():
                    return report
                scheduled = base + round(offset / speed)
                sent_at = wait_until(scheduled, spin_ns)
                sock.sendto(datagram.payload, target)
                report.timing_errors_ns.append(sent_at - scheduled)
                report.sent += 1
            report.loops += 1
            if not loop or (max_loops is not None and report.loops >= max_loops):
                return report
