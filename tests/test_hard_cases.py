"""Hard cases (issue #8): scenes at the edges of what the method handles, run on the CPU device.

Each must run without blow-up and with bounded error; every docstring states its bound and why,
and docs/HARD_CASES.md lists what was measured. Small scenes, a few seconds to ~20 s each.
"""

import math

import numpy as np
import pytest

from warp_tumbler.config import config_from_dict, load_config
from warp_tumbler.scene import fluid_grid_for
from warp_tumbler.drag import terminal_speed_in_tube
from warp_tumbler.simulation import Simulation, SimulationError

GRAVITY = 9.81  # [m/s^2]


# --- helpers -------------------------------------------------------------------------------------


def run_scene(cfg, device, **initial):
    """Simulation of cfg from the given initial state (or its fill), settled, run; its snapshots."""
    sim = Simulation(cfg, device=device, **initial)
    sim.settle()
    snapshots = []
    sim.run(on_snapshot=snapshots.append)
    return sim, snapshots


def tube_scene(*, density_ratio, time_step, duration, interval=0.025):
    """A sphere of 6 mm in a closed tube (the drum with gravity along its axis) of radius 2 d and
    length 4 d, liquid of 1000 kg/m^3 and 0.4 Pa s, d/h = 4: the settling geometry of
    tests/test_liquid.py, shortened. Returns (cfg, diameter, tube_radius, length)."""
    d = 0.006
    tube_radius, length = 2.0 * d, 4.0 * d
    cfg = config_from_dict({
        "scene": {"name": "hard_tube", "gravity": [0.0, 0.0, -GRAVITY]},
        "drum": {"diameter": 2.0 * tube_radius, "width": length, "rotation_rpm": 0.0},
        "particles": {"count": 1, "diameter": d, "density": density_ratio * 1000.0},
        "fill": {"settle": False}, "contact": {"stiffness_normal": 2.0e4},
        "liquid": {"density": 1000.0, "kinematic_viscosity": 0.4 / 1000.0, "cells_per_diameter": 4.0,
                   "margin_cells": 2, "time_step": time_step},
        "run": {"duration": duration}, "output": {"snapshot_interval": interval}})
    return cfg, d, tube_radius, length


def tube_start(d, length):
    """Near the top of the tube, 0.2 h off the axis in x and y (no symmetry to hide behind)."""
    return np.array([[0.3e-3, -0.2e-3, length - 1.5 * d]])


def start_liquid_hydrostatic(sim):
    """Give both liquid states the hydrostatic pressure of the liquid, p = rho_f g . x (mean
    removed): the pressure of a liquid at rest, which the solver otherwise has to build from 0."""
    stepper = sim.stepper
    x, y, z = stepper.grid.cell_centres()
    g = np.asarray(sim.cfg.scene.gravity)
    p = sim.cfg.liquid.density * (g[0] * x + g[1] * y + g[2] * z)
    p -= p.mean()
    for state in stepper.fluid_states:
        state.pressure.assign(p.astype(np.float32))


def drum_liquid_scene(*, count, rpm, nu, time_step, duration, particle_density=2490.0, interval=0.025,
                      liquid_density=919.0):
    """A small liquid drum (40 mm x 12 mm, spheres of 6 mm, d/h = 4: a 31 x 31 x 8 grid) turning
    from t = 0 without ramp."""
    return config_from_dict({
        "scene": {"name": "hard_drum"},
        "drum": {"diameter": 0.04, "width": 0.012, "rotation_rpm": rpm, "spin_up_time": 0.0},
        "particles": {"count": count, "diameter": 0.006, "density": particle_density},
        "fill": {"settle": False}, "contact": {"stiffness_normal": 2.0e4},
        "liquid": {"density": liquid_density, "kinematic_viscosity": nu, "cells_per_diameter": 4.0,
                   "margin_cells": 2, "time_step": time_step},
        "run": {"duration": duration}, "output": {"snapshot_interval": interval}})


def explicit_step_limit(cfg) -> float:
    """The smallest explicit limit on the fluid step known before a run [s] (docs/METHOD.md sec. 3):
    viscous rho_min h^2 / (6 mu), CFL C h / (|u| + |v|) at the drum's rigid rotation out to the
    grid's corners, and central advection 2 nu / |u|^2 of the liquid at the drum's wall (the device
    counts the liquid's share of each face only: the drum body and the beads are forced rigid)."""
    liquid, grid = cfg.liquid, fluid_grid_for(cfg)
    h = grid.spacing
    rho = (liquid.density, cfg.particles.density if cfg.particles.count else liquid.density)
    mu = liquid.dynamic_viscosity
    limits = [min(rho) * h * h / (6.0 * mu)]
    omega = abs(cfg.drum.angular_velocity)
    if omega > 0.0:
        half_x, half_y = 0.5 * grid.shape[0] * h, 0.5 * grid.shape[1] * h
        limits.append(liquid.cfl_number * h / (omega * (half_x + half_y)))
        limits.append(2.0 * (mu / liquid.density) / (omega * cfg.drum.radius) ** 2)
    return min(limits)


