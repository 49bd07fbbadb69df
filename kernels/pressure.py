"""Pressure: matrix-free variable-coefficient 7-point operator and preconditioned CG kernels.

The scaled pressure equation on the cells of the MAC grid (see grid.py):

    (A phi)_c = sum over the six faces f of c of beta_f (phi_c - phi_nb(f)) = b_c,
    beta_f = 1 / rho_face^{n+1} on interior faces, 0 on walls (homogeneous Neumann),
    b_c = -h^2 div(u~)_c / dt,

i.e. A = -h^2 div(beta grad). A is symmetric positive semi-definite; its null space is the
constants (pure Neumann), so b is projected onto the range (mean removed) and the solution's
mean is removed. With phi solved, h^2 div(u)_c = -dt r_c for the corrected velocity: the
relative residual |r|/|b| is the ratio of the divergence left to the divergence of u~.

Precision. The solution phi is float64 and the operator is evaluated in float64; r, p, q, the
preconditioner and the coefficients are float32; every dot product is accumulated in float64 (block
sums of float64 tiles, then one float64 atomic per block) and alpha, beta stay float64 on the
device. Why: the exact solution rounded to float32 already has a relative residual of ~eps N^2 /
pi^2 |x|/|b| for smooth right-hand sides (measured 1e-6 at 16^3, 6e-6 at 32^3, ~1e-4 expected at
the seed's 152 x 152 x 37), so a float32 phi cannot show 1e-6. r, p, q may stay float32 because
each is only ever perturbed relative to its own size.

CG layout (one solve; all scalars live on the device, so the loop runs under wp.capture_while):
    sum_cells(b)                      -> S_SUM_B
    begin_solve    b -= mean(b); |b|^2; warm start: q = A x0, x0.b, x0.A x0
    start_solve    x = s x0 (s = x0.b / x0.A x0, the A-norm-optimal multiple); r = b - s q
    init_scalars   convergence flag, counters
    loop body:     [z = M r (multigrid) ; dot_rz]  update_direction  apply_operator_dot
                   update_solution  replace_residual  iterate_scalars
In the fused multigrid layout (multigrid.py) the V-cycle's last half sweep accumulates r.z and
dot_rz is not launched. The Jacobi preconditioner is fused: z = r / diag is formed inside
update_direction and the next r.z inside update_solution, so Jacobi-PCG costs three full-grid
kernels per iteration (plus the mostly idle replace_residual and the one-thread iterate_scalars).

Flexible (Polak-Ribiere) CG: beta = (r_{k+1}.z_{k+1} - r_{k+1}.z_k) / (r_k.z_k). For an exactly
symmetric fixed M it equals the usual r_{k+1}.z_{k+1} / r_k.z_k (r_{k+1}.z_k = 0), but it stays
convergent when M is slightly non-symmetric, which a float32 V-cycle is at the 1e-7 level: with the
usual formula MG-PCG diverged once pushed below ~1e-8 at 16^3. The extra dot is fused into
update_solution (z_k and r_k are still at hand there). The loop also stops, flagged unconverged, on
a breakdown (p.Ap <= 0 or a non-finite r.r). (|r|_2 itself may grow for a while: CG minimises the
A-norm of the error, and with density ratios of 1000 the 2-norm of r can rise 100-fold early on.)

Residual replacement: the recursive r drifts from b - A x by float32 round-off of the updates,
~eps times the largest |r| seen; that is negligible for the oil case but made the true residual 13x
the recursive one at a density ratio of 1000. So when the recursion reports convergence,
replace_residual overwrites r with the true residual b - A x (from the float64 x) and its norm
decides: stop, or continue from it (residual replacement, van der Vorst & Ye 2000: the recurrences
go on with the replaced r; restarting with beta = 0 instead cost Jacobi-PCG 21 restarts and +7%
iterations on the seed's first-step solve). It is launched every iteration and returns at once
unless the recursive residual has converged (each thread reads that from the finished r.r), so the
check costs one matvec per solve, not an extra iteration.
"""

from typing import Any

import warp as wp

wp.set_module_options({"enable_backward": False})

Array3 = wp.array3d(dtype=wp.float32)
Array3d = wp.array3d(dtype=wp.float64)

