"""Staggered (MAC) grid: the convention, the operators, the momentum and projection kernels.

Grid convention (written once, used by every fluid kernel)
-----------------------------------------------------------
The box is ``shape = (nx, ny, nz)`` cubic cells of edge ``h`` [m]; ``origin`` is its minimum
corner [m]. Arrays are C-ordered, indexed ``[i, j, k]`` along x, y, z (k fastest in memory).

=====================  ===========================  ===================================
quantity               array shape                  position of entry ``[i, j, k]``
=====================  ===========================  ===================================
p, phi, rho, mu (ccc)  (nx, ny, nz)                 origin + h (i+1/2, j+1/2, k+1/2)
u, x-face (fcc)        (nx+1, ny, nz)               origin + h (i,     j+1/2, k+1/2)
v, y-face (cfc)        (nx, ny+1, nz)               origin + h (i+1/2, j,     k+1/2)
w, z-face (ccf)        (nx, ny, nz+1)               origin + h (i+1/2, j+1/2, k    )
(d, t) edge            (no array: computed)         face position of d, moved to t-face
=====================  ===========================  ===================================

Location codes follow Oceananigans: c = cell centre, f = face, one letter per axis (``fcc`` is an
x-face). The operators below are generic in the axis (``interp_face`` is ``interp_x_fcc`` /
``interp_y_cfc`` / ``interp_z_ccf``, ``grad_face`` is ``ddx_fcc`` / ..., ``interp_edge`` the
cell-to-edge mean, ``div_ccc`` the divergence), and each per-component kernel is built once per axis
(PER_AXIS), so each piece of physics is written once.

Walls. All six box faces are walls. The first and last face of each component along its own axis
lie on the walls and stay 0. Tangentially no slip: a stencil one cell past a wall gets the ghost
``2 U_wall - u_inside``. Only the end plates z = z0 and z = z0 + nz h move, rigidly about the drum
axis (x = y = 0) at Omega = ``wall_omega[0]`` / ``wall_omega[1]`` [rad/s], a device array so a
captured graph sees spin-up. Cell fields (rho, mu) are read clamped into the box. The pressure is
homogeneous Neumann at every wall (``beta = 0`` on wall faces, see pressure.py).

Momentum (conservative flux form; docs/METHOD.md section 3 has the scheme). For the d-component on
face q, G_d = div(-rho u u_d + mu (grad u_d + d_d u)) + rho_face g_d, and a stage of fluid.STAGES is
rho^{k+1} u~ = rho^k u^k + dt (a G^k + b G^{k-1} - c d_d p^k), rho at the face. The d-momentum control
volume is centred on face q: its d-sides are the cell centres q - e_d and q, its t-sides (t != d)
the (d, t) edges, where rho and mu are the mean of the four cells around the edge.
"""

from typing import Any

import warp as wp

wp.set_module_options({"enable_backward": False})

SCHEME_EULER = wp.constant(0)
SCHEME_AB2 = wp.constant(1)
SCHEME_RK3 = wp.constant(2)

Array3 = wp.array3d(dtype=wp.float32)


@wp.struct
class Grid:
    """A uniform box of cubic cells (device side of ``warp_tumbler.fluid_grid.FluidGrid``)."""

    shape: wp.vec3i  # cells along x, y, z
    spacing: wp.float32  # cell edge h [m]
    origin: wp.vec3  # minimum corner [m]


# --- index helpers -------------------------------------------------------------------------


@wp.func
def unit(axis: int) -> wp.vec3i:
    """Unit index offset along ``axis``."""
    if axis == 0:
        return wp.vec3i(1, 0, 0)
    if axis == 1:
        return wp.vec3i(0, 1, 0)
    return wp.vec3i(0, 0, 1)


@wp.func
def cell_clamped(a: Array3, n: wp.vec3i, c: wp.vec3i) -> float:
    """Cell field at ``c`` with the index clamped into the box (zero-gradient extension at walls)."""
    return a[wp.clamp(c[0], 0, n[0] - 1), wp.clamp(c[1], 0, n[1] - 1), wp.clamp(c[2], 0, n[2] - 1)]


@wp.func
def is_wall_face(n: wp.vec3i, axis: int, q: wp.vec3i) -> bool:
    """True for the faces of component ``axis`` that lie on a wall (fixed zero normal velocity)."""
    return q[axis] == 0 or q[axis] == n[axis]


@wp.func
def face_position(grid: Grid, axis: int, q: wp.vec3i) -> wp.vec3:
    """Position [m] of face ``q`` of component ``axis``."""
    e = unit(axis)
    return grid.origin + grid.spacing * wp.vec3(
        float(q[0]) + 0.5 * float(1 - e[0]), float(q[1]) + 0.5 * float(1 - e[1]), float(q[2]) + 0.5 * float(1 - e[2])
    )


# --- location-named operators --------------------------------------------------------------