def polar(position, velocity):
    """(distance from the axis, tangential speed, radial speed) of each sphere."""
    x = position.astype(float)
    v = velocity.astype(float)
    rho = np.hypot(x[:, 0], x[:, 1])
    return rho, (-x[:, 1] * v[:, 0] + x[:, 0] * v[:, 1]) / rho, (x[:, 0] * v[:, 0] + x[:, 1] * v[:, 1]) / rho


def assert_contained(snapshot, cfg, slack=0.01):
    """No sphere centre closer to a wall than r - slack d (a leak through a wall would first show
    as an overlap far beyond the contact stiffness's ~1% d)."""
    x = snapshot["position"].astype(float)
    d, r = cfg.particles.diameter, cfg.particles.radius
    assert np.isfinite(x).all() and np.isfinite(snapshot["velocity"]).all()
    assert np.hypot(x[:, 0], x[:, 1]).max() < cfg.drum.radius - r + slack * d
    assert x[:, 2].min() > r - slack * d and x[:, 2].max() < cfg.drum.width - r + slack * d


def interior_liquid_speed(sim, snapshot):
    """Largest liquid speed on the mid-plane inside the cylinder [m/s] (the box corners outside it
    turn with the drum's body, at up to sqrt(2) times the rim speed)."""
    grid = sim.stepper.grid
    nx, ny, _ = grid.shape
    x = grid.origin[0] + grid.spacing * (np.arange(nx) + 0.5)
    y = grid.origin[1] + grid.spacing * (np.arange(ny) + 0.5)
    X, Y = np.meshgrid(x, y)
    plane = snapshot["liquid_velocity_midplane"]
    assert np.isfinite(plane).all()
    return float(np.linalg.norm(plane, axis=2)[np.hypot(X, Y) < sim.cfg.drum.radius].max())


# --- density ratio 1.0, 1.2, 1.5 in liquid ------------------------------------------------------


NEUTRAL_REST_SPEED = 1.0e-6  # [m/s], see the test below


def test_neutrally_buoyant_sphere_stays_at_rest_in_a_liquid_at_rest(device):
    """A neutrally buoyant sphere (rho_p/rho_f = 1.0: the mixture density is uniform, so nothing
    tells sphere from liquid) in a closed tube of liquid at rest under gravity, 0.2 h off the axis,
    must stay at rest: the exact discrete answer is u = 0. Bound: sphere (and its spin's surface
    speed) and liquid below 1e-6 m/s over the run: what the pressure solver's relative tolerance
    (1e-6) of the hydrostatic increment g dt lets accumulate over the run's 75 steps (5e-7 m/s);
    it is 3e-4 of the speed the 1.2 sphere settles at in the same tube. Started here with the
    liquid's hydrostatic pressure (measured: 5e-12 m/s sphere, 1e-9 m/s liquid); the next test
    starts it the way every liquid run starts."""
    cfg, d, _, length = tube_scene(density_ratio=1.0, time_step=1.0 / 1500.0, duration=0.05)
    sim = Simulation(cfg, device=device, position=tube_start(d, length))
    sim.settle()
    start_liquid_hydrostatic(sim)
    snapshots = []
    sim.run(on_snapshot=snapshots.append)
    for s in snapshots:
        assert np.abs(s["velocity"]).max() < NEUTRAL_REST_SPEED
        assert np.abs(s["angular_velocity"]).max() * 0.5 * d < NEUTRAL_REST_SPEED
        assert np.abs(s["liquid_velocity_midplane"]).max() < NEUTRAL_REST_SPEED
    assert np.abs(snapshots[-1]["position"] - snapshots[0]["position"]).max() < 1e-3 * d


def test_neutrally_buoyant_sphere_stays_at_rest_from_the_default_liquid_start(device):
    """The same bound as the test above (1e-6 m/s), from the start every liquid run gets
    (Simulation.settle -> reset_liquid: liquid at rest in hydrostatic balance). From p = 0 instead,
    2.7e-3 m/s of spurious flow survived the first steps (the fix: LiquidStepper.hydrostatic_pressure)."""
    cfg, d, _, length = tube_scene(density_ratio=1.0, time_step=1.0 / 1500.0, duration=0.025)
    _, snapshots = run_scene(cfg, device, position=tube_start(d, length))
    assert max(np.abs(s["velocity"]).max() for s in snapshots) < NEUTRAL_REST_SPEED


