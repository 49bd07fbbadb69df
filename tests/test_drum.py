"""Whole-drum runs: the seed's 20 rpm scene stays contained with small overlaps and its bed turns
with the drum; fills are reproducible; the captured graph gives exactly what kernel-by-kernel
stepping gives."""

import math

import numpy as np
import pytest

from warp_tumbler.analysis.frame import bed_coordinates, to_drum_plane
from warp_tumbler.analysis.surface import SurfaceGrid, fit_free_surface
from warp_tumbler.config import load_config
from warp_tumbler.plan import plan_run
from warp_tumbler.simulation import Simulation


def core_rotation(snapshot, cfg, depth):
    """Angular velocity / Omega of the bed's core: the centres more than `depth` [m] below the free
    surface (fitted as docs/ANALYSIS.md does, default settings), as the least-squares rigid rotation
    about the drum axis, sum (x v_y - y v_x) / sum rho^2."""
    d, R = cfg.particles.diameter, cfg.drum.radius
    omega = cfg.drum.angular_velocity
    plane = to_drum_plane(snapshot["position"][None], snapshot["velocity"][None], gravity=cfg.scene.gravity,
                          angular_velocity=omega)
    xy, vxy = plane.position[0], plane.velocity[0]
    grid = SurfaceGrid.for_drum(drum_radius=R, drum_width=cfg.drum.width, grid_spacing=d / 4, smoothing_length=d / 2)
    volume = np.full(len(xy), math.pi / 6.0 * d**3)
    angle, offset, _, _ = fit_free_surface(xy, volume, grid, drum_radius=R, fit_fraction=0.8, surface_solid_fraction=0.5)
    _, height = bed_coordinates(xy, angle)
    core = offset - height > depth
    assert core.sum() > 50
    spin = np.sum(xy[core, 0] * vxy[core, 1] - xy[core, 1] * vxy[core, 0]) / np.sum(xy[core] ** 2)
    return spin / abs(omega)


def test_air_20rpm_short_run_contained_with_small_overlaps(device):
    """Settle, spin up over 0.5 s and run to t = 1 s (the flow is fully developed by 0.7 s):
    every sphere stays inside the drum and no overlap, sphere-sphere or sphere-wall, reaches
    1% of d (the criterion the scene's stiffness was chosen by; measured peak 0.87% d).

    The walls carry the bed: at the end of the ramp (t = 0.5 s, bed angle 29 deg, below the angle of
    repose, so nothing has flowed yet) its core, the centres more than 3 d below the free surface,
    turns at Omega within 1% (rigid rotation up to the contacts' elastic creep; measured -0.2%).
    Once the layer flows (0.7-1.0 s) the core lags: the spheres at the wall slip and roll on it by
    5-8% of Omega R (docs/VALIDATION.md: the layer carries 0.86 of the rigid-rotation flux at 20 rpm),
    so there the check is a regression band: the core 4 d deep turns at 0.85-1.0 Omega, mean over
    the four snapshots (measured 0.93)."""
    cfg = load_config("air_20rpm", {"run.duration": 1.0, "output.record_start": 0.0,
                                    "output.snapshot_interval": 0.1})
    sim = Simulation(cfg, device=device)
    fill = sim.settle()
    assert fill.settled
    snapshots = []
    sim.run(on_snapshot=snapshots.append)
    d, radius, width = cfg.particles.diameter, cfg.drum.radius, cfg.drum.width
    overlaps = np.array([s["max_overlap"] for s in snapshots[1:]])
    assert overlaps.max() < 0.01 * d
    for s in snapshots:
        x = s["position"].astype(float)
        assert np.hypot(x[:, 0], x[:, 1]).max() < radius - 0.49 * d
        assert x[:, 2].min() > 0.49 * d and x[:, 2].max() < width - 0.49 * d
    times = np.array([s["time"] for s in snapshots])
    ramp_end = int(np.argmin(np.abs(times - cfg.drum.spin_up_time)))
    assert core_rotation(snapshots[ramp_end], cfg, 3.0 * d) == pytest.approx(1.0, abs=0.01)
    flowing = [core_rotation(s, cfg, 4.0 * d) for s in snapshots if s["time"] > 0.65]
    assert len(flowing) == 4 and 0.85 < np.mean(flowing) < 1.0


def tiny(device, use_graph=True, seed=None):
    overrides = {"run.duration": 0.1}
    if seed is not None:
        overrides["fill.seed"] = seed
    cfg = load_config("test_tiny", overrides)
    sim = Simulation(cfg, device=device, use_graph=use_graph)
    sim.settle()
    snaps = []
    sim.run(on_snapshot=snaps.append)
    return sim, snaps


@pytest.fixture(scope="module")
def tiny_run(device):
    """tiny(device): test_tiny for 0.1 s from its seed's fill, graph captured, snapshots in order."""
    return tiny(device)


def test_same_seed_same_run_and_graph_equals_eager(device, tiny_run):
    """Reproducible from the seed (identical arrays), and the captured graph replays exactly the
    launches of eager stepping; another seed gives another fill."""
    _, a = tiny_run
    _, b = tiny(device)
    _, c = tiny(device, use_graph=False)
    _, other = tiny(device, seed=8)
    for k in ("position", "velocity", "angular_velocity"):
        np.testing.assert_array_equal(a[-1][k], b[-1][k])
        np.testing.assert_array_equal(a[-1][k], c[-1][k])
    assert not np.array_equal(a[0]["position"], other[0]["position"])


def test_plan_puts_snapshots_on_block_ends():
    """dt never exceeds t_c / steps_per_contact_time and a snapshot interval is whole blocks."""
    for name in ("air_2rpm", "air_5rpm", "air_20rpm", "quickstart", "test_tiny"):
        cfg = load_config(name)
        plan = plan_run(cfg)
        assert plan.dt <= plan.contact_time / cfg.contact.steps_per_contact_time
        assert plan.dt > 0.95 * plan.contact_time / cfg.contact.steps_per_contact_time
        assert plan.substeps_per_block % 2 == 0
        assert plan.snapshot_interval == pytest.approx(cfg.output.snapshot_interval, rel=1e-6)
        assert plan.snapshot_count == pytest.approx(
            (cfg.run.duration - cfg.output.record_start) / cfg.output.snapshot_interval + 1, abs=1)


def test_overlapped_snapshot_writes_record_the_same_run(device, tiny_run):
    """run(overlap_writes=True) hands each snapshot over after the next slot is launched (the
    simulate command's writer); the snapshots must be the very arrays of the in-order run (tiny_run:
    the same scene, overlap_writes=False)."""
    cfg = load_config("test_tiny", {"run.duration": 0.1})
    sim = Simulation(cfg, device=device)
    sim.settle()
    snaps = []
    sim.run(on_snapshot=snaps.append, overlap_writes=True)
    recorded = [tiny_run[1], snaps]
    assert len(recorded[0]) == len(recorded[1]) == sim.plan.snapshot_count
    for a, b in zip(*recorded):
        assert a["time"] == b["time"]
        for name in ("position", "velocity", "angular_velocity"):
            assert np.array_equal(a[name], b[name])