@wp.func
def face_value(u: Array3, v: Array3, w: Array3, axis: int, q: wp.vec3i) -> float:
    """Velocity component ``axis`` on its own face ``q`` (index must be inside the array)."""
    if axis == 0:
        return u[q[0], q[1], q[2]]
    if axis == 1:
        return v[q[0], q[1], q[2]]
    return w[q[0], q[1], q[2]]


@wp.func
def interp_face(a: Array3, n: wp.vec3i, axis: int, q: wp.vec3i) -> float:
    """Cell field averaged onto face ``q`` of ``axis`` (interp_x_fcc, interp_y_cfc, interp_z_ccf)."""
    return 0.5 * (cell_clamped(a, n, q - unit(axis)) + cell_clamped(a, n, q))


@wp.func
def interp_edge(a: Array3, n: wp.vec3i, d: int, t: int, qe: wp.vec3i) -> float:
    """Cell field averaged onto the (d, t) edge ``qe`` (face index along d and t): mean of four cells."""
    ed = unit(d)
    et = unit(t)
    return 0.25 * (
        cell_clamped(a, n, qe - ed - et) + cell_clamped(a, n, qe - ed) + cell_clamped(a, n, qe - et) + cell_clamped(a, n, qe)
    )


@wp.func
def grad_face(p: wp.array3d(dtype=Any), axis: int, q: wp.vec3i, h: float) -> float:
    """Gradient of a cell field (float32 p or float64 phi) on interior face ``q`` of ``axis``
    (ddx_fcc, ddy_cfc, ddz_ccf) [unit/m]; the difference is taken in the field's precision."""
    c = q - unit(axis)
    return float(p[q[0], q[1], q[2]] - p[c[0], c[1], c[2]]) / h


@wp.func
def div_ccc(u: Array3, v: Array3, w: Array3, i: int, j: int, k: int, h: float) -> float:
    """Divergence of the face velocity at cell (i, j, k) [1/s]."""
    return ((u[i + 1, j, k] - u[i, j, k]) + (v[i, j + 1, k] - v[i, j, k]) + (w[i, j, k + 1] - w[i, j, k])) / h


# --- walls ---------------------------------------------------------------------------------


@wp.func
def wall_tangential_velocity(grid: Grid, wall_omega: wp.array(dtype=wp.float32), axis: int, wall_axis: int, side: int, q: wp.vec3i) -> float:
    """Component ``axis`` of the wall velocity at the foot of face ``q`` on the wall normal to ``wall_axis``.

    Only the end plates (normal z) move: rigid rotation Omega e_z x r about the drum axis x = y = 0.
    """
    if wall_axis != 2:
        return 0.0
    omega = wall_omega[side]
    x = face_position(grid, axis, q)
    if axis == 0:
        return -omega * x[1]
    if axis == 1:
        return omega * x[0]
    return 0.0


@wp.func
def velocity_with_wall(u: Array3, v: Array3, w: Array3, grid: Grid, wall_omega: wp.array(dtype=wp.float32), axis: int, q: wp.vec3i) -> float:
    """Velocity component ``axis`` at face index ``q``, which may lie one cell past a wall along a
    transverse axis: then the no-slip ghost 2 U_wall - u_inside is returned."""
    n = grid.shape
    for t in range(3):
        if t != axis:
            side = -1
            if q[t] < 0:
                side = 0
            if q[t] >= n[t]:
                side = 1
            if side >= 0:
                inside = q
                inside[t] = wp.clamp(q[t], 0, n[t] - 1)
                wall = wall_tangential_velocity(grid, wall_omega, axis, t, side, inside)
                return 2.0 * wall - face_value(u, v, w, axis, inside)
    return face_value(u, v, w, axis, q)


# --- momentum fluxes -----------------------------------------------------------------------


@wp.func
def cell_viscous_stress(mu: Array3, h: float, c: wp.vec3i, u_lo: float, u_hi: float) -> float:
    """Normal viscous stress 2 mu d_d u_d at cell centre ``c`` from the d-faces either side [Pa]."""
    return 2.0 * mu[c[0], c[1], c[2]] * (u_hi - u_lo) / h


@wp.func
def edge_viscous_stress(mu: Array3, n: wp.vec3i, h: float, d: int, t: int, qe: wp.vec3i,
                        ud_lo: float, ud_hi: float, ut_lo: float, ut_hi: float) -> float:
    """Shear stress mu (d_t u_d + d_d u_t) at the (d, t) edge ``qe`` [Pa]."""
    return interp_edge(mu, n, d, t, qe) * ((ud_hi - ud_lo) + (ut_hi - ut_lo)) / h


