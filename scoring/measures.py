"""The measures: PCA efficiency, Shannon entropy (named readings), SPARC, LDLJ, selectivity
(the paper's per-system statistic and our pair statistic).

PCA efficiency (Manns et al. 2016): one row per step (its canonical-timeline frames
concatenated), columns centred and scaled to unit variance — columns whose standard deviation
is below ``near_constant_std`` are dropped first, since scaling them would turn rounding noise
into unit variance — then the cumulative explained variance of the first k components.

Shannon entropy, readings (the paper's bin rule is garbled; research notes, scoring.md §6):
* ``pooled-joint-mm`` (default, ours): per joint, the aligned and warped global positions in
  millimetres, each axis centred, all three axes of all frames of all steps of one side pooled
  in one histogram of B = ceil(1.5 * n_side * max|x|) bins over [min, max]; H in bits, mean
  over joints. n_side is the side's step count: under the protocol the factor is 150, not the
  paper's 300 (1.5 * 200 recorded steps).
* ``paper-concatenated`` (the paper's, ``--method paper``): every dimension of the §3.2 step
  vectors in its own histogram of ceil(1.5 * recorded steps * max|x|) bins, all bins
  concatenated into one distribution, one entropy.
* ``per-dimension``: every feature column (as for PCA, unit variance) in its own histogram of
  B = ceil(1.5 * n_steps) bins, H averaged over columns.
* ``fixed-width-mm``: as the default but with bins of a fixed width (``entropy_bin_width_mm``),
  which compares systems independently of their range.
The bound log2(N) (N = samples per histogram) and the bin count are always reported: with fine
bins H approaches log2(N), i.e. it then measures sample count more than quality.

SPARC and LDLJ follow Balasubramanian et al. (2012, 2015), written from their published
algorithm (padlevel 4, fc 10 Hz, amplitude threshold 0.05; LDLJ of a speed profile).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from .align import StepData
from .params import ScoringParameters

FloatArray = NDArray[np.float64]


# -- PCA ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PCAResult:
    efficiency: float  # cumulative explained variance of the first k components (fraction)
    explained_ratio: FloatArray  # per component
    components_needed: dict[float, int]  # threshold -> components to reach it
    n_steps: int
    n_columns: int
    dropped_columns: int


def feature_matrix(steps: Sequence[StepData], features: str) -> FloatArray:
    """One row per step: every canonical frame's values concatenated."""
    if features == "positions":
        rows = [s.positions.reshape(-1) for s in steps]
    else:
        rows = [
            np.concatenate([s.positions[:, 0], s.rotations.reshape(s.n_frames, -1)], axis=1).ravel()
            for s in steps
        ]
    return np.asarray(rows, dtype=np.float64)


def standardise(matrix: FloatArray, min_std: float) -> tuple[FloatArray, int]:
    """Columns centred and scaled to unit variance; near-constant columns dropped."""
    std = matrix.std(axis=0)
    keep = std > min_std
    centred = matrix[:, keep] - matrix[:, keep].mean(axis=0)
    return centred / std[keep], int((~keep).sum())


def pca_efficiency(matrix: FloatArray, params: ScoringParameters) -> PCAResult:
    return pca_with_gram(matrix, params)[0]


def pca_with_gram(matrix: FloatArray, params: ScoringParameters) -> tuple[PCAResult, FloatArray]:
    """PCA efficiency and the steps' Gram matrix of the standardised features (for resamples)."""
    scaled, dropped = standardise(matrix, params.near_constant_std)
    # variances along the components = eigenvalues of the steps' Gram matrix (n_steps^2, far
    # smaller than the thousands of columns), the squared singular values of ``scaled``
    gram = scaled @ scaled.T
    variance = np.clip(np.linalg.eigvalsh(gram)[::-1], 0.0, None)
    ratio = variance / variance.sum() if variance.sum() > 0 else np.zeros_like(variance)
    cumulative = np.cumsum(ratio)
    needed = {
        t: int(np.searchsorted(cumulative, t - 1e-12) + 1) for t in params.variance_thresholds
    }
    result = PCAResult(
        efficiency=float(cumulative[min(params.n_components, len(cumulative)) - 1]),
        explained_ratio=ratio,
        components_needed=needed,
        n_steps=matrix.shape[0],
        n_columns=scaled.shape[1],
        dropped_columns=dropped,
    )
    return result, gram


