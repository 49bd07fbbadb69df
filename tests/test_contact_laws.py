"""The linear spring-dashpot contact against its analytic answers (DESIGN.md sec. 2).

Each test runs a few spheres on the CPU device. Tolerances come from the time discretisation:
the explicit dashpot and the contact onset between steps give errors of order dt/t_c, so tests
that need 1% use dt = t_c/200 and the others the production t_c/50.
"""

import numpy as np
import pytest

from dem_helpers import DIAMETER, G, MASS, RADIUS, make_stepper, run_recording, scene
from warp_tumbler.contact import contact_time


def crossing_times(t, signal):
    """Times where `signal` changes sign, by linear interpolation between samples."""
    k = np.where(np.diff(np.sign(signal)) != 0)[0]
    return t[k] - signal[k] * (t[k + 1] - t[k]) / (signal[k + 1] - signal[k])


@pytest.mark.parametrize("restitution", [0.3, 0.6, 0.9, 1.0])
def test_sphere_sphere_restitution_and_contact_time(restitution, device):
    """Head-on impact of two equal spheres: e_measured = e and duration = pi/(omega_0 sqrt(1-zeta^2)).

    dt = t_c/200: the explicit dashpot errs by O(zeta omega_0 dt), ~0.2% at e = 0.3; 1% bound.
    The duration, found to sub-step precision from the overlap's sign changes, within 0.5%.
    """
    cfg = scene(2, gravity=(0.0, 0.0, 0.0), restitution=restitution, friction=0.0)
    approach = 0.2
    position = [[0.0, 0.0, 0.25], [1.001 * DIAMETER, 0.0, 0.25]]
    velocity = [[0.5 * approach, 0.0, 0.0], [-0.5 * approach, 0.0, 0.0]]
    stepper = make_stepper(cfg, position, velocity, device=device, steps_per_contact_time=200)
    t, rec = run_recording(stepper, 0.002, fields=("position", "velocity"))
    separation = np.linalg.norm(rec["position"][:, 1] - rec["position"][:, 0], axis=1)
    start, end = crossing_times(t, DIAMETER - separation)
    separating = rec["velocity"][-1, 1, 0] - rec["velocity"][-1, 0, 0]
    assert separating / approach == pytest.approx(restitution, rel=0.01)
    assert end - start == pytest.approx(contact_time(5.0e4, 0.5 * MASS, restitution), rel=0.005)
    # equal and opposite forces: the centre of mass keeps its (zero) velocity to round-off
    assert np.abs(rec["velocity"][-1].sum(axis=0)).max() < 1e-7


@pytest.mark.parametrize("restitution", [0.3, 0.9])
def test_sphere_wall_restitution_and_contact_time(restitution, device):
    """Normal impact on the end plate: the wall is the infinite-mass partner, m_eff = m."""
    cfg = scene(1, gravity=(0.0, 0.0, 0.0), restitution_wall=restitution, friction_wall=0.0)
    speed = 0.2
    stepper = make_stepper(cfg, [[0.0, 0.0, 1.0005 * RADIUS]], [[0.0, 0.0, -speed]], device=device,
                           steps_per_contact_time=200)
    t, rec = run_recording(stepper, 0.002, fields=("position", "velocity"))
    start, end = crossing_times(t, RADIUS - rec["position"][:, 0, 2])
    assert rec["velocity"][-1, 0, 2] / speed == pytest.approx(restitution, rel=0.01)
    assert end - start == pytest.approx(contact_time(5.0e4, MASS, restitution), rel=0.005)


def test_bounce_heights(device):
    """A sphere dropped on the plate: apex heights h_k = (h0 - r) e^(2k) + r, k = 1..3.

    Production step (t_c/50): each bounce's e errs by ~0.1% (see the restitution test), so the
    third apex, which carries e^6, is within 1%; 1.5% bound.
    """
    e = 0.9
    h0 = RADIUS + 0.05
    cfg = scene(1, restitution_wall=e, friction_wall=0.0)
    stepper = make_stepper(cfg, [[0.0, 0.0, h0]], device=device, substeps=20)
    t, rec = run_recording(stepper, 0.55, fields=("position",))
    z = rec["position"][:, 0, 2]
    apex = [z[k] for k in range(1, len(z) - 1) if z[k] > z[k - 1] and z[k] >= z[k + 1]]
    assert len(apex) >= 3
    for k, h in enumerate(apex[:3], start=1):
        assert h == pytest.approx((h0 - RADIUS) * e ** (2 * k) + RADIUS, rel=0.015), k


