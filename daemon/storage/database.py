"""The station database: sessions, stages, recordings, steps, scores and the journal.

One ``Database`` per process; every method is one short transaction, so the daemon can call it
from the event loop's executor and a CLI can read the same SQLite file while a session runs
(WAL journal). Scores are append-only: each ``add_scores`` is a new score set.
"""

from __future__ import annotations

import json
import logging
import math
import re
import sys
from collections.abc import Collection, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import UTC, datetime
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

from sqlalchemy import (
    Engine,
    create_engine,
    event,
    func,
    insert,
    inspect,
    select,
    text,
)
from sqlalchemy.engine import URL, make_url
from sqlalchemy.exc import (
    ArgumentError,
    DBAPIError,
    DisconnectionError,
    IntegrityError,
    InterfaceError,
    NoSuchModuleError,
    OperationalError,
    SQLAlchemyError,
)
from sqlalchemy.orm import Session, sessionmaker
from sqlalchemy.pool import StaticPool

from mocapbench.motion.errors import MocapbenchError
from mocapbench.protocol.states import SessionState

from .models import (
    RECORDING_FORMATS,
    RECORDING_ORIGINS,
    TABLES,
    JournalEntry,
    MocapSystem,
    Recording,
    ScoreDocument,
    ScoreSet,
    SessionRecord,
    Stage,
    Station,
    Step,
    Subject,
    utc_now,
)
from .models import Score as ScoreModel
from .selection import Condition, compare

if TYPE_CHECKING:
    from alembic.config import Config
    from alembic.script import ScriptDirectory

    from mocapbench.scoring.pipeline import SystemScore

log = logging.getLogger(__name__)
if logging.getLogger("alembic").level == logging.NOTSET:
    # Alembic narrates every plugin and context at INFO; we log the migration ourselves.
    logging.getLogger("alembic").setLevel(logging.WARNING)

SUBJECT_CODE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")
STAGE_FIELDS = frozenset(
    {
        "started_at",
        "ended_at",
        "steps_recorded",
        "state",
        "belt_kmh_mean",
        "first_frame",
        "last_frame",
        "vendor_take",
    }
)
# Headline measures of a SystemScore that become score rows (see rows_from_score).
HEADLINE_MEASURES = (
    "pca_efficiency",
    "entropy_bits",
    "entropy_log2_n",
    "entropy_bins",
    "sparc",
    "ldlj",
)


class StorageError(MocapbenchError):
    """The database cannot be reached, is not at this software's schema, or refused a write."""


class DatabaseUnreachable(StorageError):
    """The server or file did not answer (connection refused or lost, timed out, locked):
    the same write may succeed later."""


@dataclass(frozen=True)
class MocapSystemInfo:
    """A system as the paper's Table 2 describes it."""

    name: str
    vendor: str
    model: str = ""
    cameras: int | None = None
    frame_rate_hz: float | None = None
    post_processing: str = ""


@dataclass(frozen=True)
class StepRow:
    side: str
    start_frame: int
    stop_frame: int
    start_s: float
    stop_s: float
    belt_kmh: float | None
    rejected: str | None = None  # why the step was refused; None = counted


@dataclass(frozen=True)
class ScoreRow:
    measure: str
    side: str | None  # "left" | "right" | "mean" | None (not per side)
    value: float
    stage_id: int | None  # None: the whole session
    parameters: dict[str, Any]
    scorer_version: str
    low: float | None = None  # the measure's bootstrap interval, when it has one
    high: float | None = None


def normalise_url(url: str) -> str:
    """``postgresql://`` and ``postgres://`` mean psycopg 3 (the driver this package installs)."""
    for prefix in ("postgresql://", "postgres://"):
        if url.startswith(prefix):
            return "postgresql+psycopg://" + url[len(prefix) :]
    return url


def safe_url(url: URL | str) -> str:
    """The URL as it may be printed: the password replaced by ***."""
    try:
        parsed = url if isinstance(url, URL) else make_url(url)
    except ArgumentError:
        # Whatever sits between a user's ':' and the last '@' may be a password.
        return re.sub(r"(?<=:)(?!//).*(?=@[^@]*$)", "***", str(url), count=1)
    return parsed.render_as_string(hide_password=True)


def migrations_path() -> Path:
    """The Alembic script directory shipped in the package."""
    return Path(str(resources.files("mocapbench.daemon.storage") / "migrations"))


def _one_line(exc: BaseException, password: str | None) -> str:
    """The driver's own message (not SQLAlchemy's wrapper), first line, password scrubbed."""
    orig = getattr(exc, "orig", None) or exc  # the driver's error, not SQLAlchemy's wrapper
    lines = [line.strip() for line in str(orig).strip().splitlines() if line.strip()]
    message = lines[0] if lines else type(orig).__name__
    if password:
        message = message.replace(password, "***")
    return message