@pytest.mark.parametrize("density_ratio, measured", [(1.1, 0.816), (1.5, 0.846)])
def test_light_sphere_settles_steadily_regression(device, density_ratio, measured):
    """Spheres 1.1 and 1.5 times as dense as the liquid, where explicit forcing is weakest (Uhlmann's
    rigid-body approximation fails below ~1.2; direct forcing here counts the liquid inside, Kempe &
    Froehlich 2012), settle in the tube (r/R = 1/4, Haberman factor 1.98; Re 0.03 and 0.12) at
    d/h = 4 and nu dt / h^2 = 0.059. Stable and steady: the last two speeds within 2%, not drifting
    off the axis (< 0.01 d) and not spun up by the off-axis start (surface speed of the spin < 5% of
    the settling speed; measured 0.4%), no sideways speed above 5% of it. The speed against
    drag.py's terminal speed is a regression band at this coarse grid, 0.03 around the measured
    0.816 (1.1) and 0.846 (1.5): the diffuse interface makes the sphere act larger at d/h = 4 (the
    glass sphere's convergence with h is ten Cate's container, docs/COUPLING.md). The seed's
    coupling gave 0.657 for 1.2 and 0.681 for 1.5 at this step, and moved with it (1.5: 0.80 at
    dt = 1/1500 s, 0.58 at 1/6000 s)."""
    cfg, d, tube_radius, length = tube_scene(density_ratio=density_ratio, time_step=1.0 / 3000.0, duration=0.075)
    _, snapshots = run_scene(cfg, device, position=tube_start(d, length))
    expected = terminal_speed_in_tube(diameter=d, tube_radius=tube_radius, particle_density=cfg.particles.density,
                                      fluid_density=cfg.liquid.density, viscosity=cfg.liquid.dynamic_viscosity,
                                      gravity=GRAVITY)
    speeds = np.array([-s["velocity"][0, 2] for s in snapshots])
    assert speeds[-1] / expected == pytest.approx(measured, abs=0.03)
    assert abs(speeds[-1] - speeds[-2]) < 0.02 * speeds[-1]
    drift = snapshots[-1]["position"][0, :2].astype(float) - snapshots[0]["position"][0, :2].astype(float)
    assert np.hypot(*drift) < 0.01 * d
    for s in snapshots[1:]:
        assert np.linalg.norm(s["angular_velocity"][0]) * 0.5 * d < 0.05 * speeds[-1]
        assert np.linalg.norm(s["velocity"][0, :2]) < 0.05 * speeds[-1]


def test_neutrally_buoyant_sphere_turns_with_the_liquid(device):
    """A neutrally buoyant sphere at r = R/2 in a liquid drum (40 mm x 12 mm, nu = 5e-4 m^2/s)
    started impulsively at 30 rpm: it must be carried into the liquid's rigid rotation and not
    migrate (no density difference, no centrifugal drift). Bounds after 0.15 s: tangential speed and
    spin within 2% of Omega r and Omega (the end plates spin the liquid up in (W/2)^2/(pi^2 nu) = 7 ms;
    measured 4e-4 and 2e-4 off); at every snapshot the radial speed below 3 Omega^2 r dt, the drift
    of a path advanced in straight lines over each fluid step (sphere velocity from the fit, held
    through the DEM substeps: measured 1.6 Omega^2 r dt, 0.26% of Omega r), and the centre within
    0.01 d of its start radius and mid-plane (measured 0.0015 d)."""
    cfg = drum_liquid_scene(count=1, rpm=30.0, nu=5.0e-4, time_step=5.0e-4, duration=0.15, particle_density=1000.0,
                            liquid_density=1000.0)
    d, r0, width = cfg.particles.diameter, 0.01, cfg.drum.width
    start = np.array([[r0 * math.cos(0.3), r0 * math.sin(0.3), 0.5 * width]])
    sim, snapshots = run_scene(cfg, device, position=start)
    omega, dt = cfg.drum.angular_velocity, sim.plan.fluid_dt
    for s in snapshots:
        rho, _, u_r = polar(s["position"], s["velocity"])
        assert abs(u_r[0]) < 3.0 * omega**2 * r0 * dt
        assert abs(rho[0] - r0) < 0.01 * d
        assert abs(s["position"][0, 2] - 0.5 * width) < 0.01 * d
    last = snapshots[-1]
    rho, u_theta, _ = polar(last["position"], last["velocity"])
    assert u_theta[0] == pytest.approx(omega * rho[0], rel=0.02)
    assert last["angular_velocity"][0, 2] == pytest.approx(omega, rel=0.02)
    assert np.hypot(*last["angular_velocity"][0, :2]) < 0.02 * omega


# --- dry drum at 60 rpm ---------------------------------------------------------------------------