@wp.func
def edge_velocities(u: Array3, v: Array3, w: Array3, grid: Grid, wall_omega: wp.array(dtype=wp.float32), d: int, t: int,
                    qe: wp.vec3i) -> wp.vec4:
    """(u_d below, u_d above, u_t before, u_t after) the (d, t) edge ``qe``, no-slip ghosts past a wall."""
    ed = unit(d)
    return wp.vec4(velocity_with_wall(u, v, w, grid, wall_omega, d, qe - unit(t)), velocity_with_wall(u, v, w, grid, wall_omega, d, qe),
                   face_value(u, v, w, t, qe - ed), face_value(u, v, w, t, qe))


@wp.func
def cell_momentum_flux(u: Array3, v: Array3, w: Array3, rho: Array3, mu: Array3, h: float, d: int, c: wp.vec3i) -> float:
    """d-momentum flux through the d-side of a d-face control volume, at cell centre ``c``:
    normal viscous stress 2 mu d_d u_d minus advective flux rho u_d u_d [Pa]."""
    u_lo = face_value(u, v, w, d, c)
    u_hi = face_value(u, v, w, d, c + unit(d))
    u_c = 0.5 * (u_lo + u_hi)
    return cell_viscous_stress(mu, h, c, u_lo, u_hi) - rho[c[0], c[1], c[2]] * u_c * u_c


@wp.func
def edge_momentum_flux(
    u: Array3, v: Array3, w: Array3, rho: Array3, mu: Array3, grid: Grid, wall_omega: wp.array(dtype=wp.float32), d: int, t: int, qe: wp.vec3i
) -> float:
    """d-momentum flux through the t-side of a d-face control volume, at the (d, t) edge ``qe``
    (d-face index of the momentum face, t-face index of the edge): shear stress
    mu (d_t u_d + d_d u_t) minus cross advective flux rho u_t u_d [Pa]."""
    n = grid.shape
    h = grid.spacing
    e = edge_velocities(u, v, w, grid, wall_omega, d, t, qe)
    ud_lo = e[0]
    ud_hi = e[1]
    ut_lo = e[2]
    ut_hi = e[3]
    stress = edge_viscous_stress(mu, n, h, d, t, qe, ud_lo, ud_hi, ut_lo, ut_hi)
    advective = interp_edge(rho, n, d, t, qe) * (0.5 * (ud_lo + ud_hi)) * (0.5 * (ut_lo + ut_hi))
    return stress - advective


@wp.func
def momentum_tendency(
    u: Array3, v: Array3, w: Array3, rho: Array3, mu: Array3, grid: Grid, wall_omega: wp.array(dtype=wp.float32), gravity: wp.vec3, d: int, q: wp.vec3i
) -> float:
    """G_d on interior face ``q``: -div(rho u u_d) + div(mu (grad u_d + d_d u)) + rho g_d [N/m^3]."""
    h = grid.spacing
    flux = cell_momentum_flux(u, v, w, rho, mu, h, d, q) - cell_momentum_flux(u, v, w, rho, mu, h, d, q - unit(d))
    for s in range(1, 3):
        t = (d + s) % 3
        flux += edge_momentum_flux(u, v, w, rho, mu, grid, wall_omega, d, t, q + unit(t)) - edge_momentum_flux(
            u, v, w, rho, mu, grid, wall_omega, d, t, q
        )
    return flux / h + interp_face(rho, grid.shape, d, q) * gravity[d]


@wp.func
def viscous_tendency(u: Array3, v: Array3, w: Array3, mu: Array3, grid: Grid, wall_omega: wp.array(dtype=wp.float32), d: int,
                     q: wp.vec3i) -> float:
    """div(mu (grad u_d + d_d u)) on interior face ``q`` [N/m^3]: the viscous share of momentum_tendency."""
    h = grid.spacing
    n = grid.shape
    ed = unit(d)
    lo = q - ed
    u_q = face_value(u, v, w, d, q)
    flux = cell_viscous_stress(mu, h, q, u_q, face_value(u, v, w, d, q + ed)) - cell_viscous_stress(mu, h, lo, face_value(u, v, w, d, lo), u_q)
    for s in range(1, 3):
        t = (d + s) % 3
        hi = q + unit(t)
        e_hi = edge_velocities(u, v, w, grid, wall_omega, d, t, hi)
        e_lo = edge_velocities(u, v, w, grid, wall_omega, d, t, q)
        flux += edge_viscous_stress(mu, n, h, d, t, hi, e_hi[0], e_hi[1], e_hi[2], e_hi[3]) - edge_viscous_stress(
            mu, n, h, d, t, q, e_lo[0], e_lo[1], e_lo[2], e_lo[3])
    return flux / h


# --- kernels -------------------------------------------------------------------------------

# PER_AXIS. A kernel that works on one velocity component is built once per component
# (make_*(component); the module-level name is the tuple of the three, indexed by the axis) with
# the axis a compile-time constant (wp.static). The generic operators above branch on the axis and
# index vectors by it; with a run-time axis every thread carries those branches, and a vector
# indexed by a run-time value lives in local memory. The same operations, so the same bits, and
# faster (docs/BENCHMARKS.md, coupled liquid tumbler: per-axis kernels).


