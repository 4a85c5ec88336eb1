"""One measuring session on a station: hardware, engine, recording and database wired together.

The runner writes the session row before anything is acquired, journals every transition as it
happens, keeps the stage rows current, records the raw streams (daemon/recording.py) and, when
the session is done, stores its steps and scores. Once acquisition has begun, every database
write goes through a :class:`~.storage.writer.DatabaseWriter` (a worker thread), so a database
that hangs or goes away can never stall the session's loop, and with it the treadmill's
heartbeat; the recording on disk, stage marks included, never waits for the database.

The terminal command, the HTTP API and the demo all run sessions through it; what they add is
only how the operator is asked and shown.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
import platform
import re
from collections.abc import Callable, Coroutine, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from mocapbench.adapters.capture.framefile import read_frame_file
from mocapbench.adapters.mocap.source import FrameStream, TakeControl
from mocapbench.adapters.treadmill.safety import SafeTreadmill
from mocapbench.motion import SOFTWARE_VERSION, MocapbenchError
from mocapbench.protocol.definition import MeasuringProtocol, load_protocol
from mocapbench.protocol.engine import (
    EventKind,
    SessionEngine,
    SessionEvent,
    SessionOutcome,
    StageResult,
)
from mocapbench.protocol.engine_settings import EngineSettings
from mocapbench.protocol.states import SessionState, Transition
from mocapbench.scoring.params import ScoringParameters
from mocapbench.scoring.pipeline import SystemScore

from .collector import long_lived_heap_frozen
from .hardware import open_mocap_source, open_safe_treadmill
from .recording import RecordingSummary, SessionRecorder, check_free_space
from .session_scores import (
    STAGE_END,
    STAGE_START,
    STAGE_STEPS,
    STREAM_GAP,
    RecordedStage,
    recorded_stages,
    score_recorded,
    store_session_scores,
    usable_stages,
)
from .settings import Settings, SystemSettings
from .storage import Database, MocapSystemInfo, StepRow
from .storage.writer import DatabaseWriter, WriterStatus
from .timing import BELT_START, TIMING_KEY, recording_file_timing

logger = logging.getLogger(__name__)

ENDED = (SessionState.DONE, SessionState.ABORTED)
#: how long the end of a session waits for the vendor to confirm a take command
TAKE_COMMAND_WAIT_S = 15.0
#: how long the end of a session waits for a database that is unreachable to take its rows
#: (a daemon's writer goes on retrying after that; a CLI process says what to run)
END_WRITE_WAIT_S = 30.0


def take_name(session_id: int, stage: str, attempt: int = 1) -> str:
    """The vendor recording of a stage: ``<session>_<stage>`` (``_<attempt>`` from the second
    attempt on), e.g. ``000012_4kmh``; characters other than letters, digits, ``.-`` become
    ``-`` so every vendor accepts it as a file name."""
    slug = re.sub(r"[^A-Za-z0-9.-]+", "-", stage).strip("-") or "stage"
    name = f"{session_id:06d}_{slug}"
    return name if attempt <= 1 else f"{name}_{attempt}"


def take_prompt(source: FrameStream, enabled: bool = True) -> str:
    """What the operator is told about the vendor's own recording of each stage."""
    control = source.take_control
    if not enabled:
        return "vendor takes: off (session.vendor_takes); record each stage yourself"
    if control is None:
        return f"vendor takes: {source.no_take_control}"
    return (
        f"vendor takes: mocapbench names, starts and stops the vendor's recording of each "
        f"stage (<session>_<stage>) with {control.commands}"
    )


#: leaving RECORDING for one of these means the stage's recording is complete
STAGE_COMPLETED_BY = (SessionState.RAMPING, SessionState.RAMP_DOWN)


@dataclass(frozen=True)
class SessionRequest:
    """Who and what a session measures (the CLI flags or the API body)."""

    subject: str
    operator: str
    system: SystemSettings
    protocol: str | Path = "paper"


