"""Small kernels that join the DEM, the liquid solver and the immersed boundary in one step.

The physics of each part lives in dem.py, grid.py and ibm.py; these only pass values between them
on the device, so a coupled step captures into one graph.
"""

import warp as wp

from warp_tumbler.kernels import dem, ibm
from warp_tumbler.kernels.grid import Grid

wp.set_module_options({"enable_backward": False})

Array3 = wp.array3d(dtype=wp.float32)

# parts of the per-sphere forcing record (LiquidStepper.forcing_impulse), each the impulse [N s] the
# sphere's forcing gave the grid, summed over the steps since the liquid was last reset:
FORCING_BEFORE = wp.constant(0)  # P2: the volume part driving u^n to the sphere's motion
FORCING_AFTER = wp.constant(1)  # P2's marker part (the reaction the fit takes back) plus P3's blend
FORCING_PARTS = 2


@wp.kernel
def drum_speed_to_walls(
    drum_drive: wp.array2d(dtype=float),
    step_counter: wp.array(dtype=wp.int64),
    dem_dt: float,
    # outputs
    wall_omega: wp.array(dtype=wp.float32),
):
    """Both end plates (and the cylinder's markers, which read wall_omega[0]) turn with the drum at
    the DEM clock's present time (a liquid scene is one drum: member 0)."""
    time = wp.float32(wp.float64(step_counter[0]) * wp.float64(dem_dt))
    omega = dem.drum_angular_velocity(drum_drive, 0, time)
    wall_omega[0] = omega
    wall_omega[1] = omega


@wp.kernel
def drive_drum_body(
    axis: int,
    grid: Grid,
    drum_fraction: Array3,
    wall_omega: wp.array(dtype=wp.float32),
    # in-out
    velocity: Array3,
):
    """The drum's body (everything outside the cylinder) turns rigidly with it: each face moves the
    solid share alpha_drum of the way to Omega e_z x r. Without it the liquid in the box corners lags
    the drum, and the cylinder's markers, which hold only the average across their support, make
    up for it by driving the liquid inside faster than the wall (measured: +9% rigid rotation)."""
    i, j, k = wp.tid()
    alpha = drum_fraction[i, j, k]
    if alpha > 0.0:
        h = grid.spacing
        x = grid.origin[0] + h * (float(i) + wp.where(axis == 0, 0.0, 0.5))
        y = grid.origin[1] + h * (float(j) + wp.where(axis == 1, 0.0, 0.5))
        omega = wall_omega[0]
        target = float(0.0)
        if axis == 0:
            target = -omega * y
        elif axis == 1:
            target = omega * x
        velocity[i, j, k] = velocity[i, j, k] + alpha * (target - velocity[i, j, k])


@wp.kernel
def add_fraction(extra: Array3, fraction: Array3):
    """fraction = min(fraction + extra, 1): the spheres' and the drum body's solid shares of a face."""
    i, j, k = wp.tid()
    fraction[i, j, k] = wp.min(fraction[i, j, k] + extra[i, j, k], 1.0)


@wp.kernel
def fluid_fraction(solid: Array3, fluid: Array3):
    """1 - alpha per face: the share of a face the markers drive (the straddling-cell rule)."""
    i, j, k = wp.tid()
    fluid[i, j, k] = 1.0 - solid[i, j, k]


@wp.kernel
def marker_reaction_per_body(
    marker_body: wp.array(dtype=wp.int32),
    marker_offset: wp.array(dtype=wp.vec3),
    marker_force: wp.array(dtype=wp.vec3),
    marker_weight: wp.array(dtype=wp.float32),
    delivered_fraction: wp.array(dtype=wp.vec3),
    # outputs
    body_force: wp.array(dtype=wp.vec3),
    body_torque: wp.array(dtype=wp.vec3),
):
    """Per sphere, the force [N] and torque about its centre [N m] its markers actually gave the
    liquid: F_m dV_m times, per component, the fraction of the spread that landed (the delta-weighted
    1 - alpha at the marker, with the spread's wall folding). Zero both first."""
    m = wp.tid()
    b = marker_body[m]
    f = wp.cw_mul(marker_force[m], delivered_fraction[m]) * marker_weight[m]
    wp.atomic_add(body_force, b, f)
    wp.atomic_add(body_torque, b, wp.cross(marker_offset[m], f))


