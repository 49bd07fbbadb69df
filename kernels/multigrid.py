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

Three launch layouts of the same V-cycle (PressureOptions.multigrid_layout; docs/BENCHMARKS.md, liquid
solver, for the node and byte counts):

- "separate": one kernel per half sweep, residual, restriction and prolongation on every level and a
  one-thread coarsest solve (7 graph nodes per level).
- "fused": the same arithmetic in fewer launches, from the same @wp.func pieces. (a) The two half
  sweeps from zero are one kernel: a black cell's red neighbours are b / diag, computed on the fly
  (``NB_FROM_ZERO``). (b) Prolongation and the first post-smoothing half sweep are one kernel: after
  P x_coarse is added, the black sweep overwrites every black cell from its red neighbours, so only
  the red cells' prolonged values are ever read, and they are formed on the fly (``NB_PROLONGED``);
  the next red sweep overwrites the red cells. (c) The finest level's last red sweep reduces
  CG's r.z (``smooth_red_black_dot``). (d) The coarse end of the hierarchy (levels of a few thousand
  cells, launch-bound) runs as one block of threads (``coarse_vcycle``), its phases separated by
  block barriers instead of graph nodes. Each cell value is computed by the same operations in the
  same order as in "separate", so on the CPU both layouts give the same bits. Measured slower than
  "separate" on the H100 and H200: (a)-(c) cost more in the kernels than they save, and each phase
  of (d) is a global-memory round trip on one SM, as dear as the graph node it replaces.
- "shared": the separate kernels above the block, and the coarse end as one block whose level data
  (the three beta, b, x and r of every level) live in shared memory for the whole block V-cycle
  (``shared_coarse_vcycle``): the coefficients and the top level's b are loaded once
  per call, the top level's x is written back at the end, and in between a phase is a few
  shared-memory accesses per cell and a barrier. The block runs the same ``block_vcycle`` as (d),
  on the same cell functions, so on the CPU this layout too gives the separate layout's bits.
"""

import math

import warp as wp

from .pressure import S_MEAN_R, S_RZ, apply_poisson, block_sum, cell_of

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


# how a Gauss-Seidel update reads its neighbours' values
NB_STORED = wp.constant(0)  # x[nb] as stored
NB_FROM_ZERO = wp.constant(1)  # what a red half sweep from zero gives nb: b[nb] / diag[nb]
NB_PROLONGED = wp.constant(2)  # x[nb] + (P x_coarse)[nb]: the prolongation not yet added to x

# what a smoothing phase does to the cells it visits (smooth_cell)
PHASE_HALF_SWEEP = wp.constant(0)  # cells of ``color`` from stored neighbours (with from_zero: the first, zeroing one)
PHASE_FROM_ZERO_PAIR = wp.constant(1)  # red then black half sweep from zero, in one pass
PHASE_PROLONGED_BLACK = wp.constant(2)  # x += P x_coarse, then the black half sweep, in one pass (red cells untouched)


@wp.func
def diagonal(beta_x: Array3, beta_y: Array3, beta_z: Array3, i: int, j: int, k: int) -> float:
    """sum_f beta_f over the six faces of cell (i, j, k) (the order gauss_seidel_value sums them in)."""
    return beta_x[i, j, k] + beta_x[i + 1, j, k] + beta_y[i, j, k] + beta_y[i, j + 1, k] + beta_z[i, j, k] + beta_z[i, j, k + 1]


@wp.func
def from_zero_value(beta_x: Array3, beta_y: Array3, beta_z: Array3, b: Array3, i: int, j: int, k: int) -> float:
    """b_c / diag_c: a Gauss-Seidel update whose neighbours are all 0 (0 for a cell without open faces)."""
    d = diagonal(beta_x, beta_y, beta_z, i, j, k)
    value = float(0.0)
    if d > 0.0:
        value = b[i, j, k] / d
    return value


@wp.func
def neighbour_value(
    neighbours: int, beta_x: Array3, beta_y: Array3, beta_z: Array3, b: Array3, x_coarse: Array3, x: Array3, i: int, j: int, k: int
) -> float:
    """x at cell (i, j, k) as a neighbour's update reads it (NB_* above)."""
    if neighbours == NB_FROM_ZERO:
        return from_zero_value(beta_x, beta_y, beta_z, b, i, j, k)
    value = x[i, j, k]
    if neighbours == NB_PROLONGED:
        value = value + prolongation(x_coarse, i, j, k)
    return value


