"""The session engine with real parts: a NatNet emulator on loopback streaming the synthetic
walker, whose speed follows a simulated belt inside SafeTreadmill, all K times faster than the
clock. Bounds on times are generous: they say "within the configured time", not "fast"."""

from __future__ import annotations

import re
import threading
import time
from dataclasses import replace
from typing import Any

import pytest
from session_testing import (
    LIMITS,
    ONE_STAGE,
    SETTINGS,
    K,
    ScorerProbe,
    Session,
    confirm_when_ready,
    run,
    run_session,
)
from treadmill_helpers import max_acceleration_mps2, wait_for

from mocapbench.adapters.mocap.natnet.client import NatNetSource
from mocapbench.adapters.treadmill.contract import BeltState
from mocapbench.adapters.treadmill.safety import SafeTreadmill, SafetyLimits
from mocapbench.adapters.treadmill.sim import SimTreadmill
from mocapbench.motion import Frame, MocapbenchError
from mocapbench.motion.degrade import DegradationProfile
from mocapbench.protocol.definition import (
    MeasuringProtocol,
    ProtocolError,
    RampLimits,
    SettleRule,
    StageSpec,
    load_protocol,
)
from mocapbench.protocol.engine import EngineSettings, SessionEngine, SessionEvent
from mocapbench.protocol.states import SessionState, TransitionRefused

S = SessionState


def assert_safely_stopped(session: Session) -> None:
    """Aborted: the driver was told stop(success=False) and the belt reads stopped."""
    assert session.outcome is not None and session.outcome.state is S.ABORTED
    assert session.engine.machine.state is S.ABORTED
    assert session.engine.machine.journal[-1].target is S.ABORTED
    assert False in session.sim.stops
    assert session.final_status is not None
    assert session.final_status.state is not BeltState.RUNNING


async def belt_comes_to_rest(session: Session) -> None:
    await wait_for(lambda: session.sim.actual_kmh() == 0.0, timeout_s=10.0)


# -- a whole session --------------------------------------------------------------------------