@wp.kernel
def midplane_velocity(
    u: Array3,
    v: Array3,
    w: Array3,
    k_low: int,
    k_high: int,
    # outputs
    plane: wp.array3d(dtype=wp.float32),
):
    """Cell-centred velocity on the plane between cell layers k_low and k_high (equal when the plane
    runs through cell centres), as plane[j, i, component]: rows along +y, columns along +x."""
    j, i = wp.tid()
    ux = 0.25 * (u[i, j, k_low] + u[i + 1, j, k_low] + u[i, j, k_high] + u[i + 1, j, k_high])
    uy = 0.25 * (v[i, j, k_low] + v[i, j + 1, k_low] + v[i, j, k_high] + v[i, j + 1, k_high])
    uz = 0.5 * (w[i, j, k_low + 1] + w[i, j, k_high])
    plane[j, i, 0] = ux
    plane[j, i, 1] = uy
    plane[j, i, 2] = uz


@wp.kernel
def sphere_motion_after_fit(
    prescribed: wp.array(dtype=wp.int32),
    prescribed_velocity: wp.array(dtype=wp.vec3),
    prescribed_angular_velocity: wp.array(dtype=wp.vec3),
    fitted_velocity: wp.array(dtype=wp.vec3),
    fitted_angular_velocity: wp.array(dtype=wp.vec3),
    forced_mass_share: wp.array(dtype=float),
    forced_inertia_share: wp.array(dtype=float),
    buoyant_gravity_step: wp.vec3,
    # in-out: the velocity the liquid was forced to in P2, then the sphere's new motion
    velocity: wp.array(dtype=wp.vec3),
    angular_velocity: wp.array(dtype=wp.vec3),
):
    """P3: a free sphere takes the rigid fit of the momentum inside it; a prescribed (kinematic)
    sphere keeps its given motion, and the blend that follows holds its interior to it.

    With body retraction the forced body is a ball of radius r - delta: its mass and inertia are
    the shares f_m = ((r - delta)/r)^3 and f_I = f_m (r - delta)^2/r^2 of the sphere's. The fit
    changed that body's momentum by the liquid's impulse on it, so the whole sphere's velocity
    changes by f_m of the fitted change, plus the buoyant weight the liquid shell between r - delta
    and r does not carry, (1 - f_m)(1 - rho_f/rho_p) g dt. f_m = 1 (no retraction) takes the fit as
    it is."""
    s = wp.tid()
    if prescribed[s] != 0:
        velocity[s] = prescribed_velocity[s]
        angular_velocity[s] = prescribed_angular_velocity[s]
        return
    f_m = forced_mass_share[s]
    if f_m < 1.0:
        velocity[s] = velocity[s] + f_m * (fitted_velocity[s] - velocity[s]) + (1.0 - f_m) * buoyant_gravity_step
        angular_velocity[s] = angular_velocity[s] + forced_inertia_share[s] * (
            fitted_angular_velocity[s] - angular_velocity[s])
    else:
        velocity[s] = fitted_velocity[s]
        angular_velocity[s] = fitted_angular_velocity[s]


@wp.kernel
def add_forcing_impulse(
    part: int,
    moments: wp.array2d(dtype=wp.vec3d),
    velocity: wp.array(dtype=wp.vec3),
    angular_velocity: wp.array(dtype=wp.vec3),
    # in-out
    impulse: wp.array2d(dtype=wp.vec3d),
    angular_impulse: wp.array2d(dtype=wp.vec3d),
):
    """What a volume-forcing pass to the rigid motion (U, Omega) gives the grid inside sphere s, from
    its moment record (ibm.MOM_*, weights w of the pass): the impulse sum_faces w (U_a + Omega . c - u)
    = m_a U_a + B_a . Omega - P_a per component [N s] and the angular impulse about the centre
    sum_a B_a U_a + M Omega - L [N m s]; added to slot ``part``. After the fit has taken the markers'
    reaction out of P and L (P3) this counts the markers' push too."""
    s = wp.tid()
    m = moments[s, ibm.MOM_MASS]
    u = wp.vec3d(velocity[s])
    omega = wp.vec3d(angular_velocity[s])
    # columns B_a, so (B^T Omega)_a = B_a . Omega
    b = wp.matrix_from_cols(moments[s, ibm.MOM_COUPLING_X], moments[s, ibm.MOM_COUPLING_Y], moments[s, ibm.MOM_COUPLING_Z])
    diag = moments[s, ibm.MOM_INERTIA_DIAG]
    off = moments[s, ibm.MOM_INERTIA_OFF]
    inertia = wp.mat33d(diag[0], off[0], off[1], off[0], diag[1], off[2], off[1], off[2], diag[2])
    linear = wp.cw_mul(m, u) + wp.transpose(b) * omega - moments[s, ibm.MOM_LINEAR]
    angular = b * u + inertia * omega - moments[s, ibm.MOM_ANGULAR]
    impulse[s, part] = impulse[s, part] + linear
    angular_impulse[s, part] = angular_impulse[s, part] + angular


