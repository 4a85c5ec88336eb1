"""What the pages show, shaped from the API's JSON (pure functions; the router fetches).

The web page reads the daemon only through its HTTP API (spec8), in-process: the router asks
``request.app`` over an ASGI transport, so a page shows exactly what a client of the API sees.
"""

from __future__ import annotations

import ipaddress
import math
import statistics
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

SIDES = ("left", "right", "mean")

#: measures shown per side, in this order, with their labels and how they are formatted
MEASURES: tuple[tuple[str, str, str], ...] = (
    ("pca_efficiency", "PCA efficiency (%)", "pct"),
    ("entropy_bits", "Shannon entropy (bits)", "num"),
    ("entropy_log2_n", "log2 N (entropy bound)", "num"),
    ("entropy_bins", "entropy bins", "int"),
    ("sparc", "SPARC", "num"),
    ("ldlj", "log dimensionless jerk", "num"),
    ("steps", "steps", "int"),
)
MEASURE_LABELS = {key: label for key, label, _ in MEASURES}

#: the states of a session (protocol.states.SessionState) for the history filter
STATES = (
    "idle",
    "checking",
    "ready",
    "ramping",
    "settling",
    "recording",
    "waiting",
    "pausing",
    "paused",
    "ramp_down",
    "scoring",
    "done",
    "aborted",
)
TERMINAL = ("done", "aborted")


def is_loopback(host: str | None) -> bool:
    """Whether a request came from this machine (127.0.0.0/8, ::1, or v4-mapped loopback)."""
    if not host:
        return False
    try:
        address = ipaddress.ip_address(host.split("%", 1)[0])
    except ValueError:
        return False
    if isinstance(address, ipaddress.IPv6Address) and address.ipv4_mapped is not None:
        address = address.ipv4_mapped
    return address.is_loopback


def fmt(value: Any, kind: str = "num") -> str:
    """A measure for a table: ``pct`` (a fraction as percent), ``int``, ``num``; — when absent."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "—"
    if not isinstance(value, int | float):
        return str(value)
    if kind == "pct":
        return f"{100 * value:.2f}"
    if kind == "int":
        return f"{round(value):d}"
    return f"{value:.4g}" if abs(value) >= 1e-3 or value == 0 else f"{value:.3e}"


def latest_score_sets(score_sets: Sequence[Mapping[str, Any]]) -> list[Mapping[str, Any]]:
    """The latest score set of each origin, newest first (a rescore replaces nothing)."""
    latest: dict[str, Mapping[str, Any]] = {}
    for score_set in score_sets:  # oldest first: a later set of an origin wins
        latest[str(score_set.get("origin"))] = score_set
    return sorted(latest.values(), key=lambda s: s.get("id") or 0, reverse=True)


def with_interval(score: Mapping[str, Any] | None, kind: str = "num") -> str:
    """A stored measure as ``value [low, high]`` when it carries an interval over steps."""
    if not score:
        return "—"
    text = fmt(score.get("value"), kind)
    low, high = score.get("low"), score.get("high")
    if low is None or high is None:
        return text
    return f"{text} [{fmt(low, kind)}, {fmt(high, kind)}]"


def measure_tables(score_set: Mapping[str, Any]) -> list[dict[str, Any]]:
    """Per stage (the pooled session first): rows of measure x side, formatted, each measure
    with its interval over steps where it has one."""
    by_stage: dict[tuple[int, str], dict[str, dict[str, Mapping[str, Any]]]] = {}
    for score in score_set.get("scores") or []:
        index = score.get("stage_index")
        where = (-1, "all stages (pooled)") if index is None else (int(index), str(score["stage"]))
        by_stage.setdefault(where, {}).setdefault(str(score["measure"]), {})[
            str(score.get("side") or "mean")
        ] = score
    tables = []
    for (_, name), values in sorted(by_stage.items()):
        rows: list[dict[str, str]] = []
        for key, label, kind in MEASURES:
            if key not in values:
                continue
            rows.append(
                {"measure": key, "label": label}
                | {side: with_interval(values[key].get(side), kind) for side in SIDES}
            )
        if "rejected_steps" in values:
            rows.append(
                {"measure": "rejected_steps", "label": "rejected steps"}
                | {
                    "left": "",
                    "right": "",
                    "mean": with_interval(values["rejected_steps"].get("mean"), "int"),
                }
            )
        tables.append({"stage": name, "rows": rows})
    return tables


def pooled_scores(score_set: Mapping[str, Any] | None) -> dict[str, dict[str, Mapping[str, Any]]]:
    """measure -> side -> stored score row (value, low, high) of the whole session."""
    out: dict[str, dict[str, Mapping[str, Any]]] = {}
    for score in (score_set or {}).get("scores") or []:
        if score.get("stage_index") is None and score.get("stage_id") is None:
            out.setdefault(str(score["measure"]), {})[str(score.get("side") or "mean")] = score
    return out


def pooled_measures(score_set: Mapping[str, Any] | None) -> dict[str, dict[str, float | None]]:
    """measure -> side -> value of the whole session (stage None)."""
    return {
        measure: {side: row.get("value") for side, row in sides.items()}
        for measure, sides in pooled_scores(score_set).items()
    }


def pooled_intervals(
    score_set: Mapping[str, Any] | None,
) -> dict[str, dict[str, tuple[float, float]]]:
    """measure -> side -> (low, high) of the whole session, where stored."""
    out: dict[str, dict[str, tuple[float, float]]] = {}
    for measure, sides in pooled_scores(score_set).items():
        for side, row in sides.items():
            low, high = row.get("low"), row.get("high")
            if low is not None and high is not None:
                out.setdefault(measure, {})[side] = (float(low), float(high))
    return out


def step_durations(
    steps: Iterable[Mapping[str, Any]], stages: Iterable[Mapping[str, Any]] = ()
) -> list[dict[str, Any]]:
    """Step durations per stage speed and side: count, mean, SD, min, max (seconds). A step
    stores the belt speed measured during it; it is grouped by its stage's nominal speed."""
    nominal = {stage.get("id"): stage.get("speed_kmh") for stage in stages}
    groups: dict[tuple[float, str], list[float]] = {}
    for step in steps:
        start, stop = step.get("start_s"), step.get("stop_s")
        if start is None or stop is None:
            continue
        if step.get("rejected"):
            continue
        speed = float(nominal.get(step.get("stage_id")) or step.get("belt_kmh") or 0.0)
        groups.setdefault((speed, str(step.get("side"))), []).append(float(stop) - float(start))
    rows = []
    for (speed, side), values in sorted(groups.items()):
        rows.append(
            {
                "speed_kmh": f"{speed:g}",
                "side": side,
                "n": len(values),
                "mean": f"{statistics.fmean(values):.3f}",
                "sd": f"{statistics.stdev(values):.3f}" if len(values) > 1 else "—",
                "min": f"{min(values):.3f}",
                "max": f"{max(values):.3f}",
            }
        )
    return rows


