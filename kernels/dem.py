"""Soft-sphere DEM in a rotating drum: contact laws, the substep kernel and the Verlet neighbour list.

Conventions (used by every function here):
- n is the unit normal from sphere i towards its partner (sphere j, or the wall).
- overlap > 0 when touching; the relative velocity of i's contact point with respect to the
  partner's is v_rel, and v_rel . n > 0 means approach.
- Forces and torques are those acting on sphere i.
- The drum axis is z through x = y = 0; the cylinder has radius R, end plates at z = 0 and z = W,
  and the walls move with the drum: velocity Omega z_hat x c at a wall point c.

Data layout, N spheres, K neighbour slots, slot-major so that thread i of a warp reads
consecutive addresses (coalesced on the GPU):
- neighbour_partner (K, N) int32, neighbour_count (N,) int32
- tangential_spring (K, N) vec3: the accumulated tangential displacement of the contact i-j as
  sphere i sees it (j holds the exact negative: every expression below is antisymmetric in i, j
  in floating point too, so Newton's third law holds to the last bit without atomics).
- wall_spring (3, N) vec3: slot 0 the cylinder, 1 the plate z = 0, 2 the plate z = W.

Members: the arrays may hold M independent drums (an ensemble), one after another; member (N,)
int32 names each sphere's drum. Each member has its own contact laws (particle_law, wall_law:
(M,) arrays), drive (drum_drive (M, 2)), status flags (status_flags (M, STATUS_FLAG_COUNT)),
running switch (member_active (M,): 0 holds the member still) and list-rebuild flag (member_rebuild
(M,)). All members share the drum's geometry and the clock. The cell grid is keyed by member, so contacts never cross drums; one
drum is M = 1.

Positions are float64 (vec3d), everything else float32: a sphere creeping at 1e-4 m/s moves
1e-9 m per 1e-5 s step, below half a float32 ulp at 0.09 m from the axis. Overlaps and normals are
formed in float64 from the centres, then carried in float32.

Each substep is one kernel: sphere i gathers its contact forces, integrates itself, and writes its
new state into the other half of a pair of ping-pong buffers. One kernel source, several launch
layouts (make_dem_substep; warp_tumbler.stepper.contact_layout picks): one thread per sphere, a block
of up to MAX_CONTACT_LANES threads per sphere (one contact each, summed by a block reduction), or
blocks of several spheres with a few lanes each; a dry scene's kernel leaves the lubrication film out.
"""

import warp as wp

wp.set_module_options({"enable_backward": False})

WALL_CYLINDER = wp.constant(0)
WALL_PLATE_LOW = wp.constant(1)
WALL_PLATE_HIGH = wp.constant(2)
WALL_SLOTS = 3
# most threads per sphere in dem_substep (warp_tumbler.stepper.contact_layout picks): the listed
# partners (~7 in a bed) plus the three walls then take one lane each
MAX_CONTACT_LANES = 16

# status_flags columns, one row per member (read by the host at snapshot times, never inside the step loop)
FLAG_NEIGHBOUR_OVERFLOW = wp.constant(0)  # a sphere had more than K partners within the skin
FLAG_SKIN_OVERRUN = wp.constant(1)  # a sphere moved more than skin/2 before the list was rebuilt
FLAG_NONFINITE = wp.constant(2)  # a position or velocity became NaN or Inf
FLAG_RUNAWAY = wp.constant(3)  # a sphere moved faster than the scene's speed limit (flag_runaway_speed)
STATUS_FLAG_COUNT = 4