# slots of the float64 scalar buffer
S_RZ = wp.constant(0)  # r.z of the current iteration
S_RZ_OLD = wp.constant(1)  # r.z of the previous iteration (0 before the first)
S_RZ_NEXT = wp.constant(2)  # r.z accumulated by update_solution (Jacobi)
S_PQ = wp.constant(3)  # p.Ap
S_RR = wp.constant(4)  # r.r being accumulated
S_BB = wp.constant(5)  # |b|^2 after mean removal, of the current (last) solve
S_SUM_B = wp.constant(6)  # sum of b before mean removal
S_XB = wp.constant(7)  # x0.b (warm start)
S_XAX = wp.constant(8)  # x0.A x0 (warm start)
S_SUM_X = wp.constant(9)  # sum of the solution of the last iteration (mean removal at the end)
S_RR_LAST = wp.constant(10)  # r.r after the last iteration
S_RR_INIT = wp.constant(11)  # r.r of the initial guess
S_SUM_R = wp.constant(12)  # sum of r being accumulated
S_MEAN_R = wp.constant(13)  # mean of the current r: float32 round-off, removed before restriction
S_RZ_CROSS = wp.constant(14)  # r_{k+1}.z_k accumulated by update_solution (flexible CG)
S_RZ_CROSS_LAST = wp.constant(15)  # r_k.z_{k-1}, used by update_direction
S_RR_TRUE = wp.constant(16)  # |b - A x|^2, accumulated when the recursion reports convergence
S_RZ_TRUE = wp.constant(17)  # its r.z for Jacobi
S_SUM_X_NEXT = wp.constant(18)  # sum of x being accumulated (start_solve, update_solution)
S_BB_NEXT = wp.constant(19)  # |b|^2 being accumulated by begin_solve
SCALAR_COUNT = 20

# slots of the int32 counter buffer
C_ITER = wp.constant(0)  # iterations of the current (last) solve
C_UNCONVERGED = wp.constant(1)  # solves that stopped at max_iterations (sticky)
C_SOLVES = wp.constant(2)  # solves run (sticky)
C_TOTAL_ITER = wp.constant(3)  # iterations summed over all solves (sticky)
C_RESTARTS = wp.constant(4)  # restarts from the true residual (sticky)
COUNTER_COUNT = 5


# --- operator ------------------------------------------------------------------------------


@wp.func
def apply_poisson(x: wp.array3d(dtype=Any), beta_x: Array3, beta_y: Array3, beta_z: Array3, i: int, j: int, k: int) -> wp.float64:
    """(A x)_c = sum_f beta_f (x_c - x_nb) in float64, summed as differences: for the smooth fields
    CG and multigrid produce, diag * x_c - sum beta x_nb would cancel and lose ~log10(6 / lambda_min)
    digits (in float32 enough to stall CG near 1e-6). ``x`` is float32 or float64."""
    nx = x.shape[0]
    ny = x.shape[1]
    nz = x.shape[2]
    xc = wp.float64(x[i, j, k])
    return (
        wp.float64(beta_x[i, j, k]) * (xc - wp.float64(x[wp.max(i - 1, 0), j, k]))
        + wp.float64(beta_x[i + 1, j, k]) * (xc - wp.float64(x[wp.min(i + 1, nx - 1), j, k]))
        + wp.float64(beta_y[i, j, k]) * (xc - wp.float64(x[i, wp.max(j - 1, 0), k]))
        + wp.float64(beta_y[i, j + 1, k]) * (xc - wp.float64(x[i, wp.min(j + 1, ny - 1), k]))
        + wp.float64(beta_z[i, j, k]) * (xc - wp.float64(x[i, j, wp.max(k - 1, 0)]))
        + wp.float64(beta_z[i, j, k + 1]) * (xc - wp.float64(x[i, j, wp.min(k + 1, nz - 1)]))
    )