@dataclass
class SessionReport:
    session_id: int
    state: str
    reason: str
    folder: Path
    score: SystemScore | None = None
    score_error: str | None = None
    recordings: list[RecordingSummary] = field(default_factory=list)
    vendor_takes: list[str] = field(default_factory=list)  # the takes the vendor recorded
    take_errors: list[str] = field(default_factory=list)
    #: set when the database had not taken every row when the session ended
    storage_error: str | None = None
    #: Table 1 (measured) of the frames recording, as stored (docs/timing.md)
    timing: dict[str, Any] | None = None


def system_info(system: SystemSettings) -> MocapSystemInfo:
    return MocapSystemInfo(
        name=system.name,
        vendor=system.vendor,
        model=system.model,
        cameras=system.cameras,
        frame_rate_hz=system.frame_rate_hz,
        post_processing=system.post_processing,
    )


def engine_settings(settings: Settings, nominal_rate_hz: float | None) -> EngineSettings:
    s = settings.session
    return EngineSettings(
        nominal_rate_hz=nominal_rate_hz,
        rate_tolerance=s.rate_tolerance,
        max_drop_fraction=s.max_drop_fraction,
        check_duration_s=s.check_duration_s,
        stream_lost_s=s.stream_lost_s,
        max_step_gap_s=s.max_step_gap_s,
        quality_every_steps=s.quality_every_steps,
        time_scale=s.time_scale,
        coordinate_override=s.coordinate_override,
        stream_gap=s.stream_gap,
        stream_gap_limit_s=s.stream_gap_limit_s,
        max_stage_repeats=s.max_stage_repeats,
    )


