"""The clock model and timing measures (scoring/timing.py) measured back from frames whose
timing is known: drift, a clock jump, a reset, delay and its jitter, drops and bursts are
injected, and the truth they were made from is the oracle."""

from __future__ import annotations

import numpy as np
import pytest

from mocapbench.scoring.timing import timing_table

RATE = 100.0
PERIOD = 1.0 / RATE
UNIX_T0 = 1_766_000_000.0  # the source clock reads Unix time (as A.R.T.'s ts2)
WALL_MINUS_MONOTONIC = UNIX_T0 - 5_000.0  # host monotonic 5000 s at the source's time 0


def synthetic_stream(
    *,
    seconds: float = 60.0,
    drift_ppm: float = 50.0,
    latency_s: float = 0.004,
    jump_at: int | None = 3000,
    jump_s: float = 0.25,
    seed: int = 0,
) -> dict[str, np.ndarray]:
    """Frames of a source whose clock runs ``drift_ppm`` fast against the host, sent
    ``latency_s`` plus a known random delay after exposure; frames 1000-1004 are dropped
    and frames 2000-2009 are held up and delivered in one wake-up with frame 2009."""
    rng = np.random.default_rng(seed)
    n = np.arange(int(seconds * RATE), dtype=np.int64)
    exposure_host = 5_000.0 + n * PERIOD / (1 + drift_ppm * 1e-6)  # host monotonic seconds
    extra = rng.uniform(0.0, 0.003, len(n))  # the delay above the least one
    tail = rng.random(len(n)) < 0.01
    extra[tail] += rng.exponential(0.005, tail.sum())
    extra[0] = 0.0  # the least delay is the latency itself
    burst = slice(2000, 2010)
    extra[burst] = exposure_host[2009] + extra[2009] - exposure_host[burst]
    host = exposure_host + latency_s + extra
    source = UNIX_T0 + n * PERIOD
    if jump_at is not None:
        source[jump_at:] += jump_s
    keep = np.ones(len(n), dtype=bool)
    keep[1000:1005] = False
    return {
        "frame": n[keep],
        "source": source[keep],
        "host_ns": np.round(host[keep] * 1e9).astype(np.int64),
        "extra": extra[keep],
    }


def table_of(stream: dict[str, np.ndarray], **kwargs: object):  # type: ignore[no-untyped-def]
    return timing_table(
        stream["frame"],
        stream["source"],
        stream["host_ns"],
        nominal_rate_hz=RATE,
        host_wall_minus_monotonic_s=WALL_MINUS_MONOTONIC,
        **kwargs,  # type: ignore[arg-type]
    )


def test_drift_jump_latency_and_jitter_are_measured_back() -> None:
    stream = synthetic_stream()
    table = table_of(stream)
    assert table.clock == "timestamp"
    assert table.drift_ppm == pytest.approx(50.0, abs=1.0)
    assert table.jumps == 1 and table.resets == 0
    first, second = table.segments
    assert (first.starts_with, second.starts_with) == ("start", "jump")
    assert second.first_frame == 3000
    assert second.jump_s == pytest.approx(0.25, abs=1e-6)
    assert first.offset_s + WALL_MINUS_MONOTONIC == pytest.approx(0.004, abs=5e-5)
    assert table.latency_floor_ms == pytest.approx(4.0, abs=0.05)
    truth = np.percentile(stream["extra"] * 1e3, [50, 95, 99])
    jitter = table.transport_jitter
    assert jitter is not None
    assert [jitter.p50_ms, jitter.p95_ms, jitter.p99_ms] == pytest.approx(truth, abs=0.05)
    assert jitter.max_ms == pytest.approx(stream["extra"].max() * 1e3, abs=0.05)
    assert table.latency is not None
    assert table.latency.p50_ms == pytest.approx(4.0 + truth[0], abs=0.05)


def test_drops_bursts_and_rates_are_counted() -> None:
    table = table_of(synthetic_stream())
    assert table.dropped == 5 and table.longest_gap_frames == 5
    assert table.duplicated == 0 and table.out_of_order == 0
    assert table.frames_per_wakeup_max == 10
    assert table.frames == 5995
    assert table.measured_rate_hz == pytest.approx(RATE * (1 + 50e-6), rel=2e-6)
    assert table.delivered_rate_hz == pytest.approx(5994 / table.duration_s)
    assert table.longest_gap_s > 5 * PERIOD
    inter = table.inter_arrival
    assert inter is not None and inter.p50_ms == pytest.approx(10.0, abs=0.5)


def test_a_negative_drift_and_a_reset() -> None:
    stream = synthetic_stream(drift_ppm=-120.0, jump_at=None, seed=3)
    half = len(stream["frame"]) // 2
    stream["frame"][half:] -= stream["frame"][half]  # the server restarted its numbering...
    stream["source"][half:] -= stream["source"][half] - UNIX_T0  # ...and its clock
    table = table_of(stream)
    assert table.resets == 1 and table.jumps == 0
    assert table.drift_ppm == pytest.approx(-120.0, abs=1.0)
    assert [s.starts_with for s in table.segments] == ["start", "reset"]


def test_without_timestamps_the_frame_numbers_are_the_clock() -> None:
    stream = synthetic_stream(jump_at=None)
    table = timing_table(
        stream["frame"], np.zeros(len(stream["frame"])), stream["host_ns"], nominal_rate_hz=RATE
    )
    assert table.clock == "frame_number"
    assert table.drift_ppm == pytest.approx(50.0, abs=1.0)
    assert table.latency is None and table.latency_floor_ms is None


def test_too_few_frames_or_no_clock_is_an_error() -> None:
    with pytest.raises(ValueError, match="too few"):
        timing_table([1, 2], [0.0, 0.01], [0, 10_000_000])
    with pytest.raises(ValueError, match="no source clock"):
        timing_table([1, 2, 3], [0.0, 0.0, 0.0], [0, 1, 2])
    with pytest.raises(ValueError, match="do not advance"):
        timing_table([1, 2, 3], [0.0, 0.01, 0.02], [0, 0, 0], nominal_rate_hz=RATE)


def test_a_time_scaled_stream_is_measured_in_host_seconds() -> None:
    """An emulator run k = 4 times faster stamps session time: the table takes source time
    four times slower, so the injected drift is still measured, not 300 % of it."""
    stream = synthetic_stream(jump_at=None)
    host = stream["host_ns"]
    fast = host[0] + (host - host[0]) // 4  # the same frames, arriving 4x as fast
    table = timing_table(
        stream["frame"], stream["source"], fast, nominal_rate_hz=RATE, time_scale=4
    )
    assert table.drift_ppm == pytest.approx(50.0, abs=2.0)
    assert table.nominal_rate_hz == 4 * RATE
    assert table.measured_rate_hz == pytest.approx(4 * RATE * (1 + 50e-6), rel=5e-6)


def test_a_short_segment_has_no_drift_of_its_own() -> None:
    """A jump 2 s before the end: its segment has 4 windows, too few for a robust slope of
    its own; the pooled drift still comes from both."""
    table = table_of(synthetic_stream(jump_at=5800))
    first, last = table.segments
    assert last.first_frame == 5800 and last.drift_ppm is None
    assert first.drift_ppm == pytest.approx(50.0, abs=1.0)
    assert table.drift_ppm == pytest.approx(50.0, abs=1.0)