def test_seed_drum_at_60_rpm_cataracts_contained_with_small_overlaps(device):
    """The seed's drum (179.4 mm, 338 beads of 12.5 mm) at 60 rpm, three times its fastest scene.
    This is Froude number Omega^2 R / g = 0.36, below the critical speed sqrt(2 g / D) = 100 rpm:
    the bed cataracts (beads thrown across the drum, measured up to 2.55 Omega R; bound: above 1.5) rather than
    centrifuging (that needs D >= 2 g / Omega^2 = 0.5 m at 60 rpm: the next test). Bounds: no
    overlap reaches 1% d and no sphere leaves the drum. kappa_n is chosen by the seed's criterion
    (overlaps < 1% d at the fastest impacts): the seed's 3e5 N/m peaked at 1.09% d here (impacts of
    v = 1.09% d sqrt(kappa_n / m) = 1.5 m/s), so 6e5 N/m: expected 1.09%/sqrt(2) = 0.77% d, measured
    0.65% d."""
    cfg = load_config("air_20rpm", {"drum.rotation_rpm": 60.0, "drum.spin_up_time": 0.2, "fill.settle": False,
                                    "contact.stiffness_normal": 6.0e5, "run.duration": 1.0,
                                    "output.record_start": 0.0, "output.snapshot_interval": 0.05})
    _, snapshots = run_scene(cfg, device)
    d = cfg.particles.diameter
    overlaps = np.array([s["max_overlap"] for s in snapshots])
    assert overlaps.max() < 0.01 * d
    for s in snapshots:
        assert_contained(s, cfg)
    # it is the fast regime: beads thrown faster than the wall moves
    rim_speed = cfg.drum.angular_velocity * cfg.drum.radius
    assert max(np.linalg.norm(s["velocity"], axis=1).max() for s in snapshots) > 1.5 * rim_speed


def test_centrifuged_ring_rides_with_the_wall_at_60_rpm(device):
    """A drum of 0.8 m at 60 rpm: Omega^2 (R - r) / g = 1.56, above the critical speed sqrt(2g/D)
    (54 rpm at the sphere centres). 97 beads of 25 mm (one full ring, touching, W = 1.5 d) start
    centrifuged, moving with the wall. They must stay there and ride with it: every sphere within
    0.1 d of the wall (measured 0.03 d), the ring's mean tangential speed within 2% of Omega rho
    (measured +0.4%), and no sphere slipping by more than 25% Omega R (measured 10%; a free sphere
    rolling on the wall oscillates by (5/7) g / Omega = 45% Omega R, so the ring must stay locked);
    no overlap reaches 1% d (kappa_n = 5e6 N/m for the 2.4 m/s rim, measured 0.05% d); none escape.
    A bed filled at the bottom does not reach this state in 2 s at this Froude number (frictional
    spheres roll; measured, docs/HARD_CASES.md), so the ring is given."""
    diameter, drum_diameter = 0.025, 0.8
    rim = 0.5 * drum_diameter - 0.5 * diameter
    count = math.floor(math.pi / math.asin(0.5 * 1.001 * diameter / rim))
    assert count == 97
    angle = 2.0 * math.pi * np.arange(count) / count
    width = 1.5 * diameter
    position = np.stack([rim * np.cos(angle), rim * np.sin(angle), np.full(count, 0.5 * width)], axis=1)
    cfg = config_from_dict({
        "scene": {"name": "hard_ring_60rpm"},
        "drum": {"diameter": drum_diameter, "width": width, "rotation_rpm": 60.0, "spin_up_time": 0.0},
        "particles": {"count": count, "diameter": diameter, "density": 2490.0},
        "contact": {"stiffness_normal": 5.0e6}, "fill": {"settle": False},
        "run": {"duration": 1.0}, "output": {"snapshot_interval": 0.1}})
    omega = cfg.drum.angular_velocity
    assert omega**2 * rim / GRAVITY > 1.5
    velocity = np.cross([0.0, 0.0, omega], position)
    _, snapshots = run_scene(cfg, device, position=position, velocity=velocity)
    rim_speed = omega * cfg.drum.radius
    for s in snapshots[1:]:
        assert_contained(s, cfg)
        assert s["max_overlap"] < 0.01 * diameter
        rho, u_theta, _ = polar(s["position"], s["velocity"])
        assert (rim - rho).max() < 0.1 * diameter
        assert np.mean(u_theta / (omega * rho)) == pytest.approx(1.0, abs=0.02)
        assert np.abs(u_theta - omega * rho).max() < 0.25 * rim_speed


# --- a fill with initial overlaps -------------------------------------------------------------------


