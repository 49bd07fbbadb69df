"""Sub-grid lubrication (kernels/dem.py: lubrication_magnitude, pair_ and wall_lubrication_force).

F = -6 pi mu R_eff^2 v_n (1/max(gap, min_gap) - 1/cutoff) n for 0 < gap < cutoff, R_eff = r1 r2/(r1 + r2)
(a wall: r), min gap = fraction x mean radius. The pieces are checked on the CPU device against that
formula in float64, then inside the DEM substep (Newton's third law bit for bit, nothing when off,
a sphere draining the film under a fixed force against the lubrication ODE), the neighbour list's
reach, and one coarse liquid bounce of Gondret et al. (2002) (warp_tumbler/bounce.py).
"""

import dataclasses
import math
import types

import numpy as np
import pytest
import warp as wp

from dem_helpers import DENSITY, DIAMETER, MASS, RADIUS, run_recording
from fluid_helpers import marker_force_per_body
from warp_tumbler.config import ConfigError, config_from_dict
from warp_tumbler.kernels import dem
from warp_tumbler.dem_model import Lubrication, build_model, dem_step_limits, make_contact_law, make_state
from warp_tumbler.scene import Control
from warp_tumbler.stepper import DEMStepper

VISCOSITY = 0.1  # Pa s (Gondret's most viscous oil)


def lubricated_scene(count, *, enabled=True, viscosity=VISCOSITY, cells_per_diameter=8.0, gravity=(0.0, 0.0, 0.0),
                     drum_diameter=0.2, drum_width=0.1, **contact):
    """A liquid scene of seed beads (only its DEM part is used here: no grid is built)."""
    return config_from_dict({
        "scene": {"name": "lubrication_test", "gravity": list(gravity)},
        "drum": {"diameter": drum_diameter, "width": drum_width, "rotation_rpm": 0.0, "spin_up_time": 0.0},
        "particles": {"count": count, "diameter": DIAMETER, "density": DENSITY},
        "contact": {"steps_per_contact_time": 50.0, **contact},
        "fill": {"settle": False},
        "liquid": {"density": 1000.0, "kinematic_viscosity": viscosity / 1000.0,
                   "cells_per_diameter": cells_per_diameter, "time_step": 1.0e-4},
        "lubrication": {"enabled": enabled},
        "run": {"duration": 1.0}})


def film_force(gap, normal_speed, effective_radius, min_gap, cutoff, viscosity=VISCOSITY):
    """The formula in float64: -(force on i) . n."""
    gap = np.asarray(gap, float)
    held = np.maximum(gap, min_gap)
    inside = (gap > 0.0) & (gap < cutoff)
    return np.where(inside, 6.0 * np.pi * viscosity * effective_radius**2 * normal_speed
                    * np.maximum(1.0 / held - 1.0 / cutoff, 0.0), 0.0)


LAW = make_contact_law(stiffness_normal=5.0e4, stiffness_tangential=5.0e4 * 2 / 7, restitution=0.9, friction=0.5,
                       lubrication=Lubrication(viscosity=VISCOSITY, cutoff_gap=2.0e-3, min_gap_fraction=1.0e-3))


@wp.kernel
def evaluate_pairs(law: dem.ContactLaw, x_i: wp.array(dtype=wp.vec3d), x_j: wp.array(dtype=wp.vec3d),
                   r_i: wp.array(dtype=float), r_j: wp.array(dtype=float), v_i: wp.array(dtype=wp.vec3),
                   v_j: wp.array(dtype=wp.vec3),
                   # outputs
                   force_on_i: wp.array(dtype=wp.vec3), force_on_j: wp.array(dtype=wp.vec3)):
    k = wp.tid()
    force_on_i[k] = dem.pair_lubrication_force(law, x_j[k] - x_i[k], r_i[k], r_j[k], v_i[k], v_j[k])
    force_on_j[k] = dem.pair_lubrication_force(law, x_i[k] - x_j[k], r_j[k], r_i[k], v_j[k], v_i[k])


@wp.kernel
def evaluate_walls(law: dem.ContactLaw, drum: dem.DrumGeometry, wall: int, x: wp.array(dtype=wp.vec3d),
                   r: wp.array(dtype=float), v: wp.array(dtype=wp.vec3),
                   # outputs
                   force: wp.array(dtype=wp.vec3)):
    k = wp.tid()
    overlap, normal, point = dem.wall_contact(wall, drum, x[k], r[k], law.lubrication_cutoff_gap)
    force[k] = dem.wall_lubrication_force(law, overlap, normal, v[k], r[k])


def pair_case(gaps, seed=1):
    """Random pairs of unequal spheres at the given surface gaps, random velocities (float64 host)."""
    rng = np.random.default_rng(seed)
    n = len(gaps)
    r_i, r_j = rng.uniform(0.003, 0.008, n), rng.uniform(0.003, 0.008, n)
    direction = rng.normal(size=(n, 3))
    direction /= np.linalg.norm(direction, axis=1)[:, None]
    x_i = rng.uniform(-0.05, 0.05, (n, 3))
    x_j = x_i + (r_i + r_j + gaps)[:, None] * direction
    v_i, v_j = rng.uniform(-0.2, 0.2, (n, 3)), rng.uniform(-0.2, 0.2, (n, 3))
    return x_i, x_j, r_i.astype(np.float32), r_j.astype(np.float32), v_i.astype(np.float32), v_j.astype(np.float32)