# -- entropy ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EntropyResult:
    bits: float  # mean over histograms
    log2_n: float  # bound: log2 of the samples per histogram
    bins: int  # median bin count over histograms
    reading: str
    per_histogram: tuple[float, ...]


def _bin_index(values: FloatArray, bins: int) -> tuple[NDArray[np.int64], bool]:
    """Each value's bin of ``bins`` equal bins over [min, max]; False if the range is empty."""
    low, high = float(values.min()), float(values.max())
    if high <= low or bins < 2:
        return np.zeros(values.shape, dtype=np.int64), False
    index = ((values - low) / (high - low) * bins).astype(np.int64)
    return np.minimum(index, bins - 1), True


def shannon_entropy(values: FloatArray, bins: int) -> float:
    """H = -sum p log2 p of ``values`` in ``bins`` equal bins over [min, max], in bits."""
    index, spread = _bin_index(values, bins)
    if not spread:
        return 0.0
    counts = np.bincount(index, minlength=bins)
    p = counts[counts > 0] / values.size
    return float(-(p * np.log2(p)).sum())


@dataclass(frozen=True)
class Histograms:
    """The histograms of one entropy reading, kept per step so that any selection of steps
    (a bootstrap resample) is counted again without re-binning.

    Every histogram receives ``samples_per_step`` samples from every step. A sample alone in
    its bin over all steps adds 1 * log2(1) = 0 to sum(c log2 c) in any selection, so only
    the samples of shared bins are kept: step ``s``'s are ``shared_bin[starts[s]:starts[s+1]]``
    (bins numbered across all histograms); ``histogram_of_bin`` says whose a bin is;
    ``spread[k]`` is False for a histogram whose values are all equal (its entropy is 0).
    """

    shared_bin: NDArray[np.int64]
    starts: NDArray[np.int64]  # (steps + 1,)
    histogram_of_bin: NDArray[np.int64]  # (shared bins,)
    samples_per_step: int
    spread: NDArray[np.bool_]  # (histograms,)
    bin_counts: tuple[int, ...]
    reading: str
    # per step and histogram, its lowest and highest value; the bin rule's width as a function
    # of a histogram's range; the side's dH/dlog2(bin width) per histogram (scoring.uncertainty)
    step_low: FloatArray = field(default_factory=lambda: np.zeros((0, 0)))
    step_high: FloatArray = field(default_factory=lambda: np.zeros((0, 0)))
    width_sensitivity: FloatArray = field(default_factory=lambda: np.zeros(0))
    bin_factor: float = 0.0  # B = ceil(bin_factor * max|x|) (0: B = fixed_bins)
    fixed_bins: int = 0  # B when the count does not follow the values (0: a fixed width)
    concatenated: bool = False  # one entropy over the bins of all histograms (the paper's)

    def bin_width(self, low: FloatArray, high: FloatArray) -> FloatArray:
        """Bin width of histograms whose values span [low, high] under this reading's rule
        (constant for a fixed width: no change)."""
        span = high - low
        if self.bin_factor > 0:
            return np.asarray(span / np.ceil(self.bin_factor * np.maximum(-low, high)))
        if self.fixed_bins > 0:
            return np.asarray(span / self.fixed_bins)
        return np.ones_like(span)

    def per_histogram_bits(self, selection: NDArray[np.int64] | None = None) -> FloatArray:
        """Entropy of every histogram over the selected steps (all when None), in bits."""
        n_steps = len(self.starts) - 1
        if selection is None:
            selection = np.arange(n_steps)
        ids = np.concatenate(
            [self.shared_bin[self.starts[s] : self.starts[s + 1]] for s in selection]
        )
        n_samples = len(selection) * self.samples_per_step
        counts = np.bincount(ids, minlength=len(self.histogram_of_bin)).astype(np.float64)
        counts[counts == 0] = 1.0  # log2(1) = 0: empty bins add nothing either
        sums = np.bincount(
            self.histogram_of_bin, weights=counts * np.log2(counts), minlength=len(self.spread)
        )
        if self.concatenated:  # one distribution over every histogram's bins
            total = n_samples * len(self.spread)
            return np.array([math.log2(total) - sums.sum() / total])
        # H = -sum (c/N) log2 (c/N) = log2 N - sum(c log2 c) / N
        return np.where(self.spread, math.log2(n_samples) - sums / n_samples, 0.0)

    def bits(self, selection: NDArray[np.int64] | None = None) -> float:
        return float(self.per_histogram_bits(selection).mean())


