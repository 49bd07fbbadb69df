"""Pressure: matrix-free variable-coefficient 7-point operator and preconditioned CG kernels.

The scaled pressure equation on the cells of the MAC grid (see grid.py):

    (A phi)_c = sum over the six faces f of c of beta_f (phi_c - phi_nb(f)) = b_c,
    beta_f = 1 / rho_face^{n+1} on interior faces, 0 on walls (homogeneous Neumann),
    b_c = -h^2 div(u~)_c / dt,

A is symmetric positive semi-definite with the constants as null space, so b and phi have their
mean removed; the relative residual |r|/|b| is the divergence left over the divergence of u~.
phi and the operator are float64, r, p, q, the preconditioner and the coefficients float32, and
every dot product is a float64 sum of per-block partials in a fixed order (PARTIALS). The CG is
flexible (Polak-Ribiere, as a float32 V-cycle is symmetric only to round-off) and replaces the
recursive residual by the true one before it stops (docs/METHOD.md section 3 gives the reasons).

CG layout (one solve; all scalars live on the device, so the loop runs under wp.capture_while;
[sum] is a sum_partials launch, see PARTIALS):
    sum_cells(b) [sum]                -> S_SUM_B
    begin_solve [sum]  b -= mean(b); |b|^2; warm start: q = A x0, x0.b, x0.A x0
    start_solve    x = s x0 (s = x0.b / x0.A x0, the A-norm-optimal multiple); r = b - s q
    init_scalars   its sums; convergence flag, counters
    loop body:     [z = M r (multigrid) ; dot_rz [sum]]  update_direction  apply_operator_dot [sum]
                   update_solution [sum of r.r]  replace_residual  iterate_scalars (the other sums)
The Jacobi preconditioner is fused: z = r / diag is formed inside update_direction and the next
r.z inside update_solution. replace_residual returns at once unless the recursive residual has
converged, so the true-residual check costs one matvec per solve.
"""

from typing import Any

import warp as wp

wp.set_module_options({"enable_backward": False})

Array3 = wp.array3d(dtype=wp.float32)
Flat = wp.array(dtype=wp.float32)
"""A float32 grid array seen as one row (C order): the solve's kernels index cells through Stencil."""
FlatD = wp.array(dtype=wp.float64)

# slots of the float64 scalar buffer (each holds a finished sum; the rows of ``partials`` of the
# same index hold the per-block sums of the reductions into it, see PARTIALS)
S_RZ = wp.constant(0)  # r.z of the current iteration
S_RZ_OLD = wp.constant(1)  # r.z of the previous iteration (0 before the first)
S_RZ_NEXT = wp.constant(2)  # r.z reduced by start_solve / update_solution (Jacobi)
S_PQ = wp.constant(3)  # p.Ap
S_RR = wp.constant(4)  # r.r of the last start_solve / update_solution
S_BB = wp.constant(5)  # |b|^2 after mean removal, of the current (last) solve
S_SUM_B = wp.constant(6)  # sum of b before mean removal
S_XB = wp.constant(7)  # x0.b (warm start)
S_XAX = wp.constant(8)  # x0.A x0 (warm start)
S_SUM_X = wp.constant(9)  # sum of the solution of the last iteration (mean removal at the end)
S_RR_LAST = wp.constant(10)  # r.r after the last iteration
S_RR_INIT = wp.constant(11)  # r.r of the initial guess
S_SUM_R = wp.constant(12)  # sum of r of the last start_solve / update_solution
S_MEAN_R = wp.constant(13)  # mean of the current r: float32 round-off, removed before restriction
S_RZ_CROSS = wp.constant(14)  # r_{k+1}.z_k reduced by update_solution (flexible CG)
S_RZ_CROSS_LAST = wp.constant(15)  # r_k.z_{k-1}, used by update_direction
S_RR_TRUE = wp.constant(16)  # |b - A x|^2, reduced when the recursion reports convergence
S_RZ_TRUE = wp.constant(17)  # its r.z for Jacobi
S_SUM_X_NEXT = wp.constant(18)  # sum of the x just written (start_solve, update_solution)
S_BB_NEXT = wp.constant(19)  # |b|^2 reduced by begin_solve (S_BB once the solve starts)
SCALAR_COUNT = 20