def overlapping_cluster(*, overlap, diameter, drum_radius, width):
    """18 spheres on a 3 x 3 x 2 cubic lattice of spacing (1 - overlap) d at the drum's centre (33
    overlapping pairs), one sphere pushed into the cylinder at the top and one into the plate z = 0,
    each by overlap d."""
    spacing = (1.0 - overlap) * diameter
    side = np.array([-1.0, 0.0, 1.0]) * spacing
    x, y, z = np.meshgrid(side, side, np.array([-0.5, 0.5]) * spacing, indexing="ij")
    cluster = np.stack([x.ravel(), y.ravel(), z.ravel() + 0.5 * width], axis=1)
    r = 0.5 * diameter
    walls = [[0.0, drum_radius - r + overlap * diameter, 0.5 * width], [-0.015, -0.015, r - overlap * diameter]]
    return np.vstack([cluster, walls])


def elastic_energy(position, *, diameter, stiffness, drum_radius, width):
    """Normal spring energy sum 1/2 kappa_n overlap^2 over sphere pairs and sphere-wall contacts [J]."""
    x = np.asarray(position, dtype=float)
    r = 0.5 * diameter
    gap = np.linalg.norm(x[:, None, :] - x[None, :, :], axis=2)
    i, j = np.triu_indices(len(x), k=1)
    pair = np.clip(diameter - gap[i, j], 0.0, None)
    wall = np.concatenate([np.clip(np.hypot(x[:, 0], x[:, 1]) + r - drum_radius, 0.0, None),
                           np.clip(r - x[:, 2], 0.0, None), np.clip(x[:, 2] + r - width, 0.0, None)])
    return 0.5 * stiffness * float(np.sum(pair**2) + np.sum(wall**2))


def overlap_scene(*, count, check_interval, duration=0.005):
    return config_from_dict({
        "scene": {"name": "hard_overlaps", "gravity": [0.0, 0.0, 0.0]},
        "drum": {"diameter": 0.06, "width": 0.02, "rotation_rpm": 0.0},
        "particles": {"count": count, "diameter": 0.006, "density": 2490.0},
        "contact": {"stiffness_normal": 2.0e4}, "neighbours": {"check_interval": check_interval},
        "fill": {"settle": False},
        "run": {"duration": duration}, "output": {"snapshot_interval": 2.5e-4}})


def test_overlapping_fill_is_pushed_apart_within_its_stored_energy(device):
    """Positions given with overlaps of 10% d (a compressed 3 x 3 x 2 cluster, one sphere in the
    cylinder, one in an end plate; kappa_n = 2e4 N/m, no gravity, drum at rest). The contacts must
    push them apart without explosion. With no gravity and walls at rest nothing adds energy and
    the dashpots remove it, so at every snapshot (every 0.25 ms ~ one contact time) the kinetic
    energy (translation and spin) plus the normal springs' energy stays below the stored energy
    E0 = sum 1/2 kappa_n overlap^2 (+0.5% for the integrator's energy error at t_c/50, which is
    O((pi/50)^2)), hence no sphere faster than sqrt(2 E0 / m) = 30 m/s. Measured: E/E0 peaks at
    0.92 when the cluster has flown apart (fastest sphere 8.1 m/s). The release is real: by 0.25 ms
    at least half of E0 is kinetic and by 1 ms no pair of the cluster overlaps any more.
    [neighbours] check_interval = 2: at the bound speed a sphere moves 0.3 mm per check, inside
    the skin's 0.6 mm (the default 10 trips the skin guard: the next test)."""
    cfg = overlap_scene(count=20, check_interval=2)
    d, radius, width, kappa = cfg.particles.diameter, cfg.drum.radius, cfg.drum.width, cfg.contact.stiffness_normal
    position = overlapping_cluster(overlap=0.1, diameter=d, drum_radius=radius, width=width)
    stored = elastic_energy(position, diameter=d, stiffness=kappa, drum_radius=radius, width=width)
    assert stored == pytest.approx(35 * 0.5 * kappa * (0.1 * d) ** 2)
    _, snapshots = run_scene(cfg, device, position=position)
    mass, inertia = cfg.particles.mass, 0.4 * cfg.particles.mass * (0.5 * d) ** 2
    bound_speed = math.sqrt(2.0 * stored / mass)
    energies = []
    for s in snapshots:
        assert_contained(s, cfg, slack=0.2)  # overlaps of up to ~15% d at 6 m/s wall impacts (kappa_n is soft)
        v, w = s["velocity"].astype(float), s["angular_velocity"].astype(float)
        kinetic = 0.5 * mass * np.sum(v * v) + 0.5 * inertia * np.sum(w * w)
        energies.append((kinetic, elastic_energy(s["position"], diameter=d, stiffness=kappa, drum_radius=radius,
                                                 width=width)))
        assert np.linalg.norm(v, axis=1).max() < bound_speed
    energies = np.array(energies)
    assert (energies.sum(axis=1) < 1.005 * stored).all()
    assert energies[1, 0] > 0.5 * stored
    cluster = snapshots[4]["position"][:18].astype(float)  # t = 1 ms
    gaps = np.linalg.norm(cluster[:, None] - cluster[None], axis=2)[np.triu_indices(18, k=1)]
    assert snapshots[4]["time"] == pytest.approx(1.0e-3, rel=1e-3) and gaps.min() > d


