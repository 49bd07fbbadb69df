"""One run's analysis on arrays: settings, the result, and the pipeline that joins the steps.

``analyze_snapshots`` takes the arrays of docs/FORMAT.md (any sign of Ω, gravity in any in-plane
direction) and returns a ``RunAnalysis``; ``RunAnalysis.summary()`` gives the Table 1 numbers.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from warp_tumbler.analysis.avalanches import Avalanches, SampleStatistics, detect_avalanches
from warp_tumbler.analysis.frame import to_drum_plane
from warp_tumbler.analysis.strip import (FlowingLayer, MassFluxCheck, SlidingBox, VelocityProfile,
                                         flowing_layer, mass_flux_check, sliding_box, strip_samples,
                                         surface_speed_series, velocity_profile)
from warp_tumbler.analysis.surface import FreeSurface, fit_free_surfaces

STRIP_ALIGNMENTS = ("snapshot", "mean")


@dataclass(frozen=True)
class SeedRow:
    """One rpm of the seed's Table 1 (simulation) for one medium."""

    thickness_in_diameters: float
    surface_speed_ratio: float


SEED_TABLE_1 = {
    ("air", 2.0): SeedRow(3.76, 13.64), ("oil", 2.0): SeedRow(3.65, 18.6),
    ("air", 5.0): SeedRow(3.77, 4.87), ("oil", 5.0): SeedRow(3.67, 6.61),
    ("air", 20.0): SeedRow(4.68, 3.52), ("oil", 20.0): SeedRow(4.17, 2.54),
}
"""(medium, rpm) → the seed's δ/d and U_surface/ΩR (docs/METHOD.md section 1)."""


def seed_row(medium: str, rotation_rpm: float, tolerance_rpm: float = 0.25) -> SeedRow | None:
    """The seed's Table 1 entry for this medium at (within tolerance) this drum speed, if any."""
    for (seed_medium, rpm), row in SEED_TABLE_1.items():
        if seed_medium == medium and abs(abs(rotation_rpm) - rpm) <= tolerance_rpm:
            return row
    return None


@dataclass(frozen=True, kw_only=True)
class AnalysisSettings:
    """Every choice the analysis makes. Lengths in [m]; None means the default in particle diameters d."""

    fit_fraction: float = 0.8
    """Central fraction of the free-surface chord the line is fitted over."""
    surface_solid_fraction: float = 0.5
    """The surface is where the smoothed solid fraction falls to this fraction of the bed's."""
    smoothing_length: float | None = None
    """[m] Gaussian width of the solid-fraction coarse-graining; default d/2."""
    grid_spacing: float | None = None
    """[m] node spacing of the coarse-graining grid; default d/4."""
    min_drop: float = math.radians(1.0)
    """[rad] avalanche hysteresis: smallest fall (and rise) that counts."""
    strip_width: float | None = None
    """[m] width of the bed-aligned strip along the surface; default 2 d."""
    sublayer_count: int = 30
    """N_s: sub-layers across the strip's height 2R."""
    strip_alignment: str = "snapshot"
    """'snapshot': the strip follows each snapshot's bed angle; 'mean': fixed at the mean angle."""
    box_height: float | None = None
    """[m] height of the sliding box; default d."""
    box_step: float | None = None
    """[m] step of the sliding box; default d/20."""
    surface_band: float | None = None
    """[m] depth below the free surface whose centres give a snapshot's surface speed; default d."""
    start_time: float | None = None
    """[s] analyse the snapshots from this time on; default the first."""
    end_time: float | None = None
    """[s] analyse the snapshots up to this time; default the last."""

    def resolved(self, particle_diameter: float) -> "AnalysisSettings":
        """A copy with every default filled in from the particle diameter [m], validated."""
        d = particle_diameter
        defaults = dict(smoothing_length=d / 2, grid_spacing=d / 4, strip_width=2 * d, box_height=d,
                        box_step=d / 20, surface_band=d)
        filled = dataclasses.replace(self, **{k: v for k, v in defaults.items() if getattr(self, k) is None})
        filled.validate()
        return filled

    def validate(self) -> None:
        """Raise ValueError naming the first setting out of range."""
        checks = [
            ("fit_fraction", 0.0 < self.fit_fraction <= 1.0, "in (0, 1]"),
            ("surface_solid_fraction", 0.0 < self.surface_solid_fraction < 1.0, "in (0, 1)"),
            ("min_drop", self.min_drop > 0.0, "> 0"),
            ("sublayer_count", self.sublayer_count >= 2, ">= 2"),
            ("strip_alignment", self.strip_alignment in STRIP_ALIGNMENTS, f"one of {STRIP_ALIGNMENTS}"),
        ]
        for name in ("smoothing_length", "grid_spacing", "strip_width", "box_height", "box_step", "surface_band"):
            value = getattr(self, name)
            checks.append((name, value is None or value > 0.0, "> 0"))
        if self.start_time is not None and self.end_time is not None:
            checks.append(("end_time", self.end_time > self.start_time, f"> start_time = {self.start_time!r} s"))
        for name, ok, rule in checks:
            if not ok:
                raise ValueError(f"analysis setting {name} = {getattr(self, name)!r}: must be {rule}")