@wp.struct
class ContactLaw:
    """Linear spring-dashpot with a Coulomb-limited tangential spring (one per partner kind), and
    the sub-grid lubrication of the liquid between the partners before they touch.

    Dashpots scale with the pair's effective mass, eta = coefficient * sqrt(m_eff), so that one
    law gives every pair the same restitution (the host computes the coefficients from the
    damping ratios: 2 zeta_n sqrt(kappa_n) and 2 zeta_t sqrt((2/7) kappa_t)).
    """

    stiffness_normal: float  # kappa_n [N/m]
    stiffness_tangential: float  # kappa_t [N/m]; 0 switches the spring off (dashpot-only friction)
    damping_normal: float  # eta_n / sqrt(m_eff) [sqrt(N/m)]
    damping_tangential: float  # eta_t / sqrt(m_eff) [sqrt(N/m)]
    friction: float  # Coulomb coefficient mu
    lubrication_viscosity: float  # mu of the liquid [Pa s]; 0 switches lubrication off (dry scenes)
    lubrication_cutoff_gap: float  # gap [m] from which the grid resolves the film (no correction above)
    lubrication_min_gap_fraction: float  # gap below which the force is held, / the (mean) radius


@wp.struct
class DrumGeometry:
    radius: float  # inner radius of the cylinder [m]
    width: float  # axial distance between the end plates [m]


# ---------------------------------------------------------------------------------------------
# contact law pieces


@wp.func
def rotate_spring_into_plane(spring: wp.vec3, normal: wp.vec3):
    """Project the stored tangential spring onto the current tangent plane, keeping its length.

    The contact normal turns as the pair rolls; without this the spring would acquire a normal
    component and do spurious work.
    """
    projected = spring - wp.dot(spring, normal) * normal
    length_old = wp.length(spring)
    length_new = wp.length(projected)
    if length_new > 1.0e-30:
        return projected * (length_old / length_new)
    return wp.vec3(0.0)


@wp.func
def contact_force(
    law: ContactLaw,
    overlap: float,
    normal: wp.vec3,
    relative_velocity: wp.vec3,
    effective_mass: float,
    spring: wp.vec3,
    dt: float,
):
    """Force on i from one contact and the updated tangential spring.

    Normal: f_n = -(kappa_n overlap + eta_n v_n) n (tension allowed, as in the analytic linear
    model the restitution formula comes from). Tangential: the spring accumulates the slip,
    f_t = -kappa_t s - eta_t v_s; if |f_t| > mu max(f_n, 0) it is scaled back to the Coulomb limit
    and the spring truncated to match (Cundall and Strack 1979).
    Returns (total force on i, new spring).
    """
    normal_speed = wp.dot(relative_velocity, normal)
    slip_velocity = relative_velocity - normal_speed * normal
    sqrt_mass = wp.sqrt(effective_mass)
    normal_magnitude = law.stiffness_normal * overlap + law.damping_normal * sqrt_mass * normal_speed
    force_normal = -normal_magnitude * normal

    damping_tangential = law.damping_tangential * sqrt_mass
    new_spring = wp.vec3(0.0)
    if law.stiffness_tangential > 0.0:
        new_spring = rotate_spring_into_plane(spring, normal) + slip_velocity * dt
    force_tangential = -law.stiffness_tangential * new_spring - damping_tangential * slip_velocity
    coulomb_limit = law.friction * wp.max(normal_magnitude, 0.0)
    magnitude_tangential = wp.length(force_tangential)
    if magnitude_tangential > coulomb_limit:
        force_tangential = force_tangential * (coulomb_limit / magnitude_tangential)
        if law.stiffness_tangential > 0.0:
            new_spring = -(force_tangential + damping_tangential * slip_velocity) / law.stiffness_tangential
    return force_normal + force_tangential, new_spring


@wp.func
def lubrication_magnitude(law: ContactLaw, gap: float, normal_speed: float, effective_radius: float,
                          min_gap: float):
    """The squeeze-film force the grid does not resolve, as -(force on i) . n [N].

    F = 6 pi mu R_eff^2 v_n (1/max(gap, min_gap) - 1/cutoff) for 0 < gap < cutoff, else 0: the
    leading (Reynolds) term of the normal resistance of two surfaces at a small gap (Brenner 1961,
    Cox and Brenner 1967) less its value at the cutoff, the part the grid already resolves
    (Breugem 2010, Costa et al. 2015). Held constant below min_gap (surface roughness), off when the
    surfaces touch (gap <= 0: the contact law takes over; its dashpot already carries e_dry).
    Approach (v_n > 0) is resisted, separation pulled back: the film is dissipative either way.
    """
    if law.lubrication_viscosity <= 0.0 or gap <= 0.0 or gap >= law.lubrication_cutoff_gap:
        return 0.0
    unresolved = wp.max(1.0 / wp.max(gap, min_gap) - 1.0 / law.lubrication_cutoff_gap, 0.0)
    return 6.0 * wp.pi * law.lubrication_viscosity * effective_radius * effective_radius * normal_speed * unresolved


