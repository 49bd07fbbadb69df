"""The linear spring-dashpot contact against its analytic answers (docs/METHOD.md sec. 2).

Each test runs a few spheres on the CPU device. Tolerances come from the time discretisation:
the explicit dashpot and the contact onset between steps give errors of order dt/t_c, so tests
that need 1% use dt = t_c/200 and the others the production t_c/50.
"""

import math

import numpy as np
import pytest
import warp as wp

from dem_helpers import DIAMETER, G, MASS, RADIUS, make_stepper, run_recording, scene
from warp_tumbler.contact import contact_time, damping_ratio
from warp_tumbler.kernels import dem as dem_kernels
from warp_tumbler.dem_model import make_contact_law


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


@pytest.mark.parametrize("restitution", [0.3, 0.6, 0.9])
@pytest.mark.parametrize("gap", [1.001, 1.0021])
def test_restitution_at_the_production_step_within_its_discretisation_bound(restitution, gap, device):
    """Head-on impact at the scenes' step t_c/50, two contact onsets (initial gaps 0.001 d and
    0.0021 d: another fraction of a step at first touch). The explicit dashpot (semi-implicit Euler,
    damping from the step's starting velocity) shifts e by two effects of order zeta omega_0 dt:
    per step the oscillation decays by sqrt(1 - 2 zeta omega_0 dt) instead of exp(-zeta omega_0 dt),
    over a contact of zeta omega_0 t_c = ln(1/e), so e falls by zeta omega_0 dt ln(1/e); and contact
    begins and ends between steps, where the dashpot alone acts for up to a step, within
    2 zeta omega_0 dt either way. Bound: e_measured / e - 1 within -zeta omega_0 dt (ln(1/e) +/- 2).
    Measured (the discrete map agrees): e = 0.3 gives -4.2% at the first onset and +0.6% at the
    second, zeta omega_0 dt = 2.4%; 0.6: +1.3% and -0.8% (1.0%); 0.9: -0.04% and -0.05% (0.21%)."""
    cfg = scene(2, gravity=(0.0, 0.0, 0.0), restitution=restitution, friction=0.0)
    approach = 0.2
    position = [[0.0, 0.0, 0.25], [gap * DIAMETER, 0.0, 0.25]]
    velocity = [[0.5 * approach, 0.0, 0.0], [-0.5 * approach, 0.0, 0.0]]
    stepper = make_stepper(cfg, position, velocity, device=device, steps_per_contact_time=50)
    stepper.advance(int(round(0.002 / stepper.block_time)))
    v = stepper.state.velocity.numpy()
    error = (v[1, 0] - v[0, 0]) / approach / restitution - 1.0
    zeta_omega_dt = damping_ratio(restitution) * math.sqrt(5.0e4 / (0.5 * MASS)) * stepper.model.dt
    shift = -zeta_omega_dt * math.log(1.0 / restitution)
    assert shift - 2.0 * zeta_omega_dt <= error <= shift + 2.0 * zeta_omega_dt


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