def make_advance_momentum(component: int):
    """advance_momentum for the velocity component ``component``, the axis a compile-time constant (PER_AXIS)."""

    @wp.kernel(name=f"advance_momentum_{component}")
    def advance_momentum(
        grid: Grid,
        dt: float,
        gravity: wp.vec3,
        scheme: int,
        weight_current: float,
        weight_previous: float,
        span: float,
        implicit_viscosity: int,
        u: Array3,
        v: Array3,
        w: Array3,
        rho: Array3,
        mu: Array3,
        pressure: Array3,
        rho_next: Array3,
        wall_omega: wp.array(dtype=wp.float32),
        force: Array3,
        has_force: int,
        tendency_prev: Array3,
        has_tendency_prev: wp.array(dtype=wp.int32),
        # outputs
        velocity_out: Array3,
        tendency_out: Array3,
    ):
        """Provisional velocity u~ of component ``axis`` (launched over its face array):
        rho^{k+1} u~ = rho^k u^k + dt (a G^k + b G^{k-1} - c grad p^k), G including ``force``
        [N/m^3] if ``has_force``; (a, b, c) = (weight_current, weight_previous, span), the stage's
        weights (fluid.STAGES). AB2 takes (1, 0) until the state holds a G (its first step is Euler).
        Euler stores no G; AB2 and RK3 store G^k in tendency_out. With ``implicit_viscosity`` the
        viscous part V of G is taken at weight c from u^k and left out of the stored G (RK3; for
        Euler a = c = 1 changes nothing): the predictor viscous_correction_* starts from."""
        axis = wp.static(component)  # a compile-time constant: the branches on it fold away
        i, j, k = wp.tid()
        q = wp.vec3i(i, j, k)
        n = grid.shape
        if is_wall_face(n, axis, q):
            velocity_out[i, j, k] = 0.0
            return
        g = momentum_tendency(u, v, w, rho, mu, grid, wall_omega, gravity, axis, q)
        if has_force != 0:
            g += force[i, j, k]
        explicit = g
        if scheme != SCHEME_EULER:
            # Crank-Nicolson viscosity: the multistep weights take the rest of G; the viscous term
            # enters at the stage's span from u^k, and viscous_correction makes it the CN average
            stored = g
            viscous = float(0.0)
            if implicit_viscosity != 0:
                viscous = viscous_tendency(u, v, w, mu, grid, wall_omega, axis, q)
                stored = g - viscous
            tendency_out[i, j, k] = stored
            if has_tendency_prev[0] != 0:
                explicit = weight_current * stored + weight_previous * tendency_prev[i, j, k]
            elif scheme == SCHEME_RK3:
                explicit = weight_current * stored
            if implicit_viscosity != 0:
                explicit += span * viscous
        pressure_gradient = grad_face(pressure, axis, q, grid.spacing)
        if scheme == SCHEME_RK3:  # a stage advances span * dt of the pressure's impulse
            pressure_gradient = span * pressure_gradient
        explicit -= pressure_gradient
        momentum = interp_face(rho, n, axis, q) * face_value(u, v, w, axis, q) + dt * explicit
        velocity_out[i, j, k] = momentum / interp_face(rho_next, n, axis, q)

    return advance_momentum


advance_momentum = tuple(make_advance_momentum(component) for component in range(3))
"""One kernel per velocity component (make_advance_momentum); launch advance_momentum[axis]."""


@wp.kernel
def projection_rhs(u: Array3, v: Array3, w: Array3, h: float, dt: float, rhs: Array3):
    """Right-hand side of the scaled pressure equation A phi = b: b = -h^2 div(u~) / dt [m^2/s^2]."""
    i, j, k = wp.tid()
    rhs[i, j, k] = -h * h * div_ccc(u, v, w, i, j, k, h) / dt


def make_correct_velocity(component: int):
    """correct_velocity for the velocity component ``component``, the axis a compile-time constant (PER_AXIS)."""

    @wp.kernel(name=f"correct_velocity_{component}")
    def correct_velocity(n: wp.vec3i, h: float, dt: float, phi: wp.array3d(dtype=wp.float64), beta: Array3, velocity: Array3):
        """u = u~ - dt beta grad(phi) on the interior faces of component ``axis`` (beta = 1/rho_face^{n+1})."""
        axis = wp.static(component)  # a compile-time constant: the branches on it fold away
        i, j, k = wp.tid()
        q = wp.vec3i(i, j, k)
        if is_wall_face(n, axis, q):
            return
        velocity[i, j, k] = velocity[i, j, k] - dt * beta[i, j, k] * grad_face(phi, axis, q, h)

    return correct_velocity


correct_velocity = tuple(make_correct_velocity(component) for component in range(3))
"""One kernel per velocity component (make_correct_velocity); launch correct_velocity[axis]."""


