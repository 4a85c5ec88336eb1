"""Treadmill profiles (TOML in ``config/treadmill/``) and the driver registry by name.

Drivers are found through the ``mocapbench.treadmills`` entry points, the way python-can finds
its interfaces, so a lab can ship a driver in a package of its own.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any, Protocol

from mocapbench.config import config_path

from .contract import Treadmill, TreadmillError

TREADMILL_ENTRY_POINTS = "mocapbench.treadmills"
PROFILE_FOLDER = "treadmill"


@dataclass(frozen=True)
class TreadmillProfile:
    """A device description: which protocol it speaks and its map, scales and watchdog."""

    name: str
    protocol: str
    description: str = ""
    settings: dict[str, Any] = field(default_factory=dict)
    source: Path | None = None

    def section(self, key: str) -> dict[str, Any]:
        value = self.settings.get(key, {})
        if not isinstance(value, dict):
            raise TreadmillError(f"profile {self.name}: [{key}] must be a table")
        return value


def shipped_profile_names() -> list[str]:
    folder = config_path(PROFILE_FOLDER)
    return sorted(p.stem for p in folder.glob("*.toml"))


def load_profile(name_or_path: str | Path) -> TreadmillProfile:
    """A shipped profile by name (``generic-kmh``) or a profile file by path."""
    path = Path(name_or_path)
    if not path.is_file():
        path = config_path(f"{PROFILE_FOLDER}/{name_or_path}.toml")
        if not path.is_file():
            known = ", ".join(shipped_profile_names())
            raise TreadmillError(
                f"no treadmill profile {str(name_or_path)!r} (not a file; shipped: {known})"
            )
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise TreadmillError(f"treadmill profile {path}: {exc}") from None
    protocol = data.pop("protocol", None)
    if not isinstance(protocol, str):
        raise TreadmillError(f"treadmill profile {path}: missing 'protocol = \"...\"'")
    name = str(data.pop("name", path.stem))
    description = str(data.pop("description", ""))
    return TreadmillProfile(name, protocol, description, data, path)


class TreadmillFactory(Protocol):
    protocol: str

    def from_profile(self, profile: TreadmillProfile, **connection: Any) -> Treadmill: ...


_registry: dict[str, Any] = {}


def register_treadmill(name: str, driver_class: Any) -> None:
    """Register a driver class (it has ``protocol`` and a ``from_profile`` classmethod)."""
    _registry[name] = driver_class


def treadmill_names() -> list[str]:
    names = set(_registry)
    names.update(ep.name for ep in entry_points(group=TREADMILL_ENTRY_POINTS))
    return sorted(names)


def driver_class(name: str) -> TreadmillFactory:
    if name not in _registry:
        for ep in entry_points(group=TREADMILL_ENTRY_POINTS, name=name):
            try:
                register_treadmill(name, ep.load())
            except ImportError as exc:
                raise TreadmillError(
                    f"treadmill driver {name!r} needs an optional dependency: {exc} "
                    "(install mocapbench with the matching extra)"
                ) from None
    try:
        found: TreadmillFactory = _registry[name]
        return found
    except KeyError:
        known = ", ".join(treadmill_names()) or "none"
        raise TreadmillError(f"unknown treadmill driver {name!r}; known: {known}") from None


def open_treadmill(name: str, profile: TreadmillProfile, **connection: Any) -> Treadmill:
    """A driver by registry name, configured by a profile and connection options.

    ``connection`` holds only the options given (host, port, serial, baud, can_interface, ...);
    the profile supplies the rest.
    """
    cls = driver_class(name)
    if cls.protocol != profile.protocol:
        raise TreadmillError(
            f"profile {profile.name} is for protocol {profile.protocol!r}, "
            f"driver {name!r} speaks {cls.protocol!r}"
        )
    driver = cls.from_profile(profile, **{k: v for k, v in connection.items() if v is not None})
    at_rest = profile.settings.get("reports_running_at_rest", True)
    if not isinstance(at_rest, bool):
        raise TreadmillError(f"profile {profile.name}: reports_running_at_rest must be true/false")
    driver.reports_running_at_rest = at_rest
    return driver
