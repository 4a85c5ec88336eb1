"""How the session engine judges the stream and the belt: its settings and their defaults.

Declared once, here: the daemon's ``[session]`` settings (daemon/settings.py) take their
defaults from :class:`EngineSettings`. A module of its own, light to import, because every
command line reads the settings and few need the engine.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from mocapbench.motion.errors import MocapbenchError

#: what a lost stream does (EngineSettings.stream_gap)
StreamGapPolicy = Literal["repeat", "abort"]
STREAM_GAP_POLICIES = ("repeat", "abort")


@dataclass(frozen=True)
class EngineSettings:
    """How the engine judges the stream and the belt. Times in wall seconds unless noted."""

    #: None: the source's ``rate_hz``, else estimated from the source's frame numbers and times
    nominal_rate_hz: float | None = None
    rate_tolerance: float = 0.05
    max_drop_fraction: float = 0.01
    check_duration_s: float = 2.0
    stream_lost_s: float = 1.0
    #: session time: no step this long while recording -> abort "step detection failing"
    max_step_gap_s: float = 3.0
    quality_every_steps: int = 20
    time_scale: float = 1.0
    #: session time: a belt that is not steady this long after its ramp -> abort
    settle_timeout_s: float = 60.0
    #: how often the belt is read back (settling, faults, speed during recording)
    belt_poll_s: float = 0.1
    progress_hz: float = 5.0
    #: session time kept before the first and after the last counted step of a stage
    stage_margin_s: float = 0.25
    #: the operator starts the session although a coordinate check is red (journaled)
    coordinate_override: bool = False
    #: a stream silent for ``stream_lost_s`` (or whose numbering restarts in a stage):
    #: "repeat" waits for it, the belt running on, and repeats the stage from zero steps once
    #: the stream is back and healthy for ``check_duration_s``; "abort" ends the session
    stream_gap: StreamGapPolicy = "repeat"
    #: wall seconds a lost stream may take to come back healthy before the session aborts
    stream_gap_limit_s: float = 20.0
    #: how often one stage may be started again after a lost stream
    max_stage_repeats: int = 2

    def __post_init__(self) -> None:
        if self.stream_gap not in STREAM_GAP_POLICIES:
            raise MocapbenchError(
                f"engine settings: stream_gap must be one of {', '.join(STREAM_GAP_POLICIES)}, "
                f"got {self.stream_gap!r}"
            )
        if self.max_stage_repeats < 0:
            raise MocapbenchError("engine settings: max_stage_repeats must be >= 0")
        positive = {
            "stream_gap_limit_s": self.stream_gap_limit_s,
            "rate_tolerance": self.rate_tolerance,
            "max_drop_fraction": self.max_drop_fraction,
            "check_duration_s": self.check_duration_s,
            "stream_lost_s": self.stream_lost_s,
            "max_step_gap_s": self.max_step_gap_s,
            "time_scale": self.time_scale,
            "settle_timeout_s": self.settle_timeout_s,
            "belt_poll_s": self.belt_poll_s,
            "progress_hz": self.progress_hz,
        }
        for key, value in positive.items():
            if not (math.isfinite(value) and value > 0):
                raise MocapbenchError(f"engine settings: {key} must be > 0, got {value}")
        if self.nominal_rate_hz is not None and not self.nominal_rate_hz > 0:
            raise MocapbenchError("engine settings: nominal_rate_hz must be > 0")
        if self.quality_every_steps <= 0 or self.stage_margin_s < 0:
            raise MocapbenchError(
                "engine settings: quality_every_steps must be > 0 and stage_margin_s >= 0"
            )


DEFAULT_ENGINE_SETTINGS = EngineSettings()
