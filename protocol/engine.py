"""The session engine: runs a MeasuringProtocol against one mocap source and one SafeTreadmill.

One asyncio task per concern, all owned by :meth:`SessionEngine.run`:

* the *plan* walks the state machine: checks, the operator's confirmation, per stage ramp ->
  settle -> record, ramp-down, scoring;
* the *frame pump* reads the source, hands every frame to the frame listeners (the recorder) and,
  while recording, to the live step counter;
* the *watchdog* polls the belt (fault, e-stop, lost contact) and the stream (silent too long);
  a lost stream either aborts (``stream_gap = "abort"``) or is waited for, the belt running on
  as it was, and the interrupted stage repeated from zero steps once the stream is back and
  healthy (``"repeat"``, within ``stream_gap_limit_s`` and ``max_stage_repeats``); the engine
  never starts a belt that stopped by itself;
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
import enum
import logging
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from typing import Any

import numpy as np

from mocapbench.adapters.mocap.source import FrameStream, HealthSnapshot, HealthWindow
from mocapbench.adapters.treadmill.contract import BeltState, TreadmillError
from mocapbench.adapters.treadmill.safety import STILL_KMH, SafeTreadmill
from mocapbench.adapters.treadmill.steady import SteadyStateDetector
from mocapbench.motion import Frame, MocapbenchError, Skeleton, Take, TakeMeta
from mocapbench.scoring.params import ScoringParameters
from mocapbench.scoring.pipeline import SystemScore

from .definition import MeasuringProtocol, StageSpec
from .engine_settings import DEFAULT_ENGINE_SETTINGS, EngineSettings
from .quality import QualitySnapshot, RunningQuality
from .sanity import check_coordinates, red_items
from .states import PAUSABLE, SessionState, SessionStateMachine, Transition, TransitionRefused
from .steps import LiveStep, LiveStepCounter

logger = logging.getLogger(__name__)

S = SessionState
#: wall seconds over which frames lost on this host are judged by ``max_drop_fraction``
HOST_LOSS_WINDOW_S = 2.0

#: wall seconds a belt stopped at the end may take to read still before scoring goes on
STILL_WAIT_S = 5.0
#: the frame pump hands the loop to the other tasks at least this often
PUMP_SLICE_NS = 5_000_000

#: the states of a stage: a lost stream there interrupts the stage (repeated from zero)
STAGE_STATES = frozenset({S.RAMPING, S.SETTLING, S.RECORDING})
#: where a lost stream is waited for under the "repeat" policy (elsewhere: the old rules)
GAP_TOLERANT = frozenset({S.READY, *STAGE_STATES, S.WAITING, S.PAUSING, S.PAUSED})


class EventKind(enum.StrEnum):
    """What a :class:`SessionEvent` tells; the value is the event's name on the wire (the
    API's event stream, the ZeroMQ bus, LSL markers), so a StrEnum compares equal to it."""

    TRANSITION = "transition"
    PROGRESS = "progress"
    STEP = "step"
    HEALTH = "health"
    QUALITY = "quality"
    STAGE = "stage"
    NOTE = "note"
    STREAM_GAP = "stream_gap"


