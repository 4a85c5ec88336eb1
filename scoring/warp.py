"""Time warping of the steps of one side onto one canonical timeline.

Procedure (documented in README, "Scoring"):
1. Every step is resampled linearly to the median length; the **medoid** (least summed squared
   distance to all others), resampled to that median length, is the first reference.
2. Each step is rigidly aligned to the reference (one rotation about Z plus a floor translation,
   over all joints and frames; see scoring.align) and warped onto it by **DTW** on the joint
   positions: endpoints fixed (steps are cut at matching events), a Sakoe-Chiba band of
   ``warp_band`` of the reference length, and a penalty on every non-diagonal move (the slope
   constraint). For each reference frame the mean of the step frames matched to it, smoothed
   and held to slopes between 1/2 and 2, gives a strictly increasing map; the step is
   resampled there (lerp for positions, slerp for quaternions).
3. The reference becomes the mean of the warped steps, and step 2 is repeated
   ``reference_iterations`` times, each time re-aligning on the warped correspondences.
DTW is dtaidistance's C implementation (Apache-2.0); its absence is an error, never a silent
fall-back to its pure-Python path (about 200x slower).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from mocapbench.motion import MocapbenchError

from .align import StepData, apply_floor_transform, rigid_floor_alignment
from .params import ScoringParameters

FloatArray = NDArray[np.float64]


class WarpError(MocapbenchError):
    """Time warping cannot run (a missing C core, or steps that cannot be registered)."""


def _dtw_module():  # type: ignore[no-untyped-def]
    try:
        from dtaidistance import dtw_cc, dtw_ndim  # noqa: F401  (dtw_cc: the C core)
    except ImportError as exc:  # pragma: no cover - depends on the installation
        raise WarpError(
            "dtaidistance's C core is not available (reinstall dtaidistance with a compiler); "
            f"refusing the pure-Python fallback: {exc}"
        ) from None
    return dtw_ndim


# -- resampling ---------------------------------------------------------------------------------


def slerp(q0: FloatArray, q1: FloatArray, t: FloatArray) -> FloatArray:
    """Spherical interpolation between unit quaternions (..., 4) at fractions ``t`` (...,)."""
    dot = np.einsum("...i,...i->...", q0, q1)
    q1 = np.where(dot[..., None] < 0, -q1, q1)  # the short way round
    dot = np.abs(dot)
    omega = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_omega = np.sin(omega)
    near = sin_omega < 1e-9
    safe = np.where(near, 1.0, sin_omega)
    w0 = np.where(near, 1.0 - t, np.sin((1.0 - t) * omega) / safe)
    w1 = np.where(near, t, np.sin(t * omega) / safe)
    out = w0[..., None] * q0 + w1[..., None] * q1
    return np.asarray(out / np.linalg.norm(out, axis=-1, keepdims=True), dtype=np.float64)


def resample_step(step: StepData, at: FloatArray) -> StepData:
    """``step`` at fractional frame indices ``at`` (lerp positions and time, slerp rotations)."""
    at = np.clip(np.asarray(at, dtype=np.float64), 0, step.n_frames - 1)
    if step.n_frames > 1:
        low: NDArray[np.intp] = np.minimum(np.floor(at).astype(np.intp), step.n_frames - 2)
    else:
        low = np.zeros(at.shape, dtype=np.intp)
    high = np.minimum(low + 1, step.n_frames - 1)
    frac = at - low
    pos = step.positions[low] + frac[:, None, None] * (step.positions[high] - step.positions[low])
    joints = step.rotations.shape[1]
    rot = slerp(step.rotations[low], step.rotations[high], np.repeat(frac[:, None], joints, 1))
    time = step.time[low] + frac * (step.time[high] - step.time[low])
    return replace(step, positions=pos, rotations=rot, time=time)


def linear_indices(n_from: int, n_to: int) -> FloatArray:
    return np.linspace(0.0, n_from - 1, n_to)


# -- DTW ----------------------------------------------------------------------------------------


def dtw_path(
    step: FloatArray, reference: FloatArray, band: float, penalty: float
) -> NDArray[np.int64]:
    """DTW path (K, 2) of (step frame, reference frame) pairs, from (0, 0) to the ends."""
    dtw_ndim = _dtw_module()
    window = int(np.ceil(band * len(reference))) + abs(len(step) - len(reference)) + 1
    path = dtw_ndim.warping_path(step, reference, use_c=True, window=window, penalty=penalty)
    return np.asarray(path, dtype=np.int64)


def canonical_map(
    path: NDArray[np.int64], n_step: int, n_reference: int, smoothing: float = 1.0
) -> FloatArray:
    """Fractional step index for every reference frame, from a DTW path.

    The mean of the step frames matched to each reference frame, smoothed (Gaussian,
    ``smoothing`` frames) as Kovar & Gleicher fit a smooth curve to the correspondences, with
    every increment held between half and twice the average slope (the slope constraint: no
    part of a step is frozen or skipped), then scaled so that both endpoints are fixed.
    """
    sums = np.bincount(path[:, 1], weights=path[:, 0], minlength=n_reference)
    counts = np.bincount(path[:, 1], minlength=n_reference)
    mapping = sums / np.maximum(counts, 1)
    if smoothing > 0 and n_reference > 2:
        mapping = gaussian_smooth(mapping, smoothing)
    slope = (n_step - 1.0) / max(n_reference - 1, 1)
    increments = np.clip(np.diff(mapping), 0.5 * slope, 2.0 * slope)
    total = n_step - 1.0
    for _ in range(50):  # rescale to the fixed end and re-clip until both hold
        if abs(increments.sum() - total) <= 1e-9 * max(total, 1.0):
            break
        increments = np.clip(increments * (total / increments.sum()), 0.5 * slope, 2.0 * slope)
    return np.concatenate([[0.0], np.cumsum(increments)])


def gaussian_smooth(values: FloatArray, sigma: float) -> FloatArray:
    """Gaussian smoothing with the ends held (edge values repeated), like scipy.ndimage's
    ``gaussian_filter1d(mode="nearest")`` with its default 4-sigma kernel."""
    radius = int(4.0 * sigma + 0.5)
    offsets = np.arange(-radius, radius + 1)
    kernel = np.exp(-0.5 * (offsets / sigma) ** 2)
    padded = np.pad(values, radius, mode="edge")
    return np.convolve(padded, kernel / kernel.sum(), mode="valid")


# -- registration -------------------------------------------------------------------------------


@dataclass(frozen=True)
class Registration:
    """The steps of one side on the canonical timeline, and how they got there."""

    steps: tuple[StepData, ...]  # aligned and warped, all of one length
    reference: StepData
    medoid: int
    alignment_angles: FloatArray  # (n_steps,) radians of the last rigid alignment
    mean_warp_cost: float


def medoid_index(steps: list[StepData]) -> int:
    """The step with the least summed squared distance to all others (linear time-normalised)."""
    length = int(np.median([s.n_frames for s in steps]))
    flat = np.array(
        [lerp_positions(s.positions, linear_indices(s.n_frames, length)).ravel() for s in steps]
    )
    squared = np.sum(flat**2, axis=1)
    distances = squared[:, None] + squared[None, :] - 2.0 * flat @ flat.T
    return int(np.argmin(distances.sum(axis=1)))


def mean_step(steps: list[StepData], like: StepData) -> StepData:
    """Average of equal-length steps (positions: mean; quaternions: normalised mean)."""
    positions = np.mean([s.positions for s in steps], axis=0)
    rotations = np.sum([s.rotations for s in steps], axis=0)
    rotations /= np.linalg.norm(rotations, axis=-1, keepdims=True)
    return replace(like, positions=positions, rotations=rotations)


def lerp_positions(positions: FloatArray, at: FloatArray) -> FloatArray:
    """Positions (n, J, 3) at fractional frame indices (lerp); the cheap half of resampling."""
    low = np.clip(np.floor(at).astype(int), 0, max(len(positions) - 2, 0))
    high = np.minimum(low + 1, len(positions) - 1)
    frac = (at - low)[:, None, None]
    return positions[low] + frac * (positions[high] - positions[low])


def turn_positions(positions: FloatArray, angle: float, shift: FloatArray) -> FloatArray:
    c, s = np.cos(angle), np.sin(angle)
    out = positions.copy()
    out[..., 0] = c * positions[..., 0] - s * positions[..., 1] + shift[0]
    out[..., 1] = s * positions[..., 0] + c * positions[..., 1] + shift[1]
    return out


def register_steps(steps: list[StepData], params: ScoringParameters) -> Registration:
    """Align and warp ``steps`` (one side, signs already aligned) onto one timeline.

    The iterations work on joint positions only (all that alignment and DTW look at); the
    rotations are transformed and slerp-resampled once, with the final transform and map.
    """
    if len(steps) < 2:
        raise WarpError(f"time warping needs at least 2 steps, got {len(steps)}")
    medoid = medoid_index(steps)
    # the medoid gives the shape, the median step length the timeline: a length that does not
    # jump with the choice of medoid keeps the sample count (and so entropy's bound) stable
    n_ref = int(np.median([s.n_frames for s in steps]))
    reference = lerp_positions(
        steps[medoid].positions, linear_indices(steps[medoid].n_frames, n_ref)
    )
    maps = [linear_indices(s.n_frames, n_ref) for s in steps]
    transforms: list[tuple[float, FloatArray]] = [(0.0, np.zeros(2))] * len(steps)
    costs: list[float] = []
    for _ in range(1 + params.reference_iterations):
        ref_features = reference.reshape(n_ref, -1)
        warped, costs = [], []
        for k, step in enumerate(steps):
            # rigid alignment on the current correspondences, then DTW on the aligned step
            angle, shift = rigid_floor_alignment(
                lerp_positions(step.positions, maps[k]).reshape(-1, 3), reference.reshape(-1, 3)
            )
            transforms[k] = (angle, shift)
            moved = turn_positions(step.positions, angle, shift)
            features = np.ascontiguousarray(moved.reshape(step.n_frames, -1))
            penalty = params.warp_penalty * _median_frame_distance(features, ref_features, maps[k])
            path = dtw_path(features, ref_features, params.warp_band, penalty)
            maps[k] = canonical_map(path, step.n_frames, n_ref, params.warp_smoothing)
            warped.append(lerp_positions(moved, maps[k]))
            costs.append(
                float(np.mean(np.sum((warped[-1].reshape(n_ref, -1) - ref_features) ** 2, 1)))
            )
        reference = np.mean(warped, axis=0)
    if params.canonical_frames:  # the warp map itself, read at the canonical frames
        at = linear_indices(n_ref, params.canonical_frames)
        maps = [np.interp(at, np.arange(n_ref), m) for m in maps]
    final = [
        resample_step(apply_floor_transform(step, *transforms[k]), maps[k])
        for k, step in enumerate(steps)
    ]
    angles = np.array([t[0] for t in transforms])
    return Registration(
        tuple(final), mean_step(final, final[medoid]), medoid, angles, float(np.mean(costs))
    )


def _median_frame_distance(
    features: FloatArray, reference: FloatArray, mapping: FloatArray
) -> float:
    """Median squared distance between matched frames (scale of the DTW move penalty)."""
    matched = features[np.clip(np.rint(mapping).astype(int), 0, len(features) - 1)]
    return float(np.median(np.sum((matched - reference) ** 2, axis=1)))
