"""A lost mocap stream under the "repeat" policy (issue 19, "reconnects that lose nothing").

Real parts on loopback (tests/session_testing.py): a NatNet emulator streaming the walker, the
NatNet client, SafeTreadmill over the simulated belt. The stream is really lost: the emulator
stops sending (``playing = False``), or its server is stopped and a new one started on the same
port, numbering its frames anew. Nothing of the engine is replaced.

What must hold: the belt keeps running at the stage's speed while the stream is away and is
never started again by the engine (one start command per session); the interrupted stage is
repeated from zero steps as a new attempt once the stream is back and healthy; a stream that
does not come back in time, or a stage that lost it too often, aborts with the belt stopped
and a reason that says what to do.
"""

from __future__ import annotations

import asyncio
import dataclasses
import time
from collections.abc import Callable

from session_testing import (
    ONE_STAGE,
    RATE,
    SETTINGS,
    Session,
    confirm_when_ready,
    run,
    run_session,
)

from mocapbench.motion import Frame
from mocapbench.protocol.engine import EngineSettings, SessionEvent
from mocapbench.protocol.states import SessionState

S = SessionState
#: frames stop for this long (wall seconds; 4x session time): longer than stream_lost_s
SILENCE_S = 1.6


def gap_settings(**changes: object) -> EngineSettings:
    # the step gap must stay out of the way of the stream gap (its own rule, tested elsewhere)
    base = {**SETTINGS.__dict__, "stream_lost_s": 0.5, "max_step_gap_s": 8.0}
    return EngineSettings(**{**base, "stream_gap_limit_s": 10.0, **changes})


def silence_after_steps(
    steps: int, seconds: float | None
) -> Callable[[Session, SessionEvent], None]:
    """A script: confirm, then once ``steps`` steps were counted, stop the stream for
    ``seconds`` (None: for good)."""

    def script(session: Session, event: SessionEvent) -> None:
        confirm_when_ready(session, event)
        if event.kind == "transition" and event.data["target"] == S.WAITING.value:
            sim = session.sim
            session.notes.setdefault("belt_while_waiting", (sim.belt.running, sim.actual_kmh()))
            session.notes.setdefault("waiting_reason", event.data["reason"])
        if (
            event.kind == "step"
            and event.data["counted"] == steps
            and "silenced" not in session.notes
        ):
            session.emulator.playing = False  # Motive stops streaming
            session.notes["silenced"] = time.monotonic()
            session.notes["last_stop_frame"] = event.data["stop_frame"]
            if seconds is not None:

                def play() -> None:
                    session.emulator.playing = True

                asyncio.get_running_loop().call_later(seconds, play)

    return script


def test_a_stream_lost_mid_stage_repeats_the_stage_from_zero_and_ends_done() -> None:
    """Before: "stream lost: no frame for 0.52 s", aborted, the belt stopped under the
    subject; the session had to be run again from the start."""
    session = run(
        run_session(ONE_STAGE, script=silence_after_steps(3, SILENCE_S), settings=gap_settings())
    )
    outcome = session.outcome
    assert outcome is not None and outcome.state is S.DONE, outcome
    assert session.states() == [
        "checking",
        "ready",
        "ramping",
        "settling",
        "recording",
        "waiting",
        "ramping",
        "settling",
        "recording",
        "ramp_down",
        "scoring",
        "done",
    ]
    # the belt ran on at the stage's speed while the stream was away; started once only
    running, kmh = session.notes["belt_while_waiting"]
    assert running and abs(kmh - 4.0) < 0.2
    assert session.sim.starts == 1 and False not in session.sim.stops
    reason = session.notes["waiting_reason"]
    assert reason.startswith("stream lost at ") and " UTC (no frame for " in reason
    assert "in stage 4kmh; the belt keeps running at 4.00 km/h" in reason
    assert "waiting up to 10 s" in reason and "repeated from zero steps" in reason
    again = [t for t in session.engine.machine.journal if t.target is S.RAMPING][1]
    assert again.source is S.WAITING and again.stage == 0
    assert (
        "stream back after " in again.reason and "again from zero steps (attempt 2)" in again.reason
    )
    # the stage's steps are those of the new attempt only
    (stage,) = outcome.stages
    assert stage.attempt == 2 and len(stage.steps) == 12
    assert stage.steps[0].start_frame > session.notes["last_stop_frame"]
    # the gap as the recording marks it: the last frame before it and the first after it
    (gap,) = session.engine.stream_gaps
    assert gap["stage"] == 0 and gap["attempt"] == 1 and gap["state"] == "recording"
    assert gap["first_frame"] > gap["last_frame"]
    assert gap["seconds_lost"] > 0.5
    marks = [e.data for e in session.events if e.kind == "stream_gap"]
    assert marks == [gap]
    # every frame received reached the frame listeners (the recorder)
    assert sum(session.tagged.values()) == session.engine.frames_received
    assert session.engine.progress()["notices"] == {}  # the notice went with the gap


