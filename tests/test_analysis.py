"""Analysis on synthetic snapshots whose answers are known (warp_tumbler.analysis, numpy only).

Geometry is the seed's resolved scene: R = 89.7 mm, W = 45.6 mm, d = 12.5 mm.
"""

import math

import numpy as np
import pytest

from warp_tumbler.analysis import AnalysisSettings, analyze_snapshots
from warp_tumbler.analysis import synthetic
from warp_tumbler.analysis.avalanches import detect_avalanches
from warp_tumbler.analysis.frame import to_drum_plane
from warp_tumbler.analysis.strip import FlowingLayer, mass_flux_check, strip_area, strip_samples

R, W, D = 0.0897, 0.0456, 0.0125
RPM = 2.0 * math.pi / 60.0  # [rad/s] per rpm


def analyze(position, velocity, *, angular_velocity, gravity=(0.0, -9.81, 0.0), settings=None, time=None):
    time = np.arange(position.shape[0]) / 30.0 if time is None else time
    return analyze_snapshots(time, position, velocity, np.full(position.shape[1], 0.5 * D), drum_radius=R,
                             drum_width=W, angular_velocity=angular_velocity, gravity=gravity, settings=settings)


def turned_bed(rpm, *, seed=4, bed_angle=math.radians(25.0), turn=math.radians(40.0), snapshots=12):
    """A crystal-faced bed (planar surface, angle bed_angle) turning rigidly through `turn` with the drum."""
    rng = np.random.default_rng(seed)
    bed = synthetic.crystal_bed(drum_radius=R, drum_width=W, diameter=D, bed_angle=bed_angle, rng=rng)
    omega = rpm * RPM
    if omega < 0:
        bed[:, 0] *= -1.0  # a clockwise drum lifts the bed on the -x side
    time = np.linspace(0.0, turn / abs(omega), snapshots)
    position, velocity = synthetic.rigid_rotation(bed, angular_velocity=omega, time=time)
    return time, position, velocity, omega, bed_angle + abs(omega) * time


@pytest.mark.parametrize("rpm", [5.0, -2.0])
def test_rigid_bed_angle_recovered_for_both_senses(rpm):
    """A planar bed turning rigidly with the drum: the fitted angle follows β₀ + |Ω|t, positive either way.

    Tolerance 0.5° (the issue's): the crystal face's 0.05 d jitter makes the true line itself
    uncertain by ~0.3° over the fitted chord.
    """
    time, position, velocity, omega, expected = turned_bed(rpm)
    result = analyze(position, velocity, angular_velocity=omega, time=time)
    assert np.all(result.surface.column_count >= 20)
    np.testing.assert_allclose(np.degrees(result.surface.angle), np.degrees(expected), atol=0.5)


def test_bed_angle_independent_of_gravity_direction():
    """Turning the whole scene and gravity together about the axis changes no angle (to 1e-6°, round-off)."""
    time, position, velocity, omega, _ = turned_bed(5.0)
    upright = analyze(position, velocity, angular_velocity=omega, time=time)
    turn = math.radians(70.0)
    gravity = synthetic.rotate_about_axis(np.array([0.0, -9.81, 0.0]), turn)
    turned = analyze(synthetic.rotate_about_axis(position, turn), synthetic.rotate_about_axis(velocity, turn),
                     angular_velocity=omega, gravity=gravity, time=time)
    np.testing.assert_allclose(np.degrees(turned.surface.angle), np.degrees(upright.surface.angle), atol=1e-6)


@pytest.mark.parametrize("rpm, alignment", [(5.0, "snapshot"), (-2.0, "snapshot"), (5.0, "mean")])
def test_rigid_rotation_profile_is_omega_times_height(rpm, alignment):
    """Streamwise velocity of a rigidly turning bed is |Ω|·height (uphill below the axis) for both senses.

    Rigid rotation gives Ω·height in a strip at any angle, so the strip fixed at the mean angle
    must give it too. Tolerance |Ω|·Δ/2 with Δ = 2R/N_s the sub-layer height: the mean height of
    the centres in a sub-layer can lie anywhere inside it, and the profile is plotted at its
    mid-height.
    """
    time, position, velocity, omega, _ = turned_bed(rpm)
    result = analyze(position, velocity, angular_velocity=omega, time=time,
                     settings=AnalysisSettings(strip_alignment=alignment))
    if alignment == "mean":
        np.testing.assert_allclose(result.strip_angle, np.mean(result.surface.angle), rtol=1e-12)
    p = result.profile
    good = p.well_sampled
    assert good.sum() >= 8
    sublayer = 2.0 * R / result.settings.sublayer_count
    np.testing.assert_allclose(p.velocity[good], abs(omega) * p.height[good], atol=abs(omega) * sublayer / 2)
    assert np.all(p.velocity[good] < 0.0)  # the bed lies below the axis: it all moves uphill


