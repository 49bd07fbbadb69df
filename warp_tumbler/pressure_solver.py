"""The liquid's pressure solve (docs/METHOD.md section 3): preconditioned CG for the variable-density
Poisson equation, with a geometric-multigrid V-cycle or Jacobi as the preconditioner
(kernels/pressure.py, kernels/multigrid.py). `PressureOptions` says how it is solved,
`PressureSolver` owns its levels and device records, `PressureSolveStats` is what a solve reports.
Nothing in a solve synchronises with the host: the CG loop runs under wp.capture_while.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import warp as wp

from warp_tumbler.config import liquid_default
from warp_tumbler.fluid_grid import FluidGrid
from warp_tumbler.kernels import multigrid as mgk
from warp_tumbler.kernels import pressure as pk

__all__ = ["PressureOptions", "PressureSolver", "PressureSolveStats"]

PRESSURE_METHODS = ("multigrid", "jacobi")
MULTIGRID_LAYOUTS = ("shared", "separate")
AUTO_BLOCK_CELLS = 2048
"""PressureOptions.coarse_block_cells=None: the largest level the shared layout's block takes, if it fits."""

_CUDA_BLOCK = 256  # threads per block of the tiled (reducing) kernels on CUDA; the CPU runs 1
_BLOCKS_PER_SM = 8  # 8 x 256 threads fill an SM of 2048 resident threads
_CPU_BLOCKS = 4096  # on the CPU too the grid-stride loop runs (several cells per thread)


@dataclass(frozen=True, kw_only=True)
class PressureOptions:
    """How the pressure equation is solved."""

    method: str = liquid_default("pressure_method")
    """"multigrid": CG preconditioned by one geometric-multigrid V-cycle; "jacobi": Jacobi-preconditioned CG."""
    tolerance: float = liquid_default("pressure_tolerance")
    """Stop when |r|_2 <= tolerance |b|_2 (b with its mean removed); |r|/|b| is also the ratio of the
    divergence left after projection to the divergence of u~."""
    stage_tolerance: float | None = liquid_default("pressure_stage_tolerance")
    """Runge-Kutta schemes: the relative residual of the solves of every stage but the last (None:
    tolerance); the last stage's solve keeps `tolerance`, so each step ends as divergence-free."""
    max_iterations: int = liquid_default("pressure_max_iterations")
    """Iterations before the solve stops unconverged (counted in PressureSolveStats.unconverged_solves)."""
    warm_start: bool = True
    """Start from the last solution, scaled by its A-norm-optimal factor (never worse than a cold start)."""
    smoothing_sweeps: int = liquid_default("pressure_smoothing_sweeps")
    """Multigrid: red-black Gauss-Seidel sweeps before and after each coarse correction."""
    coarsest_sweeps: int = 4
    """Multigrid: red-black sweep pairs on the coarsest level (after the first red half sweep)."""
    coarsest_cells_per_axis: int = 2
    """Multigrid: coarsen until no axis has more cells than this (the coarsest level is solved by a
    single thread, mean removal plus the sweeps above, so keep it tiny)."""
    multigrid_layout: str = "shared"
    """Multigrid: "shared" (one kernel per half sweep, residual, restriction and prolongation on the
    larger levels, the coarse end as one block with its level data in shared memory) or "separate"
    (those kernels on every level, down to a one-thread coarsest solve); kernels/multigrid.py. The
    same V-cycle, the same bits on the CPU; "shared" is the faster on the seed grid
    (docs/BENCHMARKS.md, liquid solver)."""
    coarse_block_cells: int | None = None
    """Shared layout: the levels below the finest with at most this many cells run as one block of
    threads (one launch for the coarse end of the V-cycle); 0 puts only the coarsest level there.
    They must fit one block's shared memory (PressureSolver raises a ValueError naming this option
    otherwise). None: up to AUTO_BLOCK_CELLS cells, leaving out the largest of those levels until the
    rest fit the device's block (the seed grid's 2048-cell coarse end needs 54 KiB of shared
    memory)."""
    coarse_block_lanes: int = 0
    """Shared layout: threads of that block, at most 512 (0: 384 on CUDA, kernels/multigrid.py
    SHARED_BLOCK_LANES; 1 on the CPU, which runs the phases in order)."""

    def __post_init__(self):
        if self.method not in PRESSURE_METHODS:
            raise ValueError(f"PressureOptions.method must be one of {PRESSURE_METHODS}, got {self.method!r}")
        if self.stage_tolerance is not None and not 0.0 < self.stage_tolerance < 1.0:
            raise ValueError(f"PressureOptions.stage_tolerance must be in (0, 1), got {self.stage_tolerance}")
        if not 0.0 < self.tolerance < 1.0:
            raise ValueError(f"PressureOptions.tolerance must be in (0, 1), got {self.tolerance}")
        if self.max_iterations < 1 or self.smoothing_sweeps < 1 or self.coarsest_sweeps < 0 or self.coarsest_cells_per_axis < 1:
            raise ValueError(f"PressureOptions: counts out of range in {self}")
        if (self.multigrid_layout not in MULTIGRID_LAYOUTS or (self.coarse_block_cells is not None and self.coarse_block_cells < 0)
                or not 0 <= self.coarse_block_lanes <= mgk.COARSE_BLOCK_MAX_LANES):
            raise ValueError(f"PressureOptions: multigrid layout out of range in {self}")



