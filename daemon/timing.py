"""Table 1 (measured) of a recording: the timing measures of ``scoring/timing.py`` computed
from a frames file, as the JSON document a score set stores and as text for the terminal.

The frames file is the only input (frame numbers, source times, host receive times and the
host clock of its header), so ``mocapbench timing FILE.mcf`` on a copied recording gives the
table the session stored.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mocapbench.adapters.capture.framefile import (
    FrameFileContent,
    FrameFileTimes,
    FrameMark,
    read_frame_times,
)
from mocapbench.motion import SOFTWARE_VERSION, Frame
from mocapbench.scoring.static import static_table
from mocapbench.scoring.timing import TimingTable, timing_table

from .results import json_ready

logger = logging.getLogger(__name__)

#: the key of the table in the frames recording's ``health`` (the recording row)
TIMING_KEY = "timing"
#: the frames file mark written when the belt first starts (the end of the static phase)
BELT_START = "belt_start"
#: how much of the time before the belt starts is the static phase (the latest part of it)
STATIC_S = 10.0


def wall_minus_monotonic_s(meta: Mapping[str, Any]) -> float | None:
    """Seconds from the host's monotonic clock to its wall clock when the file was made."""
    clock = meta.get("host_clock")
    if not isinstance(clock, Mapping):
        return None
    try:
        return (int(clock["time_ns"]) - int(clock["monotonic_ns"])) * 1e-9
    except (KeyError, TypeError, ValueError):
        return None


@dataclass(frozen=True)
class _Recording:
    """What the table reads of a frames file, however it was read."""

    names: list[str]
    meta: Mapping[str, Any]
    frame_number: np.ndarray[Any, np.dtype[np.int64]]
    source_time: np.ndarray[Any, np.dtype[np.float64]]
    host_time_ns: np.ndarray[Any, np.dtype[np.int64]]
    marks: list[FrameMark]
    frames: Callable[[int, int], list[Frame]]  # decode frames[start:stop]

    @staticmethod
    def of_content(content: FrameFileContent) -> _Recording:
        frames = content.frames
        return _Recording(
            list(content.skeleton.names),
            content.meta,
            np.fromiter((f.frame_number for f in frames), np.int64, len(frames)),
            np.fromiter((f.source_time for f in frames), np.float64, len(frames)),
            np.fromiter((f.host_time_ns for f in frames), np.int64, len(frames)),
            content.marks,
            lambda start, stop: frames[start:stop],
        )

    @staticmethod
    def of_times(times: FrameFileTimes) -> _Recording:
        return _Recording(
            list(times.skeleton.names),
            times.meta,
            times.frame_number,
            times.source_time,
            times.host_time_ns,
            times.marks,
            times.frames,
        )


def _timing_table(recording: _Recording) -> TimingTable:
    rate = recording.meta.get("rate_hz")
    return timing_table(
        recording.frame_number,
        recording.source_time,
        recording.host_time_ns,
        nominal_rate_hz=float(rate) if isinstance(rate, int | float) else None,
        host_wall_minus_monotonic_s=wall_minus_monotonic_s(recording.meta),
        time_scale=_time_scale(recording.meta),
    )


def recording_timing_table(content: FrameFileContent) -> TimingTable:
    """The timing measures over every frame of the recording (checks, stages, pauses)."""
    return _timing_table(_Recording.of_content(content))


def _time_scale(meta: Mapping[str, Any]) -> float:
    value = meta.get("time_scale", 1.0)
    return float(value) if isinstance(value, int | float) and value > 0 else 1.0


def _static(recording: _Recording, seconds: float) -> dict[str, Any]:
    mark = next((m for m in recording.marks if m.label == BELT_START), None)
    if mark is None:
        return {"error": "no belt_start mark: the recording has no static phase"}
    end = min(mark.frame_index, len(recording.host_time_ns))
    if end < 1:
        return {"error": "no frames before the belt started"}
    host = recording.host_time_ns[:end]
    t = (host - host[-1]) * 1e-9 * _time_scale(recording.meta)  # session s before the belt
    start = int(np.searchsorted(t, -seconds, side="right"))
    chosen = recording.frames(start, end)
    try:
        table = static_table(
            recording.names,
            t[start:end],
            np.stack([f.position for f in chosen]),
            np.stack([f.orientation for f in chosen]),
            np.stack([np.asarray(f.valid, dtype=bool) for f in chosen]),
        )
    except ValueError as exc:
        return {"error": str(exc)}
    return {"seconds_before_belt_start": seconds, **table.as_dict()}


