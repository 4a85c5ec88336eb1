"""The comparison page's figure, drawn from stored measures (no rescoring): PCA efficiency and
Shannon entropy per system and stance side, side by side (the paper's Fig. 2 layout, with the
Fig. 1 headline value beside it), each bar with its stored interval over steps as an error
bar. Matplotlib SVG like daemon/report.py."""

from __future__ import annotations

from collections.abc import Mapping

SIDES = ("left", "right")


Intervals = Mapping[str, Mapping[str, Mapping[str, tuple[float, float]]]]


def comparison_figure(
    systems: Mapping[str, Mapping[str, Mapping[str, float | None]]],
    intervals: Intervals | None = None,
) -> str:
    """``systems``: label -> measure -> side -> value (pooled measures of each session);
    ``intervals``: label -> measure -> side -> (low, high), where stored."""
    import matplotlib.pyplot as plt
    import numpy as np

    from mocapbench.daemon.report import _svg

    names = list(systems)
    x = np.arange(len(names))
    figure, (pca_axis, entropy_axis) = plt.subplots(1, 2, figsize=(11, 3.8))

    def values(measure: str, side: str) -> list[float]:
        out = []
        for name in names:
            value = systems[name].get(measure, {}).get(side)
            out.append(float("nan") if value is None else float(value))
        return out

    def error_bars(measure: str, side: str, scale: float = 1.0) -> np.ndarray | None:
        """Distances below and above each value (0 where no interval is stored; None, no
        error bars at all, when none is)."""
        bars = np.zeros((2, len(names)))
        found = False
        for k, (name, value) in enumerate(zip(names, values(measure, side), strict=True)):
            bounds = (intervals or {}).get(name, {}).get(measure, {}).get(side)
            if bounds is not None and np.isfinite(value):
                bars[:, k] = (max(0.0, value - bounds[0]), max(0.0, bounds[1] - value))
                found = True
        return bars * scale if found else None

    for offset, side in ((-0.2, "left"), (0.2, "right")):
        pca = [100 * v for v in values("pca_efficiency", side)]
        label = f"{side} stance"
        pca_axis.bar(
            x + offset,
            pca,
            width=0.38,
            yerr=error_bars("pca_efficiency", side, 100.0),
            capsize=3,
            label=label,
        )
        entropy_axis.bar(
            x + offset,
            values("entropy_bits", side),
            width=0.38,
            yerr=error_bars("entropy_bits", side),
            capsize=3,
            label=label,
        )
    pca_axis.set_ylabel("PCA efficiency (%)")
    pca_axis.set_title("explained variance of the first components")
    finite = [v for s in SIDES for v in values("pca_efficiency", s) if np.isfinite(v)]
    if finite:
        pca_axis.set_ylim(max(0.0, 100 * min(finite) - 2.0), 100.0)
    bound: list[float] = []
    for n in names:
        sides = [v for v in systems[n].get("entropy_log2_n", {}).values() if v is not None]
        bound.append(float(np.mean(sides)) if sides else float("nan"))
    if any(np.isfinite(bound)):
        entropy_axis.scatter(x, bound, marker="_", s=400, color="black", label="log2 N (bound)")
    entropy_axis.set_ylabel("Shannon entropy (bits)")
    entropy_axis.set_title("entropy (lower is better)")
    bits = [v for s in SIDES for v in values("entropy_bits", s) if np.isfinite(v)]
    if bits:
        top = max([*bits, *[b for b in bound if np.isfinite(b)]])
        entropy_axis.set_ylim(max(0.0, min(bits) - 1.0), top + 0.5)
    for axis in (pca_axis, entropy_axis):
        axis.set_xticks(x, names, rotation=10)
        axis.grid(axis="y", alpha=0.3)
        axis.legend(fontsize=8, loc="best")
    return _svg(figure)
