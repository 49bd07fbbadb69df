"""Geometric multigrid V-cycle for the pressure operator of pressure.py, used as a CG preconditioner.

Hierarchy: cell-centred coarsening (coarse cell I covers fine cells 2I and 2I+1 per axis, a fine
dimension n gives ceil(n/2)); every level has the operator of pressure.py with face coefficients

    beta^{l+1}_F = (1/16) * sum of the fine beta_f on coarse face F (missing fine faces count 0),

so no level factors appear elsewhere. Transfers: P cell-centred trilinear (3/4, 1/4 per axis,
mirrored at walls), R = P^T / 8. Red-black Gauss-Seidel before the coarse correction and in reverse
order after it, and a palindromic sequence on the coarsest level, make the V-cycle symmetric: a
valid CG preconditioner. docs/METHOD.md section 3 has the derivation.

Two launch layouts of the same V-cycle (PressureOptions.multigrid_layout; docs/BENCHMARKS.md, liquid
solver, for the node and byte counts):

- "separate": one kernel per half sweep, residual, restriction and prolongation on every level and a
  one-thread coarsest solve (7 graph nodes per level with V(1,1)).
- "shared": the separate kernels above the block, and the coarse end as one block whose level data
  (the three beta, b, x and r of every level) live in shared memory for the whole block V-cycle
  (``shared_coarse_vcycle``). The block runs the separate kernels' passes on the same cell
  functions, so on the CPU both layouts give the same bits.
"""

import math

import warp as wp

from .pressure import S_MEAN_R, Flat, Stencil, apply_poisson, cell_index, cell_of, diagonal, stencil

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


# Every cell function below indexes flat (C-order) arrays through pressure.Stencil: one base index
# and constant offsets: the same bits as 3D indexing, and faster (docs/BENCHMARKS.md, liquid
# solver). A smoothing or residual kernel runs one thread per
# pair of cells k = 2 kh, 2 kh + 1 of a column, one of each colour: a half sweep updates only its
# own colour's cell of the pair (``colour_cell``).


@wp.func
def from_zero_value(beta_x: Flat, beta_y: Flat, beta_z: Flat, b: Flat, s: Stencil) -> float:
    """b_c / diag_c: a Gauss-Seidel update whose neighbours are all 0 (0 for a cell without open faces)."""
    d = diagonal(beta_x, beta_y, beta_z, s)
    value = float(0.0)
    if d > 0.0:
        value = b[s.cell] / d
    return value


@wp.func
def gauss_seidel_value(beta_x: Flat, beta_y: Flat, beta_z: Flat, b: Flat, x: Flat, s: Stencil) -> float:
    """x_c = (b_c + sum_f beta_f x_nb(f)) / sum_f beta_f (0 for a cell without open faces). Wall faces
    have beta = 0, so the clamped neighbour read there is multiplied by 0 (pressure.Stencil)."""
    bw = beta_x[s.x_low]
    be = beta_x[s.x_high]
    bs = beta_y[s.y_low]
    bn = beta_y[s.y_high]
    bb = beta_z[s.z_low]
    bt = beta_z[s.z_high]
    total = bw * x[s.west] + be * x[s.east] + bs * x[s.south] + bn * x[s.north] + bb * x[s.bottom] + bt * x[s.top]
    d = bw + be + bs + bn + bb + bt
    value = float(0.0)
    if d > 0.0:
        value = (b[s.cell] + total) / d
    return value