def run_pairs(law, x_i, x_j, r_i, r_j, v_i, v_j, device):
    n = len(r_i)
    out_i, out_j = wp.zeros(n, dtype=wp.vec3, device=device), wp.zeros(n, dtype=wp.vec3, device=device)
    wp.launch(evaluate_pairs, dim=n, device=device,
              inputs=[law, wp.array(x_i, dtype=wp.vec3d, device=device), wp.array(x_j, dtype=wp.vec3d, device=device),
                      wp.array(r_i, dtype=float, device=device), wp.array(r_j, dtype=float, device=device),
                      wp.array(v_i, dtype=wp.vec3, device=device), wp.array(v_j, dtype=wp.vec3, device=device)],
              outputs=[out_i, out_j])
    return out_i.numpy(), out_j.numpy()


def test_pair_force_is_the_formula_and_exactly_antisymmetric(device):
    """Unequal spheres at gaps spanning overlap, the held range, the film and beyond the cutoff: the
    force on i is the float64 formula to float32 precision (rtol 1e-4, atol 1e-6 of the largest: v_n
    is a difference of O(0.1 m/s) velocities), along the centre line, and the force on j is its exact
    negative (Newton's third law bit for bit, as the contact forces)."""
    cutoff, fraction = LAW.lubrication_cutoff_gap, LAW.lubrication_min_gap_fraction
    gaps = np.concatenate([np.linspace(-5e-4, 2.5 * cutoff, 400), np.geomspace(1e-7, 1e-4, 100)])
    x_i, x_j, r_i, r_j, v_i, v_j = pair_case(gaps)
    f_i, f_j = run_pairs(LAW, x_i, x_j, r_i, r_j, v_i, v_j, device)
    np.testing.assert_array_equal(f_i, -f_j)
    distance = np.linalg.norm(x_j - x_i, axis=1)
    normal = (x_j - x_i) / distance[:, None]
    r1, r2 = r_i.astype(float), r_j.astype(float)
    # the gap as the kernel (and the contact overlap) forms it: the radii summed in float32 (an ulp of
    # 1e-9 m, 2e-4 of the smallest held gaps here)
    gaps = distance - (r_i + r_j).astype(float)
    expected = -film_force(gaps, np.sum((v_i - v_j) * normal, axis=1), r1 * r2 / (r1 + r2),
                           fraction * 0.5 * (r1 + r2), cutoff)[:, None] * normal
    scale = np.abs(expected).max()
    np.testing.assert_allclose(f_i, expected, rtol=1e-4, atol=1e-6 * scale)
    assert np.count_nonzero(np.abs(expected).sum(axis=1)) > 200  # most cases are inside the film
    outside = (gaps <= 0.0) | (gaps >= cutoff)
    assert np.all(f_i[outside] == 0.0)


def test_pair_force_held_below_min_gap_and_off_when_disabled(device):
    """One geometry moved through gaps below the minimum gap: the same force at every one (the film is
    held at min gap, rtol 1e-6: only the normal's last bits differ); above it the force grows as the
    gap shrinks. A law without lubrication gives exactly zero everywhere."""
    r, speed = RADIUS, 0.1
    min_gap = LAW.lubrication_min_gap_fraction * r
    gaps = np.concatenate([np.geomspace(1e-3 * min_gap, 0.99 * min_gap, 20), np.geomspace(1.01 * min_gap, 1e-3, 20)])
    n = len(gaps)
    x_i = np.zeros((n, 3))
    x_j = np.zeros((n, 3))
    x_j[:, 0] = 2.0 * r + gaps
    radius = np.full(n, r, np.float32)
    v_i = np.tile(np.float32([speed, 0.0, 0.0]), (n, 1))
    v_j = np.zeros((n, 3), np.float32)
    f_i, _ = run_pairs(LAW, x_i, x_j, radius, radius, v_i, v_j, device)
    held = f_i[:20, 0]
    np.testing.assert_allclose(held, held[0], rtol=1e-6)
    assert held[0] == pytest.approx(-film_force(min_gap, speed, 0.5 * r, min_gap, LAW.lubrication_cutoff_gap),
                                    rel=1e-5)
    assert np.all(np.diff(f_i[20:, 0]) > 0.0)  # less resistance (less negative) at larger gaps
    dry = make_contact_law(stiffness_normal=5.0e4, stiffness_tangential=5.0e4 * 2 / 7, restitution=0.9, friction=0.5)
    f_dry, _ = run_pairs(dry, x_i, x_j, radius, radius, v_i, v_j, device)
    assert np.all(f_dry == 0.0)


@pytest.mark.parametrize("wall", [dem.WALL_PLATE_LOW, dem.WALL_PLATE_HIGH, dem.WALL_CYLINDER])
def test_wall_force_is_the_formula_with_the_sphere_radius(wall, device):
    """A sphere at gaps from overlap to beyond the cutoff from each wall, moving obliquely: the force is
    the formula with R_eff = r, v_n the component towards the wall, along the wall normal, held below
    min gap = fraction r, zero outside 0 < gap < cutoff."""
    drum = dem.DrumGeometry()
    drum.radius, drum.width = 0.1, 0.05
    cutoff, r = LAW.lubrication_cutoff_gap, RADIUS
    gaps = np.concatenate([np.linspace(-5e-4, 2.0 * cutoff, 300), np.geomspace(1e-8, 1e-4, 50)])
    n = len(gaps)
    x = np.zeros((n, 3))
    if wall == dem.WALL_PLATE_LOW:
        x[:, 2], normal = r + gaps, np.array([0.0, 0.0, -1.0])
    elif wall == dem.WALL_PLATE_HIGH:
        x[:, 2], normal = drum.width - r - gaps, np.array([0.0, 0.0, 1.0])
    else:
        angle = 0.7
        normal = np.array([math.cos(angle), math.sin(angle), 0.0])
        x = (drum.radius - r - gaps)[:, None] * normal + np.array([0.0, 0.0, 0.025])
    velocity = np.tile((0.15 * normal + np.array([0.03, -0.04, 0.02])).astype(np.float32), (n, 1))
    out = wp.zeros(n, dtype=wp.vec3, device=device)
    wp.launch(evaluate_walls, dim=n, device=device,
              inputs=[LAW, drum, int(wall), wp.array(x, dtype=wp.vec3d, device=device),
                      wp.array(np.full(n, r, np.float32), dtype=float, device=device),
                      wp.array(velocity, dtype=wp.vec3, device=device)], outputs=[out])
    f = out.numpy()
    expected = -film_force(gaps, velocity[:, :] @ normal, r, LAW.lubrication_min_gap_fraction * r, cutoff)[:, None] * normal
    np.testing.assert_allclose(f, expected, rtol=1e-4, atol=1e-6 * np.abs(expected).max())
    assert np.all(f[(gaps <= 0.0) | (gaps >= cutoff)] == 0.0)
    assert np.count_nonzero(f[:, 0] + f[:, 1] + f[:, 2]) > 100


