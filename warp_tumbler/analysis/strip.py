"""The bed-aligned strip through the drum centre: velocity profile, sliding box, surface speed, mass flux.

The strip is |along| ≤ strip_width/2, −R ≤ height ≤ R in each snapshot's bed-aligned frame (see
frame.py), cut into ``sublayer_count`` sub-layers of equal height. Every quantity is an average
over the particle centres that fall in a region, pooled over all snapshots, as the seed does.
Fluxes are solid volume fluxes per unit drum width [m²/s]: the sum of V_p u_p over the centres in
a region, divided by the strip width, the drum width and the snapshot count, which is the flux
through a line across the layer averaged over the strip's width.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from warp_tumbler.analysis.frame import bed_coordinates, streamwise_velocity

WELL_SAMPLED_FRACTION = 0.1  # a bin counts once it holds this fraction of the median occupied bin's centres


@dataclass(frozen=True, kw_only=True)
class StripSamples:
    """Every particle centre that fell in the strip, pooled over snapshots (M samples)."""

    height: np.ndarray
    """(M,) [m]: height above the drum axis along the bed normal."""
    velocity: np.ndarray
    """(M,) [m/s]: streamwise (downhill) velocity."""
    volume: np.ndarray
    """(M,) [m³]: sphere volume."""
    snapshot: np.ndarray
    """(M,) int: snapshot index."""
    snapshot_count: int
    strip_width: float
    """[m]: width of the strip along the surface."""
    drum_width: float
    """[m]: axial width of the drum."""

    def flux(self, mask: np.ndarray) -> float:
        """Solid volume flux per unit drum width [m²/s] carried by the samples in `mask`."""
        return float(np.sum(self.volume[mask] * self.velocity[mask])) / (
            self.strip_width * self.drum_width * self.snapshot_count)


@dataclass(frozen=True, kw_only=True)
class VelocityProfile:
    """Time-averaged streamwise velocity in the strip's sub-layers."""

    edges: np.ndarray
    """(N_s + 1,) [m]: sub-layer boundaries, height above the drum axis along the bed normal."""
    height: np.ndarray
    """(N_s,) [m]: sub-layer mid-heights."""
    velocity: np.ndarray
    """(N_s,) [m/s]: mean streamwise velocity of all centres in the sub-layer; NaN where none."""
    count: np.ndarray
    """(N_s,) int: centres pooled over all snapshots."""
    well_sampled: np.ndarray
    """(N_s,) bool: sub-layers holding at least WELL_SAMPLED_FRACTION of the median occupied one."""
    solid_fraction: np.ndarray
    """(N_s,): mean solid fraction (centre volume over the part of the sub-layer inside the drum)."""
    flux: np.ndarray
    """(N_s,) [m²/s]: solid volume flux per unit drum width carried by the sub-layer."""


@dataclass(frozen=True, kw_only=True)
class SlidingBox:
    """Mean streamwise velocity of a box of height ``box_height`` slid down the strip."""

    height: np.ndarray
    """(B,) [m]: box centre heights above the drum axis."""
    velocity: np.ndarray
    """(B,) [m/s]: mean streamwise velocity of the centres in the box; NaN where too few."""
    count: np.ndarray
    """(B,) int: centres in the box, pooled over snapshots."""
    box_height: float
    """[m]"""


@dataclass(frozen=True, kw_only=True)
class FlowingLayer:
    """Flowing-layer thickness by the sliding-box rule and the surface speed of the mean profile."""

    surface_height: float
    """[m]: time-mean height of the free surface at the strip centre, above the drum axis."""
    zero_velocity_height: float
    """[m]: centre of the box of least |mean streamwise velocity| (the layer's base)."""
    thickness: float
    """[m]: δ = surface_height − zero_velocity_height."""
    surface_speed: float
    """[m/s]: largest mean velocity of the time-averaged profile (well-sampled sub-layers)."""
    surface_speed_height: float
    """[m]: mid-height of the sub-layer holding it."""
    speed_at_surface: float
    """[m/s]: the time-averaged profile at the mean surface height (linear between well-sampled
    sub-layers). Less sensitive to N_s than the maximum, which often sits in a sparse sub-layer
    above the mean surface, filled by spheres hopping over the bed."""