def test_a_stream_that_does_not_come_back_in_time_aborts_with_the_belt_stopped() -> None:
    settings = gap_settings(stream_gap_limit_s=1.5)
    session = run(run_session(ONE_STAGE, script=silence_after_steps(3, None), settings=settings))
    outcome = session.outcome
    assert outcome is not None and outcome.state is S.ABORTED
    assert session.transitions()[-2:] == [("recording", "waiting"), ("waiting", "aborted")]
    reason = outcome.reason
    assert (
        reason.startswith("stream lost at ") and "in stage 4kmh and not back within 1.5 s" in reason
    )
    assert "(session.stream_gap_limit_s)" in reason
    assert "the belt is being stopped: check that the mocap software is running" in reason
    assert "start a new session" in reason
    took = session.wall_at["aborted"] - session.notes["silenced"]
    assert 0.5 + 1.5 <= took < 0.5 + 1.5 + 2.0  # lost after 0.5 s, then the limit; loaded PC
    assert session.final_status is not None and session.final_status.state.value == "stopped"
    assert session.sim.stops[-1] is False  # the quick stop
    assert session.sim.starts == 1
    # the recording still marks the gap, without a first frame after it
    (mark,) = [e.data for e in session.events if e.kind == "stream_gap"]
    assert mark["first_frame"] is None and mark["last_frame"] is not None


def test_a_stage_that_lost_its_stream_too_often_aborts() -> None:
    session = run(
        run_session(
            ONE_STAGE,
            script=silence_after_steps(3, SILENCE_S),
            settings=gap_settings(max_stage_repeats=0),
        )
    )
    outcome = session.outcome
    assert outcome is not None and outcome.state is S.ABORTED
    assert "already repeated 0 time(s) after lost streams" in outcome.reason
    assert "session.max_stage_repeats = 0" in outcome.reason
    assert session.transitions()[-1] == ("recording", "aborted")
    assert session.sim.starts == 1 and session.sim.stops[-1] is False


def test_the_abort_policy_keeps_the_old_rule() -> None:
    session = run(
        run_session(
            ONE_STAGE,
            script=silence_after_steps(3, SILENCE_S),
            settings=gap_settings(stream_gap="abort"),
        )
    )
    outcome = session.outcome
    assert outcome is not None and outcome.state is S.ABORTED
    assert outcome.reason.startswith("stream lost: no frame for ")
    assert "waiting" not in session.states()


def test_a_belt_that_stops_while_the_stream_is_lost_is_never_started_again() -> None:
    """The safety rule stands in WAITING: a belt found stopped aborts, whatever the stream."""

    def script(session: Session, event: SessionEvent) -> None:
        silence_after_steps(3, SILENCE_S)(session, event)
        if event.kind == "transition" and event.data["target"] == S.WAITING.value:
            session.sim.belt.trip(time.monotonic(), estop=True)  # someone hit the e-stop

    session = run(run_session(ONE_STAGE, script=script, settings=gap_settings()))
    outcome = session.outcome
    assert outcome is not None and outcome.state is S.ABORTED
    assert outcome.reason.startswith("treadmill:") and "estop" in outcome.reason
    assert session.transitions()[-1] == ("waiting", "aborted")
    assert session.sim.starts == 1
    assert session.belt.latched is not None


def test_a_stream_lost_before_the_confirmation_waits_and_asks_for_it_again() -> None:
    """In READY the belt stands still: the session waits for the stream, and a confirmation
    is refused until it is back (and must be given again)."""

    def script(session: Session, event: SessionEvent) -> None:
        if event.kind != "transition":
            return
        target = event.data["target"]
        if target == S.READY.value and "silenced" not in session.notes:
            session.emulator.playing = False
            session.notes["silenced"] = time.monotonic()

            def play() -> None:
                session.emulator.playing = True

            asyncio.get_running_loop().call_later(SILENCE_S, play)
        elif target == S.WAITING.value:
            try:
                session.engine.confirm()
            except Exception as exc:  # TransitionRefused: in waiting, not ready
                session.notes["refused"] = str(exc)
        elif target == S.READY.value:
            session.engine.confirm()

    session = run(run_session(ONE_STAGE, script=script, settings=gap_settings()))
    outcome = session.outcome
    assert outcome is not None and outcome.state is S.DONE, outcome
    assert session.states()[:5] == ["checking", "ready", "waiting", "ready", "ramping"]
    assert "not in waiting" in session.notes["refused"]
    waiting = next(t for t in session.engine.machine.journal if t.target is S.WAITING)
    assert "the belt stays stopped" in waiting.reason and "confirm again" in waiting.reason
    back = session.engine.machine.journal[3]
    assert back.reason.startswith("stream back after ") and back.reason.endswith(
        "waiting for confirm"
    )
    assert session.sim.starts == 1


