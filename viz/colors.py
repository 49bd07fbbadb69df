"""The colour map for speeds (spheres and liquid alike), in numpy: no matplotlib needed.

Viridis, as 17 sRGB stops sampled from matplotlib's table and interpolated linearly (within 6/255
of the full table in every channel): perceptually uniform, readable in grey and by most colour-blind
viewers, so equal steps of speed look like equal steps of colour.
"""

from __future__ import annotations

import numpy as np

VIRIDIS_STOPS = np.array([
    [68, 1, 84], [72, 24, 106], [71, 45, 123], [66, 64, 134], [59, 82, 139], [51, 99, 141], [44, 114, 142],
    [38, 130, 142], [33, 145, 140], [31, 160, 136], [40, 174, 128], [63, 188, 115], [94, 201, 98],
    [132, 212, 75], [173, 220, 48], [216, 226, 25], [253, 231, 37]], dtype=np.float64)


def viridis(fraction: np.ndarray) -> np.ndarray:
    """sRGB colours (..., 3) uint8 of values in [0, 1] (clipped)."""
    fraction = np.clip(np.nan_to_num(np.asarray(fraction, dtype=np.float64), nan=0.0), 0.0, 1.0)
    position = fraction * (len(VIRIDIS_STOPS) - 1)
    low = np.minimum(position.astype(np.int64), len(VIRIDIS_STOPS) - 2)
    weight = (position - low)[..., None]
    rgb = VIRIDIS_STOPS[low] * (1.0 - weight) + VIRIDIS_STOPS[low + 1] * weight
    return np.rint(rgb).astype(np.uint8)


def speed_colors(speed: np.ndarray, speed_max: float) -> np.ndarray:
    """Colours (..., 3) uint8 of speeds [m/s] on the scale 0 (dark blue) .. speed_max (yellow)."""
    scale = speed_max if speed_max > 0.0 else 1.0
    return viridis(np.asarray(speed) / scale)


class SpeedScale:
    """The top of a colour scale [m/s]: fixed, or the largest robust speed seen so far.

    The automatic scale follows the 99th percentile of each logged field and never shrinks, so
    colours stay comparable from one logged snapshot to the next once the flow is established, and
    one fast sphere does not wash out the rest.
    """

    PERCENTILE = 99.0
    FLOOR = 1.0e-6  # [m/s]: the scale of a field at rest, so the colour map is still defined

    def __init__(self, fixed: float | None = None):
        if fixed is not None and not fixed > 0.0:
            raise ValueError(f"speed scale {fixed}: must be > 0 m/s")
        self.fixed = fixed
        self.value = fixed if fixed is not None else self.FLOOR

    def update(self, speed: np.ndarray) -> bool:
        """Widen the automatic scale to `speed` [m/s]; True if the scale changed."""
        if self.fixed is not None or speed.size == 0:
            return False
        robust = float(np.nanpercentile(speed, self.PERCENTILE)) if np.isfinite(speed).any() else 0.0
        if robust > self.value:
            self.value = robust
            return True
        return False
