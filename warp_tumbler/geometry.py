"""Exact areas and volumes of a disc or ball cut by grid cells (host, float64): the drum's share of
each cell column (scene.py) and the reference the immersed boundary's approximate solid fractions
are measured against (tests/test_volume_fraction.py, benchmarks/bench_ibm.py)."""

from __future__ import annotations

import math

import numpy as np

from warp_tumbler.fluid_grid import FluidGrid

_GAUSS_NODES, _GAUSS_WEIGHTS = np.polynomial.legendre.leggauss(16)


def _quadrant_disc_area(x: np.ndarray, y: np.ndarray, rho: np.ndarray) -> np.ndarray:
    """Area of the disc of radius rho about 0 within [0, x] x [0, y] (x, y >= 0)."""
    x = np.minimum(x, rho)
    y = np.minimum(y, rho)
    safe = np.where(rho > 0.0, rho, 1.0)

    def chord_integral(t):  # integral of sqrt(rho^2 - s^2) over [0, t], 0 <= t <= rho
        return 0.5 * (t * np.sqrt(np.maximum(rho * rho - t * t, 0.0)) + rho * rho * np.arcsin(np.clip(t / safe, -1.0, 1.0)))

    x_cut = np.minimum(np.sqrt(np.maximum(rho * rho - y * y, 0.0)), x)
    clipped = x_cut * y + chord_integral(x) - chord_integral(x_cut)
    return np.where(x * x + y * y <= rho * rho, x * y, clipped)


def disc_rectangle_area(rho, x0, x1, y0, y1):
    """Area of the disc of radius rho about 0 within [x0, x1] x [y0, y1] (float64, exact; arrays
    broadcast), by inclusion-exclusion of signed quadrant areas."""

    def signed(x, y):
        return np.sign(x) * np.sign(y) * _quadrant_disc_area(np.abs(x), np.abs(y), rho)

    return signed(x1, y1) - signed(x0, y1) - signed(x1, y0) + signed(x0, y0)


def exact_ball_box_volume(lo: np.ndarray, hi: np.ndarray, radius: float) -> np.ndarray:
    """Volume [m^3] of the ball of ``radius`` about 0 within the boxes [lo, hi] (arrays (..., 3)),
    float64: the disc-rectangle area is exact, and its integral over z is split at every z where the
    slice circle touches an edge line or passes a corner (where the integrand has a square-root
    kink), then 16-point Gauss-Legendre per piece. Agrees with the ball's volume to ~1e-13 when
    the boxes tile it (tested)."""
    lo = np.asarray(lo, dtype=np.float64)
    hi = np.asarray(hi, dtype=np.float64)
    r = float(radius)
    z_lo = np.clip(lo[..., 2], -r, r)
    z_hi = np.clip(hi[..., 2], -r, r)
    edges = [lo[..., 0] ** 2, hi[..., 0] ** 2, lo[..., 1] ** 2, hi[..., 1] ** 2]
    squared_distances = edges + [a + b for a in edges[:2] for b in edges[2:]]
    breaks = [z_lo, z_hi]
    for d2 in squared_distances:
        z = np.sqrt(np.maximum(r * r - d2, 0.0))
        breaks += [np.clip(z, z_lo, z_hi), np.clip(-z, z_lo, z_hi)]
    breaks = np.sort(np.stack(breaks, axis=-1), axis=-1)
    volume = np.zeros(z_lo.shape)
    for piece in range(breaks.shape[-1] - 1):
        a, b = breaks[..., piece], breaks[..., piece + 1]
        half, mid = 0.5 * (b - a), 0.5 * (a + b)
        for node, weight in zip(_GAUSS_NODES, _GAUSS_WEIGHTS):
            z = mid + half * node
            rho = np.sqrt(np.maximum(r * r - z * z, 0.0))
            volume += weight * half * disc_rectangle_area(rho, lo[..., 0], hi[..., 0], lo[..., 1], hi[..., 1])
    return volume


def exact_solid_fraction(*, grid: FluidGrid, location: int, centre, radius: float) -> np.ndarray:
    """Exact alpha of one sphere on ``location`` (0, 1, 2 faces, 3 cells), float64, shape of that
    location's array: the reference the two approximate methods are measured against."""
    h = grid.spacing
    if location < 3:
        points = grid.face_centres(location)
    else:
        points = grid.cell_centres()
    d = np.stack(points, axis=-1) - np.asarray(centre, dtype=np.float64)
    dist = np.linalg.norm(d, axis=-1)
    alpha = (dist + 0.5 * math.sqrt(3.0) * h <= radius).astype(np.float64)
    cut = np.abs(dist - radius) < 0.5 * math.sqrt(3.0) * h
    alpha[cut] = exact_ball_box_volume(d[cut] - 0.5 * h, d[cut] + 0.5 * h, radius) / h**3
    return alpha
