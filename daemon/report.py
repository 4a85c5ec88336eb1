"""One self-contained HTML report (inline SVG figures, no external files, works offline).

Figures as in Manns et al. 2016: cumulative explained variance against the number of
components per system and side (their Fig. 1) and entropy per system and side (Fig. 2); then
step durations, the measures, ranking and selectivity, the inputs and every parameter used.
"""

from __future__ import annotations

import html
import io
from collections.abc import Mapping
from typing import Any

import matplotlib

matplotlib.use("Agg")  # no display on a lab server
import matplotlib.pyplot as plt
import numpy as np

from .timing import timing_columns

SIDES = ("left", "right")

#: ``systems`` of a score document: system label -> its ``SystemScore.to_dict()`` (JSON-ready,
#: None for a value that is not finite), as a fresh score and a stored score set both give it
Systems = Mapping[str, Mapping[str, Any]]


def _svg(figure: Any) -> str:
    buffer = io.StringIO()
    # a fixed salt and no date: the same scores draw the same bytes (a stored report can be
    # compared with a fresh one)
    with matplotlib.rc_context({"svg.hashsalt": "mocapbench"}):
        figure.savefig(buffer, format="svg", bbox_inches="tight", metadata={"Date": None})
    plt.close(figure)
    text = buffer.getvalue()
    return text[text.index("<svg") :]


def _number(value: Any) -> float:
    return float("nan") if value is None else float(value)


def _measure(system: Mapping[str, Any], side: str, measure: str) -> float:
    return _number(system["measures"][side].get(measure))


def _bounds(system: Mapping[str, Any], side: str, measure: str) -> list[float]:
    found = (system.get("intervals") or {}).get(side, {}).get(measure)
    return [float("nan")] * 2 if found is None else [_number(v) for v in found]


def explained_variance_figure(
    systems: Systems, parameters: Mapping[str, Any], max_components: int = 20
) -> str:
    figure, axes = plt.subplots(1, 2, figsize=(10, 3.6), sharey=True)
    k = int(parameters["n_components"])
    for axis, side in zip(axes, SIDES, strict=True):
        for name, system in systems.items():
            ratio = np.array(
                [_number(v) for v in system["measures"][side]["explained_variance_ratio"]]
            )
            cumulative = np.cumsum(ratio)[:max_components] * 100
            (line,) = axis.plot(
                np.arange(1, len(cumulative) + 1), cumulative, marker="o", ms=3, label=name
            )
            _pca_error_bar(axis, system, side, k, line.get_color())
        axis.axvline(k, color="grey", lw=0.8, ls="--")
        axis.set_title(f"{side} stance")
        axis.set_xlabel("principal components")
        axis.grid(alpha=0.3)
    axes[0].set_ylabel("cumulative explained variance (%)")
    axes[1].legend(loc="lower right", fontsize=8)
    return _svg(figure)


def _pca_error_bar(axis: Any, system: Mapping[str, Any], side: str, k: int, color: str) -> None:
    """PCA efficiency's interval over steps, drawn at its component count on the curve."""
    bounds = _bounds(system, side, "pca_efficiency")
    if not np.all(np.isfinite(bounds)):
        return
    value = 100 * _measure(system, side, "pca_efficiency")
    below, above = max(0.0, value - 100 * bounds[0]), max(0.0, 100 * bounds[1] - value)
    axis.errorbar([k], [value], yerr=[[below], [above]], color=color, capsize=4, lw=1.2)


def entropy_figure(systems: Systems, parameters: Mapping[str, Any] | None = None) -> str:
    figure, axis = plt.subplots(figsize=(7, 3.4))
    names = list(systems)
    x = np.arange(len(names))
    for offset, side in ((-0.2, "left"), (0.2, "right")):
        values = np.array([_measure(systems[n], side, "entropy_bits") for n in names])
        bounds = np.array([_bounds(systems[n], side, "entropy_bits") for n in names]).reshape(
            len(names), 2
        )
        errors = np.nan_to_num(np.abs(bounds - values[:, None]).T)
        axis.bar(x + offset, values, width=0.38, yerr=errors, capsize=3, label=f"{side} stance")
    bound = [np.mean([_measure(systems[n], s, "entropy_log2_n") for s in SIDES]) for n in names]
    axis.scatter(x, bound, marker="_", s=400, color="black", label="log2 N (bound)")
    axis.set_xticks(x, names)
    axis.set_ylabel("Shannon entropy (bits)")
    low = min(min(_measure(systems[n], s, "entropy_bits") for s in SIDES) for n in names)
    axis.set_ylim(max(0.0, low - 1.0), float(max(bound)) + 0.5)
    axis.legend(fontsize=8)
    axis.grid(axis="y", alpha=0.3)
    return _svg(figure)


MEASURE_LABELS = {
    "pca_efficiency": "PCA efficiency (%)",
    "entropy_bits": "entropy (bits)",
    "sparc": "SPARC",
    "ldlj": "LDLJ",
}


