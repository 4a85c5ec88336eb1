"""Steady-state detection: the belt counts as settled once its measured speed has stayed within a
tolerance of the target for a hold time. Pure (times are passed in), for the protocol engine.

The tolerance must exceed the device's speed quantisation (±0.08 km/h for 0.1-mph devices) and
its reading noise; foot strikes make the belt dip within each stride, so the hold time should
span a few strides.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class SteadyStateDetector:
    """Feed ``update(time_s, actual_kmh)``; it returns True while the belt is steady."""

    target_kmh: float
    tolerance_kmh: float = 0.15
    hold_s: float = 3.0

    def __post_init__(self) -> None:
        if self.tolerance_kmh <= 0 or self.hold_s < 0:
            raise ValueError("tolerance_kmh must be > 0 and hold_s >= 0")
        self._inside_since: float | None = None
        self._last_time: float | None = None

    def update(self, time_s: float, actual_kmh: float) -> bool:
        if self._last_time is not None and time_s < self._last_time:
            raise ValueError("time went backwards")
        self._last_time = time_s
        if abs(actual_kmh - self.target_kmh) <= self.tolerance_kmh:
            if self._inside_since is None:
                self._inside_since = time_s
        else:
            self._inside_since = None
        return self.steady

    @property
    def steady(self) -> bool:
        if self._inside_since is None or self._last_time is None:
            return False
        return self._last_time - self._inside_since >= self.hold_s

    @property
    def inside_since(self) -> float | None:
        """When the current unbroken run within tolerance began."""
        return self._inside_since

    def retarget(self, target_kmh: float) -> None:
        """A new target: steadiness has to be earned again."""
        self.target_kmh = target_kmh
        self._inside_since = None