@wp.func
def gauss_seidel_value(
    neighbours: int, beta_x: Array3, beta_y: Array3, beta_z: Array3, b: Array3, x_coarse: Array3, x: Array3, i: int, j: int, k: int
) -> float:
    """x_c = (b_c + sum_f beta_f x_nb(f)) / sum_f beta_f, the neighbours read as ``neighbours`` says
    (0 for a cell without open faces). Wall faces have beta = 0: the clamped index there reads a
    finite value that is multiplied by 0. Every layout and phase
    evaluates it with the same operations in the same order, so they round alike."""
    nx = x.shape[0]
    ny = x.shape[1]
    nz = x.shape[2]
    bw = beta_x[i, j, k]
    be = beta_x[i + 1, j, k]
    bs = beta_y[i, j, k]
    bn = beta_y[i, j + 1, k]
    bb = beta_z[i, j, k]
    bt = beta_z[i, j, k + 1]
    s = (
        bw * neighbour_value(neighbours, beta_x, beta_y, beta_z, b, x_coarse, x, wp.max(i - 1, 0), j, k)
        + be * neighbour_value(neighbours, beta_x, beta_y, beta_z, b, x_coarse, x, wp.min(i + 1, nx - 1), j, k)
        + bs * neighbour_value(neighbours, beta_x, beta_y, beta_z, b, x_coarse, x, i, wp.max(j - 1, 0), k)
        + bn * neighbour_value(neighbours, beta_x, beta_y, beta_z, b, x_coarse, x, i, wp.min(j + 1, ny - 1), k)
        + bb * neighbour_value(neighbours, beta_x, beta_y, beta_z, b, x_coarse, x, i, j, wp.max(k - 1, 0))
        + bt * neighbour_value(neighbours, beta_x, beta_y, beta_z, b, x_coarse, x, i, j, wp.min(k + 1, nz - 1))
    )
    d = bw + be + bs + bn + bb + bt
    value = float(0.0)
    if d > 0.0:
        value = (b[i, j, k] + s) / d
    return value


@wp.func
def smooth_cell(
    phase: int, color: int, from_zero: int, beta_x: Array3, beta_y: Array3, beta_z: Array3, b: Array3, x_coarse: Array3, x: Array3, i: int, j: int, k: int
):
    """One smoothing phase (PHASE_* above) at cell (i, j, k). Red = even i + j + k. A phase writes
    only cells whose new value reads cells it does not write, so cells may go in any order."""
    red = (i + j + k) % 2 == 0
    if phase == PHASE_FROM_ZERO_PAIR:
        if red:
            x[i, j, k] = from_zero_value(beta_x, beta_y, beta_z, b, i, j, k)
        else:
            x[i, j, k] = gauss_seidel_value(NB_FROM_ZERO, beta_x, beta_y, beta_z, b, x_coarse, x, i, j, k)
    elif phase == PHASE_PROLONGED_BLACK:
        if not red:
            x[i, j, k] = gauss_seidel_value(NB_PROLONGED, beta_x, beta_y, beta_z, b, x_coarse, x, i, j, k)
    elif (i + j + k) % 2 == color:
        if from_zero != 0:
            x[i, j, k] = from_zero_value(beta_x, beta_y, beta_z, b, i, j, k)
        else:
            x[i, j, k] = gauss_seidel_value(NB_STORED, beta_x, beta_y, beta_z, b, x_coarse, x, i, j, k)
    elif from_zero != 0:
        x[i, j, k] = 0.0


