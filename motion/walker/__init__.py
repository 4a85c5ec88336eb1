"""The synthetic walker: a subject on a treadmill, as a Take or as an endless stream of Frames.

``synthesize`` follows a belt-speed schedule (e.g. 100 steps at 4 km/h, then 100 at 6 km/h,
with ramps between), ``stream_frames`` walks for ever at a speed that may change while it runs.
Both produce the canonical frame (metres, Z up), walking towards +X on a belt that carries the
feet towards -X, floor at z = 0. The gait model is in :mod:`mocapbench.motion.walker.gait`, the
skeletons in :mod:`mocapbench.motion.skeletons`, the per-system degradations in
:mod:`mocapbench.motion.degrade`.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..degrade import DegradationProfile, Degrader, degradation_profile, profile_names
from ..kinematics import forward_kinematics
from ..skeleton import SIDES, Skeleton
from ..skeletons import (
    Template,
    WalkerError,
    skeleton_names,
    skeleton_template,
    template,
    template_for,
)
from ..take import Frame, Take, TakeMeta
from .gait import LEFT, GaitEngine, Pose, cadence_steps_per_min

__all__ = [
    "BeltSchedule",
    "DegradationProfile",
    "Stage",
    "WalkerError",
    "belt_follower",
    "degradation_profile",
    "profile_names",
    "skeleton_names",
    "skeleton_template",
    "stream_frames",
    "synthesize",
]

log = logging.getLogger(__name__)

KMH = 1.0 / 3.6  # m/s per km/h
MAX_WALKING_KMH = 9.0  # faster than this people run; the model has no flight phase
LEAD_IN_S = 2.0  # walking before the first counted step, so detectors see whole strides
TAIL_S = 1.2  # walking after the last counted step, so its closing toe-off is detectable
CHUNK_S = 2.0
LIVE_CHUNK_S = 1.0  # frames a live stream poses at once (see _stream)


@dataclass(frozen=True)
class Stage:
    """Walk ``steps`` steps at ``speed_kmh`` once the belt has reached that speed."""

    speed_kmh: float
    steps: int

    def __post_init__(self) -> None:
        if not 0.5 <= self.speed_kmh <= MAX_WALKING_KMH:
            raise WalkerError(
                f"stage speed {self.speed_kmh} km/h is outside 0.5..{MAX_WALKING_KMH} km/h "
                "(the walker walks; it does not run)"
            )
        if self.steps < 1:
            raise WalkerError(f"a stage needs at least one step, got {self.steps}")


@dataclass(frozen=True)
class BeltSchedule:
    """Stages walked one after the other; the belt ramps between them at ``acceleration_ms2``."""

    stages: tuple[Stage, ...]
    acceleration_ms2: float = 0.2

    def __post_init__(self) -> None:
        if not self.stages:
            raise WalkerError("a belt schedule needs at least one stage")
        if not self.acceleration_ms2 > 0:
            raise WalkerError(f"belt acceleration must be positive, got {self.acceleration_ms2}")
        object.__setattr__(self, "stages", tuple(self.stages))

    @classmethod
    def of(cls, *stages: tuple[float, int], acceleration_ms2: float = 0.2) -> BeltSchedule:
        """``BeltSchedule.of((4, 100), (6, 100))``."""
        return cls(tuple(Stage(float(v), int(n)) for v, n in stages), acceleration_ms2)


class _ScheduleController:
    """Drives the belt through the stages, counting steps (toe-off to toe-off) as they come."""

    def __init__(self, schedule: BeltSchedule) -> None:
        self.schedule = schedule
        first = schedule.stages[0].speed_kmh * KMH
        self.knot_t: list[float] = [0.0]
        self.knot_v: list[float] = [first]
        self.stage = 0
        self.counted = -1  # -1: waiting for the stage's first toe-off
        self.stage_start = math.inf
        self.ready_at = LEAD_IN_S  # the stage may start counting from this time
        self.stages: list[dict[str, Any]] = []
        self.finished_at: float | None = None

    def speed(self, t: float) -> float:
        return float(np.interp(t, self.knot_t, self.knot_v))

    def on_toe_off(self, time: float, side: int) -> None:
        if self.finished_at is not None or time < self.ready_at:
            return
        if self.counted < 0:
            self.stage_start, self.counted = time, 0
            return
        self.counted += 1
        current = self.schedule.stages[self.stage]
        if self.counted < current.steps:
            return
        self.stages.append(
            {"speed_kmh": current.speed_kmh, "start_s": self.stage_start, "end_s": time,
             "steps": current.steps}
        )  # fmt: skip
        if self.stage + 1 == len(self.schedule.stages):
            self.finished_at = time
            return
        self.stage += 1
        nxt = self.schedule.stages[self.stage].speed_kmh * KMH
        ramp = abs(nxt - current.speed_kmh * KMH) / self.schedule.acceleration_ms2
        self.knot_t += [time, time + ramp]
        self.knot_v += [current.speed_kmh * KMH, nxt]
        self.ready_at = time + ramp
        self.counted = -1


def _resolve_template(skeleton: str | Skeleton) -> tuple[Template, Skeleton]:
    if isinstance(skeleton, Skeleton):
        return template_for(skeleton), skeleton
    chosen = template(skeleton)
    return chosen, chosen.skeleton


def _resolve_profile(profile: str | DegradationProfile) -> DegradationProfile:
    return degradation_profile(profile) if isinstance(profile, str) else profile


def _check_rate(rate_hz: float) -> None:
    if not 10.0 <= rate_hz <= 2000.0:
        raise WalkerError(f"frame rate must be within 10..2000 Hz, got {rate_hz}")


def synthesize(
    schedule: BeltSchedule,
    *,
    skeleton: str | Skeleton = "optitrack",
    rate_hz: float = 120.0,
    seed: int = 0,
    profile: str | DegradationProfile = "ideal",
) -> Take:
    """A take of the whole schedule: lead-in, every stage and ramp, and a short tail.

    ``meta.extra`` holds ``belt_speed_kmh`` (per frame), ``stages`` (the steady, counted parts:
    speed_kmh, start_s, end_s, steps, cadence_spm), the true gait events ``toe_off_s`` and
    ``heel_strike_s`` per side, ``seed``, ``profile`` and ``skeleton``.
    """
    _check_rate(rate_hz)
    chosen, skel = _resolve_template(skeleton)
    prof = _resolve_profile(profile)
    controller = _ScheduleController(schedule)
    engine = GaitEngine(
        chosen, skel, controller.speed, rate_hz, seed, on_toe_off=controller.on_toe_off
    )
    chunk = max(1, round(CHUNK_S * rate_hz))
    poses: list[Pose] = []
    start = 0
    while controller.finished_at is None or start / rate_hz <= controller.finished_at + TAIL_S:
        times = np.arange(start, start + chunk) / rate_hz
        poses.append(engine.pose(times))
        start += chunk
    assert controller.finished_at is not None
    end = controller.finished_at + TAIL_S
    pose = _concatenate(poses, end)
    for stage in controller.stages:
        stage["cadence_spm"] = cadence_steps_per_min(stage["speed_kmh"] * KMH, engine.body.leg)
    extra: dict[str, Any] = {
        "belt_speed_kmh": pose.belt_speed_ms / KMH,
        "stages": controller.stages,
        "seed": seed,
        "profile": prof.name,
        "skeleton": chosen.name,
        **_events(engine, float(pose.time[-1])),
    }
    meta = TakeMeta(system=prof.name, source="synthetic walker", rate_hz=rate_hz, extra=extra)
    take = Take(
        skeleton=skel,
        time=pose.time,
        frame=np.arange(len(pose.time), dtype=np.int64),
        root_position=pose.root_position,
        rotation=pose.rotation,
        valid=np.ones((len(pose.time), skel.n_joints), dtype=bool),
        meta=meta,
        local_translation=pose.local_translation,
    )
    return _degrader(prof, chosen, skel, rate_hz, seed).take(take)


def _degrader(
    profile: DegradationProfile, chosen: Template, skel: Skeleton, rate_hz: float, seed: int
) -> Degrader:
    # a floor-level root and end-effector joints (leaves without an End Site) carry no
    # rotation of their own
    has_child = {p for p in skel.parents if p >= 0} | set(skel.end_site_parents)
    fixed = [j for j in range(1, skel.n_joints) if j not in has_child]
    if chosen.roles.ground is not None:
        fixed.append(0)
    return Degrader(
        profile,
        skel,
        rate_hz,
        seed,
        pelvis_index=skel.index(chosen.roles.pelvis),
        fixed_joints=tuple(fixed),
    )


def _concatenate(poses: list[Pose], end: float) -> Pose:
    time = np.concatenate([p.time for p in poses])
    keep = time <= end + 1e-9

    def cat(name: str) -> Any:
        parts = [getattr(p, name) for p in poses]
        return None if parts[0] is None else np.concatenate(parts)[keep]

    return Pose(
        time=time[keep],
        root_position=cat("root_position"),
        rotation=cat("rotation"),
        local_translation=cat("local_translation"),
        belt_speed_ms=cat("belt_speed_ms"),
    )


def _events(engine: GaitEngine, end: float) -> dict[str, Any]:
    plan = engine.plan
    toe_off: dict[str, list[float]] = {s: [] for s in SIDES}
    for time, side in zip(plan.toe_offs, plan.sides, strict=True):
        if 0.0 <= time <= end:
            toe_off[SIDES[side]].append(time)
    strikes = {
        SIDES[side]: [c.strike for c in plan.contacts[side] if 0.0 <= c.strike <= end]
        for side in (LEFT, 1 - LEFT)
    }
    return {"toe_off_s": toe_off, "heel_strike_s": strikes}


def belt_follower(
    read_kmh: Callable[[], float], *, standing_kmh: float = 0.6
) -> Callable[[float], float]:
    """A speed function for :func:`stream_frames` that follows a live belt.

    ``read_kmh`` reads the belt now (e.g. ``SimTreadmill.actual_kmh`` or an emulated drive's
    ``actual_kmh``); the stream time argument is ignored. The walker cannot stand still (the
    gait model has no standing pose), so a stopped or slow belt is walked at ``standing_kmh``,
    and a belt faster than :data:`MAX_WALKING_KMH` at that limit (the walker does not run).
    """
    if not (math.isfinite(standing_kmh) and 0.0 < standing_kmh <= MAX_WALKING_KMH):
        raise WalkerError(
            f"standing_kmh must be within 0..{MAX_WALKING_KMH} km/h, got {standing_kmh}"
        )

    def speed(_t: float) -> float:
        value = float(read_kmh())
        if math.isnan(value):
            raise WalkerError("the belt reads NaN km/h")
        return min(max(value, standing_kmh), MAX_WALKING_KMH)

    return speed


def stream_frames(
    speed_kmh: float | Callable[[float], float] = 4.0,
    *,
    skeleton: str | Skeleton = "optitrack",
    rate_hz: float = 120.0,
    seed: int = 0,
    profile: str | DegradationProfile = "ideal",
) -> Iterator[Frame]:
    """Frames of a subject walking for ever, for emulated vendor servers.

    ``speed_kmh`` is a number or a function of the stream time in seconds (it is read about
    once per frame, up to about a second ahead, because the gait plans the next foot
    placement). Frames carry global poses; ``frame_number`` counts from 0 and skips where
    the profile drops frames; ``source_time`` is the stream time; ``host_time_ns`` is 0
    (no datagram was received).
    """
    _check_rate(rate_hz)
    chosen, skel = _resolve_template(skeleton)
    prof = _resolve_profile(profile)
    speed = speed_kmh if callable(speed_kmh) else (lambda _t, v=float(speed_kmh): v)

    def belt_ms(t: float) -> float:
        value = float(speed(max(t, 0.0)))
        if not 0.0 < value <= MAX_WALKING_KMH:
            raise WalkerError(f"stream speed must be within 0..{MAX_WALKING_KMH} km/h, got {value}")
        return value * KMH

    engine = GaitEngine(chosen, skel, belt_ms, rate_hz, seed, forget=True, follow_live_belt=True)
    degrader = _degrader(prof, chosen, skel, rate_hz, seed)
    return _stream(engine, skel, degrader, rate_hz)


def _stream(
    engine: GaitEngine, skel: Skeleton, degrader: Degrader, rate_hz: float
) -> Iterator[Frame]:
    # the walker hears of a new belt speed once per chunk (it then adapts within a step);
    # shorter chunks cost more per frame (193 us/frame at 1 s, 242 at 0.5 s, 329 at 0.25 s
    # of 250 Hz frames), CPU a station beside a browser and a daemon on 2 cores lacks
    chunk = max(1, round(LIVE_CHUNK_S * rate_hz))
    start = 0
    while True:
        frame_numbers = np.arange(start, start + chunk)
        pose = engine.pose(frame_numbers / rate_hz)
        start += chunk
        part = degrader.stream_chunk(pose, frame_numbers)
        positions, orientations = forward_kinematics(
            skel, part.root_position, part.rotation, part.local_translation
        )
        for i in range(len(part.frame)):
            yield Frame(
                frame_number=int(part.frame[i]),
                source_time=float(part.time[i]),
                host_time_ns=0,
                position=positions[i],
                orientation=orientations[i],
                valid=part.valid[i],
            )