@dataclass(frozen=True)
class PressureSolveStats:
    """Read back from the device after a solve (this synchronises; keep it out of the step loop)."""

    iterations: int
    """CG iterations of the last solve."""
    relative_residual: float
    """|r|/|b| after the last solve: of the true residual b - A phi once the recurrence has converged
    (kernels/pressure.py, residual replacement), else of the recurrence."""
    initial_relative_residual: float
    """|r0|/|b| of the last solve's initial guess (1 for a cold start)."""
    solves: int
    total_iterations: int
    unconverged_solves: int
    """Solves that stopped at max_iterations above the tolerance (sticky)."""
    restarts: int
    """Residual replacements that found the true residual above the tolerance (sticky)."""

    @classmethod
    def from_host(cls, scalars: np.ndarray, counters: np.ndarray) -> "PressureSolveStats":
        """From host copies of the solver's scalars and counters (PressureSolver.record arrays)."""
        bb = scalars[pk.S_BB]
        rel = lambda rr: float(math.sqrt(rr / bb)) if bb > 0.0 else 0.0  # noqa: E731
        return cls(
            iterations=int(counters[pk.C_ITER]),
            relative_residual=rel(scalars[pk.S_RR_LAST]),
            initial_relative_residual=rel(scalars[pk.S_RR_INIT]),
            solves=int(counters[pk.C_SOLVES]),
            total_iterations=int(counters[pk.C_TOTAL_ITER]),
            unconverged_solves=int(counters[pk.C_UNCONVERGED]),
            restarts=int(counters[pk.C_RESTARTS]),
        )


def flat(a: wp.array | None) -> wp.array | None:
    """A contiguous array as a 1D view of the same memory (the pressure kernels index flat,
    kernels/pressure.py Stencil); None stays None."""
    return None if a is None else a.reshape((a.size,))


@dataclass
class _Level:
    shape: tuple[int, int, int]
    beta: tuple[wp.array, wp.array, wp.array]
    x: wp.array  # correction
    b: wp.array  # right-hand side
    r: wp.array | None  # residual scratch (not on the coarsest level)

    def __post_init__(self):
        # the flat views the kernels take, made once (the 3D arrays stay for the host side)
        self.n = wp.vec3i(*self.shape)
        self.flat_beta = tuple(flat(a) for a in self.beta)
        self.flat_x, self.flat_b, self.flat_r = flat(self.x), flat(self.b), flat(self.r)