def test_frictional_collisions_conserve_angular_momentum(device):
    """16 frictional spheres (mu = 0.5, e = 0.6) thrown together in free space (no gravity, no wall
    within reach) with spins of ~100 rad/s: ~20 pairs collide over 0.1 s, friction moves angular
    momentum between spin and orbit (~2% of the scale below) and takes 60% of the energy. Total
    angular momentum about a fixed point, sum m x x v + I w, must hold: each contact's force acts on
    both spheres at one contact point (levers (r - overlap/2) n and -(r - overlap/2) n end there),
    equal and opposite, and semi-implicit Euler conserves L exactly for such forces (x_{n+1} x v_{n+1}
    = x_n x v_{n+1}). Left: the float32 rounding of velocities and levers (~6e-8 per update).
    Bound 1e-6 of sum m |x - c| |v| + I |w| (measured 4e-8); linear momentum likewise (measured 2e-8)."""
    count = 16
    cfg = scene(count, gravity=(0.0, 0.0, 0.0), restitution=0.6, friction=0.5)
    centre = np.array([0.01, -0.02, 0.25])
    lattice = np.array([[x, y, z] for x in (-1.5, -0.5, 0.5, 1.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])
    position = centre + 1.6 * DIAMETER * lattice
    rng = np.random.default_rng(5)
    velocity = -20.0 * (position - centre) + rng.normal(scale=0.1, size=(count, 3))  # converging, ~0.6 m/s
    spin = rng.normal(scale=100.0, size=(count, 3))
    stepper = make_stepper(cfg, position, velocity, spin, device=device, substeps=2)
    inertia = 0.4 * MASS * RADIUS**2

    def momenta():
        s = stepper.state
        x = s.position.numpy().astype(float) - centre
        v, w = s.velocity.numpy().astype(float), s.angular_velocity.numpy().astype(float)
        energy = 0.5 * MASS * np.sum(v * v) + 0.5 * inertia * np.sum(w * w)
        scale = MASS * np.sum(np.linalg.norm(x, axis=1) * np.linalg.norm(v, axis=1)) + inertia * np.sum(np.linalg.norm(w, axis=1))
        return MASS * np.cross(x, v).sum(axis=0) + inertia * w.sum(axis=0), inertia * w.sum(axis=0), MASS * v.sum(axis=0), energy, scale

    L0, spin0, p0, e0, scale = momenta()
    pairs = set()
    for _ in range(100):
        stepper.advance(int(round(0.001 / stepper.block_time)))
        x = stepper.state.position.numpy()
        gap = np.linalg.norm(x[:, None] - x[None], axis=2) + 2.0 * DIAMETER * np.eye(count)
        pairs.update((i, j) for i, j in np.argwhere(gap < DIAMETER) if i < j)
    L1, spin1, p1, e1, _ = momenta()
    assert len(pairs) >= 10 and e1 < 0.7 * e0  # many frictional, dissipative collisions
    assert np.linalg.norm(spin1 - spin0) > 1e-2 * scale  # friction did exchange spin and orbit
    assert np.linalg.norm(L1 - L0) < 1e-6 * scale
    assert np.linalg.norm(p1 - p0) < 1e-6 * MASS * np.sum(np.linalg.norm(velocity, axis=1))


@wp.kernel
def turn_a_touching_pair(law: dem_kernels.ContactLaw, axis: wp.vec3, rate: float, dt: float,
                         contact: wp.vec3, normal_start: wp.vec3, spring_start: wp.vec3, overlap: float,
                         radius: float, effective_mass: float,
                         # outputs
                         normals: wp.array(dtype=wp.vec3), springs: wp.array(dtype=wp.vec3),
                         forces: wp.array(dtype=wp.vec3)):
    """Two touching spheres turning as one rigid body at `rate` about `axis` through the origin, one
    contact_force call per step carrying the spring, with the substep kernel's levers and relative
    velocity (kernels/dem.py dem_substep) from the rigid motion: centres at c -/+ (r - overlap/2) n,
    velocities omega x x, spins omega."""
    spring = spring_start
    omega = rate * axis
    for k in range(normals.shape[0]):
        turn = wp.quat_from_axis_angle(axis, rate * dt * float(k))
        n = wp.quat_rotate(turn, normal_start)
        c = wp.quat_rotate(turn, contact)
        lever_i = (radius - 0.5 * overlap) * n
        lever_j = -(radius - 0.5 * overlap) * n
        x_i = c - lever_i
        x_j = c - lever_j
        relative_velocity = (wp.cross(omega, x_i) + wp.cross(omega, lever_i)) - (wp.cross(omega, x_j) + wp.cross(omega, lever_j))
        f, spring = dem_kernels.contact_force(law, overlap, n, relative_velocity, effective_mass, spring, dt)
        normals[k] = n
        springs[k] = spring
        forces[k] = f


PAIR_RATE = 10.0  # [rad/s]
PAIR_CONTACT = (0.03, 0.01, 0.2)  # [m], the pair's contact point at the start


def turned_pair(*, axis, normal, spring, device):
    """Run turn_a_touching_pair over a quarter turn at PAIR_RATE with a step of 1e-5 s (the scenes'
    t_c/50 for these spheres); returns (turn per step [rad], normals, springs [m], forces [N])."""
    law = make_contact_law(stiffness_normal=5.0e4, stiffness_tangential=2.0 / 7.0 * 5.0e4, restitution=0.9,
                           friction=0.5)
    dt = 1.0e-5
    steps = int(round(0.5 * math.pi / (PAIR_RATE * dt)))
    arrays = [wp.zeros(steps, dtype=wp.vec3, device=device) for _ in range(3)]
    wp.launch(turn_a_touching_pair, dim=1, device=device,
              inputs=[law, wp.vec3(*axis), PAIR_RATE, dt, wp.vec3(*PAIR_CONTACT), wp.vec3(*normal), wp.vec3(*spring),
                      1.0e-3 * DIAMETER, RADIUS, 0.5 * MASS], outputs=arrays)
    normals, springs, forces = (a.numpy().astype(float) for a in arrays)
    return PAIR_RATE * dt, normals, springs, forces


def rotation(axis, angle):
    """Rotation matrices (one per angle) about the unit `axis`."""
    a = np.asarray(axis, float)
    cross = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    angle = np.asarray(angle, float)[:, None, None]
    return np.eye(3) + np.sin(angle) * cross + (1.0 - np.cos(angle)) * (cross @ cross)


@pytest.mark.parametrize("spring_direction", [(0.0, 1.0, 0.0), (0.0, 0.0, 1.0), (0.0, 0.6, 0.8)])
def test_tangential_spring_turns_with_a_rigidly_turning_pair(spring_direction, device):
    """A touching pair (overlap 1e-3 d) turning rigidly at 10 rad/s about the drum axis z, its contact
    3 cm off the axis and its normal x_hat in the plane of the turn: the contact points move
    together, so there is no slip, and the spring must turn with the pair, keeping the tangential
    force's size and its place on the pair: force_k = R(theta_k) force_0 over the quarter turn, the
    normal force unchanged. A spring left in the lab frame would end along the normal (the force
    off by its whole tangential part, 15% of it), one fed by the slip of the centres (omega x r
    missing) would reach the Coulomb limit within a step. Preloads at 0.3 of the Coulomb limit along
    y (in the turning plane: kernels/dem.py's projection and rescaling is exact there), along z (the
    axis: exact) and between them (each step's projection errs by O(dtheta^2) in direction, so by
    ~theta dtheta after theta: 2 theta dtheta, 2.5e-4 of the force at the end). On top, float32
    rounding of the rigid velocities (~0.3 m/s here) leaves a spurious slip of at most
    4 eps Omega (|c| + r), integrated into the spring: 6.5e-4 of the force by the quarter turn
    (measured 2.5e-5 in all, the unloaded spring's tangential force 1e-6 of the normal one)."""
    kappa_n, kappa_t, overlap = 5.0e4, 2.0 / 7.0 * 5.0e4, 1.0e-3 * DIAMETER
    preload = 0.3 * 0.5 * kappa_n * overlap / kappa_t * np.asarray(spring_direction)
    step, normals, springs, forces = turned_pair(axis=(0.0, 0.0, 1.0), normal=(1.0, 0.0, 0.0), spring=preload,
                                                 device=device)
    angles = step * np.arange(len(normals))
    turns = rotation((0.0, 0.0, 1.0), angles)
    np.testing.assert_allclose(normals, np.einsum("kab,b->ka", turns, [1.0, 0.0, 0.0]), atol=1e-6)
    rounding_slip = 4.0 * np.finfo(np.float32).eps * PAIR_RATE * (np.hypot(*PAIR_CONTACT[:2]) + RADIUS)
    drift = kappa_t * rounding_slip * angles[-1] / PAIR_RATE / (kappa_n * overlap)  # relative to the normal force
    exact_plane = spring_direction[0] == 0.0 and 0.0 in spring_direction[1:]
    bound = drift + (0.0 if exact_plane else 2.0 * angles[-1] * step) + 1e-6
    expected_force = np.einsum("kab,b->ka", turns, forces[0])
    assert (np.linalg.norm(forces - expected_force, axis=1) / np.linalg.norm(forces[0])).max() < bound
    normal_force = -np.sum(forces * normals, axis=1)
    assert np.abs(normal_force / (kappa_n * overlap) - 1.0).max() < 1e-5
    _, normals, _, forces = turned_pair(axis=(0.0, 0.0, 1.0), normal=(1.0, 0.0, 0.0), spring=(0.0, 0.0, 0.0),
                                        device=device)
    tangential = forces - np.sum(forces * normals, axis=1)[:, None] * normals
    assert np.linalg.norm(tangential, axis=1).max() < (drift + 1e-6) * kappa_n * overlap


@pytest.mark.xfail(strict=True, reason="kernels/dem.py rotate_spring_into_plane only projects the spring onto the "
                   "new tangent plane: a pair turning about its own normal (a twist) leaves the spring fixed in the "
                   "lab instead of turning it with the pair")
def test_tangential_spring_turns_with_a_pair_twisting_about_its_normal(device):
    """The same pair turning rigidly about its own line of centres (axis = normal): the contact
    points stick, so the preloaded spring, and the tangential force, must turn with the pair, by 90
    degrees over the quarter turn. The kernel's update projects the spring onto the tangent plane,
    which a twist does not change, so the spring stays where it was: the force ends 90 degrees off.
    In the drum this is any pair whose line of centres has a component along the axis, and every
    end-plate contact, as the bed turns with the drum."""
    kappa_n, kappa_t, overlap = 5.0e4, 2.0 / 7.0 * 5.0e4, 1.0e-3 * DIAMETER
    preload = 0.3 * 0.5 * kappa_n * overlap / kappa_t * np.array([0.0, 1.0, 0.0])
    step, normals, springs, forces = turned_pair(axis=(0.0, 0.0, 1.0), normal=(0.0, 0.0, 1.0), spring=preload,
                                                 device=device)
    expected = np.einsum("kab,b->ka", rotation((0.0, 0.0, 1.0), step * np.arange(len(normals))), forces[0])
    error = np.linalg.norm(forces - expected, axis=1) / np.linalg.norm(forces[0])
    assert error.max() < 1e-3