def recording_static(content: FrameFileContent, seconds: float = STATIC_S) -> dict[str, Any]:
    """Spatial jitter and creep over the last ``seconds`` (session time) before the belt
    first started (the ``belt_start`` mark): the subject on the stopped belt during the
    checks. A recording without the mark has no static phase."""
    return _static(_Recording.of_content(content), seconds)


def _document(recording: _Recording) -> dict[str, Any]:
    document: dict[str, Any] = {"software_version": SOFTWARE_VERSION, "scope": "recording"}
    try:
        table = _timing_table(recording)
    except ValueError as exc:
        document["error"] = str(exc)
    else:
        document.update(table.as_dict())
    document["static"] = _static(recording, STATIC_S)
    return dict(json_ready(document))


def recording_timing(content: FrameFileContent) -> dict[str, Any]:
    """The JSON document of the recording's Table 1: the timing table (or why there is
    none) and, under ``static``, the static phase's spatial jitter and creep."""
    return _document(_Recording.of_content(content))


def frames_file_timing(path: Path) -> dict[str, Any]:
    """The timing document of a frames file on disk, read without decoding the poses it
    does not need (``FrameFileError`` for a file that cannot be read)."""
    return _document(_Recording.of_times(read_frame_times(path)))


def recording_file_timing(path: Path) -> dict[str, Any]:
    """``frames_file_timing``, but a file that cannot be read gives a document saying why
    (a session's end must not fail on its Table 1)."""
    try:
        return frames_file_timing(path)
    except Exception as exc:  # a damaged file, a bug: said in the table, logged
        logger.warning("%s: no timing table: %s", path, exc)
        return {"software_version": SOFTWARE_VERSION, "scope": "recording", "error": str(exc)}


def session_timing(detail: Mapping[str, Any]) -> dict[str, Any] | None:
    """The stored timing of a session (its live frames recording's row), None if none."""
    for recording in detail.get("recordings") or []:
        if recording.get("format") != "mcf" or recording.get("origin", "live") != "live":
            continue
        timing = (recording.get("health") or {}).get(TIMING_KEY)
        if isinstance(timing, Mapping):
            return dict(timing)
    return None


def _ms(value: Any, digits: int = 3) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def _quantiles(dist: Mapping[str, Any] | None) -> str:
    if not dist:
        return "-"
    return " / ".join(_ms(dist.get(k)) for k in ("p50_ms", "p95_ms", "p99_ms", "max_ms"))


def static_rows(static: Mapping[str, Any] | None) -> list[tuple[str, str]]:
    """The static phase's rows of Table 1 (measured)."""
    if not static:
        return []
    if "error" in static:
        return [("static phase", str(static["error"]))]
    rows = [
        (
            "static phase",
            f"{static['frames']} frames, {static['duration_s']:.1f} s before the belt started"
            + ("" if static["still"] else " (NOT STILL)"),
        ),
        (
            "spatial jitter (median joint: noise / sway)",
            f"{static['median_noise_mm']:.3f} mm, {static['median_noise_deg']:.3f} deg / "
            f"{static['median_sway_mm']:.3f} mm",
        ),
        ("creep (median joint)", f"{static['median_creep_mm_per_min']:.2f} mm/min"),
    ]
    for joint in static.get("joints") or []:
        rows.append(
            (
                f"static {joint['name']}: total / noise / sway; creep",
                f"{joint['total_mm']:.3f} / {joint['noise_mm']:.3f} / {joint['sway_mm']:.3f} mm, "
                f"{joint['total_deg']:.3f} / {joint['noise_deg']:.3f} deg; "
                f"{joint['creep_mm_per_min']:.2f} ± {joint['creep_se_mm_per_min']:.2f} mm/min",
            )
        )
    rows.append(("static note", str(static.get("note", ""))))
    return rows