# --- Crank-Nicolson viscosity ----------------------------------------------------------------
# The Laplacian part L x = div(mu grad x) of the viscous term taken implicitly over a stage:
# rho^{k+1} u* = (predictor) + (c dt / 2) (L u* - L u^k), which for the predictor u~ of
# advance_momentum (viscosity explicit at weight c) is (rho^{k+1} - beta L) delta = beta L (u~ - u^k),
# u* = u~ + delta, beta = c dt / 2 (Rai & Moin 1991; Uhlmann 2005). The rest of the viscous term,
# div(mu d_d u), stays explicit (zero for uniform mu and div u = 0). delta is 0 on the walls, so
# past a wall its ghost is -delta. Jacobi: the matrix is strictly diagonally dominant, and the
# sweeps needed for a tolerance follow from the bound b / (1 + b) of the iteration's max-norm,
# b = 6 beta mu_max / (rho_min h^2) (viscous_sweep_count).

VISCOUS_MU_MAX = wp.constant(0)
VISCOUS_RHO_MIN = wp.constant(1)
VISCOUS_EXTREMA_COUNT = 2
VISCOUS_LAST_SWEEPS = wp.constant(0)  # counters: sweeps of the last solve
VISCOUS_CAPPED = wp.constant(1)  # solves stopped at the sweep cap (sticky)
VISCOUS_COUNTERS = 2


@wp.func
def face_at(a: Array3, q: wp.vec3i) -> float:
    return a[q[0], q[1], q[2]]


@wp.func
def diffusion_stencil(x: Array3, mu: Array3, n: wp.vec3i, d: int, q: wp.vec3i) -> wp.vec2:
    """h^2 L x on interior d-face ``q`` as (sum over the six neighbours of coefficient x neighbour,
    the diagonal's weight): L x = (s - w x_q) / h^2, x = 0 on the walls (ghost -x past one)."""
    ed = unit(d)
    mu_hi = mu[q[0], q[1], q[2]]
    lo = q - ed
    mu_lo = mu[lo[0], lo[1], lo[2]]
    neighbours = mu_hi * face_at(x, q + ed) + mu_lo * face_at(x, lo)  # 0 at a wall face
    diagonal = mu_hi + mu_lo
    for s in range(1, 3):
        t = (d + s) % 3
        et = unit(t)
        mu_after = interp_edge(mu, n, d, t, q + et)
        mu_before = interp_edge(mu, n, d, t, q)
        if q[t] + 1 < n[t]:
            neighbours += mu_after * face_at(x, q + et)
            diagonal += mu_after
        else:
            diagonal += 2.0 * mu_after
        if q[t] > 0:
            neighbours += mu_before * face_at(x, q - et)
            diagonal += mu_before
        else:
            diagonal += 2.0 * mu_before
    return wp.vec2(neighbours, diagonal)


def make_viscous_correction_start(component: int):
    """viscous_correction_start for the velocity component ``component`` (PER_AXIS)."""

    @wp.kernel(name=f"viscous_correction_start_{component}")
    def viscous_correction_start(n: wp.vec3i, h: float, beta: float, mu: Array3, rho_next: Array3, predicted: Array3,
                                 start: Array3, rhs: Array3, delta: Array3):
        """rhs = beta L (u~ - u^k) and the first Jacobi sweep from delta = 0, delta = rhs / diagonal."""
        axis = wp.static(component)
        i, j, k = wp.tid()
        q = wp.vec3i(i, j, k)
        if is_wall_face(n, axis, q):
            rhs[i, j, k] = 0.0
            delta[i, j, k] = 0.0
            return
        scale = beta / (h * h)
        new = diffusion_stencil(predicted, mu, n, axis, q)
        old = diffusion_stencil(start, mu, n, axis, q)
        r = scale * ((new[0] - new[1] * predicted[i, j, k]) - (old[0] - old[1] * start[i, j, k]))
        rhs[i, j, k] = r
        delta[i, j, k] = r / (interp_face(rho_next, n, axis, q) + scale * new[1])

    return viscous_correction_start


def make_viscous_correction_sweep(component: int):
    """viscous_correction_sweep for the velocity component ``component`` (PER_AXIS)."""

    @wp.kernel(name=f"viscous_correction_sweep_{component}")
    def viscous_correction_sweep(n: wp.vec3i, h: float, beta: float, mu: Array3, rho_next: Array3, rhs: Array3,
                                 delta_in: Array3, delta_out: Array3):
        """One Jacobi sweep of (rho^{k+1} - beta L) delta = rhs."""
        axis = wp.static(component)
        i, j, k = wp.tid()
        q = wp.vec3i(i, j, k)
        if is_wall_face(n, axis, q):
            delta_out[i, j, k] = 0.0
            return
        scale = beta / (h * h)
        a = diffusion_stencil(delta_in, mu, n, axis, q)
        delta_out[i, j, k] = (rhs[i, j, k] + scale * a[0]) / (interp_face(rho_next, n, axis, q) + scale * a[1])

    return viscous_correction_sweep