def _is_transient(exc: SQLAlchemyError) -> bool:
    """A fault of the connection, not of the statement: retrying the write can succeed."""
    if isinstance(exc, OperationalError | InterfaceError | DisconnectionError):
        return True
    return isinstance(exc, DBAPIError) and bool(exc.connection_invalidated)


def _finite(value: float | None) -> float | None:
    if value is None:
        return None
    value = float(value)
    return value if math.isfinite(value) else None


class Database:
    """A station database at ``url`` (SQLite file or PostgreSQL)."""

    def __init__(self, engine: Engine) -> None:
        self.engine = engine
        self.url = safe_url(engine.url)
        self._password = engine.url.password
        self._sessions = sessionmaker(engine, expire_on_commit=False)
        self._schema_checked = False

    # -- opening -------------------------------------------------------------------------------

    @classmethod
    def from_url(cls, url: str) -> Database:
        """``sqlite:///path`` (the parent directory is created), ``sqlite://`` (in memory), or
        ``postgresql+psycopg://user@host/db`` (``postgresql://`` works too). Connects once, so a
        wrong URL or an unreachable server is a ``StorageError`` here."""
        try:
            parsed = make_url(normalise_url(url.strip()))
        except ArgumentError:
            raise StorageError(f"storage URL {safe_url(url)!r} is not a database URL") from None
        backend = parsed.get_backend_name()
        kwargs: dict[str, Any] = {}
        if backend == "sqlite":
            kwargs["connect_args"] = {"check_same_thread": False, "timeout": 30}
            if parsed.database in (None, "", ":memory:"):
                kwargs["poolclass"] = StaticPool  # one connection, or every one is a new db
            else:
                path = Path(parsed.database).expanduser()
                parsed = parsed.set(database=str(path))
                try:
                    path.parent.mkdir(parents=True, exist_ok=True)
                except OSError as exc:
                    raise StorageError(f"cannot create {path.parent}: {exc.strerror}") from None
        elif backend == "postgresql":
            if parsed.get_driver_name() != "psycopg":
                raise StorageError(
                    f"storage URL {safe_url(parsed)}: use postgresql+psycopg:// (psycopg 3)"
                )
            kwargs["connect_args"] = {"connect_timeout": 10}
            kwargs["pool_pre_ping"] = True
        else:
            raise StorageError(
                f"storage URL {safe_url(parsed)}: only sqlite:/// and postgresql:// are supported"
            )
        try:
            engine = create_engine(parsed, **kwargs)
        except NoSuchModuleError:
            raise StorageError(f"storage URL {safe_url(parsed)}: unknown database driver") from None
        except ImportError as exc:
            hint = " (pip install 'mocapbench[postgres]')" if backend == "postgresql" else ""
            raise StorageError(f"database driver missing: {exc.name}{hint}") from None
        if backend == "sqlite":
            event.listen(engine, "connect", _sqlite_on_connect)
        db = cls(engine)
        try:
            with engine.connect() as connection:
                connection.execute(text("SELECT 1"))
        except SQLAlchemyError as exc:
            engine.dispose()
            raise StorageError(f"cannot open {db.url}: {_one_line(exc, db._password)}") from None
        return db

    def close(self) -> None:
        self.engine.dispose()

    def __enter__(self) -> Database:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- schema ----------------------------------------------------------------------------------

    def alembic_config(self) -> Config:
        """Alembic's configuration for the shipped migrations (no alembic.ini); set
        ``attributes["connection"]`` to run a command on this database."""
        from alembic.config import Config

        # Alembic's default stdout is bound when alembic is first imported; pass today's.
        config = Config(stdout=sys.stdout)
        config.set_main_option("script_location", str(migrations_path()).replace("%", "%%"))
        return config

    def _script(self) -> ScriptDirectory:
        from alembic.script import ScriptDirectory

        return ScriptDirectory.from_config(self.alembic_config())

    def head_revision(self) -> str:
        head = self._script().get_current_head()
        assert head is not None, "the package ships no migration"
        return head

    def current_revision(self) -> str | None:
        """The revision the database is at (None: never migrated)."""
        from alembic.migration import MigrationContext

        with self._guard("read the schema revision"), self.engine.connect() as connection:
            return MigrationContext.configure(connection).get_current_revision()

    def _check_known(self, current: str | None) -> None:
        if current is None:
            return
        known = {script.revision for script in self._script().walk_revisions()}
        if current not in known:
            raise StorageError(
                f"database {self.url} is at schema revision {current}, newer than this "
                f"software knows (head {self.head_revision()}): upgrade mocapbench"
            )

    def upgrade(self) -> None:
        """Migrate the schema to this software's head revision (idempotent)."""
        current = self.current_revision()
        self._check_known(current)
        self._migrate("upgrade", "head")
        self._schema_checked = True
        head = self.head_revision()
        if current != head:
            log.info("database %s migrated from %s to revision %s", self.url, current, head)

    def downgrade(self, revision: str) -> None:
        """Migrate the schema down to ``revision`` (``base``: empty), keeping what the
        revisions in between keep."""
        self._migrate("downgrade", revision)
        self._schema_checked = False

    def _migrate(self, direction: str, revision: str) -> None:
        from alembic import command

        config = self.alembic_config()
        with self._guard("migrate"), self.engine.connect() as connection:
            if self.engine.dialect.name == "sqlite":
                # Batch mode rebuilds tables; SQLite's FK enforcement would cascade the drop.
                connection.exec_driver_sql("PRAGMA foreign_keys=OFF")
            config.attributes["connection"] = connection
            getattr(command, direction)(config, revision)
            connection.commit()
            if self.engine.dialect.name == "sqlite":
                connection.exec_driver_sql("PRAGMA foreign_keys=ON")

    def status(self) -> dict[str, Any]:
        """Current and head revision, the URL without its password, and the rows per table."""
        current = self.current_revision()
        head = self.head_revision()
        counts: dict[str, int] = {}
        if current == head:
            with self._guard("count rows"), self._sessions() as session:
                for model in TABLES:
                    counts[model.__tablename__] = (
                        session.scalar(select(func.count()).select_from(model)) or 0
                    )
        return {
            "url": self.url,
            "dialect": self.engine.dialect.name,
            "current_revision": current,
            "head_revision": head,
            "up_to_date": current == head,
            "newer_than_software": current is not None
            and current not in {s.revision for s in self._script().walk_revisions()},
            "counts": counts,
        }

    def _require_schema(self) -> None:
        if self._schema_checked:
            return
        current = self.current_revision()
        self._check_known(current)
        head = self.head_revision()
        if current != head:
            state = "empty" if current is None else f"at revision {current}"
            raise StorageError(
                f"database {self.url} is {state}, this software needs {head}: "
                "run `mocapbench db upgrade`"
            )
        self._schema_checked = True

    @contextmanager
    def _guard(self, action: str) -> Iterator[None]:
        try:
            yield
        except StorageError:
            raise
        except SQLAlchemyError as exc:
            kind = DatabaseUnreachable if _is_transient(exc) else StorageError
            raise kind(f"cannot {action} in {self.url}: {_one_line(exc, self._password)}") from None

    @contextmanager
    def _write(self, action: str) -> Iterator[Session]:
        self._require_schema()
        with self._guard(action), self._sessions() as session, session.begin():
            yield session

    @contextmanager
    def _read(self, action: str) -> Iterator[Session]:
        self._require_schema()
        with self._guard(action), self._sessions() as session:
            yield session

    # -- reference rows --------------------------------------------------------------------------

    def ensure_station(self, name: str, hostname: str | None = None) -> int:
        """The station's id, created on first use (a new hostname is recorded)."""
        if not name.strip():
            raise StorageError("a station needs a name")
        with self._write("record the station") as session:
            row = session.scalar(select(Station).where(Station.name == name))
            if row is None:
                row = Station(name=name, hostname=hostname)
                session.add(row)
                session.flush()
            elif hostname is not None and row.hostname != hostname:
                row.hostname = hostname
            return row.id

    def ensure_mocap_system(self, info: MocapSystemInfo) -> int:
        """The system's id by name; its Table 2 fields are updated to ``info``."""
        if not info.name.strip():
            raise StorageError("a mocap system needs a name")
        with self._write("record the mocap system") as session:
            row = session.scalar(select(MocapSystem).where(MocapSystem.name == info.name))
            if row is None:
                row = MocapSystem(name=info.name)
                session.add(row)
            row.vendor = info.vendor
            row.model = info.model
            row.cameras = info.cameras
            row.frame_rate_hz = info.frame_rate_hz
            row.post_processing = info.post_processing
            session.flush()
            return row.id

    def ensure_subject(self, code: str) -> int:
        """The subject's id by pseudonymous code (letters, digits, ``._-``, up to 64)."""
        if not SUBJECT_CODE.fullmatch(code):
            raise StorageError(
                f"subject code {code!r}: use a pseudonymous code of letters, digits, '.', '_' "
                "or '-' (no names, no spaces, at most 64 characters)"
            )
        with self._write("record the subject") as session:
            row = session.scalar(select(Subject).where(Subject.code == code))
            if row is None:
                row = Subject(code=code)
                session.add(row)
                session.flush()
            return row.id

    # -- a session as it runs --------------------------------------------------------------------

    def create_session(
        self,
        *,
        station_id: int,
        system_id: int,
        subject_id: int,
        operator: str,
        protocol: dict[str, Any],
        config: dict[str, Any],
        software_version: str,
    ) -> int:
        """A new session in state ``idle``, written before acquisition starts."""
        with self._write("create the session") as session:
            for model, key in (
                (Station, station_id),
                (MocapSystem, system_id),
                (Subject, subject_id),
            ):
                if session.get(model, key) is None:
                    raise StorageError(f"no {model.__tablename__} with id {key}")
            row = SessionRecord(
                station_id=station_id,
                system_id=system_id,
                subject_id=subject_id,
                operator=operator,
                protocol_name=str(protocol.get("name", "")),
                protocol=dict(protocol),
                config=dict(config),
                software_version=software_version,
                state="idle",
            )
            session.add(row)
            session.flush()
            return row.id

    def _session_row(self, session: Session, session_id: int) -> SessionRecord:
        row = session.get(SessionRecord, session_id)
        if row is None:
            raise StorageError(f"no session {session_id}")
        return row

    def set_session_state(self, session_id: int, state: str, *, ended: bool = False) -> None:
        """The session's state now; the first state past ``idle`` stamps ``started_at``,
        ``ended=True`` stamps ``ended_at``."""
        if not state:
            raise StorageError("a session state cannot be empty")
        with self._write("update the session") as session:
            row = self._session_row(session, session_id)
            row.state = state
            now = utc_now()
            if row.started_at is None and state != "idle":
                row.started_at = now
            if ended:
                row.ended_at = now

    def add_stage(
        self,
        session_id: int,
        index: int,
        name: str,
        speed_kmh: float,
        steps_target: int,
        attempt: int = 1,
    ) -> int:
        """One attempt at stage ``index`` (a repeated stage after a pause is ``attempt`` + 1)."""
        with self._write("add the stage") as session:
            self._session_row(session, session_id)
            clash = session.scalar(
                select(Stage.id).where(
                    Stage.session_id == session_id, Stage.index == index, Stage.attempt == attempt
                )
            )
            if clash is not None:
                raise StorageError(
                    f"session {session_id} already has stage {index} attempt {attempt}"
                )
            row = Stage(
                session_id=session_id,
                index=index,
                name=name,
                speed_kmh=float(speed_kmh),
                steps_target=steps_target,
                attempt=attempt,
                state="pending",
                steps_recorded=0,
            )
            session.add(row)
            session.flush()
            return row.id

    def update_stage(self, stage_id: int, **fields: Any) -> None:
        """Set some of: started_at, ended_at, steps_recorded, state, belt_kmh_mean,
        first_frame, last_frame, vendor_take."""
        unknown = set(fields) - STAGE_FIELDS
        if unknown:
            raise StorageError(
                f"update_stage: unknown field(s) {', '.join(sorted(unknown))} "
                f"(known: {', '.join(sorted(STAGE_FIELDS))})"
            )
        with self._write("update the stage") as session:
            row = session.get(Stage, stage_id)
            if row is None:
                raise StorageError(f"no stage {stage_id}")
            for key, value in fields.items():
                if key == "belt_kmh_mean":
                    value = _finite(value)
                setattr(row, key, value)

    def add_recording(
        self,
        session_id: int,
        *,
        path: str,
        format: str,
        stage_id: int | None = None,
        origin: str = "live",
        post_processing: Mapping[str, Any] | None = None,
    ) -> int:
        """A recording file as it is opened (finished later with its hash and size).
        ``origin`` post-processed: a vendor export, with its ``post_processing`` record."""
        if format not in RECORDING_FORMATS:
            raise StorageError(
                f"recording format {format!r}: expected one of {', '.join(RECORDING_FORMATS)}"
            )
        if origin not in RECORDING_ORIGINS:
            raise StorageError(
                f"recording origin {origin!r}: expected one of {', '.join(RECORDING_ORIGINS)}"
            )
        with self._write("add the recording") as session:
            self._session_row(session, session_id)
            self._check_stage(session, session_id, stage_id)
            row = Recording(
                session_id=session_id,
                stage_id=stage_id,
                path=path,
                format=format,
                origin=origin,
                post_processing=dict(post_processing) if post_processing is not None else None,
            )
            session.add(row)
            session.flush()
            return row.id

    def finish_recording(
        self, recording_id: int, *, sha256: str, bytes: int, frames: int, health: dict[str, Any]
    ) -> None:
        if not re.fullmatch(r"[0-9a-f]{64}", sha256):
            raise StorageError(f"sha256 {sha256!r}: expected 64 lowercase hex digits")
        with self._write("finish the recording") as session:
            row = session.get(Recording, recording_id)
            if row is None:
                raise StorageError(f"no recording {recording_id}")
            row.sha256 = sha256
            row.bytes = bytes
            row.frames = frames
            row.health = dict(health)
            row.finished_at = utc_now()

    @staticmethod
    def _check_stage(session: Session, session_id: int, stage_id: int | None) -> None:
        if stage_id is None:
            return
        stage = session.get(Stage, stage_id)
        if stage is None or stage.session_id != session_id:
            raise StorageError(f"stage {stage_id} is not a stage of session {session_id}")

    def add_steps(self, session_id: int, stage_id: int | None, steps: Sequence[StepRow]) -> None:
        """Steps of a stage (or of no stage), counted or rejected, in one insert."""
        if not steps:
            return
        with self._write("add steps") as session:
            self._session_row(session, session_id)
            self._check_stage(session, session_id, stage_id)
            session.execute(
                insert(Step),
                [
                    {
                        "session_id": session_id,
                        "stage_id": stage_id,
                        "side": step.side,
                        "start_frame": int(step.start_frame),
                        "stop_frame": int(step.stop_frame),
                        "start_s": float(step.start_s),
                        "stop_s": float(step.stop_s),
                        "belt_kmh": _finite(step.belt_kmh),
                        "rejected": step.rejected,
                    }
                    for step in steps
                ],
            )

    def add_scores(
        self,
        session_id: int,
        rows: Sequence[ScoreRow],
        *,
        origin: str = "live",
        parameters: Mapping[str, Any] | None = None,
        document: Mapping[str, Any] | None = None,
    ) -> int:
        """A new score set of ``rows``; returns its id. Never overwrites: scoring again (a
        rescore, other parameters) is another set beside the first. The set's ``parameters``
        default to the rows' when they all share them. Non-finite values are stored as NULL.
        ``document``: the scorer's result document (JSON-ready), kept beside the set for
        reports (``score_document``)."""
        with self._write("add scores") as session:
            return self._insert_score_set(session, session_id, rows, origin, parameters, document)

    def add_scores_once(
        self,
        session_id: int,
        rows: Sequence[ScoreRow],
        *,
        origin: str,
        params_hash: str,
        parameters: Mapping[str, Any] | None = None,
        document: Mapping[str, Any] | None = None,
    ) -> tuple[int, bool]:
        """The score set of identity (session, ``origin``, ``params_hash``), added unless one
        is stored already: (its id, whether this call added it). Two writers racing (a cluster
        running a task again after a lost worker) end with one set: the loser's insert breaks
        the unique index, rolls back whole, and it returns the winner's set."""
        if not re.fullmatch(r"[0-9a-f]{64}", params_hash):
            raise StorageError(f"params_hash {params_hash!r}: expected 64 lowercase hex digits")
        existing = self.find_score_set(session_id, origin=origin, params_hash=params_hash)
        if existing is not None:
            return existing, False
        try:
            with self._write("add scores") as session:
                set_id = self._insert_score_set(
                    session, session_id, rows, origin, parameters, document, params_hash
                )
                return set_id, True
        except StorageError as exc:
            if not isinstance(exc.__context__, IntegrityError):
                raise
        existing = self.find_score_set(session_id, origin=origin, params_hash=params_hash)
        if existing is None:  # the constraint broke for another reason (e.g. no such stage)
            raise StorageError(
                f"cannot add scores in {self.url}: the insert of session {session_id}'s "
                f"{origin} set was refused and no such set is stored"
            )
        return existing, False

    def find_score_set(self, session_id: int, *, origin: str, params_hash: str) -> int | None:
        """The id of the session's score set of that origin and parameters hash, or None."""
        with self._read("find the score set") as session:
            return session.scalar(
                select(ScoreSet.id).where(
                    ScoreSet.session_id == session_id,
                    ScoreSet.origin == origin,
                    ScoreSet.params_hash == params_hash,
                )
            )

    def identified_score_sets(
        self, session_ids: Sequence[int], *, origin: str
    ) -> dict[tuple[int, str], int]:
        """(session id, params hash) -> score set id, of every set of ``origin`` with a hash
        among those sessions: what a sweep has already stored."""
        out: dict[tuple[int, str], int] = {}
        with self._read("read the score sets") as session:
            for chunk in _chunks(list(session_ids), 500):
                for set_id, session_id, params_hash in session.execute(
                    select(ScoreSet.id, ScoreSet.session_id, ScoreSet.params_hash).where(
                        ScoreSet.session_id.in_(chunk),
                        ScoreSet.origin == origin,
                        ScoreSet.params_hash.is_not(None),
                    )
                ):
                    out[(int(session_id), str(params_hash))] = int(set_id)
        return out

    def session_values(
        self, score_set_ids: Sequence[int], measures: Collection[str], *, side: str = "mean"
    ) -> dict[int, dict[str, float | None]]:
        """Per score set: the whole session's (no stage) value of each of ``measures`` on
        ``side``; a measure the set lacks is left out, a non-finite one is None."""
        out: dict[int, dict[str, float | None]] = {int(i): {} for i in score_set_ids}
        with self._read("read the scores") as session:
            for chunk in _chunks(list(out), 500):
                for set_id, measure, value in session.execute(
                    select(ScoreModel.score_set_id, ScoreModel.measure, ScoreModel.value).where(
                        ScoreModel.score_set_id.in_(chunk),
                        ScoreModel.stage_id.is_(None),
                        ScoreModel.side == side,
                        ScoreModel.measure.in_(list(measures)),
                    )
                ):
                    out[int(set_id)][str(measure)] = value
        return out

    def _insert_score_set(
        self,
        session: Session,
        session_id: int,
        rows: Sequence[ScoreRow],
        origin: str,
        parameters: Mapping[str, Any] | None,
        document: Mapping[str, Any] | None,
        params_hash: str | None = None,
    ) -> int:
        if not origin:
            raise StorageError("a score set needs an origin (live, rescore, salvage, ...)")
        if parameters is None:
            distinct = {repr(sorted(row.parameters.items())) for row in rows}
            parameters = rows[0].parameters if rows and len(distinct) == 1 else {}
        self._session_row(session, session_id)
        for stage_id in {row.stage_id for row in rows}:
            self._check_stage(session, session_id, stage_id)
        score_set = ScoreSet(
            session_id=session_id,
            origin=origin,
            parameters=dict(parameters),
            params_hash=params_hash,
        )
        session.add(score_set)
        session.flush()
        if document is not None:
            session.add(_document_row(score_set.id, document))
        if rows:
            session.execute(
                insert(ScoreModel),
                [
                    {
                        "score_set_id": score_set.id,
                        "measure": row.measure,
                        "side": row.side,
                        "value": _finite(row.value),
                        "low": _finite(row.low),
                        "high": _finite(row.high),
                        "stage_id": row.stage_id,
                        "parameters": dict(row.parameters),
                        "scorer_version": row.scorer_version,
                        "origin": origin,
                        "created_at": score_set.created_at,
                    }
                    for row in rows
                ],
            )
        return score_set.id

    def add_journal(
        self,
        session_id: int,
        *,
        at: datetime,
        source: str,
        target: str,
        reason: str,
        stage: int | None,
    ) -> None:
        """One state transition (``at`` must be timezone-aware)."""
        if at.tzinfo is None or at.utcoffset() is None:
            raise StorageError(f"journal time {at.isoformat()} has no timezone")
        with self._write("journal the transition") as session:
            self._session_row(session, session_id)
            session.add(
                JournalEntry(
                    session_id=session_id,
                    at=at,
                    source=source,
                    target=target,
                    reason=reason,
                    stage=stage,
                )
            )

    def abort_session(
        self,
        session_id: int,
        *,
        source: str,
        reason: str,
        at: datetime | None = None,
        stage: int | None = None,
    ) -> None:
        """End the session ``aborted`` from state ``source``, with the journal line that says
        why, in one transaction (a reader never sees the one without the other). The one way
        every path that aborts outside the engine's own journal writes it."""
        at = at or datetime.now(UTC)
        if at.tzinfo is None or at.utcoffset() is None:
            raise StorageError(f"journal time {at.isoformat()} has no timezone")
        with self._write("record the abort") as session:
            row = self._session_row(session, session_id)
            session.add(
                JournalEntry(
                    session_id=session_id,
                    at=at,
                    source=source,
                    target=SessionState.ABORTED.value,
                    reason=reason,
                    stage=stage,
                )
            )
            row.state = SessionState.ABORTED.value
            now = utc_now()
            if row.started_at is None:
                row.started_at = now
            row.ended_at = now

    # -- reading ---------------------------------------------------------------------------------

    def score_document(self, score_set_id: int) -> dict[str, Any] | None:
        """The stored result document of a score set; None for a set scored before documents
        were stored. An unknown set is an error."""
        with self._read("read the score document") as session:
            if session.get(ScoreSet, score_set_id) is None:
                raise StorageError(f"no score set {score_set_id}")
            row = session.get(ScoreDocument, score_set_id)
            return None if row is None else dict(row.document)

    @staticmethod
    def _summary(row: SessionRecord) -> dict[str, Any]:
        return {
            "id": row.id,
            "state": row.state,
            "station": row.station.name,
            "system": row.system.name,
            "subject": row.subject.code,
            "operator": row.operator,
            "protocol_name": row.protocol_name,
            "software_version": row.software_version,
            "created_at": row.created_at,
            "started_at": row.started_at,
            "ended_at": row.ended_at,
        }

    def list_sessions(
        self, *, system: str | None = None, subject: str | None = None, state: str | None = None
    ) -> list[dict[str, Any]]:
        """Session summaries, oldest first, filtered by system name, subject code, state."""
        query = (
            select(SessionRecord)
            .join(SessionRecord.system)
            .join(SessionRecord.subject)
            .order_by(SessionRecord.id)
        )
        if system is not None:
            query = query.where(MocapSystem.name == system)
        if subject is not None:
            query = query.where(Subject.code == subject)
        if state is not None:
            query = query.where(SessionRecord.state == state)
        with self._read("list sessions") as session:
            return [self._summary(row) for row in session.scalars(query)]

    def select_sessions(self, conditions: Sequence[Condition]) -> list[dict[str, Any]]:
        """Summaries (oldest first) of the sessions meeting every condition (``selection.py``:
        fields map to columns here, values are bound), each with ``frames_path``: its frames
        recording (its first ``mcf``, the one rescore reads), or None when it has none."""
        columns: dict[str, Any] = {
            "id": SessionRecord.id,
            "system": MocapSystem.name,
            "subject": Subject.code,
            "station": Station.name,
            "state": SessionRecord.state,
            "operator": SessionRecord.operator,
        }
        query = (
            select(SessionRecord)
            .join(SessionRecord.system)
            .join(SessionRecord.subject)
            .join(SessionRecord.station)
            .order_by(SessionRecord.id)
        )
        for condition in conditions:
            if condition.field not in columns:
                raise StorageError(f"cannot select sessions by {condition.field!r}")
            query = query.where(compare(columns[condition.field], condition.op, condition.value))
        with self._read("select sessions") as session:
            found = [self._summary(row) for row in session.scalars(query)]
            frames: dict[int, str] = {}
            for chunk in _chunks([int(s["id"]) for s in found], 500):
                for session_id, path in session.execute(
                    select(Recording.session_id, Recording.path)
                    .where(Recording.session_id.in_(chunk), Recording.format == "mcf")
                    .order_by(Recording.id)
                ):
                    # the first, as rescore reads it (salvage adds none beside a live one)
                    frames.setdefault(int(session_id), str(path))
        for summary in found:
            summary["frames_path"] = frames.get(int(summary["id"]))
        return found

    def session_detail(self, session_id: int) -> dict[str, Any]:
        """Everything about one session: its rows, stages, recordings, steps, score sets
        (oldest first, each with its scores) and journal (in the order written)."""
        with self._read("read the session") as session:
            row = self._session_row(session, session_id)
            detail = self._summary(row)
            detail["station_hostname"] = row.station.hostname
            detail["system_info"] = _system_dict(row.system)
            detail["protocol"] = row.protocol
            detail["config"] = row.config
            stages = session.scalars(
                select(Stage)
                .where(Stage.session_id == session_id)
                .order_by(Stage.index, Stage.attempt)
            ).all()
            detail["stages"] = [_columns(stage, exclude={"session_id"}) for stage in stages]
            detail["recordings"] = [
                _columns(rec, exclude={"session_id"})
                for rec in session.scalars(
                    select(Recording)
                    .where(Recording.session_id == session_id)
                    .order_by(Recording.id)
                )
            ]
            detail["steps"] = [
                _columns(step, exclude={"session_id"})
                for step in session.scalars(
                    select(Step).where(Step.session_id == session_id).order_by(Step.id)
                )
            ]
            detail["score_sets"] = self._score_sets(session, [session_id])[session_id]
            detail["journal"] = [
                _columns(entry, exclude={"session_id", "id"})
                for entry in session.scalars(
                    select(JournalEntry)
                    .where(JournalEntry.session_id == session_id)
                    .order_by(JournalEntry.id)
                )
            ]
            return detail

    @staticmethod
    def _score_sets(
        session: Session, session_ids: Sequence[int]
    ) -> dict[int, list[dict[str, Any]]]:
        out: dict[int, list[dict[str, Any]]] = {sid: [] for sid in session_ids}
        if not session_ids:
            return out
        stages = {
            stage.id: stage
            for stage in session.scalars(select(Stage).where(Stage.session_id.in_(session_ids)))
        }
        sets = session.scalars(
            select(ScoreSet).where(ScoreSet.session_id.in_(session_ids)).order_by(ScoreSet.id)
        ).all()
        by_set: dict[int, list[dict[str, Any]]] = {s.id: [] for s in sets}
        document_bytes: dict[int, int] = {}
        if sets:
            document_bytes = {
                set_id: size
                for set_id, size in session.execute(
                    select(ScoreDocument.score_set_id, ScoreDocument.bytes).where(
                        ScoreDocument.score_set_id.in_(list(by_set))
                    )
                )
            }
            for score in session.scalars(
                select(ScoreModel)
                .where(ScoreModel.score_set_id.in_(list(by_set)))
                .order_by(ScoreModel.id)
            ):
                stage = stages.get(score.stage_id) if score.stage_id is not None else None
                by_set[score.score_set_id].append(
                    {
                        "measure": score.measure,
                        "side": score.side,
                        "value": score.value,
                        "low": score.low,
                        "high": score.high,
                        "stage_id": score.stage_id,
                        "stage": stage.name if stage else None,
                        "stage_index": stage.index if stage else None,
                        "parameters": score.parameters,
                        "scorer_version": score.scorer_version,
                    }
                )
        for score_set in sets:
            out[score_set.session_id].append(
                {
                    "id": score_set.id,
                    "origin": score_set.origin,
                    "created_at": score_set.created_at,
                    "parameters": score_set.parameters,
                    "params_hash": score_set.params_hash,  # a sweep's sets only
                    # None: scored before documents were stored (reports score it again)
                    "document_bytes": document_bytes.get(score_set.id),
                    "scores": by_set[score_set.id],
                }
            )
        return out

    def results(
        self, *, session_id: int | None = None, system: str | None = None
    ) -> list[dict[str, Any]]:
        """Per session (oldest first): its summary and, for each origin, the latest score set
        (``score_sets``, by origin name; empty when never scored)."""
        query = select(SessionRecord).join(SessionRecord.system).order_by(SessionRecord.id)
        if session_id is not None:
            query = query.where(SessionRecord.id == session_id)
        if system is not None:
            query = query.where(MocapSystem.name == system)
        with self._read("read results") as session:
            rows = session.scalars(query).all()
            if session_id is not None and not rows:
                self._session_row(session, session_id)  # unknown id: an error; filtered: []
            sets = self._score_sets(session, [row.id for row in rows])
            out = []
            for row in rows:
                latest: dict[str, dict[str, Any]] = {}
                for score_set in sets[row.id]:  # oldest first: a later set of an origin wins
                    latest[score_set["origin"]] = score_set
                entry = self._summary(row)
                entry["score_sets"] = [latest[origin] for origin in sorted(latest)]
                out.append(entry)
            return out