def reduction_launch_shape(cell_count: int, device) -> tuple[int, int]:
    """(blocks, threads per block) of a reducing kernel over ``cell_count`` cells: at most
    _BLOCKS_PER_SM blocks of _CUDA_BLOCK threads per SM (CUDA) or _CPU_BLOCKS one-thread blocks,
    each looping over cells with a grid stride and reducing once."""
    if device.is_cuda:
        return min((cell_count + _CUDA_BLOCK - 1) // _CUDA_BLOCK, _BLOCKS_PER_SM * device.sm_count), _CUDA_BLOCK
    return min(cell_count, _CPU_BLOCKS), 1


def launch_tiled(kernel, cell_count: int, inputs: list, device) -> None:
    """Launch a reducing kernel over ``cell_count`` cells in reduction_launch_shape (the grid stride
    is the kernel's first argument)."""
    blocks, block = reduction_launch_shape(cell_count, device)
    wp.launch_tiled(kernel, dim=[blocks], inputs=[block * blocks, *inputs], block_dim=block, device=device)


class PressureSolver:
    """Preconditioned CG for A phi = b, A = -h^2 div(beta grad), beta = 1/rho_face (kernels/pressure.py).

    Usage: ``set_density(rho)`` (once per step, rho^{n+1}), fill ``rhs`` [m^2/s^2], then ``solve``.
    Everything stays on the device; ``stats()`` reads the counters back.
    """

    def __init__(self, grid: FluidGrid, *, options: PressureOptions = PressureOptions(), device=None, reduction_shape: tuple[int, int] | None = None):
        """``reduction_shape``: (blocks, threads per block) of the reducing kernels; None for the
        device's (reduction_launch_shape). For tests: several lanes on the CPU (with
        wp.config.enable_cpu_blocks) run the lane-strided sums of the partials that CUDA runs."""
        self.grid = grid
        self.options = options
        self.device = wp.get_device(device)
        n = grid.shape
        zeros = lambda shape: wp.zeros(shape, dtype=wp.float32, device=self.device)  # noqa: E731
        self.rhs = zeros(n)
        """b per cell [m^2/s^2]; input of ``solve``, which removes its mean in place."""
        self._r = zeros(n)
        self._p = zeros(n)
        self._q = zeros(n)
        self._jacobi = options.method == "jacobi"
        self.beta = tuple(zeros(grid.face_shape(a)) for a in range(3))
        """Face coefficients 1/rho_face [m^3/kg] (0 on walls), set by ``set_density``."""
        self._diag_inv = zeros(n) if self._jacobi else None
        self._levels: list[_Level] = []
        if not self._jacobi:
            self._z = zeros(n)
            self._build_levels()
        else:
            self._z = None
        self._scalars = wp.zeros(pk.SCALAR_COUNT, dtype=wp.float64, device=self.device)
        # The reducing kernels' launch shape (reduction_launch_shape): each block writes one float64
        # partial per sum into a row of _partials, summed in block order (pressure.py, PARTIALS), so
        # the solver sizes the rows and launches them itself.
        self._blocks, self._block_dim = reduction_shape or reduction_launch_shape(grid.cell_count, self.device)
        self._partials = wp.zeros((pk.SCALAR_COUNT, self._blocks), dtype=wp.float64, device=self.device)
        self._counters = wp.zeros(pk.COUNTER_COUNT, dtype=wp.int32, device=self.device)
        self._keep_going = wp.zeros(1, dtype=wp.int32, device=self.device)
        self._n = wp.vec3i(*n)
        self._tolerance_sq = float(options.tolerance) ** 2
        # the flat views the kernels take (kernels/pressure.py Stencil)
        self._flat_rhs, self._flat_r, self._flat_p, self._flat_q = flat(self.rhs), flat(self._r), flat(self._p), flat(self._q)
        self._flat_z, self._flat_diag_inv = flat(self._z), flat(self._diag_inv)
        self._flat_beta = tuple(flat(a) for a in self.beta)

    @property
    def level_shapes(self) -> list[tuple[int, int, int]]:
        """Cells per axis of each multigrid level, finest first (empty for Jacobi)."""
        return [lev.shape for lev in self._levels]

    def _build_levels(self) -> None:
        shapes = [self.grid.shape]
        while max(shapes[-1]) > self.options.coarsest_cells_per_axis:
            shapes.append(tuple((n + 1) // 2 for n in shapes[-1]))
        # shared layout: levels[_block_start:] run as one block, never the finest (its b and x are
        # CG's r and z); a one-level hierarchy has no block (the one-thread coarsest solve)
        auto = self.options.coarse_block_cells is None
        block_cells = AUTO_BLOCK_CELLS if auto else self.options.coarse_block_cells
        small = [i for i, s in enumerate(shapes) if i > 0 and s[0] * s[1] * s[2] <= block_cells]
        self._block_start = min(small + [len(shapes) - 1])
        self._block_lanes = self.options.coarse_block_lanes or (mgk.SHARED_BLOCK_LANES if self.device.is_cuda else 1)
        if auto and self.options.multigrid_layout == "shared":
            limit = mgk.block_shared_bytes_limit(self.device, self._block_lanes)
            while self._block_start < len(shapes) - 1 and 4 * mgk.coarse_end_packing(shapes[self._block_start:])[1] > limit:
                self._block_start += 1  # that level gets its own kernels instead
        self._block_kernel = None
        self.block_shared_bytes = 0
        """Shared layout: bytes of the coarse-end block's shared tile (0 otherwise)."""
        self.block_loaded_bytes = 0
        """Shared layout: bytes the block copies in from global memory per V-cycle (its levels' beta and
        the top level's b: kernels/multigrid.py coarse_end_packing)."""
        blocked = self.options.multigrid_layout == "shared" and self._block_start > 0
        for index, shape in enumerate(shapes[: self._block_start] if blocked else shapes):
            if index == 0:
                beta, x, b = self.beta, self._z, self._r
            else:
                beta = tuple(wp.zeros(mgk.level_array_shape(name, shape), dtype=wp.float32, device=self.device) for name in ("beta_x", "beta_y", "beta_z"))
                x = wp.zeros(shape, dtype=wp.float32, device=self.device)
                b = wp.zeros(shape, dtype=wp.float32, device=self.device)
            r = wp.zeros(shape, dtype=wp.float32, device=self.device) if index < len(shapes) - 1 else None
            self._levels.append(_Level(shape=shape, beta=beta, x=x, b=b, r=r))
        if blocked:
            self._pack_block_levels(shapes[self._block_start:])

    def _pack_block_levels(self, shapes: list[tuple[int, int, int]]) -> None:
        """The block's levels ``shapes`` (top first) as views of one packed buffer (kernels/multigrid.py,
        coarse_end_packing), which the block kernel copies into a shared tile and rebuilds from its
        base address. Refuse a coarse end that does not fit one block's shared memory."""
        offsets, floats = mgk.coarse_end_packing(shapes)
        self.block_shared_bytes = 4 * floats
        self.block_loaded_bytes = 4 * offsets[0]["x"]
        limit = mgk.block_shared_bytes_limit(self.device, self._block_lanes)
        if self.block_shared_bytes > limit:
            raise ValueError(
                f"PressureOptions.coarse_block_cells={self.options.coarse_block_cells} with multigrid_layout='shared': the block's "
                f"levels {shapes} need {self.block_shared_bytes} B of shared memory, more than the {limit} B one block of "
                f"{self._block_lanes} lanes can have on {self.device}; lower coarse_block_cells, or leave it None to fit the device"
            )
        self._block_kernel = mgk.shared_coarse_vcycle(mgk.block_tile_floats(self.device, floats), self._block_lanes)
        self._packed = wp.zeros(floats, dtype=wp.float32, device=self.device)
        layouts = []
        for index, (shape, offset) in enumerate(zip(shapes, offsets)):
            arrays = {}
            layout = mgk.LevelLayout()
            layout.shape = wp.vec3i(*shape)
            for name in mgk.LEVEL_ARRAYS:
                array_shape = mgk.level_array_shape(name, shape)
                arrays[name] = self._packed[offset[name]: offset[name] + math.prod(array_shape)].reshape(array_shape)
                setattr(layout, name, offset[name])
            layouts.append(layout)
            r = arrays["r"] if index < len(shapes) - 1 else None
            self._levels.append(_Level(shape=shape, beta=(arrays["beta_x"], arrays["beta_y"], arrays["beta_z"]), x=arrays["x"], b=arrays["b"], r=r))
        self._layouts = wp.array(layouts, dtype=mgk.LevelLayout, device=self.device)

    # -- set-up per step --

    def set_density(self, density: wp.array) -> None:
        """Face coefficients from the cell density rho^{n+1} [kg/m^3] on every level."""
        nx, ny, nz = self.grid.shape
        wp.launch(pk.face_coefficients, dim=(nx + 1, ny + 1, nz + 1), inputs=[density, *self.beta], device=self.device)
        for fine, coarse in zip(self._levels[:-1], self._levels[1:]):
            cx, cy, cz = coarse.shape
            wp.launch(mgk.coarsen_coefficients, dim=(cx + 1, cy + 1, cz + 1), inputs=[*fine.beta, *coarse.beta], device=self.device)
        if self._jacobi:
            wp.launch(pk.inverse_diagonal, dim=self.grid.cell_count, inputs=[self._n, *self._flat_beta, self._flat_diag_inv], device=self.device)

    # -- preconditioner --

    def _smooth(self, level: _Level, colour: int, from_zero: bool) -> None:
        nx, ny, nz = level.shape
        wp.launch(mgk.smooth_red_black, dim=nx * ny * ((nz + 1) // 2), inputs=[level.n, colour, int(from_zero), *level.flat_beta, level.flat_b, level.flat_x],
                  device=self.device)

    @property
    def _own_kernel_levels(self) -> int:
        """Levels above the coarse end, each with its own kernels (then _coarse_end)."""
        return self._block_start if self._block_kernel is not None else len(self._levels) - 1

    def _coarse_end(self) -> None:
        """The V-cycle below the levels with their own kernels: one block over levels[_block_start:]
        in shared memory (shared layout), else the one-thread solve of the coarsest level."""
        if self._block_kernel is not None:
            wp.launch_tiled(self._block_kernel, dim=[1], inputs=[self._packed, self._layouts, self.options.smoothing_sweeps, self.options.coarsest_sweeps],
                            block_dim=self._block_lanes, device=self.device)
        else:
            coarsest = self._levels[-1]
            wp.launch(mgk.solve_coarsest, dim=1, inputs=[coarsest.n, self.options.coarsest_sweeps, *coarsest.flat_beta, coarsest.flat_b, coarsest.flat_x],
                      device=self.device)

    def _vcycle(self) -> None:
        """z = M r: one symmetric V-cycle on level 0's (b = r, x = z). Separate: every level's own
        kernels down to the one-thread coarsest solve; shared: the same kernels above the block."""
        levels, dev = self._levels, self.device
        sweeps = self.options.smoothing_sweeps
        for index in range(self._own_kernel_levels):
            fine, coarse = levels[index], levels[index + 1]
            for sweep in range(sweeps):
                self._smooth(fine, 0, from_zero=sweep == 0)
                self._smooth(fine, 1, from_zero=False)
            nx, ny, nz = fine.shape
            wp.launch(mgk.residual_after_black, dim=nx * ny * ((nz + 1) // 2), inputs=[fine.n, *fine.flat_beta, fine.flat_b, fine.flat_x, fine.flat_r], device=dev)
            wp.launch(mgk.restrict_residual, dim=math.prod(coarse.shape), inputs=[int(index == 0), self._scalars, fine.n, coarse.n, fine.flat_r, coarse.flat_b],
                      device=dev)
        self._coarse_end()
        for index in reversed(range(self._own_kernel_levels)):
            fine, coarse = levels[index], levels[index + 1]
            wp.launch(mgk.prolong_add, dim=math.prod(fine.shape), inputs=[fine.n, coarse.n, coarse.flat_x, fine.flat_x], device=dev)
            for _ in range(sweeps):
                self._smooth(fine, 1, from_zero=False)
                self._smooth(fine, 0, from_zero=False)

    def apply_preconditioner(self, *, residual: wp.array, result: wp.array) -> None:
        """result = M residual with M one multigrid V-cycle. Uses the solver's work arrays; for tests
        and diagnostics (``set_density`` first)."""
        if self._jacobi:
            raise ValueError("apply_preconditioner is for the multigrid preconditioner")
        wp.copy(self._r, residual)
        self._vcycle()
        wp.copy(result, self._z)

    # -- solve --

    def _reduce(self, kernel, inputs: list) -> None:
        """Launch a reducing kernel (its block partials into _partials): _blocks blocks of _block_dim
        threads, each looping over the cells with a grid stride (the kernel's first argument)."""
        wp.launch_tiled(kernel, dim=[self._blocks], inputs=[self._block_dim * self._blocks, *inputs], block_dim=self._block_dim, device=self.device)

    def _one_block(self, kernel, inputs: list) -> None:
        """Launch a kernel that sums partials (pressure.py, PARTIALS) as one block of _block_dim lanes."""
        wp.launch_tiled(kernel, dim=[1], inputs=inputs, block_dim=self._block_dim, device=self.device)

    def _finish(self, *slots: int) -> None:
        """scalars[slot] = the sum of its partials, for up to pk.PARTIAL_SLOTS slots: the one node that
        makes a sum a full-grid kernel reads next finished."""
        padded = list(slots) + [0] * (pk.PARTIAL_SLOTS - len(slots))
        self._one_block(pk.sum_partials, [self._partials, wp.vec4i(*padded), len(slots), self._scalars])

    def _iteration(self) -> None:
        n = self._n
        jacobi = int(self._jacobi)
        r, p, q, z, diag_inv, beta = self._flat_r, self._flat_p, self._flat_q, self._flat_z, self._flat_diag_inv, self._flat_beta
        if not self._jacobi:
            self._vcycle()
            self._reduce(pk.dot_rz, [n, r, z, self._partials])
            self._finish(pk.S_RZ)  # read by update_direction and update_solution (Jacobi's r.z: iterate_scalars)
        wp.launch(pk.update_direction, dim=self.grid.cell_count, inputs=[jacobi, r, z, diag_inv, self._scalars, p], device=self.device)
        self._reduce(pk.apply_operator_dot, [n, *beta, p, self._partials, q])
        self._finish(pk.S_PQ)  # read by update_solution
        self._reduce(pk.update_solution, [n, jacobi, p, q, z, diag_inv, self._scalars, self._partials, self._solution, r])
        self._finish(pk.S_RR)  # read by replace_residual; iterate_scalars finishes the other sums
        self._reduce(pk.replace_residual, [n, jacobi, self._tolerance_sq, *beta, self._flat_rhs, self._solution, diag_inv, self._scalars, self._partials, r])
        self._one_block(pk.iterate_scalars, [n, self._tolerance_sq, self.options.max_iterations, self._partials, self._scalars, self._counters, self._keep_going])

    def solve(self, *, solution_in: wp.array, solution_out: wp.array, pressure_in: wp.array | None = None,
              pressure_out: wp.array | None = None, tolerance: float | None = None) -> None:
        """Solve A phi = rhs for phi [Pa] into ``solution_out`` (float64, mean zero), starting from
        ``solution_in`` (float64) if warm-starting (it may be the same array). If ``pressure_in`` and
        ``pressure_out`` are given (may alias), also p_out = p_in + phi. Launches only: no host sync."""
        n, dev = self._n, self.device
        # this solve's stopping rule (tolerance: instead of options.tolerance), read by the launches recorded below
        self._tolerance_sq = float(self.options.tolerance if tolerance is None else tolerance) ** 2
        warm = int(self.options.warm_start)
        jacobi = int(self._jacobi)
        b, beta = self._flat_rhs, self._flat_beta
        x0, x = flat(solution_in), flat(solution_out)
        self._reduce(pk.sum_cells, [n, b, self._partials, pk.S_SUM_B])
        self._finish(pk.S_SUM_B)  # read by begin_solve
        self._reduce(pk.begin_solve, [n, warm, *beta, x0, b, self._flat_q, self._scalars, self._partials])
        self._finish(pk.S_BB_NEXT, pk.S_XB, pk.S_XAX)  # read by start_solve (|b|^2: init_scalars)
        self._reduce(pk.start_solve, [n, warm, jacobi, x0, b, self._flat_q, self._flat_diag_inv, self._scalars, self._partials, x, self._flat_r])
        self._one_block(pk.init_scalars, [n, self._tolerance_sq, self.options.max_iterations, self._partials, self._scalars, self._counters, self._keep_going])
        self._solution = x
        wp.capture_while(self._keep_going, self._iteration)
        has_pressure = int(pressure_in is not None and pressure_out is not None)
        wp.launch(
            pk.remove_mean_and_accumulate, dim=self.grid.cell_count,
            inputs=[n, has_pressure, self._scalars, x, flat(pressure_in) if has_pressure else None, flat(pressure_out) if has_pressure else None], device=dev,
        )

    def stats(self) -> PressureSolveStats:
        """Counters of the last solve (synchronises with the device)."""
        return PressureSolveStats.from_host(self._scalars.numpy(), self._counters.numpy())


# --- stability -------------------------------------------------------------------------------
