"""The long-running daemon: settings, database, the source hub, the treadmill, at most one
active session, the event bus and the control lease.

The HTTP app (app.py) is a thin layer over a :class:`StationView`: the :class:`Daemon` itself
(one process, as tests and embedders use it), or, under ``mocapbench serve``, a
:class:`~mocapbench.daemon.api.station_link.RemoteStation` in the HTTP process that relays to
the Daemon in the station process (station_link.py), so no HTTP request runs on the
session's loop or takes its GIL.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from types import TracebackType
from typing import Any

from mocapbench.adapters.mocap.source import MocapSource
from mocapbench.adapters.treadmill.registry import load_profile, open_treadmill
from mocapbench.adapters.treadmill.safety import SafeTreadmill
from mocapbench.motion import SOFTWARE_VERSION, Frame, MocapbenchError
from mocapbench.motion.jsonable import to_jsonable
from mocapbench.protocol.definition import MeasuringProtocol, load_protocol, protocol_names
from mocapbench.protocol.engine import SessionEngine, SessionEvent
from mocapbench.protocol.states import SessionState, TransitionRefused

from ..hardware import _profile_name, open_mocap_source, safety_limits
from ..runner import END_WRITE_WAIT_S, SessionReport, SessionRequest, SessionRunner
from ..salvage import close_orphaned_sessions
from ..settings import Settings
from ..storage import Database, StorageError
from .errors import ApiError, Conflict, NotFound, Unavailable
from .events import EventBus
from .hub import SourceHub
from .security import ControlLease

logger = logging.getLogger(__name__)

SKELETON_HZ = 30.0
#: a belt reading older than this is shown as unknown (the heartbeat reads it every <= 0.5 s)
STATUS_STALE_S = 2.0
ENDED = frozenset({SessionState.DONE.value, SessionState.ABORTED.value})
#: how long a new session waits for an ended one to write its results (the runner waits up to
#: END_WRITE_WAIT_S for the database, then closes the recording)
FINISH_WAIT_S = END_WRITE_WAIT_S + 10.0
IDLE_HEALTH_S = 1.0


@dataclass(frozen=True)
class SessionHandle:
    """A session and its state, as an action answers."""

    id: int
    state: str


class StationView(ABC):
    """What the HTTP app reads and asks of a station; the stored part (database, protocols)
    is read here, the live part comes from :meth:`active_id`, :meth:`live_progress`,
    :meth:`sources` and :meth:`treadmill_status` of the implementation."""

    settings: Settings
    db: Database
    token: str | None
    version: str
    control: ControlLease
    bus: EventBus

    # -- live (the implementation's) ------------------------------------------------------

    @abstractmethod
    def active_id(self) -> int | None:
        """The session being prepared or run, if any."""
        ...

    @abstractmethod
    def live_progress(self, session_id: int) -> dict[str, Any] | None:
        """The engine's progress while ``session_id`` runs, else None."""
        ...

    @abstractmethod
    def sources(self) -> list[dict[str, Any]]: ...

    @abstractmethod
    def treadmill_status(self) -> dict[str, Any]: ...

    @abstractmethod
    async def reset_treadmill(self) -> dict[str, Any]:
        """The operator's reset of a held belt (fault, e-stop, stall, unasked stop)."""

    def ensure_alive(self) -> None:  # noqa: B027 - an in-process station always answers
        """Raise :class:`Unavailable` when the station cannot answer."""

    @abstractmethod
    async def start(self) -> None: ...

    @abstractmethod
    async def stop(self, reason: str = "daemon shutting down") -> None: ...

    @abstractmethod
    async def create_session(
        self, subject: str, operator: str, system: str | None, protocol: str | None
    ) -> SessionHandle: ...

    @abstractmethod
    async def start_session(self, session_id: int) -> SessionHandle: ...

    @abstractmethod
    async def confirm_session(self, session_id: int) -> SessionHandle: ...

    @abstractmethod
    async def pause_session(self, session_id: int) -> SessionHandle: ...

    @abstractmethod
    async def resume_session(self, session_id: int) -> SessionHandle: ...

    @abstractmethod
    async def abort_session(self, session_id: int, reason: str) -> SessionHandle: ...

    # -- stored (shared) ------------------------------------------------------------------

    def protocol_names(self) -> list[str]:
        names = protocol_names()
        configured = self.settings.session.protocol
        return names if configured in names else [*names, configured]

    def protocol(self, name: str) -> MeasuringProtocol:
        if name not in self.protocol_names():
            raise NotFound(f"no protocol {name!r} (known: {', '.join(self.protocol_names())})")
        try:
            return load_protocol(name)
        except MocapbenchError as exc:
            raise ApiError(str(exc), 422) from None

    def stored_detail(self, session_id: int) -> dict[str, Any]:
        """The session as stored (storage.session_detail); reads the database only, so it may
        run in a worker thread."""
        try:
            return self.db.session_detail(session_id)
        except StorageError as exc:
            if str(exc) == f"no session {session_id}":
                raise NotFound(str(exc)) from None
            raise Unavailable(f"database: {exc}") from None

    def with_live(self, detail: dict[str, Any]) -> dict[str, Any]:
        """``active`` and ``live`` (the engine's progress while it runs)."""
        mine = self.active_id() == detail["id"]
        detail["active"] = mine
        detail["live"] = self.live_progress(detail["id"]) if mine else None
        return detail


