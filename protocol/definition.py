"""A measuring protocol as data: stages (belt speed, steps, settle rule, warm-up) and ramp limits.

Protocols live as TOML in ``config/protocols/`` (``paper`` is the paper's 100 steps at 4 km/h,
then 100 at 6 km/h). The loader refuses unknown keys, wrong types and impossible values with an
error naming the file and the key, so a typo never silently becomes a default.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mocapbench.config import config_path
from mocapbench.motion import MocapbenchError

PROTOCOL_FOLDER = "protocols"
DEFAULT_PROTOCOL = "paper"
#: no protocol may ask for more than this, whatever the treadmill (a walking benchmark)
ABSOLUTE_MAX_KMH = 20.0


class ProtocolError(MocapbenchError):
    """A protocol file or definition that cannot be run (names the file and the key)."""


@dataclass(frozen=True)
class SettleRule:
    """The belt is steady once its measured speed stayed within ``tolerance_kmh`` of the target
    for ``hold_s`` seconds of session time."""

    tolerance_kmh: float = 0.15
    hold_s: float = 3.0


@dataclass(frozen=True)
class StageSpec:
    """One stage: walk at ``speed_kmh`` until ``steps`` steps were counted after the first
    ``warmup_steps`` (which are discarded)."""

    name: str
    speed_kmh: float
    steps: int
    warmup_steps: int = 4
    settle: SettleRule = SettleRule()


@dataclass(frozen=True)
class RampLimits:
    """Belt acceleration between stages, in session time."""

    accel_mps2: float = 0.2


@dataclass(frozen=True)
class MeasuringProtocol:
    name: str
    description: str
    stages: tuple[StageSpec, ...]
    ramp: RampLimits = RampLimits()
    #: where it was loaded from (error messages); not part of the protocol itself
    source: str | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        where = self.source or f"protocol {self.name!r}"
        if not self.stages:
            raise ProtocolError(f"{where}: stages: at least one stage is needed")
        seen: set[str] = set()
        for i, stage in enumerate(self.stages):
            key = f"stages[{i}]"
            if not stage.name:
                raise ProtocolError(f"{where}: {key}.name must not be empty")
            if stage.name in seen:
                raise ProtocolError(f"{where}: {key}.name {stage.name!r} is used twice")
            seen.add(stage.name)
            _check(where, f"{key}.speed_kmh", stage.speed_kmh, 0.0, ABSOLUTE_MAX_KMH, open_low=True)
            if stage.steps <= 0:
                raise ProtocolError(f"{where}: {key}.steps must be > 0, got {stage.steps}")
            if stage.warmup_steps < 0:
                raise ProtocolError(
                    f"{where}: {key}.warmup_steps must be >= 0, got {stage.warmup_steps}"
                )
            tolerance = stage.settle.tolerance_kmh
            _check(where, f"{key}.settle.tolerance_kmh", tolerance, 0.0, 5.0, open_low=True)
            _check(where, f"{key}.settle.hold_s", stage.settle.hold_s, 0.0, 600.0)
        _check(where, "ramp.accel_mps2", self.ramp.accel_mps2, 0.0, 10.0, open_low=True)

    def validate_for(self, max_kmh: float, max_accel_mps2: float) -> None:
        """Refuse a protocol this treadmill may not run (speed cap, acceleration limit)."""
        where = self.source or f"protocol {self.name!r}"
        for i, stage in enumerate(self.stages):
            if stage.speed_kmh > max_kmh + 1e-9:
                raise ProtocolError(
                    f"{where}: stages[{i}].speed_kmh = {stage.speed_kmh:g} is above the "
                    f"treadmill's speed cap of {max_kmh:g} km/h"
                )
        if self.ramp.accel_mps2 > max_accel_mps2 + 1e-9:
            raise ProtocolError(
                f"{where}: ramp.accel_mps2 = {self.ramp.accel_mps2:g} is above the treadmill's "
                f"acceleration limit of {max_accel_mps2:g} m/s²"
            )

    @property
    def total_steps(self) -> int:
        return sum(stage.steps for stage in self.stages)

    def as_dict(self) -> dict[str, Any]:
        """The snapshot stored with a session (plain values; ``from_dict`` reads it back)."""
        return {
            "name": self.name,
            "description": self.description,
            "ramp": {"accel_mps2": self.ramp.accel_mps2},
            "stages": [
                {
                    "name": s.name,
                    "speed_kmh": s.speed_kmh,
                    "steps": s.steps,
                    "warmup_steps": s.warmup_steps,
                    "settle": {"tolerance_kmh": s.settle.tolerance_kmh, "hold_s": s.settle.hold_s},
                }
                for s in self.stages
            ],
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], source: str = "protocol") -> MeasuringProtocol:
        """A protocol from ``as_dict`` output or a parsed TOML table (validated)."""
        return _parse(dict(data), source)


def _check(
    where: str, key: str, value: float, low: float, high: float, *, open_low: bool = False
) -> None:
    if not math.isfinite(value) or value < low or (open_low and value <= low) or value > high:
        bound = ">" if open_low else ">="
        raise ProtocolError(f"{where}: {key} must be {bound} {low:g} and <= {high:g}, got {value}")


# -- loading -------------------------------------------------------------------------------

_TOP_KEYS = {"name", "description", "ramp", "defaults", "stages"}
_STAGE_KEYS = {"name", "speed_kmh", "steps", "warmup_steps", "settle"}
_DEFAULT_KEYS = {"warmup_steps", "settle"}
_SETTLE_KEYS = {"tolerance_kmh", "hold_s"}
_RAMP_KEYS = {"accel_mps2"}


def _table(where: str, key: str, value: Any, allowed: set[str]) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise ProtocolError(f"{where}: {key} must be a table, got {type(value).__name__}")
    unknown = sorted(set(value) - allowed)
    if unknown:
        prefix = f"{key}." if key else ""
        raise ProtocolError(
            f"{where}: unknown key {prefix}{unknown[0]} (allowed: {', '.join(sorted(allowed))})"
        )
    return value


def _number(where: str, key: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ProtocolError(f"{where}: {key} must be a number, got {value!r}")
    return float(value)


def _integer(where: str, key: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ProtocolError(f"{where}: {key} must be a whole number, got {value!r}")
    return value


def _text(where: str, key: str, value: Any) -> str:
    if not isinstance(value, str):
        raise ProtocolError(f"{where}: {key} must be a string, got {value!r}")
    return value


def _settle(where: str, key: str, value: Any, base: SettleRule) -> SettleRule:
    table = _table(where, key, value, _SETTLE_KEYS)
    return SettleRule(
        tolerance_kmh=_number(where, f"{key}.tolerance_kmh", table["tolerance_kmh"])
        if "tolerance_kmh" in table
        else base.tolerance_kmh,
        hold_s=_number(where, f"{key}.hold_s", table["hold_s"])
        if "hold_s" in table
        else base.hold_s,
    )


def _parse(data: dict[str, Any], where: str, default_name: str = "protocol") -> MeasuringProtocol:
    _table(where, "", data, _TOP_KEYS)
    name = _text(where, "name", data.get("name", default_name))
    description = _text(where, "description", data.get("description", ""))
    ramp_table = _table(where, "ramp", data.get("ramp", {}), _RAMP_KEYS)
    ramp = RampLimits(
        _number(where, "ramp.accel_mps2", ramp_table.get("accel_mps2", RampLimits.accel_mps2))
    )
    defaults = _table(where, "defaults", data.get("defaults", {}), _DEFAULT_KEYS)
    default_warmup = _integer(
        where, "defaults.warmup_steps", defaults.get("warmup_steps", StageSpec.warmup_steps)
    )
    default_settle = _settle(where, "defaults.settle", defaults.get("settle", {}), SettleRule())
    raw_stages = data.get("stages")
    if not isinstance(raw_stages, list) or not raw_stages:
        raise ProtocolError(f"{where}: stages: at least one [[stages]] table is needed")
    stages = []
    for i, raw in enumerate(raw_stages):
        key = f"stages[{i}]"
        table = _table(where, key, raw, _STAGE_KEYS)
        for required in ("speed_kmh", "steps"):
            if required not in table:
                raise ProtocolError(f"{where}: {key}.{required} is missing")
        speed = _number(where, f"{key}.speed_kmh", table["speed_kmh"])
        stages.append(
            StageSpec(
                name=_text(where, f"{key}.name", table.get("name", f"{speed:g}kmh")),
                speed_kmh=speed,
                steps=_integer(where, f"{key}.steps", table["steps"]),
                warmup_steps=_integer(
                    where, f"{key}.warmup_steps", table.get("warmup_steps", default_warmup)
                ),
                settle=_settle(where, f"{key}.settle", table.get("settle", {}), default_settle),
            )
        )
    return MeasuringProtocol(name, description, tuple(stages), ramp, source=where)


def protocol_names() -> list[str]:
    """The shipped protocols (``config/protocols/*.toml`` stems); ``paper`` is the default."""
    return sorted(p.stem for p in config_path(PROTOCOL_FOLDER).glob("*.toml"))


def load_protocol(
    name_or_path: str | Path,
    *,
    max_kmh: float | None = None,
    max_accel_mps2: float | None = None,
) -> MeasuringProtocol:
    """A shipped protocol by name (``"paper"``) or a TOML file by path, validated.

    With ``max_kmh``/``max_accel_mps2`` it is also checked against a treadmill's limits.
    """
    path = Path(name_or_path)
    if not path.is_file():
        shipped = config_path(f"{PROTOCOL_FOLDER}/{name_or_path}.toml")
        if not shipped.is_file():
            raise ProtocolError(
                f"no protocol {str(name_or_path)!r} (not a file; shipped: "
                f"{', '.join(protocol_names())})"
            )
        path = shipped
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ProtocolError(f"protocol {path}: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ProtocolError(f"protocol {path}: not valid TOML: {exc}") from None
    protocol = _parse(data, str(path), default_name=path.stem)
    if max_kmh is not None or max_accel_mps2 is not None:
        protocol.validate_for(
            math.inf if max_kmh is None else max_kmh,
            math.inf if max_accel_mps2 is None else max_accel_mps2,
        )
    return protocol
