"""Gait events and step cutting: toe-off detection, progression axis, steps and rejections.

A step runs from one foot's toe-off to the contralateral toe-off (Manns et al. 2016): right
stance = left toe-off to right toe-off, left stance the mirror. Both events are part of the
step (the end frame of one step is the first frame of the next).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from mocapbench.motion import MocapbenchError, Take, end_site_positions
from mocapbench.motion.skeleton import SIDES, Side

from .joints import GaitJoints, find_gait_joints
from .params import ScoringParameters
from .signals import butterworth_zero_lag, find_peaks

FloatArray = NDArray[np.float64]
OTHER: dict[Side, Side] = {"left": "right", "right": "left"}


class StepDetectionError(MocapbenchError):
    """A take in which steps cannot be found."""


@dataclass(frozen=True)
class Step:
    """Frames ``start..stop`` (inclusive) of one take; ``side`` is the stance side."""

    side: Side
    start: int
    stop: int
    start_time: float
    stop_time: float
    belt_speed_kmh: float | None = None

    @property
    def duration(self) -> float:
        return self.stop_time - self.start_time


#: ``take.meta.extra`` key: steps already decided (a live session's counted steps), which
#: ``cut_steps`` uses as they are instead of finding its own
SCORED_STEPS = "scored_steps"


@dataclass(frozen=True)
class GivenStep:
    """A step decided before scoring: frame indices ``start..stop`` of the take."""

    side: str
    start: int
    stop: int
    belt_speed_kmh: float | None = None


@dataclass(frozen=True)
class RejectedStep:
    side: Side
    start: int
    stop: int
    reason: str


@dataclass(frozen=True)
class StepCut:
    """The steps of one take, the rejected ones with their reason, and the events found."""

    steps: tuple[Step, ...]
    rejected: tuple[RejectedStep, ...]
    toe_offs: dict[Side, NDArray[np.int64]]
    progression_axis: FloatArray  # unit (2,) vector in the floor plane
    joints: GaitJoints

    def of_side(self, side: Side) -> list[Step]:
        return [s for s in self.steps if s.side == side]


# -- signals ----------------------------------------------------------------------------------


def fill_gaps(signal: FloatArray) -> FloatArray:
    """Linear interpolation over NaNs (occlusions), for event signals only."""
    out = np.array(signal, dtype=np.float64, copy=True)
    bad = ~np.isfinite(out)
    if bad.all():
        raise StepDetectionError("a joint needed for step detection is never visible")
    if bad.any():
        index = np.arange(len(out))
        out[bad] = np.interp(index[bad], index[~bad], out[~bad])
    return out


def lowpass(signal: FloatArray, rate_hz: float, cutoff_hz: float) -> FloatArray:
    """4th-order zero-lag Butterworth (see scoring.signals)."""
    return butterworth_zero_lag(signal, rate_hz, cutoff_hz, order=4)


def gait_points(take: Take, joints: GaitJoints) -> dict[str, FloatArray]:
    """Global positions (T, 3) of the pelvis and of each foot and toe."""
    positions, orientations = take.global_poses()
    points = {"pelvis": positions[:, joints.pelvis]}
    ends = None
    for side in SIDES:
        points[f"{side}_foot"] = positions[:, joints.foot[side]]
        if joints.toe_is_end[side]:
            if ends is None:
                ends = end_site_positions(take.skeleton, positions, orientations)
            points[f"{side}_toe"] = ends[:, joints.toe[side]]
        else:
            points[f"{side}_toe"] = positions[:, joints.toe[side]]
    return points


def progression_axis(points: dict[str, FloatArray]) -> FloatArray:
    """Walking direction in the floor plane (unit (2,) vector).

    Overground (the pelvis travels more than a metre): the pelvis's net displacement.
    On a treadmill: the principal axis of the feet's horizontal motion, pointing the way the
    toes point from the ankles.
    """
    pelvis = np.array([fill_gaps(points["pelvis"][:, k]) for k in range(2)]).T
    travel = pelvis[-1] - pelvis[0]
    if np.linalg.norm(travel) > 1.0:
        return travel / np.linalg.norm(travel)
    motion = np.vstack([np.diff(np.nan_to_num(points[f"{s}_foot"][:, :2]), axis=0) for s in SIDES])
    centred = motion - motion.mean(axis=0)
    _, vectors = np.linalg.eigh(centred.T @ centred)  # 2x2: principal axis of the motion
    axis = vectors[:, -1]
    pointing = np.nanmean(
        np.vstack([points[f"{s}_toe"][:, :2] - points[f"{s}_foot"][:, :2] for s in SIDES]), axis=0
    )
    if float(axis @ pointing) < 0:
        axis = -axis
    return np.asarray(axis / np.linalg.norm(axis), dtype=np.float64)


# -- toe-off detection --------------------------------------------------------------------------


def toe_offs_zeni(
    points: dict[str, FloatArray], axis: FloatArray, rate_hz: float, params: ScoringParameters
) -> dict[Side, NDArray[np.int64]]:
    """Zeni et al. 2008 coordinate method: toe-off = local minimum of (toe - pelvis) along
    the progression axis (the toe is furthest behind the pelvis as it leaves the floor)."""
    pelvis = np.array([fill_gaps(points["pelvis"][:, k]) for k in range(2)]).T @ axis
    out: dict[Side, NDArray[np.int64]] = {}
    for side in SIDES:
        toe = np.array([fill_gaps(points[f"{side}_toe"][:, k]) for k in range(2)]).T @ axis
        signal = lowpass(toe - pelvis, rate_hz, params.lowpass_hz)
        out[side] = _extrema(-signal, rate_hz)
    return out


def toe_offs_oconnor(
    points: dict[str, FloatArray], rate_hz: float, params: ScoringParameters
) -> dict[Side, NDArray[np.int64]]:
    """O'Connor et al. 2007 foot-velocity algorithm: toe-off = peak of the vertical velocity
    of the foot centre (midpoint of ankle and toe), which does not depend on the belt."""
    out: dict[Side, NDArray[np.int64]] = {}
    for side in SIDES:
        centre = 0.5 * (points[f"{side}_foot"][:, 2] + points[f"{side}_toe"][:, 2])
        height = lowpass(fill_gaps(centre), rate_hz, params.lowpass_hz)
        out[side] = _extrema(np.gradient(height) * rate_hz, rate_hz)
    return out


def _extrema(signal: FloatArray, rate_hz: float) -> NDArray[np.int64]:
    """Peaks at least 0.5 s apart (one per stride) standing out from the signal's range by a
    quarter of it; within 0.3 s of either end of the take a tenth is enough, because the
    signal there is cut before it can rise again on the far side of a true toe-off."""
    high, low = np.percentile(signal, [95, 5])
    spread = float(high - low)
    distance = max(1, int(0.5 * rate_hz))
    peaks, prominences = find_peaks(signal, distance=distance, prominence=0.1 * spread)
    edge = int(0.3 * rate_hz)
    near_end = (peaks < edge) | (peaks >= len(signal) - edge)
    keep = (prominences >= 0.25 * spread) | near_end
    return peaks[keep].astype(np.int64)


# -- steps --------------------------------------------------------------------------------------


def _given_steps(take: Take, given: list[GivenStep]) -> tuple[Step, ...]:
    steps = []
    for g in given:
        if g.side not in SIDES or not 0 <= g.start < g.stop < take.n_frames:
            raise StepDetectionError(f"given step {g} does not fit a take of {take.n_frames}")
        side: Side = "left" if g.side == "left" else "right"
        time = take.time
        steps.append(
            Step(side, g.start, g.stop, float(time[g.start]), float(time[g.stop]), g.belt_speed_kmh)
        )
    return tuple(steps)


def cut_steps(take: Take, params: ScoringParameters | None = None) -> StepCut:
    """Toe-offs of both feet, then steps between contralateral toe-offs, with rejections."""
    params = params or ScoringParameters()
    joints = find_gait_joints(take.skeleton, params.joints)
    points = gait_points(take, joints)
    axis = progression_axis(points)
    rate = take.rate_hz
    if params.event_method == "zeni":
        toe_offs = toe_offs_zeni(points, axis, rate, params)
    else:
        toe_offs = toe_offs_oconnor(points, rate, params)
    given = take.meta.extra.get(SCORED_STEPS)
    if given is not None:
        return StepCut(_given_steps(take, given), (), toe_offs, axis, joints)
    events = sorted([(int(f), side) for side in SIDES for f in toe_offs[side]])
    steps: list[Step] = []
    rejected: list[RejectedStep] = []
    belt = take.meta.extra.get("belt_speed_kmh")
    for (start, first_side), (stop, second_side) in itertools.pairwise(events):
        side: Side = second_side
        if first_side == second_side:
            rejected.append(RejectedStep(side, start, stop, "no contralateral toe-off between"))
            continue
        reason = _implausible(take, start, stop, params)
        if reason:
            rejected.append(RejectedStep(side, start, stop, reason))
            continue
        speed = None if belt is None else float(np.mean(np.asarray(belt)[start : stop + 1]))
        steps.append(
            Step(side, start, stop, float(take.time[start]), float(take.time[stop]), speed)
        )
    steps, outliers = _reject_duration_outliers(steps, params)
    return StepCut(tuple(steps), tuple(rejected + outliers), toe_offs, axis, joints)


def _implausible(take: Take, start: int, stop: int, params: ScoringParameters) -> str | None:
    duration = float(take.time[stop] - take.time[start])
    if not params.min_step_s <= duration <= params.max_step_s:
        return f"duration {duration:.3f} s outside {params.min_step_s}-{params.max_step_s} s"
    gaps = np.diff(take.frame[start : stop + 1]) - 1
    if gaps.size and int(gaps.max()) > params.max_gap_frames:
        return f"{int(gaps.max())} dropped frames in a row inside the step"
    # gap-filled samples (occluded, then filled by the vendor's software) are data; samples
    # with no value at all are not
    if not np.isfinite(take.rotation[start : stop + 1]).all():
        return "missing samples (unfilled occlusion) inside the step"
    return None


def _reject_duration_outliers(
    steps: list[Step], params: ScoringParameters
) -> tuple[list[Step], list[RejectedStep]]:
    """Per side and belt speed, steps far from the median duration are rejected."""
    kept: list[Step] = []
    rejected: list[RejectedStep] = []
    groups: dict[tuple[Side, float | None], list[Step]] = {}
    for step in steps:
        speed = None if step.belt_speed_kmh is None else round(step.belt_speed_kmh * 2) / 2
        groups.setdefault((step.side, speed), []).append(step)
    for (side, _), mine in groups.items():
        median = float(np.median([s.duration for s in mine]))
        for s in mine:
            if abs(s.duration - median) > params.duration_tolerance * median:
                rejected.append(
                    RejectedStep(
                        side,
                        s.start,
                        s.stop,
                        f"duration {s.duration:.3f} s vs median {median:.3f} s",
                    )
                )
            else:
                kept.append(s)
    kept.sort(key=lambda s: s.start)
    return kept, rejected