def test_sliding_sphere_starts_rolling(device):
    """Launched sliding on the rough plate: slip stops at t = 2u0/(7 mu g) with speed 5u0/7.

    The slip is read every 1e-4 s (0.3% of t*), the onset of rolling is resolved by the
    tangential spring within a contact time; 2% on t*, 1% on the rolling speed.
    """
    mu, u0 = 0.5, 0.5
    cfg = scene(1, friction_wall=mu)
    rest = RADIUS - MASS * G / 5.0e4  # static overlap under gravity
    stepper = make_stepper(cfg, [[0.0, 0.0, rest]], [[u0, 0.0, 0.0]], device=device, substeps=10)
    t, rec = run_recording(stepper, 0.06, fields=("velocity", "angular_velocity"))
    v, w = rec["velocity"][:, 0], rec["angular_velocity"][:, 0]
    slip = v[:, 0] - RADIUS * w[:, 1]  # contact-point velocity along x
    t_star = 2.0 * u0 / (7.0 * mu * G)
    t_stop = t[np.argmax(slip < 0.01 * u0)]
    assert t_stop == pytest.approx(t_star, rel=0.02)
    assert v[-1, 0] == pytest.approx(5.0 / 7.0 * u0, rel=0.01)
    assert abs(slip[-1]) < 1e-3 * u0


def test_oblique_impact_sliding_regime(device):
    """Oblique impact with V_t/V_n > 3.5 mu (1+e): the sphere slides throughout and the
    contact-point tangential velocity falls by 1 - 3.5 mu (1+e) V_n/V_t (Coulomb impulse).

    The friction impulse is mu times the normal impulse up to the short tensile tail of the
    dashpot (Coulomb limit uses max(f_n, 0)); 1% bound at t_c/200.
    """
    mu, e, v_n, v_t = 0.3, 0.9, 0.2, 1.0
    assert v_t / v_n > 3.5 * mu * (1.0 + e)
    cfg = scene(1, gravity=(0.0, 0.0, 0.0), restitution_wall=e, friction_wall=mu)
    stepper = make_stepper(cfg, [[0.0, 0.0, 1.0005 * RADIUS]], [[v_t, 0.0, -v_n]], device=device,
                           steps_per_contact_time=200)
    t, rec = run_recording(stepper, 0.002, fields=("velocity", "angular_velocity"))
    v, w = rec["velocity"][-1, 0], rec["angular_velocity"][-1, 0]
    ratio = (v[0] - RADIUS * w[1]) / v_t
    assert ratio == pytest.approx(1.0 - 3.5 * mu * (1.0 + e) * v_n / v_t, rel=0.01)
    assert v[2] / v_n == pytest.approx(e, rel=0.01)


def touching(position, drum_radius, drum_width):
    """True if any sphere touches another or a wall (energy is then partly in a spring)."""
    gaps = np.linalg.norm(position[:, None] - position[None], axis=2) + np.eye(len(position)) - DIAMETER
    rho = np.hypot(position[:, 0], position[:, 1])
    return (gaps.min() < 0.0 or (rho + RADIUS).max() > drum_radius or position[:, 2].min() < RADIUS
            or position[:, 2].max() > drum_width - RADIUS)


def energy_error(device, steps_per_contact_time):
    """Relative kinetic-energy change of an elastic, frictionless gas of spheres in a drum,
    read when no contact is active (so no energy sits in a spring), and the fraction of spheres
    whose velocity turned by more than 30 degrees (proof that collisions happened)."""
    cfg = scene(12, gravity=(0.0, 0.0, 0.0), drum_diameter=0.1, drum_width=0.05, restitution=1.0,
                restitution_wall=1.0, friction=0.0, friction_wall=0.0,
                steps_per_contact_time=steps_per_contact_time)
    rng = np.random.default_rng(3)
    grid = np.array([[x, y, z] for x in (-0.02, 0.0, 0.02) for y in (-0.01, 0.015) for z in (0.015, 0.035)])
    velocity = rng.normal(scale=0.3, size=(12, 3))
    stepper = make_stepper(cfg, grid, velocity, device=device, substeps=2)
    e0 = stepper.kinetic_energy()
    stepper.advance(int(round(0.1 / stepper.block_time)))
    while touching(stepper.state.position.numpy().astype(float), 0.05, 0.05):
        stepper.advance(1)
    v1 = stepper.state.velocity.numpy()
    cosine = np.sum(v1 * velocity, axis=1) / np.linalg.norm(v1, axis=1) / np.linalg.norm(velocity, axis=1)
    return abs(stepper.kinetic_energy() / e0 - 1.0), np.mean(cosine < np.cos(np.radians(30.0)))