def test_substep_applies_equal_and_opposite_film_forces(device):
    """Two spheres approaching head-on in the middle of a large drum, a film's width apart: with
    lubrication both slow down and their velocities stay exact negatives of each other after 400
    substeps (the kernel applies each pair force to both, negated bit for bit); with it switched off
    nothing acts before they touch, so the velocities are unchanged to the last bit. The stepper
    compiles the film into its substep kernel only when a law has one (contact_lubrication): the
    kernel without it, forced onto the lubricated pair, leaves them unchanged too."""
    speed = 0.05
    results = {}
    for enabled, film in ((True, None), (False, None), (True, False)):
        cfg = lubricated_scene(2, enabled=enabled)
        t_c, dt = dem_step_limits(cfg)
        model = build_model(cfg, device=device, dt=dt)
        gap = 0.5 * (model.lubrication.cutoff_gap if enabled else 3e-3)
        x = np.array([[0.0123, -0.0071, 0.05], [0.0123 + DIAMETER + gap, -0.0071, 0.05]])
        v = np.array([[speed, 0.0, 0.0], [-speed, 0.0, 0.0]], np.float32)
        state = make_state(model, x, v, control=Control.from_config(cfg))
        stepper = DEMStepper(model, state, substeps=400, use_graph=False)
        assert stepper.contact_lubrication == enabled
        if film is not None:
            stepper.contact_lubrication = film
        stepper.advance(1)
        results[enabled, film] = (state.velocity.numpy().copy(), state.max_overlap.numpy().max())
    wet, overlap = results[True, None]
    np.testing.assert_array_equal(wet[0], -wet[1])
    assert 0.0 < wet[0, 0] < 0.995 * speed and overlap == 0.0
    unchanged = np.array([[speed, 0, 0], [-speed, 0, 0]], np.float32)
    np.testing.assert_array_equal(results[False, None][0], unchanged)
    np.testing.assert_array_equal(results[True, False][0], unchanged)


def test_neighbour_list_reaches_the_lubrication_cutoff(device):
    """The Verlet list holds every pair within the travel skin plus the cutoff: two spheres a little
    beyond the skin but inside skin + cutoff are listed with lubrication, not without; the rebuild
    and overrun distances still come from the travel skin ([neighbours] skin, default 0.2 d)."""
    counts = {}
    for enabled in (True, False):
        cfg = lubricated_scene(2, enabled=enabled)
        model = build_model(cfg, device=device, dt=dem_step_limits(cfg)[1])
        assert model.travel_skin == pytest.approx(0.2 * DIAMETER)
        assert model.rebuild_distance == pytest.approx(0.05 * DIAMETER)
        assert model.skin == pytest.approx(0.2 * DIAMETER + model.lubrication_range)
        gap = 0.2 * DIAMETER + 0.5 * 2.0 * DIAMETER / 8.0  # travel skin + half the cutoff (2 h, h = d/8)
        state = make_state(model, np.array([[0.0, 0.0, 0.05], [DIAMETER + gap, 0.0, 0.05]]),
                           control=Control.from_config(cfg))
        DEMStepper(model, state, substeps=2, use_graph=False)  # builds the list
        counts[enabled] = state.neighbour_count.numpy().tolist()
    assert counts == {True: [1, 1], False: [0, 0]}


def test_lubrication_needs_a_liquid():
    """[lubrication] enabled in a dry scene is refused, naming the key."""
    with pytest.raises(ConfigError, match=r"\[lubrication\] enabled"):
        config_from_dict({"drum": {"diameter": 0.2, "width": 0.1},
                          "particles": {"count": 1, "diameter": DIAMETER, "density": DENSITY},
                          "lubrication": {"enabled": True}, "run": {"duration": 1.0}})


def lubrication_ode(*, gap0, speed0, accel, mass, viscosity, radius, min_gap, cutoff, t_end, dt):
    """RK4 of m dv/dt = m a - c(gap) v, d gap/dt = -v, c = 6 pi mu R^2 (1/max(gap, min_gap) - 1/cutoff)
    inside 0 < gap < cutoff (v = approach speed). Returns times, gaps, speeds (stops at contact).
    Scalar float64 arithmetic in the order of film_force and of the vector form y + dt k (numpy per
    step made the ~3e5 steps take half a minute)."""
    coefficient = 6.0 * np.pi * viscosity * radius**2  # film_force's factor of (1/max(gap, min_gap) - 1/cutoff) v

    def rhs(g, v):
        c = coefficient * 1.0 * max(1.0 / max(g, min_gap) - 1.0 / cutoff, 0.0) if 0.0 < g < cutoff else 0.0
        return -v, accel - c * v / mass

    g, v = float(gap0), float(speed0)
    out = [(0.0, g, v)]
    t = 0.0
    while t < t_end and g > 0.0:
        k1g, k1v = rhs(g, v)
        k2g, k2v = rhs(g + 0.5 * dt * k1g, v + 0.5 * dt * k1v)
        k3g, k3v = rhs(g + 0.5 * dt * k2g, v + 0.5 * dt * k2v)
        k4g, k4v = rhs(g + dt * k3g, v + dt * k3v)
        g = g + dt / 6.0 * (k1g + 2 * k2g + 2 * k3g + k4g)
        v = v + dt / 6.0 * (k1v + 2 * k2v + 2 * k3v + k4v)
        t += dt
        out.append((t, g, v))
    return np.array(out).T


