"""Liquid solver: variable-density incompressible flow on a staggered grid (docs/METHOD.md section 3).

The grid convention (where u, v, w, p live; walls) is written once in ``kernels/grid.py``.

Pieces, in the order a coupled stepper uses them for one fluid step n -> n+1:

    solver.check_stability(state=state, dt=dt)       # (c) CFL / viscous / central-advection limits of u^n
    # the coupler writes rho^{n+1}, mu^{n+1} into state_next.density / .viscosity
    solver.advance_momentum(state_in=state, state_out=state_next, dt=dt, force=forcing)   # (a) u~
    solver.project(state_in=state, state_out=state_next, dt=dt)                            # (b) u^{n+1}, p^{n+1}
    state, state_next = state_next, state

``FluidModel`` is static (grid, gravity, scheme, solver options); ``FluidState`` is what a step
advances; ``FluidSolver`` owns the work arrays and the small device arrays a captured graph reads
(end-plate angular velocity, solver counters, stability record). Nothing in a step synchronises
with the host, so a whole step, pressure solve included, can be captured with wp.ScopedCapture
(the CG loop runs under wp.capture_while with its convergence test on the device).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import warp as wp

from warp_tumbler.config import liquid_default
from warp_tumbler.kernels import grid as gk
from warp_tumbler.kernels import multigrid as mgk
from warp_tumbler.kernels import pressure as pk

__all__ = [
    "FluidGrid",
    "FaceField",
    "PressureOptions",
    "FluidModel",
    "FluidState",
    "PressureSolver",
    "PressureSolveStats",
    "StabilityReport",
    "FluidStabilityError",
    "FluidSolver",
    "Stage",
    "STAGES",
]

TIME_SCHEMES = ("euler", "ab2", "rk3")
PRESSURE_METHODS = ("multigrid", "jacobi")
MAX_CFL_NUMBER = math.sqrt(3.0)  # RK3's imaginary extent; past it no explicit scheme here is stable
MULTIGRID_LAYOUTS = ("shared", "separate")
AUTO_BLOCK_CELLS = 2048
"""PressureOptions.coarse_block_cells=None: the largest level the shared layout's block takes, if it fits."""

_CUDA_BLOCK = 256  # threads per block of the tiled (reducing) kernels on CUDA; the CPU runs 1
_BLOCKS_PER_SM = 8  # 8 x 256 threads fill an SM of 2048 resident threads
_CPU_BLOCKS = 4096  # on the CPU too the grid-stride loop runs (several cells per thread)