def test_random_beds_angle_unbiased():
    """Randomly packed beds (no crystal faces) cut by planes at random angles: no bias in the fitted angle.

    A random bed of ~200 spheres defines its surface angle only so well: over 120 such beds this
    method's error was 0.53° rms with mean −0.04° (a topmost-centre fit did no better, 0.45° vs
    0.44° on 30). Tolerances for 10 beds, three standard errors: rms < 0.9° (0.53° × (1 + 3/√20)),
    |mean| < 0.5° (3 × 0.53/√10).
    """
    rng = np.random.default_rng(3)
    errors = []
    for _ in range(10):
        angle = math.radians(rng.uniform(15.0, 45.0))
        bed = synthetic.random_bed(drum_radius=R, drum_width=W, diameter=D, bed_angle=angle, rng=rng)
        result = analyze(bed[None], np.zeros_like(bed[None]), angular_velocity=5 * RPM)
        errors.append(math.degrees(result.surface.angle[0] - angle))
    errors = np.array(errors)
    assert np.sqrt(np.mean(errors**2)) < 0.9
    assert abs(errors.mean()) < 0.5


def test_flying_spheres_do_not_move_the_surface():
    """Three spheres 1.5-2 d above the surface (saltating) leave the fitted line where it was.

    Each alone raises the smoothed solid fraction to ~0.1, below the ~0.25 threshold, so the
    change is round-off level; tolerance 0.01° and 0.01 d. (A topmost-centre rule would follow them.)
    """
    rng = np.random.default_rng(5)
    angle = math.radians(30.0)
    bed = synthetic.crystal_bed(drum_radius=R, drum_width=W, diameter=D, bed_angle=angle, rng=rng)
    tangent, normal = np.array([math.cos(angle), math.sin(angle)]), np.array([-math.sin(angle), math.cos(angle)])
    flyers = np.array([[a * R, h * D] for a, h in ((-0.6, 1.5), (0.0, 2.0), (0.6, 1.7))])
    flyers = np.column_stack([flyers[:, :1] * tangent + flyers[:, 1:] * normal, np.full(3, 0.5 * W)])
    both = np.concatenate([bed, flyers])
    quiet = analyze(bed[None], np.zeros_like(bed[None]), angular_velocity=5 * RPM)
    flying = analyze(both[None], np.zeros_like(both[None]), angular_velocity=5 * RPM)
    assert abs(math.degrees(flying.surface.angle[0] - quiet.surface.angle[0])) < 0.01
    assert abs(flying.surface.offset[0] - quiet.surface.offset[0]) < 0.01 * D


def test_linear_profile_gives_thickness_and_surface_speed():
    """A layer with u = U_s (h − h₀)/δ: the sliding box finds h₀, δ = surface − h₀, U_surface the top layer's.

    Uniformly spread centres (8 snapshots of 3000) below a plane 0.2 d under the axis, δ = 3.7 d.
    Tolerances: h₀ within 0.1 d (two box steps of d/20 plus sampling noise, seen ±0.03 d); the
    fitted surface within 0.1 d (Poisson roughness, seen +0.06 d), so δ within 0.15 d; the profile
    maximum is the mean of the top sub-layer, u at its centres' mean height, within 1% (seen 0.3%),
    and the profile at the surface lies between that and U_s (the interpolation clamps to the top
    sub-layer when the surface is above its mid-height);
    a snapshot's surface speed is u at d/2 below the surface (band d): each within 5% (a snapshot's
    fitted surface scatters ±0.15 d, ±4% of u), their mean within 2.5% (the +0.06 d mean offset
    moves it 1.5%).
    """
    rng = np.random.default_rng(0)
    angle, surface, thickness, speed = math.radians(30.0), -0.2 * D, 3.7 * D, 0.25
    base = surface - thickness
    position = np.stack([synthetic.uniform_bed(count=3000, drum_radius=R, drum_width=W, bed_angle=angle,
                                               surface_height=surface, rng=rng) for _ in range(8)])
    velocity = synthetic.bed_frame_velocity(position, bed_angle=angle,
                                            streamwise=lambda along, h: speed * (h - base) / thickness)
    result = analyze(position, velocity, angular_velocity=5 * RPM)
    layer, p = result.layer, result.profile
    assert abs(layer.zero_velocity_height - base) < 0.1 * D
    assert abs(layer.surface_height - surface) < 0.1 * D
    assert abs(layer.thickness - thickness) < 0.15 * D
    top = np.nonzero(p.well_sampled)[0].max()
    assert p.edges[top] < surface <= p.edges[top + 1]
    top_mean_height = 0.5 * (p.edges[top] + surface)  # centres fill the top sub-layer up to the surface
    assert layer.surface_speed == pytest.approx(speed * (top_mean_height - base) / thickness, rel=0.01)
    # the profile at the fitted surface: between the top sub-layer's value and the prescribed U_s
    assert speed * (top_mean_height - base) / thickness * 0.99 <= layer.speed_at_surface <= speed * 1.01
    band_speed = speed * (surface - 0.5 * D - base) / thickness
    np.testing.assert_allclose(result.surface_speed.series, band_speed, rtol=0.05)
    assert result.surface_speed.series.mean() == pytest.approx(band_speed, rel=0.025)