def test_sphere_drains_the_film_to_a_wall_as_the_lubrication_ode(device):
    """A seed bead falls from rest onto the end plate under a fixed force (its weight) through a
    viscous film (mu = 1 Pa s, cutoff 2 h = 3.1 mm, min gap 1e-3 r), DEM only, no grid. Its gap and
    speed follow the ODE m dv/dt = F - c(gap) v (RK4, fine steps) to 0.2% (measured 2e-4: the DEM's
    semi-implicit Euler errs by O(dt c/m), and its step is held at a tenth of m/c(min gap)). Where
    inertia is negligible the speed is the quasi-steady drainage speed F/c(gap) (Reynolds' film:
    gap ~ exp(-F t / 6 pi mu R^2) well below the cutoff) to 2% (measured 1%: what is left of m dv/dt);
    below the min gap the film is held, so the sphere reaches the wall in finite time (0.5%; measured
    0.14%)."""
    viscosity, g = 1.0, 9.81
    cfg = lubricated_scene(1, viscosity=viscosity, gravity=(0.0, 0.0, -g), drum_width=0.05)
    t_c, dt = dem_step_limits(cfg)
    model = build_model(cfg, device=device, dt=dt)
    cutoff, min_gap = model.lubrication.cutoff_gap, 1e-3 * RADIUS
    gap0 = 0.9 * cutoff
    stepper = DEMStepper(model, make_state(model, np.array([[0.0, 0.0, RADIUS + gap0]]), control=Control.from_config(cfg)), substeps=200)
    t, rec = run_recording(stepper, 0.25, fields=("position", "velocity"))
    gap = rec["position"][:, 0, 2] - RADIUS
    speed = -rec["velocity"][:, 0, 2]
    t_ode, gap_ode, speed_ode = lubrication_ode(gap0=gap0, speed0=0.0, accel=g, mass=MASS, viscosity=viscosity,
                                                radius=RADIUS, min_gap=min_gap, cutoff=cutoff, t_end=0.25, dt=model.dt / 4)
    before = gap > 2.0 * min_gap  # the film phase, before the held force and the contact
    np.testing.assert_allclose(gap[before], np.interp(t[before], t_ode, gap_ode), rtol=2e-3)
    np.testing.assert_allclose(speed[before], np.interp(t[before], t_ode, speed_ode), rtol=2e-3)
    # quasi-steady drainage once inertia has died out (m dv/dt < 1% of the weight)
    accel = np.gradient(speed, t)
    quasi = before & (np.abs(accel) < 0.01 * g) & (gap < 0.3 * cutoff)
    assert np.count_nonzero(quasi) > 20
    np.testing.assert_allclose(speed[quasi], MASS * g / film_force(gap[quasi], 1.0, RADIUS, min_gap, cutoff, viscosity),
                               rtol=0.02)
    # it reaches the wall (contact), having crossed the held range at about F / c(min gap)
    touch_dem = t[np.argmax(gap < 0.0)]
    touch_ode = t_ode[-1]
    assert gap.min() < 0.0 and touch_dem == pytest.approx(touch_ode, rel=5e-3)
    held = (gap > 0.0) & (gap < min_gap)
    np.testing.assert_allclose(speed[held], MASS * g / film_force(min_gap, 1.0, RADIUS, min_gap, cutoff, viscosity),
                               rtol=1e-3)


# -- in liquid: Gondret et al.'s sphere-wall bounce on a coarse grid (warp_tumbler/bounce.py) ---------------


def test_rebound_speed_is_read_off_the_wall_after_the_contact():
    """bounce.speed_at_gap_after_contact on block-end series: the speed where the rebounding sphere
    passes the read gap, linear in gap between the block ends around it; a faster block end still in
    contact (the spring pushing, the outbound film not yet crossed) is not the rebound; a sphere that
    never touched, stays on the wall, or turns back or touches again below the read gap has none."""
    from warp_tumbler.bounce import speed_at_gap_after_contact

    um = 1e-6
    gap = np.array([300, 100, 20, -10, -15, 5, 20, 40, 60], dtype=float) * um
    velocity = np.array([-0.5, -0.45, -0.35, -0.2, 0.25, 0.2, 0.15, 0.12, 0.1])
    touched = np.array([0, 0, 0, 1, 1, 0, 0, 0, 0], dtype=bool)
    # read at 30 um: between 20 um (0.15) and 40 um (0.12), halfway: 0.135; the in-contact 0.25 is ignored
    assert speed_at_gap_after_contact(gap, velocity, touched, 3, 30 * um) == pytest.approx(0.135)
    assert speed_at_gap_after_contact(gap, velocity, touched, 3, 60 * um) == pytest.approx(0.1)
    assert speed_at_gap_after_contact(gap, velocity, touched, 3, 80 * um) == 0.0  # never that far
    assert speed_at_gap_after_contact(gap, velocity, np.zeros_like(touched), len(gap), 30 * um) == 0.0
    assert speed_at_gap_after_contact(gap, velocity, np.ones_like(touched), 0, 30 * um) == 0.0
    turning = velocity.copy()
    turning[6:] = -0.01  # the apex below the read gap
    assert speed_at_gap_after_contact(gap, turning, touched, 3, 30 * um) == 0.0
    again = touched.copy()
    again[6] = True  # back on the wall before reaching it
    assert speed_at_gap_after_contact(gap, velocity, again, 3, 30 * um) == 0.0