def timing_rows(timing: Mapping[str, Any]) -> list[tuple[str, str]]:
    """Table 1 (measured) as (measure, value) rows, shared by the terminal and the report."""
    if "error" in timing:
        return [("not measured", str(timing["error"])), *static_rows(timing.get("static"))]
    nominal = timing.get("nominal_rate_hz")
    rows = [
        ("frames / host seconds", f"{timing['frames']} / {timing['duration_s']:.3f} s"),
        ("source clock", str(timing["clock"])),
        ("drift (source vs host monotonic)", f"{timing['drift_ppm']:+.2f} ppm"),
        (
            "clock model residual (MAD / max)",
            f"{_ms(timing['residual_mad_ms'])} / {_ms(timing['residual_max_ms'])} ms",
        ),
        ("clock jumps / resets", f"{timing['jumps']} / {timing['resets']}"),
        (
            "latency floor",
            "-"
            if timing.get("latency_floor_ms") is None
            else f"{timing['latency_floor_ms']:.3f} ms",
        ),
        ("latency p50 / p95 / p99 / max", f"{_quantiles(timing.get('latency'))} ms"),
        (
            "transport jitter above the floor p50 / p95 / p99 / max",
            f"{_quantiles(timing.get('transport_jitter'))} ms",
        ),
        ("inter-arrival p50 / p95 / p99 / max", f"{_quantiles(timing.get('inter_arrival'))} ms"),
        (
            "frames per wake-up (mean / max; share in bursts)",
            f"{timing['frames_per_wakeup_mean']:.2f} / {timing['frames_per_wakeup_max']}; "
            f"{100 * timing['frames_in_bursts']:.1f} %",
        ),
        (
            "update rate nominal / measured / delivered",
            f"{_ms(nominal, 2)} / {_ms(timing.get('measured_rate_hz'), 4)} / "
            f"{_ms(timing.get('delivered_rate_hz'), 2)} Hz",
        ),
        (
            "dropped / duplicated / out of order",
            f"{timing['dropped']} / {timing['duplicated']} / {timing['out_of_order']}",
        ),
        (
            "longest gap",
            f"{1e3 * timing['longest_gap_s']:.1f} ms "
            f"({timing['longest_gap_frames']} frames missing)",
        ),
    ]
    for segment in timing.get("segments") or []:
        jump = segment.get("jump_s")
        rows.append(
            (
                f"segment from frame {segment['first_frame']} ({segment['starts_with']})",
                f"{segment['frames']} frames, {segment['duration_s']:.3f} s, "
                + (
                    "drift too short to tell"
                    if segment["drift_ppm"] is None
                    else f"drift {segment['drift_ppm']:+.2f} ppm"
                )
                + ("" if jump is None else f", jump {1e3 * jump:+.3f} ms"),
            )
        )
    rows.append(("latency", str(timing.get("latency_note", ""))))
    rows += [("note", str(n)) for n in timing.get("notes") or []]
    return rows + static_rows(timing.get("static"))


def timing_columns(
    timings: Mapping[str, Mapping[str, Any] | None],
) -> tuple[list[str], list[list[str]]]:
    """Table 1 (measured) of several sessions side by side: the column labels, and one row
    per measure (the measure, then each session's value, "—" where it has none)."""
    columns = {
        label: dict(timing_rows(t))
        if t
        else {"not measured": "no timing stored (recorded before timing tables, or not live)"}
        for label, t in timings.items()
    }
    keys: list[str] = []
    for cells in columns.values():
        keys += [k for k in cells if k not in keys]
    return list(columns), [[k, *(c.get(k, "—") for c in columns.values())] for k in keys]


def timing_text(timing: Mapping[str, Any]) -> str:
    """Table 1 (measured) for a terminal."""
    rows = timing_rows(timing)
    width = max(len(k) for k, _ in rows)
    return "\n".join(["Table 1 (measured)"] + [f"  {k:<{width}}  {v}" for k, v in rows])