def make_smooth(phase: int):
    """A smoothing kernel for one PHASE_* (wp.static: each phase compiles only its own branch).
    Launched over (nx, ny, ceil(nz/2)): each thread owns cells k = 2 kh and 2 kh + 1, one of each
    colour. ``x_coarse`` is read by PHASE_PROLONGED_BLACK only (pass any array otherwise)."""

    @wp.kernel(enable_backward=False, module="unique")
    def smooth(color: int, from_zero: int, beta_x: Array3, beta_y: Array3, beta_z: Array3, b: Array3, x_coarse: Array3, x: Array3):
        i, j, kh = wp.tid()
        for s in range(2):
            k = 2 * kh + s
            if k < x.shape[2]:
                smooth_cell(wp.static(phase), color, from_zero, beta_x, beta_y, beta_z, b, x_coarse, x, i, j, k)

    return smooth


smooth_red_black = make_smooth(PHASE_HALF_SWEEP)
"""One Gauss-Seidel half sweep of ``color`` (with ``from_zero``: the first, the other colour zeroed)."""
smooth_from_zero_pair = make_smooth(PHASE_FROM_ZERO_PAIR)
"""Both half sweeps from zero (red, black) of pre-smoothing: one pass instead of two."""
smooth_prolonged_black = make_smooth(PHASE_PROLONGED_BLACK)
"""x += P x_coarse and the black half sweep of post-smoothing: one pass instead of two."""


@wp.kernel
def smooth_red_black_dot(
    stride: int, n: wp.vec3i, color: int, beta_x: Array3, beta_y: Array3, beta_z: Array3, b: Array3, x: Array3, partials: wp.array2d(dtype=wp.float64)
):
    """The finest level's last half sweep (b = CG's r, x = z) and partials[S_RZ, block] = the
    block's r.z in the same pass (pressure.py, PARTIALS): a thread reads z at a cell of the other
    colour (final already) or at the cell it has just updated. Launched tiled with a grid stride over
    the cells (the order of pressure.dot_rz)."""
    block, lane = wp.tid()
    value = wp.float64(0.0)
    for index in range(block * wp.block_dim() + lane, n[0] * n[1] * n[2], stride):
        c = cell_of(index, n)
        smooth_cell(PHASE_HALF_SWEEP, color, 0, beta_x, beta_y, beta_z, b, x, x, c[0], c[1], c[2])
        value += wp.float64(b[c[0], c[1], c[2]]) * wp.float64(x[c[0], c[1], c[2]])
    total = block_sum(value)
    if lane == 0:
        partials[S_RZ, block] = total


@wp.func
def residual_value(beta_x: Array3, beta_y: Array3, beta_z: Array3, b: Array3, x: Array3, i: int, j: int, k: int) -> float:
    """(b - A x) at cell (i, j, k)."""
    return b[i, j, k] - float(apply_poisson(x, beta_x, beta_y, beta_z, i, j, k))


@wp.kernel
def residual(beta_x: Array3, beta_y: Array3, beta_z: Array3, b: Array3, x: Array3, r: Array3):
    """r = b - A x."""
    i, j, k = wp.tid()
    r[i, j, k] = residual_value(beta_x, beta_y, beta_z, b, x, i, j, k)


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


@wp.func
def restriction(r_fine: Array3, mean: float, coarse_shape: wp.vec3i, I: int, J: int, K: int) -> float:
    """(R (r_fine - mean)) at coarse cell (I, J, K), R = P^T / 8: a 4x4x4 gather over fine cells
    2I-1 .. 2I+2."""
    wi = restriction_weights(I, r_fine.shape[0], coarse_shape[0])
    wj = restriction_weights(J, r_fine.shape[1], coarse_shape[1])
    wk = restriction_weights(K, r_fine.shape[2], coarse_shape[2])
    s = float(0.0)
    for a in range(4):
        if wi[a] > 0.0:
            for b in range(4):
                if wj[b] > 0.0:
                    for c in range(4):
                        if wk[c] > 0.0:
                            s += wi[a] * wj[b] * wk[c] * (r_fine[2 * I - 1 + a, 2 * J - 1 + b, 2 * K - 1 + c] - mean)
    return 0.125 * s