def health_rows(
    recordings: Iterable[Mapping[str, Any]], time_scale: float = 1.0
) -> list[dict[str, Any]]:
    """Stream health stored with each recording (its host rate in session time, as the
    engine judges it: divided by the session's ``time_scale``)."""
    rows = []
    for rec in recordings:
        health = rec.get("health") or {}
        if not health:
            continue
        frames = int(health.get("frames") or 0)
        dropped = int(health.get("dropped") or 0)
        expected = frames + dropped
        rows.append(
            {
                "path": rec.get("path"),
                "format": rec.get("format"),
                "frames": frames,
                "dropped": dropped,
                "drop_pct": f"{100 * dropped / expected:.2f}" if expected else "0.00",
                "duplicates": health.get("duplicates", "—"),
                "out_of_order": health.get("out_of_order", "—"),
                "malformed": health.get("malformed", "—"),
                "rate_hz": fmt(health["rate_hz"] / time_scale)
                if isinstance(health.get("rate_hz"), int | float)
                else "—",
                "latency_ms": fmt(1000 * health["latency_s"])
                if isinstance(health.get("latency_s"), int | float)
                else "—",
            }
        )
    return rows


def flatten(value: Any, prefix: str = "") -> list[tuple[str, str]]:
    """A nested settings/parameters document as sorted (dotted key, value) pairs."""
    if isinstance(value, Mapping):
        out: list[tuple[str, str]] = []
        for key in sorted(value):
            out += flatten(value[key], f"{prefix}.{key}" if prefix else str(key))
        return out
    if isinstance(value, list) and value and all(isinstance(v, Mapping) for v in value):
        out = []
        for i, item in enumerate(value):
            out += flatten(item, f"{prefix}[{i}]")
        return out
    return [(prefix, "—" if value is None else str(value))]


def system_names(sessions: Iterable[Mapping[str, Any]]) -> list[str]:
    return sorted({str(s["system"]) for s in sessions if s.get("system")})


def subject_codes(sessions: Iterable[Mapping[str, Any]]) -> list[str]:
    return sorted({str(s["subject"]) for s in sessions if s.get("subject")})


def time_scale_of(detail: Mapping[str, Any]) -> float:
    """The ``session.time_scale`` the session ran with (1 on real hardware)."""
    session = (detail.get("config") or {}).get("session") or {}
    value = session.get("time_scale", 1.0)
    return float(value) if isinstance(value, int | float) and value > 0 else 1.0


def session_label(detail: Mapping[str, Any]) -> str:
    return f"{detail.get('system')} (session {detail.get('id')})"