def intervals_figure(systems: Systems) -> str:
    """Every measure per system and side with its interval over steps as an error bar."""
    figure, axes = plt.subplots(1, len(MEASURE_LABELS), figsize=(12, 3.2))
    names = list(systems)
    x = np.arange(len(names))
    for axis, (measure, label) in zip(axes, MEASURE_LABELS.items(), strict=True):
        scale = 100.0 if measure == "pca_efficiency" else 1.0
        for offset, side in ((-0.2, "left"), (0.0, "mean"), (0.2, "right")):
            values = np.array([_measure(systems[n], side, measure) for n in names]) * scale
            bounds = (
                np.array([_bounds(systems[n], side, measure) for n in names]).reshape(len(names), 2)
                * scale
            )
            errors = np.nan_to_num(np.abs(bounds - values[:, None]).T)
            axis.errorbar(x + offset, values, yerr=errors, fmt="o", ms=4, capsize=3, label=side)
        axis.set_xticks(x, names, rotation=20)
        axis.set_title(label, fontsize=9)
        axis.grid(axis="y", alpha=0.3)
    axes[0].legend(fontsize=7)
    return _svg(figure)


def durations_figure(systems: Systems, parameters: Mapping[str, Any] | None = None) -> str:
    figure, axis = plt.subplots(figsize=(7, 3.4))
    data, labels = [], []
    for name, system in systems.items():
        for side in SIDES:
            data.append([_number(v) for v in system["steps"]["durations_s"][side]])
            labels.append(f"{name}\n{side}")
    axis.boxplot(data, tick_labels=labels)
    axis.set_ylabel("step duration (s)")
    axis.grid(axis="y", alpha=0.3)
    return _svg(figure)


def _table(header: list[str], rows: list[list[Any]]) -> str:
    head = "".join(f"<th>{html.escape(str(h))}</th>" for h in header)
    body = "".join(
        "<tr>" + "".join(f"<td>{html.escape(_fmt(c))}</td>" for c in row) + "</tr>" for row in rows
    )
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _with_interval(system: Mapping[str, Any], side: str, measure: str, scale: float = 1.0) -> str:
    """``value [low, high]`` for a table cell, the value alone where there is no interval."""
    value = _fmt(scale * _measure(system, side, measure))
    bounds = _bounds(system, side, measure)
    if not np.isfinite(bounds).all():
        return value
    return f"{value} [{_fmt(scale * bounds[0])}, {_fmt(scale * bounds[1])}]"


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return "—" if not np.isfinite(value) else f"{value:.4f}"
    return str(value)


CSS = """
body{font-family:system-ui,sans-serif;margin:2rem auto;max-width:72rem;color:#1b1b1b;
line-height:1.4;padding:0 1rem}
h1{font-size:1.6rem}h2{font-size:1.2rem;margin-top:2rem;border-bottom:1px solid #ccc}
table{border-collapse:collapse;margin:.5rem 0;font-size:.9rem}
td,th{border:1px solid #bbb;padding:.25rem .5rem;text-align:right}
th{background:#eef}td:first-child,th:first-child{text-align:left}
svg{max-width:100%;height:auto}.note{color:#444;font-size:.9rem}
"""


def timing_section(timing: Mapping[str, Mapping[str, Any] | None]) -> list[str]:
    """Table 1 (measured): one column per system, side by side (docs/timing.md)."""
    labels, rows = timing_columns(timing)
    return [
        "<h2>Table 1 (measured)</h2>",
        _table(["measure", *labels], rows),
        "<p class='note'>The timing of each session's frames recording (checks, stages and "
        "pauses): the source clock against the host's monotonic receive clock, fitted as the "
        "Theil–Sen lower envelope of host − source time; jitter is the delay above it; "
        "absolute latency only where the source clock reads Unix time. docs/timing.md says "
        "how each number is computed and what the tests show it is good to.</p>",
    ]


