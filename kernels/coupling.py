"""Small kernels that join the DEM, the liquid solver and the immersed boundary in one step.

The physics of each part lives in dem.py, grid.py and ibm.py; these only pass values between them
on the device, so a coupled step captures into one graph.
"""

import warp as wp

from warp_tumbler.kernels import dem
from warp_tumbler.kernels.grid import Grid

wp.set_module_options({"enable_backward": False})

Array3 = wp.array3d(dtype=wp.float32)


@wp.kernel
def drum_speed_to_walls(
    drum_drive: wp.array(dtype=float),
    step_counter: wp.array(dtype=wp.int64),
    dem_dt: float,
    # outputs
    wall_omega: wp.array(dtype=wp.float32),
):
    """Both end plates (and the cylinder's markers, which read wall_omega[0]) turn with the drum at
    the DEM clock's present time."""
    time = wp.float32(wp.float64(step_counter[0]) * wp.float64(dem_dt))
    omega = dem.drum_angular_velocity(drum_drive, time)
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