class HeldTreadmill(SafeTreadmill):
    """The daemon's SafeTreadmill: connected at start and kept connected between sessions.

    A session's ``async with`` does not connect or release it; leaving on an exception stops
    the belt at once. :meth:`close` (at shutdown) ramps a moving belt down and releases it.
    """

    @property
    def connected(self) -> bool:
        return self._connected

    async def __aenter__(self) -> HeldTreadmill:
        if not self._connected:
            await self.connect()
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc is not None:
            logger.error("session left the treadmill on %s: stopping the belt now", exc_type)
            with contextlib.suppress(Exception):
                await self.stop(success=False)


def open_held_treadmill(settings: Settings) -> HeldTreadmill:
    spec = settings.treadmill
    driver = open_treadmill(spec.driver, load_profile(_profile_name(spec)), **spec.connection)
    return HeldTreadmill(driver, safety_limits(spec, settings.session.time_scale))


@dataclass(eq=False)
class ActiveSession:
    """The one session the daemon holds: created (idle), then running, then finished."""

    id: int
    request: SessionRequest
    runner: SessionRunner | None = None
    task: asyncio.Task[None] | None = None
    engine: SessionEngine | None = None
    abort_reason: str | None = None
    report: SessionReport | None = None
    finished: bool = False
    created: float = field(default_factory=time.monotonic)

    @property
    def started(self) -> bool:
        return self.task is not None

    @property
    def state(self) -> str:
        if self.report is not None:
            return self.report.state
        if self.engine is not None:
            return self.engine.machine.state.value
        return "idle"