# slots of the int32 counter buffer
C_ITER = wp.constant(0)  # iterations of the current (last) solve
C_UNCONVERGED = wp.constant(1)  # solves that stopped at max_iterations (sticky)
C_SOLVES = wp.constant(2)  # solves run (sticky)
C_TOTAL_ITER = wp.constant(3)  # iterations summed over all solves (sticky)
C_RESTARTS = wp.constant(4)  # restarts from the true residual (sticky)
COUNTER_COUNT = 5


# --- operator ------------------------------------------------------------------------------


@wp.struct
class Stencil:
    """Flat (C-order) indices of one cell of an (nx, ny, nz) grid and of what the 7-point operator
    reads there: the six neighbours, clamped into the array, and the cell's two faces per axis in
    the face arrays ((nx + 1, ny, nz), (nx, ny + 1, nz), (nx, ny, nz + 1), C order). A neighbour
    across a wall is some other cell of the array (or the cell itself at the ends); it is only ever
    multiplied by that wall face's beta = 0, so any finite value gives the same result. Why flat:
    one index and constant offsets instead of a 3D offset per access halve a half sweep's time
    (docs/BENCHMARKS.md, liquid solver)."""

    cell: int
    west: int
    east: int
    south: int
    north: int
    bottom: int
    top: int
    x_low: int
    x_high: int
    y_low: int
    y_high: int
    z_low: int
    z_high: int


@wp.func
def cell_index(n: wp.vec3i, i: int, j: int, k: int) -> int:
    """C-order linear index of cell (i, j, k) of an ``n`` grid (the inverse of cell_of)."""
    return (i * n[1] + j) * n[2] + k


@wp.func
def stencil(n: wp.vec3i, i: int, j: int, k: int) -> Stencil:
    """The Stencil of cell (i, j, k) of an ``n`` grid."""
    plane = n[1] * n[2]
    last = n[0] * plane - 1
    c = cell_index(n, i, j, k)
    s = Stencil()
    s.cell = c
    s.west = wp.max(c - plane, 0)
    s.east = wp.min(c + plane, last)
    s.south = wp.max(c - n[2], 0)
    s.north = wp.min(c + n[2], last)
    s.bottom = wp.max(c - 1, 0)
    s.top = wp.min(c + 1, last)
    s.x_low = c
    s.x_high = c + plane
    s.y_low = c + i * n[2]
    s.y_high = s.y_low + n[2]
    s.z_low = c + i * n[1] + j
    s.z_high = s.z_low + 1
    return s