@wp.func
def pair_lubrication_force(law: ContactLaw, offset: wp.vec3d, radius_i: float, radius_j: float,
                           velocity_i: wp.vec3, velocity_j: wp.vec3):
    """Lubrication force on sphere i from the film to sphere j (offset = x_j - x_i) [N].

    R_eff = r_i r_j / (r_i + r_j), min gap = fraction x (r_i + r_j)/2, v_n from the centre
    velocities (spin moves the surfaces tangentially). Every operation is symmetric in i, j or
    flips sign exactly with the offset, so j receives the exact negative, bit for bit.
    """
    reach = wp.float64(radius_i + radius_j)
    film_reach = reach + wp.float64(law.lubrication_cutoff_gap)
    distance_squared = wp.dot(offset, offset)
    if law.lubrication_viscosity <= 0.0 or distance_squared <= reach * reach or distance_squared >= film_reach * film_reach:
        return wp.vec3(0.0)
    distance = wp.sqrt(distance_squared)
    gap = wp.float32(distance - reach)
    normal = wp.vec3(offset / distance)
    normal_speed = wp.dot(velocity_i - velocity_j, normal)
    effective_radius = radius_i * radius_j / (radius_i + radius_j)
    min_gap = law.lubrication_min_gap_fraction * 0.5 * (radius_i + radius_j)
    return -lubrication_magnitude(law, gap, normal_speed, effective_radius, min_gap) * normal


@wp.func
def wall_lubrication_force(law: ContactLaw, overlap: float, normal: wp.vec3, relative_velocity: wp.vec3,
                           radius: float):
    """Lubrication force on a sphere from the film to a wall (overlap = -gap) [N]: R_eff = r (a
    plane; the cylinder's curvature, r/R = 0.07 in the seed drum, is left out)."""
    normal_speed = wp.dot(relative_velocity, normal)
    min_gap = law.lubrication_min_gap_fraction * radius
    return -lubrication_magnitude(law, -overlap, normal_speed, radius, min_gap) * normal


@wp.func
def drum_wall_velocity(angular_velocity: float, point: wp.vec3):
    """Velocity of the drum wall at `point`: Omega z_hat x point."""
    return wp.vec3(-angular_velocity * point[1], angular_velocity * point[0], 0.0)


@wp.func
def drum_angular_velocity(drum_drive: wp.array2d(dtype=float), member: int, time: float):
    """Speed of member's drum at `time` [s]: a linear ramp from 0 at t = 0 to the target over spin_up_time
    (drum_drive[member] = target [rad/s], spin-up time [s])."""
    target = drum_drive[member, 0]
    spin_up_time = drum_drive[member, 1]
    if time <= 0.0:
        return 0.0
    if time >= spin_up_time:
        return target
    return target * time / spin_up_time


