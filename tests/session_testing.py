"""Helpers for the session engine tests: real parts on loopback, k times faster than the clock.

A NatNet emulator streams the synthetic walker; the walker's speed follows a simulated belt
inside SafeTreadmill; both run ``K`` times faster than the wall clock (``time_scale``: the
emulator sends frame n at n / (RATE * K) while the frames carry the nominal RATE and session
times; the belt's motor integrates K times faster).
"""

from __future__ import annotations

import asyncio
import dataclasses
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from functools import cache
from typing import Any

from mocapbench.adapters.mocap.natnet.client import NatNetSource
from mocapbench.adapters.mocap.natnet.emulator import NatNetEmulator
from mocapbench.adapters.treadmill.contract import TreadmillNoAnswer, TreadmillStatus
from mocapbench.adapters.treadmill.safety import SafeTreadmill, SafetyLimits
from mocapbench.adapters.treadmill.sim import SimTreadmill
from mocapbench.motion import Frame
from mocapbench.motion.degrade import DegradationProfile
from mocapbench.motion.skeletons import skeleton_template
from mocapbench.motion.walker import BeltSchedule, belt_follower, stream_frames, synthesize
from mocapbench.protocol.definition import MeasuringProtocol, RampLimits, SettleRule, StageSpec
from mocapbench.protocol.engine import (
    EngineSettings,
    SessionEngine,
    SessionEvent,
    SessionOutcome,
    StageResult,
)
from mocapbench.protocol.states import SessionState
from mocapbench.scoring.pipeline import SystemScore, score_system

K = 4.0  # time scale
RATE = 50.0  # nominal frame rate of the emulated system (x K: what a loaded machine keeps up)
LIMITS = SafetyLimits(max_kmh=8.0, accel_mps2=8.0, ramp_tick_s=0.02, heartbeat_s=0.1)
# The rate and drop checks get room for a machine loaded by other test runs (an emulator that
# falls behind for a moment); the checks themselves are shown failing in test_engine.py.
SETTINGS = EngineSettings(
    time_scale=K,
    check_duration_s=1.0,
    stream_lost_s=1.0,
    quality_every_steps=10,
    rate_tolerance=0.25,
    max_drop_fraction=0.05,
    # 3 s of session time are 0.75 s here: a loaded machine's stall can drop the frames of
    # every step in that window. The step gap is shown working on its own (test_engine.py,
    # max_step_gap_s 2.0 and 1.0 there).
    max_step_gap_s=6.0,
)

#: one stage, just enough steps to score (5 per side): the quick protocol of most tests. The
#: hold gives the walker's gait (and the step counter's duration median) time to follow the
#: new belt speed, as the paper's 3 s do for a subject.
ONE_STAGE = MeasuringProtocol(
    "one-stage",
    "12 steps at 4 km/h",
    (StageSpec("4kmh", 4.0, 12, warmup_steps=3, settle=SettleRule(0.15, 2.5)),),
    RampLimits(1.0),
)


