"""Helpers for the Captury tests: walker frames and taking N frames from a source."""

from __future__ import annotations

import asyncio
import itertools
from functools import cache

from mocapbench.adapters.mocap.source import MocapSource
from mocapbench.motion import Frame, Skeleton


@cache
def walker(n: int = 400, rate_hz: float = 100.0) -> tuple[Skeleton, tuple[Frame, ...]]:
    """The Captury-shaped walker skeleton and its first ``n`` frames."""
    from mocapbench.motion.walker import skeleton_template, stream_frames

    frames = stream_frames(4.0, skeleton="captury", rate_hz=rate_hz, seed=1)
    return skeleton_template("captury"), tuple(itertools.islice(frames, n))


async def take(source: MocapSource, n: int, timeout: float = 10.0) -> list[Frame]:
    async def first() -> list[Frame]:
        frames = []
        async for frame in source.frames():
            frames.append(frame)
            if len(frames) == n:
                break
        return frames

    return await asyncio.wait_for(first(), timeout)