@wp.kernel
def sphere_motion_direct_forcing(
    prescribed: wp.array(dtype=wp.int32),
    prescribed_velocity: wp.array(dtype=wp.vec3),
    prescribed_angular_velocity: wp.array(dtype=wp.vec3),
    moments: wp.array2d(dtype=wp.vec3d),
    marker_force: wp.array(dtype=wp.vec3),
    marker_torque: wp.array(dtype=wp.vec3),
    inv_mass: wp.array(dtype=float),
    inv_inertia: wp.array(dtype=float),
    dt: float,
    buoyant_gravity_step: wp.vec3,
    record_forcing: int,
    # in-out
    inner_momentum: wp.array2d(dtype=wp.vec3d),
    velocity: wp.array(dtype=wp.vec3),
    angular_velocity: wp.array(dtype=wp.vec3),
    forcing_impulse: wp.array2d(dtype=wp.vec3d),
    forcing_angular_impulse: wp.array2d(dtype=wp.vec3d),
):
    """P3 with direct forcing: each free sphere's Newton-Euler step (Kempe & Froehlich 2012, eqs.
    14-15; Breugem 2012). The liquid's impulse on the sphere is what its markers took from it plus
    the change of the liquid's momentum inside the sphere,
        m dU = -dt sum_m F_m dV_m + (P_in^{n+1} - P_in^n) + (m - rho_f V) g dt,
        I dW = -dt sum_m r_m x F_m dV_m + (L_in^{n+1} - L_in^n),
    on top of the velocity after the contacts (P1). P_in, L_in: the alpha-weighted momentum and
    angular momentum of the liquid inside (moments, slots ibm.MOM_LINEAR / MOM_ANGULAR, this step);
    inner_momentum[s] holds the previous step's and takes this one's. Counting the inside liquid is
    what keeps light spheres (rho_p/rho_f down to ~0.3) stable where Uhlmann's rigid-body
    approximation (P_in = rho_f V U) fails below ~1.2. A prescribed sphere keeps its motion.
    record_forcing: add the impulse the forcing gave the grid (markers: slot FORCING_AFTER; the
    inside liquid's change, taken back by the sphere: FORCING_BEFORE), so minus their sum is the
    liquid's impulse on the sphere."""
    s = wp.tid()
    linear = moments[s, ibm.MOM_LINEAR]
    angular = moments[s, ibm.MOM_ANGULAR]
    d_linear = linear - inner_momentum[s, 0]
    d_angular = angular - inner_momentum[s, 1]
    inner_momentum[s, 0] = linear
    inner_momentum[s, 1] = angular
    dt64 = wp.float64(dt)
    impulse = d_linear - dt64 * wp.vec3d(marker_force[s])
    angular_impulse = d_angular - dt64 * wp.vec3d(marker_torque[s])
    if record_forcing != 0:
        forcing_impulse[s, FORCING_AFTER] = forcing_impulse[s, FORCING_AFTER] + dt64 * wp.vec3d(marker_force[s])
        forcing_angular_impulse[s, FORCING_AFTER] = forcing_angular_impulse[s, FORCING_AFTER] + dt64 * wp.vec3d(marker_torque[s])
        forcing_impulse[s, FORCING_BEFORE] = forcing_impulse[s, FORCING_BEFORE] - d_linear
        forcing_angular_impulse[s, FORCING_BEFORE] = forcing_angular_impulse[s, FORCING_BEFORE] - d_angular
    if prescribed[s] != 0:
        velocity[s] = prescribed_velocity[s]
        angular_velocity[s] = prescribed_angular_velocity[s]
        return
    velocity[s] = velocity[s] + inv_mass[s] * wp.vec3(impulse) + buoyant_gravity_step
    angular_velocity[s] = angular_velocity[s] + inv_inertia[s] * wp.vec3(angular_impulse)
