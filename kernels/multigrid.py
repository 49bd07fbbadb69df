"""Geometric multigrid V-cycle for the pressure operator of pressure.py, used as a CG preconditioner.

Hierarchy. Cell-centred coarsening: coarse cell I covers fine cells 2I and 2I+1 along each axis;
a fine dimension n gives ceil(n/2) coarse cells (an odd n leaves the last coarse cell half
outside the box: the missing fine cells count as solid, beta = 0). Every level uses the same
operator A_l x = sum_f beta^l_f (x_c - x_nb), with face coefficients coarsened from the density:

    beta^{l+1}_F = (1/4) * mean of the four fine beta_f on coarse face F
                 = (1/16) * sum of the fine beta_f on F (missing fine faces count 0),

the mean being the coarse face's 1/rho and 1/4 = (h_l / h_{l+1})^2 the scaling that keeps every
level an approximation of the same h_0^2 div(beta grad) (so no level factors elsewhere).

Transfers. P: cell-centred trilinear interpolation (weights 3/4, 1/4 per axis; the coarse value
is mirrored at walls, so P reproduces constants); R = P^T / 8 (full weighting). With R a multiple
of P^T, and the smoother applied in reverse order after the coarse correction (red-black
Gauss-Seidel: red then black before, black then red after; the coarsest level does an odd,
palindromic red-black-...-red sequence, in one thread), the V-cycle is a symmetric operator: a
valid CG preconditioner. Every level solves for a correction from zero, so the first red sweep is fused
with zeroing ("from_zero").
"""

import warp as wp

from .pressure import S_MEAN_R, apply_poisson, neighbour_sum_and_diagonal

wp.set_module_options({"enable_backward": False})

Array3 = wp.array3d(dtype=wp.float32)


@wp.func
def fine_face_sum(beta: Array3, fi: int, fj: int, fk: int, di: int, dj: int, dk: int) -> float:
    """Sum of fine face coefficients beta[fi + a di, fj + b dj, fk + c dk] for a, b, c in {0, 1}
    restricted to the two transverse axes (d* = 1) and to indices inside the array."""
    s = float(0.0)
    for a in range(2):
        for b in range(2):
            for c in range(2):
                if (a == 0 or di == 1) and (b == 0 or dj == 1) and (c == 0 or dk == 1):
                    i = fi + a
                    j = fj + b
                    k = fk + c
                    if i < beta.shape[0] and j < beta.shape[1] and k < beta.shape[2]:
                        s += beta[i, j, k]
    return s


@wp.kernel
def coarsen_coefficients(
    fine_x: Array3, fine_y: Array3, fine_z: Array3, coarse_x: Array3, coarse_y: Array3, coarse_z: Array3
):
    """beta^{l+1} from beta^l on all three face families. Launched over (ncx+1, ncy+1, ncz+1)."""
    I, J, K = wp.tid()
    # x-faces: coarse face I sits on fine face 2I; its four fine faces span 2J..2J+1, 2K..2K+1
    if J < coarse_x.shape[1] and K < coarse_x.shape[2]:
        s = float(0.0)
        if 2 * I < fine_x.shape[0]:
            s = fine_face_sum(fine_x, 2 * I, 2 * J, 2 * K, 0, 1, 1)
        coarse_x[I, J, K] = s / 16.0
    if I < coarse_y.shape[0] and K < coarse_y.shape[2]:
        s = float(0.0)
        if 2 * J < fine_y.shape[1]:
            s = fine_face_sum(fine_y, 2 * I, 2 * J, 2 * K, 1, 0, 1)
        coarse_y[I, J, K] = s / 16.0
    if I < coarse_z.shape[0] and J < coarse_z.shape[1]:
        s = float(0.0)
        if 2 * K < fine_z.shape[2]:
            s = fine_face_sum(fine_z, 2 * I, 2 * J, 2 * K, 1, 1, 0)
        coarse_z[I, J, K] = s / 16.0


@wp.func
def relax_cell(color: int, from_zero: int, beta_x: Array3, beta_y: Array3, beta_z: Array3, b: Array3, x: Array3, i: int, j: int, k: int):
    """Red-black Gauss-Seidel at cell (i, j, k) for the half sweep of ``color``: a cell of that
    colour gets x_c = (b_c + sum beta x_nb) / sum beta; with ``from_zero`` the neighbours count as 0
    and a cell of the other colour is zeroed (the first sweep of a correction that starts from 0)."""
    if (i + j + k) % 2 == color:
        sd = neighbour_sum_and_diagonal(x, beta_x, beta_y, beta_z, i, j, k)
        value = float(0.0)
        if sd[1] > 0.0:
            if from_zero != 0:
                value = b[i, j, k] / sd[1]
            else:
                value = (b[i, j, k] + sd[0]) / sd[1]
        x[i, j, k] = value
    elif from_zero != 0:
        x[i, j, k] = 0.0


@wp.kernel
def smooth_red_black(
    color: int, from_zero: int, beta_x: Array3, beta_y: Array3, beta_z: Array3, b: Array3, x: Array3
):
    """One Gauss-Seidel half sweep (relax_cell). Launched over (nx, ny, ceil(nz/2)): each thread
    owns cells k = 2 kh and 2 kh + 1, one of each colour."""
    i, j, kh = wp.tid()
    for s in range(2):
        k = 2 * kh + s
        if k < x.shape[2]:
            relax_cell(color, from_zero, beta_x, beta_y, beta_z, b, x, i, j, k)


@wp.kernel
def residual(beta_x: Array3, beta_y: Array3, beta_z: Array3, b: Array3, x: Array3, r: Array3):
    """r = b - A x."""
    i, j, k = wp.tid()
    r[i, j, k] = b[i, j, k] - float(apply_poisson(x, beta_x, beta_y, beta_z, i, j, k))