def test_a_short_session_runs_every_stage_at_the_protocol_ramp_and_ends_done_with_scores() -> None:
    samples: list[tuple[float, float]] = []

    def sample(session: Session, event: SessionEvent) -> None:
        confirm_when_ready(session, event)
        if event.kind == "progress":
            samples.append((time.monotonic(), session.sim.actual_kmh()))

    protocol = load_protocol("short")  # ramps at 0.2 m/s²
    often = EngineSettings(**{**SETTINGS.__dict__, "progress_hz": 20.0})
    session = run(run_session(protocol, script=sample, settings=often))
    outcome = session.outcome
    assert outcome is not None and outcome.state is S.DONE, outcome
    assert outcome.score is not None and outcome.score_error is None
    assert session.states() == [
        "checking",
        "ready",
        "ramping",
        "settling",
        "recording",
        "ramping",
        "settling",
        "recording",
        "ramp_down",
        "scoring",
        "done",
    ]
    # every stage: 20 counted steps after 3 warm-up steps, both sides, the belt at its speed
    assert [r.spec.name for r in outcome.stages] == ["4kmh", "6kmh"]
    for result, speed in zip(outcome.stages, (4.0, 6.0), strict=True):
        assert len(result.steps) == 20 and result.attempt == 1
        sides = [s.side for s in result.steps]
        assert 8 <= sides.count("left") <= 12 and 8 <= sides.count("right") <= 12
        assert result.belt_kmh_mean == pytest.approx(speed, abs=0.15)
        assert result.first_frame <= result.steps[0].start_frame
        assert result.steps[-1].stop_frame <= result.last_frame
        assert result.start_s < result.end_s
    assert outcome.stages[0].last_frame < outcome.stages[1].first_frame
    # scored once, in SCORING with the belt stopped, from exactly the recorded stages; the
    # scores of a recording are tested on the stored path (tests/e2e/test_sessions.py)
    [(handed, state, belt_kmh)] = session.scorer.calls
    assert handed == outcome.stages and state == "scoring" and belt_kmh < 0.05
    assert outcome.score is session.scorer.returned
    # transitions were published as they were journaled
    published = [
        (e.data["source"], e.data["target"]) for e in session.events if e.kind == "transition"
    ]
    assert published == session.transitions()
    kinds = {e.kind for e in session.events}
    assert {"progress", "step", "stage", "quality", "health"} <= kinds
    quality = [e.data for e in session.events if e.kind == "quality"]
    assert {q["stage_name"] for q in quality} == {"4kmh", "6kmh"}
    for q in quality:
        if q["available"]:
            assert all(0.5 < v <= 1.0 for v in q["pca_efficiency"].values())
    recording_progress = [
        e.data for e in session.events if e.kind == "progress" and e.data["state"] == "recording"
    ]
    assert recording_progress and max(p["steps_counted"] for p in recording_progress) > 5
    assert recording_progress[-1]["belt"]["target_kmh"] in (4.0, 6.0)
    # the recorder's view: every frame from checking on, tagged with the stage while recording
    assert set(session.tagged) == {None, "4kmh", "6kmh"}
    assert sum(session.tagged.values()) == session.engine.frames_received
    for result in outcome.stages:
        assert session.tagged[result.spec.name] >= result.last_frame - result.first_frame + 1 - 5
    # the ramps follow the protocol's acceleration in session time (SafeTreadmill alone would
    # allow 2 m/s² here); the bound leaves room for a loop stalled on a loaded machine
    worst = max_acceleration_mps2(samples, window_s=1.0) / K
    assert 0.1 < worst <= 0.2 * 1.3
    # the belt: started once after confirm, ramped down and stopped cleanly, never quick-stopped
    assert session.sim.starts == 1
    assert False not in session.sim.stops and session.sim.stops
    assert session.final_status is not None and session.final_status.state is BeltState.STOPPED


def test_a_scorer_that_fails_leaves_the_session_done_with_the_recording_and_the_reason() -> None:
    probe = ScorerProbe()
    probe.error = MocapbenchError("the recording holds no recorded stage to score")
    session = run(run_session(ONE_STAGE, scorer=probe))
    outcome = session.outcome
    assert outcome is not None and outcome.state is S.DONE
    assert outcome.score is None
    assert outcome.score_error == "the recording holds no recorded stage to score"
    assert (
        outcome.reason == "recorded; scoring failed: the recording holds no recorded stage to score"
    )
    assert [len(r.steps) for r in outcome.stages] == [12]
    assert len(probe.calls) == 1


def test_running_quality_is_published_every_few_steps_during_a_stage() -> None:
    stage = StageSpec("4kmh", 4.0, 40, warmup_steps=3, settle=SettleRule(0.15, 2.5))
    protocol = MeasuringProtocol("long", "", (stage,), RampLimits(1.0))
    session = run(run_session(protocol))
    assert session.outcome is not None and session.outcome.state is S.DONE
    quality = [e.data for e in session.events if e.kind == "quality"]
    assert quality and all(q["counted"] % 10 == 0 for q in quality)
    numbers = [q for q in quality if q["available"]]
    assert numbers, quality
    for q in numbers:
        assert set(q["pca_efficiency"]) == {"left", "right"}
        assert all(0.5 < v <= 1.0 for v in q["pca_efficiency"].values())
        assert all(v > 0 for v in q["entropy_bits"].values())
        assert all(n >= 12 for n in q["steps"].values())
    assert session.engine.progress()["quality"] == numbers[-1]


# -- aborts -----------------------------------------------------------------------------------

ABORT_STATES = [
    S.CHECKING,
    S.READY,
    S.RAMPING,
    S.SETTLING,
    S.RECORDING,
    S.PAUSING,
    S.PAUSED,
    S.RAMP_DOWN,
    S.SCORING,
]


