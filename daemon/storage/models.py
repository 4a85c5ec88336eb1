"""The tables of a station's database (SQLAlchemy 2 declarative, typed).

Portable across SQLite and PostgreSQL: JSON columns are ``sa.JSON`` (TEXT on SQLite, ``json`` on
PostgreSQL), times are timezone-aware UTC (stored as UTC, read back with ``tzinfo=UTC`` on both),
and every constraint has a name from one convention so that Alembic's batch mode can rebuild
SQLite tables. The migrations in ``migrations/versions`` create exactly this schema; a test
compares the two.
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any, ClassVar

from sqlalchemy import (
    JSON,
    BigInteger,
    CheckConstraint,
    DateTime,
    Dialect,
    Float,
    ForeignKey,
    Index,
    Integer,
    MetaData,
    String,
    Text,
    TypeDecorator,
    UniqueConstraint,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship

NAMING_CONVENTION = {
    "ix": "ix_%(table_name)s_%(column_0_N_name)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}

RECORDING_FORMATS = ("pcapng", "mcf", "bvh", "c3d")
#: where a recording comes from: the live stream, or a vendor export imported afterwards
RECORDING_ORIGINS = ("live", "post-processed")


def utc_now() -> datetime:
    return datetime.now(UTC)


class UTCDateTime(TypeDecorator[datetime]):
    """An aware datetime, stored as UTC; naive datetimes are refused (their zone is unknown)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None or value.utcoffset() is None:
            raise ValueError(f"naive datetime {value.isoformat()}: give a timezone (UTC)")
        value = value.astimezone(UTC)
        # SQLite keeps no zone: store the UTC wall time, read it back as UTC.
        return value.replace(tzinfo=None) if dialect.name == "sqlite" else value

    def process_result_value(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            return value.replace(tzinfo=UTC)
        return value.astimezone(UTC)


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING_CONVENTION)
    type_annotation_map: ClassVar[dict[Any, Any]] = {
        datetime: UTCDateTime(),
        dict[str, Any]: JSON(),
    }


class Station(Base):
    """A measuring station (one treadmill, one PC running the daemon)."""

    __tablename__ = "station"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(100), unique=True)
    hostname: Mapped[str | None] = mapped_column(String(255))
    created_at: Mapped[datetime] = mapped_column(default=utc_now)


class MocapSystem(Base):
    """A motion-capture system as the paper's Table 2 describes it."""

    __tablename__ = "mocap_system"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(100), unique=True)
    vendor: Mapped[str] = mapped_column(String(100))
    model: Mapped[str] = mapped_column(String(200), default="")
    cameras: Mapped[int | None] = mapped_column(Integer)
    frame_rate_hz: Mapped[float | None] = mapped_column(Float)
    post_processing: Mapped[str] = mapped_column(String(200), default="")
    created_at: Mapped[datetime] = mapped_column(default=utc_now)


class Subject(Base):
    """A walking subject, by pseudonymous code only (no names, no birth dates)."""

    __tablename__ = "subject"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    code: Mapped[str] = mapped_column(String(64), unique=True)
    created_at: Mapped[datetime] = mapped_column(default=utc_now)


class SessionRecord(Base):
    """One measuring session; written before acquisition starts and updated as it goes."""

    __tablename__ = "session"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    station_id: Mapped[int] = mapped_column(ForeignKey("station.id"), index=True)
    system_id: Mapped[int] = mapped_column(ForeignKey("mocap_system.id"), index=True)
    subject_id: Mapped[int] = mapped_column(ForeignKey("subject.id"), index=True)
    operator: Mapped[str] = mapped_column(String(100))
    protocol_name: Mapped[str] = mapped_column(String(100))
    protocol: Mapped[dict[str, Any]] = mapped_column(default=dict)
    config: Mapped[dict[str, Any]] = mapped_column(default=dict)
    software_version: Mapped[str] = mapped_column(String(50))
    state: Mapped[str] = mapped_column(String(32), default="idle")
    created_at: Mapped[datetime] = mapped_column(default=utc_now)
    started_at: Mapped[datetime | None] = mapped_column()
    ended_at: Mapped[datetime | None] = mapped_column()

    station: Mapped[Station] = relationship()
    system: Mapped[MocapSystem] = relationship()
    subject: Mapped[Subject] = relationship()