#: log2 steps of the bin width over which the entropy's sensitivity to it is measured
_WIDTH_STEP = 0.1


def _histograms(
    columns: list[FloatArray],
    bins: list[int],
    reading: str,
    samples_per_step: int,
    bin_factor: float = 0.0,
    fixed_bins: int = 0,
) -> Histograms:
    """``columns[k]`` is histogram k's values as ``(steps, samples_per_step)``."""
    ids, spread, offset = [], [], 0
    for values, count in zip(columns, bins, strict=True):
        index, has_spread = _bin_index(values, count)
        ids.append(index + offset)
        spread.append(has_spread)
        offset += max(count, 1)
    stacked = np.concatenate(ids, axis=1)  # (steps, samples of all histograms)
    full_counts = np.bincount(stacked.ravel(), minlength=offset)
    shared = full_counts > 1
    compact = np.cumsum(shared) - 1  # global bin -> number among the shared bins
    keep = shared[stacked]
    edges = np.cumsum([max(c, 1) for c in bins])
    sensitivity = np.zeros(len(columns))
    if bin_factor > 0 or fixed_bins > 0:  # a rule whose width follows the values
        for k, (values, count) in enumerate(zip(columns, bins, strict=True)):
            finer = shannon_entropy(values.ravel(), round(count * 2**_WIDTH_STEP))
            coarser = shannon_entropy(values.ravel(), round(count / 2**_WIDTH_STEP))
            sensitivity[k] = -(coarser - finer) / (2 * _WIDTH_STEP)
    return Histograms(
        shared_bin=compact[stacked[keep]].astype(np.int64),  # row-major: step by step
        starts=np.concatenate([[0], np.cumsum(keep.sum(axis=1))]).astype(np.int64),
        histogram_of_bin=np.searchsorted(edges, np.flatnonzero(shared), side="right").astype(
            np.int64
        ),
        samples_per_step=samples_per_step,
        spread=np.asarray(spread, dtype=bool),
        bin_counts=tuple(bins),
        reading=reading,
        step_low=np.stack([c.min(axis=1) for c in columns], axis=1),
        step_high=np.stack([c.max(axis=1) for c in columns], axis=1),
        width_sensitivity=sensitivity,
        bin_factor=bin_factor,
        fixed_bins=fixed_bins,
    )


PAPER_READING = "paper-concatenated"


def entropy_histograms(
    steps: Sequence[StepData], params: ScoringParameters, recorded_steps: int | None = None
) -> Histograms:
    """The histograms of ``params.entropy_reading`` over ``steps`` (bins fixed by all steps).

    ``recorded_steps``: the system's steps of both sides (the paper's "number of recorded
    steps"; ``len(steps)`` when not given), used by the ``paper-concatenated`` reading only.
    """
    n_steps = len(steps)
    reading = params.entropy_reading
    if reading == PAPER_READING:
        # every dimension of the §3.2 step vectors in its own histogram of
        # ceil(1.5 * recorded steps * max|x|) bins over [min, max]; one entropy over them all
        vectors = feature_matrix(steps, "rotations")
        factor = params.entropy_bin_factor * (recorded_steps or n_steps)
        paper_bins = [max(1, math.ceil(factor * float(np.abs(c).max()))) for c in vectors.T]
        histograms = _histograms([c[:, None] for c in vectors.T], paper_bins, reading, 1)
        return replace(histograms, concatenated=True, width_sensitivity=np.zeros(1))
    if reading == "per-dimension":
        scaled, _ = standardise(feature_matrix(steps, params.features), params.near_constant_std)
        bins = math.ceil(params.entropy_bin_factor * n_steps)
        columns = [scaled[:, [k]] for k in range(scaled.shape[1])]
        return _histograms(columns, [bins] * len(columns), reading, 1, fixed_bins=bins)
    positions_mm = np.stack([s.positions for s in steps]) * 1000.0  # (steps, frames, J, 3)
    columns, bin_counts = [], []
    for joint in range(positions_mm.shape[2]):
        xyz = positions_mm[:, :, joint, :]
        centred = (xyz - xyz.reshape(-1, 3).mean(axis=0)).reshape(n_steps, -1)
        if reading == "fixed-width-mm":
            bins = max(1, math.ceil(float(np.ptp(centred)) / params.entropy_bin_width_mm))
        else:
            bins = math.ceil(params.entropy_bin_factor * n_steps * float(np.abs(centred).max()))
        columns.append(centred)
        bin_counts.append(bins)
    factor = params.entropy_bin_factor * n_steps if reading == "pooled-joint-mm" else 0.0
    return _histograms(columns, bin_counts, reading, positions_mm.shape[1] * 3, factor)