@pytest.mark.parametrize("state", ABORT_STATES, ids=[s.value for s in ABORT_STATES])
def test_an_operator_abort_in_every_state_stops_the_belt(state: SessionState) -> None:
    def script(session: Session, event: SessionEvent) -> None:
        if event.kind != "transition":
            return
        target = event.data["target"]
        if target == S.READY and state is not S.READY:
            session.engine.confirm()
        if target == S.RECORDING and state in (S.PAUSING, S.PAUSED):
            session.engine.pause()
        if target == state:
            if state is S.READY:  # from another thread, as a terminal UI would
                threading.Thread(target=session.engine.abort, args=("operator",)).start()
            else:
                session.engine.abort("operator")

    async def scenario() -> Session:
        session = await run_session(ONE_STAGE, script=script)
        await belt_comes_to_rest(session)
        return session

    session = run(scenario())
    assert_safely_stopped(session)
    assert session.outcome is not None and session.outcome.reason == "operator"
    assert session.transitions()[-1] == (state.value, "aborted")
    assert session.engine.machine.journal[-1].reason == "operator"


def test_an_abort_before_the_session_starts_ends_it_from_idle() -> None:
    session = run(run_session(ONE_STAGE, before_run=lambda s: s.engine.abort("changed my mind")))
    assert_safely_stopped(session)
    assert session.transitions() == [("idle", "aborted")]
    assert session.outcome is not None and session.outcome.reason == "changed my mind"
    assert session.sim.starts == 0


def test_a_source_that_goes_silent_mid_stage_aborts_within_stream_lost_s() -> None:
    # a loaded machine can delay frames into a step gap before the silence: this test is about
    # the silence, so the step-gap limit stays out of its way; the "abort" policy (the
    # default "repeat" waits for the stream: tests/protocol/test_engine_stream_gaps.py)
    settings = EngineSettings(
        **{**SETTINGS.__dict__, "stream_lost_s": 0.5, "max_step_gap_s": 8.0, "stream_gap": "abort"}
    )

    def script(session: Session, event: SessionEvent) -> None:
        confirm_when_ready(session, event)
        if event.kind == "step" and event.data["counted"] == 3 and "silenced" not in session.notes:
            session.emulator.playing = False  # Motive stops streaming
            session.notes["silenced"] = time.monotonic()
            session.notes["frames_at_silence"] = session.engine.frames_received

    session = run(run_session(ONE_STAGE, script=script, settings=settings))
    assert_safely_stopped(session)
    assert session.outcome is not None and session.outcome.reason.startswith("stream lost")
    assert session.transitions()[-1] == ("recording", "aborted")
    took = session.wall_at["aborted"] - session.notes["silenced"]
    assert 0.4 < took < 0.5 + 1.5  # the configured 0.5 s, plus polling and a loaded machine
    # nothing received was lost on the way to the recorder
    assert sum(session.tagged.values()) == session.engine.frames_received
    assert session.engine.frames_received >= session.notes["frames_at_silence"]


@pytest.mark.parametrize("estop", [False, True], ids=["fault", "estop"])
def test_a_belt_fault_or_emergency_stop_aborts(estop: bool) -> None:
    def script(session: Session, event: SessionEvent) -> None:
        confirm_when_ready(session, event)
        if event.kind == "step" and event.data["counted"] == 2 and "tripped" not in session.notes:
            session.notes["tripped"] = True
            session.sim.belt.trip(time.monotonic(), estop=estop)

    session = run(run_session(ONE_STAGE, script=script))
    assert_safely_stopped(session)
    reason = session.outcome.reason if session.outcome else ""
    assert reason.startswith("treadmill:") and ("estop" if estop else "fault") in reason
    assert session.belt.latched is not None  # held until an operator reset


