"""Settings: config/default.toml < lab profile (--config) < MOCAPBENCH_* environment < CLI flags."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any, ClassVar, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator
from pydantic_settings import (
    BaseSettings,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
    TomlConfigSettingsSource,
)

from mocapbench.config import config_path
from mocapbench.motion.errors import MocapbenchError
from mocapbench.protocol.engine_settings import DEFAULT_ENGINE_SETTINGS, StreamGapPolicy

LogLevel = Literal["DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL"]


class StorageSettings(BaseModel):
    url: str = "sqlite:///mocapbench-data/mocapbench.db"


class BVHSettings(BaseModel):
    units: Literal["auto", "m", "cm", "mm"] = "auto"
    up: Literal["auto", "y", "z"] = "auto"


class StationSettings(BaseModel):
    """This treadmill station (one row per station in a multi-station database)."""

    model_config = ConfigDict(extra="forbid")
    name: str = "station-1"


class SystemSettings(BaseModel):
    """The mocap system under test: the paper's Table 2 fields."""

    model_config = ConfigDict(extra="forbid")
    name: str = "unnamed system"
    vendor: str = ""
    model: str = ""
    cameras: int | None = None
    frame_rate_hz: float | None = None
    post_processing: str = ""


class SourceSettings(BaseModel):
    """Which MocapSource to open (registry name or zmq:// URL) and its options."""

    model_config = ConfigDict(extra="forbid")
    name: str = "natnet"
    options: dict[str, Any] = Field(default_factory=dict)


class TreadmillSettings(BaseModel):
    """Which treadmill driver and profile, how to reach it, and the safety limits."""

    model_config = ConfigDict(extra="forbid")
    driver: str = "sim"
    profile: str | None = None
    connection: dict[str, Any] = Field(default_factory=dict)
    max_kmh: float | None = Field(default=None, gt=0)
    accel_mps2: float | None = Field(default=None, gt=0)


_ENGINE = DEFAULT_ENGINE_SETTINGS


class SessionSettings(BaseModel):
    """How a measuring session runs (see protocol/ and README "Running a session"). What
    the engine judges has its default where the engine declares it (EngineSettings)."""

    model_config = ConfigDict(extra="forbid")
    protocol: str = "paper"
    check_duration_s: float = Field(default=_ENGINE.check_duration_s, gt=0)
    stream_lost_s: float = Field(default=_ENGINE.stream_lost_s, gt=0)
    max_step_gap_s: float = Field(default=_ENGINE.max_step_gap_s, gt=0)
    rate_tolerance: float = Field(default=_ENGINE.rate_tolerance, gt=0)
    max_drop_fraction: float = Field(default=_ENGINE.max_drop_fraction, ge=0)
    quality_every_steps: int = Field(default=_ENGINE.quality_every_steps, ge=1)
    #: > 1 only with emulated hardware (demo, tests): everything runs that much faster
    time_scale: float = Field(default=_ENGINE.time_scale, gt=0)
    #: name, start and stop the vendor's own recording of each stage where the source can
    vendor_takes: bool = True
    #: a session does not start while the recording volume has less free space than this
    min_free_mb: float = Field(default=500.0, ge=0)
    #: start although a coordinate check (up axis, units, handedness, left/right, bone
    #: lengths) is red; the journal records what was overridden
    coordinate_override: bool = _ENGINE.coordinate_override
    #: a lost mocap stream (silent for stream_lost_s, or restarted mid-stage): "repeat" waits
    #: for it with the belt running on and repeats the stage from zero steps once the stream
    #: is back and healthy; "abort" ends the session at once (README "Running a session")
    stream_gap: StreamGapPolicy = _ENGINE.stream_gap
    #: wall seconds a lost stream may take to come back healthy before the session aborts
    stream_gap_limit_s: float = Field(default=_ENGINE.stream_gap_limit_s, gt=0)
    #: how often one stage may be repeated after lost streams before the session aborts
    max_stage_repeats: int = Field(default=_ENGINE.max_stage_repeats, ge=0)


class BusSettings(BaseModel):
    """The ZeroMQ frame bus (adapters/mocap/zmq/, docs/zeromq.md). ``publish`` and
    ``status_every_s`` are the publisher's (``mocapbench adapter``); ``hwm`` both ends';
    ``silence_s`` the subscriber's (a ``zmq://`` source)."""

    publish: str = "tcp://0.0.0.0:5556"
    serve_publish: str = "tcp://127.0.0.1:5557"  # "" = serve publishes nothing
    hwm: int = Field(default=1000, ge=1)
    status_every_s: float = Field(default=1.0, gt=0)
    silence_s: float = Field(default=2.0, gt=0)
    #: also publish each source and the session events as LSL streams (daemon/lsl_publisher.py)
    lsl: bool = False


