"""Live step counter: how late it reports toe-offs, and CPU per frame against the naive peer.

The take is the paper's protocol (100 steps at 4 km/h, then 100 at 6 km/h, with the ramps)
from the synthetic walker, fed frame by frame to ``LiveStepCounter`` as a live stream would.

* Delay: ``detected_s - time_s`` of every toe-off (session time: how long after the event the
  frame arrived that made the counter report it); p50 / p95 / max.
* CPU per frame (``time.process_time``, best of N): the counter over the whole take, and the
  median wall time of a ``push`` that runs the detector (the longest a frame waits).
* The naive peer: keep the growing take and run the offline ``cut_steps`` over all of it,
  as often as the live counter runs its detector (the same number of runs per second, so the
  same delay). Its cost per run grows with the session; it is measured at several session
  lengths on slices of one prebuilt take (which spares it building the take from frames),
  and reported per frame as (cost of one run) x (runs per second) / (frames per second).
* Agreement with the offline steps on the same take (see tests/protocol/test_steps.py).
"""

from __future__ import annotations

import time

import numpy as np

from mocapbench.motion import Frame, Take
from mocapbench.motion.walker import BeltSchedule, synthesize
from mocapbench.protocol.steps import STARTUP_S, LiveStepCounter
from mocapbench.scoring.gait import cut_steps

PROTOCOL = BeltSchedule.of((4, 100), (6, 100))
CASES = [("art", 250.0), ("captury", 250.0), ("optitrack", 120.0)]
NAIVE_AT_S = (10.0, 60.0, 110.0)


def _run(take: Take, frames: list[Frame]) -> tuple[LiveStepCounter, float, float]:
    """The counter over every frame: CPU per frame, and the median wall time of the pushes
    that ran the detector."""
    counter = LiveStepCounter(take.skeleton, take.rate_hz)
    detector_pushes = []
    started = time.process_time()
    for frame in frames:
        runs = counter.detector_runs
        t0 = time.perf_counter_ns()
        counter.push(frame)
        if counter.detector_runs != runs:
            detector_pushes.append(time.perf_counter_ns() - t0)
    cpu = (time.process_time() - started) / len(frames)
    return counter, cpu, float(np.median(detector_pushes)) / 1e3


def _agreement(take: Take, counter: LiveStepCounter) -> tuple[int, int]:
    offline = cut_steps(take)
    first, last = take.time[0] + STARTUP_S, take.time[-1] - counter.max_delay_s
    judged = [
        (s.side, int(take.frame[s.start]), int(take.frame[s.stop]))
        for s in offline.steps
        if take.time[s.start] >= first and take.time[s.stop] <= last
    ]
    live = {(s.side, s.start_frame, s.stop_frame) for s in counter.steps}
    matched = sum(
        any((side, a + da, b + db) in live for da in range(-2, 3) for db in range(-2, 3))
        for side, a, b in judged
    )
    return matched, len(judged)


def main(argv: list[str]) -> None:
    repeats = 1 if "--quick" in argv else 3
    print(
        "| profile | rate (Hz) | frames | toe-offs | delay p50 / p95 / max (s) "
        "| live CPU/frame (us) | detector run (us, median) | steps matched |"
    )
    print("|---|---|---|---|---|---|---|---|")
    naive_rows = []
    for profile, rate in CASES:
        take = synthesize(PROTOCOL, rate_hz=rate, profile=profile, seed=1)
        frames = list(take.frames())
        best = None
        for _ in range(repeats):
            counter, cpu, slowest = _run(take, frames)
            if best is None or cpu < best[1]:
                best = (counter, cpu, slowest)
        assert best is not None
        counter, cpu, slowest = best
        delays = np.array([t.detected_s - t.time_s for t in counter.toe_offs])
        p50, p95, worst = np.percentile(delays, [50, 95, 100])
        matched, judged = _agreement(take, counter)
        print(
            f"| {profile} | {rate:g} | {len(frames)} | {len(delays)} "
            f"| {p50:.3f} / {p95:.3f} / {worst:.3f} | {cpu * 1e6:.1f} | {slowest:.0f} "
            f"| {matched}/{judged} |"
        )
        duration = float(take.time[-1] - take.time[0])
        runs_per_s = counter.detector_runs / duration
        measured = Take.from_frames(take.skeleton, frames, take.meta)
        for at in NAIVE_AT_S:
            n = int(np.searchsorted(measured.time, measured.time[0] + at))
            piece = measured.slice(0, n)
            cost = min(_timed(lambda p=piece: cut_steps(p)) for _ in range(repeats))
            naive = cost * runs_per_s / rate
            naive_rows.append((profile, rate, at, runs_per_s, cost, naive, cpu))
    print()
    print(
        "| profile | rate (Hz) | session so far (s) | runs/s | naive run (ms) "
        "| naive CPU/frame (us) | live CPU/frame (us) | naive / live |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for profile, rate, at, runs, cost, naive, cpu in naive_rows:
        print(
            f"| {profile} | {rate:g} | {at:g} | {runs:.1f} | {cost * 1e3:.1f} "
            f"| {naive * 1e6:.0f} | {cpu * 1e6:.1f} | {naive / cpu:.1f} |"
        )


def _timed(work: object) -> float:
    assert callable(work)
    started = time.process_time()
    work()
    return time.process_time() - started