def _document_row(score_set_id: int, document: Mapping[str, Any]) -> ScoreDocument:
    try:
        text = json.dumps(document, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise StorageError(f"the score document is not JSON: {exc}") from None
    return ScoreDocument(score_set_id=score_set_id, document=json.loads(text), bytes=len(text))


def _chunks(items: list[int], size: int) -> Iterator[list[int]]:
    """``items`` in slices of ``size`` (an IN list of thousands of ids, split)."""
    for start in range(0, len(items), size):
        yield items[start : start + size]


def _columns(row: Any, exclude: Collection[str] = ()) -> dict[str, Any]:
    return {
        attr.key: getattr(row, attr.key)
        for attr in inspect(row).mapper.column_attrs
        if attr.key not in exclude
    }


def _system_dict(row: MocapSystem) -> dict[str, Any]:
    return _columns(row, exclude={"id", "created_at"})


def _sqlite_on_connect(dbapi_connection: Any, _record: Any) -> None:
    cursor = dbapi_connection.cursor()
    cursor.execute("PRAGMA foreign_keys=ON")
    if cursor.execute("PRAGMA journal_mode").fetchone()[0] != "memory":
        cursor.execute("PRAGMA journal_mode=WAL")  # a CLI may read while the daemon writes
    cursor.close()


def rows_from_score(
    score: SystemScore, *, stage_id: int | None = None, extra: Mapping[str, float] | None = None
) -> list[ScoreRow]:
    """The headline measures of a ``SystemScore`` per side and the mean, plus the step counts,
    as score rows (``stage_id`` None: the whole session)."""
    parameters = score.parameters.as_dict()
    intervals = score.intervals()
    rows = [
        ScoreRow(
            measure,
            side,
            float(value),
            stage_id,
            parameters,
            score.software_version,
            *intervals.get(side, {}).get(measure, (None, None)),
        )
        for side, measures in score.side_measures().items()
        for measure, value in measures.items()
        if measure in HEADLINE_MEASURES
    ]
    for side, side_score in score.sides.items():
        rows.append(
            ScoreRow(
                "steps",
                side,
                float(side_score.n_steps),
                stage_id,
                parameters,
                score.software_version,
            )
        )
    rows.append(
        ScoreRow(
            "rejected_steps",
            None,
            float(len(score.rejected)),
            stage_id,
            parameters,
            score.software_version,
        )
    )
    for measure, value in (extra or {}).items():
        rows.append(
            ScoreRow(measure, None, float(value), stage_id, parameters, score.software_version)
        )
    return rows