@wp.func
def wall_contact(
    wall: int,
    drum: DrumGeometry,
    x: wp.vec3d,
    radius: float,
    reach: float,
):
    """Overlap, normal (sphere -> wall) and wall contact point of sphere x with one drum wall.

    The cylinder's overlap is computed only where it exceeds -reach (touching, or within the
    lubrication cutoff); farther away it is returned as -1 m with a zero normal.
    """
    overlap = float(0.0)
    normal = wp.vec3(0.0)
    point = wp.vec3(x)
    if wall == WALL_CYLINDER:
        rho_squared = x[0] * x[0] + x[1] * x[1]
        inner = wp.float64(drum.radius - radius)
        near = inner - wp.float64(reach)
        overlap = -1.0
        if rho_squared > near * near:  # touching or within reach: only then the root
            rho = wp.sqrt(rho_squared)
            overlap = wp.float32(rho - inner)
            normal = wp.vec3(wp.float32(x[0] / rho), wp.float32(x[1] / rho), 0.0)
            point = wp.vec3(drum.radius * normal[0], drum.radius * normal[1], point[2])
    elif wall == WALL_PLATE_LOW:
        overlap = wp.float32(wp.float64(radius) - x[2])
        normal = wp.vec3(0.0, 0.0, -1.0)
        point = wp.vec3(point[0], point[1], 0.0)
    else:
        overlap = wp.float32(x[2] + wp.float64(radius) - wp.float64(drum.width))
        normal = wp.vec3(0.0, 0.0, 1.0)
        point = wp.vec3(point[0], point[1], drum.width)
    return overlap, normal, point


# ---------------------------------------------------------------------------------------------
# kernels


