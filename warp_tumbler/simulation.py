"""A whole run: fill, settle at rest, spin up, record snapshots.

The step loop launches captured blocks only; the host looks at the device (flags, snapshot
arrays) once per snapshot and once per settle check, never per substep.
"""

from __future__ import annotations

import math
import time as wallclock
from dataclasses import dataclass

import numpy as np
import warp as wp

from warp_tumbler.config import Config, config_to_dict
from warp_tumbler.fill import lattice_fill
from warp_tumbler.model import build_model, dem_step_limits, make_state
from warp_tumbler.stepper import DEMStepper


class SimulationError(RuntimeError):
    """The run cannot go on (a device flag was raised); the output written so far is kept."""


@dataclass(frozen=True, kw_only=True)
class RunPlan:
    """Time stepping of a run: every snapshot falls on a block boundary."""

    dt: float  # DEM step [s]
    substeps_per_block: int  # DEM substeps per graph launch
    blocks_per_snapshot: int
    snapshot_interval: float  # [s], = dt * substeps_per_block * blocks_per_snapshot
    first_snapshot: int  # index k of the first snapshot, at time k * snapshot_interval
    last_snapshot: int
    contact_time: float  # [s]
    fluid_dt: float | None = None  # liquid step [s] (= DEM substeps_per_fluid_step * dt); None when dry
    substeps_per_fluid_step: int | None = None

    @property
    def block_time(self) -> float:
        return self.dt * self.substeps_per_block

    @property
    def snapshot_count(self) -> int:
        return self.last_snapshot - self.first_snapshot + 1


def plan_run(cfg: Config, duration: float | None = None) -> RunPlan:
    """Choose dt <= contact_time/steps_per_contact_time so that snapshots fall on block ends.

    Dry: a block is substeps_per_launch DEM substeps. Liquid: a block is two fluid steps (the liquid
    states ping-pong), each filled by an even number of DEM substeps; the fluid step is shortened
    so that a snapshot interval holds whole blocks."""
    t_c, dt_max = dem_step_limits(cfg)
    interval = cfg.output.snapshot_interval
    duration = cfg.run.duration if duration is None else duration
    first = math.ceil(cfg.output.record_start / interval - 1e-9)
    last = max(math.floor(duration / interval + 1e-9), first)
    if cfg.is_liquid:
        from warp_tumbler.coupling import FLUID_STEPS_PER_BLOCK, liquid_substeps

        blocks_per_snapshot = math.ceil(interval / (FLUID_STEPS_PER_BLOCK * cfg.liquid.time_step) - 1e-9)
        fluid_dt = interval / (FLUID_STEPS_PER_BLOCK * blocks_per_snapshot)
        substeps = liquid_substeps(dt_max, fluid_dt)
        dt = float(np.float32(fluid_dt / substeps))
        if dt > dt_max:
            substeps += 2
            dt = float(np.float32(fluid_dt / substeps))
        block = FLUID_STEPS_PER_BLOCK * substeps
        return RunPlan(dt=dt, substeps_per_block=block, blocks_per_snapshot=blocks_per_snapshot,
                       snapshot_interval=dt * block * blocks_per_snapshot, first_snapshot=first, last_snapshot=last,
                       contact_time=t_c, fluid_dt=dt * substeps, substeps_per_fluid_step=substeps)
    block = cfg.run.substeps_per_launch
    per_snapshot = math.ceil(interval / dt_max - 1e-9)
    if per_snapshot <= block:
        block = per_snapshot + (per_snapshot % 2)
        blocks_per_snapshot = 1
    else:
        blocks_per_snapshot = math.ceil(per_snapshot / block)
    dt = interval / (block * blocks_per_snapshot)
    dt = float(np.float32(dt))
    if dt > dt_max:  # float32 rounding went up: one more block per snapshot
        blocks_per_snapshot += 1
        dt = float(np.float32(interval / (block * blocks_per_snapshot)))
    return RunPlan(dt=dt, substeps_per_block=block, blocks_per_snapshot=blocks_per_snapshot,
                   snapshot_interval=dt * block * blocks_per_snapshot, first_snapshot=first,
                   last_snapshot=last, contact_time=t_c)


