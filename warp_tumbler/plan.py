"""The plan of a run: the DEM step, the blocks between snapshot slots, and the liquid's step and its
limits known before the run (docs/METHOD.md sec. 3), from the config alone (nothing on a device)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from warp_tumbler.config import Config, ConfigError
from warp_tumbler.dem_model import dem_step_limits
from warp_tumbler.kernels import grid as gk
from warp_tumbler.step_control import LIQUID_STEP_SAFETY

# the default runaway speed: this many times the fastest speed the scene can give a sphere ...
RUNAWAY_SPEED_FACTOR = 10.0
# ... and at least the approach speed at which a head-on impact overlaps this share of d (ten
# times the ~1% the stiffness is chosen for): faster, the contacts are not resolved anyway
RUNAWAY_IMPACT_OVERLAP = 0.1
# cell indices are 32-bit integers in the grid kernels
MAX_GRID_CELLS = 2**31 - 1

@dataclass(frozen=True, kw_only=True)
class RunPlan:
    """Time stepping of a run: every snapshot slot falls on a block boundary."""

    dt: float  # DEM step [s]
    substeps_per_block: int  # DEM substeps per graph launch
    blocks_per_snapshot: int
    snapshot_interval: float  # [s], = dt * substeps_per_block * blocks_per_snapshot
    first_snapshot: int  # index k of the first snapshot, at time k * snapshot_interval
    last_snapshot: int
    contact_time: float  # [s]
    checkpoint_every: int = 1  # snapshot slots between checkpoints (one more at the last slot)
    fluid_dt: float | None = None  # liquid step [s] (= DEM substeps_per_fluid_step * dt); None when dry
    substeps_per_fluid_step: int | None = None
    notes: tuple = ()  # what the plan changed from the scene (an adapted fluid step), for the user
    # [liquid] step_control = "live": the fluid step is a whole number of rungs of this many DEM
    # substeps, at most max_substeps_per_fluid_step; fluid_dt is the first interval's. None: fixed
    fluid_step_grain: int | None = None
    max_substeps_per_fluid_step: int | None = None

    @property
    def block_time(self) -> float:
        return self.dt * self.substeps_per_block

    @property
    def snapshot_count(self) -> int:
        return self.last_snapshot - self.first_snapshot + 1

    @property
    def substeps_per_snapshot(self) -> int:
        return self.substeps_per_block * self.blocks_per_snapshot

    @property
    def live(self) -> bool:
        """Whether the fluid step follows the measured limits ([liquid] step_control = "live")."""
        return self.fluid_step_grain is not None


def liquid_step_limits(cfg: Config, grid) -> dict[str, tuple[float, str]]:
    """The explicit limits on the fluid step that are known before a run [s], name -> (limit, how):
    the formulas of kernels/grid.py stability_limits (docs/METHOD.md sec. 3) for the scene's
    time_scheme, with what is known in advance. Viscous, R rho_min h^2 / (12 mu_max) (R where the
    scheme's stability region meets the negative real axis), does not depend on the flow. CFL is
    taken at the drum's rigid rotation over the grid's box (the drum's body outside the cylinder
    turns with it); Euler's and AB2's central advection at the liquid's speed by the cylinder,
    Omega R, with the liquid's nu (the device check counts each face's u^2 with its liquid share,
    so the forced drum body does not set it); RK3's advection and viscosity together (its stability
    diamond) at the drum's rotation: speeds every run of a turning drum reaches; faster flow is
    caught on the device every step."""
    liquid, h = cfg.liquid, grid.spacing
    rho_p = cfg.particles.density if cfg.particles.count else liquid.density
    rho_min = min(liquid.density, rho_p)
    mu = liquid.dynamic_viscosity  # the mixture's viscosity is the liquid's inside spheres too
    extent = {"ab2": gk.REAL_EXTENT_AB2, "rk3": gk.REAL_EXTENT_RK3}.get(liquid.time_scheme)
    if liquid.time_scheme == "euler":
        viscous, formula = rho_min * h * h / (6.0 * mu), "rho_min h^2 / (6 mu)"
    else:
        viscous, formula = extent * rho_min * h * h / (12.0 * mu), f"{extent:.4g} rho_min h^2 / (12 mu) ({liquid.time_scheme})"
    implicit = liquid.viscosity_scheme == "crank_nicolson"  # no viscous limit (kernels/grid.py stability_limits)
    limits = {} if implicit else {"explicit viscous": (viscous, f"{formula} at h = {h:.4g} m")}
    omega = abs(cfg.drum.angular_velocity)
    if omega > 0.0:
        half_x, half_y = 0.5 * grid.shape[0] * h, 0.5 * grid.shape[1] * h
        speed_sum = omega * (half_x + half_y)  # |u| + |v| of rigid rotation at the box's corners
        limits["CFL"] = (liquid.cfl_number * h / speed_sum,
                         f"C h / (|u| + |v| + |w|) at the drum's rotation ({speed_sum:.3g} m/s at the grid's corners)")
        if liquid.time_scheme == "rk3" and implicit:
            limits["RK3 advection"] = (gk.IMAGINARY_EXTENT_RK3 * h / speed_sum,
                                       f"sqrt(3) h / S at the drum's rotation (S = {speed_sum:.3g} m/s; "
                                       "viscosity Crank-Nicolson)")
        elif liquid.time_scheme == "rk3":
            limits["RK3 advection-viscous"] = (
                1.0 / (speed_sum / (gk.IMAGINARY_EXTENT_RK3 * h) + 1.0 / viscous),
                f"1 / (S / (sqrt(3) h) + 12 nu / (2.513 h^2)) at the drum's rotation (S = {speed_sum:.3g} m/s)")
        else:
            wall_speed = omega * cfg.drum.radius
            limits["central-advection"] = (2.0 * (mu / liquid.density) / wall_speed**2,
                                           f"2 nu / |u|^2 of the liquid at the drum's wall ({wall_speed:.3g} m/s)")
    return limits


def _liquid_time_step(cfg: Config, grid) -> tuple[float, tuple]:
    """The fluid step to plan with [s] and a note if it was lowered; refuses a step above a limit
    unless [liquid] adapt_time_step."""
    requested = cfg.liquid.time_step
    limits = liquid_step_limits(cfg, grid)
    if not limits:  # implicit viscosity in a drum at rest: only the device's check on the flow
        return requested, ()
    name, (limit, how) = min(limits.items(), key=lambda item: item[1][0])
    if requested <= limit:
        return requested, ()
    if not cfg.liquid.adapt_time_step:
        raise ConfigError(f"[liquid] time_step = {requested!r}: above the {name} limit {how} = {limit:.3g} s; "
                          "lower it, or set [liquid] adapt_time_step = true")
    lowered = LIQUID_STEP_SAFETY * limit
    return lowered, (f"[liquid] time_step = {requested!r} s is above the {name} limit {how} = {limit:.3g} s; "
                     f"using {lowered:.3g} s ({LIQUID_STEP_SAFETY} of it, adapt_time_step = true)",)


def plan_run(cfg: Config, duration: float | None = None, members=None) -> RunPlan:
    """Choose dt <= contact_time/steps_per_contact_time so that snapshots fall on block ends.

    members: an ensemble's member Configs (the DEM step is the smallest any member needs).

    Dry: a block is substeps_per_launch DEM substeps. Liquid: a block is two fluid steps (the liquid
    states ping-pong), each filled by an even number of DEM substeps; the fluid step is shortened
    so that a snapshot interval holds whole blocks. Raises ConfigError for a fluid step past the
    limits known in advance (liquid_step_limits) unless the scene lets it be lowered."""
    limits = [dem_step_limits(member) for member in (members or [cfg])]
    t_c, dt_max = min(t for t, _ in limits), min(limit for _, limit in limits)
    interval = cfg.output.snapshot_interval
    duration = cfg.run.duration if duration is None else duration
    first = math.ceil(cfg.output.record_start / interval - 1e-9)
    last = max(math.floor(duration / interval + 1e-9), first)
    checkpoint_every = max(1, round(cfg.output.checkpoint_interval / interval))
    if cfg.is_liquid:
        from warp_tumbler.liquid import FLUID_STEPS_PER_BLOCK, liquid_substeps, substep_multiple
        from warp_tumbler.scene import fluid_grid_for

        grid = fluid_grid_for(cfg)
        if grid.cell_count > MAX_GRID_CELLS:
            nx, ny, nz = grid.shape
            raise ConfigError(f"[liquid] cells_per_diameter = {cfg.liquid.cells_per_diameter!r}: a grid of "
                              f"{nx} x {ny} x {nz} = {grid.cell_count} cells, more than the kernels' 32-bit cell "
                              "index allows")
        if cfg.liquid.step_control == "live":
            return _live_plan(cfg, grid, dt_max, first_snapshot=first, last_snapshot=last, contact_time=t_c,
                              checkpoint_every=checkpoint_every)
        time_step, notes = _liquid_time_step(cfg, grid)
        blocks_per_snapshot = math.ceil(interval / (FLUID_STEPS_PER_BLOCK * time_step) - 1e-9)
        fluid_dt = interval / (FLUID_STEPS_PER_BLOCK * blocks_per_snapshot)
        substeps = liquid_substeps(dt_max, fluid_dt, cfg.liquid.time_scheme)
        dt = float(np.float32(fluid_dt / substeps))
        if dt > dt_max:
            substeps += substep_multiple(cfg.liquid.time_scheme)
            dt = float(np.float32(fluid_dt / substeps))
        block = FLUID_STEPS_PER_BLOCK * substeps
        return RunPlan(dt=dt, substeps_per_block=block, blocks_per_snapshot=blocks_per_snapshot,
                       snapshot_interval=dt * block * blocks_per_snapshot, first_snapshot=first, last_snapshot=last,
                       contact_time=t_c, checkpoint_every=checkpoint_every, fluid_dt=dt * substeps,
                       substeps_per_fluid_step=substeps, notes=notes)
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
                   last_snapshot=last, contact_time=t_c, checkpoint_every=checkpoint_every)


def _live_plan(cfg: Config, grid, dem_dt_max: float, **slots) -> RunPlan:
    """The plan of a live-controlled fluid step: the DEM step as close to its limit as a snapshot
    interval of an even number of rungs allows (one rung no longer than [liquid] time_step), the
    first fluid step [liquid] step_safety of the limits known in advance, the largest time_step.
    slots: the RunPlan fields that do not depend on the steps (first and last snapshot, ...)."""
    from warp_tumbler.liquid import FLUID_STEPS_PER_BLOCK, substep_multiple

    liquid, interval = cfg.liquid, cfg.output.snapshot_interval
    grain = substep_multiple(liquid.time_scheme)
    pair = FLUID_STEPS_PER_BLOCK * grain
    dt_limit = min(dem_dt_max, liquid.time_step / grain)
    per_interval = pair * math.ceil(interval / (pair * dt_limit) - 1e-9)
    dt = float(np.float32(interval / per_interval))
    if dt > dt_limit:
        per_interval += pair
        dt = float(np.float32(interval / per_interval))
    rung_time, rungs = grain * dt, per_interval // pair
    name, (limit, how) = min(liquid_step_limits(cfg, grid).items(), key=lambda item: item[1][0])
    if rung_time > limit:
        raise ConfigError(f"[liquid] step_control = \"live\": the shortest fluid step, {grain} DEM steps of "
                          f"{dt:.3g} s, is above the {name} limit {how} = {limit:.3g} s")
    max_rung = max(1, min(rungs, math.floor(liquid.time_step / rung_time + 1e-9)))
    first = max(1, min(max_rung, math.floor(min(liquid.time_step, liquid.step_safety * limit) / rung_time + 1e-9)))
    first = math.ceil(rungs / math.ceil(rungs / first))  # the longest step of the first interval's even split
    # the fill settles in blocks of whole rungs, as many as fit in [run] substeps_per_launch
    per_block = max([d for d in range(1, rungs + 1) if rungs % d == 0 and pair * d <= cfg.run.substeps_per_launch],
                    default=1)
    return RunPlan(
        **slots, dt=dt, substeps_per_block=pair * per_block, blocks_per_snapshot=rungs // per_block,
        snapshot_interval=dt * per_interval, fluid_dt=first * grain * dt, substeps_per_fluid_step=first * grain,
        fluid_step_grain=grain, max_substeps_per_fluid_step=max_rung * grain)


def runaway_speed_limit(cfg: Config, *, initial_speed: float = 0.0, initial_overlap: float = 0.0) -> float:
    """Speed above which a sphere counts as blowing up [m/s]: [run] speed_limit, or the larger of
    RUNAWAY_SPEED_FACTOR times the fastest the scene can move a sphere (the drum's rim speed, plus
    a fall across the drum, plus its initial speed and what its deepest initial overlap [m] releases,
    overlap sqrt(kappa_n / m_eff)) and the approach speed at which a head-on impact overlaps
    RUNAWAY_IMPACT_OVERLAP d."""
    if cfg.run.speed_limit is not None:
        return cfg.run.speed_limit
    p = cfg.particles
    prescribed = getattr(p, "prescribed_velocity", None)  # spheres moved at a given velocity
    if prescribed is not None:
        initial_speed = max(initial_speed, float(np.linalg.norm(prescribed)))
    spring_rate = math.sqrt(cfg.contact.stiffness_normal / (0.5 * p.mass))  # [1/s], a pair's
    fall = math.sqrt(2.0 * float(np.linalg.norm(cfg.scene.gravity)) * cfg.drum.diameter)
    scene = abs(cfg.drum.angular_velocity) * cfg.drum.radius + fall + initial_speed + initial_overlap * spring_rate
    return max(RUNAWAY_SPEED_FACTOR * scene, RUNAWAY_IMPACT_OVERLAP * p.diameter * spring_rate)


def drum_angle(time: float, angular_velocity: float, spin_up_time: float) -> float:
    """Drum rotation since t = 0 under the linear spin-up ramp [rad]."""
    if time <= 0.0:
        return 0.0
    if spin_up_time <= 0.0 or time >= spin_up_time:
        return angular_velocity * (time - 0.5 * spin_up_time)
    return 0.5 * angular_velocity * time**2 / spin_up_time