def render_report(document: Mapping[str, Any]) -> str:
    """The report of a score document: the ``--json`` document of a score or a comparison,
    fresh or as a score set stored it (``daemon.stored_scores``)."""
    systems: Systems = document["systems"]
    parameters: Mapping[str, Any] = document["parameters"]
    measure_rows = []
    for name, system in systems.items():
        for side in ("left", "right", "mean"):
            steps = system["steps"][side] if side in SIDES else ""
            measure_rows.append(
                [
                    name,
                    side,
                    steps,
                    _with_interval(system, side, "pca_efficiency", 100.0),
                    _with_interval(system, side, "entropy_bits"),
                    _measure(system, side, "entropy_log2_n"),
                    int(_measure(system, side, "entropy_bins")),
                    _with_interval(system, side, "sparc"),
                    _with_interval(system, side, "ldlj"),
                ]
            )
    origin = document.get("origin", "")
    data = f" Data: {html.escape(origin)}." if origin else ""
    parts = [
        f"<h1>mocapbench report</h1><p class='note'>mocapbench {document['software']['version']}"
        f" — Manns, Otto &amp; Mauer (2016) measures; {len(systems)} system(s).{data}</p>",
        "<h2>Measures</h2>",
        _table(
            [
                "system",
                "side",
                "steps",
                "PCA efficiency (%)",
                "entropy (bits)",
                "log2 N",
                "bins",
                "SPARC",
                "LDLJ",
            ],
            measure_rows,
        ),
        f"<p class='note'>[low, high]: {100 * parameters['bootstrap_level']:g} % interval "
        "over steps "
        "(the error bars below). "
        "PCA efficiency: cumulative explained variance of the first "
        f"{parameters['n_components']} components (higher: more "
        "consistent steps). Entropy: lower is better; it cannot exceed log2 N.</p>",
    ]
    if "ranking" in document:
        parts.append("<h2>Ranking and selectivity</h2>")
        parts.append(
            _table(
                ["measure", "best → worst"],
                [[k, " > ".join(v)] for k, v in document["ranking"].items()],
            )
        )
        paper_rows = [
            [
                m,
                system,
                r["own_difference"],
                r["closest"],
                r["distance_to_closest"],
                r["ratio"],
                *(r.get("ratio_interval") or [float("nan")] * 2),
                r.get("selective_probability", float("nan")),
                "yes" if r["selective"] else "no",
            ]
            for m, per_system in (document.get("selectivity_paper") or {}).items()
            for system, r in per_system.items()
        ]
        parts.append(
            "<h3>Selectivity (the paper's): own left/right difference against the distance to "
            "the closest system; selective when the distance is at least 3 times larger</h3>"
        )
        parts.append(
            _table(
                [
                    "measure",
                    "system",
                    "own L/R diff.",
                    "closest",
                    "distance",
                    "ratio",
                    "ratio low",
                    "ratio high",
                    "P(selective)",
                    "selective",
                ],
                paper_rows,
            )
        )
        superiority_rows = [
            [m, a, b, r["probability"], r["difference"], *r["difference_interval"]]
            for m, table in (document.get("superiority") or {}).items()
            for a, row in table.items()
            for b, r in row.items()
        ]
        parts.append("<h3>How likely A beats B (resamples), and the difference A − B</h3>")
        parts.append(
            _table(["measure", "A", "B", "P(A better)", "A − B", "low", "high"], superiority_rows)
        )
        parts.append(
            "<h3>Pair statistic (ours): neighbours in rank order, distance against the larger "
            "left/right difference of the two; above 1 the two are told apart</h3>"
        )
        rows = [
            [
                m,
                r["system"],
                r["next"],
                r["distance"],
                r["left_right_difference"],
                r["ratio"],
                "yes" if r["selective"] else "no",
            ]
            for m, items in document["selectivity"].items()
            for r in items
        ]
        parts.append(
            _table(
                ["measure", "system", "next", "distance", "left/right diff.", "ratio", "selective"],
                rows,
            )
        )
    sources = document.get("score_sources") or {}
    if sources:
        parts.append("<h2>Where the scores come from</h2>")
        parts.append(_table(["system", "scores"], [[k, v] for k, v in sources.items()]))
    timing = document.get("timing") or {}
    if timing:
        parts += timing_section(timing)
    for label, rows in (document.get("live_vs_post_processed") or {}).items():
        parts.append(f"<h2>Live and post-processed: {html.escape(label)}</h2>")
        parts.append(
            _table(
                ["stage", "side", "measure", "live", "post-processed", "difference"],
                [
                    [
                        r["stage"],
                        r["side"] or "—",
                        r["measure"],
                        _number(r["live"]),
                        _number(r["post_processed"]),
                        _number(r["difference"]),
                    ]
                    for r in rows
                ],
            )
        )
    parts += [
        "<h2>Explained variance (Fig. 1)</h2>",
        explained_variance_figure(systems, parameters),
        "<p class='note'>Error bar at the dashed line: the interval of PCA efficiency.</p>",
        "<h2>Measures with their intervals over steps</h2>",
        intervals_figure(systems),
        f"<p class='note'>Error bars: {100 * parameters['bootstrap_level']:g} % intervals, "
        f"delete-d jackknife over blocks of {parameters['bootstrap_block_steps']} step(s), "
        f"{parameters['bootstrap_resamples']} resamples, seed {parameters['bootstrap_seed']}. "
        "They cover which "
        "steps of these walks were scored, not slow variation of the gait from one walk or "
        "session to the next (entropy's the least: see docs/scoring.md).</p>",
        "<h2>Entropy (Fig. 2)</h2>",
        entropy_figure(systems),
        "<h2>Step durations</h2>",
        durations_figure(systems),
        "<h2>Inputs</h2>",
        _table(
            ["file", "system", "frames", "rate (Hz)", "joints", "steps", "rejected"],
            [
                [
                    i["path"],
                    i["system"],
                    i["frames"],
                    i["rate_hz"],
                    i["joints"],
                    i["steps"],
                    i["rejected"],
                ]
                for i in document["inputs"]
            ],
        ),
        "<h2>Parameters</h2>",
        _table(["parameter", "value"], [[k, v] for k, v in document["parameters"].items()]),
    ]
    return (
        "<!doctype html><html lang='en'><head><meta charset='utf-8'>"
        "<meta name='viewport' content='width=device-width, initial-scale=1'>"
        f"<title>mocapbench report</title><style>{CSS}</style></head><body>"
        + "\n".join(parts)
        + "</body></html>"
    )