viscous_correction_start = tuple(make_viscous_correction_start(component) for component in range(3))
viscous_correction_sweep = tuple(make_viscous_correction_sweep(component) for component in range(3))


@wp.kernel
def add_field(a: Array3, b: Array3):
    """a += b (same shape)."""
    i, j, k = wp.tid()
    a[i, j, k] = a[i, j, k] + b[i, j, k]


@wp.kernel
def viscous_extrema(stride: int, count: int, mu: wp.array(dtype=wp.float32), rho: wp.array(dtype=wp.float32),
                    extrema: wp.array(dtype=wp.float32)):
    """Block-reduced mu_max and rho_min over the cells (flat views; launched tiled, grid stride)."""
    block, lane = wp.tid()
    mu_max = float(0.0)
    rho_min = BIG
    for index in range(block * wp.block_dim() + lane, count, stride):
        mu_max = wp.max(mu_max, mu[index])
        rho_min = wp.min(rho_min, rho[index])
    mu_max = wp.tile_max(wp.tile(mu_max))[0]
    rho_min = wp.tile_min(wp.tile(rho_min))[0]
    if lane == 0:
        wp.atomic_max(extrema, VISCOUS_MU_MAX, mu_max)
        wp.atomic_min(extrema, VISCOUS_RHO_MIN, rho_min)


@wp.func
def reset_viscous_extrema(extrema: wp.array(dtype=wp.float32)):
    extrema[VISCOUS_MU_MAX] = 0.0
    extrema[VISCOUS_RHO_MIN] = BIG


@wp.kernel
def init_viscous_extrema(extrema: wp.array(dtype=wp.float32)):
    reset_viscous_extrema(extrema)


@wp.kernel
def viscous_sweep_count(h: float, beta: float, tolerance: float, max_sweeps: int, extrema: wp.array(dtype=wp.float32),
                        pairs_left: wp.array(dtype=wp.int32), counters: wp.array(dtype=wp.int32)):
    """One thread: the Jacobi sweeps that bring the error below ``tolerance`` of delta, from the
    iteration's max-norm bound (the first sweep is viscous_correction_start's; the rest run in
    pairs); counts a solve that the cap ``max_sweeps`` stops short. Resets the extrema."""
    b = 6.0 * beta * extrema[VISCOUS_MU_MAX] / (extrema[VISCOUS_RHO_MIN] * h * h)
    reset_viscous_extrema(extrema)
    contraction = b / (1.0 + b)
    sweeps = int(1)
    if contraction > 0.0:
        sweeps = wp.max(1, int(wp.ceil(wp.log(tolerance) / wp.log(contraction))))
    if sweeps > max_sweeps:
        sweeps = max_sweeps
        counters[VISCOUS_CAPPED] = counters[VISCOUS_CAPPED] + 1
    pairs = sweeps / 2  # 1 + 2 pairs >= sweeps
    pairs_left[0] = pairs
    counters[VISCOUS_LAST_SWEEPS] = 1 + 2 * pairs


@wp.kernel
def count_down(counter: wp.array(dtype=wp.int32)):
    """One thread: one pass of a loop run under wp.capture_while done."""
    counter[0] = counter[0] - 1


@wp.kernel
def divergence(u: Array3, v: Array3, w: Array3, h: float, div: Array3):
    """Divergence of the face velocity per cell [1/s] (diagnostics and tests)."""
    i, j, k = wp.tid()
    div[i, j, k] = div_ccc(u, v, w, i, j, k, h)


# --- stability limits ----------------------------------------------------------------------

# slots of the float32 reduction buffer filled by stability_extrema
EXT_SPEED_SUM = wp.constant(0)  # max over cells of |u| + |v| + |w| (face maxima) [m/s]
EXT_ADVECTION = wp.constant(1)  # max over cells of (sum over axes of the faces' largest liquid-share x u^2) / (mu/rho) [1/s]
EXT_RHO_MIN = wp.constant(2)  # [kg/m^3]
EXT_MU_MAX = wp.constant(3)  # [Pa s]
EXT_NONFINITE = wp.constant(4)  # 1 if some face velocity, density or viscosity is NaN or Inf
EXTREMA_COUNT = 5

# slots of the float32 limits record written by stability_limits
LIM_DT_CFL = wp.constant(0)  # C h / max(|u|+|v|+|w|) [s]
LIM_DT_VISCOUS = wp.constant(1)  # R rho_min h^2 / (12 mu_max) [s]: Euler h^2 / (6 nu)
LIM_DT_ADVECTION = wp.constant(2)  # Euler, AB2: 2 / max over cells of (1 - alpha) |u|^2 / nu; RK3: the diamond [s]
LIM_WORST_RATIO = wp.constant(3)  # largest dt / limit seen since the record was reset (sticky)
LIM_VIOLATIONS = wp.constant(4)  # number of checks that found dt above a limit (sticky)
LIM_NONFINITE = wp.constant(5)  # number of checks that found a NaN or Inf (sticky)
LIM_PEAK_RATE = wp.constant(6)  # largest 1 / limit seen since reset_peak_rate [1/s] (live step control reads it)
LIMITS_COUNT = 7