def test_steps_stopped_by_a_tripped_belt_are_blamed_on_the_belt() -> None:
    """Frames that arrive in a burst (a loaded host catching up) can show a step gap before the
    watchdog's next belt read: the engine reads the belt before blaming the step detection."""

    def script(session: Session, event: SessionEvent) -> None:
        confirm_when_ready(session, event)
        if event.kind == "step" and event.data["counted"] == 2 and "tripped" not in session.notes:
            session.notes["tripped"] = True
            # the watchdog's next belt read never comes; only the step gap can end the stage
            engine = session.engine
            engine.settings = replace(engine.settings, belt_poll_s=1e6, max_step_gap_s=1.0)
            session.sim.belt.trip(time.monotonic(), estop=True)

    session = run(run_session(ONE_STAGE, script=script))
    assert_safely_stopped(session)
    reason = session.outcome.reason if session.outcome else ""
    assert reason.startswith("treadmill:") and "estop" in reason, reason


def test_lost_contact_with_the_treadmill_aborts() -> None:
    def script(session: Session, event: SessionEvent) -> None:
        confirm_when_ready(session, event)
        if event.kind == "transition" and event.data["target"] == S.SETTLING:
            session.sim.no_answer = True

    session = run(run_session(ONE_STAGE, script=script))
    assert session.outcome is not None and session.outcome.state is S.ABORTED
    assert "treadmill" in session.outcome.reason
    assert "answer" in session.outcome.reason or "stopped answering" in session.outcome.reason
    assert False in session.sim.stops  # the quick stop was sent (the device watchdog is next)


def test_a_subject_whose_steps_cannot_be_detected_aborts_the_stage() -> None:
    settings = EngineSettings(**{**SETTINGS.__dict__, "max_step_gap_s": 2.0})

    def script(session: Session, event: SessionEvent) -> None:
        confirm_when_ready(session, event)
        if event.kind == "step" and event.data["counted"] == 2:
            session.walker.frozen = True  # markers frozen: no toe-off any more

    session = run(run_session(ONE_STAGE, script=script, settings=settings))
    assert_safely_stopped(session)
    assert session.outcome is not None
    assert session.outcome.reason.startswith("step detection failing: no step for 2.")
    # the operator's clue: nothing found, or the step the freeze stretched, rejected
    assert re.search(r"\((no toe-off found|\d+ step\(s\) rejected: .+)\)$", session.outcome.reason)


# -- checks -----------------------------------------------------------------------------------


def test_failed_checks_go_back_to_idle_with_every_reason_and_never_start_the_belt() -> None:
    settings = EngineSettings(**{**SETTINGS.__dict__, "nominal_rate_hz": 100.0})  # stream: 50

    def before(session: Session) -> None:
        session.sim.belt.running = True  # someone left the belt running

    session = run(run_session(ONE_STAGE, settings=settings, before_run=before))
    assert session.transitions() == [
        ("idle", "checking"),
        ("checking", "idle"),
        ("idle", "aborted"),
    ]
    checks = session.engine.machine.journal[1].reason
    assert checks.startswith("checks failed: ")
    rate = r"frame rate (4[5-9]|5[0-5])\.\d Hz is not within 25% of the nominal 100 Hz"
    assert re.search(rate, checks)
    assert "belt is running" in checks
    assert session.outcome is not None and session.outcome.reason == checks
    assert session.sim.starts == 0


def test_a_stream_that_drops_frames_fails_the_checks_at_the_default_limit() -> None:
    lossy = DegradationProfile("lossy", 50.0, drop_rate=0.05)
    settings = EngineSettings(**{**SETTINGS.__dict__, "max_drop_fraction": 0.01})
    session = run(run_session(ONE_STAGE, settings=settings, profile=lossy))
    assert session.transitions()[1] == ("checking", "idle")
    reason = session.engine.machine.journal[1].reason
    assert re.search(r"\d\.\d% of frames dropped \(limit 1%\)", reason), reason
    assert session.sim.starts == 0