def entropy(
    steps: Sequence[StepData], params: ScoringParameters, recorded_steps: int | None = None
) -> EntropyResult:
    histograms = entropy_histograms(steps, params, recorded_steps)
    return entropy_result(histograms, len(steps))


def entropy_result(histograms: Histograms, n_steps: int) -> EntropyResult:
    per_histogram = histograms.per_histogram_bits()
    pooled = len(histograms.spread) if histograms.concatenated else 1
    return EntropyResult(
        float(per_histogram.mean()),
        math.log2(n_steps * histograms.samples_per_step * pooled),
        int(np.median(histograms.bin_counts)),
        histograms.reading,
        tuple(float(v) for v in per_histogram),
    )


# -- smoothness ---------------------------------------------------------------------------------


def sparc(
    speed: FloatArray,
    rate_hz: float,
    padlevel: int = 4,
    cutoff_hz: float = 10.0,
    amplitude_threshold: float = 0.05,
) -> float:
    """Spectral arc length of a speed profile (Balasubramanian et al. 2015); NaN if undefined."""
    speed = np.asarray(speed, dtype=np.float64)
    if speed.size < 2 or not np.isfinite(speed).all():
        return float("nan")
    nfft = 2 ** (math.ceil(math.log2(speed.size)) + padlevel)
    freq = np.arange(nfft) * (rate_hz / nfft)
    spectrum = np.abs(np.fft.fft(speed, nfft))
    if spectrum.max() <= 0:
        return float("nan")
    spectrum = spectrum / spectrum.max()
    band = freq <= cutoff_hz
    f_sel, m_sel = freq[band], spectrum[band]
    above = np.flatnonzero(m_sel >= amplitude_threshold)
    f_sel, m_sel = f_sel[above[0] : above[-1] + 1], m_sel[above[0] : above[-1] + 1]
    if f_sel.size < 2:
        return float("nan")
    df = np.diff(f_sel) / (f_sel[-1] - f_sel[0])
    return float(-np.sum(np.sqrt(df**2 + np.diff(m_sel) ** 2)))


def dimensionless_jerk(speed: FloatArray, rate_hz: float) -> float:
    """-(T^3 / peak^2) * integral(jerk^2) of a speed profile (T = N / rate)."""
    speed = np.asarray(speed, dtype=np.float64)
    peak = float(np.abs(speed).max()) if speed.size else 0.0
    if speed.size < 3 or peak == 0 or not np.isfinite(speed).all():
        return float("nan")
    dt = 1.0 / rate_hz
    duration = speed.size * dt
    jerk = np.diff(speed, 2) / dt**2
    return float(-(duration**3 / peak**2) * np.sum(jerk**2) * dt)


def log_dimensionless_jerk(speed: FloatArray, rate_hz: float) -> float:
    dj = dimensionless_jerk(speed, rate_hz)
    return float("nan") if not np.isfinite(dj) or dj == 0 else -math.log(abs(dj))


def swing_foot_speed(step: StepData) -> FloatArray:
    """The smoothness signal: speed (m/s) of the swinging foot's ankle joint over the step."""
    foot = step.positions[:, step.swing_foot]
    return np.asarray(np.linalg.norm(np.gradient(foot, axis=0), axis=1) * step.rate_hz)


