"""Intervals over steps: how far a measure would move with other steps of the same walk.

Resampling happens after the per-step stages (cutting, alignment, time warping): a resample is
a selection of the side's already-warped steps, and only the measures are computed again.

The resampling is a delete-d jackknife over blocks of consecutive steps (Shao & Wu 1989;
Künsch 1989 for blocks), not the textbook bootstrap with replacement:

* A resample with replacement holds about 63 % distinct steps, and a repeated step is an exact
  copy: PCA efficiency rises (fewer distinct rows span fewer components) and a fine-binned
  entropy falls (copies share every bin), so the spread of such resamples mixes in the count of
  distinct steps. Subsets without replacement have no copies.
* A resample keeps ``m`` of the ``n_b`` blocks (``d = n_b - m`` deleted, d = n_b / 5); for a
  smooth measure the subsets' variance is sigma^2 (1/m - 1/n_b), so their deviations from
  their mean, scaled by sqrt(m / d), have the variance of the estimate itself; added to the
  estimate they give the interval's percentiles. (Subsets have their own level — fewer steps:
  higher PCA efficiency, lower entropy — which the deviations leave out.)
* Steps are not independent (a walker's posture drifts over many steps, as people's does),
  so blocks of ``bootstrap_block_steps`` consecutive steps are kept or deleted together.

PCA efficiency per resample keeps the full sample's column scaling (unit variance over all
steps) and re-centres: its variances are then the eigenvalues of the centred sub-matrix of the
full steps x steps Gram matrix, computed once.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .measures import Histograms

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: the measures that carry an interval
INTERVAL_MEASURES = ("pca_efficiency", "entropy_bits", "sparc", "ldlj")


def resample_seed(seed: int, system: str, side: str) -> np.random.Generator:
    """A generator of its own for one system and side, reproducible from the parameters."""
    return np.random.default_rng([seed, zlib.crc32(system.encode()), zlib.crc32(side.encode())])


@dataclass(frozen=True)
class Selections:
    """The steps each resample keeps (rows of unequal length: blocks differ by one step) and
    the factor sqrt(m / d) that scales the resamples' deviations to the estimate's."""

    rows: list[IntArray]
    scale: float


def block_subsets(
    n_steps: int, resamples: int, block_steps: int, rng: np.random.Generator
) -> Selections:
    """Delete-d subsets of blocks of consecutive steps (d = a fifth of the blocks, >= 1)."""
    n_blocks = max(2, n_steps // max(1, block_steps))
    blocks = np.array_split(np.arange(n_steps), n_blocks)
    deleted = max(1, round(n_blocks / 5))
    kept = n_blocks - deleted
    keys = rng.random((resamples, n_blocks))
    chosen = np.sort(np.argsort(keys, axis=1)[:, :kept], axis=1)
    rows = [np.concatenate([blocks[b] for b in row]).astype(np.int64) for row in chosen]
    return Selections(rows, math.sqrt(kept / deleted))


def pca_replicates(gram: FloatArray, selections: Selections, n_components: int) -> FloatArray:
    """PCA efficiency of every selection of steps, from the full sample's Gram matrix of the
    standardised features (scoring.measures.pca_with_gram). NaN for a selection of at most
    ``n_components + 1`` steps: its components always explain everything (a zero-width
    interval that would claim certainty)."""
    out = np.full(len(selections.rows), np.nan)
    for r, rows in enumerate(selections.rows):
        if len(rows) <= n_components + 1:
            continue
        sub = gram[np.ix_(rows, rows)]
        # centring the selected rows: H G H with H = I - 11'/m
        sub = sub - sub.mean(axis=0) - sub.mean(axis=1)[:, None] + sub.mean()
        variance = np.clip(np.linalg.eigvalsh(sub)[::-1], 0.0, None)
        total = variance.sum()
        out[r] = variance[: min(n_components, len(variance))].sum() / total if total > 0 else 0.0
    return out


def entropy_replicates(histograms: Histograms, selections: Selections) -> FloatArray:
    """The reading's entropy (mean over its histograms) of every selection of steps."""
    n_steps = len(histograms.starts) - 1
    per_step = [
        histograms.shared_bin[histograms.starts[s] : histograms.starts[s + 1]]
        for s in range(n_steps)
    ]
    n_bins, n_histograms = len(histograms.histogram_of_bin), len(histograms.spread)
    full = np.bincount(histograms.shared_bin, minlength=n_bins)
    # c log2 c for every count a selection can reach (at most the full sample's)
    table = np.arange(int(full.max(initial=1)) + 1, dtype=np.float64)
    table[1:] *= np.log2(table[1:])
    out = np.empty(len(selections.rows))
    for r, rows in enumerate(selections.rows):
        n_samples = len(rows) * histograms.samples_per_step
        counts = np.bincount(np.concatenate([per_step[s] for s in rows]), minlength=n_bins)
        sums = np.bincount(
            histograms.histogram_of_bin, weights=table[counts], minlength=n_histograms
        )
        if histograms.concatenated:
            total = n_samples * n_histograms
            out[r] = math.log2(total) - sums.sum() / total
            continue
        bits = np.where(histograms.spread, math.log2(n_samples) - sums / n_samples, 0.0)
        out[r] = (bits + _bin_width_change(histograms, rows)).mean()
    return out