def test_overlapping_fill_with_the_default_list_checks_stops_instead_of_missing_contacts(device):
    """The same fill with the default [neighbours] check_interval = 10: the release speeds (7.7 m/s)
    carry a sphere up to 0.7 mm between list checks, past half the 1.2 mm skin, where a contact
    could be missed. The run must stop with the skin guard's error, not go on."""
    cfg = overlap_scene(count=20, check_interval=10)
    d, radius, width = cfg.particles.diameter, cfg.drum.radius, cfg.drum.width
    position = overlapping_cluster(overlap=0.1, diameter=d, drum_radius=radius, width=width)
    with pytest.raises(SimulationError, match="skin"):
        run_scene(cfg, device, position=position)


# --- a sphere touching the drum wall's markers in liquid -------------------------------------------


def test_sphere_resting_on_the_drum_wall_in_liquid_stays_put(device):
    """A glass sphere in oil (rho_p/rho_f = 2.7) resting on the bottom of the cylinder of a drum at
    rest: its markers lie on the drum's wall markers. It must not leak through the wall and must
    stay in place. Gravity reaches a sphere only through the fluid solve (P3) and the DEM substeps
    add contact forces only, so each fluid step the sphere gains g' dt downward (g' = (1 -
    rho_f/rho_p) g) and the contact throws it back at e_wall times that: it chatters at
    a = g' dt / (1 + e_wall) = 3.3e-3 m/s at dt = 1 ms (a splitting error, O(dt); 1.85e-3 m/s at
    dt = 0.5 ms). Bounds: the sphere's speed below 1.5 a and the liquid's below 2 a (the liquid
    measured 1.64 a: its peak is at the sphere's forced shell, which direct forcing drives to the
    sphere's surface velocity each step; the chatter is steady from the first snapshot),
    the centre within 0.01 d of the wall contact (measured overlap 8e-5 d) and of its start
    (measured 2e-4 d)."""
    cfg = drum_liquid_scene(count=1, rpm=0.0, nu=7.0e-5, time_step=1.0e-3, duration=0.1, interval=0.02)
    d, r, radius = cfg.particles.diameter, cfg.particles.radius, cfg.drum.radius
    start = np.array([[0.0, -(radius - r), 0.5 * cfg.drum.width]])
    sim, snapshots = run_scene(cfg, device, position=start)
    reduced_gravity = (1.0 - cfg.liquid.density / cfg.particles.density) * GRAVITY
    chatter = reduced_gravity * sim.plan.fluid_dt / (1.0 + cfg.contact.restitution_wall)
    for s in snapshots:
        assert_contained(s, cfg)
        assert np.linalg.norm(s["velocity"][0]) < 1.5 * chatter
        assert np.abs(s["liquid_velocity_midplane"]).max() < 2.0 * chatter
        assert s["max_overlap"] < 0.01 * d
        assert np.abs(s["position"][0].astype(float) - start[0]).max() < 0.01 * d