@dataclass(frozen=True)
class SessionEvent:
    kind: EventKind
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
class _StreamGap:
    """A lost stream the session waits for (policy "repeat"), from its detection until it is
    back and healthy."""

    found_wall: float  # time.monotonic() when the engine found it
    lost_at: datetime  # UTC: when its last frame arrived
    cause: str  # "no frame for 1.02 s", "frame numbers began again at 1 after 812"
    state: SessionState  # where it was found
    stage: int | None  # the stage it interrupted (None: before or between stages, paused)
    attempt: int | None
    last_frame: int | None  # the last frame before it (number, host receive time)
    last_host_ns: int | None
    first_frame: int | None = None  # the first frame after it
    first_host_ns: int | None = None
    #: frames flowing again since (wall, health then): the window judged for "healthy"
    healthy_since: tuple[float, HealthSnapshot] | None = None
    #: why the frames that came back were not healthy yet (for the abort reason)
    unhealthy: str = ""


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
        source: FrameStream,
        treadmill: SafeTreadmill,
        *,
        settings: EngineSettings = DEFAULT_ENGINE_SETTINGS,
        system: str = "system",
        params: ScoringParameters | None = None,
        scorer: Callable[[Sequence[StageResult]], SystemScore],
    ) -> None:
        protocol.validate_for(treadmill.limits.max_kmh, treadmill.limits.accel_mps2)
        self.protocol = protocol
        self.source = source
        self.treadmill = treadmill
        self.settings = settings
        self.system = system
        self.params = params or ScoringParameters()
        #: scores the recorded stages in SCORING, in a worker thread; the daemon's scorer reads
        #: its recording on disk, the one scoring path (a stored score is reproduced from it)
        self.scorer = scorer
        self.machine = SessionStateMachine()
        self.machine.add_listener(self._on_transition)
        self.stages: list[StageResult] = []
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
        #: what the operator's override let pass in the coordinate checks ("" when nothing)
        self._coordinate_override = ""
        self._t0 = time.monotonic()
        #: the lost stream being waited for (policy "repeat"), and the plan's side of it
        self._gap: _StreamGap | None = None
        self._gap_requested = False  # the stage task was cancelled for the gap
        self._gap_back = asyncio.Event()
        self._plan_wake = asyncio.Event()  # READY: confirmed, or the stream was lost
        #: per stage: how often it was started again after a lost stream
        self._repeats: dict[int, int] = {}
        #: every gap that ended, as written into the recording (for the report and tests)
        self.stream_gaps: list[dict[str, Any]] = []
        self._last_frame: Frame | None = None
        #: the skeleton the checks passed with: frames of another cannot be scored with them
        self._skeleton_ref: Skeleton | None = None

    # -- listeners ----------------------------------------------------------------------------

    def add_listener(self, listener: EventListener) -> None:
        self._listeners.append(listener)

    def add_frame_listener(self, listener: FrameListener) -> None:
        """Called with every frame received from CHECKING on, and the stage name while
        recording (else None)."""
        self._frame_listeners.append(listener)

    def _publish(self, kind: EventKind, data: dict[str, Any]) -> None:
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
        self._publish(EventKind.TRANSITION, data)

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
        if self._gap is not None:
            raise TransitionRefused("the mocap stream is lost: confirm once it is back")

        def confirmed() -> None:
            self._confirmed.set()
            self._plan_wake.set()

        self._in_loop(confirmed)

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
        if self._gap is not None:
            raise TransitionRefused("the mocap stream is lost: resume once it is back")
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
            "stream_gap": self._gap_progress(),
        }

    def _gap_progress(self) -> dict[str, Any] | None:
        gap = self._gap
        if gap is None:
            return None
        return {
            "lost_at": gap.lost_at.isoformat(),
            "cause": gap.cause,
            "waited_s": time.monotonic() - gap.found_wall,
            "limit_s": self.settings.stream_gap_limit_s,
            "stage": gap.stage,
            "repeats": self._repeats.get(gap.stage, 0) if gap.stage is not None else 0,
            "max_repeats": self.settings.max_stage_repeats,
            "frames_back": gap.first_frame is not None,
            "unhealthy": gap.unhealthy or None,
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
        self.source.on_note = self._on_source_note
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
        gap = self._gap
        if gap is not None and gap.first_frame is None:  # the recording marks it all the same
            self._publish(EventKind.STREAM_GAP, self._gap_mark(gap))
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
        overridden = f"; {self._coordinate_override}" if self._coordinate_override else ""
        self._skeleton_ref = self.source.skeleton
        m.go(
            S.READY,
            f"checks passed (nominal {self.nominal_rate_hz:g} Hz){overridden}; waiting for confirm",
        )
        await self._await_confirm()
        reason = "operator confirmed: subject on the belt"
        index = 0
        self._attempt = 1
        while index < len(self.protocol.stages):
            self._stage_index = index
            if not (self._pause_requested or self._gap_requested):
                self._stage_task = asyncio.create_task(
                    self._run_stage(index, reason), name=f"session-stage-{index}"
                )
                try:
                    result = await self._stage_task
                except asyncio.CancelledError:
                    current = asyncio.current_task()
                    interrupted = self._pause_requested or self._gap_requested
                    if (current is not None and current.cancelling()) or not interrupted:
                        raise
                else:
                    self.stages.append(result)
                    self._publish(EventKind.STAGE, _stage_data(result))
                    index += 1
                    self._attempt = 1
                    reason = f"stage {result.spec.name} recorded"
                    continue
            if self._gap_requested:
                reason = await self._wait_for_stream(index)
            else:
                reason = await self._pause(index)
            self._attempt += 1
        self._stage_index = None
        m.go(S.RAMP_DOWN, f"all {len(self.stages)} stages recorded")
        await self._ramp_down_and_stop()
        m.go(S.SCORING, await self._until_still())
        score, error = await self._score()
        m.go(S.DONE, "scored" if error is None else f"recorded; scoring failed: {error}")
        return SessionOutcome(S.DONE, m.journal[-1].reason, tuple(self.stages), score, error)

    async def _await_confirm(self) -> None:
        """READY until the operator confirms; a stream lost meanwhile is waited for in
        WAITING (a confirmation given before it no longer counts: confirm again once back)."""
        while True:
            self._plan_wake.clear()
            if self._gap is not None:
                await self._wait_for_stream(None)
                self.machine.go(S.READY, self._back_reason(None) + "; waiting for confirm")
                continue
            if self._confirmed.is_set():
                return
            await self._plan_wake.wait()

    async def _wait_for_stream(self, index: int | None) -> str:
        """WAITING until the watchdog finds the lost stream back and healthy (or aborts). The
        belt is left as it is: running at the stage's speed (the subject walks on, as told),
        or stopped before the first stage; nothing here commands it."""
        gap = self._gap
        self._gap_requested = False
        self._recording = None
        self._counting = False
        self._confirmed.clear()
        if gap is not None:
            self.machine.go(S.WAITING, self._gap_text(gap), index)
            while self._gap is not None:  # lost again before the plan went on: wait again
                await self._gap_back.wait()
        return self._back_reason(index)

    def _back_reason(self, index: int | None) -> str:
        gap = self.stream_gaps[-1] if self.stream_gaps else None
        lost = f"{gap['seconds_lost']:.1f} s" if gap and gap.get("seconds_lost") else "a while"
        back = f"stream back after {lost} and healthy for {self.settings.check_duration_s:g} s"
        if index is None:
            return back
        name = self.protocol.stages[index].name
        return f"{back}: stage {name} again from zero steps (attempt {self._attempt + 1})"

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
        seen: list[Frame] = []

        def keep(frame: Frame, _stage: str | None) -> None:
            seen.append(frame)

        self._frame_listeners.append(keep)
        try:
            start = self.source.health.snapshot()
            while start.last_frame_number is None and time.monotonic() < deadline:
                await asyncio.sleep(0.01)  # the window starts at a frame: rates need two ends
                start = self.source.health.snapshot()
            await asyncio.sleep(max(0.0, deadline - time.monotonic()))
        finally:
            self._frame_listeners.remove(keep)
        end = self.source.health.snapshot()
        window = end.since(start)
        silent_s = end.age_s()
        failures: list[str] = []
        if self.source.skeleton is None:
            failures.append("no skeleton description from the source")
        else:
            failures += self._coordinate_failures(self.source.skeleton, seen)
        if window.frames < 2:
            failures.append(
                f"{window.frames} frame(s) in {self.settings.check_duration_s:g} s: no stream"
            )
        elif silent_s is not None and silent_s > self._check_silence_limit_s():
            # frames from before a stream stopped, delivered at the window's start, are no stream
            failures.append(f"no frame for the last {silent_s:.1f} s of the checks: no stream")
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

    def _check_silence_limit_s(self) -> float:
        """The longest silence at the end of the checks that still counts as a stream: the
        stream-lost limit, or half the check, whichever is shorter."""
        return min(self.settings.stream_lost_s, self.settings.check_duration_s / 2)

    def _coordinate_failures(self, skeleton: Skeleton, frames: list[Frame]) -> list[str]:
        """Axes, units and anatomy of the frames of the check (protocol/sanity.py); the
        operator's override turns the red ones into a journaled note."""
        red = [
            f"{i.label}: {i.detail} ({i.fix})"
            for i in red_items(check_coordinates(skeleton, frames))
        ]
        if red and self.settings.coordinate_override:
            self._coordinate_override = "coordinate checks overridden by the operator: " + (
                "; ".join(red)
            )
            return []
        return red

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
        """To ``target`` at the protocol's acceleration (session time, so wall × time scale);
        SafeTreadmill ramps, never faster than its own limit."""
        accel = self.protocol.ramp.accel_mps2 * self.settings.time_scale
        await self.treadmill.set_speed(target, accel_mps2=accel)

    async def _ramp_down_and_stop(self) -> None:
        """To zero at the protocol's acceleration, then a clean stop."""
        self._target_kmh = 0.0
        status = await self.treadmill.status()
        if status.state is BeltState.RUNNING and not self.treadmill.latched:
            await self._ramp_to(0.0)
        await self.treadmill.stop(success=True)
        self._belt_stopped_by_plan = True

    async def _until_still(self) -> str:
        """Wait (up to STILL_WAIT_S) for a stopped belt to read still: the subject may step
        off once the session says so. Returns what the journal says of it."""
        deadline = time.monotonic() + STILL_WAIT_S
        while True:
            try:
                status = await self.treadmill.status()
            except TreadmillError as exc:  # the stages are recorded: score them all the same
                return f"belt stop commanded; its speed could not be read back ({exc})"
            self._belt_kmh, self._belt_state = status.actual_kmh, status.state.value
            if status.actual_kmh <= STILL_KMH:
                return "belt stopped"
            if time.monotonic() >= deadline:
                return (
                    f"belt stop commanded; it still reads {status.actual_kmh:.2f} km/h "
                    f"after {STILL_WAIT_S:g} s"
                )
            await asyncio.sleep(self.settings.belt_poll_s)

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
            async for batch in self.source.frame_batches():
                now_ns = time.monotonic_ns()
                self._last_frame_wall = now_ns * 1e-9
                self.frames_received += len(batch)
                self._take_batch(batch)
                if now_ns - yielded_ns > PUMP_SLICE_NS:
                    # a backlog must not starve the other tasks (the belt's heartbeat above
                    # all): on a loaded host one batch can take milliseconds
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

    def _take_batch(self, batch: Sequence[Frame]) -> None:
        """A batch to the step counter at once (its work is per batch), then frame by frame
        to the frame listeners (the recorder), whose records must stay in order with the
        marks a step or an abort may write, and to the stage's recording with the steps
        that frame completed."""
        counter = self._counter
        completed: dict[int, list[LiveStep]] = {}
        if self._counting and counter is not None:
            for index, step in counter.push_batch(batch):
                completed.setdefault(index, []).append(step)
        for index, frame in enumerate(batch):
            self._take_frame(frame, completed.get(index, []))

    def _take_frame(self, frame: Frame, steps: list[LiveStep]) -> None:
        rec = self._recording
        if rec is not None and (rec.done.is_set() or self._gap is not None):
            rec = None
        if rec is not None and rec.frames and frame.frame_number <= rec.frames[-1].frame_number:
            self._stream_restarted(rec, frame)  # before the frame is written: marks in order
            rec = None
        gap = self._gap
        if gap is not None and gap.first_frame is None:
            gap.first_frame, gap.first_host_ns = frame.frame_number, frame.host_time_ns
            self._publish(EventKind.STREAM_GAP, self._gap_mark(gap))  # the recorder marks it here
        self._last_frame = frame
        tag = rec.spec.name if rec is not None else None
        for listener in self._frame_listeners:
            try:
                listener(frame, tag)
            except Exception:
                self.listener_errors += 1
                logger.exception("frame listener %r failed", listener)
        if rec is not None:
            self._on_recording_frame(rec, frame, steps)

    def _stream_matters(self) -> bool:
        """Once everything is recorded (scoring), the stream may go."""
        state = self.machine.state
        return not (state is S.SCORING or state.is_terminal)

    def _on_recording_frame(
        self, rec: _StageRecording, frame: Frame, new_steps: list[LiveStep]
    ) -> None:
        assert self.nominal_rate_hz is not None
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
                EventKind.STEP,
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

    def _stream_restarted(self, rec: _StageRecording, frame: Frame) -> None:
        """Frame numbers went back: the mocap server restarted, the stage is cut in two; it is
        repeated from zero once the new stream is healthy (policy "repeat"), or aborted."""
        if rec.step_gap_reported:
            return
        rec.step_gap_reported = True
        cause = (
            f"frame numbers began again at {frame.frame_number} after "
            f"{rec.frames[-1].frame_number}: the mocap server restarted"
        )
        if self.settings.stream_gap == "repeat":
            self._open_gap(cause)
            return
        self.abort(
            f"the mocap stream restarted during stage {rec.spec.name} (frame numbers began "
            f"again at {frame.frame_number} after {rec.frames[-1].frame_number}); "
            "record the session again"
        )

    # -- a lost stream (policy "repeat") ------------------------------------------------------

    def _open_gap(self, cause: str) -> None:
        """The stream is lost: wait for it. In a stage, the stage task ends (the recording of
        this attempt is abandoned) and the plan waits in WAITING; the belt is not touched."""
        state = self.machine.state
        rec = self._recording
        if state is S.RECORDING and rec is not None and rec.done.is_set():
            return  # the stage is complete: the next one finds the gap (next look)
        now = time.monotonic()
        last = self._last_frame
        last_wall = self._last_frame_wall if self._last_frame_wall is not None else now
        lost_at = datetime.now(UTC) - timedelta(seconds=max(0.0, now - last_wall))
        index = self._stage_index if state in STAGE_STATES else None
        interrupts = index is not None and not self._pause_requested
        if interrupts:
            assert index is not None
            used = self._repeats.get(index, 0)
            if used >= self.settings.max_stage_repeats:
                name = self.protocol.stages[index].name
                self.abort(
                    f"stream lost at {_clock(lost_at)} ({cause}) in stage {name}, which was "
                    f"already repeated {used} time(s) after lost streams (limit "
                    f"session.max_stage_repeats = {self.settings.max_stage_repeats}); the belt "
                    "is being stopped: check the mocap system's network and its PC's load, "
                    "then start a new session"
                )
                return
            self._repeats[index] = used + 1
        recording = self._recording is not None and state is S.RECORDING
        gap = _StreamGap(
            found_wall=now,
            lost_at=lost_at,
            cause=cause,
            state=state,
            stage=index,
            attempt=self._attempt if recording else None,
            last_frame=last.frame_number if last is not None else None,
            last_host_ns=last.host_time_ns if last is not None else None,
        )
        self._gap = gap
        self._gap_back.clear()
        self.set_notice("stream", self._gap_text(gap))
        if interrupts:
            self._gap_requested = True
            if self._stage_task is not None and not self._stage_task.done():
                self._stage_task.cancel()
        elif state is S.READY:
            self._plan_wake.set()
        else:  # pausing or paused: no transition tells the journal
            self._publish(EventKind.NOTE, {"text": self._gap_text(gap), "state": state.value})

    def _gap_text(self, gap: _StreamGap) -> str:
        """What the operator is told while the session waits for a lost stream."""
        lost = f"stream lost at {_clock(gap.lost_at)} ({gap.cause})"
        limit = f"waiting up to {self.settings.stream_gap_limit_s:g} s for it to come back"
        if gap.stage is not None:
            stage = self.protocol.stages[gap.stage].name
            kmh = self.treadmill.commanded_kmh
            repeat = self._repeats.get(gap.stage, 0)
            return (
                f"{lost} in stage {stage}; the belt keeps running at {kmh:.2f} km/h (the "
                f"subject walks on); {limit}; the stage will be repeated from zero steps "
                f"(repeat {repeat} of {self.settings.max_stage_repeats})"
            )
        if gap.state is S.READY:
            return f"{lost}; the belt stays stopped; {limit}; confirm again once it is back"
        return f"{lost} while {gap.state.value}; {limit}; resume once it is back"

    def _gap_mark(self, gap: _StreamGap) -> dict[str, Any]:
        """The ``stream_gap`` mark the recorder writes where the stream came back (or at the
        abort, without a first frame): where and how long nothing came."""
        seconds = None
        if gap.first_host_ns is not None and gap.last_host_ns is not None:
            seconds = (gap.first_host_ns - gap.last_host_ns) * 1e-9
        return {
            "stage": gap.stage,
            "stage_name": self.protocol.stages[gap.stage].name if gap.stage is not None else None,
            "attempt": gap.attempt,  # the attempt whose recording it ended (None: not recording)
            "state": gap.state.value,
            "cause": gap.cause,
            "lost_at": gap.lost_at.isoformat(),
            "last_frame": gap.last_frame,
            "last_host_ns": gap.last_host_ns,
            "first_frame": gap.first_frame,
            "first_host_ns": gap.first_host_ns,
            "seconds_lost": seconds,
        }

    def _judge_gap(self, now: float, silent: float) -> bool:
        """Is the lost stream back and healthy (frames at the nominal rate, few drops, one
        numbering, for ``check_duration_s``)? Too long without: abort."""
        gap = self._gap
        assert gap is not None
        if silent > self.settings.stream_lost_s:
            gap.healthy_since = None
        elif gap.healthy_since is None:
            gap.healthy_since = (now, self.source.health.snapshot())
        elif now - gap.healthy_since[0] >= self.settings.check_duration_s:
            latest = self.source.health.snapshot()
            failures = self._stream_back_failures(latest.since(gap.healthy_since[1]))
            if not failures:
                self._close_gap()
                return False
            gap.unhealthy = "; ".join(failures)
            gap.healthy_since = (now, latest)
        waited = now - gap.found_wall
        if waited > self.settings.stream_gap_limit_s:
            self.abort(self._gap_limit_reason(gap))
            return True
        return False

    def _stream_back_failures(self, window: HealthWindow) -> list[str]:
        """Why frames that came back are not (yet) a healthy stream: the rate against the
        session's nominal rate (on the source's clock), drops, a numbering that restarted."""
        failures: list[str] = []
        nominal = self.nominal_rate_hz
        measured = window.session_rate_hz(self.settings.time_scale)
        if window.frames < 2:
            failures.append(f"{window.frames} frame(s) in {self.settings.check_duration_s:g} s")
        elif nominal and abs(measured / nominal - 1.0) > self.settings.rate_tolerance:
            failures.append(
                f"frame rate {measured:.1f} Hz is not within "
                f"{self.settings.rate_tolerance:.0%} of the nominal {nominal:g} Hz"
            )
        if window.restarted:
            failures.append("the frame numbering restarted again")
        elif window.drop_fraction >= self.settings.max_drop_fraction:
            failures.append(
                f"{window.drop_fraction:.1%} of frames dropped "
                f"(limit {self.settings.max_drop_fraction:.0%})"
            )
        return failures

    def _gap_limit_reason(self, gap: _StreamGap) -> str:
        where = (
            f" in stage {self.protocol.stages[gap.stage].name}"
            if gap.stage is not None
            else f" while {gap.state.value}"
        )
        came = (
            f"; frames came back but not as a healthy stream ({gap.unhealthy})"
            if gap.unhealthy
            else ""
        )
        return (
            f"stream lost at {_clock(gap.lost_at)} ({gap.cause}){where} and not back within "
            f"{self.settings.stream_gap_limit_s:g} s (session.stream_gap_limit_s){came}; the "
            "belt is being stopped: check that the mocap software is running and streaming and "
            "the network between it and this PC, then start a new session"
        )

    def _close_gap(self) -> None:
        gap = self._gap
        assert gap is not None
        self._gap = None
        mark = self._gap_mark(gap)
        self.stream_gaps.append(mark)
        self.set_notice("stream", None)
        lost = mark["seconds_lost"]
        logger.warning(
            "stream back and healthy after %s (lost at %s: %s)",
            f"{lost:.2f} s" if lost is not None else "?",
            _clock(gap.lost_at),
            gap.cause,
        )
        if gap.stage is None and gap.state is not S.READY:
            self._publish(
                EventKind.NOTE, {"text": self._back_reason(None), "state": self.machine.state.value}
            )
        self._gap_back.set()

    def _on_source_note(self, text: str) -> None:
        """Something the source learnt on its own (a reconnect, a new protocol version): the
        journal keeps it."""
        self._publish(EventKind.NOTE, {"text": text, "state": self.machine.state.value})

    def _skeleton_changed(self) -> str | None:
        """The source now describes another skeleton than the checks passed with."""
        ref, now = self._skeleton_ref, self.source.skeleton
        if ref is None or now is ref or now is None:
            return None
        if _same_skeleton(ref, now):
            self._skeleton_ref = now  # described again, unchanged: compare by identity again
            return None
        return (
            f"the mocap system now describes another skeleton ({now.n_joints} joints, was "
            f"{ref.n_joints}{'' if now.names != ref.names else '; same names, other offsets'}): "
            "frames of two skeletons cannot be scored together; check the subject's skeleton "
            "in the mocap software, then start a new session"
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
            self._publish(EventKind.QUALITY, data)
            pending = self._quality_pending
            if pending is not None and not self.machine.state.is_terminal:
                self._start_quality(pending)

        future.add_done_callback(done)

    async def _score(self) -> tuple[SystemScore | None, str | None]:
        stages = tuple(self.stages)
        try:
            score = await asyncio.get_running_loop().run_in_executor(None, self.scorer, stages)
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
        stream_watched |= {S.RAMP_DOWN, S.WAITING}
        repeat = self.settings.stream_gap == "repeat"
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
            changed = self._skeleton_changed() if self._stream_matters() else None
            if changed is not None:
                self.abort(changed)
                return
            if state in stream_watched and not stalled:
                last = self._last_frame_wall or started
                silent = now - last
                if self._gap is not None:
                    if self._judge_gap(now, silent):
                        return
                elif silent > self.settings.stream_lost_s:
                    if repeat and state in GAP_TOLERANT:
                        self._open_gap(f"no frame for {silent:.2f} s")
                    elif not (repeat and state is S.RAMP_DOWN):  # all recorded: let it go
                        self.abort(f"stream lost: no frame for {silent:.2f} s")
                        return
                overload = self._host_overload(history, now)
                if overload is not None and state is S.RECORDING and self._gap is None:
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
            self._publish(EventKind.PROGRESS, self.progress())
            ticks += 1
            if ticks % max(1, round(self.settings.progress_hz)) == 0:
                self._publish(EventKind.HEALTH, self.health())


def _clock(at: datetime) -> str:
    """HH:MM:SS UTC, as the operator's journal shows times."""
    return at.astimezone(UTC).strftime("%H:%M:%S UTC")


def _same_skeleton(a: Skeleton, b: Skeleton) -> bool:
    """The same joints, hierarchy and rest offsets (to a millimetre)."""
    if a.names != b.names or tuple(a.parents) != tuple(b.parents):
        return False
    offsets_a, offsets_b = np.asarray(a.offsets), np.asarray(b.offsets)
    return offsets_a.shape == offsets_b.shape and bool(np.allclose(offsets_a, offsets_b, atol=1e-3))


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