@wp.kernel
def restrict_residual(remove_mean: int, scalars: wp.array(dtype=wp.float64), r_fine: Array3, b_coarse: Array3):
    """b_coarse = R (r_fine - m). On the finest level (``remove_mean``) m is the mean of CG's
    residual (float32 round-off: the exact residual has mean 0), so every coarse level gets a
    consistent right-hand side; otherwise the sweeps would amplify the mean by up to 4^levels into
    z's constant mode and spoil r.z."""
    I, J, K = wp.tid()
    m = float(0.0)
    if remove_mean != 0:
        m = float(scalars[S_MEAN_R])
    b_coarse[I, J, K] = restriction(r_fine, m, wp.vec3i(b_coarse.shape[0], b_coarse.shape[1], b_coarse.shape[2]), I, J, K)


@wp.func
def prolongation(x_coarse: Array3, i: int, j: int, k: int) -> float:
    """(P x_coarse) at fine cell (i, j, k): trilinear over 8 coarse neighbours."""
    ci = coarse_pair(i, x_coarse.shape[0])
    cj = coarse_pair(j, x_coarse.shape[1])
    ck = coarse_pair(k, x_coarse.shape[2])
    weights = wp.vec2(0.75, 0.25)
    s = float(0.0)
    for a in range(2):
        for b in range(2):
            for c in range(2):
                s += weights[a] * weights[b] * weights[c] * x_coarse[ci[a], cj[b], ck[c]]
    return s


@wp.kernel
def prolong_add(x_coarse: Array3, x_fine: Array3):
    """x_fine += P x_coarse (trilinear, 8 coarse neighbours)."""
    i, j, k = wp.tid()
    x_fine[i, j, k] = x_fine[i, j, k] + prolongation(x_coarse, i, j, k)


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
                smooth_cell(PHASE_HALF_SWEEP, color, from_zero, beta_x, beta_y, beta_z, b, x, x, i, j, k)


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


# --- the coarse end of the hierarchy in one block (fused and shared layouts) ----------------------
#
# The block's levels (levels[_block_start:] of fluid.PressureSolver) live in one packed float32
# buffer, in the order coarse_end_packing gives: the three beta of every level and the top level's
# b first (what the shared layout loads), then x, r and the lower levels' b (what the block computes
# itself). Each level's arrays are wp.array views of that buffer, built in the kernel from its base
# address and the level's offsets (``packed_level``): in global memory for "fused", in a shared
# tile for "shared". So one V-cycle function (``block_vcycle``) and the same @wp.func cell pieces as
# the separate kernels serve both, and in shared memory a thread reads and writes cells with plain
# loads and stores (tile element writes, t[i] = v and tile_scatter_masked, carry a block barrier
# each: warp/native/tile.h tile_element_assign, tile_scatter_masked); the phases are separated by
# block_barrier as before.

PACK_GRANULE = 128
"""The packed buffer holds a multiple of this many float32, so coarse ends of nearly the same size
share one compiled shared-layout kernel (its tile size is a compile-time constant)."""

CPU_BLOCK_ARENA_BYTES = 256 * 1024
"""Warp's fixed per-block arena for shared tiles on the CPU (warp/native/tile.h, WP_MAX_CPU_SHARED)."""


@wp.struct
class Level:
    """One level's arrays for block_vcycle (``r`` is ``x`` on the coarsest level, where it is unused)."""

    beta_x: Array3
    beta_y: Array3
    beta_z: Array3
    b: Array3
    x: Array3
    r: Array3


@wp.struct
class LevelLayout:
    """Where one block level's arrays lie in the packed buffer (offsets in float32 elements, from
    coarse_end_packing) and its cells per axis."""

    shape: wp.vec3i
    beta_x: int
    beta_y: int
    beta_z: int
    b: int
    x: int
    r: int


LEVEL_ARRAYS = ("beta_x", "beta_y", "beta_z", "b", "x", "r")


def level_array_shape(name: str, shape: tuple[int, int, int]) -> tuple[int, int, int]:
    """Shape of a level's array ``name`` (LEVEL_ARRAYS): cells, or one more face along its axis for beta."""
    axis = {"beta_x": 0, "beta_y": 1, "beta_z": 2}.get(name)
    return tuple(n + (1 if a == axis else 0) for a, n in enumerate(shape))


