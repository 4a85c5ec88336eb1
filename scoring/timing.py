"""The timing half of the paper's Table 1, measured from a recording: a clock model of the
source against the host, the transport delay above it, and the update rate.

Pure numpy on three arrays every recorded frame carries (source frame number, source time,
host monotonic receive time); no I/O, no clocks. docs/timing.md gives every choice and why.

**The clock model.** ``d = host - source`` is the clock offset plus the transport delay of each
frame. Delay is never negative and its small values recur (a frame that met no queue), so the
*lower envelope* of ``d`` over host time is the clock offset line and everything above it is
delay jitter (Paxson 1998; Moon, Skelly & Towsley 1999). The envelope is estimated as the
Theil-Sen line through the minimum of ``d`` in each window of host time: the window minimum
keeps the least-delayed frame of each window, and Theil-Sen (median of pairwise slopes) does
not follow the few windows whose every frame was delayed (a burst), where a least-squares fit
of all points would estimate offset plus mean delay and bend with every burst. Slopes are
pooled over the clock segments (a jump or a reset cuts a segment; each keeps its own offset).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: a frame number this far below the newest starts a new numbering (as stream health does)
RESET_FRAMES = 100
#: a source time that disagrees with the frame count by more than this many periods is a jump
JUMP_PERIODS = 0.5
#: frames arriving within this fraction of a period of the previous one share one wake-up
BURST_PERIODS = 0.1
#: the window of host time over which the lower envelope takes one minimum
WINDOW_S = 0.5
WINDOW_MIN_FRAMES = 20
MIN_SEGMENT_WINDOWS = 10  # a segment's own drift needs this many window minima
MAX_WINDOWS = 1500  # Theil-Sen is quadratic in windows: longer recordings get longer windows
#: a source clock within this of the host's wall clock is read as Unix time (DTrack ts2)
EPOCH_TOLERANCE_S = 86_400.0


@dataclass(frozen=True)
class ClockSegment:
    """One stretch of the source clock without a jump or reset, and its envelope line."""

    first_frame: int
    last_frame: int
    frames: int
    start_host_s: float  # host seconds from the first frame of the recording
    duration_s: float
    offset_s: float  # host - source on the envelope at the segment's first frame
    drift_ppm: float | None  # its own Theil-Sen slope (None: < 10 windows); the table pools
    starts_with: str  # "start", "jump" or "reset"
    jump_s: float | None  # source time step at a jump, beyond what the frame count explains


@dataclass(frozen=True)
class Distribution:
    """Quantiles of a sample, in milliseconds."""

    count: int
    p50_ms: float
    p95_ms: float
    p99_ms: float
    max_ms: float
    mean_ms: float

    @staticmethod
    def of(values_s: FloatArray) -> Distribution | None:
        if len(values_s) == 0:
            return None
        ms = np.asarray(values_s, dtype=np.float64) * 1e3
        p50, p95, p99 = np.percentile(ms, [50, 95, 99])
        return Distribution(
            len(ms), float(p50), float(p95), float(p99), float(ms.max()), float(ms.mean())
        )


@dataclass(frozen=True)
class TimingTable:
    """The timing measures of one stream (see docs/timing.md for each)."""

    frames: int
    duration_s: float
    clock: str  # "timestamp" (the vendor's source time) or "frame_number" (number / rate)
    nominal_rate_hz: float | None
    source_period_s: float  # median source-time step per frame number
    drift_ppm: float  # source clock rate against the host's monotonic clock, minus one
    residual_mad_ms: float  # spread of the window minima about the envelope (1.4826 MAD)
    residual_max_ms: float
    segments: list[ClockSegment]
    jumps: int
    resets: int
    transport_jitter: Distribution | None  # delay above the envelope
    latency: Distribution | None  # absolute, only when the source clock reads Unix time
    latency_floor_ms: float | None
    latency_note: str
    inter_arrival: Distribution | None  # host receive time differences
    frames_per_wakeup_mean: float
    frames_per_wakeup_max: int
    frames_in_bursts: float  # fraction of frames that arrived with another in one wake-up
    measured_rate_hz: float  # source frames per host second: (1 + drift) / source period
    delivered_rate_hz: float | None  # frames received per host second
    dropped: int
    duplicated: int
    out_of_order: int
    longest_gap_s: float
    longest_gap_frames: int  # frame numbers missing in the longest run of drops
    notes: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def _theil_sen_pooled(groups: Sequence[tuple[FloatArray, FloatArray]]) -> float:
    """The median of every pairwise slope within each group (groups share the slope only)."""
    slopes = []
    for x, y in groups:
        if len(x) < 2:
            continue
        i, j = np.triu_indices(len(x), k=1)
        dx = x[j] - x[i]
        keep = dx > 0
        slopes.append((y[j] - y[i])[keep] / dx[keep])
    pooled = np.concatenate(slopes) if slopes else np.empty(0)
    return float(np.median(pooled)) if len(pooled) else 0.0


def _window_minima(
    host_s: FloatArray, d: FloatArray, window_s: float
) -> tuple[FloatArray, FloatArray]:
    """Per window of host time: the host time and ``d`` of the frame with the smallest ``d``."""
    bins = np.floor((host_s - host_s[0]) / window_s).astype(np.int64)
    order = np.lexsort((d, bins))  # by window, then by d: the first of each window is its min
    first = np.ones(len(order), dtype=bool)
    first[1:] = bins[order][1:] != bins[order][:-1]
    picked = order[first]
    return host_s[picked], d[picked]


def _source_clock(
    frame: IntArray, source_time: FloatArray, nominal_rate_hz: float | None
) -> tuple[str, FloatArray, float]:
    """Which clock the source sends, its times, and its period per frame number."""
    steps = np.diff(frame)
    forward = steps > 0
    ds = np.diff(source_time)
    if forward.any() and np.isfinite(source_time).all() and np.any(ds[forward] != 0):
        period = float(np.median(ds[forward] / steps[forward]))
        if period > 0:
            return "timestamp", np.asarray(source_time, dtype=np.float64), period
    if nominal_rate_hz:
        period = 1.0 / nominal_rate_hz
        return "frame_number", frame.astype(np.float64) * period, period
    raise ValueError("the source sends no timestamps and no nominal rate: no source clock")


def _mean_period(frame: IntArray, source: FloatArray, starts: Sequence[int]) -> float:
    """Source seconds per frame number over whole segments: a Unix-time stamp as float64 is
    resolved to 0.24 us, so one step's difference is off by up to ~50 ppm of a 5 ms period;
    the span of a segment is not."""
    bounds = [*starts, len(frame)]
    seconds = numbers = 0.0
    for a, b in itertools.pairwise(bounds):
        seconds += float(source[b - 1] - source[a])
        numbers += float(frame[b - 1] - frame[a])
    return seconds / numbers if numbers > 0 and seconds > 0 else float(np.median(np.diff(source)))


def _cuts(
    frame: IntArray, source: FloatArray, period: float
) -> list[tuple[int, str, float | None]]:
    """Where a clock segment starts: (index, why, jump size)."""
    cuts: list[tuple[int, str, float | None]] = [(0, "start", None)]
    dn = np.diff(frame)
    excess = np.diff(source) - dn * period
    threshold = JUMP_PERIODS * period
    resets = dn < -RESET_FRAMES
    jumps = (dn > 0) & (np.abs(excess) > threshold)
    for i in np.flatnonzero(resets | jumps):
        if resets[i]:
            cuts.append((int(i) + 1, "reset", None))
        else:
            cuts.append((int(i) + 1, "jump", float(excess[i])))
    return cuts


def _frames_per_wakeup(host_s: FloatArray, period: float) -> tuple[float, int, float]:
    if len(host_s) < 2:
        return 1.0, 1, 0.0
    new = np.concatenate([[True], np.diff(host_s) > BURST_PERIODS * period])
    sizes = np.diff(np.concatenate([np.flatnonzero(new), [len(host_s)]]))
    return float(sizes.mean()), int(sizes.max()), float(sizes[sizes > 1].sum() / len(host_s))


def timing_table(
    frame_number: Sequence[int] | IntArray,
    source_time: Sequence[float] | FloatArray,
    host_time_ns: Sequence[int] | IntArray,
    *,
    nominal_rate_hz: float | None = None,
    host_wall_minus_monotonic_s: float | None = None,
    time_scale: float = 1.0,
) -> TimingTable:
    """The timing measures of frames in stream order.

    ``host_wall_minus_monotonic_s`` (the frames file's ``host_clock``: wall minus monotonic)
    places receive times on the wall clock; when the source time then reads Unix time (A.R.T.
    ``ts2``), the envelope offset is the least latency, given clocks synchronised (PTP/NTP).
    ``time_scale`` k: an emulated stream run k times faster than its session time (demo,
    tests); source time is taken as k times slower, so drift and rates are in host seconds.
    """
    frame = np.asarray(frame_number, dtype=np.int64)
    source_in = np.asarray(source_time, dtype=np.float64)
    host_ns = np.asarray(host_time_ns, dtype=np.int64)
    if not len(frame) == len(source_in) == len(host_ns):
        raise ValueError("frame_number, source_time and host_time_ns differ in length")
    if len(frame) < 3:
        raise ValueError(f"{len(frame)} frames: too few for a clock model (3 or more)")
    if host_ns[-1] <= host_ns[0]:
        raise ValueError("the host receive times do not advance: no host clock to model")
    nominal = float(nominal_rate_hz) if nominal_rate_hz and nominal_rate_hz > 0 else None
    notes: list[str] = []
    host_s = (host_ns - host_ns[0]) * 1e-9
    if not time_scale > 0:
        raise ValueError(f"time_scale must be > 0, got {time_scale}")
    clock, source, period = _source_clock(frame, source_in, nominal)
    if time_scale != 1.0:
        source = source[0] + (source - source[0]) / time_scale
        period /= time_scale
        nominal = None if nominal is None else nominal * time_scale
        notes.append(
            f"time scale {time_scale:g}: an emulated stream, source time taken {time_scale:g} "
            "times slower; rates are frames per host second"
        )
    cuts = _cuts(frame, source, period)
    if clock == "timestamp":
        period = _mean_period(frame, source, [c[0] for c in cuts])

    # the lower envelope per segment; slopes pooled over the segments
    window = WINDOW_S
    if len(frame) / max(host_s[-1] / window, 1.0) < WINDOW_MIN_FRAMES:
        window = WINDOW_MIN_FRAMES * max(host_s[-1], 1e-9) / len(frame)
    window = max(window, host_s[-1] / MAX_WINDOWS)
    d = host_s - (source - source[0])  # host - source, from the first frame
    bounds = [c[0] for c in cuts] + [len(frame)]
    minima = []
    for a, b in itertools.pairwise(bounds):
        minima.append(_window_minima(host_s[a:b], d[a:b], window))
    slope = _theil_sen_pooled(minima)
    slope_ppm = -slope * 1e6
    segments: list[ClockSegment] = []
    excess = np.empty(len(frame))
    residuals = []
    for (a, b), (mx, my), (_, why, jump) in zip(
        itertools.pairwise(bounds), minima, cuts, strict=True
    ):
        intercept = float(np.median(my - slope * mx))
        residuals.append(my - (intercept + slope * mx))
        excess[a:b] = d[a:b] - (intercept + slope * host_s[a:b])
        # a segment's own slope only from enough windows to be robust (one stall moves it)
        own = _theil_sen_pooled([(mx, my)]) if len(mx) >= MIN_SEGMENT_WINDOWS else None
        segments.append(
            ClockSegment(
                first_frame=int(frame[a]),
                last_frame=int(frame[b - 1]),
                frames=b - a,
                start_host_s=float(host_s[a]),
                duration_s=float(host_s[b - 1] - host_s[a]),
                offset_s=float(intercept + slope * host_s[a] + host_ns[0] * 1e-9 - source[0]),
                drift_ppm=None if own is None else float(-own * 1e6),
                starts_with=why,
                jump_s=jump,
            )
        )
    resid = np.concatenate(residuals)
    mad = float(1.4826 * np.median(np.abs(resid - np.median(resid)))) if len(resid) else 0.0

    # absolute latency: only a source clock that reads Unix time has an epoch to compare with
    latency = None
    floor_ms = None
    if host_wall_minus_monotonic_s is None:
        latency_note = "no host wall clock in the recording: absolute latency unknown"
    elif (
        clock == "timestamp"
        and abs(host_ns[0] * 1e-9 + host_wall_minus_monotonic_s - source[0]) < EPOCH_TOLERANCE_S
    ):
        first = segments[0]
        floor_s = first.offset_s + host_wall_minus_monotonic_s
        floor_ms = floor_s * 1e3
        latency = Distribution.of(floor_s + excess[: first.frames])
        latency_note = (
            "source clock reads Unix time: latency = host wall clock at receipt - source "
            "time, valid as far as the two clocks are synchronised (PTP/NTP)"
        )
    else:
        latency_note = (
            "the source clock has no common epoch with the host: only the delay above the "
            "least one (transport jitter) is measurable, not the least delay itself"
        )

    # arrivals and numbering
    dn = np.diff(frame)
    forward = dn > 0
    dropped = int((dn[(dn > 1)] - 1).sum())
    duplicated = int((dn == 0).sum())
    out_of_order = int(((dn < 0) & (dn >= -RESET_FRAMES)).sum())
    gap_frames = int((dn[forward] - 1).max()) if forward.any() else 0
    inter = np.diff(host_s)
    rate_period = 1.0 / nominal if nominal else period
    mean_wakeup, max_wakeup, in_bursts = _frames_per_wakeup(host_s, rate_period)
    # frames per host second from the clock model: the ends' delays do not enter it
    measured = (1.0 + slope_ppm * 1e-6) / period
    delivered = float((len(frame) - 1) / host_s[-1]) if host_s[-1] > 0 else None
    if clock == "frame_number":
        notes.append("no vendor timestamp: the source clock is frame number / nominal rate")
    return TimingTable(
        frames=len(frame),
        duration_s=float(host_s[-1]),
        clock=clock,
        nominal_rate_hz=nominal,
        source_period_s=period,
        drift_ppm=float(slope_ppm),
        residual_mad_ms=mad * 1e3,
        residual_max_ms=float(np.abs(resid).max() * 1e3) if len(resid) else 0.0,
        segments=segments,
        jumps=sum(1 for c in cuts if c[1] == "jump"),
        resets=sum(1 for c in cuts if c[1] == "reset"),
        transport_jitter=Distribution.of(excess),
        latency=latency,
        latency_floor_ms=floor_ms,
        latency_note=latency_note,
        inter_arrival=Distribution.of(inter),
        frames_per_wakeup_mean=mean_wakeup,
        frames_per_wakeup_max=max_wakeup,
        frames_in_bursts=in_bursts,
        measured_rate_hz=measured,
        delivered_rate_hz=delivered,
        dropped=dropped,
        duplicated=duplicated,
        out_of_order=out_of_order,
        longest_gap_s=float(inter.max()),
        longest_gap_frames=gap_frames,
        notes=notes,
    )