def test_elastic_gas_conserves_energy(device):
    """e = 1, mu = 0, production step (t_c/50): over 0.1 s of collisions among spheres and with all
    three walls the kinetic energy holds to 1e-4 (measured ~1e-5)."""
    error, turned = energy_error(device, 50)
    assert turned > 0.8
    assert error < 1e-4


def pair_collision_energy_errors(device, steps_per_contact_time, pairs=48, seed=0):
    """Relative energy change of `pairs` independent elastic two-sphere collisions, each with its
    own speed, impact parameter and contact-onset phase (so the average is over the phase)."""
    cfg = scene(2 * pairs, gravity=(0.0, 0.0, 0.0), drum_diameter=2.0, restitution=1.0, friction=0.0,
                steps_per_contact_time=steps_per_contact_time)
    rng = np.random.default_rng(seed)
    position, velocity = [], []
    for k in range(pairs):
        centre = np.array([-0.5 + (k % 8) * 0.12, -0.5 + (k // 8) * 0.12, 0.25])
        gap = DIAMETER * (1.01 + 0.05 * rng.random())
        offset = rng.uniform(-0.5, 0.5) * DIAMETER
        speed = rng.uniform(0.1, 0.3)
        position += [centre + [-gap / 2, -offset / 2, 0.0], centre + [gap / 2, offset / 2, 0.0]]
        velocity += [[speed / 2, 0.0, 0.0], [-speed / 2, 0.0, 0.0]]
    velocity = np.array(velocity)
    stepper = make_stepper(cfg, np.array(position), velocity, device=device, substeps=2)
    stepper.advance(int(round(0.05 / stepper.block_time)))
    after = stepper.state.velocity.numpy().astype(float).reshape(pairs, 2, 3)
    before = velocity.reshape(pairs, 2, 3)
    return np.sum(after**2, axis=(1, 2)) / np.sum(before**2, axis=(1, 2)) - 1.0


def test_elastic_collision_energy_error_is_second_order(device):
    """e = 1, mu = 0: the energy error of a collision falls as dt^2.

    Semi-implicit Euler is leapfrog for the post-collision velocity and the undamped spring force
    is continuous at onset, so the error is O((dt/t_c)^2); measured rms over 48 collisions
    3e-4 -> 5e-5 from t_c/20 to t_c/40 (ratio ~6, > 3 asked). Finer, float32 velocity
    accumulation adds a floor of a few 1e-6, so from t_c/40 to t_c/80 only a fall is asked.
    """
    rms = [np.sqrt(np.mean(pair_collision_energy_errors(device, s) ** 2)) for s in (20, 40, 80)]
    assert rms[0] < 1e-3
    assert rms[1] < rms[0] / 3.0
    assert rms[2] < rms[1]


@pytest.mark.parametrize("angle_deg, rolls", [(30.0, True), (70.0, False)])
def test_incline_rolls_or_slides(angle_deg, rolls, device):
    """On an incline (gravity tilted by theta from the plate normal), a sphere rolls without slip
    with a = (5/7) g sin(theta) if tan(theta) < 3.5 mu, else slides with a = g (sin - mu cos).

    a from a quadratic fit of x(t) over 0.1 s; 1% bound (the spring's stick-slip start-up lasts
    about one contact time, 0.5 ms).
    """
    mu = 0.5
    theta = np.radians(angle_deg)
    assert (np.tan(theta) < 3.5 * mu) == rolls
    gravity = (G * np.sin(theta), 0.0, -G * np.cos(theta))
    cfg = scene(1, gravity=gravity, friction_wall=mu)
    rest = RADIUS - MASS * G * np.cos(theta) / 5.0e4
    stepper = make_stepper(cfg, [[0.0, 0.0, rest]], device=device, substeps=20)
    t, rec = run_recording(stepper, 0.1, fields=("position", "velocity", "angular_velocity"))
    x = rec["position"][:, 0, 0]
    accel = 2.0 * np.polyfit(t, x, 2)[0]
    slip = rec["velocity"][-1, 0, 0] - RADIUS * rec["angular_velocity"][-1, 0, 1]
    if rolls:
        assert accel == pytest.approx(5.0 / 7.0 * G * np.sin(theta), rel=0.01)
        assert abs(slip) < 1e-3 * rec["velocity"][-1, 0, 0]
    else:
        assert accel == pytest.approx(G * (np.sin(theta) - mu * np.cos(theta)), rel=0.01)
        # friction spins the sphere up at 2.5 mu g cos(theta) / r while it slides
        spin_up = 2.5 * mu * np.cos(theta) / (np.sin(theta) - mu * np.cos(theta))
        assert slip == pytest.approx((1.0 - spin_up) * rec["velocity"][-1, 0, 0], rel=0.01)