class SessionRunner:
    """``report = await SessionRunner(settings, request, database).run(on_engine=ui.attach)``.

    ``on_engine`` is called with the engine before it runs, so a user interface can listen to
    it and call ``confirm``/``pause``/``abort``. ``source`` and ``treadmill`` default to the
    ones the settings name; tests and the demo pass their own (still real) ones.
    """

    def __init__(
        self,
        settings: Settings,
        request: SessionRequest,
        database: Database,
        *,
        source: FrameStream | None = None,
        treadmill: SafeTreadmill | None = None,
        params: ScoringParameters | None = None,
    ) -> None:
        self.settings = settings
        self.request = request
        self.db = database
        self.params = params or ScoringParameters()
        self.protocol: MeasuringProtocol = load_protocol(request.protocol)
        self._source = source
        self._treadmill = treadmill
        self.session_id: int | None = None
        self.engine: SessionEngine | None = None
        self._stage_ids: dict[tuple[int, int], int] = {}
        self._attempts: dict[int, int] = {}
        self._recording: tuple[int, int] | None = None  # (stage index, attempt) recording now
        self._scored: tuple[list[RecordedStage], dict[int, SystemScore | str]] | None = None
        self._recorder: SessionRecorder | None = None
        self._take_control: TakeControl | None = None
        self._take_lock: asyncio.Lock | None = None
        self._take_running = False
        self._take_commands: list[concurrent.futures.Future[None]] = []
        self._loop: asyncio.AbstractEventLoop | None = None
        self._writer: DatabaseWriter | None = None
        self._ended_state: SessionState | None = None
        self.vendor_takes: list[str] = []
        self.take_errors: list[str] = []
        self.take_prompt = ""

    # -- set-up ----------------------------------------------------------------------------

    def _create_session(self) -> int:
        db = self.db
        station = db.ensure_station(self.settings.station.name, platform.node())
        system = db.ensure_mocap_system(system_info(self.request.system))
        subject = db.ensure_subject(self.request.subject)
        return db.create_session(
            station_id=station,
            system_id=system,
            subject_id=subject,
            operator=self.request.operator,
            protocol=self.protocol.as_dict(),
            config=self.settings.model_dump(mode="json"),
            software_version=SOFTWARE_VERSION,
        )

    def create(self) -> int:
        """Write the session row now (state idle) and return its id; ``run`` then uses it.

        The HTTP API hands the id out when a session is created, before it is started."""
        if self.session_id is None:
            self.session_id = self._create_session()
        return self.session_id

    def session_folder(self, session_id: int) -> Path:
        return Path(self.settings.data_dir) / "sessions" / f"{session_id:06d}"

    def _file_meta(self, session_id: int) -> dict[str, Any]:
        """What the frames file carries so that ``salvage`` can rebuild the session from it."""
        return {
            "session_id": session_id,
            "system": self.request.system.name,
            "system_info": self.request.system.model_dump(mode="json"),
            "subject": self.request.subject,
            "operator": self.request.operator,
            "station": self.settings.station.name,
            "protocol": self.protocol.as_dict(),
            "source": self.settings.source.name,
            "software_version": SOFTWARE_VERSION,
            "created": datetime.now(UTC).isoformat(),
            # emulated stations run k times faster: the timing table needs it (docs/timing.md)
            "time_scale": self.settings.session.time_scale,
        }

    # -- the run ---------------------------------------------------------------------------

    async def run(
        self, *, on_engine: Callable[[SessionEngine], None] | None = None
    ) -> SessionReport:
        time_scale = self.settings.session.time_scale
        source = self._source or open_mocap_source(self.settings.source)
        treadmill = self._treadmill or open_safe_treadmill(self.settings.treadmill, time_scale)
        self.protocol.validate_for(
            treadmill.limits.max_kmh, treadmill.limits.accel_mps2 / time_scale
        )
        session_id = self.create()
        folder = self.session_folder(session_id)
        self._refuse_without_space(session_id, folder)
        recorder = self._recorder = SessionRecorder(folder, source, self._file_meta(session_id))
        frames_row = self.db.add_recording(session_id, path=str(recorder.frames_path), format="mcf")
        logger.info("session %d: recording to %s", session_id, folder)
        writer = self._writer = DatabaseWriter(
            self.db, name=f"session-{session_id}-db", on_status=self._on_database_status
        )
        outcome: SessionOutcome | None = None
        failure: str | None = None
        timing: dict[str, Any] | None = None
        self._loop = asyncio.get_running_loop()
        self._take_lock = asyncio.Lock()
        enabled = self.settings.session.vendor_takes
        self._take_control = source.take_control if enabled else None
        self.take_prompt = take_prompt(source, enabled)
        logger.info("session %d: %s", session_id, self.take_prompt)
        try:
            async with treadmill, source:
                nominal = getattr(source, "rate_hz", None) or self.request.system.frame_rate_hz
                engine = self.engine = SessionEngine(
                    self.protocol,
                    source,
                    treadmill,
                    settings=engine_settings(self.settings, nominal),
                    system=self.request.system.name,
                    params=self.params,
                    scorer=self._score_recording,
                )
                engine.machine.add_listener(self._on_transition)
                engine.add_listener(self._on_event)
                engine.add_frame_listener(recorder.on_frame)
                recorder.on_failure = engine.abort  # frames no longer kept: stop at once
                if on_engine is not None:
                    on_engine(engine)
                try:
                    with long_lived_heap_frozen():
                        outcome = await engine.run()
                finally:
                    await self._finish_take_commands()  # while the source is still open
        except MocapbenchError as exc:  # the hardware could not be opened or closed cleanly
            failure = str(exc)
            logger.error("session %d: %s", session_id, exc)
        finally:
            summaries = recorder.close()
            timing = await self._measure_timing(session_id, summaries)
            self._store_recordings(session_id, frames_row, summaries, source, timing)
        if outcome is None:
            reason = failure or "hardware failure"
            at = datetime.now(UTC)

            def hardware_failed(db: Database) -> None:
                db.abort_session(session_id, source=SessionState.IDLE.value, reason=reason, at=at)

            writer.submit("journal the abort", hardware_failed)
            report = SessionReport(
                session_id,
                "aborted",
                failure or "",
                folder,
                recordings=summaries,
                vendor_takes=list(self.vendor_takes),
                take_errors=list(self.take_errors),
                timing=timing,
            )
            await self._finish_writes(report)
            return report
        self._store_steps(session_id, outcome)
        report = SessionReport(
            session_id,
            outcome.state.value,
            outcome.reason,
            folder,
            recordings=summaries,
            vendor_takes=list(self.vendor_takes),
            take_errors=list(self.take_errors),
            timing=timing,
        )
        if outcome.state is SessionState.DONE:
            self._store_scores(session_id, outcome, report)
        await self._finish_writes(report)
        return report

    async def _measure_timing(
        self, session_id: int, summaries: list[RecordingSummary]
    ) -> dict[str, Any] | None:
        """Table 1's timing, from the closed frames file, off the event loop; a table that
        cannot be made is said and left out, never the end of the session's bookkeeping."""
        frames = [s for s in summaries if s.format == "mcf"]
        if not frames:
            return None
        try:
            return await asyncio.to_thread(recording_file_timing, frames[0].path)
        except Exception:  # a bug here must not cost the recording its rows and results
            logger.exception("session %d: Table 1 timing not measured", session_id)
            return None

    def _refuse_without_space(self, session_id: int, folder: Path) -> None:
        """No session on a volume that cannot hold its recording (the row says why)."""
        try:
            check_free_space(folder, self.settings.session.min_free_mb)
        except MocapbenchError as exc:
            self.db.abort_session(session_id, source=SessionState.IDLE.value, reason=str(exc))
            raise

    async def _finish_writes(self, report: SessionReport) -> None:
        """Mark the session ended, last, then wait for the database to take every row; say
        what to do when it does not."""
        writer = self._writer
        assert writer is not None
        ended, session_id = self._ended_state, report.session_id
        if ended is not None:
            writer.submit(
                f"mark the session {ended.value}",
                lambda db: db.set_session_state(session_id, ended.value, ended=True),
            )
        if await asyncio.to_thread(writer.close, END_WRITE_WAIT_S):
            return
        status = writer.status
        report.storage_error = (
            f"{status.message}; the recording in {report.folder} is complete: the rows are "
            f"written when the database answers while this process runs, otherwise run "
            f"`mocapbench salvage {report.folder}` once it is back"
        )
        logger.error("session %d: %s", report.session_id, report.storage_error)

    def _write(self, action: str, apply: Callable[[Database], Any]) -> None:
        """One database write, in order, off the session's loop (see the module docstring)."""
        assert self._writer is not None
        self._writer.submit(action, apply)

    def _on_database_status(self, status: WriterStatus) -> None:
        """From the writer's thread: tell the operator, through the engine's progress."""
        engine, loop = self.engine, self._loop
        notice = None if status.unreachable_since is None else f"{status.message}; results kept"
        if engine is not None and loop is not None and not loop.is_closed():
            loop.call_soon_threadsafe(engine.set_notice, "database", notice)

    # -- database bookkeeping --------------------------------------------------------------

    def _on_transition(self, transition: Transition) -> None:
        assert self.session_id is not None
        session_id = self.session_id
        # the recording first: its stage marks must never depend on the database
        self._track_stage(transition)

        ending = transition.target in ENDED
        if ending:  # the row reads ended once its recordings, steps and scores are written
            self._ended_state = transition.target

        def journal(db: Database) -> None:
            if not ending:
                db.set_session_state(session_id, transition.target.value)
            db.add_journal(
                session_id,
                at=transition.at,
                source=transition.source.value,
                target=transition.target.value,
                reason=transition.reason,
                stage=transition.stage,
            )

        self._write(f"journal {transition.target.value}", journal)

    def _on_event(self, event: SessionEvent) -> None:
        """A stage's scored steps go into the recording, before its end mark: the one
        definition that live scoring, rescore, salvage and reports all read. A lost stream
        is marked where it came back (``stream_gap``); what the engine notes outside its
        transitions (a gap while paused, a source that reconnected) is journaled."""
        if self._recorder is None:
            return
        data = event.data
        if event.kind is EventKind.STREAM_GAP:
            self._recorder.mark(STREAM_GAP, **data)
            return
        if event.kind is EventKind.NOTE:
            self._journal_note(str(data.get("text", "")), str(data.get("state", "")))
            return
        if event.kind is not EventKind.STAGE:
            return
        self._recorder.mark(
            STAGE_STEPS,
            index=data["stage"],
            attempt=data["attempt"],
            steps=data["scored_steps"],
        )

    def _journal_note(self, text: str, state: str) -> None:
        """A journal row that is no transition (source and target the state it came in)."""
        assert self.session_id is not None
        session_id, at = self.session_id, datetime.now(UTC)
        self._write(
            "journal a note",
            lambda db: db.add_journal(
                session_id, at=at, source=state, target=state, reason=text, stage=None
            ),
        )

    def _track_stage(self, transition: Transition) -> None:
        """Stage rows and the frames file's stage marks follow the transitions.

        A transition's ``stage`` is the stage it leads into, so the end of a recording is
        attributed to the stage that was recording, remembered here."""
        recorder = self._recorder
        assert recorder is not None and self.session_id is not None
        if transition.source is SessionState.RECORDING and self._recording is not None:
            index, attempt = self._recording
            self._recording = None
            completed = transition.target in STAGE_COMPLETED_BY
            recorder.mark(STAGE_END, index=index, attempt=attempt, completed=completed)
            self._update_stage(
                (index, attempt),
                ended_at=transition.at,
                state="completed" if completed else "interrupted",
            )
            self._take_command(self._stop_take, transition.target.value)
        if transition.stage is None or not 0 <= transition.stage < len(self.protocol.stages):
            return
        index = transition.stage
        spec = self.protocol.stages[index]
        if transition.target is SessionState.RAMPING and transition.source is SessionState.READY:
            # the belt starts for the first time: what came before is Table 1's static phase
            recorder.mark(BELT_START, stage=index)
        if transition.target is SessionState.RAMPING:
            attempt = self._attempts[index] = self._attempts.get(index, 0) + 1
            key, session_id = (index, attempt), self.session_id

            def add_stage(db: Database) -> None:
                self._stage_ids[key] = db.add_stage(
                    session_id, index, spec.name, spec.speed_kmh, spec.steps, attempt
                )

            self._write(f"add stage {spec.name}", add_stage)
        elif transition.target is SessionState.RECORDING:
            attempt = self._attempts.get(index, 1)
            self._recording = (index, attempt)
            recorder.mark(
                STAGE_START, index=index, name=spec.name, speed_kmh=spec.speed_kmh, attempt=attempt
            )
            self._update_stage((index, attempt), started_at=transition.at, state="recording")
            name = take_name(self.session_id, spec.name, attempt)
            key = (index, attempt)
            self._take_command(lambda: self._start_take(name, key), "recording")

    def _update_stage(self, key: tuple[int, int], **fields: Any) -> None:
        """Update a stage row once the writer has created it (writes run in order)."""

        def update(db: Database) -> None:
            stage_id = self._stage_ids.get(key)
            if stage_id is not None:  # its creation was refused (logged there)
                db.update_stage(stage_id, **fields)

        self._write("update stage", update)

    # -- the vendor's own recording (take control) -----------------------------------------

    def _take_command(self, command: Callable[[], Coroutine[Any, Any, None]], state: str) -> None:
        """Run a take command on the loop, in order (the transition listener is synchronous
        and may be called from another thread); a failure is logged and journaled, never
        more: the vendor's recording is a convenience, the session goes on without it."""
        if self._take_control is None or self._loop is None or self._take_lock is None:
            return
        lock = self._take_lock

        async def run() -> None:
            async with lock:
                try:
                    await command()
                except MocapbenchError as exc:
                    self._take_failed(str(exc), state)
                except Exception as exc:  # a vendor bug must not take the session down
                    logger.exception("session %s: take command failed", self.session_id)
                    self._take_failed(f"{type(exc).__name__}: {exc}", state)

        self._take_commands.append(asyncio.run_coroutine_threadsafe(run(), self._loop))

    def _take_failed(self, message: str, state: str) -> None:
        assert self.session_id is not None
        logger.warning("session %d: vendor take: %s", self.session_id, message)
        self.take_errors.append(message)
        session_id, at = self.session_id, datetime.now(UTC)
        self._write(
            "journal a vendor take",
            lambda db: db.add_journal(
                session_id,
                at=at,
                source=state,
                target=state,
                reason=f"vendor take: {message}",
                stage=None,
            ),
        )

    async def _start_take(self, name: str, stage: tuple[int, int]) -> None:
        assert self._take_control is not None
        await self._take_control.start_take(name)
        self._take_running = True
        self.vendor_takes.append(name)
        self._update_stage(stage, vendor_take=name)
        logger.info("session %s: vendor take %s started", self.session_id, name)

    async def _stop_take(self) -> None:
        assert self._take_control is not None
        if not self._take_running:  # its start failed (journaled then): nothing to stop
            return
        self._take_running = False
        await self._take_control.stop_take()
        logger.info("session %s: vendor take stopped", self.session_id)

    async def _finish_take_commands(self) -> None:
        pending, self._take_commands = self._take_commands, []
        if not pending:
            return
        waiting = [asyncio.wrap_future(f) for f in pending]
        _, late = await asyncio.wait(waiting, timeout=TAKE_COMMAND_WAIT_S)
        for future in late:
            future.cancel()
        if late:
            state = self.engine.machine.state.value if self.engine is not None else "idle"
            self._take_failed(f"{len(late)} take command(s) unanswered at the end", state)

    def _store_recordings(
        self,
        session_id: int,
        frames_row: int,
        summaries: list[RecordingSummary],
        source: FrameStream,
        timing: dict[str, Any] | None = None,
    ) -> None:
        health = source.health.snapshot().as_dict()
        for summary in summaries:

            def finish(db: Database, summary: RecordingSummary = summary) -> None:
                row, kept = frames_row, health
                if summary.format != "mcf":
                    row = db.add_recording(
                        session_id, path=str(summary.path), format=summary.format
                    )
                elif timing is not None:  # Table 1 (measured) lives with the frames file
                    kept = {**health, TIMING_KEY: timing}
                db.finish_recording(
                    row,
                    sha256=summary.sha256,
                    bytes=summary.bytes,
                    frames=summary.frames,
                    health=kept,
                )

            self._write(f"finish recording {summary.path.name}", finish)

    def _store_steps(self, session_id: int, outcome: SessionOutcome) -> None:
        for stage in outcome.stages:
            key = (stage.index, stage.attempt)
            rows = [  # the belt speed measured during each step, as in the stage_steps mark
                StepRow(s.side, s.start_frame, s.stop_frame, s.start_s, s.stop_s, step["belt_kmh"])
                for s, step in zip(stage.steps, stage.scored_steps(), strict=True)
            ]

            def store(
                db: Database,
                key: tuple[int, int] = key,
                stage: StageResult = stage,
                rows: list[StepRow] = rows,
            ) -> None:
                stage_id = self._stage_ids.get(key)
                db.add_steps(session_id, stage_id, rows)
                if stage_id is not None:
                    db.update_stage(
                        stage_id,
                        steps_recorded=len(stage.steps),
                        belt_kmh_mean=stage.belt_kmh_mean,
                        first_frame=stage.first_frame,
                        last_frame=stage.last_frame,
                    )

            self._write(f"store the steps of {stage.spec.name}", store)

    def _score_recording(self, _results: Sequence[StageResult]) -> SystemScore:
        """The engine's SCORING step (in a worker thread): scores from the recording on disk —
        the path ``rescore`` takes — pooled and per stage; the rows are stored by ``run``."""
        assert self._recorder is not None
        content = read_frame_file(self._recorder.frames_path)
        stages = usable_stages(recorded_stages(content), include_cut=False)
        pooled, per_stage = score_recorded(self.request.system.name, stages, self.params)
        self._scored = (stages, per_stage)
        return pooled

    def _store_scores(
        self, session_id: int, outcome: SessionOutcome, report: SessionReport
    ) -> None:
        if outcome.score is None or self._scored is None:
            report.score_error = outcome.score_error or "not scored"
            logger.warning("session %d: not scored: %s", session_id, report.score_error)
            return
        stages, per_stage = self._scored
        score = outcome.score

        def store(db: Database) -> None:
            store_session_scores(
                db, session_id, (score, per_stage), stages, self._stage_ids, "live"
            )

        self._write("store the scores", store)
        report.score = outcome.score