def make_dem_substep(lanes: int = 1, spheres_per_block: int = 1, max_registers: int | None = None,
                     lubrication: bool = True):
    """The substep kernel in one launch layout, all from one source (wp.static picks at compile
    time; warp_tumbler.stepper.contact_layout chooses):
    - lanes = spheres_per_block = 1: a plain launch, one thread per sphere;
    - otherwise wp.launch_tiled over ceil(N / spheres_per_block) blocks of lanes x spheres_per_block
      threads: `lanes` threads share each sphere's contacts and its group of the block sums them.
      Groups of several spheres keep blocks large when lanes are few (one tiny block per sphere runs
      out of the SMs' block slots first). Grouped blocks need a GPU (a CPU block is one thread)."""
    # max_registers: CUDA's per-thread register cap (__maxnreg__), None for the compiler's choice;
    # it sets how many warps an SM holds (benchmarks/kernel_registers.py), not what is computed.
    # lubrication=False compiles the sub-grid film out: a dry scene's laws have no film (viscosity 0,
    # so the film adds exact zeros), and without it the kernel needs 11 fewer registers
    tiled = lanes > 1 or spheres_per_block > 1
    grouped = spheres_per_block > 1

    @wp.kernel(enable_backward=False, module="unique", cuda_max_registers=max_registers)
    def dem_substep(
        positions: wp.array(dtype=wp.vec3d),
        velocities: wp.array(dtype=wp.vec3),
        angular_velocities: wp.array(dtype=wp.vec3),
        radius: wp.array(dtype=float),
        inv_mass: wp.array(dtype=float),
        inv_inertia: wp.array(dtype=float),
        member: wp.array(dtype=wp.int32),
        member_active: wp.array(dtype=wp.int32),
        neighbour_partner: wp.array2d(dtype=wp.int32),
        neighbour_count: wp.array(dtype=wp.int32),
        position_at_build: wp.array(dtype=wp.vec3d),
        particle_laws: wp.array(dtype=ContactLaw),
        wall_laws: wp.array(dtype=ContactLaw),
        drum: DrumGeometry,
        drum_drive: wp.array2d(dtype=float),
        step_counter: wp.array(dtype=wp.int64),
        substep_in_block: int,
        gravity: wp.vec3,
        dt: float,
        rebuild_distance: float,
        overrun_distance: float,
        # in-out: each thread touches only its own column
        tangential_spring: wp.array2d(dtype=wp.vec3),
        wall_spring: wp.array2d(dtype=wp.vec3),
        max_overlap: wp.array(dtype=float),
        # outputs
        positions_out: wp.array(dtype=wp.vec3d),
        velocities_out: wp.array(dtype=wp.vec3),
        angular_velocities_out: wp.array(dtype=wp.vec3),
        rebuild_flag: wp.array(dtype=wp.int32),
        member_rebuild: wp.array(dtype=wp.int32),
        status_flags: wp.array2d(dtype=wp.int32),
    ):
        # tiled: lane l of a sphere's group takes contact items l, l + lanes, ... (the listed partners,
        # then the three walls), so the loads of different partners overlap instead of queueing in one
        # thread; the group sums what its lanes found. Otherwise one thread per sphere walks all items.
        if wp.static(tiled):
            block, thread = wp.tid()
            i = block * wp.static(spheres_per_block) + thread // wp.static(lanes)
            lane = thread % wp.static(lanes)
        else:
            i = wp.tid()
            lane = 0
        in_range = True
        if wp.static(grouped):
            if i >= positions.shape[0]:  # a padding group of the last block: reads a real sphere, writes nothing
                in_range = False
                i = positions.shape[0] - 1
        x = positions[i]
        v = velocities[i]
        w = angular_velocities[i]
        r = radius[i]
        inv_m = inv_mass[i]
        g = member[i]
        active = member_active[g] != 0
        particle_law = particle_laws[g]
        wall_law = wall_laws[g]
        force = wp.vec3(0.0)
        torque = wp.vec3(0.0)
        largest_overlap = float(0.0)
        time = wp.float32(wp.float64(step_counter[0] + wp.int64(substep_in_block)) * wp.float64(dt))
        omega_drum = drum_angular_velocity(drum_drive, g, time)
        count = neighbour_count[i]
        if not active or not in_range:
            count = -WALL_SLOTS  # a held member (or padding): no contact work, its springs kept as they are
        item = lane
        while item < count + WALL_SLOTS:
            if item < count:
                # sphere-sphere contact from the Verlet list
                k = item
                j = neighbour_partner[k, i]
                offset = positions[j] - x
                r_j = radius[j]
                reach = wp.float64(r + r_j)
                distance_squared = wp.dot(offset, offset)
                # most listed partners are not touching: test the square before taking a root
                if distance_squared < reach * reach and distance_squared > wp.float64(0.0):
                    distance = wp.sqrt(distance_squared)
                    overlap = wp.float32(reach - distance)
                    normal = wp.vec3(offset / distance)
                    lever_i = (r - 0.5 * overlap) * normal
                    lever_j = -(r_j - 0.5 * overlap) * normal
                    relative_velocity = (v + wp.cross(w, lever_i)) - (velocities[j] + wp.cross(angular_velocities[j], lever_j))
                    effective_mass = 1.0 / (inv_m + inv_mass[j])
                    f, s = contact_force(particle_law, overlap, normal, relative_velocity, effective_mass,
                                         tangential_spring[k, i], dt)
                    tangential_spring[k, i] = s
                    force += f
                    torque += wp.cross(lever_i, f)
                    largest_overlap = wp.max(largest_overlap, overlap)
                else:
                    tangential_spring[k, i] = wp.vec3(0.0)
                    if wp.static(lubrication):
                        force += pair_lubrication_force(particle_law, offset, r, r_j, v, velocities[j])
            else:
                # the cylinder and both end plates, moving with the drum
                wall = item - count
                overlap, normal, point = wall_contact(wall, drum, x, r, wall_law.lubrication_cutoff_gap)
                if overlap > 0.0:
                    lever = (r - overlap) * normal
                    relative_velocity = v + wp.cross(w, lever) - drum_wall_velocity(omega_drum, point)
                    f, s = contact_force(wall_law, overlap, normal, relative_velocity, 1.0 / inv_m,
                                         wall_spring[wall, i], dt)
                    wall_spring[wall, i] = s
                    force += f
                    torque += wp.cross(lever, f)
                    largest_overlap = wp.max(largest_overlap, overlap)
                else:
                    wall_spring[wall, i] = wp.vec3(0.0)
                    if wp.static(lubrication):
                        wall_velocity = drum_wall_velocity(omega_drum, point)
                        force += wall_lubrication_force(wall_law, overlap, normal, v - wall_velocity, r)
            if wp.static(grouped):
                item += wp.static(lanes)
            elif wp.static(tiled):
                item += wp.block_dim()  # lanes on a GPU; 1 on the CPU, whose block is one thread
            else:
                item += 1
        # every lane reaches the block reductions (no early return above)
        if wp.static(tiled and not grouped):
            force = wp.tile_sum(wp.tile(force, preserve_type=True))[0]
            torque = wp.tile_sum(wp.tile(torque, preserve_type=True))[0]
            largest_overlap = wp.tile_max(wp.tile(largest_overlap))[0]
        if wp.static(grouped):
            group = thread // wp.static(lanes)
            shape = (wp.static(spheres_per_block), wp.static(lanes))
            # (spheres, lanes) tiles of the block's values, summed along the lanes; each thread takes its sphere's
            forces = wp.tile_reshape(wp.tile(force, preserve_type=True), shape=shape)
            torques = wp.tile_reshape(wp.tile(torque, preserve_type=True), shape=shape)
            overlaps = wp.tile_reshape(wp.tile(largest_overlap), shape=shape)
            force = wp.tile_extract(wp.tile_sum(forces, axis=1), group)
            torque = wp.tile_extract(wp.tile_sum(torques, axis=1), group)
            largest_overlap = wp.tile_extract(wp.tile_reduce(wp.max, overlaps, axis=1), group)
        largest_overlap = wp.max(max_overlap[i], largest_overlap)

        if lane == 0 and in_range:
            # semi-implicit Euler: symplectic, second order in positions for a smooth force
            v_new = v + dt * (force * inv_m + gravity)
            x_new = x + wp.vec3d(dt * v_new)
            w_new = w + dt * inv_inertia[i] * torque
            if not active:  # held: the state passes through unchanged
                v_new = v
                x_new = x
                w_new = w
            positions_out[i] = x_new
            velocities_out[i] = v_new
            angular_velocities_out[i] = w_new
            max_overlap[i] = largest_overlap

            if active:
                if not (wp.isfinite(x_new) and wp.isfinite(v_new) and wp.isfinite(w_new)):
                    status_flags[g, FLAG_NONFINITE] = 1
                moved = wp.float32(wp.length(x_new - position_at_build[i]))
                if moved > rebuild_distance:  # this member's list, and the rebuild's conditional node
                    member_rebuild[g] = 1
                    rebuild_flag[0] = 1
                if moved > overrun_distance:
                    status_flags[g, FLAG_SKIN_OVERRUN] = 1

    return dem_substep