@wp.func
def cell_of(index: int, n: wp.vec3i) -> wp.vec3i:
    """Cell (i, j, k) of a C-order linear index."""
    return wp.vec3i(index // (n[1] * n[2]), (index // n[2]) % n[1], index % n[2])


@wp.func
def block_sum(value: wp.float64) -> wp.float64:
    """Sum of ``value`` over the threads of the block (float64 tile reduction). The reducing kernels
    are launched with a few blocks per SM and loop over cells with a grid stride, so each block
    reduces and issues its float64 atomics once, not once per 256 cells."""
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


@wp.kernel
def inverse_diagonal(beta_x: Array3, beta_y: Array3, beta_z: Array3, diag_inv: Array3):
    """1 / diag(A) per cell (Jacobi preconditioner); 0 for a cell without open faces."""
    i, j, k = wp.tid()
    d = beta_x[i, j, k] + beta_x[i + 1, j, k] + beta_y[i, j, k] + beta_y[i, j + 1, k] + beta_z[i, j, k] + beta_z[i, j, k + 1]
    inv = float(0.0)
    if d > 0.0:
        inv = 1.0 / d
    diag_inv[i, j, k] = inv


# --- CG ------------------------------------------------------------------------------------


# KNOWN. The four kernels that both read scalars and accumulate others (begin_solve, start_solve,
# update_solution, replace_residual) take the slots they read as a separate array ``known``. It is
# ``scalars`` itself normally; Warp's deterministic mode (warp_tumbler/determinism.py) refuses to
# compile a kernel that reads an array it also accumulates into with atomics (the reduction runs
# after the kernel, so a read would see another order), so there ``known`` is a copy of
# ``scalars`` taken by copy_scalars just before. The slots read and the slots accumulated are
# disjoint in each of the four, so the copy holds the same values: the results are the same.


@wp.kernel
def copy_scalars(scalars: wp.array(dtype=wp.float64), known: wp.array(dtype=wp.float64)):
    """known = scalars (one thread per slot): the read-only copy of KNOWN for deterministic mode."""
    i = wp.tid()
    known[i] = scalars[i]


@wp.kernel
def sum_cells(stride: int, n: wp.vec3i, a: Array3, scalars: wp.array(dtype=wp.float64), slot: int):
    """scalars[slot] += sum of a over all cells (launched tiled)."""
    block, lane = wp.tid()
    value = wp.float64(0.0)
    for index in range(block * wp.block_dim() + lane, n[0] * n[1] * n[2], stride):
        c = cell_of(index, n)
        value += wp.float64(a[c[0], c[1], c[2]])
    total = block_sum(value)
    if lane == 0:
        wp.atomic_add(scalars, slot, total)


@wp.kernel
def begin_solve(
    stride: int,
    n: wp.vec3i,
    warm_start: int,
    beta_x: Array3,
    beta_y: Array3,
    beta_z: Array3,
    x0: Array3d,
    b: Array3,
    q: Array3,
    known: wp.array(dtype=wp.float64),
    scalars: wp.array(dtype=wp.float64),
):
    """b -= mean(b) (projects b onto the range of A); |b|^2; for a warm start q = A x0 and the
    dots x0.b, x0.A x0 that scale it. Launched tiled. ``known``: the scalars read (see KNOWN)."""
    block, lane = wp.tid()
    count = n[0] * n[1] * n[2]
    mean = float(known[S_SUM_B] / wp.float64(count))
    bb = wp.float64(0.0)
    xb = wp.float64(0.0)
    xax = wp.float64(0.0)
    for index in range(block * wp.block_dim() + lane, count, stride):
        c = cell_of(index, n)
        bc = b[c[0], c[1], c[2]] - mean
        b[c[0], c[1], c[2]] = bc
        bb += wp.float64(bc) * wp.float64(bc)
        if warm_start != 0:
            ax = apply_poisson(x0, beta_x, beta_y, beta_z, c[0], c[1], c[2])
            q[c[0], c[1], c[2]] = float(ax)
            xb += x0[c[0], c[1], c[2]] * wp.float64(bc)
            xax += x0[c[0], c[1], c[2]] * ax
    bb = block_sum(bb)
    xb = block_sum(xb)
    xax = block_sum(xax)
    if lane == 0:
        wp.atomic_add(scalars, S_BB_NEXT, bb)
        wp.atomic_add(scalars, S_XB, xb)
        wp.atomic_add(scalars, S_XAX, xax)


@wp.kernel
def start_solve(
    stride: int,
    n: wp.vec3i,
    warm_start: int,
    jacobi: int,
    x0: Array3d,
    b: Array3,
    q: Array3,
    diag_inv: Array3,
    known: wp.array(dtype=wp.float64),
    scalars: wp.array(dtype=wp.float64),
    # outputs
    x: Array3d,
    r: Array3,
):
    """x = s x0 with s = x0.b / x0.A x0 (0 for a cold start): the multiple of the last solution
    closest to the answer in the A-norm, so a warm start never does worse than a cold one;
    r = b - s A x0; accumulates r.r, sum r, sum x (and r.z for Jacobi). ``x`` may alias ``x0``.
    Launched tiled. ``known``: the scalars read (see KNOWN)."""
    block, lane = wp.tid()
    rr = wp.float64(0.0)
    rz = wp.float64(0.0)
    rsum = wp.float64(0.0)
    xsum = wp.float64(0.0)
    s = wp.float64(0.0)
    if warm_start != 0 and known[S_XAX] > wp.float64(0.0):
        s = known[S_XB] / known[S_XAX]
    for index in range(block * wp.block_dim() + lane, n[0] * n[1] * n[2], stride):
        c = cell_of(index, n)
        rc = b[c[0], c[1], c[2]]
        if s != wp.float64(0.0):
            rc = float(wp.float64(rc) - s * wp.float64(q[c[0], c[1], c[2]]))
        xc = s * x0[c[0], c[1], c[2]]
        x[c[0], c[1], c[2]] = xc
        r[c[0], c[1], c[2]] = rc
        rr2 = wp.float64(rc) * wp.float64(rc)
        rr += rr2
        rsum += wp.float64(rc)
        xsum += xc
        if jacobi != 0:
            rz += rr2 * wp.float64(diag_inv[c[0], c[1], c[2]])
    rr = block_sum(rr)
    rz = block_sum(rz)
    rsum = block_sum(rsum)
    xsum = block_sum(xsum)
    if lane == 0:
        wp.atomic_add(scalars, S_RR, rr)
        wp.atomic_add(scalars, S_RZ_NEXT, rz)
        wp.atomic_add(scalars, S_SUM_R, rsum)
        wp.atomic_add(scalars, S_SUM_X_NEXT, xsum)


@wp.func
def roll_residual_mean(n: wp.vec3i, scalars: wp.array(dtype=wp.float64)):
    """Mean of the r just accumulated, for the preconditioner; resets the accumulator."""
    scalars[S_MEAN_R] = scalars[S_SUM_R] / wp.float64(n[0] * n[1] * n[2])
    scalars[S_SUM_R] = wp.float64(0.0)


@wp.func
def roll_solution_sum(scalars: wp.array(dtype=wp.float64)):
    """Sum of the x just written (the final one after the loop); resets the accumulator."""
    scalars[S_SUM_X] = scalars[S_SUM_X_NEXT]
    scalars[S_SUM_X_NEXT] = wp.float64(0.0)


@wp.kernel
def init_scalars(
    n: wp.vec3i,
    tolerance_sq: wp.float64,
    max_iterations: int,
    scalars: wp.array(dtype=wp.float64),
    counters: wp.array(dtype=wp.int32),
    keep_going: wp.array(dtype=wp.int32),
):
    """One thread, before the loop: convergence flag of the initial guess; resets accumulators
    (every slot a kernel accumulates into is reset by the scalar kernel that consumes it)."""
    scalars[S_BB] = scalars[S_BB_NEXT]
    scalars[S_BB_NEXT] = wp.float64(0.0)
    rr = scalars[S_RR]
    scalars[S_RR_INIT] = rr
    scalars[S_RR_LAST] = rr
    scalars[S_RZ] = scalars[S_RZ_NEXT]
    scalars[S_RZ_OLD] = wp.float64(0.0)
    scalars[S_RZ_NEXT] = wp.float64(0.0)
    scalars[S_RZ_CROSS] = wp.float64(0.0)
    scalars[S_RZ_CROSS_LAST] = wp.float64(0.0)
    scalars[S_RR] = wp.float64(0.0)
    scalars[S_PQ] = wp.float64(0.0)
    scalars[S_SUM_B] = wp.float64(0.0)
    scalars[S_XB] = wp.float64(0.0)
    scalars[S_XAX] = wp.float64(0.0)
    scalars[S_SUM_X] = wp.float64(0.0)
    roll_residual_mean(n, scalars)
    scalars[S_RR_TRUE] = wp.float64(0.0)
    scalars[S_RZ_TRUE] = wp.float64(0.0)
    counters[C_ITER] = 0
    counters[C_SOLVES] = counters[C_SOLVES] + 1
    go = 1
    if rr <= tolerance_sq * scalars[S_BB] or max_iterations <= 0:
        go = 0
    keep_going[0] = go


@wp.kernel
def dot_rz(stride: int, n: wp.vec3i, r: Array3, z: Array3, scalars: wp.array(dtype=wp.float64)):
    """scalars[S_RZ] += r.z (multigrid-preconditioned CG). Launched tiled."""
    block, lane = wp.tid()
    value = wp.float64(0.0)
    for index in range(block * wp.block_dim() + lane, n[0] * n[1] * n[2], stride):
        c = cell_of(index, n)
        value += wp.float64(r[c[0], c[1], c[2]]) * wp.float64(z[c[0], c[1], c[2]])
    total = block_sum(value)
    if lane == 0:
        wp.atomic_add(scalars, S_RZ, total)


@wp.kernel
def update_direction(jacobi: int, r: Array3, z: Array3, diag_inv: Array3, scalars: wp.array(dtype=wp.float64), p: Array3):
    """p = z + beta p, beta = (r.z - r.z_old) / (r.z)_old (flexible CG; 0 on the first iteration);
    z = r / diag for Jacobi."""
    i, j, k = wp.tid()
    beta = float(0.0)
    if scalars[S_RZ_OLD] > wp.float64(0.0):
        beta = float((scalars[S_RZ] - scalars[S_RZ_CROSS_LAST]) / scalars[S_RZ_OLD])
    zc = float(0.0)
    if jacobi != 0:
        zc = r[i, j, k] * diag_inv[i, j, k]
    else:
        zc = z[i, j, k]
    p[i, j, k] = zc + beta * p[i, j, k]


@wp.kernel
def apply_operator_dot(
    stride: int, n: wp.vec3i, beta_x: Array3, beta_y: Array3, beta_z: Array3, p: Array3, scalars: wp.array(dtype=wp.float64), q: Array3
):
    """q = A p and scalars[S_PQ] += p.q. Launched tiled."""
    block, lane = wp.tid()
    value = wp.float64(0.0)
    for index in range(block * wp.block_dim() + lane, n[0] * n[1] * n[2], stride):
        c = cell_of(index, n)
        qc = apply_poisson(p, beta_x, beta_y, beta_z, c[0], c[1], c[2])
        q[c[0], c[1], c[2]] = float(qc)
        value += wp.float64(p[c[0], c[1], c[2]]) * qc
    total = block_sum(value)
    if lane == 0:
        wp.atomic_add(scalars, S_PQ, total)


@wp.kernel
def update_solution(
    stride: int,
    n: wp.vec3i,
    jacobi: int,
    p: Array3,
    q: Array3,
    z: Array3,
    diag_inv: Array3,
    known: wp.array(dtype=wp.float64),
    scalars: wp.array(dtype=wp.float64),
    x: Array3d,
    r: Array3,
):
    """alpha = r.z / p.Ap; x += alpha p; r -= alpha q; accumulates r.r, r_new.z_old (flexible CG),
    sum r, sum x and, for Jacobi, the next r.z. ``z`` is the multigrid z (unused for Jacobi). Launched tiled.
    ``known``: the scalars read (see KNOWN)."""
    block, lane = wp.tid()
    rr = wp.float64(0.0)
    rz = wp.float64(0.0)
    rz_cross = wp.float64(0.0)
    rsum = wp.float64(0.0)
    xsum = wp.float64(0.0)
    alpha = wp.float64(0.0)
    if known[S_PQ] > wp.float64(0.0):
        alpha = known[S_RZ] / known[S_PQ]
    for index in range(block * wp.block_dim() + lane, n[0] * n[1] * n[2], stride):
        c = cell_of(index, n)
        xc = x[c[0], c[1], c[2]] + alpha * wp.float64(p[c[0], c[1], c[2]])
        x[c[0], c[1], c[2]] = xc
        xsum += xc
        r_old = r[c[0], c[1], c[2]]
        rc = r_old - float(alpha) * q[c[0], c[1], c[2]]
        r[c[0], c[1], c[2]] = rc
        rr2 = wp.float64(rc) * wp.float64(rc)
        rr += rr2
        rsum += wp.float64(rc)
        if jacobi != 0:
            dinv = wp.float64(diag_inv[c[0], c[1], c[2]])
            rz += rr2 * dinv
            rz_cross += wp.float64(rc) * wp.float64(r_old) * dinv
        else:
            rz_cross += wp.float64(rc) * wp.float64(z[c[0], c[1], c[2]])
    rr = block_sum(rr)
    rz = block_sum(rz)
    rz_cross = block_sum(rz_cross)
    rsum = block_sum(rsum)
    xsum = block_sum(xsum)
    if lane == 0:
        wp.atomic_add(scalars, S_RR, rr)
        wp.atomic_add(scalars, S_RZ_NEXT, rz)
        wp.atomic_add(scalars, S_RZ_CROSS, rz_cross)
        wp.atomic_add(scalars, S_SUM_R, rsum)
        wp.atomic_add(scalars, S_SUM_X_NEXT, xsum)


@wp.kernel
def replace_residual(
    stride: int,
    n: wp.vec3i,
    jacobi: int,
    tolerance_sq: wp.float64,
    beta_x: Array3,
    beta_y: Array3,
    beta_z: Array3,
    b: Array3,
    x: Array3d,
    diag_inv: Array3,
    known: wp.array(dtype=wp.float64),
    scalars: wp.array(dtype=wp.float64),
    r: Array3,
):
    """Once the recursive residual has converged: r = b - A x, accumulating |r|^2 (and r.r/diag for
    Jacobi). Launched tiled; the test is uniform, so blocks return whole before any tile operation.
    ``known``: the scalars read (see KNOWN)."""
    if known[S_RR] > tolerance_sq * known[S_BB]:
        return
    block, lane = wp.tid()
    rr = wp.float64(0.0)
    rz = wp.float64(0.0)
    for index in range(block * wp.block_dim() + lane, n[0] * n[1] * n[2], stride):
        c = cell_of(index, n)
        rc = wp.float64(b[c[0], c[1], c[2]]) - apply_poisson(x, beta_x, beta_y, beta_z, c[0], c[1], c[2])
        r[c[0], c[1], c[2]] = float(rc)
        rr += rc * rc
        if jacobi != 0:
            rz += rc * rc * wp.float64(diag_inv[c[0], c[1], c[2]])
    rr = block_sum(rr)
    rz = block_sum(rz)
    if lane == 0:
        wp.atomic_add(scalars, S_RR_TRUE, rr)
        wp.atomic_add(scalars, S_RZ_TRUE, rz)


@wp.kernel
def iterate_scalars(
    n: wp.vec3i,
    tolerance_sq: wp.float64,
    max_iterations: int,
    scalars: wp.array(dtype=wp.float64),
    counters: wp.array(dtype=wp.int32),
    keep_going: wp.array(dtype=wp.int32),
):
    """One thread, end of an iteration: convergence test |r|^2 <= tol^2 |b|^2 on the device, on the
    true residual once the recursive one passes (replace_residual); iteration count; accumulators
    rolled over for the next iteration."""
    it = counters[C_ITER] + 1
    counters[C_ITER] = it
    counters[C_TOTAL_ITER] = counters[C_TOTAL_ITER] + 1
    limit = tolerance_sq * scalars[S_BB]
    rr = scalars[S_RR]
    pq = scalars[S_PQ]
    checked = rr <= limit  # replace_residual has put the true residual in r and S_RR_TRUE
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
        scalars[S_SUM_R] = wp.float64(0.0)
    else:
        scalars[S_RZ] = scalars[S_RZ_NEXT]
        roll_residual_mean(n, scalars)
    scalars[S_RR] = wp.float64(0.0)
    scalars[S_PQ] = wp.float64(0.0)
    scalars[S_RZ_NEXT] = wp.float64(0.0)
    scalars[S_RZ_CROSS] = wp.float64(0.0)
    scalars[S_RR_TRUE] = wp.float64(0.0)
    scalars[S_RZ_TRUE] = wp.float64(0.0)
    roll_solution_sum(scalars)
    keep_going[0] = go


@wp.kernel
def remove_mean_and_accumulate(
    n: wp.vec3i, has_pressure: int, scalars: wp.array(dtype=wp.float64), x: Array3d, pressure_in: Array3, pressure_out: Array3
):
    """x -= mean(x) (fixes the free constant of the pure-Neumann solution; the sum comes from the
    kernel that last wrote x); if ``has_pressure``, p^{n+1} = p^n + x. ``pressure_out`` may alias
    ``pressure_in``."""
    i, j, k = wp.tid()
    xc = x[i, j, k] - scalars[S_SUM_X] / wp.float64(n[0] * n[1] * n[2])
    x[i, j, k] = xc
    if has_pressure != 0:
        pressure_out[i, j, k] = float(wp.float64(pressure_in[i, j, k]) + xc)