class RecordingSim(SimTreadmill):
    """The simulated belt, remembering every stop command; ``no_answer`` makes it go silent."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.stops: list[bool] = []
        self.starts = 0
        self.no_answer = False

    async def start(self) -> None:
        self.starts += 1
        await super().start()

    async def stop(self, success: bool = True) -> None:
        self.stops.append(success)
        await super().stop(success)

    async def status(self) -> TreadmillStatus:
        if self.no_answer:
            raise TreadmillNoAnswer("sim treadmill: no answer (cable pulled in the test)")
        return await super().status()


class Walker:
    """The synthetic walker following the belt; ``frozen`` repeats the last pose (a subject
    whose steps the detector cannot see), with frame numbers and times going on."""

    def __init__(
        self,
        sim: SimTreadmill,
        profile: str | DegradationProfile = "ideal",
        fault: Callable[[Frame], Frame] | None = None,
    ) -> None:
        self.sim = sim
        self.profile = profile
        self.frozen = False
        self.fault = fault  # what a misconfigured server does to every frame

    def frames(self) -> Iterator[Frame]:
        last: Frame | None = None
        speed = belt_follower(self.sim.actual_kmh)
        for walked in stream_frames(
            speed, skeleton="optitrack", rate_hz=RATE, profile=self.profile
        ):
            frame = walked if self.fault is None else self.fault(walked)
            if self.frozen and last is not None:
                yield dataclasses.replace(
                    last, frame_number=frame.frame_number, source_time=frame.source_time
                )
            else:
                last = frame
                yield frame


@cache
def _walked_score() -> SystemScore:
    take = synthesize(BeltSchedule.of((4.0, 24)), rate_hz=RATE, seed=3)
    return score_system("walker", [("4kmh", take)])


class ScorerProbe:
    """The engine's SCORING step as the engine sees it: a callable handed the recorded stages.

    Scoring itself has one path, the daemon's, from the recording on disk (tested whole in
    tests/e2e/test_sessions.py); here the probe notes what the engine handed it and when, and
    returns a score of a separate synthetic walk (or raises ``error``)."""

    def __init__(self) -> None:
        #: per call: the stages handed over, the engine's state, the belt's speed (km/h)
        self.calls: list[tuple[tuple[StageResult, ...], str, float]] = []
        self.engine: SessionEngine | None = None
        self.sim: SimTreadmill | None = None
        self.error: Exception | None = None
        self.returned: SystemScore | None = None

    def __call__(self, stages: Sequence[StageResult]) -> SystemScore:
        assert self.engine is not None and self.sim is not None
        self.calls.append((tuple(stages), self.engine.machine.state.value, self.sim.actual_kmh()))
        if self.error is not None:
            raise self.error
        self.returned = _walked_score()
        return self.returned


@dataclass
class Session:
    """Everything a test looks at after (or while) a session runs."""

    engine: SessionEngine
    sim: RecordingSim
    belt: SafeTreadmill
    emulator: NatNetEmulator
    walker: Walker
    scorer: ScorerProbe
    events: list[SessionEvent] = field(default_factory=list)
    tagged: dict[str | None, int] = field(default_factory=dict)
    notes: dict[str, Any] = field(default_factory=dict)
    outcome: SessionOutcome | None = None
    final_status: TreadmillStatus | None = None
    wall_at: dict[str, float] = field(default_factory=dict)

    def transitions(self) -> list[tuple[str, str]]:
        return [(t.source.value, t.target.value) for t in self.engine.machine.journal]

    def states(self) -> list[str]:
        return [t.target.value for t in self.engine.machine.journal]


Script = Callable[[Session, SessionEvent], None]


def confirm_when_ready(session: Session, event: SessionEvent) -> None:
    if event.kind == "transition" and event.data["target"] == SessionState.READY.value:
        session.engine.confirm()


async def run_session(
    protocol: MeasuringProtocol = ONE_STAGE,
    *,
    script: Script | None = None,
    settings: EngineSettings = SETTINGS,
    before_run: Callable[[Session], None] | None = None,
    timeout_s: float = 120.0,
    profile: str | DegradationProfile = "ideal",
    frame_fault: Callable[[Frame], Frame] | None = None,
    scorer: ScorerProbe | None = None,
) -> Session:
    """Run one session over loopback; ``script`` sees every event (and confirms on READY
    unless it returns without doing so: it is called after ``confirm_when_ready``)."""
    sim = RecordingSim(time_scale=K)
    walker = Walker(sim, profile, frame_fault)
    emulator = NatNetEmulator(
        skeleton_template("optitrack"),
        walker.frames(),
        rate_hz=RATE,
        time_scale=K,
        command_port=0,
        multicast_group=None,
    )
    async with (
        emulator,
        NatNetSource(command_port=emulator.command_port) as source,
        SafeTreadmill(sim, LIMITS) as belt,
    ):
        probe = scorer or ScorerProbe()
        engine = SessionEngine(
            protocol, source, belt, settings=settings, system="optitrack", scorer=probe
        )
        probe.engine, probe.sim = engine, sim
        session = Session(engine, sim, belt, emulator, walker, probe)

        def on_event(event: SessionEvent) -> None:
            session.events.append(event)
            if event.kind == "transition":
                session.wall_at.setdefault(event.data["target"], time.monotonic())
            if script is not None:
                script(session, event)
            else:
                confirm_when_ready(session, event)

        def on_frame(_frame: Frame, stage: str | None) -> None:
            session.tagged[stage] = session.tagged.get(stage, 0) + 1

        engine.add_listener(on_event)
        engine.add_frame_listener(on_frame)
        if before_run is not None:
            before_run(session)
        session.outcome = await asyncio.wait_for(engine.run(), timeout_s)
        session.final_status = await belt.status() if not sim.no_answer else None
    return session


def run(coro: Any) -> Any:
    return asyncio.run(coro)