def test_mass_flux_check_on_consistent_flow():
    """A steady flow that conserves mass: layer flux = rigid-rotation flux = −bed flux.

    Centres spread uniformly up to the wall and the surface (through the axis), bed turning rigidly
    (u = Ω h) below h₀ = −δ, a linear layer above whose surface speed Ω(R² − a² − h₀²)/δ at
    distance a along the surface carries back exactly what the bed brings up across each line.
    Tolerance 5%: 16 snapshots of 10 000 centres leave ~12 000 in the strip, and the flux (weighted
    by |u|, largest at the wall) scattered ±4% between seeds at a fifth of that; the solid fraction
    is a plain count (±2% at the same size, tolerance 3%).
    """
    rng = np.random.default_rng(1)
    omega, angle, thickness = 5 * RPM, math.radians(30.0), 3.7 * D
    base = -thickness
    count, snapshots = 10_000, 16
    position = np.stack([synthetic.uniform_bed(count=count, drum_radius=R, drum_width=W, bed_angle=angle,
                                               surface_height=0.0, rng=rng) for _ in range(snapshots)])

    def streamwise(along, height):
        surface_speed = omega * (R**2 - along**2 - base**2) / thickness
        return np.where(height >= base, surface_speed * (height - base) / thickness, omega * height)

    velocity = synthetic.bed_frame_velocity(position, bed_angle=angle, streamwise=streamwise)
    plane = to_drum_plane(position, velocity, gravity=(0.0, -9.81, 0.0), angular_velocity=omega)
    volume = np.full(count, math.pi / 6.0 * D**3)
    samples = strip_samples(plane.position, plane.velocity, volume, np.full(snapshots, angle), strip_width=2 * D,
                            drum_width=W)
    layer = FlowingLayer(surface_height=0.0, zero_velocity_height=base, thickness=thickness,
                         surface_speed=np.nan, surface_speed_height=np.nan, speed_at_surface=np.nan)
    check = mass_flux_check(samples, layer, angular_velocity=omega, drum_radius=R)
    solid_fraction = count * volume[0] / (W * 0.5 * math.pi * R**2)
    assert check.bed_solid_fraction == pytest.approx(solid_fraction, rel=0.03)
    assert check.ratio == pytest.approx(1.0, abs=0.05)
    assert check.bed_flux == pytest.approx(-check.layer_flux, rel=0.05)
    # the seed's form leaves out the strip-width term w²/3 (w = d here): larger by d²/3/(R² − δ²)
    assert check.seed_formula_flux / check.rigid_rotation_flux == pytest.approx(
        (R**2 - thickness**2) / (R**2 - D**2 / 3 - thickness**2), rel=1e-12)


def test_strip_area_exact_cases():
    """The strip ∩ circle area: the whole circle for a strip wider than the drum, 2w·Δh near the axis."""
    assert strip_area(-R, R, 2 * R, R) == pytest.approx(math.pi * R**2, rel=1e-12)
    assert strip_area(-0.01, 0.02, D, R) == pytest.approx(2 * D * 0.03, rel=1e-12)
    # a strip as wide as the drum, half height: the half disk
    assert strip_area(-R, 0.0, R, R) == pytest.approx(0.5 * math.pi * R**2, rel=1e-12)
    # the parts add up
    assert strip_area(-R, 0.03, D, R) + strip_area(0.03, R, D, R) == pytest.approx(strip_area(-R, R, D, R))


