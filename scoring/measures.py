"""The measures: PCA efficiency, Shannon entropy (named readings), SPARC, LDLJ, selectivity
(the paper's per-system statistic and our pair statistic).

PCA efficiency (Manns et al. 2016): one row per step (its canonical-timeline frames
concatenated), columns centred and scaled to unit variance — columns whose standard deviation
is below ``near_constant_std`` are dropped first, since scaling them would turn rounding noise
into unit variance — then the cumulative explained variance of the first k components.

Shannon entropy, readings (the paper's bin rule is garbled; research notes, scoring.md §6):
* ``pooled-joint-mm`` (default): per joint, the aligned and warped global positions in
  millimetres, each axis centred, all three axes of all frames of all steps pooled in one
  histogram of B = ceil(1.5 * n_steps * max|x|) bins over [min, max]; H in bits, mean over
  joints. With 200 steps the factor 1.5 * n_steps is the paper's "300".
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
from dataclasses import dataclass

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
    return PCAResult(
        efficiency=float(cumulative[min(params.n_components, len(cumulative)) - 1]),
        explained_ratio=ratio,
        components_needed=needed,
        n_steps=matrix.shape[0],
        n_columns=scaled.shape[1],
        dropped_columns=dropped,
    )


# -- entropy ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EntropyResult:
    bits: float  # mean over histograms
    log2_n: float  # bound: log2 of the samples per histogram
    bins: int  # median bin count over histograms
    reading: str
    per_histogram: tuple[float, ...]


def shannon_entropy(values: FloatArray, bins: int) -> float:
    """H = -sum p log2 p of ``values`` in ``bins`` equal bins over [min, max], in bits."""
    low, high = float(values.min()), float(values.max())
    if high <= low or bins < 2:
        return 0.0
    counts = np.bincount(
        np.minimum(((values - low) / (high - low) * bins).astype(np.int64), bins - 1),
        minlength=bins,
    )
    p = counts[counts > 0] / values.size
    return float(-(p * np.log2(p)).sum())


def entropy(steps: Sequence[StepData], params: ScoringParameters) -> EntropyResult:
    n_steps = len(steps)
    reading = params.entropy_reading
    if reading == "per-dimension":
        scaled, _ = standardise(feature_matrix(steps, params.features), params.near_constant_std)
        bins = math.ceil(params.entropy_bin_factor * n_steps)
        values = [shannon_entropy(column, bins) for column in scaled.T]
        return EntropyResult(
            float(np.mean(values)), math.log2(n_steps), bins, reading, tuple(values)
        )
    positions_mm = np.stack([s.positions for s in steps]) * 1000.0  # (steps, frames, J, 3)
    per_joint, bin_counts = [], []
    for joint in range(positions_mm.shape[2]):
        xyz = positions_mm[:, :, joint, :].reshape(-1, 3)
        pooled = (xyz - xyz.mean(axis=0)).ravel()
        if reading == "fixed-width-mm":
            bins = max(1, math.ceil(float(np.ptp(pooled)) / params.entropy_bin_width_mm))
        else:
            bins = math.ceil(params.entropy_bin_factor * n_steps * float(np.abs(pooled).max()))
        per_joint.append(shannon_entropy(pooled, bins))
        bin_counts.append(bins)
    samples = positions_mm.shape[0] * positions_mm.shape[1] * 3
    return EntropyResult(
        float(np.mean(per_joint)),
        math.log2(samples),
        int(np.median(bin_counts)),
        reading,
        tuple(per_joint),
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


def smoothness(steps: Sequence[StepData]) -> tuple[float, float]:
    """Mean SPARC and mean LDLJ of the swing-foot speed over ``steps`` (native rate)."""
    sparcs = [sparc(swing_foot_speed(s), s.rate_hz) for s in steps]
    ldljs = [log_dimensionless_jerk(swing_foot_speed(s), s.rate_hz) for s in steps]
    return float(np.nanmean(sparcs)), float(np.nanmean(ldljs))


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