@dataclass(frozen=True, kw_only=True)
class SurfaceSpeeds:
    """Surface speed of each snapshot and the peak of each avalanche."""

    series: np.ndarray
    """(T,) [m/s]: mean streamwise velocity of the strip's centres within surface_band of the surface."""
    avalanche_peak: np.ndarray
    """(K,) [m/s]: the largest of `series` inside each complete avalanche (peak to trough)."""


@dataclass(frozen=True, kw_only=True)
class Summary:
    """The headline numbers of one run (Table 1 and the angles of repose), SI and normalised."""

    rotation_rpm: float
    static_angle: SampleStatistics
    """[rad]"""
    dynamic_angle: SampleStatistics
    """[rad]"""
    bed_angle: SampleStatistics
    """[rad]: every snapshot (the dynamic angle of a continuously rolling bed)."""
    thickness_in_diameters: float
    """δ/d."""
    surface_speed_ratio: float
    """U_surface/ΩR from the time-averaged profile's maximum."""
    speed_at_surface_ratio: float
    """The time-averaged profile at the mean surface height / ΩR."""
    avalanche_peak_speed_ratio: SampleStatistics
    """Avalanche peak surface speeds / ΩR."""
    avalanche_peak_speed_ratio_median: float
    flux_ratio: float
    """Measured layer flux / rigid-rotation flux."""


@dataclass(frozen=True, kw_only=True)
class RunAnalysis:
    """Everything the analysis found in one run (canonical frame: Ω ≥ 0, gravity along −y)."""

    drum_radius: float
    """[m]"""
    drum_width: float
    """[m]"""
    angular_velocity: float
    """[rad/s]: the run's Ω, signed as in the run (+ counter-clockwise about +z)."""
    particle_diameter: float
    """[m]: mean sphere diameter, the unit of δ/d and of the default settings."""
    settings: AnalysisSettings
    """Resolved: no None left."""
    time: np.ndarray
    """(T,) [s]"""
    surface: FreeSurface
    avalanches: Avalanches
    strip_angle: np.ndarray
    """(T,) [rad]: bed angle the strip was aligned with in each snapshot."""
    profile: VelocityProfile
    sliding_box: SlidingBox
    layer: FlowingLayer
    surface_speed: SurfaceSpeeds
    mass_flux: MassFluxCheck

    @property
    def rigid_speed(self) -> float:
        """ΩR [m/s], the wall speed everything is normalised by (NaN for a drum at rest)."""
        speed = abs(self.angular_velocity) * self.drum_radius
        return speed if speed > 0.0 else np.nan

    def summary(self) -> Summary:
        peaks = self.surface_speed.avalanche_peak / self.rigid_speed
        return Summary(
            rotation_rpm=self.angular_velocity * 60.0 / (2.0 * math.pi),
            static_angle=self.avalanches.static_angle, dynamic_angle=self.avalanches.dynamic_angle,
            bed_angle=SampleStatistics.of(self.surface.angle),
            thickness_in_diameters=self.layer.thickness / self.particle_diameter,
            surface_speed_ratio=self.layer.surface_speed / self.rigid_speed,
            speed_at_surface_ratio=self.layer.speed_at_surface / self.rigid_speed,
            avalanche_peak_speed_ratio=SampleStatistics.of(peaks),
            avalanche_peak_speed_ratio_median=float(np.median(peaks)) if peaks.size else np.nan,
            flux_ratio=self.mass_flux.ratio)