@dataclass(frozen=True, kw_only=True)
class MassFluxCheck:
    """The flux the flowing layer carries against what rigid rotation brings up below it."""

    layer_flux: float
    """[m²/s]: measured solid flux per unit width above the layer's base (downhill, > 0)."""
    bed_flux: float
    """[m²/s]: measured solid flux below the base (uphill, < 0); steady mass balance wants −layer_flux."""
    bed_solid_fraction: float
    """Mean solid fraction of the strip between the drum wall and the layer's base."""
    rigid_rotation_flux: float
    """[m²/s]: φ_bed Ω (R² − h₀² − w²/3)/2, the flux of rigid rotation below the base h₀ across
    the strip (half-width w), averaged over the strip's width."""
    seed_formula_flux: float
    """[m²/s]: φ_bed Ω (R² − δ²)/2, the seed's form (surface through the axis, a line-thin strip)."""

    @property
    def ratio(self) -> float:
        """layer_flux / rigid_rotation_flux: 1 for a steady layer that carries back what the bed brings up."""
        return self.layer_flux / self.rigid_rotation_flux if self.rigid_rotation_flux else np.nan


def strip_samples(xy: np.ndarray, vxy: np.ndarray, volume: np.ndarray, strip_angle: np.ndarray, *,
                  strip_width: float, drum_width: float) -> StripSamples:
    """Pool the strip's centres over snapshots.

    xy, vxy: (T, N, 2) canonical-frame centres [m] and velocities [m/s]; volume: (N,) [m³];
    strip_angle: (T,) [rad] bed angle the strip is aligned with in each snapshot (NaN: skipped).
    """
    snapshot_count = xy.shape[0]
    aligned = np.isfinite(strip_angle)
    angle = np.where(aligned, strip_angle, 0.0)
    along, height = bed_coordinates(xy, angle)
    inside = (np.abs(along) <= 0.5 * strip_width) & aligned[:, None]
    snapshot = np.broadcast_to(np.arange(snapshot_count)[:, None], inside.shape)[inside]
    return StripSamples(height=height[inside], velocity=streamwise_velocity(vxy, angle)[inside],
                        volume=np.broadcast_to(volume, inside.shape)[inside], snapshot=snapshot,
                        snapshot_count=int(aligned.sum()), strip_width=strip_width, drum_width=drum_width)


def strip_area(lower, upper, half_width: float, drum_radius: float):
    """Area [m²] of the strip between heights lower and upper [m] that lies inside the drum's circle."""

    def below(h):  # area of {|along| ≤ min(w, √(R² − y²)), −R ≤ y ≤ h}
        h = np.clip(h, -drum_radius, drum_radius)
        corner = np.sqrt(max(drum_radius**2 - half_width**2, 0.0))  # above |y| = corner the circle is narrower
        def circle(y):  # ∫_{-R}^{y} 2√(R² − s²) ds
            return y * np.sqrt(drum_radius**2 - y**2) + drum_radius**2 * np.arcsin(y / drum_radius) \
                + 0.5 * np.pi * drum_radius**2
        low_cap = circle(np.minimum(h, -corner))
        middle = 2.0 * half_width * np.clip(h + corner, 0.0, 2.0 * corner)
        high_cap = np.where(h > corner, circle(h) - circle(corner), 0.0)
        return low_cap + middle + high_cap

    return below(np.asarray(upper, dtype=np.float64)) - below(np.asarray(lower, dtype=np.float64))


def well_sampled(count: np.ndarray) -> np.ndarray:
    """Bins with enough centres for a mean: at least WELL_SAMPLED_FRACTION of the median occupied bin."""
    occupied = count[count > 0]
    if occupied.size == 0:
        return np.zeros(count.shape, dtype=bool)
    return count >= max(1.0, WELL_SAMPLED_FRACTION * float(np.median(occupied)))


def velocity_profile(samples: StripSamples, *, drum_radius: float, sublayer_count: int) -> VelocityProfile:
    """Time-averaged streamwise velocity in `sublayer_count` sub-layers spanning heights −R..R."""
    edges = np.linspace(-drum_radius, drum_radius, sublayer_count + 1)
    layer = np.clip(np.searchsorted(edges, samples.height, side="right") - 1, 0, sublayer_count - 1)
    inside = (samples.height >= -drum_radius) & (samples.height <= drum_radius)
    layer = layer[inside]

    def total(weights):
        return np.bincount(layer, weights=weights[inside], minlength=sublayer_count)

    count = np.bincount(layer, minlength=sublayer_count)
    with np.errstate(invalid="ignore", divide="ignore"):
        velocity = np.where(count > 0, total(samples.velocity) / count, np.nan)
        area = strip_area(edges[:-1], edges[1:], 0.5 * samples.strip_width, drum_radius)
        solid_fraction = np.where(area > 0, total(samples.volume) / (
            samples.snapshot_count * samples.drum_width * area), np.nan)
    flux = total(samples.volume * samples.velocity) / (samples.strip_width * samples.drum_width * samples.snapshot_count)
    return VelocityProfile(edges=edges, height=0.5 * (edges[:-1] + edges[1:]), velocity=velocity, count=count,
                           well_sampled=well_sampled(count), solid_fraction=solid_fraction, flux=flux)