def test_a_silent_source_fails_the_checks() -> None:
    session = run(
        run_session(ONE_STAGE, before_run=lambda s: setattr(s.emulator, "playing", False))
    )
    reason = session.engine.machine.journal[1].reason
    assert session.transitions()[1] == ("checking", "idle")
    assert "no stream" in reason
    assert session.sim.starts == 0


# -- pause and resume -------------------------------------------------------------------------


def test_pause_ramps_the_belt_down_and_resume_repeats_the_stage_from_zero_steps() -> None:
    def script(session: Session, event: SessionEvent) -> None:
        confirm_when_ready(session, event)
        engine = session.engine
        if event.kind == "step" and event.data["counted"] == 3 and "paused" not in session.notes:
            session.notes["paused"] = event.data["stop_frame"]
            engine.pause()
        if event.kind == "transition" and event.data["target"] == S.PAUSED:
            session.notes["belt_when_paused"] = (
                session.sim.belt.running,
                session.belt.commanded_kmh,
            )
            engine.resume()

    session = run(run_session(ONE_STAGE, script=script))
    outcome = session.outcome
    assert outcome is not None and outcome.state is S.DONE and outcome.score is not None
    assert session.states() == [
        "checking",
        "ready",
        "ramping",
        "settling",
        "recording",
        "pausing",
        "paused",
        "ramping",
        "settling",
        "recording",
        "ramp_down",
        "scoring",
        "done",
    ]
    assert session.notes["belt_when_paused"] == (False, 0.0)
    (stage,) = outcome.stages
    assert stage.attempt == 2 and len(stage.steps) == 12
    assert stage.steps[0].start_frame > session.notes["paused"]  # steps of attempt 1 dropped
    assert session.sim.starts == 2 and False not in session.sim.stops
    paused = [t for t in session.engine.machine.journal if t.target is S.RAMPING][1]
    assert "again from zero steps" in paused.reason and paused.stage == 0


def test_actions_the_state_does_not_allow_are_refused() -> None:
    refusals: list[str] = []

    def attempt(action: Any) -> None:
        try:
            action()
        except TransitionRefused as exc:
            refusals.append(str(exc))

    def script(session: Session, event: SessionEvent) -> None:
        engine = session.engine
        if event.kind != "transition":
            return
        target = event.data["target"]
        if target == S.CHECKING:
            attempt(engine.confirm)
            attempt(engine.pause)
            attempt(engine.resume)
        if target == S.READY:
            attempt(engine.pause)
            engine.confirm()
            engine.abort("enough")

    async def scenario() -> tuple[Session, list[str]]:
        session = await run_session(ONE_STAGE, script=script)
        before = len(refusals)
        attempt(session.engine.confirm)  # aborted: nothing is allowed any more
        attempt(session.engine.resume)
        session.engine.abort("again")  # an abort after the end changes nothing
        return session, refusals[before:]

    session, after = run(scenario())
    assert len(refusals) == 6 and len(after) == 2
    assert "confirm is only possible in ready, not in checking" in refusals[0]
    assert "pause is only possible while ramping, settling or recording" in refusals[1]
    assert "resume is only possible in paused, not in checking" in refusals[2]
    assert "not in ready" in refusals[3]
    assert session.outcome is not None and session.outcome.reason == "enough"


def test_the_protocol_is_checked_against_the_treadmill_and_an_engine_runs_once() -> None:
    async def scenario() -> None:
        belt = SafeTreadmill(SimTreadmill(), SafetyLimits(max_kmh=5.0))
        with pytest.raises(ProtocolError, match="cap of 5"):
            SessionEngine(load_protocol("paper"), NatNetSource(), belt, scorer=ScorerProbe())
        with pytest.raises(ProtocolError, match="acceleration limit"):
            slow = SafeTreadmill(SimTreadmill(), SafetyLimits(accel_mps2=0.1))
            SessionEngine(load_protocol("paper"), NatNetSource(), slow, scorer=ScorerProbe())
        with pytest.raises(MocapbenchError, match="time_scale must be > 0"):
            EngineSettings(time_scale=0.0)
        session = await run_session(ONE_STAGE, before_run=lambda s: s.engine.abort())
        with pytest.raises(MocapbenchError, match="runs one session"):
            await session.engine.run()

    run(scenario())
    assert LIMITS.max_kmh == 8.0


