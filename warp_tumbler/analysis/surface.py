"""The free surface of each snapshot: a line fitted to the edge of the coarse-grained solid fraction.

Method (docs/ANALYSIS.md): in a frame tilted by the current estimate of the bed angle, each sphere's
volume is deposited on a square grid (cloud-in-cell, so the result moves continuously with the
spheres), averaged over the drum width and smoothed with a Gaussian of width ``smoothing_length``.
In every grid column the surface is the topmost crossing of ``surface_solid_fraction`` × the bulk
solid fraction; a least-squares line through the crossings over the central ``fit_fraction`` of the
surface chord corrects the tilt, and the fit is repeated in the corrected frame until the
correction is below ``ANGLE_TOLERANCE``. A sphere flying alone above the bed lifts the smoothed
field to only ~0.1, well under the threshold, so it does not move the surface (a topmost-particle
rule would follow it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from warp_tumbler.analysis.frame import bed_coordinates

ANGLE_TOLERANCE = 1.0e-5  # [rad]: stop refining once the tilt correction is below this
MAX_ITERATIONS = 10
MIN_COLUMNS = 3  # fewer surface crossings than this and the snapshot has no fitted surface


@dataclass(frozen=True, kw_only=True)
class SurfaceGrid:
    """The square grid, in bed-aligned coordinates, on which the solid fraction is coarse-grained."""

    nodes: np.ndarray
    """(M,) [m]: node coordinates, the same along both axes, spanning the drum and a margin."""
    kernel: np.ndarray
    """(M, M): Gaussian smoothing matrix, each column summing to 1 (it conserves solid volume)."""
    drum_width: float
    """[m]: axial width the deposited volume is spread over."""

    @classmethod
    def for_drum(cls, *, drum_radius: float, drum_width: float, grid_spacing: float,
                 smoothing_length: float) -> "SurfaceGrid":
        half = drum_radius + 3.0 * smoothing_length  # the smoothed field of spheres at the wall still fits
        count = int(np.ceil(2.0 * half / grid_spacing)) + 1
        nodes = np.linspace(-half, half, count)
        gap = nodes[:, None] - nodes[None, :]
        kernel = np.exp(-0.5 * (gap / smoothing_length) ** 2)
        kernel /= kernel.sum(axis=0, keepdims=True)
        return cls(nodes=nodes, kernel=kernel, drum_width=drum_width)

    @property
    def spacing(self) -> float:
        return float(self.nodes[1] - self.nodes[0])


@dataclass(frozen=True, kw_only=True)
class FreeSurface:
    """The fitted free surface of every snapshot."""

    angle: np.ndarray
    """(T,) [rad]: bed angle above the horizontal, positive rising towards the side the wall carries
    up (canonical frame); NaN where no surface was found."""
    offset: np.ndarray
    """(T,) [m]: signed distance from the drum axis to the fitted line along the bed's upward normal
    (the surface height at the drum centre); negative when the bed is less than half full."""
    residual: np.ndarray
    """(T,) [m]: rms distance of the column crossings from the fitted line (surface roughness)."""
    column_count: np.ndarray
    """(T,) int: grid columns that entered the fit."""


def solid_fraction_field(along: np.ndarray, height: np.ndarray, volume: np.ndarray, grid: SurfaceGrid) -> np.ndarray:
    """Smoothed solid fraction (M, M) on the grid, axis 0 along the surface, axis 1 along the normal.

    along, height: (N,) [m] bed-aligned centres; volume: (N,) [m³] sphere volumes.
    """
    nodes, h = grid.nodes, grid.spacing
    count = nodes.size
    gi, gj = (along - nodes[0]) / h, (height - nodes[0]) / h
    i0, j0 = np.floor(gi).astype(np.int64), np.floor(gj).astype(np.int64)
    fi, fj = gi - i0, gj - j0
    deposited = np.zeros(count * count)
    for di, wi in ((0, 1.0 - fi), (1, fi)):
        for dj, wj in ((0, 1.0 - fj), (1, fj)):
            i, j = i0 + di, j0 + dj
            inside = (i >= 0) & (i < count) & (j >= 0) & (j < count)
            deposited += np.bincount((i * count + j)[inside], weights=(volume * wi * wj)[inside],
                                     minlength=count * count)
    fraction = deposited.reshape(count, count) / (h * h * grid.drum_width)
    return grid.kernel @ fraction @ grid.kernel.T


def bulk_solid_fraction(field: np.ndarray) -> float:
    """Typical solid fraction inside the bed: the median over nodes above a fifth of the field's maximum.

    Most such nodes lie inside the bed (the interface and wall bands are thin), so the median is
    the bed's value and is not moved by a few dense or empty spots.
    """
    top = float(field.max())
    return float(np.median(field[field > 0.2 * top])) if top > 0.0 else 0.0


def column_surface_heights(field: np.ndarray, nodes: np.ndarray, threshold: float) -> np.ndarray:
    """(M,) [m]: per column, the height of the topmost downward crossing of `threshold`; NaN if none."""
    above = field >= threshold
    top = field.shape[1] - 1 - np.argmax(above[:, ::-1], axis=1)  # topmost node at or above threshold
    found = above.any(axis=1) & (top < field.shape[1] - 1)
    heights = np.full(field.shape[0], np.nan)
    rows = np.nonzero(found)[0]
    j = top[rows]
    upper, lower = field[rows, j], field[rows, j + 1]
    heights[rows] = nodes[j] + (upper - threshold) / (upper - lower) * (nodes[1] - nodes[0])
    return heights


def fit_free_surface(xy: np.ndarray, volume: np.ndarray, grid: SurfaceGrid, *, drum_radius: float,
                     fit_fraction: float, surface_solid_fraction: float, initial_angle: float = 0.0):
    """Fit the free surface of one snapshot.

    xy: (N, 2) [m] canonical-frame centres; volume: (N,) [m³].
    Returns (angle [rad], offset [m], rms residual [m], column count); NaNs if no surface is found.
    """
    angle, offset = float(initial_angle), 0.0
    nodes = grid.nodes
    for _ in range(MAX_ITERATIONS):
        along, height = bed_coordinates(xy, angle)
        field = solid_fraction_field(along, height, volume, grid)
        threshold = surface_solid_fraction * bulk_solid_fraction(field)
        crossings = column_surface_heights(field, nodes, threshold)
        half_chord = np.sqrt(max(drum_radius**2 - offset**2, 0.0))
        used = np.isfinite(crossings) & (np.abs(nodes) <= fit_fraction * half_chord)
        if threshold <= 0.0 or used.sum() < MIN_COLUMNS:
            return np.nan, np.nan, np.nan, 0
        slope, intercept = np.polyfit(nodes[used], crossings[used], 1)
        residual = crossings[used] - (intercept + slope * nodes[used])
        tilt = float(np.arctan(slope))
        angle += tilt
        offset = float(intercept * np.cos(tilt))  # distance from the axis to the line, in the new frame
        if abs(tilt) < ANGLE_TOLERANCE:
            break
    return angle, offset, float(np.sqrt(np.mean(residual**2))), int(used.sum())


def fit_free_surfaces(position: np.ndarray, volume: np.ndarray, *, drum_radius: float, drum_width: float,
                      fit_fraction: float, surface_solid_fraction: float, grid_spacing: float,
                      smoothing_length: float) -> FreeSurface:
    """Fit the free surface of every snapshot of (T, N, 2) canonical-frame centres [m]."""
    grid = SurfaceGrid.for_drum(drum_radius=drum_radius, drum_width=drum_width, grid_spacing=grid_spacing,
                                smoothing_length=smoothing_length)
    snapshot_count = position.shape[0]
    angle, offset, residual = (np.full(snapshot_count, np.nan) for _ in range(3))
    columns = np.zeros(snapshot_count, dtype=np.int64)
    guess = 0.0
    for t in range(snapshot_count):
        # start from the previous snapshot's angle: it is close, so the refinement converges in 1-2 passes
        angle[t], offset[t], residual[t], columns[t] = fit_free_surface(
            position[t], volume, grid, drum_radius=drum_radius, fit_fraction=fit_fraction,
            surface_solid_fraction=surface_solid_fraction, initial_angle=guess)
        if np.isfinite(angle[t]):
            guess = angle[t]
    return FreeSurface(angle=angle, offset=offset, residual=residual, column_count=columns)
