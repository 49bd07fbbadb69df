"""The cell-grid Verlet list against brute force, and contact history across rebuilds."""

import numpy as np
import pytest
import warp as wp

from dem_helpers import DIAMETER, RADIUS, scene
from warp_tumbler.kernels import dem as dem_kernels
from warp_tumbler.dem_model import build_model, dem_step_limits, make_state
from warp_tumbler.scene import Control
from warp_tumbler.stepper import DEMStepper


def random_packing(count, solid_fraction, seed, box=None):
    """Centres uniform in a box sized for `solid_fraction` (overlaps allowed: a dense, messy case)."""
    rng = np.random.default_rng(seed)
    side = (count * np.pi / 6.0 * DIAMETER**3 / solid_fraction) ** (1.0 / 3.0)
    return rng.uniform([-side / 2, -side / 2, 0.1], [side / 2, side / 2, 0.1 + side], size=(count, 3)), rng


def listed_pairs(stepper):
    partner = stepper.state.neighbour_partner.numpy()
    count = stepper.state.neighbour_count.numpy()
    return [set(partner[: count[i], i].tolist()) for i in range(len(count))]


@pytest.mark.parametrize("solid_fraction, seed", [(0.55, 1), (0.64, 2)])
def test_cell_grid_list_equals_brute_force(solid_fraction, seed, device):
    """Every pair with surface gap < skin is listed, and nothing else, for polydisperse spheres
    (radii 0.7-1.3 r) at random dense packings; checked pair by pair against an all-pairs search
    on the host (float64) and against the device all-pairs kernel."""
    count = 700
    position, rng = random_packing(count, solid_fraction, seed)
    cfg = scene(count, drum_diameter=1.0, drum_width=1.0)
    t_c, dt = dem_step_limits(cfg)
    model = build_model(cfg, device=device, dt=dt)
    radius = RADIUS * rng.uniform(0.7, 1.3, size=count)
    model.particle_radius = wp.array(radius, dtype=float, device=device)
    model.max_neighbours = 64
    stepper = DEMStepper(model, make_state(model, position, control=Control.from_config(cfg)), substeps=2)

    r32 = radius.astype(np.float32).astype(np.float64)  # the kernels see float32 radii
    distance = np.linalg.norm(position[:, None] - position[None], axis=2)
    gap = distance - r32[:, None] - r32[None]
    np.fill_diagonal(gap, np.inf)
    expected = [set(np.nonzero(gap[i] < model.skin)[0].tolist()) for i in range(count)]
    assert listed_pairs(stepper) == expected
    assert sum(len(s) for s in expected) > 5 * count  # dense: many partners each
    assert not stepper.status()["neighbour_overflow"]

    counts = wp.zeros(count, dtype=wp.int32, device=device)
    wp.launch(dem_kernels.brute_force_contact_count, dim=count, device=device,
              inputs=[stepper.state.position, model.particle_radius, model.skin], outputs=[counts])
    np.testing.assert_array_equal(counts.numpy(), [len(s) for s in expected])


def test_overflow_is_flagged(device):
    """More partners than slots raises the overflow flag instead of silently dropping contacts."""
    count = 300
    position, _ = random_packing(count, 0.6, 3)
    cfg = scene(count, drum_diameter=1.0, drum_width=1.0)
    model = build_model(cfg, device=device, dt=dem_step_limits(cfg)[1])
    model.max_neighbours = 4
    stepper = DEMStepper(model, make_state(model, position, control=Control.from_config(cfg)), substeps=2)
    assert stepper.status()["neighbour_overflow"]


def test_contact_history_survives_rebuild(device):
    """A sheared contact keeps its tangential spring when the list is rebuilt around it."""
    cfg = scene(2, gravity=(0.0, 0.0, 0.0), friction=0.5)
    position = [[0.0, 0.0, 0.25], [0.999 * DIAMETER, 0.0, 0.25]]  # slightly overlapping
    velocity = [[0.0, 0.01, 0.0], [0.0, -0.01, 0.0]]  # sliding past each other
    model = build_model(cfg, device=device, dt=dem_step_limits(cfg)[1])
    stepper = DEMStepper(model, make_state(model, position, velocity, control=Control.from_config(cfg)), substeps=2)
    stepper.advance(5)
    slot = int(np.nonzero(stepper.state.neighbour_partner.numpy()[:, 0] == 1)[0][0])
    before = stepper.state.tangential_spring.numpy()[slot, 0].copy()
    assert np.linalg.norm(before) > 0.0
    # a rebuild writes a fresh list: the spring must be found again by partner id
    stepper.state.rebuild_flag.fill_(1)
    stepper.rebuild_neighbours()
    slot_after = int(np.nonzero(stepper.state.neighbour_partner.numpy()[:, 0] == 1)[0][0])
    np.testing.assert_array_equal(stepper.state.tangential_spring.numpy()[slot_after, 0], before)
    # and the two copies of the spring stay exact negatives (Newton's third law, bit for bit)
    stepper.advance(5)
    s = stepper.state.tangential_spring.numpy()
    p = stepper.state.neighbour_partner.numpy()
    s01 = s[np.nonzero(p[:, 0] == 1)[0][0], 0]
    s10 = s[np.nonzero(p[:, 1] == 0)[0][0], 1]
    np.testing.assert_array_equal(s01, -s10)