class ApiSettings(BaseModel):
    """Limits of the HTTP API (daemon/api/guard.py, daemon/api/server.py; README "The HTTP
    API under abuse")."""

    model_config = ConfigDict(extra="forbid")
    #: Host/Origin names accepted besides the loopback ones (a DNS-rebinding page is refused)
    allowed_hosts: list[str] = Field(default_factory=list)
    max_body_bytes: int = Field(default=65536, ge=0)
    #: a request head (line and headers) must arrive within this from connect / its first byte
    header_timeout_s: float = Field(default=10.0, gt=0)
    #: a request body must arrive within this from its head
    body_timeout_s: float = Field(default=30.0, gt=0)
    keep_alive_s: int = Field(default=30, ge=1)
    max_header_bytes: int = Field(default=16384, ge=1024)
    #: connections waiting for a request head beyond this: the one waiting longest is closed
    max_waiting_connections: int = Field(default=256, ge=1)
    #: wrong tokens per client address within ``token_window_s`` before it gets 429
    token_failures: int = Field(default=10, ge=1)
    token_window_s: float = Field(default=60.0, gt=0)


class Settings(BaseSettings):
    """Every setting of a station; see config/default.toml for the documented defaults."""

    model_config = SettingsConfigDict(
        env_prefix="MOCAPBENCH_", env_nested_delimiter="__", extra="forbid"
    )

    log_level: LogLevel = "INFO"
    data_dir: Path = Path("mocapbench-data")
    storage: StorageSettings = Field(default_factory=StorageSettings)
    bvh: BVHSettings = Field(default_factory=BVHSettings)
    station: StationSettings = Field(default_factory=StationSettings)
    system: SystemSettings = Field(default_factory=SystemSettings)
    source: SourceSettings = Field(default_factory=SourceSettings)
    treadmill: TreadmillSettings = Field(default_factory=TreadmillSettings)
    session: SessionSettings = Field(default_factory=SessionSettings)
    bus: BusSettings = Field(default_factory=BusSettings)
    api: ApiSettings = Field(default_factory=ApiSettings)
    # options of each mocap source by registry name: [sources.dtrack] listen = "udp://..."
    sources: dict[str, dict[str, Any]] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _bus_defaults_for_a_zmq_source(self) -> Settings:
        """A ``zmq://`` source subscribes to the bus: [bus] gives its silence and high-water
        mark unless its own options do (the stored session config then shows both)."""
        if self.source.name.startswith("zmq://"):
            bus = {"silence_s": self.bus.silence_s, "hwm": self.bus.hwm}
            self.source.options = {**bus, **self.source.options}
        return self

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        files = [config_path("default.toml"), *cls._profiles]
        # Earlier sources win: CLI flags (init) > environment > lab profile > defaults.
        toml_sources = [TomlConfigSettingsSource(settings_cls, toml_file=f) for f in files[::-1]]
        return (init_settings, env_settings, *toml_sources)

    _profiles: ClassVar[tuple[Path, ...]] = ()


class SettingsError(MocapbenchError):
    """A lab profile or an override that cannot be used."""


def shipped_lab_names() -> list[str]:
    """Lab profiles shipped in config/labs/ (usable by name: ``--config optitrack-modbus``)."""
    return sorted(p.stem for p in config_path("labs").glob("*.toml"))


def resolve_profile(profile: Path | str) -> Path:
    """A lab profile path: an existing file, else a shipped lab profile of that name."""
    path = Path(profile)
    if path.is_file():
        return path
    shipped = config_path("labs") / f"{profile}.toml"
    if path.suffix == "" and shipped.is_file():
        return shipped
    known = ", ".join(shipped_lab_names()) or "none"
    raise SettingsError(f"lab profile {profile} does not exist (shipped lab profiles: {known})")


def load_settings(profile: Path | str | None = None, **overrides: Any) -> Settings:
    """Settings from the defaults, an optional lab profile, the environment and ``overrides``.

    ``profile`` is a TOML path or the name of a shipped lab profile. ``overrides`` are the CLI
    flags; ``None`` values mean "not given" and are dropped.
    """
    if profile is not None:
        profile = resolve_profile(profile)
    with_profile = type("LabSettings", (Settings,), {"_profiles": (profile,) if profile else ()})
    try:
        return with_profile(**{k: v for k, v in overrides.items() if v is not None})
    except ValidationError as exc:
        raise SettingsError(f"invalid settings: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise SettingsError(f"lab profile {profile} is not valid TOML: {exc}") from None
