"""A belt with inertia, its own ramp and a comm-loss watchdog: the physics behind every emulator.

Pure: time is passed in, so the sim driver, the Modbus, serial and CANopen emulators and the
tests all share one model of what a real belt does.

``time_scale`` k makes the motor k times faster than the clock it is given (demo and tests: the
belt reaches 4 km/h in 1/k of the time a real one needs), while the comm-loss watchdog is compared
with that clock unscaled: safety timeouts are always wall seconds.
"""

from __future__ import annotations

from dataclasses import dataclass

from .contract import KMH_PER_MPS, BeltState, TreadmillError


def check_time_scale(time_scale: float, what: str = "belt") -> float:
    """``time_scale`` as a float, or :class:`TreadmillError` unless it is finite and > 0."""
    value = float(time_scale)
    if not value > 0 or value == float("inf"):
        raise TreadmillError(f"{what}: time_scale must be > 0, got {time_scale!r}")
    return value


@dataclass
class BeltModel:
    """State of an emulated belt; call :meth:`advance` with the current time before reading it.

    ``accel_mps2`` is the drive's own acceleration (a real belt cannot change speed instantly);
    ``stop_decel_mps2`` its deceleration when stopping, also on a watchdog trip.
    ``time_scale`` k: the motor integrates k seconds per second of the given clock (the
    accelerations are nominal, in session time); ``watchdog_s`` stays in clock (wall) seconds.
    """

    accel_mps2: float = 1.0
    stop_decel_mps2: float = 1.5
    max_kmh: float = 20.0
    watchdog_s: float = 0.0  # 0 = off
    running: bool = False
    target_kmh: float = 0.0
    actual_kmh: float = 0.0
    fault: bool = False
    estop: bool = False
    watchdog_tripped: bool = False
    time_scale: float = 1.0
    _last_time: float | None = None
    _last_contact: float | None = None

    def __post_init__(self) -> None:
        self.time_scale = check_time_scale(self.time_scale)

    def advance(self, now: float) -> None:
        if self._last_time is None:
            self._last_time = now
        deadline = self._watchdog_deadline()
        if deadline is not None and deadline < now:
            # the watchdog fired in between: the belt has been stopping since then
            self._integrate(max(deadline, self._last_time))
            self.running = False
            self.watchdog_tripped = True
        self._integrate(now)

    def _watchdog_deadline(self) -> float | None:
        if not (self.running and self.watchdog_s > 0 and self._last_contact is not None):
            return None
        return self._last_contact + self.watchdog_s

    def _integrate(self, until: float) -> None:
        assert self._last_time is not None
        dt = max(0.0, until - self._last_time) * self.time_scale
        self._last_time = max(self._last_time, until)
        goal = self.target_kmh if self.running else 0.0
        rate = self.accel_mps2 if self.running else self.stop_decel_mps2
        step = rate * KMH_PER_MPS * dt
        if self.actual_kmh < goal:
            self.actual_kmh = min(goal, self.actual_kmh + step)
        else:
            self.actual_kmh = max(goal, self.actual_kmh - step)

    def contact(self, now: float) -> None:
        """The host said something that feeds the watchdog."""
        self.advance(now)
        self._last_contact = now

    def start(self, now: float) -> bool:
        """Start unless a fault or e-stop holds the belt; True when started."""
        self.advance(now)
        if self.fault or self.estop:
            return False
        self.running = True
        self.watchdog_tripped = False
        self._last_contact = now
        return True

    def stop(self, now: float) -> None:
        self.advance(now)
        self.running = False

    def set_target(self, kmh: float, now: float) -> None:
        self.advance(now)
        self.target_kmh = max(0.0, min(kmh, self.max_kmh))

    def trip(self, now: float, *, estop: bool = False) -> None:
        """A drive fault (or the operator's e-stop): the belt stops and stays stopped."""
        self.advance(now)
        self.running = False
        if estop:
            self.estop = True
        else:
            self.fault = True

    def reset(self, now: float) -> None:
        self.advance(now)
        self.fault = False
        self.estop = False
        self.watchdog_tripped = False

    @property
    def state(self) -> BeltState:
        if self.estop:
            return BeltState.ESTOP
        if self.fault:
            return BeltState.FAULT
        if self.running:  # a belt coasting down after a stop reads stopped
            return BeltState.RUNNING
        return BeltState.STOPPED

    @property
    def moving(self) -> bool:
        return self.actual_kmh > 0.0