def _bin_width_change(histograms: Histograms, rows: IntArray) -> FloatArray:
    """What the selection's own bins would change, to first order (the delta method).

    A rule that derives the bins from the values (``pooled-joint-mm``: width = range /
    (1.5 n max|x|); ``per-dimension``: range / (1.5 n)) gives another set of steps other bins,
    because the extremes move. Counting the selection in the side's bins leaves that out; it
    comes back as the side's sensitivity dH/dlog2(width) times log2 of the width's ratio.
    """
    low = histograms.step_low[rows].min(axis=0)
    high = histograms.step_high[rows].max(axis=0)
    width = histograms.bin_width(low, high)
    full = histograms.bin_width(histograms.step_low.min(axis=0), histograms.step_high.max(axis=0))
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where((width > 0) & (full > 0), width / full, 1.0)
    return np.asarray(histograms.width_sensitivity * np.log2(ratio))


def mean_replicates(per_step: FloatArray, selections: Selections) -> FloatArray:
    """The mean of a per-step value (SPARC, LDLJ) over every selection, NaNs ignored."""
    out = np.full(len(selections.rows), np.nan)
    for r, rows in enumerate(selections.rows):
        picked = per_step[rows]
        picked = picked[np.isfinite(picked)]
        if picked.size:
            out[r] = picked.mean()
    return out


def spread_around(estimate: float, replicates: FloatArray, scale: float) -> FloatArray:
    """The estimate plus the replicates' deviations from their mean, scaled by ``scale``."""
    finite = replicates[np.isfinite(replicates)]
    if not np.isfinite(estimate) or finite.size == 0:
        return np.full_like(replicates, np.nan)
    return estimate + scale * (replicates - finite.mean())


def percentile_interval(replicates: FloatArray, level: float) -> tuple[float, float]:
    """The central ``level`` interval of the finite replicates (NaNs if none)."""
    finite = replicates[np.isfinite(replicates)]
    if finite.size == 0:
        return float("nan"), float("nan")
    tail = 100.0 * (1.0 - level) / 2.0
    low, high = np.percentile(finite, [tail, 100.0 - tail])
    return float(low), float(high)


@dataclass(frozen=True)
class Replicates:
    """Re-centred bootstrap replicates of one side's measures (same resample count each)."""

    values: dict[str, FloatArray]

    def interval(self, measure: str, level: float) -> tuple[float, float]:
        return percentile_interval(self.values[measure], level)


def superiority(
    mean_replicates_by_system: dict[str, dict[str, FloatArray]],
    sides: dict[str, dict[str, dict[str, float]]],
    level: float,
) -> dict[str, dict[str, dict[str, dict[str, float | list[float]]]]]:
    """Per measure and ordered pair (A, B): the share of paired replicates in which A is
    better than B (``probability``; ties count half), the difference A - B of the estimates
    and its interval. Empty for measures without replicates."""
    from .measures import HIGHER_IS_BETTER

    out: dict[str, dict[str, dict[str, dict[str, float | list[float]]]]] = {}
    names = list(mean_replicates_by_system)
    for measure, higher in HIGHER_IS_BETTER.items():
        table: dict[str, dict[str, dict[str, float | list[float]]]] = {}
        for a in names:
            for b in names:
                ra = mean_replicates_by_system[a].get(measure)
                rb = mean_replicates_by_system[b].get(measure)
                if a == b or ra is None or rb is None:
                    continue
                difference = ra - rb
                finite = difference[np.isfinite(difference)]
                if finite.size == 0:
                    continue
                better = finite > 0 if higher else finite < 0
                ties = finite == 0
                table.setdefault(a, {})[b] = {
                    "probability": float(better.mean() + 0.5 * ties.mean()),
                    "difference": sides[a]["mean"][measure] - sides[b]["mean"][measure],
                    "difference_interval": list(percentile_interval(finite, level)),
                }
        if table:
            out[measure] = table
    return out


def paper_selectivity_intervals(
    replicates: dict[str, dict[str, dict[str, FloatArray]]], level: float
) -> dict[str, dict[str, dict[str, float | list[float]]]]:
    """The paper's selectivity ratio per replicate (own |left - right| against the distance to
    the closest system's mean, each from replicate r): its interval and the share of
    replicates in which the system is selective (ratio >= 3)."""
    from .measures import PAPER_SELECTIVITY_FACTOR

    out: dict[str, dict[str, dict[str, float | list[float]]]] = {}
    names = list(replicates)
    for measure in INTERVAL_MEASURES:
        if len(names) < 2 or any(measure not in replicates[n]["mean"] for n in names):
            continue
        means = np.array([replicates[n]["mean"][measure] for n in names])  # (systems, R)
        for i, name in enumerate(names):
            own = np.abs(replicates[name]["left"][measure] - replicates[name]["right"][measure])
            distance = np.delete(np.abs(means - means[i]), i, axis=0).min(axis=0)
            with np.errstate(divide="ignore", invalid="ignore"):
                ratio = np.where(own > 0, distance / own, np.inf)
            finite = np.isfinite(distance)
            out.setdefault(measure, {})[name] = {
                "ratio_interval": list(percentile_interval(ratio[finite], level)),
                "selective_probability": float(
                    (ratio[finite] >= PAPER_SELECTIVITY_FACTOR).mean() if finite.any() else np.nan
                ),
            }
    return out