class ReplayedBounce:
    """A stand-in for the Simulation that bounce.bounce_trace drives: its block ends replay a given
    series of gaps [m], velocities [m/s] and overlaps [m] of the sphere (driving it changes nothing)."""

    class Array:
        def __init__(self):
            self.value = np.zeros((1, 3))

        def numpy(self):
            return self.value.copy()

        def assign(self, value):
            pass

        def zero_(self):
            pass

    def __init__(self, radius, gaps, velocities, overlaps, block_time):
        self.radius, self.gaps, self.velocities, self.overlaps = radius, gaps, velocities, overlaps
        self.block_time, self.blocks = block_time, 0
        self.state = self.stepper = self
        self.position, self.velocity, self.angular_velocity = self.Array(), self.Array(), self.Array()
        self.plan = types.SimpleNamespace(fluid_dt=block_time / 2, dt=block_time / 20)
        self.grid = types.SimpleNamespace(shape=(1, 1, 1))

    def advance(self, blocks):
        k = min(self.blocks, len(self.gaps) - 1)
        self.position.value[0, 2] = self.radius + self.gaps[k]
        self.velocity.value[0, 2] = self.velocities[k]
        self.blocks += blocks

    def take_max_overlap(self):
        return self.overlaps[min(self.blocks - 1, len(self.gaps) - 1)]

    def check_flags(self, during):
        pass


@pytest.mark.parametrize("rebound, leave, apex", [(0.3, 0.006, 0.1), (0.3, 0.001, 0.004), (0.0, 0.0, 0.0)])
def test_a_bounce_stopped_once_its_rebound_is_read_reads_what_the_whole_run_reads(rebound, leave, apex):
    """BounceSetup(stop_once_read=True) ends the trace at the first block end off the wall at the read
    gap (0.005 d): U_in, U_out, the contact speed and St are those of the whole trace (up to the
    rebound's apex). Replayed: a rebound at `rebound` x U from a last block in contact that ends at
    `leave` d (0.006: already past the read gap, but in contact during the block: not yet the
    rebound) braked to its apex at `apex` d; one that turns back below the read gap (U_out 0); and
    a sphere that stays on the wall (no rebound)."""
    from warp_tumbler.bounce import GONDRET_CASES, BounceSetup, bounce_result, bounce_trace

    case = GONDRET_CASES[0]
    d, u = case.diameter, case.impact_speed
    block = 0.002 * d / u  # the sphere moves 0.002 d per block at U
    approach = np.arange(2.5 * d, 0.0, -u * block)
    contact = np.array([-0.002, -0.004, leave]) * d  # block ends of the three blocks in contact
    contact_overlap = np.array([0.002, 0.004, 0.001]) * d
    if rebound > 0.0:  # leaving at rebound x U, braked to its apex at `apex` d
        speed_out = rebound * u
        decel = speed_out**2 / (2.0 * (apex - leave) * d)
        t = np.arange(1, int(speed_out / decel / block) + 3) * block
        away = leave * d + speed_out * t - 0.5 * decel * t**2
        away_speed = speed_out - decel * t
    else:  # held on the wall
        away, away_speed = np.zeros(200), np.zeros(200)
    gaps = np.concatenate([approach, contact, away])
    velocities = np.concatenate([np.full(approach.size, -u), [-0.5 * u, 0.0, 1.1 * rebound * u], away_speed])
    overlaps = np.concatenate([np.zeros(approach.size), contact_overlap, np.zeros(away.size)])
    results = []
    for stop in (False, True):
        setup = BounceSetup(stop_once_read=stop)
        sim = ReplayedBounce(0.5 * d, gaps, velocities, overlaps, block)
        times, gap, speed, touched, simulated = bounce_trace(sim, case, setup)
        results.append((len(times), bounce_result(sim, case, setup, times=times, gaps=gap, speeds=speed,
                                                  touched_at=touched, simulated_time=simulated, wall_time=0.0)))
    (whole_blocks, whole), (stopped_blocks, stopped) = results
    assert whole.touched and stopped.touched and whole.impact_speed == pytest.approx(u)
    for name in ("impact_speed", "rebound_speed", "contact_speed", "speed_at_two_cells", "stokes"):
        assert getattr(stopped, name) == getattr(whole, name), name
    if apex > BounceSetup().rebound_read_gap:
        assert 0.9 * rebound * u < whole.rebound_speed < rebound * u and stopped_blocks < 0.5 * whole_blocks
    else:
        assert whole.rebound_speed == 0.0 and stopped_blocks == whole_blocks


def test_no_rebound_below_stokes_10_in_liquid(device):
    """Gondret's St = 27 case (6 mm steel in 0.1 Pa s oil) with the oil 3.5 times more viscous, St = 7.5:
    driven at 0.52 m/s to a gap of d/2, then free, d/h = 4 (28 x 28 x 20 cells). With lubrication the
    sphere does not rebound (experiment: none below St ~ 10; measured U_out = 0: it never leaves the
    wall by more than 4 um) and meets the wall at 7.5 mm/s; without it the coarse grid lets it meet
    the wall at 0.23 m/s and rebound (U_out = 19% of U_in at 0.005 d off the wall). Bounds: bounce vs
    no bounce at 1% of U_in, and the contact speed with lubrication below a fifth of the one without
    (measured 1/31). Fluid step 0.41 ms, 0.8 of
    the liquid's advection limit at 2.5 U (BounceSetup)."""
    from warp_tumbler.bounce import GONDRET_CASES, BounceSetup, run_bounce

    base = GONDRET_CASES[0]
    viscous = dataclasses.replace(base, viscosity=0.35, reynolds=base.reynolds * 0.1 / 0.35,
                                  stokes=base.stokes * 0.1 / 0.35)
    wet = run_bounce(viscous, BounceSetup(cells_per_diameter=4.0, lubrication=True), device=device)
    # the rebounding run ends once its U_out is read: all asserted of it is read by then
    grid_only = run_bounce(viscous, BounceSetup(cells_per_diameter=4.0, lubrication=False, stop_once_read=True),
                           device=device)
    assert wet.stokes == pytest.approx(7.5, abs=0.5) and wet.touched and grid_only.touched
    assert wet.rebound_speed < 0.01 * wet.impact_speed < grid_only.rebound_speed
    assert wet.contact_speed < 0.2 * grid_only.contact_speed
    assert np.isfinite(wet.velocity).all()


