"""The Modbus register map of a treadmill drive, read from a profile (pure: no pymodbus here).

Addresses are 0-based PDU addresses (what goes on the wire), not the 1-based "4xxxx"
documentation numbers of some drive manuals. Speeds are scaled linearly: ``units_per_kmh`` raw
units per km/h (0.01 km/h → 100; a drive taking 0.01 Hz with 5 Hz per km/h → 500).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

from .contract import TreadmillError
from .registry import TreadmillProfile

Table = Literal["holding", "input"]
TABLES: tuple[Table, ...] = ("holding", "input")


@dataclass(frozen=True)
class ScaledRegister:
    table: Table
    address: int
    units_per_kmh: float

    def raw(self, kmh: float) -> int:
        return math.floor(kmh * self.units_per_kmh + 0.5)

    def kmh(self, raw: int) -> float:
        return raw / self.units_per_kmh


@dataclass(frozen=True)
class StatusCondition:
    """``(register & mask) == equals``, or ``!= 0`` when ``equals`` is None."""

    table: Table
    address: int
    mask: int = 0xFFFF
    equals: int | None = None

    def holds(self, raw: int) -> bool:
        bits = raw & self.mask
        return bits != 0 if self.equals is None else bits == self.equals

    def raw_for(self, current: int, active: bool) -> int:
        """The register value an emulated device shows for this condition (inverse of holds)."""
        cleared = current & ~self.mask & 0xFFFF
        if not active:
            return cleared
        value = self.equals if self.equals is not None else (self.mask & -self.mask)
        return cleared | value


@dataclass(frozen=True)
class WriteValue:
    address: int
    value: int


@dataclass(frozen=True)
class ModbusRegisterMap:
    unit_id: int
    command_address: int
    run_value: int
    stop_value: int
    quick_stop_value: int
    reset_value: int | None
    setpoint: ScaledRegister
    actual: ScaledRegister
    running: StatusCondition
    fault: StatusCondition | None
    estop: StatusCondition | None
    watchdog_address: int | None
    watchdog_units_per_s: float
    watchdog_s: float
    #: extra writes on connect that make a comm loss stop the belt (e.g. "ramp to stop")
    watchdog_setup: tuple[WriteValue, ...] = ()

    @property
    def resolution_kmh(self) -> float:
        return 1.0 / self.setpoint.units_per_kmh

    @property
    def watchdog_raw(self) -> int:
        return round(self.watchdog_s * self.watchdog_units_per_s)

    def conditions(self) -> list[StatusCondition]:
        return [c for c in (self.running, self.fault, self.estop) if c is not None]

    def holding_writes(self) -> set[int]:
        """Holding registers the driver writes (an emulator feeds its watchdog on these)."""
        written = {self.command_address, self.setpoint.address}
        if self.watchdog_address is not None:
            written.add(self.watchdog_address)
        written.update(w.address for w in self.watchdog_setup)
        return written

    @classmethod
    def from_profile(cls, profile: TreadmillProfile) -> ModbusRegisterMap:
        try:
            return _parse(profile.section("modbus"))
        except (KeyError, TypeError, ValueError) as exc:
            raise TreadmillError(f"profile {profile.name}: bad [modbus] map: {exc!r}") from None


def _table(section: dict[str, Any], default: Table) -> Table:
    table = section.get("table", default)
    if table not in TABLES:
        raise ValueError(f"table must be one of {TABLES}, not {table!r}")
    return table


def _scaled(section: dict[str, Any], default_table: Table) -> ScaledRegister:
    units = float(section["units_per_kmh"])
    if units <= 0:
        raise ValueError("units_per_kmh must be > 0")
    return ScaledRegister(_table(section, default_table), int(section["address"]), units)


def _condition(section: dict[str, Any] | None) -> StatusCondition | None:
    if section is None:
        return None
    equals = section.get("equals")
    return StatusCondition(
        _table(section, "input"),
        int(section["address"]),
        int(section.get("mask", 0xFFFF)),
        None if equals is None else int(equals),
    )


def _parse(section: dict[str, Any]) -> ModbusRegisterMap:
    command = section["command"]
    watchdog = section.get("watchdog", {})
    status = section["status"]
    setpoint = _scaled(section["setpoint"], "holding")
    if setpoint.table != "holding":
        raise ValueError("the setpoint must be a holding register")
    running = _condition(status["running"])
    assert running is not None
    return ModbusRegisterMap(
        unit_id=int(section.get("unit_id", 1)),
        command_address=int(command["address"]),
        run_value=int(command["run"]),
        stop_value=int(command["stop"]),
        quick_stop_value=int(command.get("quick_stop", command["stop"])),
        reset_value=None if "reset" not in command else int(command["reset"]),
        setpoint=setpoint,
        actual=_scaled(section["actual"], "input"),
        running=running,
        fault=_condition(status.get("fault")),
        estop=_condition(status.get("estop")),
        watchdog_address=None if "address" not in watchdog else int(watchdog["address"]),
        watchdog_units_per_s=float(watchdog.get("units_per_s", 1000)),
        watchdog_s=float(watchdog.get("timeout_s", 0)),
        watchdog_setup=tuple(
            WriteValue(int(w["address"]), int(w["value"])) for w in watchdog.get("setup", [])
        ),
    )