@wp.func
def coarse_pair(i: int, coarse_count: int) -> wp.vec2i:
    """The two coarse cells interpolated to fine cell ``i`` along one axis: the one containing i
    (weight 3/4) and its neighbour on i's side (weight 1/4), clamped at walls (mirror)."""
    own = i // 2
    return wp.vec2i(own, wp.clamp(own + 2 * (i % 2) - 1, 0, coarse_count - 1))


@wp.func
def prolongation_weight(i: int, coarse: int, coarse_count: int) -> float:
    """Entry (i, coarse) of the 1D prolongation (both weights land on one cell at a wall)."""
    pair = coarse_pair(i, coarse_count)
    weight = float(0.0)
    if pair[0] == coarse:
        weight += 0.75
    if pair[1] == coarse:
        weight += 0.25
    return weight


@wp.func
def restriction_weights(coarse: int, fine_count: int, coarse_count: int) -> wp.vec4:
    """Weights of fine cells 2 coarse - 1 .. 2 coarse + 2 in coarse cell ``coarse`` along one axis
    (the column of the 1D prolongation; 0 outside the array)."""
    weights = wp.vec4(0.0)
    for a in range(4):
        i = 2 * coarse - 1 + a
        if i >= 0 and i < fine_count:
            weights[a] = prolongation_weight(i, coarse, coarse_count)
    return weights


@wp.kernel
def restrict_residual(remove_mean: int, scalars: wp.array(dtype=wp.float64), r_fine: Array3, b_coarse: Array3):
    """b_coarse = R (r_fine - m) with R = P^T / 8: a 4x4x4 gather over fine cells 2I-1 .. 2I+2.
    On the finest level (``remove_mean``) m is the mean of CG's residual (float32 round-off: the
    exact residual has mean 0), so every coarse level gets a consistent right-hand side; otherwise
    the sweeps would amplify the mean by up to 4^levels into z's constant mode and spoil r.z."""
    I, J, K = wp.tid()
    m = float(0.0)
    if remove_mean != 0:
        m = float(scalars[S_MEAN_R])
    wi = restriction_weights(I, r_fine.shape[0], b_coarse.shape[0])
    wj = restriction_weights(J, r_fine.shape[1], b_coarse.shape[1])
    wk = restriction_weights(K, r_fine.shape[2], b_coarse.shape[2])
    s = float(0.0)
    for a in range(4):
        if wi[a] > 0.0:
            for b in range(4):
                if wj[b] > 0.0:
                    for c in range(4):
                        if wk[c] > 0.0:
                            s += wi[a] * wj[b] * wk[c] * (r_fine[2 * I - 1 + a, 2 * J - 1 + b, 2 * K - 1 + c] - m)
    b_coarse[I, J, K] = 0.125 * s


@wp.kernel
def prolong_add(x_coarse: Array3, x_fine: Array3):
    """x_fine += P x_coarse (trilinear, 8 coarse neighbours)."""
    i, j, k = wp.tid()
    nc = wp.vec3i(x_coarse.shape[0], x_coarse.shape[1], x_coarse.shape[2])
    ci = coarse_pair(i, nc[0])
    cj = coarse_pair(j, nc[1])
    ck = coarse_pair(k, nc[2])
    weights = wp.vec2(0.75, 0.25)
    s = float(0.0)
    for a in range(2):
        for b in range(2):
            for c in range(2):
                s += weights[a] * weights[b] * weights[c] * x_coarse[ci[a], cj[b], ck[c]]
    x_fine[i, j, k] = x_fine[i, j, k] + s


@wp.func
def remove_mean(a: Array3):
    """a -= mean(a), serially (one thread; the coarsest level is a few cells)."""
    total = float(0.0)
    for i in range(a.shape[0]):
        for j in range(a.shape[1]):
            for k in range(a.shape[2]):
                total += a[i, j, k]
    mean = total / float(a.shape[0] * a.shape[1] * a.shape[2])
    for i in range(a.shape[0]):
        for j in range(a.shape[1]):
            for k in range(a.shape[2]):
                a[i, j, k] = a[i, j, k] - mean


@wp.func
def half_sweep_serial(color: int, from_zero: int, beta_x: Array3, beta_y: Array3, beta_z: Array3, b: Array3, x: Array3):
    """smooth_red_black over the whole (tiny) array in one thread."""
    for i in range(x.shape[0]):
        for j in range(x.shape[1]):
            for k in range(x.shape[2]):
                relax_cell(color, from_zero, beta_x, beta_y, beta_z, b, x, i, j, k)


@wp.kernel
def solve_coarsest(pairs: int, beta_x: Array3, beta_y: Array3, beta_z: Array3, b: Array3, x: Array3):
    """One thread, the whole coarsest solve as one graph node (as separate launches it was
    2 pairs + 3 nodes, and a small node costs ~2.4 us inside a graph on the H100): x = Pi G Pi b with Pi the projection off the constants and G the palindromic
    red-black sequence red (from zero), then ``pairs`` x (black, red). Pi on both sides makes the
    solve consistent, so float32 round-off in the mean of r is not amplified (the coarsest diagonal
    is 4^-L times the fine one), and keeps it symmetric."""
    remove_mean(b)
    half_sweep_serial(0, 1, beta_x, beta_y, beta_z, b, x)
    for _ in range(pairs):
        half_sweep_serial(1, 0, beta_x, beta_y, beta_z, b, x)
        half_sweep_serial(0, 0, beta_x, beta_y, beta_z, b, x)
    remove_mean(x)
