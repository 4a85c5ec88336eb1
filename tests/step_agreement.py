"""Live step counter vs the offline scorer on one take; import as `step_agreement`."""

from __future__ import annotations

import itertools
from collections.abc import Iterable
from dataclasses import dataclass

from mocapbench.motion import Take
from mocapbench.protocol.steps import STARTUP_S, LiveStep, LiveStepCounter
from mocapbench.scoring.gait import StepCut, cut_steps
from mocapbench.scoring.params import ScoringParameters

TOLERANCE_FRAMES = 2


@dataclass(frozen=True)
class Agreement:
    """Offline steps a live counter can judge (starting after its start-up, ending
    ``max_delay_s`` before the take does, so it has had the chance to report them)."""

    offline: StepCut
    counter: LiveStepCounter
    judged: list[tuple[str, int, int]]  # offline (side, start frame, stop frame)
    matched: int  # judged offline steps with a live step within the tolerance
    live_judged: list[LiveStep]  # live steps in the same interval
    live_matched: int  # ... that match an offline step

    @property
    def recall(self) -> float:
        return self.matched / len(self.judged)

    @property
    def precision(self) -> float:
        return self.live_matched / len(self.live_judged)

    @property
    def delays(self) -> list[float]:
        return [t.detected_s - t.time_s for t in self.counter.toe_offs]


def _near(live: LiveStep, side: str, start: int, stop: int) -> bool:
    return (
        live.side == side
        and abs(live.start_frame - start) <= TOLERANCE_FRAMES
        and abs(live.stop_frame - stop) <= TOLERANCE_FRAMES
    )


def agreement(
    take: Take, params: ScoringParameters | None = None, batches: Iterable[int] | None = None
) -> Agreement:
    """Feed ``take`` frame by frame (or in batches of the sizes ``batches`` gives) to a
    LiveStepCounter and compare with cut_steps."""
    offline = cut_steps(take, params)
    counter = LiveStepCounter(take.skeleton, take.rate_hz, params)
    if batches is None:
        for frame in take.frames():
            counter.push(frame)
    else:
        frames = iter(take.frames())
        for size in batches:
            batch = list(itertools.islice(frames, size))
            if not batch:
                break
            counter.push_batch(batch)
    first, last = take.time[0] + STARTUP_S, take.time[-1] - counter.max_delay_s
    everything = [
        (s.side, int(take.frame[s.start]), int(take.frame[s.stop])) for s in offline.steps
    ]
    judged = [
        row
        for row, s in zip(everything, offline.steps, strict=True)
        if take.time[s.start] >= first and take.time[s.stop] <= last
    ]
    matched = sum(any(_near(live, *row) for live in counter.steps) for row in judged)
    live_judged = [s for s in counter.steps if s.start_s >= first and s.stop_s <= last]
    live_matched = sum(any(_near(live, *row) for row in everything) for live in live_judged)
    return Agreement(offline, counter, judged, matched, live_judged, live_matched)