def test_gondret_stokes_27_rebounds_at_coarse_resolution(device):
    """Gondret's St = 27 case (the oil drum's regime) at d/h = 4 with lubrication and the default
    coupling, nothing calibrated: e/e_dry = 0.248 read 0.005 d off the wall (measured), against the
    experiment's exp(-35/27) = 0.274. Bound: within 15% of the experiment, the scatter of Gondret et
    al.'s data about their master curve at this St, as for the cases below. The seed's coupling
    does not rebound here (e/e_dry 0: its volume blend brakes the sphere in the last cells to 0.16
    m/s at contact, docs/VALIDATION.md); direct forcing lets it reach the wall at 0.52 m/s."""
    from warp_tumbler.bounce import GONDRET_CASES, BounceSetup, experimental_restitution_ratio, run_bounce

    case = GONDRET_CASES[0]
    result = run_bounce(case, BounceSetup(cells_per_diameter=4.0, lubrication=True, stop_once_read=True), device=device)
    assert result.touched
    assert abs(result.restitution_ratio / experimental_restitution_ratio(case.stokes) - 1.0) < 0.15


def test_gondret_stokes_100_rebounds_as_measured_with_body_retraction(device):
    """Gondret's St = 100 case at d/h = 4 with the seed's coupling and [liquid] body_retraction at the towed sphere's zero
    for its nu dt/h^2 = 3.4e-4 (drag.towed_body_retraction: 1.08 h; docs/COUPLING.md, Body
    retraction). Without it the sphere is braked to rest before it touches (it meets the wall at ~1
    mm/s, docs/VALIDATION.md); with it the sphere reaches the wall at 0.51 m/s and rebounds with
    e/e_dry 0.630 read 0.005 d off the wall (measured; 0.713 at its largest block-end speed after
    contact), against the experiment's exp(-35/100) = 0.705. Bound: within 15% of
    the experiment, the scatter of Gondret et al.'s data about their master curve at this St, and
    far from both the unretracted 0 and a dry bounce (1)."""
    from warp_tumbler.bounce import (GONDRET_CASES, BounceSetup, experimental_restitution_ratio, run_bounce,
                                     with_towed_body_retraction)

    case = GONDRET_CASES[1]
    setup = with_towed_body_retraction(case, BounceSetup(cells_per_diameter=4.0, lubrication=True, stop_once_read=True))
    assert setup.overrides["liquid.body_retraction"] == pytest.approx(1.076, abs=0.01)
    result = run_bounce(case, setup, device=device)
    expected = experimental_restitution_ratio(case.stokes)
    assert result.touched
    assert abs(result.restitution_ratio / expected - 1.0) < 0.15


def test_gondret_stokes_27_rebounds_as_measured_with_the_experiments_roughness(device):
    """Gondret's St = 27 case (the oil drum's regime) at d/h = 6 with the spheres' roughness as the
    lubrication's minimum gap (1e-4 R, as Biegert et al. 2017 report it for these experiments), the
    seed's coupling and [liquid] body_retraction at the towed sphere's zero (0.54 h): e/e_dry 0.259 read 0.005 d off the
    wall (measured), against the experiment's exp(-35/27) = 0.274; d/h 8 gives 0.278 and d/h 4 0.176
    (docs/VALIDATION.md). Bound: within 15% of the experiment, as for St 100; far from
    the 0.48 the sphere leaves the wall with, before the outbound film. About 50 s on the CPU."""
    from warp_tumbler.bounce import (GONDRET_CASES, BounceSetup, experimental_restitution_ratio, run_bounce,
                                     with_towed_body_retraction)

    case = GONDRET_CASES[0]
    setup = BounceSetup(cells_per_diameter=6.0, lubrication=True, overrides={"lubrication.min_gap_fraction": 1.0e-4},
                        stop_once_read=True)
    setup = with_towed_body_retraction(case, setup)
    assert setup.overrides["liquid.body_retraction"] == pytest.approx(0.544, abs=0.01)
    result = run_bounce(case, setup, device=device)
    assert result.touched
    assert abs(result.restitution_ratio / experimental_restitution_ratio(case.stokes) - 1.0) < 0.15


# -- the near-contact cure in the coupling ([liquid] exclusion_gap_cells, hydrodynamics_in_contact) ----------


def marker_clearance(markers, centres, h, sphere_radius=3.0e-3):
    """Each marker's distance [m] to the nearest surface of near_contact_scene: the plates z = 0 and
    14 h, the cylinder of radius 18 h, and for the touching pair (bodies 2 and 3) the partner sphere."""
    x, body = markers.position.numpy(), markers.body.numpy()
    clearance = np.minimum(np.minimum(x[:, 2], 14 * h - x[:, 2]), 18 * h - np.hypot(x[:, 0], x[:, 1]))
    partner = {2: 3, 3: 2}
    for m in np.flatnonzero(np.isin(body, (2, 3))):
        clearance[m] = min(clearance[m], np.linalg.norm(x[m] - centres[partner[body[m]]]) - sphere_radius)
    return clearance


