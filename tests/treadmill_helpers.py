"""Helpers shared by the treadmill tests."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable


async def wait_for(
    condition: Callable[[], bool | Awaitable[bool]], timeout_s: float, poll_s: float = 0.01
) -> float:
    """Poll until ``condition`` holds; returns the time it took (raises on timeout)."""
    start = time.monotonic()
    while True:
        result = condition()
        if not isinstance(result, bool):
            result = await result
        if result:
            return time.monotonic() - start
        if time.monotonic() - start > timeout_s:
            raise AssertionError(f"condition not met within {timeout_s} s")
        await asyncio.sleep(poll_s)


def max_acceleration_mps2(samples: list[tuple[float, float]], window_s: float) -> float:
    """Largest |Δv/Δt| (m/s²) over any pair of samples at least ``window_s`` apart."""
    worst = 0.0
    j = 0
    for i, (t_i, v_i) in enumerate(samples):
        j = max(j, i)
        while j < len(samples) and samples[j][0] - t_i < window_s:
            j += 1
        if j == len(samples):
            break
        t_j, v_j = samples[j]
        worst = max(worst, abs(v_j - v_i) / 3.6 / (t_j - t_i))
    return worst


def free_tcp_port() -> int:
    """A loopback port nobody listens on right now."""
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


class SpeedSampler:
    """Samples a speed (km/h) every few ms in a task: ``async with SpeedSampler(f) as s: ...``."""

    def __init__(self, read: Callable[[], float], period_s: float = 0.005) -> None:
        self.read = read
        self.period_s = period_s
        self.samples: list[tuple[float, float]] = []
        self._task: asyncio.Task[None] | None = None

    async def _run(self) -> None:
        while True:
            self.samples.append((time.monotonic(), self.read()))
            await asyncio.sleep(self.period_s)

    async def __aenter__(self) -> SpeedSampler:
        self._task = asyncio.create_task(self._run())
        return self

    async def __aexit__(self, *exc: object) -> None:
        assert self._task is not None
        self._task.cancel()