def test_contact_layout_is_one_thread_per_sphere_on_the_cpu():
    """A CPU block is one lane anyway: dem_substep gets a plain launch of one thread per sphere."""
    from warp_tumbler.stepper import contact_layout

    assert contact_layout(338, "cpu") == (1, 1)
    assert contact_layout(1, "cpu") == (1, 1)
    assert contact_layout(100_000, "cpu") == (1, 1)


@pytest.mark.gpu
def test_contact_layout_fills_small_scenes_and_groups_large_ones(device):
    """dem_substep's layout on a GPU: a block of 16 lanes per sphere for the seed's 338 spheres and up
    to the budget, LARGE_LAYOUT beyond (blocks of 2-8 lanes, one per sphere, ran slower than one lane:
    docs/BENCHMARKS.md, Ensembles)."""
    from warp_tumbler.stepper import CONTACT_THREADS_BUDGET, LARGE_LAYOUT, contact_layout

    assert contact_layout(338, device) == (16, 1)
    assert contact_layout(100_000, device) == LARGE_LAYOUT
    edge = CONTACT_THREADS_BUDGET // 16
    assert contact_layout(edge, device) == (16, 1) and contact_layout(edge + 1, device) == LARGE_LAYOUT
    for n in (1, 5000, 9000, 40_000):
        assert contact_layout(n, device) == ((16, 1) if 16 * n <= CONTACT_THREADS_BUDGET else LARGE_LAYOUT)


def landed_tiny_fill(device, lanes=1, duration=0.3):
    """test_tiny's fill (40 spheres of 6 mm) falling into the drum turning at its full speed,
    advanced `duration` s with `lanes` lanes per sphere: landed, so most spheres have contacts."""
    from warp_tumbler.config import load_config
    from warp_tumbler.simulation import Simulation

    cfg = load_config("test_tiny")
    sim = Simulation(cfg, device=device)
    sim.stepper.contact_lanes = lanes
    sim.state.drum_drive.assign(np.array([[cfg.drum.angular_velocity, 0.0]], np.float32))
    sim.stepper.advance(round(duration / sim.plan.block_time))
    return cfg, sim


def contact_force_sums(sim):
    """Per sphere, an upper bound of sum_k |f_k| over its contact items [N] (partners and walls):
    |f_k| <= (1 + mu) |f_n| with |f_n| <= kappa_n overlap + eta_n sqrt(m_eff) |v_n| (the tangential
    force is Coulomb-limited by mu max(f_n, 0)), and the number of items each sphere sums."""
    s, m = sim.state, sim.stepper.model
    x = s.position.numpy().astype(float)
    v = s.velocity.numpy().astype(float)
    radius = m.particle_radius.numpy().astype(float)
    mass = m.particle_mass_host
    partner, count = s.neighbour_partner.numpy(), s.neighbour_count.numpy()
    total = np.zeros(len(x))

    def magnitude(law, overlap, normal_speed, effective_mass):
        normal = law.stiffness_normal * overlap + law.damping_normal * np.sqrt(effective_mass) * abs(normal_speed)
        return (1.0 + law.friction) * normal

    for i in range(len(x)):
        for j in partner[: count[i], i]:
            offset = x[j] - x[i]
            distance = np.linalg.norm(offset)
            overlap = radius[i] + radius[j] - distance
            if overlap > 0.0:
                normal_speed = np.dot(v[i] - v[j], offset / distance)
                total[i] += magnitude(m.particle_law, overlap, normal_speed, mass[i] * mass[j] / (mass[i] + mass[j]))
        rho = np.hypot(x[i, 0], x[i, 1])
        walls = [(rho + radius[i] - m.drum.radius, np.dot(v[i, :2], x[i, :2]) / rho),
                 (radius[i] - x[i, 2], -v[i, 2]), (x[i, 2] + radius[i] - m.drum.width, v[i, 2])]
        for overlap, normal_speed in walls:
            if overlap > 0.0:
                total[i] += magnitude(m.wall_law, overlap, normal_speed, mass[i])
    return total, count + dem_kernels.WALL_SLOTS