@wp.func
def pair_count(n: wp.vec3i) -> int:
    """Threads of a smoothing or residual pass over an ``n`` grid: one per pair of cells along k."""
    return n[0] * n[1] * ((n[2] + 1) // 2)


@wp.func
def colour_cell(pair: int, n: wp.vec3i, colour: int) -> wp.vec4i:
    """(i, j, k, k_other) of pair ``pair``: k its cell of ``colour`` (red = even i + j + k), k_other
    the other one; either may be nz (no cell) in the last pair of an odd nz."""
    half = (n[2] + 1) // 2
    column = pair // half
    kh = pair - column * half
    i = column // n[1]
    j = column - i * n[1]
    offset = (i + j + colour) % 2
    return wp.vec4i(i, j, 2 * kh + offset, 2 * kh + 1 - offset)


@wp.func
def half_sweep_pair(n: wp.vec3i, colour: int, from_zero: int, beta_x: Flat, beta_y: Flat, beta_z: Flat, b: Flat, x: Flat, pair: int):
    """The Gauss-Seidel half sweep of ``colour`` at one pair: its cell of that colour updated from
    its neighbours (of the other colour, which nobody writes in this pass, so pairs go in any order);
    with ``from_zero``, the first half sweep of a level that starts from x = 0: b / diag, and the
    other cell zeroed."""
    c = colour_cell(pair, n, colour)
    if from_zero != 0 and c[3] < n[2]:
        x[cell_index(n, c[0], c[1], c[3])] = 0.0
    if c[2] < n[2]:
        s = stencil(n, c[0], c[1], c[2])
        if from_zero != 0:
            x[s.cell] = from_zero_value(beta_x, beta_y, beta_z, b, s)
        else:
            x[s.cell] = gauss_seidel_value(beta_x, beta_y, beta_z, b, x, s)


@wp.func
def residual_pair(n: wp.vec3i, beta_x: Flat, beta_y: Flat, beta_z: Flat, b: Flat, x: Flat, r: Flat, pair: int):
    """r = b - A x at one pair, for x just out of a black half sweep: the red cell's residual in
    full, the black cell's 0. A black cell was just solved exactly from its (red) neighbours, so its
    residual is 0 in exact arithmetic (float32 round-off otherwise): writing 0 keeps the V-cycle the
    same linear operator and halves the pass. A cell without
    open faces would keep b there; the hierarchy has none (the coarsest level is 2 x 2 x 1)."""
    c = colour_cell(pair, n, 0)
    if c[3] < n[2]:
        r[cell_index(n, c[0], c[1], c[3])] = 0.0
    if c[2] < n[2]:
        s = stencil(n, c[0], c[1], c[2])
        r[s.cell] = b[s.cell] - float(apply_poisson(x, beta_x, beta_y, beta_z, s))


@wp.kernel
def smooth_red_black(n: wp.vec3i, colour: int, from_zero: int, beta_x: Flat, beta_y: Flat, beta_z: Flat, b: Flat, x: Flat):
    """One Gauss-Seidel half sweep of ``colour`` (with ``from_zero``: the first, the other colour
    zeroed). Launched over pair_count(n)."""
    half_sweep_pair(n, colour, from_zero, beta_x, beta_y, beta_z, b, x, wp.tid())


@wp.kernel
def residual_after_black(n: wp.vec3i, beta_x: Flat, beta_y: Flat, beta_z: Flat, b: Flat, x: Flat, r: Flat):
    """r = b - A x after a black half sweep (residual_pair). Launched over pair_count(n)."""
    residual_pair(n, beta_x, beta_y, beta_z, b, x, r, wp.tid())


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
def restriction(r_fine: Flat, fine_shape: wp.vec3i, mean: float, coarse_shape: wp.vec3i, I: int, J: int, K: int) -> float:
    """(R (r_fine - mean)) at coarse cell (I, J, K), R = P^T / 8: a 4x4x4 gather over fine cells
    2I-1 .. 2I+2. Taps outside the array have weight 0 and read a clamped (finite) cell, so the loop
    has no branch (the same bits as skipping them, and faster: docs/BENCHMARKS.md, liquid solver)."""
    wi = restriction_weights(I, fine_shape[0], coarse_shape[0])
    wj = restriction_weights(J, fine_shape[1], coarse_shape[1])
    wk = restriction_weights(K, fine_shape[2], coarse_shape[2])
    plane = fine_shape[1] * fine_shape[2]
    s = float(0.0)
    for a in range(4):
        row_i = wp.clamp(2 * I - 1 + a, 0, fine_shape[0] - 1) * plane
        for b in range(4):
            row_j = row_i + wp.clamp(2 * J - 1 + b, 0, fine_shape[1] - 1) * fine_shape[2]
            for c in range(4):
                s += wi[a] * wj[b] * wk[c] * (r_fine[row_j + wp.clamp(2 * K - 1 + c, 0, fine_shape[2] - 1)] - mean)
    return 0.125 * s


@wp.kernel
def restrict_residual(remove_mean: int, scalars: wp.array(dtype=wp.float64), fine_shape: wp.vec3i, coarse_shape: wp.vec3i, r_fine: Flat, b_coarse: Flat):
    """b_coarse = R (r_fine - m). On the finest level (``remove_mean``) m is the mean of CG's
    residual (float32 round-off: the exact residual has mean 0), so every coarse level gets a
    consistent right-hand side; otherwise the sweeps would amplify the mean by up to 4^levels into
    z's constant mode and spoil r.z. Launched over the coarse cells."""
    index = wp.tid()
    m = float(0.0)
    if remove_mean != 0:
        m = float(scalars[S_MEAN_R])
    c = cell_of(index, coarse_shape)
    b_coarse[index] = restriction(r_fine, fine_shape, m, coarse_shape, c[0], c[1], c[2])


@wp.func
def prolongation(x_coarse: Flat, coarse_shape: wp.vec3i, i: int, j: int, k: int) -> float:
    """(P x_coarse) at fine cell (i, j, k): trilinear over 8 coarse neighbours."""
    ci = coarse_pair(i, coarse_shape[0])
    cj = coarse_pair(j, coarse_shape[1])
    ck = coarse_pair(k, coarse_shape[2])
    weights = wp.vec2(0.75, 0.25)
    s = float(0.0)
    for a in range(2):
        for b in range(2):
            for c in range(2):
                s += weights[a] * weights[b] * weights[c] * x_coarse[cell_index(coarse_shape, ci[a], cj[b], ck[c])]
    return s


@wp.func
def prolong_add_cell(fine_shape: wp.vec3i, coarse_shape: wp.vec3i, x_coarse: Flat, x_fine: Flat, index: int):
    """x_fine += P x_coarse at the fine cell of linear index ``index``."""
    c = cell_of(index, fine_shape)
    x_fine[index] = x_fine[index] + prolongation(x_coarse, coarse_shape, c[0], c[1], c[2])


@wp.kernel
def prolong_add(fine_shape: wp.vec3i, coarse_shape: wp.vec3i, x_coarse: Flat, x_fine: Flat):
    """x_fine += P x_coarse (trilinear, 8 coarse neighbours). Launched over the fine cells."""
    prolong_add_cell(fine_shape, coarse_shape, x_coarse, x_fine, wp.tid())


@wp.func
def remove_mean(a: Flat):
    """a -= mean(a), serially (one thread; the coarsest level is a few cells)."""
    total = float(0.0)
    for i in range(a.shape[0]):
        total += a[i]
    mean = total / float(a.shape[0])
    for i in range(a.shape[0]):
        a[i] = a[i] - mean


@wp.kernel
def solve_coarsest(n: wp.vec3i, pairs: int, beta_x: Flat, beta_y: Flat, beta_z: Flat, b: Flat, x: Flat):
    """One thread, the whole coarsest solve as one graph node (as separate launches it would be
    2 pairs + 3 nodes, each paying a small node's latency, docs/BENCHMARKS.md, liquid solver):
    x = Pi G Pi b with Pi the projection off the constants and G the palindromic red-black
    sequence red (from zero), then ``pairs`` x (black, red). Pi on both sides makes the
    solve consistent, so float32 round-off in the mean of r is not amplified (the coarsest diagonal
    is 4^-L times the fine one), and keeps it symmetric."""
    remove_mean(b)
    count = pair_count(n)
    for p in range(count):
        half_sweep_pair(n, 0, 1, beta_x, beta_y, beta_z, b, x, p)
    for _ in range(pairs):
        for p in range(count):
            half_sweep_pair(n, 1, 0, beta_x, beta_y, beta_z, b, x, p)
        for p in range(count):
            half_sweep_pair(n, 0, 0, beta_x, beta_y, beta_z, b, x, p)
    remove_mean(x)


# --- the coarse end of the hierarchy in one block (shared layout) ---------------------------------
#
# The block's levels (levels[_block_start:] of pressure_solver.PressureSolver) live in one packed float32
# buffer, in the order coarse_end_packing gives: the three beta of every level and the top level's
# b first (what the block loads), then x, r and the lower levels' b (what the block computes
# itself). In the kernel the buffer is a shared tile, and each level's arrays are flat wp.array
# views of it, built from its base address and the level's offsets (``packed_level``). So the
# block's V-cycle (``block_vcycle``) runs the separate kernels' @wp.func pair and cell pieces on
# them with plain loads and stores (tile element writes, t[i] = v and tile_scatter_masked, carry a
# block barrier each: warp/native/tile.h tile_element_assign, tile_scatter_masked); the phases are
# separated by block_barrier.

PACK_GRANULE = 128
"""The packed buffer holds a multiple of this many float32, so coarse ends of nearly the same size
share one compiled shared-layout kernel (its tile size is a compile-time constant)."""

CPU_BLOCK_ARENA_BYTES = 256 * 1024
"""Warp's fixed per-block arena for shared tiles on the CPU (warp/native/tile.h, WP_MAX_CPU_SHARED)."""


@wp.struct
class Level:
    """One level's flat arrays for block_vcycle (``r`` is ``x`` on the coarsest level, where it is unused)."""

    beta_x: Flat
    beta_y: Flat
    beta_z: Flat
    b: Flat
    x: Flat
    r: Flat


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


def block_tile_floats(device, floats: int) -> int:
    """Size of the shared tile the block kernel is compiled with, for a packed buffer of ``floats``
    float32: that size on CUDA (the tile is the kernel's dynamic shared memory); on the CPU the whole
    block arena, whatever the levels (a CPU tile is a view of the fixed arena: its size costs nothing,
    and every grid then shares one compiled kernel per block size instead of one per buffer size)."""
    return floats if device.is_cuda else CPU_BLOCK_ARENA_BYTES // 4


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
def packed_array(base: wp.uint64, offset: int, count: int) -> Flat:
    """The ``count`` float32 at element ``offset`` of the packed buffer at ``base``."""
    return wp.array(ptr=base + wp.uint64(4 * offset), shape=(count,), dtype=wp.float32)


@wp.func
def packed_level(base: wp.uint64, layout: LevelLayout) -> Level:
    """The views of one level's arrays in the packed buffer at ``base``."""
    n = layout.shape
    cells = n[0] * n[1] * n[2]
    level = Level()
    level.beta_x = packed_array(base, layout.beta_x, cells + n[1] * n[2])
    level.beta_y = packed_array(base, layout.beta_y, cells + n[0] * n[2])
    level.beta_z = packed_array(base, layout.beta_z, cells + n[0] * n[1])
    level.b = packed_array(base, layout.b, cells)
    level.x = packed_array(base, layout.x, cells)
    level.r = packed_array(base, layout.r, cells)
    return level


# The block phases below take a level's LevelLayout (9 integers) and build the views they use
# themselves, so no array descriptors stay live from one phase to the next. Each phase strides the
# block's lanes over the pass's threads of the separate kernel (pairs, coarse or fine cells) and
# ends with a barrier.


@wp.func
def block_half_sweep(colour: int, from_zero: int, base: wp.uint64, layout: LevelLayout, lane: int, lanes: int):
    """smooth_red_black over the level."""
    level = packed_level(base, layout)
    n = layout.shape
    for pair in range(lane, pair_count(n), lanes):
        half_sweep_pair(n, colour, from_zero, level.beta_x, level.beta_y, level.beta_z, level.b, level.x, pair)
    block_barrier()


@wp.func
def block_residual_and_restrict(base: wp.uint64, layout: LevelLayout, coarse_layout: LevelLayout, lane: int, lanes: int):
    """residual_after_black on the level, then restrict_residual into the next coarser one's b."""
    fine = packed_level(base, layout)
    n = layout.shape
    for pair in range(lane, pair_count(n), lanes):
        residual_pair(n, fine.beta_x, fine.beta_y, fine.beta_z, fine.b, fine.x, fine.r, pair)
    block_barrier()
    b_coarse = packed_level(base, coarse_layout).b
    nc = coarse_layout.shape
    for index in range(lane, nc[0] * nc[1] * nc[2], lanes):
        c = cell_of(index, nc)
        b_coarse[index] = restriction(fine.r, n, 0.0, nc, c[0], c[1], c[2])
    block_barrier()


@wp.func
def block_prolong_add(base: wp.uint64, layout: LevelLayout, coarse_layout: LevelLayout, lane: int, lanes: int):
    """prolong_add from the next coarser level."""
    x_fine = packed_level(base, layout).x
    x_coarse = packed_level(base, coarse_layout).x
    n = layout.shape
    for index in range(lane, n[0] * n[1] * n[2], lanes):
        prolong_add_cell(n, coarse_layout.shape, x_coarse, x_fine, index)
    block_barrier()


@wp.func
def block_vcycle(base: wp.uint64, layouts: wp.array(dtype=LevelLayout), sweeps: int, coarsest_pairs: int, lane: int, lanes: int):
    """x of the top level = the V-cycle of the packed levels (``layouts``, top first) applied to its
    b, by the block's lanes: the separate kernels' passes in the same order (pre-smoothing, residual,
    restriction down; the projected coarsest solve; prolongation and post-smoothing up), separated
    by block barriers instead of graph nodes. For the coarse end of the hierarchy, where every pass
    is a few thousand cells or fewer. The top level is never the finest, so no mean is removed
    before restriction (restrict_residual does that once, on the finest)."""
    last = layouts.shape[0] - 1
    for l in range(last):
        fine = layouts[l]
        for s in range(sweeps):
            block_half_sweep(0, wp.where(s == 0, 1, 0), base, fine, lane, lanes)
            block_half_sweep(1, 0, base, fine, lane, lanes)
        block_residual_and_restrict(base, fine, layouts[l + 1], lane, lanes)
    # coarsest: Pi G Pi b as in solve_coarsest, the half sweeps spread over the lanes
    coarsest = layouts[last]
    if lane == 0:
        remove_mean(packed_level(base, coarsest).b)
    block_barrier()
    block_half_sweep(0, 1, base, coarsest, lane, lanes)
    for _p in range(coarsest_pairs):
        block_half_sweep(1, 0, base, coarsest, lane, lanes)
        block_half_sweep(0, 0, base, coarsest, lane, lanes)
    if lane == 0:
        remove_mean(packed_level(base, coarsest).x)
    block_barrier()
    for step in range(last):
        fine = layouts[last - 1 - step]
        block_prolong_add(base, fine, layouts[last - step], lane, lanes)
        for _s in range(sweeps):
            block_half_sweep(1, 0, base, fine, lane, lanes)
            block_half_sweep(0, 0, base, fine, lane, lanes)


COARSE_BLOCK_MAX_LANES = 512
"""Most threads of the coarse-end block on CUDA."""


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
equal to its lanes; 256, 384 and 512 lanes cost the same to 2% (docs/BENCHMARKS.md, liquid
solver)."""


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
