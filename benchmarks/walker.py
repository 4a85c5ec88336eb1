"""Synthetic walker throughput: how many times faster than real time it generates motion.

No other package synthesises treadmill walking on these skeletons, so the yardstick is the
clock the emulated vendor servers must keep: ``x real time`` = seconds of walking produced
per second of computation (a live stream needs > 1 at the system's frame rate).
Reported: best of N wall times for the paper's protocol (100 steps at 4 km/h, 100 at 6 km/h)
per system profile at its frame rate, and for 20 s of live frames from ``stream_frames``.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable
from typing import TypeVar

from mocapbench.motion import Take
from mocapbench.motion.walker import (
    BeltSchedule,
    degradation_profile,
    stream_frames,
    synthesize,
)

PROTOCOL = BeltSchedule.of((4, 100), (6, 100))
CASES = [("optitrack", "ideal"), ("art", "art"), ("vicon", "vicon"), ("optitrack", "optitrack"),
         ("captury", "captury"), ("bandai", "ideal")]  # fmt: skip


T = TypeVar("T")


def best_of(repeats: int, work: Callable[[], T]) -> tuple[float, T]:
    best = float("inf")
    for _ in range(repeats):
        started = time.perf_counter()
        result = work()
        best = min(best, time.perf_counter() - started)
    return best, result


def main(argv: list[str]) -> None:
    repeats = 1 if "--quick" in argv else 3
    print("| skeleton | profile | rate (Hz) | frames | walk (s) | wall (s) | x real time |")
    print("|---|---|---|---|---|---|---|")
    for skeleton, profile in CASES:
        rate = degradation_profile(profile).rate_hz

        def whole(s: str = skeleton, p: str = profile, r: float = rate) -> Take:
            return synthesize(PROTOCOL, skeleton=s, profile=p, rate_hz=r, seed=1)

        wall, take = best_of(repeats, whole)
        duration, frames = float(take.time[-1]), take.n_frames
        print(
            f"| {skeleton} | {profile} | {rate:g} | {frames} | {duration:.1f} | {wall:.2f} "
            f"| {duration / wall:.0f} |"
        )
    print()
    print("| stream_frames | rate (Hz) | frames | wall (s) | x real time |")
    print("|---|---|---|---|---|")
    for skeleton, profile in (("art", "art"), ("optitrack", "optitrack")):
        rate = degradation_profile(profile).rate_hz
        count = int(20 * rate)

        def live(s: str = skeleton, p: str = profile, r: float = rate, n: int = count) -> int:
            frames = stream_frames(4.0, skeleton=s, profile=p, rate_hz=r, seed=1)
            return sum(1 for _ in itertools.islice(frames, n))

        wall, _ = best_of(repeats, live)
        print(f"| {skeleton}/{profile} | {rate:g} | {count} | {wall:.2f} | {20 / wall:.0f} |")