def test_sphere_on_the_turning_drum_wall_in_liquid_stays_inside(device):
    """The same sphere on the wall of the drum turning at 30 rpm from t = 0: wall markers, sphere
    markers and the DEM wall contact act on the same spot while the wall slides under the sphere.
    It must not leak through the wall (centre within 0.01 d of the contact, overlap < 1% d: measured
    1.3e-4 d) or leave the mid-plane (0.01 d), never run faster than the rim (measured 0.68 Omega R;
    bound 1.1), and the liquid inside the cylinder stays below 1.2 Omega R (measured 1.0: the wall).

    How far it is carried up, against what friction and rolling allow. A sphere sliding on the wall
    (contact point slipping, kinetic friction mu N up the wall, N = m g' cos theta, g' = (1 -
    rho_f/rho_p) g the weight less buoyancy) comes to rest where mu m g' cos theta = m g' sin theta:
    the friction angle, theta_f = atan(mu_wall) = 26.6 deg. This one does not slide: after the first
    ~10 ms its contact point moves with the wall to within 10% of Omega R (measured at most 4.4%),
    so the Coulomb limit never binds and theta_f is no stop (it passes 26.6 deg at 0.2 s at 0.61
    Omega R and climbs on: 39 deg by 0.3 s, 63 by 0.6 s, measured). Rolling alone, as in air
    (tests/test_moving_walls.py), it would leave the slip phase at (2/7) Omega R and swing up only to
    1 - cos theta = 7 ((2/7) Omega R)^2 / (10 g' (R - r)), 3.8 deg. So the liquid, turning with the
    drum, carries it: at 0.2 s it must be above that rolling swing and behind the wall's own turn,
    Omega t = 36 deg (nothing drives it faster than the drum that spins the liquid up from rest);
    measured 26.5 deg."""
    cfg = drum_liquid_scene(count=1, rpm=30.0, nu=7.0e-5, time_step=1.0e-3, duration=0.2, interval=0.02)
    d, r, radius, width = cfg.particles.diameter, cfg.particles.radius, cfg.drum.radius, cfg.drum.width
    sim, snapshots = run_scene(cfg, device, position=np.array([[0.0, -(radius - r), 0.5 * width]]))
    omega = cfg.drum.angular_velocity
    rim_speed = omega * radius
    for s in snapshots:
        assert_contained(s, cfg)
        assert s["max_overlap"] < 0.01 * d
        assert abs(s["position"][0, 2] - 0.5 * width) < 0.01 * d
        assert np.linalg.norm(s["velocity"][0]) < 1.1 * rim_speed
        assert interior_liquid_speed(sim, s) < 1.2 * rim_speed
    for s in snapshots[1:]:
        x, v, w = (s[k][0].astype(float) for k in ("position", "velocity", "angular_velocity"))
        normal = np.array([x[0], x[1], 0.0]) / math.hypot(x[0], x[1])
        wall = rim_speed * np.array([-normal[1], normal[0], 0.0])
        assert np.linalg.norm(v + np.cross(w, r * normal) - wall) < 0.1 * rim_speed  # rolling, not sliding
    reduced_gravity = (1.0 - cfg.liquid.density / cfg.particles.density) * GRAVITY
    rolling_swing = math.degrees(math.acos(1.0 - 7.0 * (2.0 / 7.0 * rim_speed) ** 2 / (10.0 * reduced_gravity * (radius - r))))
    x = snapshots[-1]["position"][0].astype(float)
    climb = math.degrees(math.atan2(x[0], -x[1]))
    assert rolling_swing < climb < math.degrees(omega * snapshots[-1]["time"])


# --- liquid ten times more and ten times less viscous than the oil --------------------------------


@pytest.mark.parametrize("viscosity", [7.0e-4, 7.0e-6])
def test_liquid_drum_ten_times_more_and_less_viscous_than_oil_is_stable(device, viscosity):
    """test_liquid_tiny (12 beads of 6 mm in a 40 mm drum, 30 rpm, d/h = 4) with nu = 7e-4 and
    7e-6 m^2/s. The scene chooses its step: its own 1 ms, or 0.8 of the smallest explicit limit
    known in advance where that is shorter (viscous rho_min h^2/(6 mu) = 0.54 ms binds at 7e-4;
    at 7e-6 the smallest, central advection 2 nu/(Omega R)^2 of the liquid at the wall, is 3.5 ms,
    so the 1 ms step runs at cell Reynolds number Omega R h / nu = 13). Bounds: the run completes
    (no flag, no limit exceeded on the device: worst dt/limit < 1, measured 0.78 at 0.43 ms / 0.44
    at 1 ms), the pressure solves converge, beads and liquid inside the cylinder never faster than
    1.2 Omega R (a bed turning with its drum at Froude number 0.02; measured 0.86 / 0.99 and
    0.89 / 1.02), no overlap reaches 1% d and none escape."""
    cfg = load_config("test_liquid_tiny", {"liquid.kinematic_viscosity": viscosity, "run.duration": 0.1,
                                           "output.snapshot_interval": 0.02})
    time_step = min(cfg.liquid.time_step, 0.8 * explicit_step_limit(cfg))
    cfg = load_config("test_liquid_tiny", {"liquid.kinematic_viscosity": viscosity, "run.duration": 0.1,
                                           "output.snapshot_interval": 0.02, "liquid.time_step": time_step})
    sim, snapshots = run_scene(cfg, device)
    report = sim.stepper.solver.stability()
    assert report.violations == 0 and report.worst_ratio < 1.0
    rim_speed = cfg.drum.angular_velocity * cfg.drum.radius
    for s in snapshots[1:]:
        assert_contained(s, cfg)
        assert s["max_overlap"] < 0.01 * cfg.particles.diameter
        assert np.linalg.norm(s["velocity"], axis=1).max() < 1.2 * rim_speed
        assert interior_liquid_speed(sim, s) < 1.2 * rim_speed
        assert s["pressure_residual"] <= cfg.liquid.pressure_tolerance
    # the drum did drive the liquid: the rim speed is reached near the wall
    assert interior_liquid_speed(sim, snapshots[-1]) > 0.8 * rim_speed