class Stage(Base):
    """One attempt at one stage of the protocol (a repeated stage is a new row, attempt + 1)."""

    __tablename__ = "stage"
    __table_args__ = (UniqueConstraint("session_id", "index", "attempt"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    session_id: Mapped[int] = mapped_column(ForeignKey("session.id"), index=True)
    index: Mapped[int] = mapped_column(Integer)
    name: Mapped[str] = mapped_column(String(100))
    speed_kmh: Mapped[float] = mapped_column(Float)
    steps_target: Mapped[int] = mapped_column(Integer)
    steps_recorded: Mapped[int] = mapped_column(Integer, default=0)
    attempt: Mapped[int] = mapped_column(Integer, default=1)
    state: Mapped[str] = mapped_column(String(32), default="pending")
    started_at: Mapped[datetime | None] = mapped_column()
    ended_at: Mapped[datetime | None] = mapped_column()
    belt_kmh_mean: Mapped[float | None] = mapped_column(Float)
    first_frame: Mapped[int | None] = mapped_column(Integer)
    last_frame: Mapped[int | None] = mapped_column(Integer)
    #: the name of the vendor's own recording of this stage (None: no take control)
    vendor_take: Mapped[str | None] = mapped_column(String(120))


class Recording(Base):
    """A recording file: pcapng of the datagrams or a frames file (.mcf) of the live stream, or
    a vendor export (BVH, C3D) imported as ``post-processed`` with its post-processing actions."""

    __tablename__ = "recording"
    __table_args__ = (
        CheckConstraint(
            "format IN ({})".format(", ".join(f"'{f}'" for f in RECORDING_FORMATS)), name="format"
        ),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    session_id: Mapped[int] = mapped_column(ForeignKey("session.id"), index=True)
    stage_id: Mapped[int | None] = mapped_column(ForeignKey("stage.id"))
    path: Mapped[str] = mapped_column(Text)
    format: Mapped[str] = mapped_column(String(16))
    sha256: Mapped[str | None] = mapped_column(String(64))
    bytes: Mapped[int | None] = mapped_column(BigInteger)  # a day of pcapng passes 2 GiB
    frames: Mapped[int | None] = mapped_column(BigInteger)
    health: Mapped[dict[str, Any]] = mapped_column(default=dict)
    created_at: Mapped[datetime] = mapped_column(default=utc_now)
    finished_at: Mapped[datetime | None] = mapped_column()
    origin: Mapped[str] = mapped_column(String(32), default="live", server_default="live")
    post_processing: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)


class Step(Base):
    """One step as counted (``rejected`` is None) or refused, with the reason."""

    __tablename__ = "step"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    session_id: Mapped[int] = mapped_column(ForeignKey("session.id"), index=True)
    stage_id: Mapped[int | None] = mapped_column(ForeignKey("stage.id"))
    side: Mapped[str] = mapped_column(String(8))
    start_frame: Mapped[int] = mapped_column(Integer)
    stop_frame: Mapped[int] = mapped_column(Integer)
    start_s: Mapped[float] = mapped_column(Float)
    stop_s: Mapped[float] = mapped_column(Float)
    belt_kmh: Mapped[float | None] = mapped_column(Float)
    rejected: Mapped[str | None] = mapped_column(Text)


class ScoreSet(Base):
    """One scoring run of a session (live at the end, or a rescore); its rows never change.

    ``params_hash`` (the SHA-256 of its parameters, see ``daemon/sweep.py``) is set by a sweep
    only: with the origin it is the set's identity, unique per session, so a sweep started again
    or a task run twice by a cluster cannot store the same set twice. Other sets leave it NULL,
    which the unique index never compares (NULLs are distinct in SQLite and PostgreSQL)."""

    __tablename__ = "score_set"
    # a unique index, not a table constraint: SQLite drops an index (and then the column) in
    # place, where a constraint needs the table rebuilt under the rows that refer to it
    __table_args__ = (Index(None, "session_id", "origin", "params_hash", unique=True),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    session_id: Mapped[int] = mapped_column(ForeignKey("session.id"), index=True)
    origin: Mapped[str] = mapped_column(String(32))
    created_at: Mapped[datetime] = mapped_column(default=utc_now)
    parameters: Mapped[dict[str, Any]] = mapped_column(default=dict)
    params_hash: Mapped[str | None] = mapped_column(String(64), nullable=True)


class ScoreDocument(Base):
    """The scorer's whole result document of one score set (the ``--json`` document of its
    pooled score plus each side's resampled values): what reports, figures and comparisons
    render from, so that they never need the recording again. Apart from ``score_set`` so that
    listing sets never reads it; a set scored before revision 0004 has none."""

    __tablename__ = "score_document"

    score_set_id: Mapped[int] = mapped_column(ForeignKey("score_set.id"), primary_key=True)
    document: Mapped[dict[str, Any]] = mapped_column(JSON)
    bytes: Mapped[int] = mapped_column(Integer)  # its size as JSON text, for the operator


class Score(Base):
    """One measure of one side (or the mean) of a session or a stage, in one score set."""

    __tablename__ = "score"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    score_set_id: Mapped[int] = mapped_column(ForeignKey("score_set.id"), index=True)
    measure: Mapped[str] = mapped_column(String(64))
    side: Mapped[str | None] = mapped_column(String(8))
    value: Mapped[float | None] = mapped_column(Float)  # None: not finite / not computable
    # the bootstrap interval over steps (parameters: bootstrap_*); None: no interval
    low: Mapped[float | None] = mapped_column(Float, nullable=True)
    high: Mapped[float | None] = mapped_column(Float, nullable=True)
    stage_id: Mapped[int | None] = mapped_column(ForeignKey("stage.id"))
    parameters: Mapped[dict[str, Any]] = mapped_column(default=dict)
    scorer_version: Mapped[str] = mapped_column(String(50))
    origin: Mapped[str] = mapped_column(String(32))
    created_at: Mapped[datetime] = mapped_column(default=utc_now)


class JournalEntry(Base):
    """One state transition of a session, with its reason."""

    __tablename__ = "journal"
    __table_args__ = (Index(None, "session_id", "at"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    session_id: Mapped[int] = mapped_column(ForeignKey("session.id"))
    at: Mapped[datetime] = mapped_column()
    source: Mapped[str] = mapped_column(String(32))
    target: Mapped[str] = mapped_column(String(32))
    reason: Mapped[str] = mapped_column(Text)
    stage: Mapped[int | None] = mapped_column(Integer)  # the stage index, as in Transition.stage


TABLES = (
    Station,
    MocapSystem,
    Subject,
    SessionRecord,
    Stage,
    Recording,
    Step,
    ScoreSet,
    ScoreDocument,
    Score,
    JournalEntry,
)