# Where each scheme's stability region (amplification |g(z)| <= 1, z = lambda dt) meets the real and
# the imaginary axis. Central differences on the staggered grid put the eigenvalues of advection in
# |Im z| <= dt sum|u_i| / h and those of viscosity in -12 nu dt / h^2 <= Re z <= 0 (3D). Euler's
# region |1 + z| <= 1 meets the real axis at -2 (its viscous limit h^2 / (6 nu), written out below).
REAL_EXTENT_AB2 = wp.constant(1.0)  # z = -1: the root -1 of xi^2 - (1 + 3z/2) xi + z/2
REAL_EXTENT_RK3 = wp.constant(2.5127453266183286)  # 1 + z + z^2/2 + z^3/6 = -1
IMAGINARY_EXTENT_RK3 = wp.constant(1.7320508075688772)  # sqrt(3): |g(iy)|^2 = 1 - y^4/12 + y^6/36
BIG = wp.constant(3.0e38)


@wp.func
def liquid_speed_squared(velocity: Array3, forced: Array3, weighted: int, i: int, j: int, k: int,
                         i1: int, j1: int, k1: int):
    """The larger of a cell's two faces' u^2 along one axis, each times the face's liquid share
    1 - alpha when weighted (alpha: the share the forcing resets to rigid motion every step)."""
    low = velocity[i, j, k] * velocity[i, j, k]
    high = velocity[i1, j1, k1] * velocity[i1, j1, k1]
    if weighted != 0:
        low = low * (1.0 - forced[i, j, k])
        high = high * (1.0 - forced[i1, j1, k1])
    return wp.max(low, high)