def coarse_end_packing(shapes: list[tuple[int, int, int]]) -> tuple[list[dict], int]:
    """Offsets in the packed buffer of every array of the block's levels ``shapes`` (top level first),
    in float32 elements: the three beta of every level, then the top level's b (written by the
    restriction above the block): this part, everything before the top level's x, is what the
    shared layout copies in. Then the top level's x (copied back out for the prolongation above the
    block), its r, and each lower level's b, x, r, which the block computes from zero. The coarsest
    level's r is its x (no residual is formed there). The top level's x starts on a 16-byte
    boundary and is padded to whole 16-byte vectors, so both copies use vector loads and stores
    (block_copy). Returns (offsets per level: name -> offset, buffer size, a multiple of PACK_GRANULE)."""
    offsets = [{} for _ in shapes]
    cursor = 0

    def place(level: int, name: str) -> None:
        nonlocal cursor
        offsets[level][name] = cursor
        cursor += math.prod(level_array_shape(name, shapes[level]))

    def align_vector() -> None:
        nonlocal cursor
        cursor = -(-cursor // 4) * 4

    for level in range(len(shapes)):
        for name in ("beta_x", "beta_y", "beta_z"):
            place(level, name)
    place(0, "b")
    align_vector()  # the loaded part ends, and the top level's x starts, on a 16-byte boundary
    place(0, "x")
    align_vector()  # x goes out in whole 16-byte vectors
    last = len(shapes) - 1
    for level in range(len(shapes)):
        for name in ("r",) if level == 0 else ("b", "x", "r"):
            if name == "r" and level == last:
                offsets[level]["r"] = offsets[level]["x"]
            else:
                place(level, name)
    return offsets, -(-cursor // PACK_GRANULE) * PACK_GRANULE


def block_shared_bytes_limit(device, lanes: int) -> int:
    """Bytes of shared tiles one block may allocate: on CUDA the device's opt-in maximum per block
    (Warp raises a kernel's dynamic shared memory to what its tiles need, warp/_src/context.py
    configure_smem) less the 4 B per lane of Warp's static tile allocator (tile.h smem_base); on the
    CPU Warp's fixed block arena."""
    if device.is_cuda:
        return device.max_shared_memory_per_block - 4 * lanes
    return CPU_BLOCK_ARENA_BYTES


@wp.func_native("WP_TILE_SYNC();")
def block_barrier():
    """__syncthreads on CUDA (shared and global writes of the block before it are visible to the
    block after it); on the CPU the cooperative-block barrier, a no-op for a one-lane block."""
    ...


@wp.func_native("return (uint64_t)(t.data.ptr);")
def shared_address(t: wp.tile(dtype=wp.float32, shape=tuple[int, ...])) -> wp.uint64:
    """Address of a shared tile's first element (a generic address on CUDA, so wp.array views of it
    compile to ordinary loads and stores; the block's arena on the CPU, the same for every lane)."""
    ...


@wp.func
def packed_array(base: wp.uint64, offset: int, nx: int, ny: int, nz: int) -> Array3:
    """The (nx, ny, nz) float32 array at element ``offset`` of the packed buffer at ``base``."""
    return wp.array(ptr=base + wp.uint64(4 * offset), shape=(nx, ny, nz), dtype=wp.float32)


@wp.func
def packed_level(base: wp.uint64, layout: LevelLayout) -> Level:
    """The views of one level's arrays in the packed buffer at ``base``."""
    n = layout.shape
    level = Level()
    level.beta_x = packed_array(base, layout.beta_x, n[0] + 1, n[1], n[2])
    level.beta_y = packed_array(base, layout.beta_y, n[0], n[1] + 1, n[2])
    level.beta_z = packed_array(base, layout.beta_z, n[0], n[1], n[2] + 1)
    level.b = packed_array(base, layout.b, n[0], n[1], n[2])
    level.x = packed_array(base, layout.x, n[0], n[1], n[2])
    level.r = packed_array(base, layout.r, n[0], n[1], n[2])
    return level


# The block phases below take a level's LevelLayout (9 integers) and build the views they use
# themselves, so no array descriptors (~10 registers each) stay live from one phase to the next.


@wp.func
def block_smooth(phase: int, color: int, from_zero: int, base: wp.uint64, layout: LevelLayout, coarse_layout: LevelLayout, lane: int, lanes: int):
    """smooth_cell over the level, the block's lanes striding over its cells; then a barrier.
    ``coarse_layout``: the next coarser level (x_coarse of PHASE_PROLONGED_BLACK; any level otherwise)."""
    level = packed_level(base, layout)
    x_coarse = packed_level(base, coarse_layout).x
    n = layout.shape
    for index in range(lane, n[0] * n[1] * n[2], lanes):
        c = cell_of(index, n)
        smooth_cell(phase, color, from_zero, level.beta_x, level.beta_y, level.beta_z, level.b, x_coarse, level.x, c[0], c[1], c[2])
    block_barrier()


@wp.func
def block_residual_and_restrict(base: wp.uint64, layout: LevelLayout, coarse_layout: LevelLayout, lane: int, lanes: int):
    """fine.r = fine.b - A fine.x; barrier; coarse.b = R fine.r; barrier."""
    fine = packed_level(base, layout)
    n = layout.shape
    for index in range(lane, n[0] * n[1] * n[2], lanes):
        c = cell_of(index, n)
        fine.r[c[0], c[1], c[2]] = residual_value(fine.beta_x, fine.beta_y, fine.beta_z, fine.b, fine.x, c[0], c[1], c[2])
    block_barrier()
    b_coarse = packed_level(base, coarse_layout).b
    nc = coarse_layout.shape
    for index in range(lane, nc[0] * nc[1] * nc[2], lanes):
        c = cell_of(index, nc)
        b_coarse[c[0], c[1], c[2]] = restriction(fine.r, 0.0, nc, c[0], c[1], c[2])
    block_barrier()


@wp.func
def block_vcycle(base: wp.uint64, layouts: wp.array(dtype=LevelLayout), sweeps: int, coarsest_pairs: int, lane: int, lanes: int):
    """x of the top level = the V-cycle of the packed levels (``layouts``, top first) applied to its
    b, by the block's lanes: the same phases as the separate kernels (pre-smoothing, residual,
    restriction down; the projected coarsest solve; prolongation and post-smoothing up), each over
    the level's cells with the lanes striding, separated by block barriers instead of graph nodes.
    For the coarse end of the hierarchy, where every phase is a few thousand cells or fewer. The top
    level is never the finest, so no mean is removed before restriction (restrict_residual does
    that once, on the finest)."""
    last = layouts.shape[0] - 1
    for l in range(last):
        fine = layouts[l]
        block_smooth(PHASE_FROM_ZERO_PAIR, 0, 0, base, fine, fine, lane, lanes)
        for _s in range(sweeps - 1):
            block_smooth(PHASE_HALF_SWEEP, 0, 0, base, fine, fine, lane, lanes)
            block_smooth(PHASE_HALF_SWEEP, 1, 0, base, fine, fine, lane, lanes)
        block_residual_and_restrict(base, fine, layouts[l + 1], lane, lanes)
    # coarsest: Pi G Pi b as in solve_coarsest, the half sweeps spread over the lanes
    coarsest = layouts[last]
    if lane == 0:
        remove_mean(packed_level(base, coarsest).b)
    block_barrier()
    block_smooth(PHASE_HALF_SWEEP, 0, 1, base, coarsest, coarsest, lane, lanes)
    for _p in range(coarsest_pairs):
        block_smooth(PHASE_HALF_SWEEP, 1, 0, base, coarsest, coarsest, lane, lanes)
        block_smooth(PHASE_HALF_SWEEP, 0, 0, base, coarsest, coarsest, lane, lanes)
    if lane == 0:
        remove_mean(packed_level(base, coarsest).x)
    block_barrier()
    for step in range(last):
        fine = layouts[last - 1 - step]
        block_smooth(PHASE_PROLONGED_BLACK, 1, 0, base, fine, layouts[last - step], lane, lanes)
        block_smooth(PHASE_HALF_SWEEP, 0, 0, base, fine, fine, lane, lanes)
        for _s in range(sweeps - 1):
            block_smooth(PHASE_HALF_SWEEP, 1, 0, base, fine, fine, lane, lanes)
            block_smooth(PHASE_HALF_SWEEP, 0, 0, base, fine, fine, lane, lanes)


COARSE_BLOCK_MAX_LANES = 512
"""Threads of the coarse-end block on CUDA (its __launch_bounds__, so the compiler keeps the
registers within what a 512-thread block may use)."""


@wp.kernel(launch_bounds=COARSE_BLOCK_MAX_LANES)
def coarse_vcycle(packed: wp.array(dtype=wp.float32), layouts: wp.array(dtype=LevelLayout), sweeps: int, coarsest_pairs: int):
    """Fused layout: block_vcycle on the packed levels in global memory, in one block (launched
    tiled, dim 1). Measured (docs/BENCHMARKS.md, runs 3 and 4): each phase is a global-memory round
    trip on one SM plus a barrier, ~2.4 us, what the graph node it replaces costs."""
    _block, lane = wp.tid()
    block_vcycle(wp.uint64(packed.ptr), layouts, sweeps, coarsest_pairs, lane, wp.block_dim())


@wp.func
def block_copy(source: wp.uint64, destination: wp.uint64, count: int, lane: int, lanes: int):
    """``count`` float32, rounded up to whole 16-byte vectors, from ``source`` to ``destination``
    (both 16-byte aligned: coarse_end_packing places and pads what is copied), the lanes striding."""
    vectors = (count + 3) // 4
    src = wp.array(ptr=source, shape=(vectors,), dtype=wp.vec4)
    dst = wp.array(ptr=destination, shape=(vectors,), dtype=wp.vec4)
    for i in range(lane, vectors, lanes):
        dst[i] = src[i]


SHARED_BLOCK_LANES = 384
"""Default threads of the shared layout's block on CUDA. Its kernel is compiled with launch bounds
equal to its lanes; ptxas (sm_90) then gives it 168 registers and no spills at 384 lanes, 254 at
256, while at 512 lanes (128 registers) the block V-cycle spilled ~50 values per thread, the
partial sums of the restriction's unrolled 4x4x4 gather among them."""


def make_shared_coarse_vcycle(floats: int, lanes: int):
    """Shared layout: a kernel that runs block_vcycle with the packed levels in a shared tile of
    ``floats`` float32 (tile shapes are compile-time constants, so one kernel per size, and per block
    size ``lanes``, its launch bounds: use shared_coarse_vcycle, which caches them). The part before
    the top level's x (the coefficients and the top level's b) is copied in; after the V-cycle the
    top level's x goes back to global memory for the prolongation above the block. The other
    levels' x, b and r never leave the block. (Loading through a register tile, wp.tile_load, made
    ptxas spill ~500 B per thread: 18 addresses per lane held across the load; a strided 16-byte
    copy needs a few registers.)"""

    @wp.kernel(enable_backward=False, module="unique", launch_bounds=lanes)
    def shared_coarse_vcycle_kernel(packed: wp.array(dtype=wp.float32), layouts: wp.array(dtype=LevelLayout), sweeps: int, coarsest_pairs: int):
        _block, lane = wp.tid()
        block_lanes = wp.block_dim()
        storage = wp.tile_empty(shape=floats, dtype=wp.float32, storage="shared")
        base = shared_address(storage)
        top = layouts[0]
        block_copy(wp.uint64(packed.ptr), base, top.x, lane, block_lanes)
        block_barrier()
        block_vcycle(base, layouts, sweeps, coarsest_pairs, lane, block_lanes)
        # the V-cycle's last phase ended with a barrier: x is final for every lane
        n = top.shape
        offset = wp.uint64(4 * top.x)
        block_copy(base + offset, wp.uint64(packed.ptr) + offset, n[0] * n[1] * n[2], lane, block_lanes)

    return shared_coarse_vcycle_kernel


_shared_coarse_vcycle_kernels: dict[tuple[int, int], wp.Kernel] = {}


def shared_coarse_vcycle(floats: int, lanes: int):
    """The shared-layout kernel for a packed buffer of ``floats`` float32 run by ``lanes`` threads (cached)."""
    key = (floats, lanes)
    if key not in _shared_coarse_vcycle_kernels:
        _shared_coarse_vcycle_kernels[key] = make_shared_coarse_vcycle(floats, lanes)
    return _shared_coarse_vcycle_kernels[key]
