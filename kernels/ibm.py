"""Particle-liquid coupling on the MAC grid: solid volume fraction, regularised delta kernels,
marker interpolation and spreading, volume forcing and the rigid-motion fit (docs/METHOD.md section 4).

The grid convention is the one of grid.py (read it first). Here a *location* names one of the four
staggered families a field can live on: 0, 1, 2 = the x-, y-, z-faces (u, v, w and their momentum
control volumes), ``CELLS`` = 3 the pressure cells. Entry q of location ``loc`` is centred at
``origin + h (q + stagger(loc))`` and owns the cube of edge h around that point (its control
volume); stagger is 1/2 on every axis except a face family's own axis (0).

Sphere-centred kernels are launched over (sphere, local cell): each sphere owns a box of
``box_width``^3 entries around it (sized on the host from the largest radius, see
``box_width_for``) and touches nothing else. Contributions of several spheres add with atomics.
Positions of spheres and markers are float64 (wp.vec3d); every offset to a grid point is formed in
float64 and then cast, so float32 keeps ~1e-8 m resolution anywhere in the drum.

The delta kernels (Roma et al. 1999, Peskin 2002), their wall treatment (ghost faces mirrored into
the box, spreading the exact adjoint of interpolation) and the tests of both: docs/COUPLING.md,
"Delta kernels, interpolation, spreading".
"""

import warp as wp

from .grid import Grid, face_value, is_wall_face, unit, wall_tangential_velocity

wp.set_module_options({"enable_backward": False})

Array3 = wp.array3d(dtype=wp.float32)

DELTA_ROMA3 = wp.constant(0)
DELTA_PESKIN4 = wp.constant(1)

FRACTION_CORNER = wp.constant(0)  # Kempe & Froehlich 2012 level-set corner formula
FRACTION_SUBSAMPLE = wp.constant(1)  # n^3 sub-cell samples of a linearly smoothed indicator

CELLS = wp.constant(3)  # location code of the pressure cells (0, 1, 2 are the face families)

HALF_DIAGONAL = wp.constant(0.8660254)  # sqrt(3)/2: centre-to-corner distance of a unit cube

# slots of the per-sphere moment record (vec3 each) filled by accumulate_rigid_moments; with
# w = (alpha_s / divisor) rho_face h^3 on every face of component a inside the sphere's box and c = r x e_a:
MOM_MASS = wp.constant(0)  # (m_x, m_y, m_z), m_a = sum w over the a-faces [kg]
MOM_COUPLING_X = wp.constant(1)  # B_a = sum over a-faces of w c [kg m], for a = x, y, z
MOM_COUPLING_Y = wp.constant(2)
MOM_COUPLING_Z = wp.constant(3)
MOM_LINEAR = wp.constant(4)  # P_a = sum over a-faces of w u [kg m/s]
MOM_ANGULAR = wp.constant(5)  # L = sum w u c = sum w r x (u e_a) [kg m^2/s]
MOM_INERTIA_DIAG = wp.constant(6)  # diagonal of M = sum w c c^T [kg m^2]
MOM_INERTIA_OFF = wp.constant(7)  # (M_xy, M_xz, M_yz)
MOMENT_SLOTS = 8


# --- locations -----------------------------------------------------------------------------


@wp.func
def stagger(location: int) -> wp.vec3:
    """Offset [cells] of entry (0, 0, 0) of ``location`` from the grid origin."""
    s = wp.vec3(0.5, 0.5, 0.5)
    if location < 3:
        s[location] = 0.0
    return s


@wp.func
def location_shape(n: wp.vec3i, location: int) -> wp.vec3i:
    """Array shape of ``location`` (one more entry along a face family's own axis)."""
    if location < 3:
        return n + unit(location)
    return n


@wp.func
def in_array(shape: wp.vec3i, q: wp.vec3i) -> bool:
    return q[0] >= 0 and q[1] >= 0 and q[2] >= 0 and q[0] < shape[0] and q[1] < shape[1] and q[2] < shape[2]


@wp.func
def offset_to(grid: Grid, location: int, q: wp.vec3i, x: wp.vec3d) -> wp.vec3:
    """Entry q's centre minus the point x [m], formed in float64, returned as float32."""
    s = stagger(location)
    h = wp.float64(grid.spacing)
    o = grid.origin
    c = wp.vec3d(
        wp.float64(o[0]) + h * (wp.float64(q[0]) + wp.float64(s[0])),
        wp.float64(o[1]) + h * (wp.float64(q[1]) + wp.float64(s[1])),
        wp.float64(o[2]) + h * (wp.float64(q[2]) + wp.float64(s[2])),
    )
    d = c - x
    return wp.vec3(wp.float32(d[0]), wp.float32(d[1]), wp.float32(d[2]))