def sawtooth(**noise):
    """2 rpm at 30 snapshots/s: rises of 0.4° per snapshot, avalanches of 5 snapshots."""
    static = np.radians([32.0, 33.5, 31.0, 32.5, 34.0])
    dynamic = np.radians([25.0, 26.0, 24.5, 25.5, 25.0, 26.5])
    return synthetic.sawtooth_angles(snapshot_interval=1 / 30, angular_velocity=2 * RPM, static_angles=static,
                                     dynamic_angles=dynamic, fall_snapshots=5), static, dynamic


def test_sawtooth_peaks_and_troughs_exact():
    """A noise-free sawtooth: every peak and trough at its index; statistics exact (to round-off)."""
    (series, peaks, troughs), static, dynamic = sawtooth()
    found = detect_avalanches(series, min_drop=math.radians(1.0))
    np.testing.assert_array_equal(found.peak_index, peaks)
    # the first sample (a trough) is the series' start: not a confirmed dynamic angle
    np.testing.assert_array_equal(found.trough_index, troughs)
    np.testing.assert_array_equal(found.start_index, peaks)
    np.testing.assert_array_equal(found.end_index, troughs)
    assert found.static_angle.count == 5 and found.dynamic_angle.count == 5
    assert found.static_angle.mean == pytest.approx(static.mean(), abs=1e-12)
    assert found.static_angle.std == pytest.approx(static.std(ddof=1), abs=1e-12)
    assert found.dynamic_angle.mean == pytest.approx(dynamic[1:].mean(), abs=1e-12)
    assert found.dynamic_angle.std == pytest.approx(dynamic[1:].std(ddof=1), abs=1e-12)


def test_sawtooth_with_noise_and_a_stall():
    """Noise of ±0.3° and a 0.3° pause-and-rise inside one avalanche: the same five avalanches.

    With hysteresis 1° neither the noise (peak-to-peak 0.6°) nor the stall with noise on it (at
    most a 0.9° rise) makes or splits an avalanche. A found extreme may be a neighbour of the true one, where noise
    outweighs the 0.4° rigid step: index within 1, angle within the noise amplitude 0.3°, and so
    the mean and sample std within 0.3° of the noise-free ones.
    """
    (series, peaks, troughs), static, dynamic = sawtooth()
    stall = peaks[2] + 2
    series = series.copy()
    series[stall + 1] = series[stall] + math.radians(0.3)  # the falling bed briefly lifts again
    noisy = series + np.radians(np.random.default_rng(7).uniform(-0.3, 0.3, series.size))
    found = detect_avalanches(noisy, min_drop=math.radians(1.0))
    assert found.peak_index.size == 5 and found.trough_index.size == 5
    assert np.all(np.abs(found.peak_index - peaks) <= 1)
    assert np.all(np.abs(found.trough_index - troughs) <= 1)
    tolerance = math.radians(0.3)
    assert found.static_angle.mean == pytest.approx(static.mean(), abs=tolerance)
    assert found.static_angle.std == pytest.approx(static.std(ddof=1), abs=tolerance)
    assert found.dynamic_angle.mean == pytest.approx(dynamic[1:].mean(), abs=tolerance)
    assert found.angle_noise == pytest.approx(math.radians(0.3) / math.sqrt(3.0), rel=0.5)


def test_continuous_flow_has_no_avalanches():
    """A steadily rolling bed (a constant angle with ±0.4° noise) shows no avalanche at 1° hysteresis."""
    series = math.radians(30.0) + np.radians(np.random.default_rng(2).uniform(-0.4, 0.4, 300))
    found = detect_avalanches(series, min_drop=math.radians(1.0))
    assert found.peak_index.size == 0 and found.trough_index.size == 0
    assert found.static_angle.count == 0 and math.isnan(found.static_angle.mean)


def test_series_starting_inside_an_avalanche():
    """A record that opens mid-fall: its first sample is no static angle; the rest are found."""
    (series, peaks, troughs), _, _ = sawtooth()
    start = peaks[0] + 2
    found = detect_avalanches(series[start:], min_drop=math.radians(1.0))
    np.testing.assert_array_equal(found.peak_index, peaks[1:] - start)
    np.testing.assert_array_equal(found.trough_index, troughs - start)


def test_settings_are_validated_by_name():
    """A setting out of range is refused with its name, before any work."""
    with pytest.raises(ValueError, match="sublayer_count"):
        AnalysisSettings(sublayer_count=1).resolved(D)
    with pytest.raises(ValueError, match="strip_alignment"):
        AnalysisSettings(strip_alignment="sideways").resolved(D)
    resolved = AnalysisSettings().resolved(D)
    assert resolved.strip_width == pytest.approx(2 * D) and resolved.box_height == pytest.approx(D)
