"""Avalanches in the bed-angle series: static angles (peaks) and dynamic angles (troughs).

Detection is a hysteresis ("zig-zag") pass: the series must fall by at least ``min_drop`` below its
running maximum for that maximum to count as a peak, and rise by ``min_drop`` above its running
minimum for that minimum to count as a trough. Peaks and troughs therefore alternate, every
peak-to-trough drop and trough-to-peak rise is at least ``min_drop``, and noise smaller than
``min_drop`` (surface roughness, rattling spheres, a brief stall inside an avalanche) neither splits
an avalanche nor makes one. Extremes that the series' ends cut off are not counted: the first
extreme counts only if the series also swung at least ``min_drop`` into it (otherwise it may be the
tail of a swing before the record began), and the last running extreme, not yet confirmed by a
reversal, does not count.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, kw_only=True)
class SampleStatistics:
    """Count, mean and sample standard deviation (ddof = 1; NaN below two values) of some values."""

    count: int
    mean: float
    std: float

    @classmethod
    def of(cls, values) -> "SampleStatistics":
        values = np.asarray(values, dtype=np.float64)
        values = values[np.isfinite(values)]
        n = int(values.size)
        return cls(count=n, mean=float(values.mean()) if n else np.nan,
                   std=float(values.std(ddof=1)) if n > 1 else np.nan)


@dataclass(frozen=True, kw_only=True)
class Avalanches:
    """The avalanches found in a bed-angle series."""

    peak_index: np.ndarray
    """(P,) int: snapshots where the bed stood at its static angle, just before an avalanche."""
    trough_index: np.ndarray
    """(Q,) int: snapshots where an avalanche died out, at the dynamic angle."""
    start_index: np.ndarray
    """(K,) int: peak of each complete avalanche (a peak followed by its trough)."""
    end_index: np.ndarray
    """(K,) int: trough of each complete avalanche."""
    static_angle: SampleStatistics
    """[rad]: the angles at the peaks."""
    dynamic_angle: SampleStatistics
    """[rad]: the angles at the troughs."""
    min_drop: float
    """[rad]: the hysteresis the detection used."""
    angle_noise: float
    """[rad]: robust noise level of the series (median absolute second difference / 0.6745 / √6),
    to compare with min_drop; it is ~0 for a bed in rigid rotation."""


def find_peaks_and_troughs(series: np.ndarray, min_drop: float) -> tuple[np.ndarray, np.ndarray]:
    """Indices (peaks, troughs) of the confirmed extremes of `series` with hysteresis `min_drop` > 0.

    NaN samples are skipped. Returns two int arrays; peaks and troughs alternate in time.
    """
    if not min_drop > 0.0:
        raise ValueError(f"min_drop = {min_drop!r}: must be > 0")
    valid = np.nonzero(np.isfinite(series))[0]
    peaks, troughs = [], []
    if valid.size == 0:
        return np.array(peaks, dtype=np.int64), np.array(troughs, dtype=np.int64)
    first = valid[0]
    high = low = first
    direction = 0  # 0 undecided, +1 rising (tracking a maximum), -1 falling (tracking a minimum)
    for i in valid[1:]:
        value = series[i]
        if direction >= 0 and value > series[high]:
            high = i
        if direction <= 0 and value < series[low]:
            low = i
        if direction >= 0 and series[high] - value >= min_drop:
            # the first extreme counts only if the record shows the swing into it too
            if direction or series[high] - series[first] >= min_drop:
                peaks.append(high)
            direction, low = -1, i
        elif direction <= 0 and value - series[low] >= min_drop:
            if direction or series[first] - series[low] >= min_drop:
                troughs.append(low)
            direction, high = 1, i
    return np.array(peaks, dtype=np.int64), np.array(troughs, dtype=np.int64)


def pair_avalanches(peaks: np.ndarray, troughs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(start, end) index pairs: each peak with the first trough after it, if it comes before the next peak."""
    starts, ends = [], []
    for k, p in enumerate(peaks):
        following = troughs[troughs > p]
        next_peak = peaks[k + 1] if k + 1 < peaks.size else np.inf
        if following.size and following[0] < next_peak:
            starts.append(p)
            ends.append(following[0])
    return np.array(starts, dtype=np.int64), np.array(ends, dtype=np.int64)


def series_noise(series: np.ndarray) -> float:
    """Robust standard deviation [same unit] of white noise on a piecewise-linear series.

    The second difference removes the linear rise of rigid rotation; its median absolute value is
    not moved by the few large steps at avalanches; for white noise of std σ it is 0.6745·√6·σ.
    """
    values = series[np.isfinite(series)]
    if values.size < 3:
        return np.nan
    return float(np.median(np.abs(np.diff(values, n=2))) / 0.6745 / np.sqrt(6.0))


def detect_avalanches(bed_angle: np.ndarray, *, min_drop: float) -> Avalanches:
    """Static and dynamic angles of repose from a (T,) bed-angle series [rad], hysteresis min_drop [rad]."""
    peaks, troughs = find_peaks_and_troughs(bed_angle, min_drop)
    starts, ends = pair_avalanches(peaks, troughs)
    return Avalanches(peak_index=peaks, trough_index=troughs, start_index=starts, end_index=ends,
                      static_angle=SampleStatistics.of(bed_angle[peaks]),
                      dynamic_angle=SampleStatistics.of(bed_angle[troughs]),
                      min_drop=float(min_drop), angle_noise=series_noise(bed_angle))
