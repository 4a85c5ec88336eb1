"""``sim``: an in-process belt with inertia, a ramp and a watchdog, for the demo and protocol tests.

It behaves like the emulated devices (same :class:`~.belt_model.BeltModel`), only without a wire.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any, ClassVar

from .belt_model import BeltModel, check_time_scale
from .contract import Treadmill, TreadmillError, TreadmillRefused, TreadmillStatus
from .registry import TreadmillProfile


class SimTreadmill(Treadmill):
    name: ClassVar[str] = "sim"
    protocol: ClassVar[str] = "sim"

    def __init__(
        self,
        *,
        accel_mps2: float = 1.0,
        watchdog_s: float = 1.0,
        resolution_kmh: float = 0.01,
        clock: Callable[[], float] = time.monotonic,
        time_scale: float = 1.0,
    ) -> None:
        # time_scale: the motor runs k times faster than the clock; the watchdog stays wall time
        self.belt = BeltModel(
            accel_mps2=accel_mps2, time_scale=check_time_scale(time_scale, "sim treadmill")
        )
        self.watchdog_s = watchdog_s if watchdog_s > 0 else None
        self.resolution_kmh = resolution_kmh
        self._armed_watchdog_s = watchdog_s
        self._clock = clock
        self._connected = False
        self._read_only = False

    @classmethod
    def from_profile(cls, profile: TreadmillProfile, **connection: Any) -> SimTreadmill:
        sim = profile.section("sim")
        return cls(
            accel_mps2=float(sim.get("accel_mps2", 1.0)),
            watchdog_s=float(sim.get("watchdog_s", 1.0)),
            resolution_kmh=float(sim.get("resolution_kmh", 0.01)),
            time_scale=float(connection.get("time_scale", 1.0)),
        )

    @property
    def time_scale(self) -> float:
        return self.belt.time_scale

    def actual_kmh(self) -> float:
        """The belt speed now, connected or not: a look at the belt, not a message to the
        drive, so it does not feed the watchdog."""
        self.belt.advance(self._clock())
        return self.belt.actual_kmh

    def _command_now(self) -> float:
        if self._read_only:
            raise TreadmillError("sim treadmill: connected read-only, commands refused")
        return self._now()

    def _now(self) -> float:
        if not self._connected:
            raise TreadmillError("sim treadmill: not connected")
        return self._clock()

    async def connect(self) -> None:
        self._connected, self._read_only = True, False
        self.belt.watchdog_s = self._armed_watchdog_s
        self.belt.contact(self._clock())

    async def connect_read_only(self) -> None:
        self._connected, self._read_only = True, True

    def _feed(self, now: float) -> None:
        """A read feeds the watchdog, as on most drives; a read-only link only looks."""
        if self._read_only:
            self.belt.advance(now)
        else:
            self.belt.contact(now)

    async def close(self) -> None:
        self._connected = False

    async def set_speed(self, kmh: float) -> float:
        commanded = self.quantise(kmh)
        now = self._command_now()
        self.belt.contact(now)
        self.belt.set_target(commanded, now)
        return commanded

    async def read_speed(self) -> float:
        now = self._now()
        self._feed(now)
        return self.belt.actual_kmh

    async def start(self) -> None:
        now = self._command_now()
        self.belt.contact(now)
        if not self.belt.start(now):
            raise TreadmillRefused(f"sim treadmill: belt held by {self.belt.state.value}")

    async def stop(self, success: bool = True) -> None:
        now = self._command_now()
        self.belt.contact(now)
        self.belt.stop(now)

    async def status(self) -> TreadmillStatus:
        now = self._now()
        self._feed(now)
        return TreadmillStatus(
            state=self.belt.state,
            actual_kmh=self.belt.actual_kmh,
            target_kmh=self.belt.target_kmh,
            watchdog_armed=self.belt.watchdog_s > 0,
            detail="watchdog tripped" if self.belt.watchdog_tripped else "",
        )

    async def reset_fault(self) -> None:
        self.belt.reset(self._now())