def near_contact_scene(device):
    """Four spheres (r = 3h, h = 1 mm) in a drum grid (R = 18 h, W = 14 h): A 0.5 h above the plate
    z = 0, B at least 4 h from every wall and sphere, C and D a pair 0.5 h apart (each listed as the
    other's neighbour), all moving through liquid at rest. The exclusion gap is 2 h."""
    from warp_tumbler.fluid_grid import FluidGrid
    from warp_tumbler.immersed_boundary import ImmersedBoundary, MarkerSet

    h, r = 1.0e-3, 3.0e-3
    grid = FluidGrid.for_drum(diameter=36 * h, width=14 * h, cells_across_width=14, margin_cells=2)
    centres = np.array([[-9 * h, -6 * h, r + 0.5 * h], [6 * h, -6 * h, 7 * h], [-6 * h, 6 * h, 7 * h],
                        [-6 * h + 2 * r + 0.5 * h, 6 * h, 7 * h]])
    n = len(centres)
    ib = ImmersedBoundary(grid, sphere_count=n, max_radius=r, device=device)
    position = wp.array(centres, dtype=wp.vec3d, device=device)
    radius = wp.array(np.full(n, r, np.float32), dtype=wp.float32, device=device)
    partner = np.full((4, n), -1, np.int32)
    partner[0, 2], partner[0, 3] = 3, 2
    count = np.array([0, 0, 1, 1], np.int32)
    rng = np.random.default_rng(3)
    velocity = wp.array(rng.uniform(-0.1, 0.1, (n, 3)).astype(np.float32), dtype=wp.vec3, device=device)
    spin = wp.array(rng.uniform(-20.0, 20.0, (n, 3)).astype(np.float32), dtype=wp.vec3, device=device)
    markers = MarkerSet.for_spheres(radius=np.full(n, r), spacing=h, device=device)
    rule = dict(gap=2.0 * h, volume=True, drum_radius=18 * h, drum_width=14 * h, position=position, radius=radius,
                neighbour_partner=wp.array(partner, dtype=wp.int32, device=device),
                neighbour_count=wp.array(count, dtype=wp.int32, device=device))
    return grid, ib, centres, position, radius, velocity, spin, markers, rule


def test_exclusion_switches_off_markers_near_walls_and_partners(device):
    """[liquid] exclusion_gap_cells = 2: a sphere marker closer than 2 h to a wall (A's lower cap) or to
    its partner's surface (the caps of C and D facing each other) has zero force, so it spreads
    nothing and its sphere takes no reaction for it; every other marker's force is unchanged bit for
    bit, and so is the force recorded for sphere B, which is nowhere near another surface."""
    grid, ib, centres, position, radius, velocity, spin, markers, rule = near_contact_scene(device)
    from warp_tumbler.fluid_grid import FaceField

    ib.update_markers(markers=markers, position=position, velocity=velocity, angular_velocity=spin)
    ib.interpolate(velocity=FaceField.zeros(grid, device=device), markers=markers)
    ib.compute_marker_force(markers=markers, density=965.0, dt=3.0e-5)
    before = markers.force.numpy().copy()
    body_before, _ = marker_force_per_body(markers)
    ib.exclude_near_surface_markers(markers=markers)  # off: nothing happens
    np.testing.assert_array_equal(markers.force.numpy(), before)
    ib.set_near_surface_exclusion(**rule)
    ib.exclude_near_surface_markers(markers=markers)
    after = markers.force.numpy()
    body_after, _ = marker_force_per_body(markers)

    h = grid.spacing
    body = markers.body.numpy()
    clearance = marker_clearance(markers, centres, h)
    near = clearance < 2.0 * h
    edge = np.abs(clearance - 2.0 * h) < 1e-9  # at the threshold float32 may go either way
    assert np.all(after[near & ~edge] == 0.0) and np.all(np.abs(before[near]).sum(axis=1) > 0.0)
    np.testing.assert_array_equal(after[~near & ~edge], before[~near & ~edge])
    per_body = np.bincount(body[near], minlength=4)
    assert per_body[0] > 20 and per_body[1] == 0 and per_body[2] > 5 and per_body[3] > 5
    np.testing.assert_array_equal(body_after[1], body_before[1])
    assert not np.allclose(body_after[0], body_before[0])


def test_fractional_exclusion_gap_excludes_exactly_the_markers_within_it(device):
    """[liquid] exclusion_gap_cells takes fractional cells (the calibration of docs/VALIDATION.md
    sweeps 0.5-1.5): the scene key accepts 0.75 and becomes 0.75 h in the coupling, and with a gap of
    0.75 h exactly the markers closer than 0.75 h to the plate or the partner lose their force (fewer
    than at 2 h, and a strict subset of them); all others are unchanged bit for bit."""
    from warp_tumbler.bounce import GONDRET_CASES, BounceSetup, bounce_scene
    from warp_tumbler.fluid_grid import FaceField

    cfg = bounce_scene(GONDRET_CASES[0], BounceSetup(overrides={"liquid.exclusion_gap_cells": 0.75}))
    assert cfg.liquid.exclusion_gap_cells == 0.75
    grid, ib, centres, position, radius, velocity, spin, markers, rule = near_contact_scene(device)
    h = grid.spacing
    ib.update_markers(markers=markers, position=position, velocity=velocity, angular_velocity=spin)
    ib.interpolate(velocity=FaceField.zeros(grid, device=device), markers=markers)
    ib.compute_marker_force(markers=markers, density=965.0, dt=3.0e-5)
    before = markers.force.numpy().copy()
    ib.set_near_surface_exclusion(**{**rule, "gap": cfg.liquid.exclusion_gap_cells * h})
    ib.exclude_near_surface_markers(markers=markers)
    after = markers.force.numpy()

    body = markers.body.numpy()
    clearance = marker_clearance(markers, centres, h)
    near = clearance < 0.75 * h
    edge = np.abs(clearance - 0.75 * h) < 1e-9  # at the threshold float32 may go either way
    assert not edge.any()
    assert np.all(after[near] == 0.0) and np.all(np.abs(before[near]).sum(axis=1) > 0.0)
    np.testing.assert_array_equal(after[~near], before[~near])
    per_body = np.bincount(body[near], minlength=4)
    wide = np.bincount(body[clearance < 2.0 * h], minlength=4)
    assert per_body[0] > 0 and per_body[1] == 0 and per_body[2] > 0 and per_body[3] > 0
    assert np.all(per_body <= wide) and per_body.sum() < wide.sum()