def test_liquid_drum_with_half_radius_forced_bodies_is_stable(device):
    """test_liquid_tiny with the seed's coupling and [liquid] body_retraction = 1.0 h: at d/h = 4 the liquid forcing sees
    balls of half the beads' radius (1/8 of their mass; P3 adds the rest, docs/COUPLING.md, Body
    retraction), while contacts keep the full radius: most of each bead's inertia and weight now
    reaches it outside the liquid solve. Over 0.3 s (settled, spun up to 30 rpm) it must stay as
    bounded as the unretracted drum: every check passes (worst dt/limit < 1; measured 0.30), no
    overlap reaches 1% d (0.18%), none escape, beads never faster than 1.2 Omega R (0.86)."""
    cfg = load_config("test_liquid_tiny", {"liquid.coupling": "seed", "liquid.body_retraction": 1.0, "run.duration": 0.3,
                                           "output.snapshot_interval": 0.05})
    sim, snapshots = run_scene(cfg, device)
    report = sim.stepper.solver.stability()
    assert report.violations == 0 and report.worst_ratio < 1.0
    assert sim.stepper.forced_mass_share.numpy() == pytest.approx(0.125, rel=1e-6)
    rim_speed = cfg.drum.angular_velocity * cfg.drum.radius
    for s in snapshots[1:]:
        assert_contained(s, cfg)
        assert s["max_overlap"] < 0.01 * cfg.particles.diameter
        assert np.linalg.norm(s["velocity"], axis=1).max() < 1.2 * rim_speed


def test_cascading_beads_outrunning_the_fluid_step_go_on_at_a_shorter_step(tmp_path, device, capsys):
    """test_liquid_tiny at 150 rpm (Froude 0.5: the beads cascade) for 0.2 s with a checkpoint every
    0.02 s. Its 1 ms fluid step passes every limit known before the run (central advection of the
    liquid at the wall, 2 nu / (Omega R)^2 = 1.46 ms; CFL 2.4 ms), but the cascading beads drive the
    liquid faster than the wall: at t = 0.07 s a check finds dt/limit = 1.05 (measured). Without
    [liquid] adapt_time_step the run stops there (exit 1), keeps its checkpoint of 0.06 s and names
    the command that goes on at 0.8 of the allowed step (0.759 ms); with it the same run goes on from
    that checkpoint at that step by itself and completes: one change recorded, every snapshot on the
    0.01 s grid, the flags clear to the end (a completed run had no dt/limit above 1 after the
    change, no bead outside the drum, nothing non-finite: each would have stopped it)."""
    import json

    import h5py

    from warp_tumbler.cli import main
    from warp_tumbler.config import builtin_scene_path

    text = builtin_scene_path("test_liquid_tiny").read_text()
    text = (text.replace("rotation_rpm = 30.0", "rotation_rpm = 150.0").replace("duration = 0.04", "duration = 0.2")
            .replace("[output]", "[output]\ncheckpoint_interval = 0.02"))
    stopping, adapting = tmp_path / "stops.toml", tmp_path / "adapts.toml"
    stopping.write_text(text)
    adapting.write_text(text.replace("time_step = 1.0e-3", "time_step = 1.0e-3\nadapt_time_step = true"))
    stopped, adapted = tmp_path / "stopped.h5", tmp_path / "adapted.h5"
    assert main(["simulate", str(stopping), "--device", device, "--out", str(stopped), "--quiet"]) == 1
    err = capsys.readouterr().err
    suggested = float(err.split("--fluid-time-step ")[-1].split()[0].rstrip(")"))
    assert 0.5e-3 < suggested < 0.8e-3
    with h5py.File(stopped, "r") as f:
        assert f.attrs["status"].startswith("failed: while running") and f["checkpoint"].attrs["written"] >= 1
    assert main(["simulate", str(adapting), "--device", device, "--out", str(adapted), "--quiet"]) == 0
    assert "going on from the checkpoint" in capsys.readouterr().err
    with h5py.File(adapted, "r") as f:
        assert f.attrs["status"] == "complete"
        changes = json.loads(f["scene"].attrs["time_step_changes"])
        assert len(changes) >= 1 and changes[0]["time_step_before"] == 1.0e-3
        assert changes[0]["time_step"] == pytest.approx(suggested, rel=1e-2)
        times = f["snapshots/time"][:]
        np.testing.assert_allclose(times, 0.01 * np.arange(len(times)), atol=1e-7)
        assert times[-1] == pytest.approx(0.2) and np.isfinite(f["snapshots/velocity"][:]).all()
