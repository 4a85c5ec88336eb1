"""Live step counting: toe-offs and steps from incoming Frames, with a bounded delay.

The definitions are the offline scorer's (scoring.gait), applied to a sliding window of the
stream: the same gait joints (scoring.joints.find_gait_joints), the same event signal and
low-pass (``toe_offs_zeni`` or ``toe_offs_oconnor``, as ``params.event_method`` says), the
same extrema rule, the same progression axis (computed from every frame since the last reset,
as the offline code computes it from the whole take), and steps between consecutive
contralateral toe-offs with the stance side = the side of the closing toe-off.

The window (the last ``window_s``) is run through the offline detector every ``scan_s`` of
session time, and again at the moment a peak it saw becomes old enough: an event is accepted
once it lies at least ``margin_s`` before the window's right edge (closer to the edge the
zero-lag filter and the peak rule still see only half of the signal) and was not accepted
before (the same side within a quarter second is the same event). A toe-off is visible to
the detector well before ``margin_s`` has passed, so a scan sees it coming and the run that
accepts it happens at ``time_s + margin_s``, which is ``max_delay_s`` less a few frames:
an event is reported at most ``max_delay_s`` after it happened (session time: the frames'
``source_time``). One found later than that (the rare event the detector only sees once
more signal arrived) is dropped and counted in ``late_events``, never reported late.

For the first ``STARTUP_S`` (1.5 s) after a reset nothing is accepted: over less than a stride
and a half the signal's range, which the extrema rule measures prominence against, is not yet
the gait's. Frames are taken as they come, as the offline code takes a take's samples: a
dropped frame is a missing sample (the filter and the 0.5 s peak distance count samples), an
occluded joint keeps whatever position the source sent (NaN is bridged by ``fill_gaps`` as
offline); a gap longer than ``max_step_s`` or frame numbers going back restart the counter.

Plausibility as offline: a step's duration within ``min_step_s..max_step_s``, no run of more
than ``max_gap_frames`` dropped frames inside it, no missing (non-finite) sample; and the
duration outlier rule against the median of the side's recent plausible steps (the offline
code uses the median of the whole take, which a live counter cannot know yet).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from mocapbench.motion import Frame, MocapbenchError, Skeleton
from mocapbench.motion.rotations import quat_apply
from mocapbench.scoring.gait import (
    SIDES,
    StepDetectionError,
    toe_offs_oconnor,
    toe_offs_zeni,
)
from mocapbench.scoring.joints import find_gait_joints
from mocapbench.scoring.params import ScoringParameters

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

# gait points, in the order they are stored per sample
_POINTS = ("pelvis", "left_foot", "right_foot", "left_toe", "right_toe")
_RECENT_STEPS = 10  # plausible steps per side the running duration median is taken over
_SAME_EVENT_S = 0.25  # half the extrema rule's minimum distance between toe-offs of one foot
# the extrema rule measures prominence against the signal's range: over less than a stride
# and a half that range is not yet the gait's, and small bumps would pass for toe-offs
STARTUP_S = 1.5


@dataclass(frozen=True)
class LiveToeOff:
    """A toe-off at source frame ``frame_number`` (session time ``time_s``), reported when the
    frame at session time ``detected_s`` arrived."""

    side: str
    frame_number: int
    time_s: float
    detected_s: float


@dataclass(frozen=True)
class LiveStep:
    """One step between contralateral toe-offs; ``side`` is the stance side (the side of the
    closing toe-off), frames are source frame numbers, times session time."""

    side: str
    start_frame: int
    stop_frame: int
    start_s: float
    stop_s: float
    detected_s: float

    @property
    def duration(self) -> float:
        return self.stop_s - self.start_s


@dataclass(frozen=True)
class RejectedLiveStep:
    step: LiveStep
    reason: str


@dataclass(frozen=True)
class _Event:
    side: str
    sample: int  # absolute sample index since the last reset
    frame_number: int
    time_s: float


class StepCounterError(MocapbenchError):
    """Settings with which the step counter cannot keep its delay bound."""


class LiveStepCounter:
    """Toe-offs and steps of one subject's live stream, each reported within ``max_delay_s``.

    ``push`` every frame in arrival order; it returns the steps completed by that frame.
    ``toe_offs``, ``steps`` and ``rejected`` keep everything found (a log: ``reset`` forgets
    the pending state, not the log).
    """

    def __init__(
        self,
        skeleton: Skeleton,
        rate_hz: float,
        params: ScoringParameters | None = None,
        *,
        window_s: float = 4.0,
        max_delay_s: float = 0.5,
    ) -> None:
        if not rate_hz > 0:
            raise StepCounterError(f"step counter: rate must be positive, got {rate_hz}")
        self.params = params or ScoringParameters()
        self.rate_hz = float(rate_hz)
        self.skeleton = skeleton
        self.joints = find_gait_joints(skeleton, self.params.joints)
        self.max_delay_s = float(max_delay_s)
        self.window_s = float(window_s)
        period = 1.0 / self.rate_hz
        # acceptance runs are scheduled on frames, so they can be a frame (or a dropped
        # frame or two) late: keep that much of the delay budget in hand
        self.margin_s = self.max_delay_s - max(0.03, 3 * period)
        # a scan only has to see an event coming before its acceptance run is due; scans
        # half a margin apart keep the delay bound and the agreement with the offline steps
        # (tests/protocol/test_steps.py) with a quarter fewer detector runs than a third
        self.scan_s = min(0.25, self.margin_s / 2)
        if self.margin_s < 0.2:
            raise StepCounterError(
                f"step counter: max_delay_s {max_delay_s} s leaves {self.margin_s:.3f} s for "
                f"the signal after an event at {rate_hz:g} Hz; at least 0.2 s is needed"
            )
        if self.window_s < self.margin_s + 1.0:
            raise StepCounterError(
                f"step counter: window_s {window_s} s must be at least "
                f"{self.margin_s + 1.0:.2f} s (a stride plus the margin)"
            )
        self._window = max(8, round(self.window_s * self.rate_hz))
        # samples kept: the window, and every frame of the longest plausible step back
        # from the newest event that can still be accepted
        keep_s = max(self.window_s, self.params.max_step_s + self.max_delay_s + 0.5)
        self._keep = max(self._window, round(keep_s * self.rate_hz) + 2)
        self._capacity = 2 * self._keep
        self._joint_index = np.array(
            [
                self.joints.pelvis,
                self.joints.foot["left"],
                self.joints.foot["right"],
                self.joints.toe["left"] if not self.joints.toe_is_end["left"] else 0,
                self.joints.toe["right"] if not self.joints.toe_is_end["right"] else 0,
            ],
            dtype=np.int64,
        )
        self._foot_joints = np.array([self.joints.foot[s] for s in SIDES], dtype=np.int64)
        self._end_sides = [s for s in SIDES if self.joints.toe_is_end[s]]
        self._end_offsets = {
            s: np.asarray(skeleton.end_site_offsets[self.joints.toe[s]], dtype=np.float64)
            for s in self._end_sides
        }
        self.toe_offs: list[LiveToeOff] = []
        self.steps: list[LiveStep] = []
        self.rejected: list[RejectedLiveStep] = []
        self.late_events = 0
        self.startup_events = 0
        self.detector_runs = 0
        self.reset()

    # -- state ---------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the window, the pending toe-off and the axis (new stage, after a gap)."""
        cap = self._capacity
        self._points = np.empty((cap, len(_POINTS), 3))
        self._foot_orientation = np.empty((cap, 2, 4))
        self._time = np.empty(cap)
        self._frame = np.empty(cap, dtype=np.int64)
        self._finite = np.empty(cap, dtype=bool)
        self._base = 0  # absolute sample index of buffer row 0
        self._start_s: float | None = None  # session time of the first frame since reset
        self._count = 0  # rows used
        self._next_run_s = -np.inf  # session time of the next detector run
        self._last_event: _Event | None = None
        self._last_of_side: dict[str, _Event] = {}
        self._durations: dict[str, list[float]] = {s: [] for s in SIDES}
        # progression axis accumulators (see scoring.gait.progression_axis)
        self._axis_upto = 0  # absolute samples folded into the accumulators
        self._pelvis_first = np.full(2, np.nan)
        self._pelvis_last = np.full(2, np.nan)
        self._prev_foot: FloatArray | None = None  # nan_to_num'd foot xy (2 sides, 2)
        self._motion_n = 0
        self._motion_sum = np.zeros(2)
        self._motion_outer = np.zeros((2, 2))
        self._pointing_sum = np.zeros(2)
        self._pointing_n = np.zeros(2)

    # -- frames --------------------------------------------------------------------------
    def push(self, frame: Frame) -> list[LiveStep]:
        """Take one frame; the steps it completes (usually none, sometimes one)."""
        if not self._admit(frame.frame_number, frame.source_time):
            return []
        taken = self._take_rows(
            frame.position[None],
            frame.orientation[None],
            np.array([frame.source_time], dtype=np.float64),
            np.array([frame.frame_number], dtype=np.int64),
            0,
            1,
        )
        return [step for _, step in taken]

    def push_batch(self, frames: Sequence[Frame]) -> list[tuple[int, LiveStep]]:
        """Take a batch of frames in arrival order, exactly as ``push`` of each in turn would
        (the same detector runs at the same frames), with the rows copied per batch; the
        steps completed, each with the index in ``frames`` of the frame that completed it."""
        n = len(frames)
        if not n:
            return []
        numbers = np.fromiter((f.frame_number for f in frames), dtype=np.int64, count=n)
        times = np.fromiter((f.source_time for f in frames), dtype=np.float64, count=n)
        positions = np.stack([f.position for f in frames])
        orientations = np.stack([f.orientation for f in frames])
        # where a frame is not simply the next one (a duplicate, numbers going back, a long
        # gap) the check against the last row kept decides, one frame at a time
        irregular = np.flatnonzero(
            (numbers[1:] <= numbers[:-1]) | (np.diff(times) > self.params.max_step_s)
        )
        breaks = [*(int(k) + 1 for k in irregular), n]
        steps: list[tuple[int, LiveStep]] = []
        start = 0
        for stop in breaks:
            while start < stop:
                if not self._admit(int(numbers[start]), float(times[start])):
                    start += 1  # a duplicate: the next one is checked against the row kept
                    continue
                steps += self._take_rows(positions, orientations, times, numbers, start, stop)
                start = stop
        return steps

    def _admit(self, frame_number: int, source_time: float) -> bool:
        """Whether the frame goes on from the last row kept (False for a duplicate); numbers
        going back or a gap no step can span reset the counter first."""
        if not self._count:
            return True
        last_row = self._count - 1
        last_number = int(self._frame[last_row])
        if frame_number <= last_number:
            if frame_number == last_number:
                return False
            log.info("frame numbers went back (%d after %d): reset", frame_number, last_number)
            self.reset()
        elif source_time - self._time[last_row] > self.params.max_step_s:
            # no step can span this gap (its dropped frames reject it), and the filter
            # would smear across it: start afresh
            log.info("%.2f s without frames: reset", source_time - self._time[last_row])
            self.reset()
        return True

    def _take_rows(
        self,
        positions: FloatArray,
        orientations: FloatArray,
        times: FloatArray,
        numbers: NDArray[np.int64],
        start: int,
        stop: int,
    ) -> list[tuple[int, LiveStep]]:
        """Rows ``start:stop`` of a batch (each the next frame of the last), up to each
        detector run that falls due, that run, and on."""
        steps: list[tuple[int, LiveStep]] = []
        if self._start_s is None:
            self._start_s = float(times[start])
        while start < stop:
            if self._count == self._capacity:
                self._compact()
            end = min(stop, start + self._capacity - self._count)
            due = np.flatnonzero(~(times[start:end] < self._next_run_s))
            if due.size:
                end = start + int(due[0]) + 1
            rows = slice(self._count, self._count + end - start)
            self._points[rows] = positions[start:end, self._joint_index]
            if self._end_sides:
                self._foot_orientation[rows] = orientations[start:end, self._foot_joints]
            self._time[rows] = times[start:end]
            self._frame[rows] = numbers[start:end]
            # offline, a step with a non-finite local rotation is rejected; a local rotation
            # is finite exactly when the global ones of the joint and its parent are
            self._finite[rows] = np.isfinite(orientations[start:end]).all(axis=(1, 2))
            self._count = rows.stop
            if due.size:
                steps += [(end - 1, step) for step in self._detect(float(times[end - 1]))]
            start = end
        return steps

    def _compact(self) -> None:
        drop = self._count - self._keep
        for array in (self._points, self._foot_orientation, self._time, self._frame):
            array[: self._keep] = array[drop : self._count]
        self._finite[: self._keep] = self._finite[drop : self._count]
        self._base += drop
        self._count = self._keep

    def _fill_end_sites(self, start: int, stop: int) -> None:
        for k, side in enumerate(SIDES):
            if side in self._end_sides:
                foot = self._points[start:stop, 1 + k]
                rotated = quat_apply(
                    self._foot_orientation[start:stop, k],
                    np.broadcast_to(self._end_offsets[side], foot.shape),
                )
                self._points[start:stop, 3 + k] = foot + rotated

    def _update_axis(self) -> FloatArray:
        """Fold new samples into the axis accumulators; the axis as the offline code has it
        for the take so far."""
        start = self._axis_upto - self._base
        stop = self._count
        self._fill_end_sites(max(start, 0), stop)
        new = self._points[max(start, 0) : stop]
        self._axis_upto = self._base + stop
        pelvis = new[:, 0, :2]
        for k in range(2):
            finite = np.flatnonzero(np.isfinite(pelvis[:, k]))
            if finite.size:
                if not np.isfinite(self._pelvis_first[k]):
                    self._pelvis_first[k] = pelvis[finite[0], k]
                self._pelvis_last[k] = pelvis[finite[-1], k]
        feet = np.nan_to_num(new[:, 1:3, :2])  # (n, 2 sides, 2)
        if self._prev_foot is not None:
            feet_with_prev = np.concatenate([self._prev_foot[None], feet])
        else:
            feet_with_prev = feet
        if len(feet_with_prev) > 1:
            motion = np.diff(feet_with_prev, axis=0).reshape(-1, 2)
            self._motion_n += len(motion)
            self._motion_sum += motion.sum(axis=0)
            self._motion_outer += motion.T @ motion
        if len(feet):
            self._prev_foot = feet[-1].copy()
        pointing = (new[:, 3:5, :2] - new[:, 1:3, :2]).reshape(-1, 2)
        ok = np.isfinite(pointing)
        self._pointing_sum += np.where(ok, pointing, 0.0).sum(axis=0)
        self._pointing_n += ok.sum(axis=0)
        travel = self._pelvis_last - self._pelvis_first
        if np.all(np.isfinite(travel)) and np.linalg.norm(travel) > 1.0:
            return np.asarray(travel / np.linalg.norm(travel), dtype=np.float64)
        n = max(self._motion_n, 1)
        mean = self._motion_sum / n
        scatter = self._motion_outer - n * np.outer(mean, mean)
        _, vectors = np.linalg.eigh(scatter)
        axis = vectors[:, -1]
        with np.errstate(invalid="ignore", divide="ignore"):
            direction = self._pointing_sum / self._pointing_n
        if float(axis @ np.nan_to_num(direction)) < 0:
            axis = -axis
        return np.asarray(axis / np.linalg.norm(axis), dtype=np.float64)

    def _detect(self, now: float) -> list[LiveStep]:
        self._next_run_s = now + self.scan_s
        axis = self._update_axis()
        first = max(0, self._count - self._window)
        rows = slice(first, self._count)
        if self._count - first < 8:
            return []
        window = self._points[rows]
        points = {name: window[:, k] for k, name in enumerate(_POINTS)}
        self.detector_runs += 1
        try:
            if self.params.event_method == "zeni":
                found = toe_offs_zeni(points, axis, self.rate_hz, self.params)
            else:
                found = toe_offs_oconnor(points, self.rate_hz, self.params)
        except StepDetectionError:
            return []  # a gait joint not seen in the whole window: nothing to find yet
        times = self._time[rows]
        edge = times[-1] - self.margin_s
        new: list[_Event] = []
        next_run = now + self.scan_s
        for side in SIDES:
            previous = self._last_of_side.get(side)
            for index in found[side]:
                t = float(times[index])
                if previous is not None and t <= previous.time_s + _SAME_EVENT_S:
                    continue  # the event already reported (or one right before it)
                if t > edge + 1e-9:
                    next_run = min(next_run, t + self.margin_s)  # accept it then
                    continue
                row = first + int(index)
                new.append(_Event(side, self._base + row, int(self._frame[row]), t))
        self._next_run_s = next_run
        steps: list[LiveStep] = []
        startup = self._start_s is not None and now - self._start_s < STARTUP_S
        for event in sorted(new, key=lambda e: e.sample):
            if startup:
                self.startup_events += 1
                self._last_of_side[event.side] = event
                continue
            if now - event.time_s > self.max_delay_s + 1e-9 or (
                self._last_event is not None and event.sample <= self._last_event.sample
            ):
                self.late_events += 1
                self._last_of_side[event.side] = event  # do not find it again
                continue
            steps += self._accept(event, now)
        return steps

    # -- events and steps ----------------------------------------------------------------
    def _accept(self, event: _Event, now: float) -> list[LiveStep]:
        self.toe_offs.append(LiveToeOff(event.side, event.frame_number, event.time_s, now))
        previous, self._last_event = self._last_event, event
        self._last_of_side[event.side] = event
        if previous is None:
            return []
        step = LiveStep(
            side=event.side,
            start_frame=previous.frame_number,
            stop_frame=event.frame_number,
            start_s=previous.time_s,
            stop_s=event.time_s,
            detected_s=now,
        )
        if previous.side == event.side:
            return self._reject(step, "no contralateral toe-off between")
        reason = self._implausible(step, previous.sample, event.sample)
        if reason:
            return self._reject(step, reason)
        recent = self._durations[step.side]
        recent.append(step.duration)
        del recent[:-_RECENT_STEPS]
        median = float(np.median(recent))
        if abs(step.duration - median) > self.params.duration_tolerance * median:
            return self._reject(step, f"duration {step.duration:.3f} s vs median {median:.3f} s")
        self.steps.append(step)
        return [step]

    def _reject(self, step: LiveStep, reason: str) -> list[LiveStep]:
        self.rejected.append(RejectedLiveStep(step, reason))
        return []

    def _implausible(self, step: LiveStep, start: int, stop: int) -> str | None:
        p = self.params
        if not p.min_step_s <= step.duration <= p.max_step_s:
            return f"duration {step.duration:.3f} s outside {p.min_step_s}-{p.max_step_s} s"
        first, last = start - self._base, stop - self._base
        if first < 0:
            return "the step's first frames are no longer in the window"
        gaps = np.diff(self._frame[first : last + 1]) - 1
        if gaps.size and int(gaps.max()) > p.max_gap_frames:
            return f"{int(gaps.max())} dropped frames in a row inside the step"
        if not self._finite[first : last + 1].all():
            return "missing samples (unfilled occlusion) inside the step"
        return None