def drum_angle(time: float, angular_velocity: float, spin_up_time: float) -> float:
    """Drum rotation since t = 0 under the linear spin-up ramp [rad]."""
    if time <= 0.0:
        return 0.0
    if spin_up_time <= 0.0 or time >= spin_up_time:
        return angular_velocity * (time - 0.5 * spin_up_time)
    return 0.5 * angular_velocity * time**2 / spin_up_time


@dataclass(kw_only=True)
class FillInfo:
    settled: bool
    settle_time: float  # simulated time spent settling [s]
    rms_speed: float  # rms sphere speed when settling stopped [m/s]
    seed: int


class Simulation:
    """One scene on one device: Model, State and DEMStepper, plus fill and the recording loop."""

    def __init__(self, cfg: Config, *, device: str, duration: float | None = None, use_graph: bool = True,
                 position: np.ndarray | None = None, velocity: np.ndarray | None = None):
        self.cfg = cfg
        self.device = device
        self.plan = plan_run(cfg, duration)
        self.model = build_model(cfg, device=device, dt=self.plan.dt)
        if position is None:
            position = lattice_fill(count=cfg.particles.count, diameter=cfg.particles.diameter,
                                    drum_radius=cfg.drum.radius, drum_width=cfg.drum.width,
                                    lattice_spacing=cfg.fill.lattice_spacing, jitter=cfg.fill.jitter,
                                    seed=cfg.fill.seed, gravity=cfg.scene.gravity)
        self.state = make_state(self.model, position, velocity)
        if cfg.is_liquid:
            from warp_tumbler.coupling import LiquidStepper

            self.stepper = LiquidStepper(cfg, self.model, self.state, fluid_dt=self.plan.fluid_dt,
                                         substeps_per_fluid_step=self.plan.substeps_per_fluid_step,
                                         use_graph=use_graph)
            self._check_liquid_step()
            # the fill settles with the DEM alone under buoyancy-reduced gravity: the liquid at rest
            # would add only drag, which changes how fast the bed settles, not where
            buoyant = 1.0 - cfg.liquid.density / cfg.particles.density
            self.settle_stepper = DEMStepper(self.model, self.state, substeps=self.plan.substeps_per_block,
                                             use_graph=use_graph, gravity=tuple(buoyant * g for g in cfg.scene.gravity))
        else:
            self.stepper = DEMStepper(self.model, self.state, substeps=self.plan.substeps_per_block,
                                      use_graph=use_graph)
            self.settle_stepper = self.stepper
        self.fill_info: FillInfo | None = None
        self.substeps_done = 0

    # -- phases ---------------------------------------------------------------------------------

    def _set_drive(self, angular_velocity: float, spin_up_time: float):
        self.state.drum_drive.assign(np.array([angular_velocity, spin_up_time], dtype=np.float32))

    def rms_speed(self) -> float:
        v = self.state.velocity.numpy().astype(np.float64)
        return float(np.sqrt(np.mean(np.sum(v * v, axis=1))))

    def settle(self, progress=None) -> FillInfo:
        """Let the fill fall and come to rest with the drum still; then t = 0 and the drum may turn."""
        f = self.cfg.fill
        self._set_drive(0.0, 0.0)
        blocks_per_check = max(1, round(f.settle_check_interval / self.plan.block_time))
        settled, elapsed = not f.settle or self.model.particle_count == 0, 0.0
        rms = self.rms_speed() if self.model.particle_count else 0.0
        if progress is not None and not settled:
            progress.settling(elapsed, rms, f.settle_rms_speed, f.settle_time_max)
        while not settled and elapsed < f.settle_time_max:
            self.settle_stepper.advance(blocks_per_check)
            elapsed += blocks_per_check * self.plan.block_time
            self.substeps_done += blocks_per_check * self.plan.substeps_per_block
            rms = self.rms_speed()
            self.check_flags(during="settling")
            settled = rms < f.settle_rms_speed
            if progress is not None:
                progress.settling(elapsed, rms, f.settle_rms_speed, f.settle_time_max)
        self.state.step_counter.zero_()
        self.stepper.take_max_overlap()
        self._set_drive(self.model.drum_angular_velocity, self.model.spin_up_time)
        if self.cfg.is_liquid:
            self.stepper.reset_liquid()  # liquid at rest around the settled bed
        self.fill_info = FillInfo(settled=settled, settle_time=elapsed, rms_speed=rms, seed=f.seed)
        return self.fill_info

    def check_flags(self, during: str):
        status = self.stepper.status()
        if status["nonfinite"]:
            raise SimulationError(f"non-finite sphere position or velocity while {during}: the DEM step is "
                                  "unstable ([contact] steps_per_contact_time too low, or stiffness too high)")
        if status["neighbour_overflow"]:
            raise SimulationError(f"a sphere had more than [neighbours] max_per_particle = "
                                  f"{self.model.max_neighbours} partners within the skin while {during}; raise it")
        if status["skin_overrun"]:
            raise SimulationError(f"a sphere moved more than skin/2 = {self.model.overrun_distance:.3g} m between "
                                  f"neighbour-list checks while {during}; lower [neighbours] check_interval or "
                                  "raise [neighbours] skin")
        escaped = self.escaped_count()
        if escaped:
            raise SimulationError(f"{escaped} sphere(s) left the drum while {during}")
        if self.cfg.is_liquid:
            from warp_tumbler.fluid import FluidStabilityError

            try:
                self.stepper.solver.raise_if_unstable()
            except FluidStabilityError as e:
                raise SimulationError(f"while {during}: {e}; lower [liquid] time_step") from None

    def _check_liquid_step(self):
        """Refuse a fluid step above the explicit viscous limit rho_min h^2 / (6 mu_max), which does
        not depend on the flow; CFL and central advection are checked on the device every step."""
        liquid, h = self.cfg.liquid, self.stepper.grid.spacing
        limit = min(liquid.density, self.cfg.particles.density) * h * h / (6.0 * liquid.dynamic_viscosity)
        if self.plan.fluid_dt > limit:
            from warp_tumbler.config import ConfigError

            raise ConfigError(f"[liquid] time_step = {liquid.time_step!r}: above the explicit viscous limit "
                              f"rho h^2 / (6 mu) = {limit:.3g} s at h = {h:.4g} m; lower it")

    def escaped_count(self) -> int:
        """Spheres whose centre is outside the drum (they can only get there through a wall)."""
        x = self.state.position.numpy()
        drum = self.cfg.drum
        outside = (np.hypot(x[:, 0], x[:, 1]) > drum.radius) | (x[:, 2] < 0.0) | (x[:, 2] > drum.width)
        return int(np.count_nonzero(outside))

    def snapshot(self) -> dict:
        """The current state as host arrays, with its time and monitors."""
        t = self.stepper.time()
        return {
            "time": t,
            "drum_angle": drum_angle(t, self.model.drum_angular_velocity, self.model.spin_up_time),
            # copies: on the CPU device .numpy() is a view of the live array
            "position": self.state.position.numpy().copy(),
            "velocity": self.state.velocity.numpy().copy(),
            "angular_velocity": self.state.angular_velocity.numpy().copy(),
            "contact_count": self.stepper.contact_count(),
            "max_overlap": self.stepper.take_max_overlap(),
            **(self._liquid_snapshot() if self.cfg.is_liquid else {}),
        }

    def _liquid_snapshot(self) -> dict:
        stats = self.stepper.pressure_stats()
        return {"liquid_velocity_midplane": self.stepper.midplane_velocity(),
                "pressure_iterations": stats.iterations, "pressure_residual": stats.relative_residual}

    def checkpoint_arrays(self) -> dict:
        """name -> device array of everything a step advances (DEM state and, in liquid, the liquid
        state): the full-field checkpoint (docs/FORMAT.md /checkpoint)."""
        arrays = {f"dem/{name}": getattr(self.state, name) for name in self.state.CHECKPOINT_FIELDS}
        if self.cfg.is_liquid:
            fluid = self.stepper.fluid
            for axis, component in enumerate(fluid.velocity.components):
                arrays[f"liquid/velocity_{'xyz'[axis]}"] = component
            for name in ("pressure", "pressure_increment", "density", "viscosity", "has_tendency"):
                arrays[f"liquid/{name}"] = getattr(fluid, name)
            if fluid.tendency is not None:
                for axis, component in enumerate(fluid.tendency.components):
                    arrays[f"liquid/tendency_{'xyz'[axis]}"] = component
        return arrays

    def checkpoint_fields(self) -> dict:
        fields = {}
        for name, array in self.checkpoint_arrays().items():
            host = array.numpy()
            fields[name] = (host.shape, host.dtype)
        return fields

    def checkpoint_values(self) -> dict:
        return {name: array.numpy().copy() for name, array in self.checkpoint_arrays().items()}

    def snapshot_fields(self) -> dict:
        """name -> (per-snapshot shape, dtype[, attrs]) of the growing datasets (docs/FORMAT.md)."""
        n = self.model.particle_count
        fields = {"time": ((), "f8"), "drum_angle": ((), "f8"), "wall_time": ((), "f8"),
                  "position": ((n, 3), "f4"), "velocity": ((n, 3), "f4"), "angular_velocity": ((n, 3), "f4"),
                  "contact_count": ((), "i4"), "max_overlap": ((), "f4")}
        if self.cfg.is_liquid:
            nx, ny, _ = self.stepper.grid.shape
            fields["liquid_velocity_midplane"] = ((ny, nx, 3), "f4", {
                "origin": self.stepper.midplane_origin(), "spacing": float(self.stepper.grid.spacing)})
            fields["pressure_iterations"] = ((), "i4")
            fields["pressure_residual"] = ((), "f4")
        return fields

    def run(self, on_snapshot=None, progress=None):
        """Advance from t = 0 to the last planned snapshot, calling on_snapshot(dict) at each one."""
        plan = self.plan
        start = wallclock.perf_counter()
        k = 0
        while k <= plan.last_snapshot:
            if k >= plan.first_snapshot:
                self.check_flags(during=f"running (t = {self.stepper.time():.4g} s)")
                snap = self.snapshot()
                snap["wall_time"] = wallclock.perf_counter() - start
                if on_snapshot is not None:
                    on_snapshot(snap)
            if progress is not None:
                progress.running(k * plan.snapshot_interval, plan.last_snapshot * plan.snapshot_interval)
            if k == plan.last_snapshot:
                break
            self.stepper.advance(plan.blocks_per_snapshot)
            self.substeps_done += plan.blocks_per_snapshot * plan.substeps_per_block
            k += 1
        wp.synchronize_device(self.device)

    # -- metadata ----------------------------------------------------------------------------------

    def static_metadata(self) -> dict:
        cfg, m, plan = self.cfg, self.model, self.plan
        return {
            "scene": {
                "name": cfg.scene.name,
                "drum_radius": cfg.drum.radius,
                "drum_width": cfg.drum.width,
                "angular_velocity": cfg.drum.angular_velocity,
                "rotation_rpm": cfg.drum.rotation_rpm,
                "spin_up_time": cfg.drum.spin_up_time,
                "gravity": np.asarray(cfg.scene.gravity),
                "dem_dt": plan.dt,
                "contact_time": plan.contact_time,
                "substeps_per_snapshot": plan.substeps_per_block * plan.blocks_per_snapshot,
                "snapshot_interval": plan.snapshot_interval,
                "skin": m.skin,
                **({"fluid_dt": plan.fluid_dt, "substeps_per_fluid_step": plan.substeps_per_fluid_step,
                    "liquid_density": cfg.liquid.density, "liquid_viscosity": cfg.liquid.dynamic_viscosity,
                    "grid_shape": np.asarray(self.stepper.grid.shape), "grid_spacing": self.stepper.grid.spacing,
                    "grid_origin": np.asarray(self.stepper.grid.origin)} if cfg.is_liquid else {}),
            },
            "resolved": config_to_dict(cfg),
        }