def analyze_snapshots(time: np.ndarray, position: np.ndarray, velocity: np.ndarray, radius: np.ndarray, *,
                      drum_radius: float, drum_width: float, angular_velocity: float,
                      gravity=(0.0, -9.81, 0.0), settings: AnalysisSettings | None = None) -> RunAnalysis:
    """Analyse a run given as arrays.

    time: (T,) [s]; position, velocity: (T, N, 3) sphere centres [m] and velocities [m/s] (drum
    axis along z through x = y = 0); radius: (N,) sphere radii [m]; drum_radius, drum_width [m];
    angular_velocity: Ω about +z [rad/s] (either sign); gravity: (3,) [m/s²].
    """
    time = np.asarray(time, dtype=np.float64)
    radius = np.asarray(radius, dtype=np.float64)
    if position.ndim != 3 or position.shape != velocity.shape or position.shape[0] != time.shape[0] \
            or position.shape[1] != radius.shape[0] or position.shape[2] != 3:
        raise ValueError(f"shapes do not match: time {time.shape}, position {position.shape}, "
                         f"velocity {velocity.shape}, radius {radius.shape} (want (T,), (T,N,3), (T,N,3), (N,))")
    if time.size == 0:
        raise ValueError("no snapshots to analyse")
    diameter = 2.0 * float(radius.mean())
    settings = (settings or AnalysisSettings()).resolved(diameter)
    volume = 4.0 / 3.0 * np.pi * radius**3
    plane = to_drum_plane(position, velocity, gravity=gravity, angular_velocity=angular_velocity)
    omega = abs(angular_velocity)

    surface = fit_free_surfaces(plane.position, volume, drum_radius=drum_radius, drum_width=drum_width,
                                fit_fraction=settings.fit_fraction,
                                surface_solid_fraction=settings.surface_solid_fraction,
                                grid_spacing=settings.grid_spacing, smoothing_length=settings.smoothing_length)
    if not np.isfinite(surface.angle).any():
        raise ValueError("no free surface found in any snapshot (too few spheres, or the drum full?)")
    avalanches = detect_avalanches(surface.angle, min_drop=settings.min_drop)

    if settings.strip_alignment == "mean":
        strip_angle = np.where(np.isfinite(surface.angle), np.nanmean(surface.angle), np.nan)
    else:
        strip_angle = surface.angle
    # the fitted line's height where it crosses the strip's centre line
    surface_height = surface.offset / np.cos(surface.angle - strip_angle)

    samples = strip_samples(plane.position, plane.velocity, volume, strip_angle,
                            strip_width=settings.strip_width, drum_width=drum_width)
    profile = velocity_profile(samples, drum_radius=drum_radius, sublayer_count=settings.sublayer_count)
    mean_surface = float(np.nanmean(surface_height)) if np.isfinite(surface_height).any() else np.nan
    box = sliding_box(samples, box_height=settings.box_height, step=settings.box_step,
                      lowest=-drum_radius + 0.5 * settings.box_height,
                      highest=mean_surface - 0.5 * settings.box_height)
    layer = flowing_layer(profile, box, surface_height=mean_surface)
    series = surface_speed_series(samples, surface_height, band=settings.surface_band)
    peaks = np.array([np.nanmax(series[a:b + 1]) if np.isfinite(series[a:b + 1]).any() else np.nan
                      for a, b in zip(avalanches.start_index, avalanches.end_index)], dtype=np.float64)
    flux = mass_flux_check(samples, layer, angular_velocity=omega, drum_radius=drum_radius)
    return RunAnalysis(drum_radius=drum_radius, drum_width=drum_width, angular_velocity=angular_velocity,
                       particle_diameter=diameter, settings=settings, time=time, surface=surface,
                       avalanches=avalanches, strip_angle=strip_angle, profile=profile, sliding_box=box,
                       layer=layer, surface_speed=SurfaceSpeeds(series=series, avalanche_peak=peaks),
                       mass_flux=flux)