def test_lane_and_plain_substep_kernels_agree(device):
    """The launch layouts of the substep kernel (make_dem_substep) compute the same forces and
    torques: one substep from the same landed state (test_tiny's fill after 0.3 s, most spheres
    touching; 40 spheres, so grouped blocks have padding groups), once per layout. On the CPU a block
    is one lane in the plain layout's order, so every output is identical to the bit. On a GPU a
    laned layout sums a sphere's K contact items in
    another order (per-lane partial sums, then a block reduction): any order of a float32 sum errs
    by at most (K - 1) eps sum_k |f_k| (eps = 2^-23), so two orders differ by less than
    2 K eps sum_k |f_k|; the velocity then differs by that times dt/m (angular velocity: times r dt/I,
    |lever| <= r) plus the rounding of the update itself (2 eps of the new value). A contact missed
    or counted twice changes the velocity by ~eps^-1 times more than this bound. Each contact's
    spring and the overlap record never see the sum: to the bit on the CPU, and on a GPU within
    32 eps of their largest value (the two kernels may contract a multiply-add differently).
    (A whole run cannot be compared on a GPU: collisions amplify the rounding to 0.8 d by 0.3 s.)"""
    cfg, sim = landed_tiny_fill(device)
    s, stepper = sim.state, sim.stepper
    force_sum, items = contact_force_sums(sim)
    assert (force_sum > 0.0).sum() > 0.5 * cfg.particles.count  # most spheres touch something
    inputs = ("position", "velocity", "angular_velocity", "tangential_spring", "wall_spring", "max_overlap")
    outputs = ("velocity_alt", "angular_velocity_alt", "position_alt", "tangential_spring", "wall_spring",
               "max_overlap")
    start = {name: getattr(s, name).numpy().copy() for name in inputs}
    # (lanes, spheres per block); grouped blocks only on a GPU (a CPU block is one thread)
    layouts = [(1, 1), (16, 1)] + ([(2, 64), (4, 32), (8, 16), (16, 8)] if wp.get_device(device).is_cuda else [])
    results = []
    for lanes, group in layouts:
        for name in inputs:
            getattr(s, name).assign(start[name])
        stepper.contact_lanes, stepper.contact_group = lanes, group
        stepper._substep(0, forward=True)
        results.append({name: getattr(s, name).numpy().astype(np.float64) for name in outputs})
    plain = results[0]
    if not wp.get_device(device).is_cuda:
        for name in outputs:
            np.testing.assert_array_equal(plain[name], results[1][name], err_msg=name)
        return
    eps, m = float(np.finfo(np.float32).eps), stepper.model
    dt, radius, gravity = m.dt, m.particle_radius.numpy().astype(float), np.linalg.norm(m.gravity)
    inv_mass, inv_inertia = m.particle_inv_mass.numpy().astype(float), m.particle_inv_inertia.numpy().astype(float)

    def speed(a):
        return np.linalg.norm(a, axis=1)

    force_bound = 2.0 * items * eps * force_sum
    # v_new = v + dt (f / m + g): the reordered sum, then the update's own rounding (any contraction)
    velocity_bound = dt * inv_mass * force_bound + 2.0 * eps * (
        speed(plain["velocity_alt"]) + speed(start["velocity"]) + dt * (inv_mass * force_sum + gravity))
    spin_bound = dt * inv_inertia * radius * force_bound + 2.0 * eps * (
        speed(plain["angular_velocity_alt"]) + speed(start["angular_velocity"]) + dt * inv_inertia * radius * force_sum)
    position_bound = dt * (velocity_bound + eps * speed(plain["velocity_alt"])) + 1e-15  # x + dt v_new in float64
    for layout, lanes in zip(layouts[1:], results[1:]):
        assert (speed(lanes["velocity_alt"] - plain["velocity_alt"]) <= velocity_bound).all(), layout
        assert (speed(lanes["angular_velocity_alt"] - plain["angular_velocity_alt"]) <= spin_bound).all(), layout
        assert (speed(lanes["position_alt"] - plain["position_alt"]) <= position_bound).all(), layout
        for name in ("tangential_spring", "wall_spring", "max_overlap"):
            np.testing.assert_allclose(lanes[name], plain[name], rtol=0.0,
                                       atol=32.0 * eps * np.abs(plain[name]).max(), err_msg=f"{name} {layout}")


def test_lane_and_plain_layouts_run_identically_on_the_cpu(device):
    """The whole 0.3 s of test_tiny's falling, colliding fill, once per layout: identical on the CPU
    (one lane per block in the plain layout's order). On a GPU the reordered sums are amplified by
    the collisions (measured on an H100: 0 until the first contacts, 3.2e-6 d at 0.05 s, 0.83 d at
    0.3 s), so there the one-substep test above bounds the difference instead."""
    if wp.get_device(device).is_cuda:
        pytest.skip("collisions amplify the reordered float32 sums on a GPU; the one-substep test bounds them")
    runs = []
    for lanes in (1, 16):
        cfg, sim = landed_tiny_fill(device, lanes)
        assert sim.stepper.contact_count() > 0  # the fill has landed: contacts were exercised
        runs.append(sim.state.position.numpy().copy())
    np.testing.assert_array_equal(runs[0], runs[1])