@wp.kernel
def stability_extrema(stride: int, n: wp.vec3i, u: Array3, v: Array3, w: Array3, rho: Array3, mu: Array3,
                      weighted: int, forced_u: Array3, forced_v: Array3, forced_w: Array3,
                      extrema: wp.array(dtype=wp.float32)):
    """Block-reduced speed, density and viscosity extrema over all cells (launched tiled, grid stride),
    and whether any of them is NaN or Inf (which the extrema themselves would not show).

    The central-advection measure is local, max over cells of |u|^2 / nu_cell (forward Euler with
    central differences grows a mode where dt > 2 nu / |u|^2, von Neumann, in that cell's liquid).
    With `weighted`, each face's u^2 counts with its liquid share 1 - alpha (forced_*: alpha per
    face): inside a sphere or the drum's body the forcing resets the velocity to rigid motion every
    step, so no mode grows there (docs/notes/advection_limit.md: solid cells moving 10 times past
    their own limit stayed bounded), and a bead's nu, 2.7 times below the oil's, does not set the
    oil drum's step. Unweighted pass any arrays as forced_* (they are not read)."""
    block, lane = wp.tid()
    nonfinite = float(0.0)
    speed_sum = float(0.0)
    advection = float(0.0)
    rho_min = BIG
    mu_max = float(0.0)
    for index in range(block * wp.block_dim() + lane, n[0] * n[1] * n[2], stride):
        i = index // (n[1] * n[2])
        j = (index // n[2]) % n[1]
        k = index % n[2]
        su = wp.max(wp.abs(u[i, j, k]), wp.abs(u[i + 1, j, k]))
        sv = wp.max(wp.abs(v[i, j, k]), wp.abs(v[i, j + 1, k]))
        sw = wp.max(wp.abs(w[i, j, k]), wp.abs(w[i, j, k + 1]))
        speed_sum = wp.max(speed_sum, su + sv + sw)
        liquid_sq = (liquid_speed_squared(u, forced_u, weighted, i, j, k, i + 1, j, k)
                     + liquid_speed_squared(v, forced_v, weighted, i, j, k, i, j + 1, k)
                     + liquid_speed_squared(w, forced_w, weighted, i, j, k, i, j, k + 1))
        if liquid_sq > 0.0:
            advection = wp.max(advection, liquid_sq * rho[i, j, k] / mu[i, j, k])  # mu = 0: inf, no step passes
        rho_min = wp.min(rho_min, rho[i, j, k])
        mu_max = wp.max(mu_max, mu[i, j, k])
        # a sum is NaN or Inf if any term is (max() may drop a NaN)
        total = u[i, j, k] + u[i + 1, j, k] + v[i, j, k] + v[i, j + 1, k] + w[i, j, k] + w[i, j, k + 1]
        if not wp.isfinite(total + rho[i, j, k] + mu[i, j, k]):
            nonfinite = 1.0
    nonfinite = wp.tile_max(wp.tile(nonfinite))[0]
    speed_sum = wp.tile_max(wp.tile(speed_sum))[0]
    advection = wp.tile_max(wp.tile(advection))[0]
    rho_min = wp.tile_min(wp.tile(rho_min))[0]
    mu_max = wp.tile_max(wp.tile(mu_max))[0]
    if lane == 0:
        wp.atomic_max(extrema, EXT_NONFINITE, nonfinite)
        wp.atomic_max(extrema, EXT_SPEED_SUM, speed_sum)
        wp.atomic_max(extrema, EXT_ADVECTION, advection)
        wp.atomic_min(extrema, EXT_RHO_MIN, rho_min)
        wp.atomic_max(extrema, EXT_MU_MAX, mu_max)


@wp.func
def reset_extrema(extrema: wp.array(dtype=wp.float32)):
    extrema[EXT_SPEED_SUM] = 0.0
    extrema[EXT_ADVECTION] = 0.0
    extrema[EXT_RHO_MIN] = BIG
    extrema[EXT_MU_MAX] = 0.0
    extrema[EXT_NONFINITE] = 0.0


@wp.kernel
def stability_limits(h: float, dt: float, cfl: float, scheme: int, implicit_viscosity: int, extrema: wp.array(dtype=wp.float32),
                     limits: wp.array(dtype=wp.float32)):
    """One thread: the scheme's explicit limits from the extrema, the sticky worst dt/limit and the
    violation count; then resets the extrema for the next check.

    Euler and AB2 (no imaginary extent) need viscosity to damp central advection: dt <= 2 nu / |u|^2
    (von Neumann for Euler). RK3 contains the diamond with corners i sqrt(3) and -2.513 (its edge has
    |g| <= 1, so every rectangle of eigenvalues whose corner lies on it), so its advection slot holds
    dt <= 1 / (S / (sqrt(3) h) + 12 nu / (2.513 h^2)), advection and viscosity together.

    With Crank-Nicolson viscosity (``implicit_viscosity``) no viscous limit holds: RK3 keeps the
    imaginary extent alone, sqrt(3) h / S, and Euler dt <= 2 nu / |u|^2, whose von Neumann bound is
    the same with the viscous term implicit (tests/test_time_schemes.py)."""
    speed_sum = extrema[EXT_SPEED_SUM]
    dt_cfl = BIG
    if speed_sum > 0.0:
        dt_cfl = cfl * h / speed_sum
    dt_viscous = BIG
    if extrema[EXT_MU_MAX] > 0.0 and implicit_viscosity == 0:
        if scheme == SCHEME_EULER:
            dt_viscous = extrema[EXT_RHO_MIN] * h * h / (6.0 * extrema[EXT_MU_MAX])
        elif scheme == SCHEME_AB2:
            dt_viscous = REAL_EXTENT_AB2 * extrema[EXT_RHO_MIN] * h * h / (12.0 * extrema[EXT_MU_MAX])
        else:
            dt_viscous = REAL_EXTENT_RK3 * extrema[EXT_RHO_MIN] * h * h / (12.0 * extrema[EXT_MU_MAX])
    dt_advection = BIG
    if scheme == SCHEME_RK3:
        rate = speed_sum / (IMAGINARY_EXTENT_RK3 * h)
        if dt_viscous < BIG:
            rate += 1.0 / dt_viscous
        if rate > 0.0:
            dt_advection = 1.0 / rate
    elif extrema[EXT_ADVECTION] > 0.0:
        dt_advection = 2.0 / extrema[EXT_ADVECTION]
    limits[LIM_DT_CFL] = dt_cfl
    limits[LIM_DT_VISCOUS] = dt_viscous
    limits[LIM_DT_ADVECTION] = dt_advection
    smallest = wp.min(dt_cfl, wp.min(dt_viscous, dt_advection))
    ratio = dt / smallest
    limits[LIM_WORST_RATIO] = wp.max(limits[LIM_WORST_RATIO], ratio)
    limits[LIM_PEAK_RATE] = wp.max(limits[LIM_PEAK_RATE], 1.0 / smallest)
    if ratio > 1.0:
        limits[LIM_VIOLATIONS] = limits[LIM_VIOLATIONS] + 1.0
    if extrema[EXT_NONFINITE] > 0.0:
        limits[LIM_NONFINITE] = limits[LIM_NONFINITE] + 1.0
    reset_extrema(extrema)


@wp.kernel
def init_extrema(extrema: wp.array(dtype=wp.float32)):
    reset_extrema(extrema)


@wp.kernel
def reset_peak_rate(limits: wp.array(dtype=wp.float32)):
    """One thread: start the record of the smallest limit over the next stretch of steps."""
    limits[LIM_PEAK_RATE] = 0.0


@wp.kernel
def mark_tendency(has_tendency: wp.array(dtype=wp.int32)):
    """One thread: the state now holds an explicit tendency (AB2's second step on, RK3's later stages)."""
    has_tendency[0] = 1
