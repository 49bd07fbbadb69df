"""Liquid solver: variable-density incompressible flow on a staggered grid (docs/METHOD.md section 3).

The grid convention (where u, v, w, p live; walls) is written once in ``kernels/grid.py``.

Pieces, in the order a coupled stepper uses them for one fluid step n -> n+1:

    solver.check_stability(state=state, dt=dt)       # (c) CFL / viscous / central-advection limits of u^n
    # the coupler writes rho^{n+1}, mu^{n+1} into state_next.density / .viscosity
    solver.advance_momentum(state_in=state, state_out=state_next, dt=dt, force=forcing)   # (a) u~
    # a coupler forces u~ here (the immersed boundary)
    solver.viscous_correction(state_in=state, state_out=state_next, dt=dt)                # (a') Crank-Nicolson
    solver.project(state_in=state, state_out=state_next, dt=dt)                            # (b) u^{n+1}, p^{n+1}
    state, state_next = state_next, state

``FluidModel`` is static (grid, gravity, scheme, solver options); ``FluidState`` is what a step
advances; ``FluidSolver`` owns the work arrays and the small device arrays a captured graph reads
(end-plate angular velocity, solver counters, stability record). Nothing in a step synchronises
with the host, so a whole step, pressure solve included, can be captured with wp.ScopedCapture
(the CG loop runs under wp.capture_while with its convergence test on the device).

The grid and face fields are fluid_grid.py's, the pressure solve pressure_solver.py's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import warp as wp

from warp_tumbler.config import liquid_default
from warp_tumbler.fluid_grid import FaceField, FluidGrid
from warp_tumbler.kernels import grid as gk
from warp_tumbler.pressure_solver import PressureOptions, PressureSolver, launch_tiled

__all__ = [
    "FluidModel",
    "FluidState",
    "StabilityReport",
    "FluidStabilityError",
    "FluidSolver",
    "Stage",
    "STAGES",
]

TIME_SCHEMES = ("euler", "ab2", "rk3")
VISCOSITY_SCHEMES = ("explicit", "crank_nicolson")
MAX_CFL_NUMBER = math.sqrt(3.0)  # RK3's imaginary extent; past it no explicit scheme here is stable


# --- time schemes, model and state -----------------------------------------------------------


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
    viscosity_scheme: str = liquid_default("viscosity_scheme")
    """"explicit": the viscous term in the scheme's explicit stages; "crank_nicolson": its Laplacian
    part div(mu grad u) implicit over each stage (euler or rk3), which lifts the viscous limit
    (kernels/grid.py, Crank-Nicolson viscosity)."""
    viscous_tolerance: float = liquid_default("viscous_tolerance")
    """Crank-Nicolson: the Jacobi error allowed, as a share of the correction (max norm, from the
    iteration's contraction bound)."""
    viscous_max_sweeps: int = liquid_default("viscous_max_sweeps")
    """Crank-Nicolson: at most this many Jacobi sweeps per solve (a solve stopped there is counted)."""
    pressure: PressureOptions = PressureOptions()

    def __post_init__(self):
        if self.time_scheme not in TIME_SCHEMES:
            raise ValueError(f"FluidModel.time_scheme must be one of {TIME_SCHEMES}, got {self.time_scheme!r}")
        if self.viscosity_scheme not in VISCOSITY_SCHEMES:
            raise ValueError(f"FluidModel.viscosity_scheme must be one of {VISCOSITY_SCHEMES}, got {self.viscosity_scheme!r}")
        if self.viscosity_scheme == "crank_nicolson" and self.time_scheme == "ab2":
            raise ValueError("FluidModel.viscosity_scheme = 'crank_nicolson' needs time_scheme 'euler' or 'rk3' "
                             "(AB2 with implicit viscosity has no CFL-free limit derived here)")
        if not 0.0 < self.viscous_tolerance < 1.0:
            raise ValueError(f"FluidModel.viscous_tolerance must be in (0, 1), got {self.viscous_tolerance}")
        if self.viscous_max_sweeps < 1:
            raise ValueError(f"FluidModel.viscous_max_sweeps must be at least 1, got {self.viscous_max_sweeps}")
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
        self.implicit_viscosity = model.viscosity_scheme == "crank_nicolson"
        self.viscous_counters = wp.zeros(gk.VISCOUS_COUNTERS, dtype=wp.int32, device=self.device)
        """Crank-Nicolson: [last solve's Jacobi sweeps, solves stopped at the sweep cap (sticky)]."""
        if self.implicit_viscosity:
            grid, dev = model.grid, self.device
            self._viscous_rhs = FaceField.zeros(grid, device=dev)
            self._viscous_delta = (FaceField.zeros(grid, device=dev), FaceField.zeros(grid, device=dev))
            self._viscous_extrema = wp.zeros(gk.VISCOUS_EXTREMA_COUNT, dtype=wp.float32, device=dev)
            wp.launch(gk.init_viscous_extrema, dim=1, inputs=[self._viscous_extrema], device=dev)
            self._viscous_pairs_left = wp.zeros(1, dtype=wp.int32, device=dev)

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
                    int(self.implicit_viscosity),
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

    def viscous_correction(self, *, state_in: FluidState, state_out: FluidState, dt: float, stage: Stage | None = None) -> None:
        """Crank-Nicolson viscosity (nothing for "explicit"): make the predictor u~ in
        state_out.velocity (advance_momentum's, with any forcing already added) Crank-Nicolson in
        the viscous term's Laplacian part over the stage: solve (rho^{k+1} - beta L) delta =
        beta L (u~ - u^k), beta = span dt / 2, by Jacobi and add delta (kernels/grid.py). The
        forcing comes first so that the implicit half of the stress sees the forced surfaces
        (Uhlmann 2005). The sweep count is set on the device from mu_max / rho_min. Project after."""
        if not self.implicit_viscosity:
            return
        stage = self.stages[0] if stage is None else stage
        beta = 0.5 * stage.span * dt
        grid, dev = self.model.grid, self.device
        n, h = wp.vec3i(*grid.shape), float(grid.spacing)
        mu, rho = state_out.viscosity, state_out.density
        launch_tiled(gk.viscous_extrema, grid.cell_count, [grid.cell_count, mu.flatten(), rho.flatten(), self._viscous_extrema], dev)
        wp.launch(gk.viscous_sweep_count, dim=1, device=dev,
                  inputs=[h, float(beta), float(self.model.viscous_tolerance), int(self.model.viscous_max_sweeps),
                          self._viscous_extrema, self._viscous_pairs_left, self.viscous_counters])
        first, second = self._viscous_delta
        for axis in range(3):
            wp.launch(gk.viscous_correction_start[axis], dim=grid.face_shape(axis), device=dev,
                      inputs=[n, h, float(beta), mu, rho, state_out.velocity.components[axis], state_in.velocity.components[axis],
                              self._viscous_rhs.components[axis], first.components[axis]])

        def sweep_pair():
            for source, target in ((first, second), (second, first)):
                for axis in range(3):
                    wp.launch(gk.viscous_correction_sweep[axis], dim=grid.face_shape(axis), device=dev,
                              inputs=[n, h, float(beta), mu, rho, self._viscous_rhs.components[axis],
                                      source.components[axis], target.components[axis]])
            wp.launch(gk.count_down, dim=1, inputs=[self._viscous_pairs_left], device=dev)

        wp.capture_while(self._viscous_pairs_left, sweep_pair)
        for axis in range(3):
            wp.launch(gk.add_field, dim=grid.face_shape(axis), inputs=[state_out.velocity.components[axis], first.components[axis]],
                      device=dev)

    # -- (b) projection --

    def project(self, *, state_in: FluidState, state_out: FluidState, dt: float, last_stage: bool = True) -> None:
        """Make state_out.velocity (u~) divergence-free with rho^{n+1} = state_out.density:
        div((1/rho) grad phi) = div(u~)/dt, u = u~ - (dt/rho) grad phi, p^{n+1} = p^n + phi.
        Warm start from state_in.pressure_increment; phi is kept in state_out.pressure_increment.
        last_stage False: a Runge-Kutta stage before the last, solved to PressureOptions.stage_tolerance."""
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
            tolerance=None if last_stage else self.model.pressure.stage_tolerance,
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
        launch_tiled(gk.stability_extrema, grid.cell_count,
                      [wp.vec3i(*grid.shape), u, v, w, state.density, state.viscosity, weighted, *forced, self._extrema],
                      self.device)
        wp.launch(
            gk.stability_limits,
            dim=1,
            inputs=[float(grid.spacing), float(dt), float(self.model.cfl_number), self._scheme, int(self.implicit_viscosity),
                    self._extrema, self._limits],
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

    @property
    def viscous_delta(self) -> FaceField:
        """Crank-Nicolson: the implicit correction delta of the last stage [m/s] (diagnostics, tests)."""
        return self._viscous_delta[0]

    def record_arrays(self) -> dict:
        """name -> device array of what the solver carries from step to step outside the FluidState
        (checkpoints): the pressure solver's counters and scalars, the sticky stability record."""
        arrays = {"pressure_counters": self.pressure._counters, "pressure_scalars": self.pressure._scalars,
                  "stability_record": self._limits}
        if self.implicit_viscosity:
            arrays["viscous_counters"] = self.viscous_counters
        return arrays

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
            self.viscous_correction(state_in=current, state_out=following, dt=dt, stage=stage)
            self.project(state_in=current, state_out=following, dt=stage.span * dt)
            current, following = following, current

    def divergence(self, state: FluidState) -> np.ndarray:
        """div(u) per cell [1/s] (host copy; diagnostics and tests)."""
        grid = self.model.grid
        out = wp.zeros(grid.shape, dtype=wp.float32, device=self.device)
        wp.launch(gk.divergence, dim=grid.shape, inputs=[*state.velocity.components, float(grid.spacing), out], device=self.device)
        return out.numpy()