def smoothness_per_step(steps: Sequence[StepData]) -> tuple[FloatArray, FloatArray]:
    """SPARC and LDLJ of the swing-foot speed of every step (native rate)."""
    speeds = [swing_foot_speed(s) for s in steps]
    sparcs = [sparc(v, s.rate_hz) for v, s in zip(speeds, steps, strict=True)]
    ldljs = [log_dimensionless_jerk(v, s.rate_hz) for v, s in zip(speeds, steps, strict=True)]
    return np.asarray(sparcs, dtype=np.float64), np.asarray(ldljs, dtype=np.float64)


def _nanmean(values: FloatArray) -> float:
    return float(np.nanmean(values)) if np.isfinite(values).any() else float("nan")


def smoothness(steps: Sequence[StepData]) -> tuple[float, float]:
    """Mean SPARC and mean LDLJ of the swing-foot speed over ``steps`` (native rate)."""
    sparcs, ldljs = smoothness_per_step(steps)
    return _nanmean(sparcs), _nanmean(ldljs)


# -- comparison ---------------------------------------------------------------------------------

HIGHER_IS_BETTER = {"pca_efficiency": True, "entropy_bits": False, "sparc": True, "ldlj": True}


def ranking(means: Mapping[str, Mapping[str, float]]) -> dict[str, list[str]]:
    """Systems best first, per measure (``means[system][measure]``)."""
    out: dict[str, list[str]] = {}
    for measure, higher in HIGHER_IS_BETTER.items():
        systems = [s for s in means if np.isfinite(means[s].get(measure, float("nan")))]
        out[measure] = sorted(systems, key=lambda s: means[s][measure], reverse=higher)
    return out


#: the paper's rule: a system is selective when the closest system is at least this many times
#: farther away than its own left/right difference
PAPER_SELECTIVITY_FACTOR = 3.0


def paper_selectivity(
    sides: Mapping[str, Mapping[str, Mapping[str, float]]],
) -> dict[str, dict[str, dict[str, float | str | bool]]]:
    """The paper's selectivity, per measure and system: the system's own left/right difference
    against the distance of its mean to the closest other system's mean; selective when that
    distance is at least three times the difference (``ratio >= 3``).

    ``sides[system][side][measure]`` with side in left, right, mean; ``out[measure][system]``.
    """
    out: dict[str, dict[str, dict[str, float | str | bool]]] = {}
    for measure in HIGHER_IS_BETTER:
        finite = [s for s in sides if np.isfinite(sides[s]["mean"].get(measure, float("nan")))]
        rows: dict[str, dict[str, float | str | bool]] = {}
        for system in finite if len(finite) > 1 else []:
            own = abs(sides[system]["left"][measure] - sides[system]["right"][measure])
            mean = sides[system]["mean"][measure]
            closest = min(
                (s for s in finite if s != system),
                key=lambda s: abs(sides[s]["mean"][measure] - mean),
            )
            distance = abs(sides[closest]["mean"][measure] - mean)
            ratio = distance / own if own > 0 else float("inf")
            rows[system] = {
                "own_difference": own,
                "distance_to_closest": distance,
                "closest": closest,
                "ratio": ratio,
                "selective": bool(ratio >= PAPER_SELECTIVITY_FACTOR),
            }
        out[measure] = rows
    return out


def pair_selectivity(
    sides: Mapping[str, Mapping[str, Mapping[str, float]]], order: Mapping[str, list[str]]
) -> dict[str, list[dict[str, float | str | bool]]]:
    """Our pair statistic (not the paper's, see :func:`paper_selectivity`): for each system and
    the next one in rank order, the distance between their means against the larger of their
    left/right differences. A ratio above 1 means the two systems are told apart by more than
    each differs between its own sides.

    ``sides[system][side][measure]`` with side in left, right, mean.
    """
    out: dict[str, list[dict[str, float | str | bool]]] = {}
    for measure, systems in order.items():
        rows: list[dict[str, float | str | bool]] = []
        for a, b in itertools.pairwise(systems):
            gap = abs(sides[a]["mean"][measure] - sides[b]["mean"][measure])
            spread = max(
                abs(sides[s]["left"][measure] - sides[s]["right"][measure]) for s in (a, b)
            )
            ratio = gap / spread if spread > 0 else float("inf")
            rows.append(
                {
                    "system": a,
                    "next": b,
                    "distance": gap,
                    "left_right_difference": spread,
                    "ratio": ratio,
                    "selective": bool(ratio > 1.0),
                }
            )
        out[measure] = rows
    return out