def test_exclusion_leaves_out_cut_faces_near_the_plate_and_keeps_the_fit_exact(device):
    """With exclusion_volume the volume force leaves out exactly the cut faces (0 < alpha < 1) closer
    than 2 h to the plate z = 0 (sphere A): every face farther up, and every face of the other spheres
    that are far from walls, gets the same force bit for bit. The rigid fit uses the same weights, so
    a rigid field is still returned exactly (1e-5)."""
    grid, ib, centres, position, radius, velocity, spin, markers, rule = near_contact_scene(device)
    from warp_tumbler.fluid_grid import FaceField

    ib.compute_solid_fraction(position=position, radius=radius)
    rho = wp.full(grid.shape, 2000.0, dtype=wp.float32, device=device)
    fluid = FaceField.zeros(grid, device=device)
    forces = []
    for on in (False, True):
        if on:
            rule_only_walls = dict(rule, neighbour_count=wp.zeros(4, dtype=wp.int32, device=device))
            ib.set_near_surface_exclusion(**rule_only_walls)
        f = FaceField.zeros(grid, device=device)
        ib.add_volume_force(velocity=fluid, density=rho, position=position, radius=radius, sphere_velocity=velocity,
                            sphere_angular_velocity=spin, dt=3.0e-5, force=f)
        forces.append([c.numpy() for c in f.components])
    h = grid.spacing
    changed_total = 0
    for axis in range(3):
        off, on = forces[0][axis], forces[1][axis]
        alpha = ib.solid_fraction.components[axis].numpy()
        z = grid.face_centres(axis)[2]
        changed = off != on
        changed_total += np.count_nonzero(changed)
        assert np.all(z[changed] < 2.0 * h) and np.all(on[changed] == 0.0)
        assert np.all((alpha[changed] > 0.0) & (alpha[changed] < 1.0))
        np.testing.assert_array_equal(on[z >= 2.0 * h], off[z >= 2.0 * h])
    assert changed_total > 20
    # the fit with the exclusion's weights: a rigid field comes back exactly
    u_p, w_p = np.array([0.02, -0.01, -0.3]), np.array([5.0, -8.0, 3.0])
    rigid = FaceField.zeros(grid, device=device)
    rigid.assign(tuple((u_p[a] + np.cross(w_p, np.stack(grid.face_centres(a), axis=-1) - centres[0])[..., a])
                       .astype(np.float32) for a in range(3)))
    ib.fit_rigid_motion(velocity=rigid, density=rho, position=position, radius=radius)
    scale = np.linalg.norm(u_p) + np.linalg.norm(w_p) * 3.0e-3
    np.testing.assert_allclose(ib.rigid_velocity.numpy()[0], u_p, atol=1e-5 * scale)
    np.testing.assert_allclose(ib.rigid_angular_velocity.numpy()[0] * 3.0e-3, w_p * 3.0e-3, atol=1e-5 * scale)


def test_touching_spheres_keep_their_contact_motion(device):
    """hydrodynamics_in_contact = false: in P3 a free sphere that overlaps a wall or its partner takes
    the motion after its contacts plus its buoyant weight's step, (1 - rho_f/rho_p) g dt, in place of
    the rigid fit; a sphere far from everything and a prescribed one that touches keep what they had."""
    grid, ib, centres, position, radius, velocity, spin, markers, rule = near_contact_scene(device)
    r = 3.0e-3
    touching = centres.copy()
    touching[0, 2] = r - 1.0e-6  # A presses into the plate
    touching[3, 0] = touching[2, 0] + 2 * r - 1.0e-6  # C and D overlap
    position.assign(touching)
    ib.set_near_surface_exclusion(**rule)
    after_contacts = wp.array(np.arange(12, dtype=np.float32).reshape(4, 3), dtype=wp.vec3, device=device)
    spin_after_contacts = wp.array(-np.arange(12, dtype=np.float32).reshape(4, 3), dtype=wp.vec3, device=device)
    fitted, fitted_spin = velocity.numpy().copy(), spin.numpy().copy()
    step = (0.0, 0.0, -9.81 * (1.0 - 965.0 / 7800.0) * 3.0e-5)
    prescribed = wp.array([0, 0, 0, 1], dtype=wp.int32, device=device)
    ib.keep_motion_in_contact(prescribed=prescribed, buoyant_gravity_step=step, velocity_after_contacts=after_contacts,
                              angular_velocity_after_contacts=spin_after_contacts, velocity=velocity,
                              angular_velocity=spin)
    v, w = velocity.numpy(), spin.numpy()
    for s in (0, 2):  # touching, free
        np.testing.assert_allclose(v[s], after_contacts.numpy()[s] + np.float32(step), rtol=1e-7)
        np.testing.assert_array_equal(w[s], spin_after_contacts.numpy()[s])
    for s in (1, 3):  # far from everything; prescribed
        np.testing.assert_array_equal(v[s], fitted[s])
        np.testing.assert_array_equal(w[s], fitted_spin[s])
