"""Pacing shared by the vendor emulators: the time scale of an emulated system.

*Session time* is the time of the stream itself (frame number / nominal rate, the vendor's
timestamps); a ``time_scale`` k > 0 sends frame n at wall offset ``n / (rate_hz * k)`` while the
frames still carry the nominal rate and session-time stamps, so clients and the scorer see an
ordinary stream that simply arrives k times faster (the demo, tests).
"""

from __future__ import annotations

import math


def check_time_scale(time_scale: float, error: type[Exception], what: str) -> float:
    """``time_scale`` as a float; ``error`` (the vendor's error type) unless finite and > 0."""
    try:
        value = float(time_scale)
    except (TypeError, ValueError):
        raise error(f"{what}: time_scale must be a number > 0, got {time_scale!r}") from None
    if not (value > 0 and math.isfinite(value)):
        raise error(f"{what}: time_scale must be > 0, got {time_scale!r}")
    return value


def wall_period_ns(rate_hz: float, time_scale: float) -> int:
    """Wall nanoseconds between frames of a ``rate_hz`` stream run ``time_scale`` times faster."""
    return max(1, round(1e9 / (rate_hz * time_scale)))