class Daemon(StationView):
    """``async with Daemon(settings, db, token=...) as daemon: ...`` (or ``start``/``stop``)."""

    def __init__(
        self,
        settings: Settings,
        database: Database,
        *,
        token: str | None = None,
        lease_s: float = 10.0,
        source_opener: Callable[[], MocapSource] | None = None,
        treadmill_opener: Callable[[], HeldTreadmill] | None = None,
        source_retry_s: float = 2.0,
    ) -> None:
        self.settings = settings
        self.db = database
        self.token = token
        self.version = SOFTWARE_VERSION
        self.time_scale = settings.session.time_scale
        self.control = ControlLease(lease_s)
        self.bus = EventBus()
        self.hub = SourceHub(
            settings.source.name,
            source_opener or (lambda: open_mocap_source(settings.source)),
            retry_s=source_retry_s,
        )
        self._treadmill_opener = treadmill_opener or (lambda: open_held_treadmill(settings))
        self.treadmill: HeldTreadmill | None = None
        self.treadmill_error: str | None = None
        self.active: ActiveSession | None = None
        self.last: ActiveSession | None = None
        self.shutting_down: str | None = None
        self._ticker: asyncio.Task[None] | None = None
        self._last_skeleton = 0.0
        self.started_at = datetime.now(UTC)

    # -- lifecycle ------------------------------------------------------------------------

    async def __aenter__(self) -> Daemon:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    async def start(self) -> None:
        """Open the source (the hub retries in the background) and connect the treadmill
        (never starting the belt); a treadmill that cannot be reached is retried per session.
        Sessions a killed station process left running are closed first, with the reason."""
        try:
            await asyncio.to_thread(close_orphaned_sessions, self.db, self.settings.station.name)
        except StorageError as exc:  # the database may be away: sessions still run
            logger.error("could not close the sessions a stopped station left open: %s", exc)
        self.hub.add_listener(self._on_frames)
        self.hub.start()
        with contextlib.suppress(ApiError):
            await self.ensure_treadmill()
        self._ticker = asyncio.create_task(self._tick(), name="daemon-health")

    def begin_shutdown(self, reason: str = "daemon shutting down") -> None:
        """Abort the active session now (the belt stops at once) and end the event streams.

        Safe to call from a signal handler scheduled on the loop; :meth:`stop` finishes."""
        if self.shutting_down is not None:
            return
        self.shutting_down = reason
        logger.warning("%s", reason)
        active = self.active
        if active is not None and not active.finished:
            if active.started:
                self._abort_running(active, reason)
            else:
                self._abort_pending(active, reason)
        self.bus.close()

    async def stop(self, reason: str = "daemon shutting down") -> None:
        """Abort an active session, wait until its recordings are closed and its state is in
        the database, then release the source and the treadmill."""
        self.begin_shutdown(reason)
        active = self.active
        if active is not None and active.task is not None:
            with contextlib.suppress(Exception):
                await asyncio.shield(active.task)
        ticker, self._ticker = self._ticker, None
        if ticker is not None:
            ticker.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await ticker
        await self.hub.stop()
        treadmill, self.treadmill = self.treadmill, None
        if treadmill is not None:
            with contextlib.suppress(Exception):
                await treadmill.close()

    # -- hardware -------------------------------------------------------------------------

    async def ensure_treadmill(self) -> HeldTreadmill:
        """The connected treadmill; connects (again) when it is not, or lost contact."""
        treadmill = self.treadmill
        if treadmill is not None:
            try:
                await treadmill.status()
            except MocapbenchError as exc:
                logger.warning("treadmill: %s; connecting again", exc)
                self.treadmill = None
                with contextlib.suppress(Exception):
                    await treadmill.close()
            else:
                return treadmill
        try:
            treadmill = self._treadmill_opener()
            await treadmill.connect()
        except (MocapbenchError, OSError, TimeoutError) as exc:
            self.treadmill_error = str(exc) or type(exc).__name__
            logger.error("treadmill %s: %s", self.settings.treadmill.driver, self.treadmill_error)
            raise Unavailable(f"treadmill not reachable: {self.treadmill_error}") from None
        self.treadmill, self.treadmill_error = treadmill, None
        return treadmill

    def treadmill_status(self) -> dict[str, Any]:
        """The belt as last read back, never older than it says: a reading older than
        ``STATUS_STALE_S`` (or a device that stopped answering) shows as unknown."""
        treadmill = self.treadmill
        status = treadmill.last_status if treadmill is not None else None
        age = treadmill.status_age_s() if treadmill is not None else None
        lost = treadmill.contact_lost if treadmill is not None else None
        fresh = status is not None and age is not None and age <= STATUS_STALE_S and not lost
        connected = bool(treadmill is not None and treadmill.connected and not lost)
        if status is None or treadmill is None:
            state = "disconnected"
        else:
            state = status.state.value if fresh else "unknown"
        return {
            "driver": self.settings.treadmill.driver,
            "connected": connected,
            "state": state,
            "status_age_s": age,
            "actual_kmh": status.actual_kmh if status is not None and fresh else None,
            "target_kmh": status.target_kmh if status is not None and fresh else None,
            "commanded_kmh": treadmill.commanded_kmh if treadmill is not None else None,
            "watchdog_armed": status.watchdog_armed if status is not None and fresh else None,
            "latched": treadmill.latched if treadmill is not None else None,
            "max_kmh": treadmill.limits.max_kmh if treadmill is not None else None,
            "error": self.treadmill_error or lost,
            "controller": self.control.holder,
        }

    def sources(self) -> list[dict[str, Any]]:
        return [self.hub.status(self.time_scale)]

    # -- live events ----------------------------------------------------------------------

    def _session_id(self) -> int | None:
        active = self.active
        return active.id if active is not None and not active.finished else None

    def _on_frames(self, batch: Sequence[Frame]) -> None:
        frame = batch[-1]
        now = time.monotonic()
        if now - self._last_skeleton < 1.0 / SKELETON_HZ or not self.bus.wants("skeleton"):
            return
        self._last_skeleton = now
        skeleton = self.hub.source.skeleton if self.hub.source is not None else None
        data = {
            "frame": frame.frame_number,
            "joints": [[round(float(v), 4) for v in joint] for joint in frame.position],
            "valid": [bool(v) for v in frame.valid],
            "parents": list(skeleton.parents) if skeleton is not None else [],
        }
        self.bus.publish("skeleton", data, self._session_id())

    async def _tick(self) -> None:
        """Stream health once a second while no session engine publishes its own."""
        while True:
            await asyncio.sleep(IDLE_HEALTH_S)
            active = self.active
            if active is not None and active.engine is not None and not active.finished:
                continue
            status = self.hub.status(self.time_scale)
            self.bus.publish(
                "health",
                {
                    "source": status["name"],
                    "connected": status["connected"],
                    "error": status["error"],
                    **(status["health"] or {}),
                },
                None,
            )

    # -- sessions -------------------------------------------------------------------------

    def session_detail(self, session_id: int) -> dict[str, Any]:
        return self.with_live(self.stored_detail(session_id))

    def _require_active(self, session_id: int) -> ActiveSession:
        active = self.active
        if active is None or active.id != session_id or active.finished:
            detail = self.session_detail(session_id)  # 404 when unknown
            raise Conflict(f"session {session_id} is not active (state {detail['state']})")
        return active

    async def create_session(
        self, subject: str, operator: str, system: str | None, protocol: str | None
    ) -> SessionHandle:
        if self.shutting_down:
            raise Unavailable(f"the daemon is stopping ({self.shutting_down})")
        await self._let_an_ended_session_finish()
        active = self.active
        if active is not None and not active.finished:
            raise Conflict(f"session {active.id} is active ({active.state}); abort it first")
        name = protocol or self.settings.session.protocol
        chosen = self.protocol(name)
        limits = safety_limits(self.settings.treadmill, self.time_scale)
        try:
            chosen.validate_for(limits.max_kmh, limits.accel_mps2 / self.time_scale)
        except MocapbenchError as exc:
            raise ApiError(str(exc), 422) from None
        request = SessionRequest(
            subject=subject,
            operator=operator,
            system=self.settings.system.model_copy(update={"name": system} if system else {}),
            protocol=name,
        )
        try:
            session_id = SessionRunner(self.settings, request, self.db).create()
        except StorageError as exc:
            raise Unavailable(f"database: {exc}") from None
        self.active = ActiveSession(session_id, request)
        self.bus.publish("session", {"id": session_id, "state": "idle", "event": "created"},
                         session_id)  # fmt: skip
        logger.info("session %d created (%s, subject %s)", session_id, request.system.name, subject)
        return _ref(self.active)

    async def start_session(self, session_id: int) -> SessionHandle:
        active = self._require_active(session_id)
        if active.started:
            raise Conflict(f"session {session_id} is already started ({active.state})")
        treadmill = await self.ensure_treadmill()
        runner = SessionRunner(
            self.settings, active.request, self.db, source=self.hub.view(), treadmill=treadmill
        )
        runner.session_id = session_id
        active.runner = runner
        active.task = asyncio.create_task(self._run(active), name=f"session-{session_id}")
        await asyncio.sleep(0)  # the runner opens its recording and enters CHECKING
        self.bus.publish("session", {"id": session_id, "state": active.state, "event": "started"},
                         session_id)  # fmt: skip
        return _ref(active)

    async def _let_an_ended_session_finish(self) -> None:
        """A session whose engine has ended (done or aborted) still closes its recording and
        writes its results; a client that saw the end and asks for the next session waits for
        that instead of getting a 409 naming a session that reads as over."""
        active = self.active
        task = active.task if active is not None else None
        if active is None or task is None or active.finished or active.state not in ENDED:
            return
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(asyncio.shield(task), FINISH_WAIT_S)
        if not active.finished:
            raise Conflict(
                f"session {active.id} has ended ({active.state}) but is still writing its "
                "results; try again in a moment"
            )

    async def _run(self, active: ActiveSession) -> None:
        assert active.runner is not None
        try:
            active.report = await active.runner.run(on_engine=lambda e: self._attach(active, e))
        except Exception as exc:
            logger.exception("session %d failed", active.id)
            reason = f"session failed: {exc}"
            self._mark_aborted(active.id, reason)
            active.report = SessionReport(
                active.id, "aborted", reason, active.runner.session_folder(active.id)
            )
        finally:
            active.finished = True
            self.last = active
            if self.active is active:
                self.active = None
            report = active.report
            self.bus.publish(
                "session",
                {
                    "id": active.id,
                    "state": report.state if report else "aborted",
                    "reason": report.reason if report else "",
                    "scored": bool(report and report.score is not None),
                    "score_error": report.score_error if report else None,
                    "event": "finished",
                },
                active.id,
            )

    def _attach(self, active: ActiveSession, engine: SessionEngine) -> None:
        active.engine = engine

        def forward(event: SessionEvent) -> None:
            self.bus.publish(event.kind, event.data, active.id)

        engine.add_listener(forward)
        if active.abort_reason is not None:
            engine.abort(active.abort_reason)

    def _mark_aborted(self, session_id: int, reason: str) -> None:
        try:
            detail = self.db.session_detail(session_id)
            if detail["state"] in ENDED:
                return
            self.db.abort_session(session_id, source=str(detail["state"]), reason=reason)
        except MocapbenchError:
            logger.exception("session %d: could not record the abort", session_id)

    def _abort_pending(self, active: ActiveSession, reason: str) -> None:
        self._mark_aborted(active.id, reason)
        active.finished = True
        active.report = SessionReport(active.id, "aborted", reason, self.settings.data_dir)
        self.last = active
        if self.active is active:
            self.active = None
        self.bus.publish(
            "session",
            {"id": active.id, "state": "aborted", "reason": reason, "event": "finished"},
            active.id,
        )

    def _abort_running(self, active: ActiveSession, reason: str) -> None:
        if active.abort_reason is None:
            active.abort_reason = reason
        if active.engine is not None:
            active.engine.abort(reason)

    async def abort_session(self, session_id: int, reason: str) -> SessionHandle:
        active = self._require_active(session_id)
        if active.started:
            self._abort_running(active, reason)
        else:
            self._abort_pending(active, reason)
        return _ref(active)

    def _engine(self, session_id: int) -> SessionEngine:
        active = self._require_active(session_id)
        if active.engine is None:
            raise Conflict(f"session {session_id} is {active.state}: not started yet")
        return active.engine

    async def confirm_session(self, session_id: int) -> SessionHandle:
        return self._act(session_id, lambda e: e.confirm())

    async def reset_treadmill(self) -> dict[str, Any]:
        active = self.active
        if active is not None and active.started and not active.finished:
            raise Conflict(f"session {active.id} is running: abort it before a treadmill reset")
        treadmill = await self.ensure_treadmill()
        held = treadmill.latched
        try:
            await treadmill.reset()
        except MocapbenchError as exc:
            raise Conflict(f"treadmill reset refused: {exc}") from None
        logger.warning("treadmill reset by the operator (was held: %s)", held)
        return self.treadmill_status()

    async def pause_session(self, session_id: int) -> SessionHandle:
        return self._act(session_id, lambda e: e.pause())

    async def resume_session(self, session_id: int) -> SessionHandle:
        return self._act(session_id, lambda e: e.resume())

    def _act(self, session_id: int, action: Callable[[SessionEngine], None]) -> SessionHandle:
        engine = self._engine(session_id)
        try:
            action(engine)
        except TransitionRefused as exc:
            raise Conflict(str(exc)) from None
        assert self.active is not None
        return _ref(self.active)

    # -- the live view ----------------------------------------------------------------------

    def active_id(self) -> int | None:
        return self._session_id()

    def live_progress(self, session_id: int) -> dict[str, Any] | None:
        active = self.active
        if active is None or active.id != session_id or active.finished or not active.engine:
            return None
        return active.engine.progress()

    def snapshot(self) -> dict[str, Any]:
        """The live view in one plain-JSON document (what the HTTP process of ``serve`` reads)."""
        active = self.active
        current = None if active is None or active.finished else active
        return dict(
            to_jsonable(
                {
                    "active": None if current is None else _ref(current).__dict__,
                    "live": None if current is None else self.live_progress(current.id),
                    "sources": self.sources(),
                    "treadmill": self.treadmill_status(),
                    "shutting_down": self.shutting_down,
                }
            )
        )


def _ref(active: ActiveSession) -> SessionHandle:
    return SessionHandle(active.id, active.state)