# --- grid ------------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class FluidGrid:
    """A box of ``shape`` cubic cells of edge ``spacing``; all six faces are walls."""

    shape: tuple[int, int, int]
    """Cells along x, y, z."""
    spacing: float
    """Cell edge h [m]."""
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Minimum corner of the box [m]. The end plates are the planes z = origin[2] and z = origin[2] + nz h."""

    def __post_init__(self):
        if len(self.shape) != 3 or any(int(n) != n or n < 1 for n in self.shape):
            raise ValueError(f"FluidGrid.shape must be three positive integers, got {self.shape}")
        if not self.spacing > 0.0:
            raise ValueError(f"FluidGrid.spacing must be > 0 m, got {self.spacing}")
        if len(self.origin) != 3:
            raise ValueError(f"FluidGrid.origin must have three coordinates, got {self.origin}")
        object.__setattr__(self, "shape", tuple(int(n) for n in self.shape))
        object.__setattr__(self, "origin", tuple(float(x) for x in self.origin))

    @classmethod
    def for_drum(cls, *, diameter: float, width: float, cells_across_width: int, margin_cells: int = 3) -> FluidGrid:
        """The drum's bounding box: h = width / cells_across_width, so both end plates (z = 0 and
        z = width) lie on grid planes; x and y span the diameter plus ``margin_cells`` on each side,
        centred on the drum axis x = y = 0. diameter, width [m]."""
        h = width / cells_across_width
        n_xy = math.ceil(diameter / h - 1e-9) + 2 * margin_cells
        return cls(shape=(n_xy, n_xy, cells_across_width), spacing=h, origin=(-0.5 * n_xy * h, -0.5 * n_xy * h, 0.0))

    @property
    def cell_count(self) -> int:
        return self.shape[0] * self.shape[1] * self.shape[2]

    @property
    def extent(self) -> tuple[float, float, float]:
        """Box edge lengths [m]."""
        return tuple(n * self.spacing for n in self.shape)

    def face_shape(self, axis: int) -> tuple[int, int, int]:
        """Array shape of the velocity component ``axis`` (one more face than cells along ``axis``)."""
        return tuple(n + (1 if a == axis else 0) for a, n in enumerate(self.shape))

    def cell_centres(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """x, y, z of every cell centre [m], each of shape ``shape`` (float64, host; for set-up and tests)."""
        axes = [self.origin[a] + self.spacing * (np.arange(n) + 0.5) for a, n in enumerate(self.shape)]
        return tuple(np.meshgrid(*axes, indexing="ij"))

    def face_centres(self, axis: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """x, y, z of every face of component ``axis`` [m], each of shape ``face_shape(axis)`` (host)."""
        axes = []
        for a, n in enumerate(self.shape):
            if a == axis:
                axes.append(self.origin[a] + self.spacing * np.arange(n + 1))
            else:
                axes.append(self.origin[a] + self.spacing * (np.arange(n) + 0.5))
        return tuple(np.meshgrid(*axes, indexing="ij"))

    def device_struct(self) -> gk.Grid:
        g = gk.Grid()
        g.shape = wp.vec3i(*self.shape)
        g.spacing = float(self.spacing)
        g.origin = wp.vec3(*self.origin)
        return g


@dataclass(kw_only=True)
class FaceField:
    """A field on the three face families of the MAC grid (float32, one array per component)."""

    x: wp.array
    """On x-faces, shape (nx+1, ny, nz)."""
    y: wp.array
    """On y-faces, shape (nx, ny+1, nz)."""
    z: wp.array
    """On z-faces, shape (nx, ny, nz+1)."""

    @classmethod
    def zeros(cls, grid: FluidGrid, *, device=None) -> FaceField:
        return cls(**{name: wp.zeros(grid.face_shape(a), dtype=wp.float32, device=device) for a, name in enumerate("xyz")})

    @property
    def components(self) -> tuple[wp.array, wp.array, wp.array]:
        return (self.x, self.y, self.z)

    def assign(self, other: FaceField | tuple) -> None:
        """Copy from another FaceField or from three host arrays (x, y, z components)."""
        sources = other.components if isinstance(other, FaceField) else other
        for dst, src in zip(self.components, sources):
            dst.assign(src)

    def numpy(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return tuple(c.numpy() for c in self.components)


# --- model and state -------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class PressureOptions:
    """How the pressure equation is solved."""

    method: str = liquid_default("pressure_method")
    """"multigrid": CG preconditioned by one geometric-multigrid V-cycle; "jacobi": Jacobi-preconditioned CG."""
    tolerance: float = liquid_default("pressure_tolerance")
    """Stop when |r|_2 <= tolerance |b|_2 (b with its mean removed); |r|/|b| is also the ratio of the
    divergence left after projection to the divergence of u~."""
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
        if not 0.0 < self.tolerance < 1.0:
            raise ValueError(f"PressureOptions.tolerance must be in (0, 1), got {self.tolerance}")
        if self.max_iterations < 1 or self.smoothing_sweeps < 1 or self.coarsest_sweeps < 0 or self.coarsest_cells_per_axis < 1:
            raise ValueError(f"PressureOptions: counts out of range in {self}")
        if (self.multigrid_layout not in MULTIGRID_LAYOUTS or (self.coarse_block_cells is not None and self.coarse_block_cells < 0)
                or not 0 <= self.coarse_block_lanes <= mgk.COARSE_BLOCK_MAX_LANES):
            raise ValueError(f"PressureOptions: multigrid layout out of range in {self}")


@dataclass(frozen=True)
class Stage:
    """One stage of a time scheme from u^k to u^{k+1}, over the fluid step dt:
    rho u~ = rho u^k + dt (current G^k + previous G^{k-1} - span grad p^k), then a projection over
    span dt. A coupled stepper moves the spheres span dt per stage too."""

    current: float
    previous: float
    span: float


STAGES = {
    "euler": (Stage(1.0, 0.0, 1.0),),
    # AB2 from its second step (the kernel takes (1, 0) while the state holds no G)
    "ab2": (Stage(1.5, -0.5, 1.0),),
    # Wray's low-storage third-order Runge-Kutta (Wray 1990; Rai & Moin 1991; the scheme
    # Uhlmann 2005 and Breugem 2012 couple their particles into), spans 8/15, 2/15, 1/3
    "rk3": (Stage(8.0 / 15.0, 0.0, 8.0 / 15.0), Stage(5.0 / 12.0, -17.0 / 60.0, 2.0 / 15.0),
            Stage(3.0 / 4.0, -5.0 / 12.0, 1.0 / 3.0)),
}
"""time_scheme -> its stages, in order."""


def stage_starts(stages: tuple[Stage, ...]) -> tuple[float, ...]:
    """The share of dt elapsed when each stage starts (RK3: 0, 8/15, 2/3)."""
    starts, elapsed = [], 0.0
    for stage in stages:
        starts.append(elapsed)
        elapsed += stage.span
    return tuple(starts)


@dataclass(frozen=True, kw_only=True)
class FluidModel:
    """What does not change during a run."""

    grid: FluidGrid
    gravity: tuple[float, float, float] = (0.0, -9.81, 0.0)
    """Gravitational acceleration [m/s^2]."""
    time_scheme: str = liquid_default("time_scheme")
    """"euler": the seed's forward Euler; "ab2": second-order Adams-Bashforth for the explicit terms
    (advection, viscosity, gravity; the first step is Euler); "rk3": Wray's three-stage Runge-Kutta,
    a projection per stage, stable to a Courant number of sqrt(3) (STAGES; kernels/grid.py
    stability_limits)."""
    cfl_number: float = liquid_default("cfl_number")
    """C in the limit dt <= C h / max(|u| + |v| + |w|): a bound on the Courant number, up to
    sqrt(3) (RK3's stability limit without viscosity)."""
    pressure: PressureOptions = PressureOptions()

    def __post_init__(self):
        if self.time_scheme not in TIME_SCHEMES:
            raise ValueError(f"FluidModel.time_scheme must be one of {TIME_SCHEMES}, got {self.time_scheme!r}")
        if not 0.0 < self.cfl_number <= MAX_CFL_NUMBER:
            raise ValueError(f"FluidModel.cfl_number must be in (0, {MAX_CFL_NUMBER:.4g}], got {self.cfl_number}")
        if len(self.gravity) != 3:
            raise ValueError(f"FluidModel.gravity must have three components, got {self.gravity}")


@dataclass(kw_only=True)
class FluidState:
    """What a fluid step advances (all float32 device arrays; cell arrays have shape grid.shape)."""

    velocity: FaceField
    """Face-normal velocity [m/s]."""
    pressure: wp.array
    """p per cell [Pa] (mean zero; only its gradient matters)."""
    pressure_increment: wp.array
    """phi = p^{n+1} - p^n of the projection that produced this state [Pa], float64 (the solver's
    solution vector; see kernels/pressure.py for why): the next solve's warm start."""
    density: wp.array
    """rho per cell [kg/m^3]; state_out.density holds rho^{n+1} when a step is taken."""
    viscosity: wp.array
    """Dynamic viscosity mu per cell [Pa s]."""
    tendency: FaceField | None
    """AB2 and RK3: explicit tendency G of the step (stage) that produced this state [N/m^3]."""
    has_tendency: wp.array
    """int32, shape (1,): 1 once ``tendency`` holds a G (so AB2's first step is Euler)."""

    def assign(self, other: FluidState) -> None:
        """Copy every field of ``other`` into this state (same grid)."""
        self.velocity.assign(other.velocity)
        for name in ("pressure", "pressure_increment", "density", "viscosity", "has_tendency"):
            getattr(self, name).assign(getattr(other, name))
        if self.tendency is not None and other.tendency is not None:
            self.tendency.assign(other.tendency)


# --- pressure solver -------------------------------------------------------------------------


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


def _launch_tiled(kernel, cell_count: int, inputs: list, device) -> None:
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
        self._block_kernel = mgk.shared_coarse_vcycle(floats, self._block_lanes)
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

    def solve(self, *, solution_in: wp.array, solution_out: wp.array, pressure_in: wp.array | None = None, pressure_out: wp.array | None = None) -> None:
        """Solve A phi = rhs for phi [Pa] into ``solution_out`` (float64, mean zero), starting from
        ``solution_in`` (float64) if warm-starting (it may be the same array). If ``pressure_in`` and
        ``pressure_out`` are given (may alias), also p_out = p_in + phi. Launches only: no host sync."""
        n, dev = self._n, self.device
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


class FluidStabilityError(RuntimeError):
    """A fluid step was taken with dt above one of the explicit limits; ``report`` is the
    StabilityReport that found it."""

    def __init__(self, message: str, report: "StabilityReport | None" = None):
        super().__init__(message)
        self.report = report


@dataclass(frozen=True)
class StabilityReport:
    """Explicit-step limits of the last ``check_stability`` [s] and the sticky record since reset."""

    dt_cfl: float
    """C h / max over cells of (|u| + |v| + |w|)."""
    dt_viscous: float
    """rho_min h^2 / (6 mu_max)."""
    dt_advection: float
    """2 / max over cells of |u|^2 / nu_cell, each face's u^2 times its liquid share 1 - alpha where
    a forcing holds part of the grid (central advection with forward Euler)."""
    worst_ratio: float
    """Largest dt / min(limits) seen by any check since the record was reset."""
    violations: int
    """Checks that found dt above a limit."""
    nonfinite_checks: int = 0
    """Checks that found a NaN or Inf face velocity, density or viscosity (sticky)."""
    peak_rate: float = 0.0
    """Largest 1 / min(limits) [1/s] of the checks since the last reset_peak_rate (0: none ran)."""

    @classmethod
    def from_host(cls, lim: np.ndarray) -> "StabilityReport":
        """From a host copy of the solver's limits and sticky record (record_arrays' stability_record)."""
        return cls(
            dt_cfl=float(lim[gk.LIM_DT_CFL]),
            dt_viscous=float(lim[gk.LIM_DT_VISCOUS]),
            dt_advection=float(lim[gk.LIM_DT_ADVECTION]),
            worst_ratio=float(lim[gk.LIM_WORST_RATIO]),
            violations=int(lim[gk.LIM_VIOLATIONS]),
            nonfinite_checks=int(lim[gk.LIM_NONFINITE]),
            peak_rate=float(lim[gk.LIM_PEAK_RATE]),
        )

    @property
    def dt_max(self) -> float:
        return min(self.dt_cfl, self.dt_viscous, self.dt_advection)


# --- solver ----------------------------------------------------------------------------------


class FluidSolver:
    """Advances a FluidState: momentum predictor, projection, stability check (see the module doc)."""

    def __init__(self, model: FluidModel, *, device=None):
        self.model = model
        self.device = wp.get_device(device)
        self.pressure = PressureSolver(model.grid, options=model.pressure, device=self.device)
        self.wall_angular_velocity = wp.zeros(2, dtype=wp.float32, device=self.device)
        """End-plate angular velocity about +z [rad/s]: [0] plate z = z0, [1] plate z = z0 + nz h.
        A device array, so a kernel inside a captured step may change it (spin-up)."""
        self._grid = model.grid.device_struct()
        self._gravity = wp.vec3(*model.gravity)
        self._scheme = {"euler": gk.SCHEME_EULER, "ab2": gk.SCHEME_AB2, "rk3": gk.SCHEME_RK3}[model.time_scheme]
        self.stages = STAGES[model.time_scheme]
        """The scheme's stages (a coupled stepper runs its forcing and projection in each)."""
        self._extrema = wp.zeros(gk.EXTREMA_COUNT, dtype=wp.float32, device=self.device)
        wp.launch(gk.init_extrema, dim=1, inputs=[self._extrema], device=self.device)
        self._limits = wp.zeros(gk.LIMITS_COUNT, dtype=wp.float32, device=self.device)

    # -- states --

    def state(self, *, density: float | np.ndarray, viscosity: float | np.ndarray) -> FluidState:
        """A fluid at rest with p = 0. density [kg/m^3] and viscosity [Pa s]: a number or an array of
        shape grid.shape."""
        grid, dev = self.model.grid, self.device

        def cells(value):
            a = np.broadcast_to(np.asarray(value, dtype=np.float32), grid.shape)
            return wp.array(np.ascontiguousarray(a), dtype=wp.float32, device=dev)

        return FluidState(
            velocity=FaceField.zeros(grid, device=dev),
            pressure=wp.zeros(grid.shape, dtype=wp.float32, device=dev),
            pressure_increment=wp.zeros(grid.shape, dtype=wp.float64, device=dev),
            density=cells(density),
            viscosity=cells(viscosity),
            tendency=FaceField.zeros(grid, device=dev) if self._scheme != gk.SCHEME_EULER else None,
            has_tendency=wp.zeros(1, dtype=wp.int32, device=dev),
        )

    def set_wall_angular_velocity(self, *, bottom: float, top: float) -> None:
        """Host helper: end-plate angular velocities [rad/s] (z = z0 and z = z0 + nz h)."""
        self.wall_angular_velocity.assign(np.array([bottom, top], dtype=np.float32))

    # -- (a) momentum --

    def advance_momentum(self, *, state_in: FluidState, state_out: FluidState, dt: float, force: FaceField | None = None,
                         stage: Stage | None = None) -> None:
        """Provisional velocity into state_out.velocity:
        rho^{k+1} u~ = rho^k u^k + dt (a G^k + b G^{k-1} - c grad p^k), G = -div(rho u u) + div(mu (grad u + grad u^T)) + rho g + force,
        (a, b, c) the ``stage``'s weights (default: the scheme's first; Euler (1, 0, 1), AB2 (3/2, -1/2, 1)
        from its second step). Reads u^k, p^k, rho^k, mu^k from state_in and rho^{k+1} from
        state_out.density. dt [s]: the whole step; force [N/m^3] per face (e.g. a manufactured
        forcing) or None. Project with span dt afterwards."""
        grid = self.model.grid
        stage = self.stages[0] if stage is None else stage
        stores = self._scheme != gk.SCHEME_EULER
        u, v, w = state_in.velocity.components
        for axis in range(3):
            wp.launch(
                gk.advance_momentum[axis],
                dim=grid.face_shape(axis),
                inputs=[
                    self._grid,
                    float(dt),
                    self._gravity,
                    self._scheme,
                    float(stage.current),
                    float(stage.previous),
                    float(stage.span),
                    u,
                    v,
                    w,
                    state_in.density,
                    state_in.viscosity,
                    state_in.pressure,
                    state_out.density,
                    self.wall_angular_velocity,
                    force.components[axis] if force is not None else None,
                    int(force is not None),
                    state_in.tendency.components[axis] if stores else None,
                    state_in.has_tendency,
                    state_out.velocity.components[axis],
                    state_out.tendency.components[axis] if stores else None,
                ],
                device=self.device,
            )
        if stores:
            wp.launch(gk.mark_tendency, dim=1, inputs=[state_out.has_tendency], device=self.device)

    # -- (b) projection --

    def project(self, *, state_in: FluidState, state_out: FluidState, dt: float) -> None:
        """Make state_out.velocity (u~) divergence-free with rho^{n+1} = state_out.density:
        div((1/rho) grad phi) = div(u~)/dt, u = u~ - (dt/rho) grad phi, p^{n+1} = p^n + phi.
        Warm start from state_in.pressure_increment; phi is kept in state_out.pressure_increment."""
        grid, dev = self.model.grid, self.device
        h = float(grid.spacing)
        self.pressure.set_density(state_out.density)
        u, v, w = state_out.velocity.components
        wp.launch(gk.projection_rhs, dim=grid.shape, inputs=[u, v, w, h, float(dt), self.pressure.rhs], device=dev)
        self.pressure.solve(
            solution_in=state_in.pressure_increment,
            solution_out=state_out.pressure_increment,
            pressure_in=state_in.pressure,
            pressure_out=state_out.pressure,
        )
        n = wp.vec3i(*grid.shape)
        for axis in range(3):
            wp.launch(
                gk.correct_velocity[axis],
                dim=grid.face_shape(axis),
                inputs=[n, h, float(dt), state_out.pressure_increment, self.pressure.beta[axis], state_out.velocity.components[axis]],
                device=dev,
            )

    # -- (c) stability --

    def check_stability(self, *, state: FluidState, dt: float, forced_fraction: FaceField | None = None) -> None:
        """Evaluate the explicit limits for a step of ``dt`` [s] from ``state`` on the device and
        record them (read with ``stability()``; ``raise_if_unstable()`` turns a violation into an error).

        ``forced_fraction``: the share alpha of each face that a forcing resets to rigid motion every
        step (spheres, the drum's body); the central-advection limit then counts each face's u^2 with
        its liquid share 1 - alpha (kernels/grid.py stability_extrema). None: every face is liquid."""
        grid = self.model.grid
        u, v, w = state.velocity.components
        weighted = 0 if forced_fraction is None else 1
        forced = (u, v, w) if forced_fraction is None else forced_fraction.components
        _launch_tiled(gk.stability_extrema, grid.cell_count,
                      [wp.vec3i(*grid.shape), u, v, w, state.density, state.viscosity, weighted, *forced, self._extrema],
                      self.device)
        wp.launch(
            gk.stability_limits,
            dim=1,
            inputs=[float(grid.spacing), float(dt), float(self.model.cfl_number), self._scheme, self._extrema, self._limits],
            device=self.device,
        )

    def stability(self) -> StabilityReport:
        """The limits of the last check and the sticky record (synchronises)."""
        return StabilityReport.from_host(self._limits.numpy())

    def raise_if_unstable(self) -> StabilityReport:
        """Raise FluidStabilityError if any check since the last reset found dt above a limit, or
        a NaN or Inf in the liquid."""
        report = self.stability()
        if report.nonfinite_checks > 0:
            raise FluidStabilityError(f"non-finite liquid velocity, density or viscosity found by {report.nonfinite_checks} check(s)",
                                      report)
        if report.violations > 0:
            raise FluidStabilityError(
                f"fluid dt exceeded an explicit limit in {report.violations} check(s), worst dt/limit = {report.worst_ratio:.3g}; "
                f"last limits: CFL {report.dt_cfl:.3g} s, viscous {report.dt_viscous:.3g} s, central advection {report.dt_advection:.3g} s",
                report)
        return report

    def reset_stability(self) -> None:
        self._limits.zero_()

    def reset_peak_rate(self) -> None:
        """Start the record of the smallest limit (StabilityReport.peak_rate) anew, in stream order."""
        wp.launch(gk.reset_peak_rate, dim=1, inputs=[self._limits], device=self.device)

    def record_arrays(self) -> dict:
        """name -> device array of what the solver carries from step to step outside the FluidState
        (checkpoints): the pressure solver's counters and scalars, the sticky stability record."""
        return {"pressure_counters": self.pressure._counters, "pressure_scalars": self.pressure._scalars,
                "stability_record": self._limits}

    # -- convenience --

    def step(self, *, state_in: FluidState, state_out: FluidState, dt: float, force=None) -> None:
        """One liquid-only step (check, then advance and project in each stage) with rho and mu
        unchanged: copies state_in's density and viscosity into state_out first. The result is in
        state_out; a scheme of several stages uses state_in as its other buffer (RK3: in -> out ->
        in -> out). force: None, a FaceField [N/m^3], or a callable taking the share of dt elapsed
        at a stage's start and returning the FaceField for that stage."""
        wp.copy(state_out.density, state_in.density)
        wp.copy(state_out.viscosity, state_in.viscosity)
        self.check_stability(state=state_in, dt=dt)
        current, following = state_in, state_out  # an odd count of stages ends in state_out
        for stage, start in zip(self.stages, stage_starts(self.stages)):
            stage_force = force(start) if callable(force) else force
            self.advance_momentum(state_in=current, state_out=following, dt=dt, force=stage_force, stage=stage)
            self.project(state_in=current, state_out=following, dt=stage.span * dt)
            current, following = following, current

    def divergence(self, state: FluidState) -> np.ndarray:
        """div(u) per cell [1/s] (host copy; diagnostics and tests)."""
        grid = self.model.grid
        out = wp.zeros(grid.shape, dtype=wp.float32, device=self.device)
        wp.launch(gk.divergence, dim=grid.shape, inputs=[*state.velocity.components, float(grid.spacing), out], device=self.device)
        return out.numpy()
