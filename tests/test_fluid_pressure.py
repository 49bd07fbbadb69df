"""Pressure equation and projection: div(beta grad phi) with beta = 1/rho_face, Jacobi-PCG and MG-PCG.

Every test runs on the ``device`` fixture (conftest.py: the CPU unless WARP_TUMBLER_TEST_DEVICE is
set) on grids of 16^3 to 64^3; the float64 references live in fluid_helpers.py.
"""

import math

import numpy as np
import pytest
import warp as wp

from fluid_helpers import apply_pressure_operator, divergence, solve_pressure_reference
from warp_tumbler.fluid import FluidModel, FluidSolver
from warp_tumbler.fluid_grid import FluidGrid
from warp_tumbler.pressure_solver import PressureOptions, PressureSolver
from warp_tumbler.kernels import multigrid as mgk
from warp_tumbler.kernels import pressure as pk

METHODS = ("jacobi", "multigrid")
OIL = 919.0  # sunflower oil [kg/m^3]


def lattice_density(shape, ratio=2.49 / 0.919, radius=5.0, pitch=11):
    """Oil with dense spheres (radius 5 cells, the seed's d/h ~ 10) on a lattice in the lower half."""
    xs = np.meshgrid(*[np.arange(n) + 0.5 for n in shape], indexing="ij")
    rho = np.full(shape, OIL)
    for cx in np.arange(radius + 1, shape[0] - radius, pitch):
        for cy in np.arange(radius + 1, shape[1] // 2, pitch):
            for cz in np.arange(radius + 1, shape[2] - radius, pitch):
                rho[(xs[0] - cx) ** 2 + (xs[1] - cy) ** 2 + (xs[2] - cz) ** 2 < radius**2] = OIL * ratio
    return rho


def solve(grid, rho, rhs, *, method, device, tolerance=1e-6, warm_start=False, initial=None):
    solver = PressureSolver(grid, options=PressureOptions(method=method, tolerance=tolerance, warm_start=warm_start), device=device)
    solver.set_density(wp.array(rho.astype(np.float32), device=device))
    solver.rhs.assign(rhs.astype(np.float32))
    x = wp.array(np.zeros(grid.shape) if initial is None else initial, dtype=wp.float64, device=device)
    solver.solve(solution_in=x, solution_out=x)
    return x.numpy(), solver.stats()


# --- manufactured solution across a density jump ----------------------------------------------


def jump_solution(shape, ratio):
    """phi = a(x) cos(pi y) cos(pi z) on the unit box, density rho1 = OIL for x < 1/2 and ratio * OIL
    beyond, the jump on a cell face. a' = sin(pi x) / beta(x) keeps both phi and the flux beta d_x phi
    continuous at the jump and zero on the walls, so phi solves div(beta grad phi) = f with
    f = (pi cos(pi x) - 2 pi^2 beta a) cos(pi y) cos(pi z) exactly. Returns (rho, b = -h^2 f, phi)."""
    n = shape[0]
    h = 1.0 / n
    x, y, z = np.meshgrid(*[(np.arange(m) + 0.5) * h for m in shape], indexing="ij")
    beta1, beta2 = 1.0 / OIL, 1.0 / (OIL * ratio)
    left = x < 0.5
    beta = np.where(left, beta1, beta2)
    a = np.where(left, (1.0 - np.cos(np.pi * x)) / (np.pi * beta1), 1.0 / (np.pi * beta1) - np.cos(np.pi * x) / (np.pi * beta2))
    phi = a * np.cos(np.pi * y) * np.cos(np.pi * z)
    f = (np.pi * np.cos(np.pi * x) - 2.0 * np.pi**2 * beta * a) * np.cos(np.pi * y) * np.cos(np.pi * z)
    return 1.0 / beta, -h * h * f, phi - phi.mean()


@pytest.mark.parametrize("ratio, method", [(2.7, "multigrid"), (1000.0, "jacobi")])
def test_poisson_second_order_across_density_jump(ratio, method, device):
    """Variable-coefficient Poisson, jump of 2.7 (oil/glass) and 1000 aligned with a cell face.

    Face density = mean of the two cells makes beta_face the harmonic mean of the two betas, which
    is the flux-continuous discretisation: the max error then falls as h^2 (an arithmetic mean of
    beta would leave an O(1) flux error at the jump and first order). Rate >= 1.9 from 16^3 to
    32^3: measured 2.00 for both ratios (and 2.00 again to 64^3). The solve's 1e-6 is far below the
    ~1e-3 discretisation error. (Ratio 1000 uses Jacobi-PCG: trilinear prolongation across a sharp
    1000-fold jump makes the geometric MG preconditioner weak there, 70-170 iterations; see
    docs/BENCHMARKS.md (liquid solver). The oil ratio uses MG-PCG.)
    """
    errors = []
    for n in (16, 32):
        shape = (n, n, n)
        rho, b, phi_exact = jump_solution(shape, ratio)
        phi, stats = solve(FluidGrid(shape=shape, spacing=1.0 / n), rho, b, method=method, device=device)
        assert stats.unconverged_solves == 0 and stats.relative_residual <= 1e-6
        errors.append(np.abs(phi - phi_exact).max() / np.abs(phi_exact).max())
    rate = math.log2(errors[0] / errors[1])
    assert rate >= 1.9, (errors, rate)


# --- projection -----------------------------------------------------------------------------------


@pytest.mark.parametrize("method", METHODS)
def test_projection_leaves_divergence_below_tolerance(method, device):
    """After projection, div(u) per cell is below the tolerance times the divergence of u~.

    Exact identity of the scheme: h^2 div(u)_c = -dt r_c with r = b - A phi, b = -h^2 div(u~)/dt,
    so |div u|_max <= |div u|_2 = |r|_2 h^2/dt <= tol |div u~|_2 once CG stops. Checked on the true
    divergence of the float32 velocity, in float64 (so round-off of u and the recursive/true residual
    gap are inside the bound), for a random u~ over a sphere lattice of density ratio 2.7.
    """
    grid = FluidGrid(shape=(24, 20, 16), spacing=1.25e-3)
    tolerance = 1e-6
    solver = FluidSolver(FluidModel(grid=grid, pressure=PressureOptions(method=method, tolerance=tolerance)), device=device)
    rho = lattice_density(grid.shape)
    before = solver.state(density=rho, viscosity=0.064)
    after = solver.state(density=rho, viscosity=0.064)
    rng = np.random.default_rng(3)
    provisional = []
    for axis in range(3):
        field = rng.standard_normal(grid.face_shape(axis)).astype(np.float32) * 0.05
        wall = [slice(None)] * 3
        for end in (0, -1):
            wall[axis] = end
            field[tuple(wall)] = 0.0
        provisional.append(field)
    after.velocity.assign(provisional)
    solver.project(state_in=before, state_out=after, dt=1e-3)
    div_before = divergence(*provisional, grid.spacing)
    div_after = divergence(*after.velocity.numpy(), grid.spacing)
    stats = solver.pressure.stats()
    assert stats.relative_residual <= tolerance
    assert np.abs(div_after).max() <= tolerance * np.linalg.norm(div_before)
    # the correction did not touch the walls' normal velocity
    for axis, component in enumerate(after.velocity.numpy()):
        assert np.all(np.take(component, [0, -1], axis=axis) == 0.0)


@pytest.mark.parametrize("shape", [(16, 16, 16), (20, 13, 9)])
def test_multigrid_preconditioner_is_symmetric_positive(shape, device):
    """CG needs M symmetric positive definite on the range of A. The V-cycle is built so (R = P^T/8,
    post-smoothing the reverse of pre-smoothing, projected coarsest solve); check <M a, c> = <a, M c>
    to 1e-5 (float32 V-cycle: ~10 rounding steps of 6e-8 on O(1) sums) and <M a, a> > 0 for random
    mean-zero a, c, with odd sizes (phantom cells) and a density ratio of 2.7."""
    grid = FluidGrid(shape=shape, spacing=1e-3)
    solver = PressureSolver(grid, options=PressureOptions(method="multigrid"), device=device)
    solver.set_density(wp.array(lattice_density(shape, radius=3.0, pitch=7).astype(np.float32), device=device))
    rng = np.random.default_rng(7)

    def apply(v):
        out = wp.zeros(shape, dtype=wp.float32, device=device)
        solver.apply_preconditioner(residual=wp.array(v.astype(np.float32), device=device), result=out)
        return out.numpy().astype(np.float64)

    a, c = (v - v.mean() for v in (rng.standard_normal(shape), rng.standard_normal(shape)))
    ma, mc = apply(a), apply(c)
    assert abs(np.sum(ma * c) - np.sum(a * mc)) <= 1e-5 * np.linalg.norm(ma) * np.linalg.norm(c)
    assert np.sum(ma * a) > 0.0


def test_residual_after_black_sweep_is_the_residual(device):
    """The V-cycle forms its residual right after a black half sweep as b - A x at the red cells and
    exactly 0 at the black ones (multigrid.residual_pair), whose residual that sweep has just made 0
    up to float32 round-off: checked against the float64 residual of the same x on the host, on an
    odd grid (the last pair of a column holds one cell) with a density ratio of 2.7."""
    shape = (12, 10, 7)
    grid = FluidGrid(shape=shape, spacing=1e-3)
    rho = lattice_density(shape, radius=3.0, pitch=7).astype(np.float32)
    solver = PressureSolver(grid, options=PressureOptions(method="multigrid", multigrid_layout="separate"), device=device)
    solver.set_density(wp.array(rho, device=device))
    level = solver._levels[0]
    rng = np.random.default_rng(3)
    b = rng.standard_normal(shape).astype(np.float32)
    level.b.assign(b)
    level.x.assign(rng.standard_normal(shape).astype(np.float32))
    solver._smooth(level, 0, from_zero=False)
    solver._smooth(level, 1, from_zero=False)
    wp.launch(mgk.residual_after_black, dim=math.prod(shape[:2]) * ((shape[2] + 1) // 2),
              inputs=[level.n, *level.flat_beta, level.flat_b, level.flat_x, level.flat_r], device=device)
    r = level.r.numpy().astype(np.float64)
    exact = b - apply_pressure_operator(level.x.numpy(), rho)
    i, j, k = np.indices(shape)
    red = (i + j + k) % 2 == 0
    scale = np.abs(exact).max()
    assert np.all(r[~red] == 0.0)
    assert np.abs(exact[~red]).max() <= 1e-5 * scale  # what the black cells' 0 leaves out: round-off
    np.testing.assert_allclose(r[red], exact[red], rtol=0, atol=1e-5 * scale)
    assert np.abs(exact[red]).min() > 0.0 and np.abs(exact[red]).mean() > 0.1 * scale  # the red residual is O(1): the check can fail


def test_multigrid_and_jacobi_agree(device):
    """Both preconditioners solve the same A phi = b. With |r| <= tol |b| for each,
    |phi_mg - phi_j|_2 <= (|r_mg| + |r_j|) / lambda_min <= 2 tol |b| / lambda_min, and
    lambda_min >= beta_min 4 sin^2(pi / 2N) (A >= beta_min times the unit Neumann Laplacian, N the
    longest side). A rigorous bound; also both must match the float64 reference to the same bound."""
    shape = (32, 32, 32)
    grid = FluidGrid(shape=shape, spacing=1e-3)
    rho = lattice_density(shape)
    x = grid.cell_centres()
    b = np.cos(np.pi * x[0] / grid.extent[0]) * np.sin(2 * np.pi * x[1] / grid.extent[1]) + 0.3 * np.random.default_rng(1).standard_normal(shape)
    b -= b.mean()
    tolerance = 1e-6
    phi_mg, stats_mg = solve(grid, rho, b, method="multigrid", tolerance=tolerance, device=device)
    phi_j, stats_j = solve(grid, rho, b, method="jacobi", tolerance=tolerance, device=device)
    lambda_min = (1.0 / rho.max()) * 4.0 * math.sin(math.pi / (2 * max(shape))) ** 2
    bound = 2.0 * tolerance * np.linalg.norm(b) / lambda_min
    assert np.linalg.norm(phi_mg - phi_j) <= bound
    reference = solve_pressure_reference(b, rho)
    for phi in (phi_mg, phi_j):
        assert np.linalg.norm(phi - reference) <= bound
    # the true residual of the returned float64 phi, not just the recurrence, meets the tolerance
    # (10% allowance: r, p, q are float32, so the recursive and true residuals drift apart by ~eps per step)
    for phi in (phi_mg, phi_j):
        assert np.linalg.norm(b - apply_pressure_operator(phi, rho)) <= 1.1 * tolerance * np.linalg.norm(b)
    assert stats_mg.iterations < stats_j.iterations / 10


def test_multigrid_iterations_flat_with_grid_size(device):
    """Geometric MG as preconditioner: the iteration count to 1e-6 must barely grow from 32^3 to
    64^3 (Jacobi-PCG roughly doubles, as its count grows like N). Allowed: +2 iterations."""
    counts = []
    for n in (32, 64):
        shape = (n, n, n)
        grid = FluidGrid(shape=shape, spacing=1e-3)
        x = grid.cell_centres()
        b = np.cos(np.pi * x[0] / grid.extent[0]) * np.cos(np.pi * x[1] / grid.extent[1])
        _, stats = solve(grid, lattice_density(shape), b, method="multigrid", device=device)
        counts.append(stats.iterations)
    assert counts[1] <= counts[0] + 2, counts


@pytest.mark.parametrize("method", METHODS)
def test_warm_start(method, device):
    """Warm start from the last solution: for a right-hand side 1% away from the last one the
    energy-optimal multiple of the old phi starts at |r0|/|b| ~ 1e-2, so it needs clearly fewer
    iterations than a cold start; from a useless guess (noise) the scaling s = x0.b / x0.A x0 keeps
    the start no worse than cold (here s -> ~0 and the count matches the cold one within 1)."""
    shape = (24, 24, 24)
    grid = FluidGrid(shape=shape, spacing=1e-3)
    rho = lattice_density(shape)
    x = grid.cell_centres()
    b1 = np.cos(np.pi * x[0] / grid.extent[0]) * np.cos(np.pi * x[1] / grid.extent[1])
    b2 = b1 * 1.01 + 0.01 * np.sin(np.pi * x[2] / grid.extent[2])
    phi1, _ = solve(grid, rho, b1, method=method, device=device)
    _, cold = solve(grid, rho, b2, method=method, device=device)
    _, warm = solve(grid, rho, b2, method=method, device=device, warm_start=True, initial=phi1)
    assert warm.initial_relative_residual < 0.05
    assert warm.iterations < cold.iterations
    noise = np.random.default_rng(2).standard_normal(shape)
    _, bad = solve(grid, rho, b2, method=method, device=device, warm_start=True, initial=noise)
    assert bad.iterations <= cold.iterations + 1


@pytest.mark.parametrize("method", METHODS)
def test_captured_solve_matches_eager(method, device):
    """The whole solve, convergence loop included (wp.capture_while with the test on the device),
    is graph-captured and replays to the eager result bit for bit, on CUDA too: no float atomics
    (the dots' block partials are summed in a fixed order, kernels/pressure.py PARTIALS)."""
    shape = (16, 16, 16)
    grid = FluidGrid(shape=shape, spacing=1e-3)
    rho = lattice_density(shape, radius=3.0, pitch=7)
    b = np.random.default_rng(5).standard_normal(shape)
    eager, eager_stats = solve(grid, rho, b, method=method, device=device)

    solver = PressureSolver(grid, options=PressureOptions(method=method, warm_start=False), device=device)
    rhs = wp.array(b.astype(np.float32), device=device)
    solver.set_density(wp.array(rho.astype(np.float32), device=device))
    x = wp.zeros(shape, dtype=wp.float64, device=device)
    with wp.ScopedCapture(device) as capture:
        wp.copy(solver.rhs, rhs)
        solver.solve(solution_in=x, solution_out=x)
    x.zero_()
    wp.capture_launch(capture.graph)
    stats = solver.stats()
    assert stats.iterations == eager_stats.iterations
    np.testing.assert_array_equal(x.numpy(), eager)


@pytest.mark.parametrize("method", METHODS)
def test_repeated_solves_are_identical(method, device):
    """A stepper calls one solver every step: the device-side accumulators must be reset between
    solves, so the same problem solved three times (eagerly, then by replaying one captured graph)
    gives the same iterations, reported residual and phi (bit for bit on every device: no float
    atomics, kernels/pressure.py PARTIALS), and the reported residual is the true one (regression:
    |b|^2 once accumulated across solves, loosening the tolerance like sqrt(solves))."""
    shape = (16, 16, 16)
    grid = FluidGrid(shape=shape, spacing=1e-3)
    rho = lattice_density(shape, radius=3.0, pitch=7)
    b = np.random.default_rng(9).standard_normal(shape)
    solver = PressureSolver(grid, options=PressureOptions(method=method, warm_start=False), device=device)
    solver.set_density(wp.array(rho.astype(np.float32), device=device))
    rhs = wp.array(b.astype(np.float32), device=device)
    x = wp.zeros(shape, dtype=wp.float64, device=device)

    def run():
        wp.copy(solver.rhs, rhs)
        solver.solve(solution_in=x, solution_out=x)

    with wp.ScopedCapture(device) as capture:
        run()
    results = []
    for replay in (False, False, True):
        wp.capture_launch(capture.graph) if replay else run()
        stats = solver.stats()
        results.append((stats.iterations, stats.relative_residual, x.numpy().copy()))
    b64 = b - b.mean()
    true = np.linalg.norm(b64 - apply_pressure_operator(results[-1][2], rho)) / np.linalg.norm(b64)
    for iterations, residual, phi in results[1:]:
        assert iterations == results[0][0]
        assert residual == results[0][1]
        np.testing.assert_array_equal(phi, results[0][2])
    assert true == pytest.approx(results[-1][1], rel=0.02)  # float32 beta vs float64 reference: ~1e-7
    assert true <= 1e-6


def layout_results(layouts, options, device):
    """z = M a and a whole cold solve of a (to 1e-6) on the 20 x 13 x 9 lattice problem, per
    multigrid layout: {layout: (z, phi, stats)}. Odd sizes (phantom coarse cells), density jumps of
    2.7 at the sphere surfaces; 5 levels, the block (default coarse_block_cells) from level 1. With
    wp.config.enable_cpu_blocks a block of several lanes runs them as cooperative CPU fibers,
    switching at the barriers, so a missing barrier shows as a wrong z."""
    shape = (20, 13, 9)
    grid = FluidGrid(shape=shape, spacing=1e-3)
    rho = lattice_density(shape, radius=3.0, pitch=7).astype(np.float32)
    a = np.random.default_rng(11).standard_normal(shape)
    a -= a.mean()
    enable_cpu_blocks = wp.config.enable_cpu_blocks
    wp.config.enable_cpu_blocks = True
    try:
        results = {}
        for layout in layouts:
            opts = PressureOptions(method="multigrid", warm_start=False, multigrid_layout=layout, **options)
            solver = PressureSolver(grid, options=opts, device=device)
            solver.set_density(wp.array(rho, device=device))
            z = wp.zeros(shape, dtype=wp.float32, device=device)
            solver.apply_preconditioner(residual=wp.array(a.astype(np.float32), device=device), result=z)
            solver.rhs.assign(a.astype(np.float32))
            x = wp.zeros(shape, dtype=wp.float64, device=device)
            solver.solve(solution_in=x, solution_out=x)
            results[layout] = (z.numpy(), x.numpy(), solver.stats())
    finally:
        wp.config.enable_cpu_blocks = enable_cpu_blocks
    return results


def assert_same_as_separate(results, layout, device):
    """``layout`` against "separate": on the CPU z, phi and the iterations to the bit. On CUDA the
    compiler may contract multiply-adds differently per kernel: z to 1e-5 of its size (a few float32
    roundings amplified by ~10 levels of sweeps), the same iterations (+-1) and phi to the solve's 1e-6."""
    (z_sep, x_sep, stats_sep), (z, x, stats) = results["separate"], results[layout]
    assert stats.unconverged_solves == 0 and stats.relative_residual <= 1e-6
    if wp.get_device(device).is_cpu:
        np.testing.assert_array_equal(z, z_sep)
        np.testing.assert_array_equal(x, x_sep)
        assert stats.iterations == stats_sep.iterations
        assert stats.relative_residual == stats_sep.relative_residual
    else:
        np.testing.assert_allclose(z, z_sep, rtol=0, atol=1e-5 * np.abs(z_sep).max())
        np.testing.assert_allclose(x, x_sep, rtol=0, atol=1e-6 * np.abs(x_sep).max())
        assert abs(stats.iterations - stats_sep.iterations) <= 1


@pytest.mark.parametrize(
    "options",
    [dict(), dict(smoothing_sweeps=2), dict(coarse_block_lanes=32), dict(coarse_block_lanes=32, smoothing_sweeps=2),
     dict(coarse_block_lanes=32, coarse_block_cells=60)],
    ids=["V11", "V22", "lanes32-V11", "lanes32-V22", "lanes32-block-from-level2"],
)
def test_shared_multigrid_layout_matches_separate(options, device):
    """The shared layout (the separate kernels above the coarse end, the coarse end as one block
    with its levels in shared memory) is the separate V-cycle: the block runs the same cell
    functions on views of a shared tile, so on the CPU z = M r and the whole solve agree to the bit,
    with one lane and with 32 cooperative lanes, for V(1,1) and V(2,2), and with the block from
    level 2 (5 x 4 x 3 cells) so that two levels keep their own kernels. Checked by hand that the
    32-lane cases catch a missing barrier, where the one-lane cases pass: without the one between
    residual and restriction in block_residual_and_restrict (15 instead of 8 iterations, z off by
    350), and without the one after the shared layout's load of the coefficients."""
    assert_same_as_separate(layout_results(("separate", "shared"), options, device), "shared", device)


def test_shared_multigrid_layout_refuses_a_coarse_end_too_big_for_shared_memory(device):
    """A coarse end that does not fit one block's shared memory is refused when the solver is built,
    naming the option to lower: here the 32^3 level (6 float32 arrays, ~800 KB) of a 64^3 grid."""
    grid = FluidGrid(shape=(64, 64, 64), spacing=1e-3)
    with pytest.raises(ValueError, match="coarse_block_cells"):
        PressureSolver(grid, options=PressureOptions(multigrid_layout="shared", coarse_block_cells=40000), device=device)
    solver = PressureSolver(grid, options=PressureOptions(multigrid_layout="shared"), device=device)
    assert 0 < solver.block_shared_bytes <= 48 * 1024  # 8^3 and below: fits any CUDA device's default


def test_shared_layout_fits_its_block_to_the_device(device, monkeypatch):
    """coarse_block_cells=None (the default): where the levels of <= AUTO_BLOCK_CELLS cells do not
    fit one block's shared memory, the largest of them gets its own kernels until the rest fit, and
    the V-cycle is unchanged (the same bits as "separate" on the CPU). Here the device's limit is
    lowered to just below what the default block needs."""
    grid = FluidGrid(shape=(20, 13, 9), spacing=1e-3)
    default = PressureSolver(grid, options=PressureOptions(method="multigrid"), device=device)
    assert default._block_start == 1 and default.block_shared_bytes > 0  # 10 x 7 x 5 and below
    monkeypatch.setattr(mgk, "block_shared_bytes_limit", lambda device, lanes: default.block_shared_bytes - 4)
    fitted = PressureSolver(grid, options=PressureOptions(method="multigrid"), device=device)
    assert fitted._block_start == 2 and 0 < fitted.block_shared_bytes < default.block_shared_bytes
    with pytest.raises(ValueError, match="coarse_block_cells"):  # asked for explicitly: refused, not shrunk
        PressureSolver(grid, options=PressureOptions(method="multigrid", coarse_block_cells=2048), device=device)
    assert_same_as_separate(layout_results(("separate", "shared"), {}, device), "shared", device)


def test_the_cpu_compiles_one_block_kernel_for_every_grid(device):
    """On the CPU the coarse-end block's tile is compiled at the whole block arena (a view of Warp's
    fixed CPU arena, whatever its size), so grids whose packed coarse ends differ in size share one
    kernel; on CUDA the tile is the packed size (dynamic shared memory). The bits are those of the
    separate layout either way (test_shared_multigrid_layout_matches_separate)."""
    solvers = [PressureSolver(FluidGrid(shape=shape, spacing=1e-3), options=PressureOptions(method="multigrid"),
                              device=device) for shape in ((20, 13, 9), (28, 28, 20), (34, 34, 8))]
    assert len({s.block_shared_bytes for s in solvers}) == 3
    kernels = {id(s._block_kernel) for s in solvers}
    assert len(kernels) == (3 if wp.get_device(device).is_cuda else 1)


# --- the dots: block partials summed in a fixed order (kernels/pressure.py PARTIALS) ------------


@pytest.fixture
def cpu_blocks():
    """Several lanes per block on the CPU too (fibers), as CUDA runs the sums of the partials."""
    enable_cpu_blocks = wp.config.enable_cpu_blocks
    wp.config.enable_cpu_blocks = True
    yield
    wp.config.enable_cpu_blocks = enable_cpu_blocks


def fold(values):
    """Left-to-right float64 sum from 0: the order a single lane adds in."""
    total = 0.0
    for v in values:
        total += float(v)
    return total


@pytest.mark.parametrize("lanes", [1, 32])
def test_partials_are_block_sums_added_in_a_fixed_order(lanes, device, cpu_blocks):
    """sum_cells writes one float64 partial per block (its cells: the grid-stride loop), and
    sum_partials adds a row in the fixed order of PARTIALS: lane l adds blocks l, l + lanes, ...,
    then the lanes are reduced. Checked against a float64 numpy sum (fsum) to round-off; on the CPU
    the order itself, bit for bit (its fibers combine the lanes in lane order), including that one
    lane adds the blocks in block order, the order the float atomics had on the CPU before. Values
    over 6 decades, so a wrong order or a lost partial shows. Also: several slots finished by one
    launch land in their own slots and leave the others alone."""
    rng = np.random.default_rng(13)
    shape = (13, 11, 7)
    a = (rng.standard_normal(shape) * 10.0 ** rng.uniform(-3.0, 3.0, shape)).astype(np.float32)
    blocks = 45  # > 32 lanes: some lanes add two partials
    partials = wp.zeros((pk.SCALAR_COUNT, blocks), dtype=wp.float64, device=device)
    scalars = wp.zeros(pk.SCALAR_COUNT, dtype=wp.float64, device=device)
    wp.launch_tiled(pk.sum_cells, dim=[blocks], inputs=[lanes * blocks, wp.vec3i(*shape), wp.array(a.ravel(), device=device), partials, pk.S_SUM_B],
                    block_dim=lanes, device=device)
    wp.launch_tiled(pk.sum_partials, dim=[1], inputs=[partials, wp.vec4i(pk.S_SUM_B, 0, 0, 0), 1, scalars], block_dim=lanes, device=device)
    row = partials.numpy()[pk.S_SUM_B]
    flat = a.astype(np.float64).ravel()
    stride = lanes * blocks
    magnitude = np.abs(flat).sum()
    for block in range(blocks):
        cells = [flat[block * lanes + lane::stride] for lane in range(lanes)]
        assert abs(row[block] - math.fsum(np.concatenate(cells))) <= 1e-15 * magnitude
    total = scalars.numpy()[pk.S_SUM_B]
    assert abs(total - math.fsum(flat)) <= 1e-15 * magnitude
    if wp.get_device(device).is_cpu:
        assert total == fold(fold(row[lane::lanes]) for lane in range(lanes))

    # four rows at once, from numpy
    slots = (pk.S_RZ_NEXT, pk.S_RZ_CROSS, pk.S_SUM_R, pk.S_SUM_X_NEXT)
    rows = rng.standard_normal((pk.SCALAR_COUNT, blocks)) * 10.0 ** rng.uniform(-3.0, 3.0, (pk.SCALAR_COUNT, blocks))
    partials.assign(rows)
    before = scalars.numpy()
    wp.launch_tiled(pk.sum_partials, dim=[1], inputs=[partials, wp.vec4i(*slots), 3, scalars], block_dim=lanes, device=device)
    after = scalars.numpy()
    for slot in range(pk.SCALAR_COUNT):
        if slot in slots[:3]:
            assert abs(after[slot] - math.fsum(rows[slot])) <= 1e-15 * np.abs(rows[slot]).sum(), slot
            if wp.get_device(device).is_cpu:
                assert after[slot] == fold(fold(rows[slot, lane::lanes]) for lane in range(lanes))
        else:
            assert after[slot] == before[slot], slot


# Iterations and relative residuals of the 16^3 lattice problem below before the partials
# (float64 atomics of the block sums; measured on the CPU, where the atomics ran in block order,
# so the partials summed in block order give the same bits there): cold, then warm-started from
# the last solution for b (1 + 0.01 k) + c_k noise. Jacobi's still hold to the bit after the
# flat indexing of 2026-12-14 (commit 4fcc99c; kernels/pressure.py Stencil: the same operations in the same order).
# Multigrid's were re-pinned in the same commit, when the residual after the black half sweep became
# exactly 0 at the black cells (multigrid.residual_pair; it was float32 round-off there): the same
# iterations, the residuals moved by round-off (3.7402e-7, 2.3671e-7, 8.2684e-7 before).
PINNED_SOLVES = {
    "jacobi": [(91, 9.81170281079706e-07), (13, 9.769427847203237e-07), (57, 9.918113399725104e-07)],
    "multigrid": [(8, 3.751280053677324e-07), (2, 2.3693237004666083e-07), (5, 8.272602377546434e-07)],
}


@pytest.mark.parametrize("method, layout", [("jacobi", "separate"), ("multigrid", "separate"), ("multigrid", "shared")])
def test_solves_match_the_atomic_version(method, layout, device, cpu_blocks):
    """The change from atomics to partials changes no solve: the same iterations and residual as
    before (PINNED_SOLVES) on the CPU to round-off (bits, in fact), and, with 7 blocks of 32 lanes
    (the CUDA shape of the sums: lane-strided partials, then a tile reduction) the same iterations
    and residuals to 1e-4 of themselves: another order of the float64 sums moves alpha and beta by
    ~1e-16, which flips float32 roundings of r, and |r| is 1e-6 of |b| (measured: 1.4e-6). On CUDA:
    iterations +-1 and the tolerance (its float32 kernels round differently)."""
    shape = (16, 16, 16)
    grid = FluidGrid(shape=shape, spacing=1e-3)
    rho = lattice_density(shape, radius=3.0, pitch=7).astype(np.float32)
    b = np.random.default_rng(5).standard_normal(shape)
    noise = np.random.default_rng(7).standard_normal(shape)
    options = PressureOptions(method=method, warm_start=True, multigrid_layout=layout)
    cpu = wp.get_device(device).is_cpu
    results = {}
    for shape_name, reduction_shape in (("default", None), ("lanes", (7, 32))):
        solver = PressureSolver(grid, options=options, device=device, reduction_shape=reduction_shape)
        solver.set_density(wp.array(rho, device=device))
        x = wp.zeros(shape, dtype=wp.float64, device=device)
        results[shape_name] = []
        for k, scale in enumerate((0.0, 1e-5, 1e-2)):
            solver.rhs.assign((b * (1.0 + 0.01 * k) + scale * noise).astype(np.float32))
            solver.solve(solution_in=x, solution_out=x)
            stats = solver.stats()
            assert stats.unconverged_solves == 0 and stats.relative_residual <= 1e-6
            results[shape_name].append((stats.iterations, stats.relative_residual))
    for (iterations, residual), (pinned_iterations, pinned_residual), (lane_iterations, lane_residual) in zip(
        results["default"], PINNED_SOLVES[method], results["lanes"]
    ):
        if cpu:
            assert iterations == pinned_iterations and lane_iterations == pinned_iterations
            assert residual == pytest.approx(pinned_residual, rel=1e-12)
            assert lane_residual == pytest.approx(pinned_residual, rel=1e-4)
        else:
            assert abs(iterations - pinned_iterations) <= 1 and abs(lane_iterations - pinned_iterations) <= 1