_substep_kernels = {}


def dem_substep_kernel(lanes: int = 1, spheres_per_block: int = 1, max_registers: int | None = None,
                       lubrication: bool = True):
    """The substep kernel for one launch layout (made on first use, each its own module)."""
    key = (lanes, spheres_per_block, max_registers, lubrication)
    if key not in _substep_kernels:
        _substep_kernels[key] = make_dem_substep(lanes, spheres_per_block, max_registers, lubrication)
    return _substep_kernels[key]


@wp.struct
class CellGrid:
    """A uniform grid of cells at least one search radius wide over the drum's bounding box, one
    copy per member (cell_index + member x cells_per_member), so no contact crosses drums.

    Spheres are binned by atomics into fixed-capacity cells, so a rebuild is three plain kernels
    (clear, bin, list) that a conditional graph node can hold (wp.HashGrid's radix sort cannot be
    captured inside one). Positions outside the box are clamped into its edge cells.
    """

    origin: wp.vec3d  # minimum corner [m]
    cell_width: wp.float64  # [m], >= the search radius, so partners lie in the 27 cells around
    dims: wp.vec3i  # cells along x, y, z
    cells_per_member: int  # dims[0] dims[1] dims[2]


@wp.func
def cell_of(grid: CellGrid, x: wp.vec3d):
    c = wp.vec3i(0)
    for a in range(3):
        c[a] = wp.clamp(int(wp.floor((x[a] - grid.origin[a]) / grid.cell_width)), 0, grid.dims[a] - 1)
    return c


@wp.func
def cell_index(grid: CellGrid, member: int, c: wp.vec3i):
    return member * grid.cells_per_member + (c[0] * grid.dims[1] + c[1]) * grid.dims[2] + c[2]


