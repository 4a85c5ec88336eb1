"""Settings: config/default.toml < lab profile (--config) < MOCAPBENCH_* environment < CLI flags."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any, ClassVar, Literal

from pydantic import BaseModel, Field, ValidationError
from pydantic_settings import (
    BaseSettings,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
    TomlConfigSettingsSource,
)

from mocapbench.config import config_path
from mocapbench.motion.errors import MocapbenchError

LogLevel = Literal["DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL"]


class StorageSettings(BaseModel):
    url: str = "sqlite:///mocapbench-data/mocapbench.db"


class BVHSettings(BaseModel):
    units: Literal["auto", "m", "cm", "mm"] = "auto"
    up: Literal["auto", "y", "z"] = "auto"


class BusSettings(BaseModel):
    """The ZeroMQ frame bus (daemon/bus.py, docs/zeromq.md)."""

    publish: str = "tcp://0.0.0.0:5556"
    hwm: int = Field(default=1000, ge=1)
    status_every_s: float = Field(default=1.0, gt=0)
    silence_s: float = Field(default=2.0, gt=0)


class Settings(BaseSettings):
    """Every setting of a station; see config/default.toml for the documented defaults."""

    model_config = SettingsConfigDict(
        env_prefix="MOCAPBENCH_", env_nested_delimiter="__", extra="forbid"
    )

    log_level: LogLevel = "INFO"
    data_dir: Path = Path("mocapbench-data")
    storage: StorageSettings = Field(default_factory=StorageSettings)
    bvh: BVHSettings = Field(default_factory=BVHSettings)
    bus: BusSettings = Field(default_factory=BusSettings)
    # options of each mocap source by registry name: [sources.dtrack] listen = "udp://..."
    sources: dict[str, dict[str, Any]] = Field(default_factory=dict)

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


def load_settings(profile: Path | None = None, **overrides: Any) -> Settings:
    """Settings from the defaults, an optional lab profile, the environment and ``overrides``.

    ``overrides`` are the CLI flags; ``None`` values mean "not given" and are dropped.
    """
    if profile is not None and not profile.is_file():
        raise SettingsError(f"lab profile {profile} does not exist")
    with_profile = type("LabSettings", (Settings,), {"_profiles": (profile,) if profile else ()})
    try:
        return with_profile(**{k: v for k, v in overrides.items() if v is not None})
    except ValidationError as exc:
        raise SettingsError(f"invalid settings: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise SettingsError(f"lab profile {profile} is not valid TOML: {exc}") from None