def sliding_box(samples: StripSamples, *, box_height: float, step: float, lowest: float,
                highest: float) -> SlidingBox:
    """Slide a box of height `box_height` [m] in steps `step` [m], centres from lowest to highest [m]."""
    centres = np.arange(lowest, highest + 0.5 * step, step) if highest >= lowest else np.zeros(0)
    order = np.argsort(samples.height)
    heights = samples.height[order]
    running = np.concatenate([[0.0], np.cumsum(samples.velocity[order])])
    first = np.searchsorted(heights, centres - 0.5 * box_height, side="left")
    last = np.searchsorted(heights, centres + 0.5 * box_height, side="right")
    count = last - first
    with np.errstate(invalid="ignore", divide="ignore"):
        velocity = np.where(well_sampled(count), (running[last] - running[first]) / count, np.nan)
    return SlidingBox(height=centres, velocity=velocity, count=count, box_height=box_height)


def flowing_layer(profile: VelocityProfile, box: SlidingBox, *, surface_height: float) -> FlowingLayer:
    """δ from the box of least |mean velocity| and U_surface from the mean profile's maximum."""
    usable = np.isfinite(box.velocity)
    if usable.any():
        zero = float(box.height[usable][np.argmin(np.abs(box.velocity[usable]))])
    else:
        zero = np.nan
    good = profile.well_sampled & np.isfinite(profile.velocity)
    if good.any():
        top = int(np.nanargmax(np.where(good, profile.velocity, np.nan)))
        speed, speed_height = float(profile.velocity[top]), float(profile.height[top])
        at_surface = float(np.interp(surface_height, profile.height[good], profile.velocity[good]))
    else:
        speed = speed_height = at_surface = np.nan
    return FlowingLayer(surface_height=surface_height, zero_velocity_height=zero, thickness=surface_height - zero,
                        surface_speed=speed, surface_speed_height=speed_height, speed_at_surface=at_surface)


def surface_speed_series(samples: StripSamples, surface_height: np.ndarray, *, band: float) -> np.ndarray:
    """(T,) [m/s]: per snapshot, the mean streamwise velocity of strip centres above surface − band.

    surface_height: (T,) [m] that snapshot's free-surface height at the strip centre. NaN where the
    band holds no centre.
    """
    snapshot_count = surface_height.shape[0]
    in_band = samples.height >= surface_height[samples.snapshot] - band
    count = np.bincount(samples.snapshot[in_band], minlength=snapshot_count)
    total = np.bincount(samples.snapshot[in_band], weights=samples.velocity[in_band], minlength=snapshot_count)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / count, np.nan)


def rigid_rotation_flux(*, angular_velocity: float, drum_radius: float, base_height: float,
                        strip_half_width: float, solid_fraction: float) -> float:
    """Solid flux per unit width [m²/s] of rigid rotation between the wall and height `base_height`.

    Across the line at distance a from the strip's centre the bed turning at Ω carries
    φ Ω (R² − a² − h₀²)/2; averaged over |a| ≤ w that is φ Ω (R² − w²/3 − h₀²)/2.
    """
    return 0.5 * solid_fraction * angular_velocity * (
        drum_radius**2 - strip_half_width**2 / 3.0 - base_height**2)


def mass_flux_check(samples: StripSamples, layer: FlowingLayer, *, angular_velocity: float,
                    drum_radius: float) -> MassFluxCheck:
    """Measured layer and bed fluxes against rigid rotation below the layer's base (Ω ≥ 0 [rad/s])."""
    base = layer.zero_velocity_height
    in_layer = samples.height >= base
    in_bed = ~in_layer & (samples.height >= -drum_radius)
    half_width = 0.5 * samples.strip_width
    area = float(strip_area(-drum_radius, base, half_width, drum_radius)) if np.isfinite(base) else np.nan
    bed_solid_fraction = float(np.sum(samples.volume[in_bed])) / (samples.snapshot_count * samples.drum_width * area) \
        if area > 0 else np.nan
    return MassFluxCheck(
        layer_flux=samples.flux(in_layer), bed_flux=samples.flux(in_bed), bed_solid_fraction=bed_solid_fraction,
        rigid_rotation_flux=rigid_rotation_flux(angular_velocity=angular_velocity, drum_radius=drum_radius,
                                                base_height=base, strip_half_width=half_width,
                                                solid_fraction=bed_solid_fraction),
        seed_formula_flux=rigid_rotation_flux(angular_velocity=angular_velocity, drum_radius=drum_radius,
                                              base_height=layer.thickness, strip_half_width=0.0,
                                              solid_fraction=bed_solid_fraction))