def renumbered_from(trigger: dict[str, bool]) -> Callable[[Frame], Frame]:
    """A frame fault: once ``trigger["now"]`` is set, the server numbers its frames anew
    from 1 (a Motive that restarted between two frames, faster than the silence limit)."""
    base: dict[str, float] = {}

    def fault(frame: Frame) -> Frame:
        if not trigger.get("now"):
            return frame
        if not base:
            base.update(number=frame.frame_number - 1, time=frame.source_time - 1 / RATE)
        return dataclasses.replace(
            frame,
            frame_number=frame.frame_number - int(base["number"]),
            source_time=frame.source_time - base["time"],
        )

    return fault


def test_a_server_that_restarts_its_numbering_mid_stage_repeats_the_stage() -> None:
    """Before: "the mocap stream restarted during stage 4kmh (frame numbers began again at 1
    after 812); record the session again" — aborted."""
    trigger: dict[str, bool] = {}

    def script(session: Session, event: SessionEvent) -> None:
        confirm_when_ready(session, event)
        if event.kind == "step" and event.data["counted"] == 3:
            trigger["now"] = True

    session = run(
        run_session(
            ONE_STAGE,
            script=script,
            settings=gap_settings(),
            frame_fault=renumbered_from(trigger),
        )
    )
    outcome = session.outcome
    assert outcome is not None and outcome.state is S.DONE, outcome
    assert session.states()[4:7] == ["recording", "waiting", "ramping"]
    waiting = next(t for t in session.engine.machine.journal if t.target is S.WAITING)
    assert "frame numbers began again at 1 after " in waiting.reason
    (gap,) = session.engine.stream_gaps
    assert gap["first_frame"] == 1 and gap["last_frame"] > 100
    (stage,) = outcome.stages
    assert stage.attempt == 2 and len(stage.steps) == 12
    assert session.sim.starts == 1


def test_a_stream_that_comes_back_with_another_skeleton_aborts() -> None:
    """Motive describes the subject anew (another calibration: the same bones, other
    lengths): frames of the two cannot be scored together, so the session ends, saying so."""
    from mocapbench.motion import Skeleton

    def script(session: Session, event: SessionEvent) -> None:
        confirm_when_ready(session, event)
        if event.kind == "step" and event.data["counted"] == 3 and "changed" not in session.notes:
            session.notes["changed"] = True
            old = session.emulator.skeleton
            taller = Skeleton(old.names, old.parents, old.offsets * 1.1)
            session.emulator.set_skeleton(taller, session.emulator.skeleton_name)

    session = run(run_session(ONE_STAGE, script=script, settings=gap_settings()))
    outcome = session.outcome
    assert outcome is not None and outcome.state is S.ABORTED
    assert outcome.reason.startswith("the mocap system now describes another skeleton")
    assert "same names, other offsets" in outcome.reason
    assert "cannot be scored together" in outcome.reason
    assert session.sim.starts == 1 and session.sim.stops[-1] is False


def test_a_stream_lost_while_the_belt_settles_waits_and_starts_the_stage_again() -> None:
    """Before recording: nothing is lost but the wait; the belt runs on, the stage begins
    again (ramp, settle) as attempt 2 once the stream is back."""

    def script(session: Session, event: SessionEvent) -> None:
        confirm_when_ready(session, event)
        if event.kind != "transition":
            return
        if event.data["target"] == S.SETTLING.value and "silenced" not in session.notes:
            session.emulator.playing = False
            session.notes["silenced"] = time.monotonic()

            def play() -> None:
                session.emulator.playing = True

            asyncio.get_running_loop().call_later(SILENCE_S, play)
        elif event.data["target"] == S.WAITING.value:
            session.notes["belt"] = (session.sim.belt.running, session.sim.actual_kmh())

    session = run(run_session(ONE_STAGE, script=script, settings=gap_settings()))
    outcome = session.outcome
    assert outcome is not None and outcome.state is S.DONE, outcome
    assert session.states()[2:7] == ["ramping", "settling", "waiting", "ramping", "settling"]
    running, _ = session.notes["belt"]
    assert running
    (stage,) = outcome.stages
    assert stage.attempt == 2 and len(stage.steps) == 12
    assert session.sim.starts == 1
    (gap,) = session.engine.stream_gaps
    assert gap["state"] == "settling" and gap["attempt"] is None  # nothing was recording
