"""Zero-lag low-pass filtering and peak finding for the gait-event signals, in numpy.

scipy.signal does both, but importing it costs more than a whole scoring run of the issue's
target case (it pulls in scipy.stats; benchmarks/scoring.py measures the command's wall time),
and the two operations needed are small. Tests check them against scipy.signal.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


def butterworth_zero_lag(
    signal: FloatArray, rate_hz: float, cutoff_hz: float, order: int = 4
) -> FloatArray:
    """Zero-phase Butterworth low-pass along axis 0: the spectrum is multiplied by the
    Butterworth magnitude response squared, 1 / (1 + (f / fc)^(2 order)), which is what a
    forward-backward pass (filtfilt) of an order-``order`` filter applies. The ends are
    padded with the signal's odd reflection (as filtfilt does) to keep them from ringing.
    Returned unchanged for cut-offs at or above Nyquist and for signals of < 4 samples.
    """
    data = np.asarray(signal, dtype=np.float64)
    n = data.shape[0]
    if cutoff_hz <= 0 or cutoff_hz >= rate_hz / 2 or n < 4:
        return data
    pad = min(n - 1, max(3, int(3 * rate_hz / cutoff_hz)))
    head = 2 * data[0] - data[pad:0:-1]
    tail = 2 * data[-1] - data[-2 : -pad - 2 : -1]
    padded = np.concatenate([head, data, tail], axis=0)
    freq = np.fft.rfftfreq(padded.shape[0], d=1.0 / rate_hz)
    gain = 1.0 / (1.0 + (freq / cutoff_hz) ** (2 * order))
    shape = (-1,) + (1,) * (data.ndim - 1)
    spectrum = np.fft.rfft(padded, axis=0) * gain.reshape(shape)
    filtered = np.fft.irfft(spectrum, n=padded.shape[0], axis=0)
    return np.asarray(filtered[pad : pad + n], dtype=np.float64)


def find_peaks(
    signal: FloatArray, distance: int, prominence: float
) -> tuple[NDArray[np.int64], FloatArray]:
    """Local maxima at least ``distance`` samples apart with at least ``prominence``.

    The same definitions as scipy.signal.find_peaks: a peak is a sample higher than its
    neighbours (the middle of a flat top); its prominence is its height above the higher of
    the lowest points between it and the nearest higher sample on either side (or the ends);
    peaks closer than ``distance`` are removed, the lower ones first. Returns the peak
    indices and their prominences.
    """
    x = np.asarray(signal, dtype=np.float64)
    peaks = _local_maxima(x)
    if peaks.size == 0:
        return peaks, np.zeros(0)
    if distance > 1:
        peaks = _apart(x, peaks, distance)
    prominences = np.array([_prominence(x, p) for p in peaks])
    keep = prominences >= prominence
    return peaks[keep], prominences[keep]


def _local_maxima(x: FloatArray) -> NDArray[np.int64]:
    """Samples higher than both neighbours; a flat top counts once, at its middle (rounded
    down). Vectorised over runs of equal values: a run is a peak when the runs on either side
    are lower; the first and last runs never are."""
    n = len(x)
    if n < 3:
        return np.zeros(0, dtype=np.int64)
    starts = np.flatnonzero(np.concatenate(([True], x[1:] != x[:-1])))
    ends = np.concatenate((starts[1:], [n])) - 1
    values = x[starts]
    inner = (values[1:-1] > values[:-2]) & (values[1:-1] > values[2:])
    peaks = (starts[1:-1][inner] + ends[1:-1][inner]) // 2
    return np.asarray(peaks, dtype=np.int64)


def _apart(x: FloatArray, peaks: NDArray[np.int64], distance: int) -> NDArray[np.int64]:
    keep = np.ones(len(peaks), dtype=bool)
    for k in np.argsort(x[peaks], kind="stable")[::-1]:  # highest first
        if keep[k]:
            close = np.abs(peaks - peaks[k]) < distance
            close[k] = False
            keep[close] = False
    return peaks[keep]


def _prominence(x: FloatArray, peak: int) -> float:
    height = x[peak]
    higher_left = np.flatnonzero(x[:peak] > height)
    higher_right = np.flatnonzero(x[peak + 1 :] > height)
    start = higher_left[-1] + 1 if higher_left.size else 0
    stop = peak + 1 + higher_right[0] if higher_right.size else len(x)
    return float(height - max(x[start : peak + 1].min(), x[peak:stop].min()))
