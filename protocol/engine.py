"""The session engine: runs a MeasuringProtocol against one mocap source and one SafeTreadmill.

One asyncio task per concern, all owned by :meth:`SessionEngine.run`:

* the *plan* walks the state machine: checks, the operator's confirmation, per stage ramp ->
  settle -> record, ramp-down, scoring;
* the *frame pump* reads the source, hands every frame to the frame listeners (the recorder) and,
  while recording, to the live step counter;
* the *watchdog* polls the belt (fault, e-stop, lost contact) and the stream (silent too long);
* the *publisher* sends progress and health events to the listeners at a few Hz.

An abort, whoever asks for it, cancels the plan; ``run`` then stops the belt with
``stop(success=False)`` and ends in ABORTED with the reason. ``run`` never raises for a failure of
the session itself.

Time: the stream's *session time* is frame number / nominal rate. With ``time_scale`` k the
emulated hardware runs k times faster than the wall clock, so the engine measures settle hold
times as wall * k and ramps at the protocol's acceleration in session time; the stream's rate
is the source health's, on the source's own clock (receive-time rates only where the source
sends no clock, divided by k). Safety timeouts (stream lost) stay in wall seconds.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mocapbench.adapters.mocap.source import HealthSnapshot, HealthWindow, MocapSource
from mocapbench.adapters.treadmill.contract import KMH_PER_MPS, BeltState, TreadmillError
from mocapbench.adapters.treadmill.safety import SafeTreadmill
from mocapbench.adapters.treadmill.steady import SteadyStateDetector
from mocapbench.motion import Frame, MocapbenchError, Skeleton, Take, TakeMeta
from mocapbench.scoring.params import ScoringParameters
from mocapbench.scoring.pipeline import SystemScore, score_system

from .definition import MeasuringProtocol, StageSpec
from .quality import QualitySnapshot, RunningQuality
from .states import PAUSABLE, SessionState, SessionStateMachine, Transition, TransitionRefused
from .steps import LiveStep, LiveStepCounter

logger = logging.getLogger(__name__)

S = SessionState
#: wall seconds over which frames lost on this host are judged by ``max_drop_fraction``
HOST_LOSS_WINDOW_S = 2.0

#: the frame pump hands the loop to the other tasks at least this often
PUMP_SLICE_NS = 5_000_000


@dataclass(frozen=True)
class EngineSettings:
    """How the engine judges the stream and the belt. Times in wall seconds unless noted."""

    #: None: the source's ``rate_hz``, else estimated from the source's frame numbers and times
    nominal_rate_hz: float | None = None
    rate_tolerance: float = 0.05
    max_drop_fraction: float = 0.01
    check_duration_s: float = 2.0
    stream_lost_s: float = 1.0
    #: session time: no step this long while recording -> abort "step detection failing"
    max_step_gap_s: float = 3.0
    quality_every_steps: int = 20
    time_scale: float = 1.0
    #: session time: a belt that is not steady this long after its ramp -> abort
    settle_timeout_s: float = 60.0
    #: how often the belt is read back (settling, faults, speed during recording)
    belt_poll_s: float = 0.1
    progress_hz: float = 5.0
    #: session time kept before the first and after the last counted step of a stage
    stage_margin_s: float = 0.25

    def __post_init__(self) -> None:
        positive = {
            "rate_tolerance": self.rate_tolerance,
            "max_drop_fraction": self.max_drop_fraction,
            "check_duration_s": self.check_duration_s,
            "stream_lost_s": self.stream_lost_s,
            "max_step_gap_s": self.max_step_gap_s,
            "time_scale": self.time_scale,
            "settle_timeout_s": self.settle_timeout_s,
            "belt_poll_s": self.belt_poll_s,
            "progress_hz": self.progress_hz,
        }
        for key, value in positive.items():
            if not (math.isfinite(value) and value > 0):
                raise MocapbenchError(f"engine settings: {key} must be > 0, got {value}")
        if self.nominal_rate_hz is not None and not self.nominal_rate_hz > 0:
            raise MocapbenchError("engine settings: nominal_rate_hz must be > 0")
        if self.quality_every_steps <= 0 or self.stage_margin_s < 0:
            raise MocapbenchError(
                "engine settings: quality_every_steps must be > 0 and stage_margin_s >= 0"
            )


@dataclass(frozen=True)
class SessionEvent:
    #: "transition" | "progress" | "step" | "health" | "quality" | "stage"
    kind: str
    at_monotonic_ns: int
    data: dict[str, Any]


@dataclass(frozen=True)
class StageResult:
    index: int
    spec: StageSpec
    steps: tuple[LiveStep, ...]  # counted, after the warm-up
    first_frame: int
    last_frame: int
    start_s: float
    end_s: float
    belt_kmh_mean: float
    attempt: int
    #: the belt speed measured during each counted step (mean of its frames' readings)
    step_belt_kmh: tuple[float, ...] = ()

    def scored_steps(self) -> list[dict[str, Any]]:
        """The stage's scored steps as data: exactly the counted steps (warm-ups excluded),
        each with the belt speed measured during it; written into the recording."""
        speeds = self.step_belt_kmh or (float("nan"),) * len(self.steps)
        return [
            {
                "side": step.side,
                "start_frame": step.start_frame,
                "stop_frame": step.stop_frame,
                "belt_kmh": speed,
            }
            for step, speed in zip(self.steps, speeds, strict=True)
        ]


@dataclass(frozen=True)
class SessionOutcome:
    state: SessionState  # DONE or ABORTED
    reason: str
    stages: tuple[StageResult, ...]
    score: SystemScore | None
    score_error: str | None


EventListener = Callable[[SessionEvent], None]
FrameListener = Callable[[Frame, str | None], None]


class _Abort(Exception):
    """Raised inside the plan to end the session in ABORTED with this reason."""


@dataclass
class _StageRecording:
    """The frames and steps of the stage being recorded (one attempt)."""

    index: int
    spec: StageSpec
    attempt: int
    done: asyncio.Event
    frames: list[Frame] = field(default_factory=list)
    belt_kmh: list[float] = field(default_factory=list)
    warmup: list[LiveStep] = field(default_factory=list)
    steps: list[LiveStep] = field(default_factory=list)
    last_step_frame: int | None = None
    step_gap_reported: bool = False
    #: stream health when the last step (or the recording) began: what a gap is judged by
    health_at_last_step: HealthSnapshot | None = None
    wall_at_last_step: float = 0.0

    def side_counts(self) -> dict[str, int]:
        counts = {"left": 0, "right": 0}
        for step in self.steps:
            counts[step.side] = counts.get(step.side, 0) + 1
        return counts


class SessionEngine:
    """Runs one session; see the module docstring. Operator actions may come from any thread."""

    def __init__(
        self,
        protocol: MeasuringProtocol,
        source: MocapSource,
        treadmill: SafeTreadmill,
        *,
        settings: EngineSettings = EngineSettings(),
        system: str = "system",
        params: ScoringParameters | None = None,
        scorer: Callable[[Sequence[StageResult]], SystemScore] | None = None,
    ) -> None:
        protocol.validate_for(treadmill.limits.max_kmh, treadmill.limits.accel_mps2)
        self.protocol = protocol
        self.source = source
        self.treadmill = treadmill
        self.settings = settings
        self.system = system
        self.params = params or ScoringParameters()
        #: scores the recorded stages in SCORING instead of the engine's own takes (the daemon
        #: scores from its recording on disk, so a stored score can be reproduced from it);
        #: runs in a worker thread
        self.scorer = scorer
        self.machine = SessionStateMachine()
        self.machine.add_listener(self._on_transition)
        self.stages: list[StageResult] = []
        self._stage_frames: dict[int, tuple[list[Frame], list[float]]] = {}
        self.nominal_rate_hz: float | None = settings.nominal_rate_hz
        self.frames_received = 0
        self.listener_errors = 0
        self._listeners: list[EventListener] = []
        self._frame_listeners: list[FrameListener] = []
        self._loop: asyncio.AbstractEventLoop | None = None
        self._plan_task: asyncio.Task[SessionOutcome] | None = None
        self._stage_task: asyncio.Task[StageResult] | None = None
        self._side_tasks: set[asyncio.Task[None]] = set()  # kept referenced until done
        self._abort_reason: str | None = None
        self._pause_requested = False
        self._confirmed = asyncio.Event()
        self._resumed = asyncio.Event()
        self._started = False
        self._recording: _StageRecording | None = None
        self._counter: LiveStepCounter | None = None
        self._counting = False
        self._quality = RunningQuality(system, self.params)
        self._quality_task: asyncio.Future[Any] | None = None
        self._quality_pending: _StageRecording | None = None
        self._latest_quality: dict[str, Any] | None = None
        self._stage_index: int | None = None
        self._attempt = 1
        self._target_kmh = 0.0
        self._belt_kmh: float | None = None
        self._belt_state: str | None = None
        self._last_frame_wall: float | None = None
        #: the plan itself stopped the belt (before the first stage, by a pause); only then may
        #: a stage start it: a belt found stopped otherwise stopped under the subject
        self._belt_stopped_by_plan = True
        self._notices: dict[str, str] = {}
        self._t0 = time.monotonic()

    # -- listeners ----------------------------------------------------------------------------

    def add_listener(self, listener: EventListener) -> None:
        self._listeners.append(listener)

    def add_frame_listener(self, listener: FrameListener) -> None:
        """Called with every frame received from CHECKING on, and the stage name while
        recording (else None)."""
        self._frame_listeners.append(listener)

    def _publish(self, kind: str, data: dict[str, Any]) -> None:
        event = SessionEvent(kind, time.monotonic_ns(), data)
        for listener in list(self._listeners):
            try:
                listener(event)
            except Exception:
                self.listener_errors += 1
                logger.exception("session event listener %r failed", listener)

    def _on_transition(self, t: Transition) -> None:
        data = {
            "source": t.source.value,
            "target": t.target.value,
            "reason": t.reason,
            "stage": t.stage,
            "at": t.at.isoformat(),
        }
        self._publish("transition", data)

    # -- operator actions ---------------------------------------------------------------------

    def _in_loop(self, action: Callable[[], None]) -> None:
        loop = self._loop
        if loop is None or loop.is_closed():
            action()
            return
        try:
            running = asyncio.get_running_loop()
        except RuntimeError:
            running = None
        if running is loop:
            action()
        else:
            loop.call_soon_threadsafe(action)

    def confirm(self) -> None:
        """READY -> the first stage (the operator says the subject is on the belt, secured)."""
        state = self.machine.state
        if state is not S.READY:
            raise TransitionRefused(f"confirm is only possible in ready, not in {state.value}")
        self._in_loop(self._confirmed.set)

    def pause(self) -> None:
        """Ramp the belt down and wait; the interrupted stage is repeated on resume."""
        state = self.machine.state
        if state not in PAUSABLE:
            raise TransitionRefused(
                f"pause is only possible while ramping, settling or recording, not in {state.value}"
            )

        def request() -> None:
            if self.machine.state not in PAUSABLE or self._abort_reason is not None:
                return
            self._pause_requested = True
            if self._stage_task is not None and not self._stage_task.done():
                self._stage_task.cancel()

        self._in_loop(request)

    def resume(self) -> None:
        """PAUSED -> the interrupted stage again, from zero steps."""
        state = self.machine.state
        if state is not S.PAUSED:
            raise TransitionRefused(f"resume is only possible in paused, not in {state.value}")
        self._in_loop(self._resumed.set)

    def abort(self, reason: str = "operator") -> None:
        """End the session from any state: the belt stops at once (``stop(success=False)``).

        Does nothing once the session is done or aborted; the first reason given wins.
        """
        if self.machine.state.is_terminal:
            logger.info("abort (%s) ignored: the session is already %s", reason, self.machine.state)
            return

        def request() -> None:
            if self._abort_reason is None:
                self._abort_reason = reason
                logger.warning("session abort requested: %s", reason)
            for task in (self._plan_task, self._stage_task):
                if task is not None and not task.done():
                    task.cancel()

        self._in_loop(request)

    # -- live view ----------------------------------------------------------------------------

    def set_notice(self, topic: str, text: str | None) -> None:
        """Something the operator must see that is not the session's own state (e.g. the
        database being unreachable); None clears it. Shown in :meth:`progress`."""
        if text is None:
            self._notices.pop(topic, None)
        else:
            self._notices[topic] = text
            logger.warning("%s: %s", topic, text)

    def session_time_s(self) -> float:
        """Session time since the engine started: wall seconds times the time scale."""
        return (time.monotonic() - self._t0) * self.settings.time_scale

    def health(self) -> dict[str, Any]:
        """The source's stream health (:meth:`HealthSnapshot.as_dict`, the one computation
        the API and the pre-flight list show too), with the nominal rate and how long the
        engine itself has seen no frame."""
        snap = self.source.health.snapshot()
        data = snap.as_dict()
        data["rate_hz"] = snap.session_rate_hz(self.settings.time_scale)
        data["nominal_rate_hz"] = self.nominal_rate_hz
        data["silent_s"] = (
            None if self._last_frame_wall is None else time.monotonic() - self._last_frame_wall
        )
        return data

    def progress(self) -> dict[str, Any]:
        """State, stage, steps per side, belt target/actual, stream health, latest quality."""
        rec = self._recording
        index = self._stage_index
        stage = self.protocol.stages[index] if index is not None else None
        return {
            "state": self.machine.state.value,
            "stage": index,
            "stage_name": stage.name if stage else None,
            "stages": len(self.protocol.stages),
            "attempt": self._attempt,
            "steps": rec.side_counts() if rec else {"left": 0, "right": 0},
            "steps_counted": len(rec.steps) if rec else 0,
            "warmup_steps": len(rec.warmup) if rec else 0,
            "steps_target": stage.steps if stage else None,
            "belt": {
                "target_kmh": self._target_kmh,
                "actual_kmh": self._belt_kmh,
                "state": self._belt_state,
            },
            "health": self.health(),
            "quality": self._latest_quality,
            "notices": dict(self._notices),
        }

    # -- the session --------------------------------------------------------------------------

    async def run(self) -> SessionOutcome:
        """Run the whole session; the source is entered and the treadmill connected by the caller.

        Returns DONE (with scores, or the reason scoring failed) or ABORTED with its reason.
        """
        if self._started:
            raise MocapbenchError("a SessionEngine runs one session; make a new one")
        self._started = True
        self._loop = asyncio.get_running_loop()
        self._t0 = time.monotonic()
        helpers: list[asyncio.Task[None]] = []
        if self._abort_reason is None:
            self.machine.go(S.CHECKING, "session started")
            helpers = [
                asyncio.create_task(self._pump_frames(), name="session-frames"),
                asyncio.create_task(self._watch(), name="session-watchdog"),
                asyncio.create_task(self._publish_progress(), name="session-progress"),
            ]
        self._plan_task = asyncio.create_task(self._plan(), name="session-plan")
        if self._abort_reason is not None:
            self._plan_task.cancel()
        outer_cancelled = False
        try:
            try:
                return await self._plan_task
            except asyncio.CancelledError:
                current = asyncio.current_task()
                if current is not None and current.cancelling():
                    outer_cancelled = True  # our caller cancelled run(): abort, then re-raise
                    self._abort_reason = self._abort_reason or "session cancelled"
                if not self._plan_task.done():
                    await asyncio.wait([self._plan_task])
                reason = "cancelled"
            except _Abort as exc:
                reason = str(exc)
            except TreadmillError as exc:
                reason = f"treadmill: {exc}"
            except Exception as exc:
                logger.exception("session failed")
                reason = f"internal error: {exc!r}"
            # a requested abort wins over whatever it interrupted; later requests change nothing
            reason = self._abort_reason or reason
            self._abort_reason = reason
            return await asyncio.shield(self._finish_aborted(reason))
        finally:
            helpers += self._side_tasks
            for task in helpers:
                task.cancel()
            await asyncio.gather(*helpers, return_exceptions=True)
            if outer_cancelled:
                raise asyncio.CancelledError

    async def _finish_aborted(self, reason: str) -> SessionOutcome:
        stage_task = self._stage_task
        if stage_task is not None and not stage_task.done():
            stage_task.cancel()  # nothing may command the belt after the quick stop
            await asyncio.gather(stage_task, return_exceptions=True)
        self._recording = None
        await self.treadmill.stop(success=False)  # never raises: the device watchdog is last
        with contextlib.suppress(TreadmillError):
            status = await self.treadmill.status()
            self._belt_kmh, self._belt_state = status.actual_kmh, status.state.value
        self._target_kmh = 0.0
        if not self.machine.state.is_terminal:
            self.machine.go(S.ABORTED, reason, self._stage_index)
        return SessionOutcome(S.ABORTED, reason, tuple(self.stages), None, None)

    async def _plan(self) -> SessionOutcome:
        m = self.machine
        failures = await self._run_checks()
        if failures:
            reason = "checks failed: " + "; ".join(failures)
            m.go(S.IDLE, reason)
            raise _Abort(reason)
        m.go(S.READY, f"checks passed (nominal {self.nominal_rate_hz:g} Hz); waiting for confirm")
        await self._confirmed.wait()
        reason = "operator confirmed: subject on the belt"
        index = 0
        self._attempt = 1
        while index < len(self.protocol.stages):
            self._stage_index = index
            if not self._pause_requested:
                self._stage_task = asyncio.create_task(
                    self._run_stage(index, reason), name=f"session-stage-{index}"
                )
                try:
                    result = await self._stage_task
                except asyncio.CancelledError:
                    current = asyncio.current_task()
                    if (current is not None and current.cancelling()) or not self._pause_requested:
                        raise
                else:
                    self.stages.append(result)
                    self._publish("stage", _stage_data(result))
                    index += 1
                    self._attempt = 1
                    reason = f"stage {result.spec.name} recorded"
                    continue
            reason = await self._pause(index)
            self._attempt += 1
        self._stage_index = None
        m.go(S.RAMP_DOWN, f"all {len(self.stages)} stages recorded")
        await self._ramp_down_and_stop()
        m.go(S.SCORING, "belt stopped")
        score, error = await self._score()
        m.go(S.DONE, "scored" if error is None else f"recorded; scoring failed: {error}")
        return SessionOutcome(S.DONE, m.journal[-1].reason, tuple(self.stages), score, error)

    async def _pause(self, index: int) -> str:
        self._pause_requested = False
        self._recording = None
        self.machine.go(S.PAUSING, "operator pause: belt ramps down", index)
        await self._ramp_down_and_stop()
        self._resumed.clear()  # before PAUSED: a listener may resume at once
        self.machine.go(S.PAUSED, "belt stopped; waiting for resume", index)
        await self._resumed.wait()
        return f"operator resumed: stage {self.protocol.stages[index].name} again from zero steps"

    # -- checks -------------------------------------------------------------------------------

    async def _run_checks(self) -> list[str]:
        deadline = time.monotonic() + self.settings.check_duration_s
        start = self.source.health.snapshot()
        while start.last_frame_number is None and time.monotonic() < deadline:
            await asyncio.sleep(0.01)  # the window starts at a frame: rates need two ends
            start = self.source.health.snapshot()
        await asyncio.sleep(max(0.0, deadline - time.monotonic()))
        window = self.source.health.snapshot().since(start)
        failures: list[str] = []
        if self.source.skeleton is None:
            failures.append("no skeleton description from the source")
        if window.frames < 2:
            failures.append(
                f"{window.frames} frame(s) in {self.settings.check_duration_s:g} s: no stream"
            )
        else:
            failures += self._stream_check_failures(window)
        try:
            status = await self.treadmill.status()
        except TreadmillError as exc:
            failures.append(f"treadmill: {exc}")
        else:
            self._belt_kmh, self._belt_state = status.actual_kmh, status.state.value
            if self.treadmill.latched:
                failures.append(f"treadmill held: {self.treadmill.latched}")
            elif status.state is not BeltState.STOPPED:
                failures.append(f"treadmill belt is {status.state.value}, not stopped")
        return failures

    def _stream_check_failures(self, window: HealthWindow) -> list[str]:
        """Rate and drops over the check, from the source's frame numbers and clock (a
        backlog delivered at once moves neither)."""
        failures: list[str] = []
        measured = window.session_rate_hz(self.settings.time_scale)
        source_rate = measured if window.rate_clock == "source" and measured > 0 else None
        nominal = self.settings.nominal_rate_hz or self.source.rate_hz or source_rate
        if not nominal:
            failures.append("nominal frame rate unknown (set nominal_rate_hz)")
        else:
            self.nominal_rate_hz = float(nominal)
            if abs(measured / nominal - 1.0) > self.settings.rate_tolerance:
                failures.append(
                    f"frame rate {measured:.1f} Hz is not within "
                    f"{self.settings.rate_tolerance:.0%} of the nominal {nominal:g} Hz"
                )
        if window.restarted:
            failures.append("the stream's frame numbering restarted during the check")
        elif window.drop_fraction >= self.settings.max_drop_fraction:
            failures.append(
                f"{window.drop_fraction:.1%} of frames dropped "
                f"(limit {self.settings.max_drop_fraction:.0%})"
                + (" on this host: it is overloaded" if window.host_lost_fraction > 0 else "")
            )
        return failures

    # -- one stage ----------------------------------------------------------------------------

    async def _run_stage(self, index: int, reason: str) -> StageResult:
        stage = self.protocol.stages[index]
        m = self.machine
        m.go(S.RAMPING, reason, index)
        status = await self.treadmill.status()
        if status.state is not BeltState.RUNNING:
            if not self._belt_stopped_by_plan:
                raise _Abort(self._unexpected_stop(status.state.value, status.actual_kmh))
            await self.treadmill.start()
        self._belt_stopped_by_plan = False
        target = self.treadmill.check_speed(stage.speed_kmh)
        self._target_kmh = target
        await self._ramp_to(target)
        m.go(S.SETTLING, f"belt commanded {target:.2f} km/h", index)
        self._start_counting()
        await self._settle(stage, target)
        m.go(S.RECORDING, f"belt steady at {target:.2f} km/h", index)
        try:
            return await self._record(index, stage)
        finally:
            self._recording = None
            self._counting = False

    def _start_counting(self) -> None:
        """The step counter runs from the end of the ramp on, so it has its window, walking
        direction and step durations at this speed by the time recording starts (steps of a
        ramp would make it reject the first steps at speed as duration outliers); only steps
        that begin after the recording start count."""
        skeleton = self.source.skeleton
        rate = self.nominal_rate_hz
        if skeleton is None or rate is None:
            raise _Abort("the source lost its skeleton description")
        if self._counter is None:
            self._counter = LiveStepCounter(skeleton, rate, self.params)
        self._counter.reset()
        self._counting = True

    async def _ramp_to(self, target: float) -> None:
        """Move the setpoint at the protocol's acceleration (session time); SafeTreadmill may
        ramp slower still (its own limit, wall time)."""
        rate = self.protocol.ramp.accel_mps2 * KMH_PER_MPS * self.settings.time_scale
        if rate >= self.treadmill.limits.accel_mps2 * KMH_PER_MPS - 1e-9:
            await self.treadmill.set_speed(target)
            return
        start = self.treadmill.commanded_kmh
        t0 = time.monotonic()
        while True:
            travelled = rate * (time.monotonic() - t0)
            step = (
                min(target, start + travelled) if target > start else max(target, start - travelled)
            )
            await self.treadmill.set_speed(step)
            if math.isclose(step, target, abs_tol=1e-9):
                return
            await asyncio.sleep(self.treadmill.limits.ramp_tick_s)

    async def _ramp_down_and_stop(self) -> None:
        """To zero at the protocol's acceleration, then a clean stop."""
        self._target_kmh = 0.0
        status = await self.treadmill.status()
        if status.state is BeltState.RUNNING and not self.treadmill.latched:
            await self._ramp_to(0.0)
        await self.treadmill.stop(success=True)
        self._belt_stopped_by_plan = True

    def _unexpected_stop(self, state: str, kmh: float) -> str:
        """Why a belt that stopped under the subject is not started again."""
        held = self.treadmill.latched
        if held:
            return f"treadmill: {held}"
        return (
            f"treadmill: the belt stopped without a command (reads {state} at {kmh:.2f} km/h); "
            "it is not restarted: check the subject, then start a new session"
        )

    async def _settle(self, stage: StageSpec, target: float) -> None:
        detector = SteadyStateDetector(target, stage.settle.tolerance_kmh, stage.settle.hold_s)
        began = self.session_time_s()
        while True:
            status = await self.treadmill.status()
            now = self.session_time_s()
            self._belt_kmh, self._belt_state = status.actual_kmh, status.state.value
            if status.state is not BeltState.RUNNING:
                raise _Abort(f"treadmill: belt is {status.state.value} while settling")
            if detector.update(now, status.actual_kmh):
                return
            if now - began > self.settings.settle_timeout_s:
                raise _Abort(
                    f"belt not steady at {target:.2f} km/h within "
                    f"{self.settings.settle_timeout_s:g} s (reads {status.actual_kmh:.2f})"
                )
            await asyncio.sleep(self.settings.belt_poll_s)

    async def _record(self, index: int, stage: StageSpec) -> StageResult:
        skeleton = self.source.skeleton
        rate = self.nominal_rate_hz
        if skeleton is None or rate is None:
            raise _Abort("the source lost its skeleton description")
        rec = _StageRecording(index, stage, self._attempt, asyncio.Event())
        self._recording = rec
        await rec.done.wait()
        return self._stage_result(rec, skeleton, rate)

    def _stage_result(self, rec: _StageRecording, skeleton: Skeleton, rate: float) -> StageResult:
        margin = round(self.settings.stage_margin_s * rate)
        first = max(rec.frames[0].frame_number, rec.steps[0].start_frame - margin)
        last = min(rec.frames[-1].frame_number, rec.steps[-1].stop_frame + margin)
        kept = [i for i, f in enumerate(rec.frames) if first <= f.frame_number <= last]
        belt = [rec.belt_kmh[i] for i in kept]
        self._stage_frames[rec.index] = ([rec.frames[i] for i in kept], belt)
        numbers = np.fromiter((f.frame_number for f in rec.frames), dtype=np.int64)
        readings = np.asarray(rec.belt_kmh, dtype=np.float64)
        step_belt = tuple(_mean_between(numbers, readings, s.start_frame, s.stop_frame)
                          for s in rec.steps)  # fmt: skip
        return StageResult(
            index=rec.index,
            spec=rec.spec,
            steps=tuple(rec.steps),
            first_frame=first,
            last_frame=last,
            start_s=rec.frames[kept[0]].source_time,
            end_s=rec.frames[kept[-1]].source_time,
            belt_kmh_mean=float(np.mean(belt)) if belt else float("nan"),
            attempt=rec.attempt,
            step_belt_kmh=step_belt,
        )

    # -- frames -------------------------------------------------------------------------------

    async def _pump_frames(self) -> None:
        yielded_ns = time.monotonic_ns()
        try:
            async for frame in self.source.frames():
                now_ns = time.monotonic_ns()
                self._last_frame_wall = now_ns * 1e-9
                self.frames_received += 1
                rec = self._recording
                if rec is not None and rec.done.is_set():
                    rec = None
                tag = rec.spec.name if rec is not None else None
                for listener in self._frame_listeners:
                    try:
                        listener(frame, tag)
                    except Exception:
                        self.listener_errors += 1
                        logger.exception("frame listener %r failed", listener)
                counter = self._counter
                steps = counter.push(frame) if self._counting and counter is not None else []
                if rec is not None:
                    self._on_recording_frame(rec, frame, steps)
                if now_ns - yielded_ns > PUMP_SLICE_NS:
                    # a backlog must not starve the other tasks (the belt's heartbeat above
                    # all): on a loaded host one frame can take milliseconds
                    await asyncio.sleep(0)
                    yielded_ns = time.monotonic_ns()
        except asyncio.CancelledError:
            raise
        except Exception as exc:
            if self._stream_matters():
                self.abort(f"stream failed: {exc}")
            return
        if self._stream_matters():
            self.abort("stream ended")

    def _stream_matters(self) -> bool:
        """Once everything is recorded (scoring), the stream may go."""
        state = self.machine.state
        return not (state is S.SCORING or state.is_terminal)

    def _on_recording_frame(
        self, rec: _StageRecording, frame: Frame, new_steps: list[LiveStep]
    ) -> None:
        assert self.nominal_rate_hz is not None
        if rec.frames and frame.frame_number <= rec.frames[-1].frame_number:
            self._abort_for_restart(rec, frame)
            return
        rec.frames.append(frame)
        rec.belt_kmh.append(self._belt_kmh if self._belt_kmh is not None else float("nan"))
        if rec.last_step_frame is None:
            rec.last_step_frame = frame.frame_number
            self._note_step_health(rec)
        first = rec.frames[0].frame_number
        for step in new_steps:
            if step.start_frame < first:
                continue  # began while settling
            rec.last_step_frame = max(rec.last_step_frame, step.stop_frame)
            self._note_step_health(rec)
            warmup = len(rec.warmup) < rec.spec.warmup_steps
            (rec.warmup if warmup else rec.steps).append(step)
            self._publish(
                "step",
                {
                    "stage": rec.index,
                    "stage_name": rec.spec.name,
                    "side": step.side,
                    "start_frame": step.start_frame,
                    "stop_frame": step.stop_frame,
                    "start_s": step.start_s,
                    "stop_s": step.stop_s,
                    "warmup": warmup,
                    "counted": len(rec.steps),
                    "target": rec.spec.steps,
                },
            )
            if not warmup and len(rec.steps) % self.settings.quality_every_steps == 0:
                self._start_quality(rec)
            if len(rec.steps) >= rec.spec.steps:
                rec.done.set()
                return
        gap_s = (frame.frame_number - rec.last_step_frame) / self.nominal_rate_hz
        if gap_s > self.settings.max_step_gap_s and not rec.step_gap_reported:
            rec.step_gap_reported = True
            reason = self._stream_loss_reason(rec) or (
                f"step detection failing: no step for {gap_s:.1f} s in stage {rec.spec.name}"
                + self._rejections_since(rec.last_step_frame)
            )
            task = asyncio.create_task(self._abort_for_step_gap(reason), name="session-step-gap")
            self._side_tasks.add(task)
            task.add_done_callback(self._side_tasks.discard)

    def _note_step_health(self, rec: _StageRecording) -> None:
        rec.health_at_last_step = self.source.health.snapshot()
        rec.wall_at_last_step = time.monotonic()

    def _stream_loss_reason(self, rec: _StageRecording) -> str | None:
        """Frames lost since the last step, when they are more than ``max_drop_fraction``:
        the cause of the missing steps, named as stream health (never "step detection")."""
        if rec.health_at_last_step is None:
            return None
        window = self.source.health.snapshot().since(rec.health_at_last_step)
        if window.drop_fraction < self.settings.max_drop_fraction:
            return None
        seconds = time.monotonic() - rec.wall_at_last_step
        return f"{window.describe_loss(seconds)} in stage {rec.spec.name} (no step meanwhile)"

    def _abort_for_restart(self, rec: _StageRecording, frame: Frame) -> None:
        """Frame numbers went back: the mocap server restarted, the stage is cut in two."""
        if rec.step_gap_reported:
            return
        rec.step_gap_reported = True
        self.abort(
            f"the mocap stream restarted during stage {rec.spec.name} (frame numbers began "
            f"again at {frame.frame_number} after {rec.frames[-1].frame_number}); "
            "record the session again"
        )

    def _rejections_since(self, frame_number: int) -> str:
        """What the step counter threw away since ``frame_number`` (the operator's first clue)."""
        rejected = self._counter.rejected if self._counter is not None else []
        recent = [r for r in rejected if r.step.stop_frame > frame_number]
        if not recent:
            return " (no toe-off found)"
        reasons = list(dict.fromkeys(r.reason for r in recent[-3:]))
        return f" ({len(recent)} step(s) rejected: {'; '.join(reasons)})"

    async def _abort_for_step_gap(self, reason: str) -> None:
        """A belt that stopped (fault, e-stop) stops the steps too: read it before blaming the
        step detection, so the journal names the cause even when frames arrived in a burst."""
        try:
            await self.treadmill.status()
        except TreadmillError as exc:
            self.abort(f"treadmill: {exc}")
            return
        latched = self.treadmill.latched
        self.abort(f"treadmill: {latched}" if latched else reason)

    # -- quality and scoring ------------------------------------------------------------------

    def _take(self, frames: Sequence[Frame], belt: Sequence[float], stage: StageSpec) -> Take:
        assert self.source.skeleton is not None
        meta = TakeMeta(
            system=self.system,
            source=self.source.name,
            rate_hz=self.nominal_rate_hz or 0.0,
            extra={
                "stage": stage.name,
                "stage_speed_kmh": stage.speed_kmh,
                "belt_speed_kmh": np.asarray(belt, dtype=np.float64),
            },
        )
        return Take.from_frames(self.source.skeleton, frames, meta)

    def _start_quality(self, rec: _StageRecording) -> None:
        """Evaluate the stage so far in a worker thread; while one evaluation runs, the next
        request waits and then evaluates the newest frames."""
        if self._quality_task is not None and not self._quality_task.done():
            self._quality_pending = rec
            return
        self._quality_pending = None
        frames, belt, counted = list(rec.frames), list(rec.belt_kmh), len(rec.steps)

        def evaluate() -> QualitySnapshot | None:
            return self._quality.evaluate(self._take(frames, belt, rec.spec))

        future = asyncio.get_running_loop().run_in_executor(None, evaluate)
        self._quality_task = future

        def done(fut: asyncio.Future[QualitySnapshot | None]) -> None:
            if fut.cancelled():
                return
            exc = fut.exception()
            snapshot = fut.result() if exc is None else None
            if exc is not None:
                logger.warning("running quality failed: %s", exc)
            data: dict[str, Any] = {
                "stage": rec.index,
                "stage_name": rec.spec.name,
                "counted": counted,
                "available": snapshot is not None,
                "steps": dict(snapshot.steps) if snapshot else None,
                "pca_efficiency": dict(snapshot.pca_efficiency) if snapshot else None,
                "entropy_bits": dict(snapshot.entropy_bits) if snapshot else None,
            }
            if snapshot is not None:
                self._latest_quality = data
            self._publish("quality", data)
            pending = self._quality_pending
            if pending is not None and not self.machine.state.is_terminal:
                self._start_quality(pending)

        future.add_done_callback(done)

    async def _score(self) -> tuple[SystemScore | None, str | None]:
        recorded = [(result.spec, *self._stage_frames[result.index]) for result in self.stages]

        def work() -> SystemScore:
            if self.scorer is not None:
                return self.scorer(tuple(self.stages))
            takes = [(spec.name, self._take(frames, belt, spec)) for spec, frames, belt in recorded]
            return score_system(self.system, takes, self.params)

        try:
            score = await asyncio.get_running_loop().run_in_executor(None, work)
        except MocapbenchError as exc:
            logger.warning("scoring failed: %s", exc)
            return None, str(exc)
        except Exception as exc:
            logger.exception("scoring failed")
            return None, f"{type(exc).__name__}: {exc}"
        return score, None

    # -- watchdog and progress ----------------------------------------------------------------

    async def _watch(self) -> None:
        stream_watched = {S.READY, S.RAMPING, S.SETTLING, S.RECORDING, S.PAUSING, S.PAUSED}
        stream_watched.add(S.RAMP_DOWN)
        started = time.monotonic()
        last_poll = 0.0
        previous = started
        history: deque[tuple[float, HealthSnapshot]] = deque()
        while True:
            await asyncio.sleep(min(0.05, self.settings.belt_poll_s))
            state = self.machine.state
            if state.is_terminal:
                return
            now = time.monotonic()
            # woken this late, the silence is this process's own stall, not the stream's: the
            # frames wait in the socket (and a belt we drive is latched by SafeTreadmill)
            stalled, previous = now - previous > self.settings.stream_lost_s, now
            if state in stream_watched and not stalled:
                last = self._last_frame_wall or started
                silent = now - last
                if silent > self.settings.stream_lost_s:
                    self.abort(f"stream lost: no frame for {silent:.2f} s")
                    return
                overload = self._host_overload(history, now)
                if overload is not None and state is S.RECORDING:
                    self.abort(overload)
                    return
            # while checking, the check reads the belt; while scoring, it is stopped and done with
            belt_watched = state not in (S.CHECKING, S.SCORING)
            if belt_watched and now - last_poll >= self.settings.belt_poll_s:
                last_poll = now
                try:
                    status = await self.treadmill.status()
                except TreadmillError as exc:
                    self.abort(f"treadmill: {exc}")
                    return
                self._belt_kmh, self._belt_state = status.actual_kmh, status.state.value
                if self.treadmill.latched:
                    self.abort(f"treadmill: {self.treadmill.latched}")
                    return

    def _host_overload(
        self, history: deque[tuple[float, HealthSnapshot]], now: float
    ) -> str | None:
        """The abort reason when this host lost more than ``max_drop_fraction`` of the frames
        over the last ``HOST_LOSS_WINDOW_S`` (its receive buffer or queue overflowed)."""
        if not history or now - history[-1][0] >= 0.25:
            history.append((now, self.source.health.snapshot()))
        while len(history) > 2 and now - history[1][0] >= HOST_LOSS_WINDOW_S:
            history.popleft()
        (then, earlier), (_, latest) = history[0], history[-1]
        if now - then < HOST_LOSS_WINDOW_S:
            return None
        window = latest.since(earlier)
        limit = self.settings.max_drop_fraction
        # judged on frames missing; the host's own counters only say where they went
        if window.drop_fraction < limit or window.host_lost_fraction < limit:
            return None
        return window.describe_loss(now - then)

    async def _publish_progress(self) -> None:
        period = 1.0 / self.settings.progress_hz
        ticks = 0
        while not self.machine.state.is_terminal:
            await asyncio.sleep(period)
            self._publish("progress", self.progress())
            ticks += 1
            if ticks % max(1, round(self.settings.progress_hz)) == 0:
                self._publish("health", self.health())


def _mean_between(numbers: np.ndarray, values: np.ndarray, first: int, last: int) -> float:
    """Mean of the finite ``values`` whose frame ``numbers`` lie in ``first..last``."""
    inside = values[(numbers >= first) & (numbers <= last)]
    inside = inside[np.isfinite(inside)]
    return float(inside.mean()) if inside.size else float("nan")


def _stage_data(result: StageResult) -> dict[str, Any]:
    sides = {"left": 0, "right": 0}
    for step in result.steps:
        sides[step.side] = sides.get(step.side, 0) + 1
    return {
        "stage": result.index,
        "stage_name": result.spec.name,
        "speed_kmh": result.spec.speed_kmh,
        "steps": sides,
        "first_frame": result.first_frame,
        "last_frame": result.last_frame,
        "start_s": result.start_s,
        "end_s": result.end_s,
        "belt_kmh_mean": result.belt_kmh_mean,
        "attempt": result.attempt,
        "scored_steps": result.scored_steps(),
    }