@wp.func
def cell_of(index: int, n: wp.vec3i) -> wp.vec3i:
    """Cell (i, j, k) of a C-order linear index."""
    return wp.vec3i(index // (n[1] * n[2]), (index // n[2]) % n[1], index % n[2])


@wp.func
def stencil_of(index: int, n: wp.vec3i) -> Stencil:
    """The Stencil of the cell at C-order linear index ``index``."""
    c = cell_of(index, n)
    return stencil(n, c[0], c[1], c[2])


@wp.func
def apply_poisson(x: wp.array(dtype=Any), beta_x: Flat, beta_y: Flat, beta_z: Flat, s: Stencil) -> wp.float64:
    """(A x)_c = sum_f beta_f (x_c - x_nb) in float64, summed as differences: for the smooth fields
    CG and multigrid produce, diag * x_c - sum beta x_nb would cancel and lose ~log10(6 / lambda_min)
    digits (in float32 enough to stall CG near 1e-6). ``x`` is float32 or float64 (flat)."""
    xc = wp.float64(x[s.cell])
    return (
        wp.float64(beta_x[s.x_low]) * (xc - wp.float64(x[s.west]))
        + wp.float64(beta_x[s.x_high]) * (xc - wp.float64(x[s.east]))
        + wp.float64(beta_y[s.y_low]) * (xc - wp.float64(x[s.south]))
        + wp.float64(beta_y[s.y_high]) * (xc - wp.float64(x[s.north]))
        + wp.float64(beta_z[s.z_low]) * (xc - wp.float64(x[s.bottom]))
        + wp.float64(beta_z[s.z_high]) * (xc - wp.float64(x[s.top]))
    )


@wp.func
def block_sum(value: wp.float64) -> wp.float64:
    """Sum of ``value`` over the threads of the block (float64 tile reduction; valid in lane 0). The
    reducing kernels are launched with a few blocks per SM and loop over cells with a grid stride,
    so each block reduces and writes its float64 partials once, not once per 256 cells (PARTIALS)."""
    return wp.tile_sum(wp.tile(value))[0]


# --- coefficients --------------------------------------------------------------------------


@wp.kernel
def face_coefficients(rho: Array3, beta_x: Array3, beta_y: Array3, beta_z: Array3):
    """beta = 1/rho_face on interior faces (rho_face the mean of the two cells), 0 on walls.
    Launched over (nx+1, ny+1, nz+1)."""
    i, j, k = wp.tid()
    nx = rho.shape[0]
    ny = rho.shape[1]
    nz = rho.shape[2]
    if j < ny and k < nz:
        b = float(0.0)
        if i > 0 and i < nx:
            b = 2.0 / (rho[i - 1, j, k] + rho[i, j, k])
        beta_x[i, j, k] = b
    if i < nx and k < nz:
        b = float(0.0)
        if j > 0 and j < ny:
            b = 2.0 / (rho[i, j - 1, k] + rho[i, j, k])
        beta_y[i, j, k] = b
    if i < nx and j < ny:
        b = float(0.0)
        if k > 0 and k < nz:
            b = 2.0 / (rho[i, j, k - 1] + rho[i, j, k])
        beta_z[i, j, k] = b


@wp.func
def diagonal(beta_x: Flat, beta_y: Flat, beta_z: Flat, s: Stencil) -> float:
    """diag(A) at the cell: sum_f beta_f over its six faces (the order gauss_seidel_value sums them in)."""
    return beta_x[s.x_low] + beta_x[s.x_high] + beta_y[s.y_low] + beta_y[s.y_high] + beta_z[s.z_low] + beta_z[s.z_high]


@wp.kernel
def inverse_diagonal(n: wp.vec3i, beta_x: Flat, beta_y: Flat, beta_z: Flat, diag_inv: Flat):
    """1 / diag(A) per cell (Jacobi preconditioner); 0 for a cell without open faces. Launched over the cells."""
    s = stencil_of(wp.tid(), n)
    d = diagonal(beta_x, beta_y, beta_z, s)
    inv = float(0.0)
    if d > 0.0:
        inv = 1.0 / d
    diag_inv[s.cell] = inv


# --- CG ------------------------------------------------------------------------------------


# PARTIALS. A reducing kernel does not add its block sums into ``scalars`` with atomics (on CUDA
# blocks finish in any order, so the float64 sum would differ by rounding from run to run; that
# can flip an iteration count). Each block writes its sum to ``partials[slot, block]`` instead,
# and the consumer sums the row in a fixed order (sum_partials, or the one-block scalar kernels
# init_scalars and iterate_scalars): lane l of one block adds blocks l, l + lanes, ... in turn,
# then a tile_sum over the lanes (a fixed tree for a fixed block_dim). Run to run deterministic
# without Warp's DeterministicMode and no sort. On the CPU (one lane) the row is added in block
# order from 0, the order the atomics had there. Every partial of a row is rewritten by each
# launch of its kernel (all reducing kernels run the same number of blocks), so nothing is reset.
# A kernel reads only finished sums in ``scalars`` and writes only ``partials``: no read of an
# array it accumulates into.

PARTIAL_SLOTS = wp.constant(4)  # slots one sum_partials launch finishes at most


@wp.func
def sum_partial_rows(partials: wp.array2d(dtype=wp.float64), slots: wp.vec4i, count: int, lane: int) -> wp.vec4d:
    """Sums of rows slots[0 .. count-1] of ``partials`` over the blocks, in the fixed order of
    PARTIALS (valid in lane 0). One tile reduction of a 4-vector for up to four slots: one tree,
    not four. Called by every lane of a one-block launch."""
    total = wp.vec4d()
    for block in range(lane, partials.shape[1], wp.block_dim()):
        for a in range(PARTIAL_SLOTS):
            if a < count:
                total[a] = total[a] + partials[slots[a], block]
    return wp.tile_sum(wp.tile(total, preserve_type=True))[0]


@wp.func
def finish_sums(partials: wp.array2d(dtype=wp.float64), slots: wp.vec4i, count: int, scalars: wp.array(dtype=wp.float64), lane: int):
    """scalars[slots[a]] = the sum of its partials row, for a < count (every lane calls; lane 0 writes)."""
    total = sum_partial_rows(partials, slots, count, lane)
    if lane == 0:
        for a in range(PARTIAL_SLOTS):
            if a < count:
                scalars[slots[a]] = total[a]


@wp.kernel
def sum_partials(partials: wp.array2d(dtype=wp.float64), slots: wp.vec4i, count: int, scalars: wp.array(dtype=wp.float64)):
    """scalars[slots[a]] = sum over blocks of partials[slots[a], :] for a < count (PARTIALS).
    Launched tiled, one block: the finished sums a full-grid kernel reads next."""
    _block, lane = wp.tid()
    finish_sums(partials, slots, count, scalars, lane)


@wp.kernel
def sum_cells(stride: int, n: wp.vec3i, a: Flat, partials: wp.array2d(dtype=wp.float64), slot: int):
    """partials[slot, block] = the block's sum of a (launched tiled; PARTIALS)."""
    block, lane = wp.tid()
    value = wp.float64(0.0)
    for index in range(block * wp.block_dim() + lane, n[0] * n[1] * n[2], stride):
        value += wp.float64(a[index])
    total = block_sum(value)
    if lane == 0:
        partials[slot, block] = total


@wp.kernel
def begin_solve(
    stride: int,
    n: wp.vec3i,
    warm_start: int,
    beta_x: Flat,
    beta_y: Flat,
    beta_z: Flat,
    x0: FlatD,
    b: Flat,
    q: Flat,
    scalars: wp.array(dtype=wp.float64),
    partials: wp.array2d(dtype=wp.float64),
):
    """b -= mean(b) (projects b onto the range of A); |b|^2; for a warm start q = A x0 and the
    dots x0.b, x0.A x0 that scale it. Launched tiled; the sums go to ``partials`` (PARTIALS)."""
    block, lane = wp.tid()
    count = n[0] * n[1] * n[2]
    mean = float(scalars[S_SUM_B] / wp.float64(count))
    bb = wp.float64(0.0)
    xb = wp.float64(0.0)
    xax = wp.float64(0.0)
    for index in range(block * wp.block_dim() + lane, count, stride):
        bc = b[index] - mean
        b[index] = bc
        bb += wp.float64(bc) * wp.float64(bc)
        if warm_start != 0:
            ax = apply_poisson(x0, beta_x, beta_y, beta_z, stencil_of(index, n))
            q[index] = float(ax)
            xb += x0[index] * wp.float64(bc)
            xax += x0[index] * ax
    bb = block_sum(bb)
    xb = block_sum(xb)
    xax = block_sum(xax)
    if lane == 0:
        partials[S_BB_NEXT, block] = bb
        partials[S_XB, block] = xb
        partials[S_XAX, block] = xax


@wp.kernel
def start_solve(
    stride: int,
    n: wp.vec3i,
    warm_start: int,
    jacobi: int,
    x0: FlatD,
    b: Flat,
    q: Flat,
    diag_inv: Flat,
    scalars: wp.array(dtype=wp.float64),
    partials: wp.array2d(dtype=wp.float64),
    # outputs
    x: FlatD,
    r: Flat,
):
    """x = s x0 with s = x0.b / x0.A x0 (0 for a cold start): the multiple of the last solution
    closest to the answer in the A-norm, so a warm start never does worse than a cold one;
    r = b - s A x0; reduces r.r, sum r, sum x (and r.z for Jacobi) into ``partials``. ``x`` may
    alias ``x0``. Launched tiled."""
    block, lane = wp.tid()
    rr = wp.float64(0.0)
    rz = wp.float64(0.0)
    rsum = wp.float64(0.0)
    xsum = wp.float64(0.0)
    s = wp.float64(0.0)
    if warm_start != 0 and scalars[S_XAX] > wp.float64(0.0):
        s = scalars[S_XB] / scalars[S_XAX]
    for index in range(block * wp.block_dim() + lane, n[0] * n[1] * n[2], stride):
        rc = b[index]
        if s != wp.float64(0.0):
            rc = float(wp.float64(rc) - s * wp.float64(q[index]))
        xc = s * x0[index]
        x[index] = xc
        r[index] = rc
        rr2 = wp.float64(rc) * wp.float64(rc)
        rr += rr2
        rsum += wp.float64(rc)
        xsum += xc
        if jacobi != 0:
            rz += rr2 * wp.float64(diag_inv[index])
    rr = block_sum(rr)
    rz = block_sum(rz)
    rsum = block_sum(rsum)
    xsum = block_sum(xsum)
    if lane == 0:
        partials[S_RR, block] = rr
        partials[S_RZ_NEXT, block] = rz
        partials[S_SUM_R, block] = rsum
        partials[S_SUM_X_NEXT, block] = xsum


@wp.func
def roll_residual_mean(n: wp.vec3i, scalars: wp.array(dtype=wp.float64)):
    """Mean of the r just reduced (S_SUM_R finished), for the preconditioner."""
    scalars[S_MEAN_R] = scalars[S_SUM_R] / wp.float64(n[0] * n[1] * n[2])


@wp.func
def roll_solution_sum(scalars: wp.array(dtype=wp.float64)):
    """Sum of the x just written (S_SUM_X_NEXT finished; the final one after the loop)."""
    scalars[S_SUM_X] = scalars[S_SUM_X_NEXT]


@wp.kernel
def init_scalars(
    n: wp.vec3i,
    tolerance_sq: wp.float64,
    max_iterations: int,
    partials: wp.array2d(dtype=wp.float64),
    scalars: wp.array(dtype=wp.float64),
    counters: wp.array(dtype=wp.int32),
    keep_going: wp.array(dtype=wp.int32),
):
    """One block, before the loop: finishes start_solve's sums (PARTIALS); convergence flag of the
    initial guess, counters. Launched tiled, dim 1."""
    _block, lane = wp.tid()
    finish_sums(partials, wp.vec4i(S_RR, S_RZ_NEXT, S_SUM_R, S_SUM_X_NEXT), 4, scalars, lane)
    if lane != 0:
        return
    scalars[S_BB] = scalars[S_BB_NEXT]
    rr = scalars[S_RR]
    scalars[S_RR_INIT] = rr
    scalars[S_RR_LAST] = rr
    scalars[S_RZ] = scalars[S_RZ_NEXT]
    scalars[S_RZ_OLD] = wp.float64(0.0)
    scalars[S_RZ_CROSS_LAST] = wp.float64(0.0)
    roll_residual_mean(n, scalars)
    roll_solution_sum(scalars)  # x = s x0 is the answer if no iteration runs
    counters[C_ITER] = 0
    counters[C_SOLVES] = counters[C_SOLVES] + 1
    go = 1
    if rr <= tolerance_sq * scalars[S_BB] or max_iterations <= 0:
        go = 0
    keep_going[0] = go


@wp.kernel
def dot_rz(stride: int, n: wp.vec3i, r: Flat, z: Flat, partials: wp.array2d(dtype=wp.float64)):
    """partials[S_RZ, block] = the block's r.z (multigrid-preconditioned CG). Launched tiled."""
    block, lane = wp.tid()
    value = wp.float64(0.0)
    for index in range(block * wp.block_dim() + lane, n[0] * n[1] * n[2], stride):
        value += wp.float64(r[index]) * wp.float64(z[index])
    total = block_sum(value)
    if lane == 0:
        partials[S_RZ, block] = total


@wp.kernel
def update_direction(jacobi: int, r: Flat, z: Flat, diag_inv: Flat, scalars: wp.array(dtype=wp.float64), p: Flat):
    """p = z + beta p, beta = (r.z - r.z_old) / (r.z)_old (flexible CG; 0 on the first iteration);
    z = r / diag for Jacobi. Launched over the cells."""
    c = wp.tid()
    beta = float(0.0)
    if scalars[S_RZ_OLD] > wp.float64(0.0):
        beta = float((scalars[S_RZ] - scalars[S_RZ_CROSS_LAST]) / scalars[S_RZ_OLD])
    zc = float(0.0)
    if jacobi != 0:
        zc = r[c] * diag_inv[c]
    else:
        zc = z[c]
    p[c] = zc + beta * p[c]


@wp.kernel
def apply_operator_dot(
    stride: int, n: wp.vec3i, beta_x: Flat, beta_y: Flat, beta_z: Flat, p: Flat, partials: wp.array2d(dtype=wp.float64), q: Flat
):
    """q = A p and partials[S_PQ, block] = the block's p.q. Launched tiled."""
    block, lane = wp.tid()
    value = wp.float64(0.0)
    for index in range(block * wp.block_dim() + lane, n[0] * n[1] * n[2], stride):
        qc = apply_poisson(p, beta_x, beta_y, beta_z, stencil_of(index, n))
        q[index] = float(qc)
        value += wp.float64(p[index]) * qc
    total = block_sum(value)
    if lane == 0:
        partials[S_PQ, block] = total


@wp.kernel
def update_solution(
    stride: int,
    n: wp.vec3i,
    jacobi: int,
    p: Flat,
    q: Flat,
    z: Flat,
    diag_inv: Flat,
    scalars: wp.array(dtype=wp.float64),
    partials: wp.array2d(dtype=wp.float64),
    x: FlatD,
    r: Flat,
):
    """alpha = r.z / p.Ap; x += alpha p; r -= alpha q; reduces r.r, r_new.z_old (flexible CG),
    sum r, sum x and, for Jacobi, the next r.z into ``partials``. ``z`` is the multigrid z (unused
    for Jacobi). Launched tiled."""
    block, lane = wp.tid()
    rr = wp.float64(0.0)
    rz = wp.float64(0.0)
    rz_cross = wp.float64(0.0)
    rsum = wp.float64(0.0)
    xsum = wp.float64(0.0)
    alpha = wp.float64(0.0)
    if scalars[S_PQ] > wp.float64(0.0):
        alpha = scalars[S_RZ] / scalars[S_PQ]
    for index in range(block * wp.block_dim() + lane, n[0] * n[1] * n[2], stride):
        xc = x[index] + alpha * wp.float64(p[index])
        x[index] = xc
        xsum += xc
        r_old = r[index]
        rc = r_old - float(alpha) * q[index]
        r[index] = rc
        rr2 = wp.float64(rc) * wp.float64(rc)
        rr += rr2
        rsum += wp.float64(rc)
        if jacobi != 0:
            dinv = wp.float64(diag_inv[index])
            rz += rr2 * dinv
            rz_cross += wp.float64(rc) * wp.float64(r_old) * dinv
        else:
            rz_cross += wp.float64(rc) * wp.float64(z[index])
    rr = block_sum(rr)
    rz = block_sum(rz)
    rz_cross = block_sum(rz_cross)
    rsum = block_sum(rsum)
    xsum = block_sum(xsum)
    if lane == 0:
        partials[S_RR, block] = rr
        partials[S_RZ_NEXT, block] = rz
        partials[S_RZ_CROSS, block] = rz_cross
        partials[S_SUM_R, block] = rsum
        partials[S_SUM_X_NEXT, block] = xsum


@wp.kernel
def replace_residual(
    stride: int,
    n: wp.vec3i,
    jacobi: int,
    tolerance_sq: wp.float64,
    beta_x: Flat,
    beta_y: Flat,
    beta_z: Flat,
    b: Flat,
    x: FlatD,
    diag_inv: Flat,
    scalars: wp.array(dtype=wp.float64),
    partials: wp.array2d(dtype=wp.float64),
    r: Flat,
):
    """Once the recursive residual has converged (S_RR finished just before): r = b - A x, reducing
    |r|^2 (and r.r/diag for Jacobi) into ``partials``. Launched tiled; the test is uniform, so
    blocks return whole before any tile operation (and leave their partials of the last check)."""
    if scalars[S_RR] > tolerance_sq * scalars[S_BB]:
        return
    block, lane = wp.tid()
    rr = wp.float64(0.0)
    rz = wp.float64(0.0)
    for index in range(block * wp.block_dim() + lane, n[0] * n[1] * n[2], stride):
        rc = wp.float64(b[index]) - apply_poisson(x, beta_x, beta_y, beta_z, stencil_of(index, n))
        r[index] = float(rc)
        rr += rc * rc
        if jacobi != 0:
            rz += rc * rc * wp.float64(diag_inv[index])
    rr = block_sum(rr)
    rz = block_sum(rz)
    if lane == 0:
        partials[S_RR_TRUE, block] = rr
        partials[S_RZ_TRUE, block] = rz


@wp.kernel
def iterate_scalars(
    n: wp.vec3i,
    tolerance_sq: wp.float64,
    max_iterations: int,
    partials: wp.array2d(dtype=wp.float64),
    scalars: wp.array(dtype=wp.float64),
    counters: wp.array(dtype=wp.int32),
    keep_going: wp.array(dtype=wp.int32),
):
    """One block, end of an iteration: finishes update_solution's other sums (and replace_residual's
    when it ran; PARTIALS); convergence test |r|^2 <= tol^2 |b|^2 on the device, on the true
    residual once the recursive one passes (replace_residual); iteration count; r.z and the means
    rolled over for the next iteration. Launched tiled, dim 1."""
    _block, lane = wp.tid()
    finish_sums(partials, wp.vec4i(S_RZ_NEXT, S_RZ_CROSS, S_SUM_R, S_SUM_X_NEXT), 4, scalars, lane)
    limit = tolerance_sq * scalars[S_BB]
    rr = scalars[S_RR]  # finished before replace_residual; every lane reads the same, so the branch is uniform
    checked = rr <= limit  # replace_residual has put the true residual in r and its sums in partials
    if checked:
        finish_sums(partials, wp.vec4i(S_RR_TRUE, S_RZ_TRUE, 0, 0), 2, scalars, lane)
    if lane != 0:
        return
    it = counters[C_ITER] + 1
    counters[C_ITER] = it
    counters[C_TOTAL_ITER] = counters[C_TOTAL_ITER] + 1
    pq = scalars[S_PQ]
    if checked:
        rr = scalars[S_RR_TRUE]
    converged = rr <= limit
    scalars[S_RR_LAST] = rr
    go = 1
    if converged:
        go = 0
    elif it >= max_iterations or pq <= wp.float64(0.0) or not wp.isfinite(rr):
        go = 0
        counters[C_UNCONVERGED] = counters[C_UNCONVERGED] + 1
    scalars[S_RZ_OLD] = scalars[S_RZ]
    scalars[S_RZ_CROSS_LAST] = scalars[S_RZ_CROSS]
    if checked:
        # r now holds the true residual: continue from it (no restart), with its r.z (Jacobi;
        # multigrid recomputes r.z after the V-cycle) and its mean, which is zero to round-off
        counters[C_RESTARTS] = counters[C_RESTARTS] + wp.where(converged, 0, 1)
        scalars[S_RZ] = scalars[S_RZ_TRUE]
        scalars[S_MEAN_R] = wp.float64(0.0)
    else:
        scalars[S_RZ] = scalars[S_RZ_NEXT]
        roll_residual_mean(n, scalars)
    roll_solution_sum(scalars)
    keep_going[0] = go


@wp.kernel
def remove_mean_and_accumulate(
    n: wp.vec3i, has_pressure: int, scalars: wp.array(dtype=wp.float64), x: FlatD, pressure_in: Flat, pressure_out: Flat
):
    """x -= mean(x) (fixes the free constant of the pure-Neumann solution; the sum comes from the
    kernel that last wrote x); if ``has_pressure``, p^{n+1} = p^n + x. ``pressure_out`` may alias
    ``pressure_in``. Launched over the cells."""
    c = wp.tid()
    xc = x[c] - scalars[S_SUM_X] / wp.float64(n[0] * n[1] * n[2])
    x[c] = xc
    if has_pressure != 0:
        pressure_out[c] = float(wp.float64(pressure_in[c]) + xc)
