"""Scalar monitors of one snapshot for the viewer's plots: bed angle and kinetic energy (numpy only).

The bed angle is the analysis's own free-surface fit (warp_tumbler.analysis.surface, method in
docs/ANALYSIS.md) with its default settings, so the live plot and `warp-tumbler analyze` agree.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from warp_tumbler.analysis.core import AnalysisSettings
from warp_tumbler.analysis.frame import to_drum_plane
from warp_tumbler.analysis.surface import SurfaceGrid, fit_free_surface


@dataclass(frozen=True, kw_only=True)
class KineticEnergy:
    translational: float
    """0.5 Σ m |v|² [J]"""
    rotational: float
    """0.5 Σ I |ω|² [J] (spheres: one moment of inertia each)"""

    @property
    def total(self) -> float:
        return self.translational + self.rotational


def kinetic_energy(velocity: np.ndarray, angular_velocity: np.ndarray, *, mass: np.ndarray,
                   inertia: np.ndarray) -> KineticEnergy:
    """Kinetic energy of spheres with velocities (N, 3) [m/s], angular velocities (N, 3) [rad/s],
    masses (N,) [kg] and moments of inertia (N,) [kg m²]."""
    v = np.asarray(velocity, dtype=np.float64)
    w = np.asarray(angular_velocity, dtype=np.float64)
    return KineticEnergy(translational=0.5 * float(np.dot(mass, np.einsum("ij,ij->i", v, v))),
                         rotational=0.5 * float(np.dot(inertia, np.einsum("ij,ij->i", w, w))))


class BedAngleMonitor:
    """Fits the free surface of successive snapshots, each starting from the last angle found."""

    def __init__(self, *, radius: np.ndarray, drum_radius: float, drum_width: float, angular_velocity: float,
                 gravity, settings: AnalysisSettings | None = None):
        radius = np.asarray(radius, dtype=np.float64)
        self.settings = (settings or AnalysisSettings()).resolved(2.0 * float(radius.mean()))
        self.volume = 4.0 / 3.0 * np.pi * radius**3
        self.drum_radius = drum_radius
        self.angular_velocity = angular_velocity
        self.gravity = np.asarray(gravity, dtype=np.float64)
        self.grid = SurfaceGrid.for_drum(drum_radius=drum_radius, drum_width=drum_width,
                                         grid_spacing=self.settings.grid_spacing,
                                         smoothing_length=self.settings.smoothing_length)
        self.last_angle = 0.0

    def bed_angle(self, position: np.ndarray) -> float:
        """Bed angle [rad] of centres (N, 3) [m], positive rising on the side the wall lifts; NaN if no
        surface is found."""
        position = np.asarray(position, dtype=np.float64)[None]
        plane = to_drum_plane(position, np.zeros_like(position), gravity=self.gravity,
                              angular_velocity=self.angular_velocity)
        angle, _, _, _ = fit_free_surface(plane.position[0], self.volume, self.grid, drum_radius=self.drum_radius,
                                          fit_fraction=self.settings.fit_fraction,
                                          surface_solid_fraction=self.settings.surface_solid_fraction,
                                          initial_angle=self.last_angle)
        if np.isfinite(angle):
            self.last_angle = angle
        return float(angle)
