"""The numpy filter and peak finder against scipy (the reference)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage, signal

from mocapbench.scoring.signals import butterworth_zero_lag, find_peaks
from mocapbench.scoring.warp import gaussian_smooth


@pytest.mark.parametrize("seed", range(5))
def test_find_peaks_matches_scipy(seed: int) -> None:
    rng = np.random.default_rng(seed)
    x = np.cumsum(rng.normal(size=2000)) + 5 * np.sin(np.arange(2000) / 30)
    x[500:505] = x[500]  # a flat top
    for distance, prominence in [(1, 0.0), (15, 1.0), (60, 3.0)]:
        ours, prom = find_peaks(x, distance, prominence)
        theirs, props = signal.find_peaks(x, distance=distance, prominence=prominence)
        assert np.array_equal(ours, theirs)
        assert np.allclose(prom, props["prominences"])


@pytest.mark.parametrize("seed", range(3))
def test_find_peaks_matches_scipy_on_a_quantised_signal_full_of_flat_tops(seed: int) -> None:
    rng = np.random.default_rng(seed)
    x = np.round(np.cumsum(rng.normal(size=3000)) + 4 * np.sin(np.arange(3000) / 20))
    x[:7] = x[0]  # flat at both ends: never a peak
    x[-9:] = x[-1]
    # distance 1: scipy breaks ties between equally high peaks in no documented order
    for distance, prominence in [(1, 0.0), (1, 2.0)]:
        ours, prom = find_peaks(x, distance, prominence)
        theirs, props = signal.find_peaks(x, distance=distance, prominence=prominence)
        assert len(ours) > 20
        assert np.array_equal(ours, theirs)
        assert np.allclose(prom, props["prominences"])


def test_zero_lag_butterworth_matches_filtfilt_inside_the_signal() -> None:
    rate, cutoff = 120.0, 6.0
    t = np.arange(1200) / rate
    x = np.sin(2 * np.pi * 1.0 * t) + 0.3 * np.sin(2 * np.pi * 25 * t) + 0.1 * t
    ours = butterworth_zero_lag(x, rate, cutoff, order=4)
    b, a = signal.butter(4, cutoff / (rate / 2))
    reference = signal.filtfilt(b, a, x)  # forward-backward: the same |H_4|^2, zero phase
    inside = slice(120, -120)
    # same zero-lag pass band; the 25 Hz component is removed by both
    assert np.abs(ours[inside] - reference[inside]).max() < 1e-3
    assert np.abs(ours - (np.sin(2 * np.pi * t) + 0.1 * t))[inside].max() < 0.01
    # no lag: the filtered 1 Hz sine crosses zero where the input does
    assert np.argmax(ours[:120]) == np.argmax(np.sin(2 * np.pi * t[:120]))


def test_gaussian_smooth_matches_ndimage() -> None:
    x = np.random.default_rng(1).normal(size=80)
    assert np.allclose(gaussian_smooth(x, 1.5), ndimage.gaussian_filter1d(x, 1.5, mode="nearest"))