@wp.kernel
def clear_cells(cells_per_member: int, member_rebuild: wp.array(dtype=wp.int32), cell_count: wp.array(dtype=wp.int32)):
    """Empty the cells of the members whose list is rebuilt."""
    c = wp.tid()
    if member_rebuild[c // cells_per_member] != 0:
        cell_count[c] = 0


@wp.kernel
def bin_spheres(
    grid: CellGrid,
    positions: wp.array(dtype=wp.vec3d),
    member: wp.array(dtype=wp.int32),
    member_rebuild: wp.array(dtype=wp.int32),
    # outputs
    cell_count: wp.array(dtype=wp.int32),
    cell_members: wp.array2d(dtype=wp.int32),
    status_flags: wp.array2d(dtype=wp.int32),
):
    i = wp.tid()
    g = member[i]
    if member_rebuild[g] == 0:
        return
    cell = cell_index(grid, g, cell_of(grid, positions[i]))
    slot = wp.atomic_add(cell_count, cell, 1)
    if slot < cell_members.shape[1]:
        cell_members[cell, slot] = i
    else:
        status_flags[g, FLAG_NEIGHBOUR_OVERFLOW] = 1


@wp.kernel
def build_neighbour_list(
    grid: CellGrid,
    cell_count: wp.array(dtype=wp.int32),
    cell_members: wp.array2d(dtype=wp.int32),
    positions: wp.array(dtype=wp.vec3d),
    radius: wp.array(dtype=float),
    member: wp.array(dtype=wp.int32),
    member_rebuild: wp.array(dtype=wp.int32),
    skin: float,
    old_partner: wp.array2d(dtype=wp.int32),
    old_count: wp.array(dtype=wp.int32),
    old_spring: wp.array2d(dtype=wp.vec3),
    # outputs
    new_partner: wp.array2d(dtype=wp.int32),
    new_count: wp.array(dtype=wp.int32),
    new_spring: wp.array2d(dtype=wp.vec3),
    position_at_build: wp.array(dtype=wp.vec3d),
    status_flags: wp.array2d(dtype=wp.int32),
):
    """List every sphere of i's member whose surface is within `skin` of sphere i, carrying each existing
    contact's tangential spring over from the old list (contact history survives rebuilds).

    The list is sorted by partner index: atomics fill the cells in any order on a GPU, and a
    fixed order of the force sum keeps runs reproducible bit for bit. Only the members whose
    list is due are rebuilt: in an ensemble one member's motion does not rebuild the others'.
    """
    i = wp.tid()
    g = member[i]
    if member_rebuild[g] == 0:
        return
    x = positions[i]
    r = radius[i]
    capacity = new_partner.shape[0]
    cell_capacity = cell_members.shape[1]
    home = cell_of(grid, x)
    count = int(0)
    for dx in range(-1, 2):
        for dy in range(-1, 2):
            for dz in range(-1, 2):
                c = home + wp.vec3i(dx, dy, dz)
                if c[0] >= 0 and c[1] >= 0 and c[2] >= 0 and c[0] < grid.dims[0] and c[1] < grid.dims[1] and c[2] < grid.dims[2]:
                    cell = cell_index(grid, g, c)
                    for m in range(wp.min(cell_count[cell], cell_capacity)):
                        j = cell_members[cell, m]
                        if j != i:
                            gap = wp.length(positions[j] - x) - wp.float64(r + radius[j])
                            if gap < wp.float64(skin):
                                if count < capacity:
                                    new_partner[count, i] = j
                                count += 1
    if count > capacity:
        status_flags[g, FLAG_NEIGHBOUR_OVERFLOW] = 1
        count = capacity
    # insertion sort by partner index, then carry each contact's spring over
    for a in range(1, count):
        key = new_partner[a, i]
        b = a - 1
        while b >= 0 and new_partner[b, i] > key:
            new_partner[b + 1, i] = new_partner[b, i]
            b -= 1
        new_partner[b + 1, i] = key
    for a in range(count):
        j = new_partner[a, i]
        spring = wp.vec3(0.0)
        for k in range(old_count[i]):
            if old_partner[k, i] == j:
                spring = old_spring[k, i]
        new_spring[a, i] = spring
    new_count[i] = count
    position_at_build[i] = x


@wp.kernel
def adopt_neighbour_list(
    member: wp.array(dtype=wp.int32),
    member_rebuild: wp.array(dtype=wp.int32),
    new_partner: wp.array2d(dtype=wp.int32),
    new_count: wp.array(dtype=wp.int32),
    new_spring: wp.array2d(dtype=wp.vec3),
    # outputs
    partner: wp.array2d(dtype=wp.int32),
    count: wp.array(dtype=wp.int32),
    spring: wp.array2d(dtype=wp.vec3),
):
    """Copy the freshly built list over the live one (graphs cannot swap array pointers)."""
    i = wp.tid()
    if member_rebuild[member[i]] == 0:
        return
    n = new_count[i]
    count[i] = n
    for k in range(n):
        partner[k, i] = new_partner[k, i]
        spring[k, i] = new_spring[k, i]


@wp.kernel
def finish_rebuild(member_rebuild: wp.array(dtype=wp.int32), rebuild_flag: wp.array(dtype=wp.int32)):
    """Every due list is rebuilt: lower the members' flags and the conditional node's."""
    g = wp.tid()
    member_rebuild[g] = 0
    if g == 0:
        rebuild_flag[0] = 0


@wp.kernel
def advance_step_counter(step_counter: wp.array(dtype=wp.int64), substeps: int):
    step_counter[0] = step_counter[0] + wp.int64(substeps)


@wp.kernel
def flag_runaway_speed(
    velocities: wp.array(dtype=wp.vec3),
    member: wp.array(dtype=wp.int32),
    member_active: wp.array(dtype=wp.int32),
    speed_limit: wp.array(dtype=float),
    # in-out
    peak_speed: wp.array(dtype=float),
    # outputs
    status_flags: wp.array2d(dtype=wp.int32),
):
    """Keep sphere i's peak speed [m/s] and raise its member's FLAG_RUNAWAY above the member's
    speed_limit (once per block: a runaway grows, so the block's last substep sees it; NaN is
    FLAG_NONFINITE's). The peaks let the host name the sphere after a trip, when it may have slowed
    down again. A held member is not watched."""
    i = wp.tid()
    g = member[i]
    if member_active[g] == 0:
        return
    speed = wp.length(velocities[i])
    if speed > peak_speed[i]:
        peak_speed[i] = speed
    if speed > speed_limit[g]:
        status_flags[g, FLAG_RUNAWAY] = 1


@wp.kernel
def count_contacts(
    positions: wp.array(dtype=wp.vec3d),
    radius: wp.array(dtype=float),
    neighbour_partner: wp.array2d(dtype=wp.int32),
    neighbour_count: wp.array(dtype=wp.int32),
    member: wp.array(dtype=wp.int32),
    # outputs
    contact_total: wp.array(dtype=wp.int32),
):
    """Sphere-sphere contacts (each pair once) per member; run at snapshot times only."""
    i = wp.tid()
    x = positions[i]
    n = int(0)
    for k in range(neighbour_count[i]):
        j = neighbour_partner[k, i]
        if j > i and wp.length(positions[j] - x) < wp.float64(radius[i] + radius[j]):
            n += 1
    if n > 0:
        wp.atomic_add(contact_total, member[i], n)


@wp.kernel
def brute_force_contact_count(
    positions: wp.array(dtype=wp.vec3d),
    radius: wp.array(dtype=float),
    gap_limit: float,
    # outputs
    partner_count: wp.array(dtype=wp.int32),
):
    """All-pairs reference for the cell grid: spheres within `gap_limit` of sphere i (tests only)."""
    i = wp.tid()
    x = positions[i]
    n = int(0)
    for j in range(positions.shape[0]):
        if j != i and wp.length(positions[j] - x) - wp.float64(radius[i] + radius[j]) < wp.float64(gap_limit):
            n += 1
    partner_count[i] = n