@wp.func
def index_coordinate(grid: Grid, location: int, x: wp.vec3d) -> wp.vec3d:
    """x in index units of ``location`` (entry q sits at index coordinate q), float64."""
    s = stagger(location)
    h = wp.float64(grid.spacing)
    o = grid.origin
    return wp.vec3d(
        (x[0] - wp.float64(o[0])) / h - wp.float64(s[0]),
        (x[1] - wp.float64(o[1])) / h - wp.float64(s[1]),
        (x[2] - wp.float64(o[2])) / h - wp.float64(s[2]),
    )


@wp.func
def box_entry(grid: Grid, location: int, centre: wp.vec3d, reach: float, box_width: int, local: int) -> wp.vec3i:
    """Entry ``local`` (flattened, k fastest) of the box of ``box_width``^3 entries whose control
    volumes may meet the ball of radius ``reach`` [m] around ``centre``: along each axis the first
    entry is the lowest q with q > t - reach/h - 1/2 (t = centre in index units)."""
    t = index_coordinate(grid, location, centre)
    lo = wp.float64(reach / grid.spacing) + wp.float64(0.5)
    first = wp.vec3i(int(wp.floor(t[0] - lo)) + 1, int(wp.floor(t[1] - lo)) + 1, int(wp.floor(t[2] - lo)) + 1)
    return first + wp.vec3i(local // (box_width * box_width), (local // box_width) % box_width, local % box_width)


# --- solid volume fraction of one cube -----------------------------------------------------


@wp.func
def corner_fraction(d: wp.vec3, radius: float, h: float) -> float:
    """Kempe & Froehlich (2012): alpha = sum(-phi_c H(-phi_c)) / sum|phi_c| over the 8 corners,
    phi = signed distance to the sphere surface; d = cube centre - sphere centre [m]."""
    inside = float(0.0)
    total = float(0.0)
    for c in range(8):
        corner = d + 0.5 * h * wp.vec3(float(2 * (c // 4) - 1), float(2 * ((c // 2) % 2) - 1), float(2 * (c % 2) - 1))
        phi = wp.length(corner) - radius
        inside += wp.max(-phi, 0.0)
        total += wp.abs(phi)
    return inside / total


@wp.func
def subsample_fraction(d: wp.vec3, radius: float, h: float, samples: int) -> float:
    """Mean over samples^3 sub-cell centres of the indicator clamp(1/2 - phi/s, 0, 1), s = h/samples:
    the Heaviside smoothed over one sub-cell, so alpha is continuous in the sphere position (a
    sharp count jumps by 1/samples^3 whenever a sample crosses the surface) and exact for a plane
    normal to an axis."""
    s = h / float(samples)
    start = -0.5 * h + 0.5 * s
    acc = float(0.0)
    for a in range(samples):
        for b in range(samples):
            for c in range(samples):
                p = d + wp.vec3(start + s * float(a), start + s * float(b), start + s * float(c))
                acc += wp.clamp(0.5 - (wp.length(p) - radius) / s, 0.0, 1.0)
    return acc / float(samples * samples * samples)


@wp.func
def smoothing_half_width(method: int, samples: int, h: float) -> float:
    """How far past the sphere surface a point's indicator can still be nonzero [m]."""
    if method == FRACTION_SUBSAMPLE:
        return 0.5 * h / float(samples)
    return 0.0


@wp.func
def cube_fraction(method: int, samples: int, d: wp.vec3, radius: float, h: float) -> float:
    """Solid fraction of the cube of edge h centred at d from the sphere centre. Cubes wholly inside
    or outside are decided without sampling (the same answer the formula would give)."""
    dist = wp.length(d)
    margin = smoothing_half_width(method, samples, h)
    if dist - HALF_DIAGONAL * h >= radius + margin:
        return 0.0
    if dist + HALF_DIAGONAL * h <= radius - margin:
        return 1.0
    if method == FRACTION_SUBSAMPLE:
        return subsample_fraction(d, radius, h, samples)
    return corner_fraction(d, radius, h)


@wp.struct
class FractionRule:
    """How alpha of one cube is computed (the same rule in every kernel that needs alpha)."""

    method: int  # FRACTION_CORNER or FRACTION_SUBSAMPLE
    samples: int  # sub-samples per axis (FRACTION_SUBSAMPLE)
    box_width: int  # entries per axis of each sphere's local box


@wp.func
def sphere_entry_fraction(grid: Grid, rule: FractionRule, location: int, centre: wp.vec3d, radius: float, local: int):
    """(entry q, its offset from the sphere centre [m], this sphere's alpha there) for entry
    ``local`` of the sphere's box; alpha = 0 for entries outside the array."""
    reach = radius + smoothing_half_width(rule.method, rule.samples, grid.spacing)
    q = box_entry(grid, location, centre, reach, rule.box_width, local)
    d = offset_to(grid, location, q, centre)
    alpha = float(0.0)
    if in_array(location_shape(grid.shape, location), q):
        alpha = cube_fraction(rule.method, rule.samples, d, radius, grid.spacing)
    return q, d, alpha


# --- near-contact exclusion (the forcing a sub-grid lubrication model replaces) ------------


@wp.struct
class NearSurfaceRule:
    """Which sphere forcing is left out near another surface. Below a gap of ~2h the grid cannot
    resolve the film, and a sphere's markers (and the volume force on its cut faces) hold the liquid
    in the gap at the sphere's velocity, so it cannot drain: the approach is over-damped. The cure
    of Kempe & Froehlich (2012) and Biegert et al. (2017), as docs/VALIDATION.md reads them: switch
    that forcing off within the lubrication cutoff of a wall or a partner sphere (the lubrication
    force is then the only squeeze resistance there) and leave the liquid's force out while the
    surfaces touch. gap = 0 switches the exclusion off."""

    gap: float  # exclude forcing points closer than this to another surface [m]; 0: off
    volume: int  # nonzero: also the volume force (and the rigid fit's weight) of cut faces
    drum_radius: float  # the cylinder, axis z through x = y = 0 [m]
    drum_width: float  # the end plates z = 0 and z = W [m]
    sphere_position: wp.array(dtype=wp.vec3d)  # the spheres (partners) [m]
    sphere_radius: wp.array(dtype=wp.float32)
    neighbour_partner: wp.array2d(dtype=wp.int32)  # the DEM's Verlet list, (K, N): partners of sphere i
    neighbour_count: wp.array(dtype=wp.int32)


@wp.func
def clearance_to_surfaces(near: NearSurfaceRule, body: int, x: wp.vec3d) -> float:
    """Distance [m] from x to the nearest drum wall (either end plate or the cylinder) or to the surface
    of a sphere listed as a neighbour of sphere ``body`` (the DEM's list holds every pair within the
    lubrication cutoff when lubrication is on, and at least the touching ones otherwise)."""
    radial = wp.sqrt(x[0] * x[0] + x[1] * x[1])
    c = wp.min(wp.min(x[2], wp.float64(near.drum_width) - x[2]), wp.float64(near.drum_radius) - radial)
    for k in range(near.neighbour_count[body]):
        j = near.neighbour_partner[k, body]
        c = wp.min(c, wp.length(x - near.sphere_position[j]) - wp.float64(near.sphere_radius[j]))
    return wp.float32(c)


@wp.func
def forcing_fraction(near: NearSurfaceRule, centre: wp.vec3d, sphere: int, d: wp.vec3, alpha: float) -> float:
    """alpha_s as the volume force and the rigid fit weight entry d (offset from the sphere centre):
    0 for a cut entry (0 < alpha < 1) closer than near.gap to another surface, when the exclusion
    covers the volume part; alpha otherwise (the solid fraction field itself is never changed)."""
    if near.gap <= 0.0 or near.volume == 0 or alpha >= 1.0 or alpha <= 0.0:
        return alpha
    x = centre + wp.vec3d(wp.float64(d[0]), wp.float64(d[1]), wp.float64(d[2]))
    if clearance_to_surfaces(near, sphere, x) < near.gap:
        return 0.0
    return alpha


@wp.kernel
def exclude_near_surface_markers(
    near: NearSurfaceRule,
    marker_body: wp.array(dtype=wp.int32),
    marker_position: wp.array(dtype=wp.vec3d),
    # in-out
    marker_force: wp.array(dtype=wp.vec3),
):
    """F_m = 0 for sphere markers closer than near.gap to a wall or a partner sphere (launch after
    marker_force_density): they spread nothing and the sphere takes back no reaction for them."""
    m = wp.tid()
    if near.gap > 0.0 and clearance_to_surfaces(near, marker_body[m], marker_position[m]) < near.gap:
        marker_force[m] = wp.vec3()


@wp.kernel
def keep_motion_in_contact(
    near: NearSurfaceRule,
    prescribed: wp.array(dtype=wp.int32),
    buoyant_gravity_step: wp.vec3,
    velocity_after_contacts: wp.array(dtype=wp.vec3),
    angular_velocity_after_contacts: wp.array(dtype=wp.vec3),
    # in-out
    velocity: wp.array(dtype=wp.vec3),
    angular_velocity: wp.array(dtype=wp.vec3),
):
    """P3 for a free sphere touching a wall or another sphere (gap < 0 at the end of the DEM
    substeps): the liquid's force is left out, so it keeps the motion its contacts gave it plus its
    buoyant weight over the step, (1 - rho_f/rho_p) g dt; the rigid fit is discarded. Others keep
    the fit."""
    s = wp.tid()
    if prescribed[s] != 0:
        return
    centre = near.sphere_position[s]
    if clearance_to_surfaces(near, s, centre) - near.sphere_radius[s] < 0.0:
        velocity[s] = velocity_after_contacts[s] + buoyant_gravity_step
        angular_velocity[s] = angular_velocity_after_contacts[s]


@wp.kernel
def accumulate_solid_fraction(
    location: int,
    grid: Grid,
    rule: FractionRule,
    sphere_position: wp.array(dtype=wp.vec3d),
    sphere_radius: wp.array(dtype=wp.float32),
    # outputs
    fraction: Array3,
):
    """fraction += alpha of sphere s in each entry of its box (launch dim: spheres x box_width^3;
    zero ``fraction`` before, clamp after)."""
    s, local = wp.tid()
    q, d, alpha = sphere_entry_fraction(grid, rule, location, sphere_position[s], sphere_radius[s], local)
    if alpha > 0.0:
        wp.atomic_add(fraction, q[0], q[1], q[2], alpha)


@wp.kernel
def clamp_fraction(keep_divisor: int, fraction: Array3, divisor: Array3):
    """alpha = min(sum_s alpha_s, 1): overlapping spheres (contacts) must not make an entry more
    than solid. With ``keep_divisor`` also divisor = max(sum_s alpha_s, 1), by which the volume
    force and the rigid fit divide each sphere's alpha_s so the weights of an entry never add to
    more than 1 (in a contact lens each sphere gets its share)."""
    i, j, k = wp.tid()
    total = fraction[i, j, k]
    fraction[i, j, k] = wp.min(total, 1.0)
    if keep_divisor != 0:
        divisor[i, j, k] = wp.max(total, 1.0)


@wp.kernel
def mixture_fields(
    fraction: Array3,
    fluid_density: float,
    particle_density: float,
    fluid_viscosity: float,
    particle_viscosity: float,
    # outputs
    density: Array3,
    viscosity: Array3,
):
    """Particle-indicator fields per cell: rho = rho_f + alpha (rho_p - rho_f), mu likewise."""
    i, j, k = wp.tid()
    a = fraction[i, j, k]
    density[i, j, k] = fluid_density + a * (particle_density - fluid_density)
    viscosity[i, j, k] = fluid_viscosity + a * (particle_viscosity - fluid_viscosity)


# --- volume forcing and the rigid-motion fit -----------------------------------------------


@wp.func
def face_density(density: Array3, n: wp.vec3i, axis: int, q: wp.vec3i) -> float:
    """rho on face q of ``axis``: the mean of its two cells, as the momentum kernel of grid.py uses."""
    lo = q - unit(axis)
    a = density[wp.clamp(lo[0], 0, n[0] - 1), wp.clamp(lo[1], 0, n[1] - 1), wp.clamp(lo[2], 0, n[2] - 1)]
    b = density[wp.clamp(q[0], 0, n[0] - 1), wp.clamp(q[1], 0, n[1] - 1), wp.clamp(q[2], 0, n[2] - 1)]
    return 0.5 * (a + b)


def make_add_volume_force(component: int):
    """add_volume_force for the velocity component ``component``, the axis a compile-time constant (grid.py, PER_AXIS)."""

    @wp.kernel(name=f"add_volume_force_{component}")
    def add_volume_force(
        grid: Grid,
        rule: FractionRule,
        dt: float,
        sphere_position: wp.array(dtype=wp.vec3d),
        sphere_radius: wp.array(dtype=wp.float32),
        sphere_velocity: wp.array(dtype=wp.vec3),
        sphere_angular_velocity: wp.array(dtype=wp.vec3),
        density: Array3,
        divisor: Array3,
        velocity: Array3,
        near: NearSurfaceRule,
        # outputs
        force: Array3,
    ):
        """force += a_s rho_face (u_p - u)/dt on the ``axis``-faces of sphere s's box, with
        a_s = alpha_s / divisor (= alpha_s unless spheres overlap there) and u_p = U_s + Omega_s x r
        at the face [N/m^3]; applied as u += dt force / rho_face it moves each face the fraction a_s
        of the way to the rigid motion. Wall faces are skipped (fixed at 0), and cut faces near another
        surface when ``near`` says so (forcing_fraction)."""
        axis = wp.static(component)  # a compile-time constant: the branches on it fold away
        s, local = wp.tid()
        q, d, alpha = sphere_entry_fraction(grid, rule, axis, sphere_position[s], sphere_radius[s], local)
        alpha = forcing_fraction(near, sphere_position[s], s, d, alpha)
        if alpha <= 0.0 or is_wall_face(grid.shape, axis, q):
            return
        alpha = alpha / divisor[q[0], q[1], q[2]]
        target = sphere_velocity[s] + wp.cross(sphere_angular_velocity[s], d)
        rho = face_density(density, grid.shape, axis, q)
        wp.atomic_add(force, q[0], q[1], q[2], alpha * rho * (target[axis] - velocity[q[0], q[1], q[2]]) / dt)

    return add_volume_force


add_volume_force = tuple(make_add_volume_force(component) for component in range(3))
"""One kernel per velocity component (make_add_volume_force); launch add_volume_force[axis]."""


def make_apply_face_force(component: int):
    """apply_face_force for the velocity component ``component``, the axis a compile-time constant (grid.py, PER_AXIS)."""

    @wp.kernel(name=f"apply_face_force_{component}")
    def apply_face_force(n: wp.vec3i, dt: float, density: Array3, force: Array3, velocity: Array3):
        """u += dt force / rho_face on the interior ``axis``-faces (wall faces stay 0): how the
        forcing densities above are meant to act on u~ (the momentum kernel's rho^{n+1} u~ += dt f)."""
        axis = wp.static(component)  # a compile-time constant: the branches on it fold away
        i, j, k = wp.tid()
        q = wp.vec3i(i, j, k)
        if is_wall_face(n, axis, q):
            return
        velocity[i, j, k] = velocity[i, j, k] + dt * force[i, j, k] / face_density(density, n, axis, q)

    return apply_face_force


apply_face_force = tuple(make_apply_face_force(component) for component in range(3))
"""One kernel per velocity component (make_apply_face_force); launch apply_face_force[axis]."""


@wp.func
def as_vec3d(v: wp.vec3) -> wp.vec3d:
    return wp.vec3d(wp.float64(v[0]), wp.float64(v[1]), wp.float64(v[2]))


@wp.func
def block_sum(v: wp.vec3) -> wp.vec3d:
    """Sum over the block's threads, in float64 (each thread's term is float32)."""
    return wp.tile_sum(wp.tile(as_vec3d(v), preserve_type=True))[0]


@wp.kernel
def accumulate_rigid_moments(
    grid: Grid,
    rule: FractionRule,
    sphere_position: wp.array(dtype=wp.vec3d),
    sphere_radius: wp.array(dtype=wp.float32),
    density: Array3,
    divisor_x: Array3,
    divisor_y: Array3,
    divisor_z: Array3,
    u: Array3,
    v: Array3,
    w: Array3,
    near: NearSurfaceRule,
    # outputs
    moments: wp.array2d(dtype=wp.vec3d),
):
    """Per sphere, the alpha-weighted moments of the fluid inside it (slots MOM_*, alpha_s divided
    by the overlap divisor as in add_volume_force), over all three face families, accumulated in
    float64 (the fit below takes differences of them). Launched
    tiled: (sphere, chunk) blocks of block_dim entries, reduced in the block so each block issues
    one atomic per slot (the box has ~10^3 entries per sphere)."""
    s, chunk, lane = wp.tid()
    local = chunk * wp.block_dim() + lane
    h3 = grid.spacing * grid.spacing * grid.spacing
    mass = wp.vec3()
    coupling_x = wp.vec3()
    coupling_y = wp.vec3()
    coupling_z = wp.vec3()
    linear = wp.vec3()
    angular = wp.vec3()
    inertia_diag = wp.vec3()
    inertia_off = wp.vec3()
    if local < rule.box_width * rule.box_width * rule.box_width:
        for axis in range(3):
            q, d, alpha = sphere_entry_fraction(grid, rule, axis, sphere_position[s], sphere_radius[s], local)
            # the same weights as add_volume_force, so the blend to the fit still conserves momentum
            alpha = forcing_fraction(near, sphere_position[s], s, d, alpha)
            if alpha > 0.0:
                alpha = alpha / face_value(divisor_x, divisor_y, divisor_z, axis, q)
                weight = alpha * face_density(density, grid.shape, axis, q) * h3
                value = face_value(u, v, w, axis, q)
                e = unit(axis)
                # a rotation Omega about the centre moves this face at Omega . c
                c = wp.cross(d, wp.vec3(float(e[0]), float(e[1]), float(e[2])))
                mass[axis] = weight
                if axis == 0:
                    coupling_x = weight * c
                elif axis == 1:
                    coupling_y = weight * c
                else:
                    coupling_z = weight * c
                linear[axis] = weight * value
                angular += (weight * value) * c
                inertia_diag += weight * wp.cw_mul(c, c)
                inertia_off += weight * wp.vec3(c[0] * c[1], c[0] * c[2], c[1] * c[2])
    mass_sum = block_sum(mass)
    coupling_x_sum = block_sum(coupling_x)
    coupling_y_sum = block_sum(coupling_y)
    coupling_z_sum = block_sum(coupling_z)
    linear_sum = block_sum(linear)
    angular_sum = block_sum(angular)
    inertia_diag_sum = block_sum(inertia_diag)
    inertia_off_sum = block_sum(inertia_off)
    if lane == 0:
        wp.atomic_add(moments, s, MOM_MASS, mass_sum)
        wp.atomic_add(moments, s, MOM_COUPLING_X, coupling_x_sum)
        wp.atomic_add(moments, s, MOM_COUPLING_Y, coupling_y_sum)
        wp.atomic_add(moments, s, MOM_COUPLING_Z, coupling_z_sum)
        wp.atomic_add(moments, s, MOM_LINEAR, linear_sum)
        wp.atomic_add(moments, s, MOM_ANGULAR, angular_sum)
        wp.atomic_add(moments, s, MOM_INERTIA_DIAG, inertia_diag_sum)
        wp.atomic_add(moments, s, MOM_INERTIA_OFF, inertia_off_sum)


@wp.kernel
def rigid_motion_from_moments(
    moments: wp.array2d(dtype=wp.vec3d),
    # outputs
    velocity: wp.array(dtype=wp.vec3),
    angular_velocity: wp.array(dtype=wp.vec3),
):
    """(U, Omega) of sphere s: the rigid motion whose alpha rho-weighted momentum and angular
    momentum on the faces equal the fluid's (the weighted least-squares rigid fit). Normal
    equations  m_a U_a + B_a . Omega = P_a,  sum_a B_a U_a + M Omega = L, solved in float64 by
    the Schur complement on Omega. Exact for a rigid field; blending u += alpha (u_rigid - u) then
    conserves the weighted momentum and angular momentum to round-off."""
    s = wp.tid()
    m = moments[s, MOM_MASS]
    if m[0] <= wp.float64(0.0) or m[1] <= wp.float64(0.0) or m[2] <= wp.float64(0.0):
        velocity[s] = wp.vec3()
        angular_velocity[s] = wp.vec3()
        return
    # B has the coupling vectors B_a as columns, so (B^T Omega)_a = B_a . Omega
    b = wp.matrix_from_cols(moments[s, MOM_COUPLING_X], moments[s, MOM_COUPLING_Y], moments[s, MOM_COUPLING_Z])
    diag = moments[s, MOM_INERTIA_DIAG]
    off = moments[s, MOM_INERTIA_OFF]
    inertia = wp.mat33d(diag[0], off[0], off[1], off[0], diag[1], off[2], off[1], off[2], diag[2])
    one = wp.float64(1.0)
    inv_m = wp.diag(wp.vec3d(one / m[0], one / m[1], one / m[2]))
    p = moments[s, MOM_LINEAR]
    schur = inertia - b * inv_m * wp.transpose(b)
    omega = wp.inverse(schur) * (moments[s, MOM_ANGULAR] - b * (inv_m * p))
    vel = inv_m * (p - wp.transpose(b) * omega)
    velocity[s] = wp.vec3(wp.float32(vel[0]), wp.float32(vel[1]), wp.float32(vel[2]))
    angular_velocity[s] = wp.vec3(wp.float32(omega[0]), wp.float32(omega[1]), wp.float32(omega[2]))


@wp.kernel
def add_reaction_to_moments(
    body_force: wp.array(dtype=wp.vec3),
    body_torque: wp.array(dtype=wp.vec3),
    dt: float,
    # in-out
    moments: wp.array2d(dtype=wp.vec3d),
):
    """The sphere takes back what its markers gave the liquid (Newton's third law): its momentum and
    angular momentum lose dt F and dt T before the rigid fit, so liquid plus spheres conserve both."""
    s = wp.tid()
    dt64 = wp.float64(dt)
    moments[s, MOM_LINEAR] = moments[s, MOM_LINEAR] - dt64 * wp.vec3d(body_force[s])
    moments[s, MOM_ANGULAR] = moments[s, MOM_ANGULAR] - dt64 * wp.vec3d(body_torque[s])


# --- markers: frames, delta kernels, interpolation, spreading -------------------------------


@wp.kernel
def update_markers(
    marker_body: wp.array(dtype=wp.int32),
    marker_offset: wp.array(dtype=wp.vec3),
    body_position: wp.array(dtype=wp.vec3d),
    body_velocity: wp.array(dtype=wp.vec3),
    body_angular_velocity: wp.array(dtype=wp.vec3),
    # outputs
    marker_position: wp.array(dtype=wp.vec3d),
    marker_target: wp.array(dtype=wp.vec3),
):
    """Marker m of body b: X_m = X_b + offset_m (the frame translates with the body, no rotation
    needed for spheres), target U_b + Omega_b x offset_m [m/s]."""
    m = wp.tid()
    b = marker_body[m]
    r = marker_offset[m]
    marker_position[m] = body_position[b] + wp.vec3d(wp.float64(r[0]), wp.float64(r[1]), wp.float64(r[2]))
    marker_target[m] = body_velocity[b] + wp.cross(body_angular_velocity[b], r)


@wp.kernel
def set_axial_spin(wall_omega: wp.array(dtype=wp.float32), index: int, angular_velocity: wp.array(dtype=wp.vec3)):
    """One thread: the drum frame turns at Omega e_z with Omega = wall_omega[index] (the end plates'
    device array, so a captured graph sees spin-up)."""
    angular_velocity[0] = wp.vec3(0.0, 0.0, wall_omega[index])


@wp.func
def delta_roma3(r: float) -> float:
    a = wp.abs(r)
    if a <= 0.5:
        return (1.0 + wp.sqrt(1.0 - 3.0 * a * a)) / 3.0
    if a <= 1.5:
        b = 1.0 - a
        return (5.0 - 3.0 * a - wp.sqrt(wp.max(1.0 - 3.0 * b * b, 0.0))) / 6.0
    return 0.0


@wp.func
def delta_peskin4(r: float) -> float:
    a = wp.abs(r)
    if a <= 1.0:
        return (3.0 - 2.0 * a + wp.sqrt(1.0 + 4.0 * a - 4.0 * a * a)) / 8.0
    if a <= 2.0:
        return (5.0 - 2.0 * a - wp.sqrt(wp.max(-7.0 + 12.0 * a - 4.0 * a * a, 0.0))) / 8.0
    return 0.0


@wp.func
def delta_1d(kind: int, r: float) -> float:
    """phi(r) of the chosen kernel, r in grid spacings."""
    if kind == DELTA_PESKIN4:
        return delta_peskin4(r)
    return delta_roma3(r)


@wp.func
def delta_width(kind: int) -> int:
    """Grid points per axis in the support."""
    if kind == DELTA_PESKIN4:
        return 4
    return 3


@wp.func
def delta_stencil(kind: int, t: wp.float64):
    """First support index along one axis for index coordinate t, and the weights phi(t - i) of the
    delta_width points from it (unused trailing entries 0)."""
    width = delta_width(kind)
    first = int(wp.floor(t - wp.float64(0.5) * wp.float64(width))) + 1
    base = wp.float32(t - wp.float64(first))  # distance to the first point, in (w/2 - 1, w/2]
    weights = wp.vec4()
    for j in range(width):
        weights[j] = delta_1d(kind, base - float(j))
    return first, weights


@wp.func
def delta_support(grid: Grid, kind: int, axis: int, x: wp.vec3d):
    """The delta's support around position ``x`` [m] on the ``axis``-faces: its first index along
    each axis and the weights along each (delta_stencil per axis)."""
    t = index_coordinate(grid, axis, x)
    i0, wx = delta_stencil(kind, t[0])
    j0, wy = delta_stencil(kind, t[1])
    k0, wz = delta_stencil(kind, t[2])
    return i0, j0, k0, wx, wy, wz


@wp.func
def delta_weight(wx: wp.vec4, wy: wp.vec4, wz: wp.vec4, a: int, b: int, c: int) -> float:
    return wx[a] * wy[b] * wz[c]


@wp.func
def mirror_face(n: wp.vec3i, axis: int, q: wp.vec3i):
    """The in-box face of component ``axis`` that face q mirrors across the walls, and the sign of
    the reflection (-1 per wall crossed). Normal axis: faces 0 and n lie on the walls, so q -> -q
    and 2n - q; transverse axes: the wall is half a cell past the last index, q -> -1 - q and
    2n - 1 - q. Clamped last, for boxes narrower than a delta support."""
    m = q
    sign = float(1.0)
    for t in range(3):
        last = n[t] - 1
        if t == axis:
            last = n[t]
        if m[t] < 0:
            if t == axis:
                m[t] = -m[t]
            else:
                m[t] = -1 - m[t]
            sign = -sign
        elif m[t] > last:
            if t == axis:
                m[t] = 2 * n[t] - m[t]
            else:
                m[t] = 2 * n[t] - 1 - m[t]
            sign = -sign
        m[t] = wp.clamp(m[t], 0, last)
    return m, sign


@wp.func
def ghost_wall_term(grid: Grid, wall_omega: wp.array(dtype=wp.float32), axis: int, q: wp.vec3i, m: wp.vec3i) -> float:
    """Affine part of a ghost value: ghost = wall_term + sign u(mirror). Each transverse wall crossed
    contributes 2 U_wall with the sign of the reflections made before it."""
    n = grid.shape
    term = float(0.0)
    sign = float(1.0)
    for t in range(3):
        side = -1
        if q[t] < 0:
            side = 0
        if (t == axis and q[t] > n[t]) or (t != axis and q[t] >= n[t]):
            side = 1
        if side >= 0:
            if t != axis:
                term += sign * 2.0 * wall_tangential_velocity(grid, wall_omega, axis, t, side, m)
            sign = -sign
    return term


def make_interpolate_component(component: int):
    """interpolate_component for the velocity component ``component``, the axis a compile-time constant (grid.py, PER_AXIS)."""

    @wp.kernel(name=f"interpolate_component_{component}")
    def interpolate_component(
        grid: Grid,
        delta_kind: int,
        wall_omega: wp.array(dtype=wp.float32),
        velocity: Array3,
        marker_position: wp.array(dtype=wp.vec3d),
        # outputs
        marker_velocity: wp.array(dtype=wp.vec3),
    ):
        """Component ``axis`` of U(X_m) = sum_q u_q delta_h(x_q - X_m) h^3 into marker_velocity[m]
        (the other components are left as they are: launch once per component)."""
        axis = wp.static(component)  # a compile-time constant: the branches on it fold away
        m = wp.tid()
        i0, j0, k0, wx, wy, wz = delta_support(grid, delta_kind, axis, marker_position[m])
        width = delta_width(delta_kind)
        shape = location_shape(grid.shape, axis)
        acc = float(0.0)
        for a in range(width):
            for b in range(width):
                for c in range(width):
                    q = wp.vec3i(i0 + a, j0 + b, k0 + c)
                    weight = delta_weight(wx, wy, wz, a, b, c)
                    if in_array(shape, q):
                        acc += weight * velocity[q[0], q[1], q[2]]
                    else:
                        mq, sign = mirror_face(grid.shape, axis, q)
                        acc += weight * (ghost_wall_term(grid, wall_omega, axis, q, mq) + sign * velocity[mq[0], mq[1], mq[2]])
        result = marker_velocity[m]
        result[axis] = acc
        marker_velocity[m] = result

    return interpolate_component


interpolate_component = tuple(make_interpolate_component(component) for component in range(3))
"""One kernel per velocity component (make_interpolate_component); launch interpolate_component[axis]."""


@wp.kernel
def marker_force_density(
    density: float,
    dt: float,
    marker_target: wp.array(dtype=wp.vec3),
    marker_velocity: wp.array(dtype=wp.vec3),
    # outputs
    marker_force: wp.array(dtype=wp.vec3),
):
    """Direct forcing at the markers: F_m = rho (U_target - U(X_m)) / dt [N/m^3]."""
    m = wp.tid()
    marker_force[m] = (density / dt) * (marker_target[m] - marker_velocity[m])


# spread_component lives in a Warp module of its own so that warp_tumbler/determinism.py can give it
# a larger deterministic record bound (64 atomics per marker thread) without raising the bound of
# every other kernel here (each deterministic launch allocates and sorts threads x bound records).
SPREAD_MODULE = "warp_tumbler.kernels.ibm_spread"
wp.set_module_options({"enable_backward": False}, module=SPREAD_MODULE)


def make_spread_component(component: int):
    """spread_component for the velocity component ``component``, the axis a compile-time constant (grid.py, PER_AXIS)."""

    @wp.kernel(name=f"spread_component_{component}", module=SPREAD_MODULE)
    def spread_component(
        grid: Grid,
        delta_kind: int,
        marker_position: wp.array(dtype=wp.vec3d),
        marker_force: wp.array(dtype=wp.vec3),
        marker_weight: wp.array(dtype=wp.float32),
        fluid_only: int,
        solid_fraction: Array3,
        # outputs
        force: Array3,
    ):
        """force_q += F_m[axis] delta_h(x_q - X_m) dV_m on the ``axis``-faces [N/m^3] (atomics), ghost
        shares folded onto their mirror faces (the adjoint of interpolate_component). With
        ``fluid_only`` each share is multiplied by 1 - alpha_q (the straddling-cell rule: the markers
        drive only the fluid part of a face; the volume force drives the solid part)."""
        axis = wp.static(component)  # a compile-time constant: the branches on it fold away
        m = wp.tid()
        i0, j0, k0, wx, wy, wz = delta_support(grid, delta_kind, axis, marker_position[m])
        width = delta_width(delta_kind)
        h = grid.spacing
        amount = marker_force[m][axis] * marker_weight[m] / (h * h * h)
        for a in range(width):
            for b in range(width):
                for c in range(width):
                    mq, sign = mirror_face(grid.shape, axis, wp.vec3i(i0 + a, j0 + b, k0 + c))
                    share = sign * delta_weight(wx, wy, wz, a, b, c) * amount
                    if fluid_only != 0:
                        share *= 1.0 - solid_fraction[mq[0], mq[1], mq[2]]
                    if share != 0.0:
                        wp.atomic_add(force, mq[0], mq[1], mq[2], share)

    return spread_component


spread_component = tuple(make_spread_component(component) for component in range(3))
"""One kernel per velocity component (make_spread_component); launch spread_component[axis]."""