# -- a belt that stopped under the subject never starts again by itself (issue 14) ------------

TWO_STAGES = MeasuringProtocol(
    "two-stages",
    "8 steps at 4 km/h, then 8 at 6 km/h",
    (
        StageSpec("4kmh", 4.0, 8, warmup_steps=2, settle=SettleRule(0.15, 2.5)),
        StageSpec("6kmh", 6.0, 8, warmup_steps=2, settle=SettleRule(0.15, 2.5)),
    ),
    RampLimits(1.0),
)


def test_an_engine_stalled_between_stages_aborts_and_never_restarts_the_belt() -> None:
    """The issue's defect: the session's loop blocked (a synchronous database call) for longer
    than the drive's watchdog as the first stage ended; the drive stopped the belt. The engine
    must not start it again: it aborts, latched, saying the station stalled."""
    stalled: list[float] = []

    def stall_into_stage_two(session: Session, event: SessionEvent) -> None:
        confirm_when_ready(session, event)
        data = event.data
        into_stage_two = data.get("target") == "ramping" and data.get("stage") == 1
        if event.kind == "transition" and into_stage_two and not stalled:
            stalled.append(session.sim.actual_kmh())
            time.sleep(1.6)  # the sim's watchdog is 1 s

    session = run(run_session(TWO_STAGES, script=stall_into_stage_two))
    assert stalled and stalled[0] > 3.5  # the belt was running at the first stage's speed
    assert session.sim.starts == 1, "the belt was started again after it stopped"
    assert_safely_stopped(session)
    reason = session.outcome.reason if session.outcome else ""
    assert "stalled for 1." in reason and "watchdog" in reason, reason
    assert "recording" not in session.states()[session.states().index("ramping", 3) :]


def test_a_belt_stopped_by_someone_else_between_stages_is_not_restarted() -> None:
    """The drive stopped at its console (or by any cause outside the session) mid-stage."""
    stopped: list[bool] = []

    def stop_at_the_console(session: Session, event: SessionEvent) -> None:
        confirm_when_ready(session, event)
        if event.kind == "step" and event.data["stage"] == 0 and not stopped:
            stopped.append(True)
            session.sim.belt.stop(session.sim._now())

    session = run(run_session(TWO_STAGES, script=stop_at_the_console))
    assert stopped and session.sim.starts == 1
    assert_safely_stopped(session)
    reason = session.outcome.reason if session.outcome else ""
    assert "without a stop command" in reason or "without a command" in reason, reason


# -- coordinate checks --------------------------------------------------------------------------


def in_centimetres(frame: Frame) -> Frame:
    """What a server streaming centimetres sends (the emulator writes what it is given)."""
    return replace(frame, position=frame.position * 100.0)


def test_a_stream_in_centimetres_fails_the_checks_with_the_units_fix() -> None:
    session = run(run_session(ONE_STAGE, frame_fault=in_centimetres))
    assert session.transitions()[1] == ("checking", "idle")
    reason = session.engine.machine.journal[1].reason
    assert "Units:" in reason and "centimetres" in reason and "metres" in reason
    assert session.sim.starts == 0


def test_the_operators_override_lets_the_session_run_and_is_journaled() -> None:
    settings = replace(SETTINGS, coordinate_override=True)
    session = run(run_session(ONE_STAGE, settings=settings, frame_fault=in_centimetres))
    ready = session.engine.machine.journal[1]
    assert (ready.source, ready.target) == (S.CHECKING, S.READY)
    assert "coordinate checks overridden by the operator" in ready.reason
    assert "centimetres" in ready.reason
    assert session.sim.starts >= 1  # the session went on past the checks
