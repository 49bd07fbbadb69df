"""A sphere bouncing on a wall in a liquid, after Gondret, Lance & Petit (2002, Phys. Fluids 14, 643):
the five cases of docs/METHOD.md sec. 5, the scene, and the measured restitution e = U_out / U_in.

Set-up (the usual one of resolved simulations: Biegert et al. 2017, Rettinger & Ruede 2020): a steel
sphere on the axis of a closed tube (the drum, axis z, gravity along -z) is driven towards the end
plate z = 0 at the case's impact speed U while the liquid develops around it (its velocity is
reset to -U at every block), released once its gap to the plate is `release_gap`, and then moves on
its own: liquid, lubrication and contact. U_in is the largest approach speed after release, U_out
the rebound speed once the sphere is back at a gap of `rebound_read_gap` (0.005 d) after the contact
(linear between block ends), St = rho_p U_in d / (9 mu) (measured, not the case's), e = 0 when the
sphere does not get that far from the wall. U_out is read off the wall, not as the largest block-end
speed after the first contact (kept as `peak_rebound_speed`): a block end can fall inside the contact,
where the spring is still pushing, before the outbound film has braked the sphere (St 27: by ~0.1 m/s
within one fluid step of the separation); that reading depended on where the block ends fell
(docs/VALIDATION.md, the Gondret bounces). A run stops at the rebound's apex, once the
rebounding sphere is back at the release gap, `after_contact_time` after the first contact (U_out
comes soon after the contact), or `free_time` after release; with `stop_once_read`, as soon as U_out
is read.

Experiment: Gondret et al.'s e/e_dry for all materials and liquids collapse onto one master curve of
St; docs/METHOD.md gives its fit e/e_dry ~ exp(-35/St) (the form of Legendre et al. 2006), no rebound below
St ~ 10, e_dry = 0.97 for steel. Used by benchmarks/bench_gondret.py and tests/test_lubrication.py.
"""

from __future__ import annotations

import math
import time as wallclock
from dataclasses import dataclass, field, replace

import numpy as np

from warp_tumbler.config import Config, config_from_dict

STEEL_DENSITY = 7800.0  # kg/m^3
STEEL_RESTITUTION = 0.97  # e_dry of the steel spheres, measured in air (Gondret et al. 2002)


@dataclass(frozen=True, kw_only=True)
class GondretCase:
    """One sphere-wall case of Gondret et al. (2002) (docs/METHOD.md sec. 5)."""

    stokes: float  # St = rho_p U d / (9 mu) at impact, as reported
    reynolds: float  # Re = rho_f U d / mu at impact
    diameter: float  # sphere diameter [m]
    fluid_density: float  # [kg/m^3]
    viscosity: float  # dynamic viscosity [Pa s]

    @property
    def impact_speed(self) -> float:
        """U [m/s] from the reported Re."""
        return self.reynolds * self.viscosity / (self.fluid_density * self.diameter)

    @property
    def name(self) -> str:
        return f"St{self.stokes:g}"


GONDRET_CASES = (
    GondretCase(stokes=27.0, reynolds=30.0, diameter=0.006, fluid_density=965.0, viscosity=0.100),
    GondretCase(stokes=100.0, reynolds=110.0, diameter=0.004, fluid_density=953.0, viscosity=0.020),
    GondretCase(stokes=152.0, reynolds=164.0, diameter=0.003, fluid_density=935.0, viscosity=0.010),
    GondretCase(stokes=192.0, reynolds=212.0, diameter=0.006, fluid_density=953.0, viscosity=0.020),
    GondretCase(stokes=742.0, reynolds=788.0, diameter=0.005, fluid_density=920.0, viscosity=0.005),
)


def experimental_restitution_ratio(stokes: float) -> float:
    """e/e_dry of the experiments' master curve: exp(-35/St), 0 below St = 10 (no rebound)."""
    return 0.0 if stokes < 10.0 else math.exp(-35.0 / stokes)


def stokes_number(*, particle_density: float, speed: float, diameter: float, viscosity: float) -> float:
    return particle_density * speed * diameter / (9.0 * viscosity)


@dataclass(frozen=True, kw_only=True)
class BounceSetup:
    """Numerical choices of a bounce run (all lengths in sphere diameters)."""

    cells_per_diameter: float = 4.0
    lubrication: bool = True
    tube_diameters: float = 6.0  # tube (drum) diameter
    length_diameters: float = 5.0  # tube length (distance between the end plates)
    start_gap: float = 2.5  # gap to the plate z = 0 at the start
    release_gap: float = 0.5  # gap at which the driving stops
    max_overlap: float = 0.01  # contact stiffness chosen so that a dry impact at U overlaps this much
    advection_safety: float = 0.8  # fluid dt = this x the central-advection limit at speed_margin x U
    speed_margin: float = 2.5  # largest liquid speed / U: the film squeezed out of the gap (St 27, d/h 4: ~2 U)
    free_time: float = 6.0  # longest simulated time after release, in d / U
    after_contact_time: float = 1.0  # longest simulated time after the first contact, in d / U
    rebound_read_gap: float = 0.005  # U_out is read when the rebounding sphere is back at this gap
    # end the run as soon as U_out is read (the sphere off the wall at rebound_read_gap after the
    # contact): U_out, U_in and the contact speed are those of the whole run, while
    # peak_rebound_speed and rebound_gap then cover the rebound only up to there
    stop_once_read: bool = False
    overrides: dict = field(default_factory=dict)  # extra scene keys, "section.key" -> value


def bounce_scene(case: GondretCase, setup: BounceSetup) -> Config:
    """The scene: one steel sphere in a closed liquid-filled tube, gravity along -z towards z = 0."""
    d, rho_p = case.diameter, STEEL_DENSITY
    mass = rho_p * math.pi / 6.0 * d**3
    u = case.impact_speed
    nu = case.viscosity / case.fluid_density
    h = d / setup.cells_per_diameter
    # the liquid step: the solver checks central advection 2 nu / |u|^2 over the liquid's share of
    # the grid (the sphere's interior is forced rigid and does not count), and the liquid near the
    # sphere moves faster than U; CFL and the explicit viscous limit rarely bind
    fluid_dt = min(setup.advection_safety * 2.0 * nu / (setup.speed_margin * u) ** 2,
                   0.25 * h / u,
                   0.4 * case.fluid_density * h * h / (6.0 * case.viscosity))
    duration = (setup.start_gap - setup.release_gap) * d / u + setup.free_time * d / u
    data = {
        "scene": {"name": f"gondret_{case.name}", "gravity": [0.0, 0.0, -9.81],
                  "description": "Gondret et al. 2002 sphere-wall bounce (warp_tumbler/bounce.py)"},
        "drum": {"diameter": setup.tube_diameters * d, "width": setup.length_diameters * d, "rotation_rpm": 0.0},
        "particles": {"count": 1, "diameter": d, "density": rho_p},
        "fill": {"settle": False},
        "contact": {"stiffness_normal": mass * (u / (setup.max_overlap * d)) ** 2,
                    "restitution_wall": STEEL_RESTITUTION, "restitution": STEEL_RESTITUTION},
        "liquid": {"density": case.fluid_density, "kinematic_viscosity": nu,
                   "cells_per_diameter": setup.cells_per_diameter, "margin_cells": 2, "time_step": fluid_dt},
        "lubrication": {"enabled": setup.lubrication},
        "run": {"duration": duration},
        "output": {"snapshot_interval": 2.0 * fluid_dt},  # one block per snapshot: fluid dt as asked
    }
    for dotted, value in setup.overrides.items():
        section, key = dotted.split(".", 1)
        data.setdefault(section, {})[key] = value
    return config_from_dict(data)


def viscous_number(case: GondretCase, setup: BounceSetup) -> float:
    """nu dt / h^2 of the bounce's scene: the coupling's step dependence is set by it."""
    from warp_tumbler.scene import fluid_grid_for

    cfg = bounce_scene(case, setup)
    return cfg.liquid.kinematic_viscosity * cfg.liquid.time_step / fluid_grid_for(cfg).spacing ** 2


def with_towed_body_retraction(case: GondretCase, setup: BounceSetup) -> BounceSetup:
    """The setup with the seed's coupling and [liquid] body_retraction at the towed sphere's zero for
    the case's nu dt/h^2 (warp_tumbler.drag.towed_body_retraction, a calibration of the seed's
    coupling; bench_gondret.py --body-retraction auto)."""
    from warp_tumbler.drag import towed_body_retraction

    retraction = round(towed_body_retraction(viscous_number(case, setup)), 3)
    return replace(setup, overrides={**setup.overrides, "liquid.coupling": "seed", "liquid.body_retraction": retraction})


@dataclass(kw_only=True)
class BounceResult:
    case: GondretCase
    setup: BounceSetup
    impact_speed: float  # U_in, largest approach speed after release [m/s]
    rebound_speed: float  # U_out, rebound speed at the gap rebound_read_gap d after the contact [m/s] (0: none)
    peak_rebound_speed: float  # largest block-end speed after the first contact, in contact or not [m/s]
    contact_speed: float  # approach speed at the block end before the first contact [m/s] (0: no contact)
    speed_at_two_cells: float  # approach speed at the first block end with a gap below 2 h [m/s] (0: never)
    stokes: float  # measured, from U_in
    touched: bool  # the sphere reached the wall
    rebound_gap: float  # largest gap after the first contact [m] (at most about the release gap)
    fluid_dt: float
    dem_dt: float
    grid_shape: tuple
    simulated_time: float
    wall_time: float
    time: np.ndarray  # per block [s]
    gap: np.ndarray  # [m]
    velocity: np.ndarray  # z velocity [m/s]

    @property
    def restitution(self) -> float:
        return self.rebound_speed / self.impact_speed if self.impact_speed > 0 else 0.0

    @property
    def restitution_ratio(self) -> float:
        """e / e_dry."""
        return self.restitution / STEEL_RESTITUTION


def run_bounce(case: GondretCase, setup: BounceSetup, *, device: str) -> BounceResult:
    """Drive, release and record one bounce (host loop over blocks of two fluid steps)."""
    from warp_tumbler.simulation import Simulation

    cfg = bounce_scene(case, setup)
    d, r, u = case.diameter, 0.5 * case.diameter, case.impact_speed
    start = np.array([[0.0, 0.0, r + setup.start_gap * d]])
    sim = Simulation(cfg, device=device, position=start, velocity=np.array([[0.0, 0.0, -u]]))
    sim.settle()  # no settling: t = 0, liquid at rest around the sphere
    clock = wallclock.perf_counter()
    times, gaps, speeds, touched_at, t = bounce_trace(sim, case, setup)
    sim.check_flags(during="the bounce")
    wall = wallclock.perf_counter() - clock
    return bounce_result(sim, case, setup, times=times, gaps=gaps, speeds=speeds, touched_at=touched_at,
                         simulated_time=t, wall_time=wall)


def bounce_trace(sim, case: GondretCase, setup: BounceSetup) -> tuple[list, list, list, list, float]:
    """Drive the sphere at U towards the wall until the release height, then let it go and record
    (times [s], gaps [m], vertical velocities [m/s], touching or not) once per block, until the
    rebound's apex, its leaving the wall's neighbourhood, the time after contact or free fall is
    up, or (setup.stop_once_read) U_out is read; last the simulated time reached [s]."""
    d, r, u = case.diameter, 0.5 * case.diameter, case.impact_speed
    stepper, state = sim.stepper, sim.state
    drive = np.array([[0.0, 0.0, -u]], dtype=np.float32)
    release_height = r + setup.release_gap * d
    free_until = None
    first_contact = None
    times, gaps, speeds, touched_at = [], [], [], []
    t = 0.0
    released = False
    blocks = 0
    while True:
        stepper.advance(1)
        t += stepper.block_time
        blocks += 1
        if blocks % 50 == 0:
            sim.check_flags(during="the bounce")  # fail early (a step above the liquid's limits)
        z = float(state.position.numpy()[0, 2])
        w = float(state.velocity.numpy()[0, 2])
        touched = stepper.take_max_overlap() > 0.0
        if not released:
            if z > release_height:
                state.velocity.assign(drive)
                state.angular_velocity.zero_()
                continue
            released = True
            free_until = t + setup.free_time * d / u
        times.append(t)
        gaps.append(z - r)
        speeds.append(w)
        touched_at.append(touched)
        if touched and first_contact is None:
            first_contact = t
        if first_contact is not None:
            if speeds[-2] > 0.0 >= w:
                break  # the rebound's apex
            if z > release_height:
                break  # the rebound has left the wall's neighbourhood: U_out is behind it
            if t >= first_contact + setup.after_contact_time * d / u:
                break
            if setup.stop_once_read and not touched and z - r >= setup.rebound_read_gap * d:
                break  # U_out is read: speed_at_gap_after_contact looks no further than this block end
        if t >= free_until:
            break
    return times, gaps, speeds, touched_at, t


def bounce_result(sim, case: GondretCase, setup: BounceSetup, *, times: list, gaps: list, speeds: list,
                  touched_at: list, simulated_time: float, wall_time: float) -> BounceResult:
    """The bounce's speeds read from its trace (bounce_trace)."""
    d = case.diameter
    time_, gap, velocity = np.array(times), np.array(gaps), np.array(speeds)
    first_touch = int(np.argmax(touched_at)) if any(touched_at) else len(times)
    impact_speed = float(max(-velocity[: first_touch + 1].min(), 0.0))
    contact_speed = float(-velocity[first_touch - 1]) if 0 < first_touch < len(times) else 0.0
    # where the grid stops resolving the film (the lubrication cutoff and the exclusion gap, 2 h):
    # U_in - this is the grid's braking above 2 h, this - contact_speed the braking below
    below = np.flatnonzero(gap[: first_touch + 1] < 2.0 * d / setup.cells_per_diameter)
    speed_at_two_cells = float(-velocity[below[0]]) if below.size else 0.0
    after = velocity[first_touch:]
    peak_rebound_speed = float(max(after.max(), 0.0)) if after.size else 0.0
    rebound_gap = float(gap[first_touch:].max()) if after.size else 0.0
    rebound_speed = speed_at_gap_after_contact(gap, velocity, np.asarray(touched_at, bool), first_touch,
                                               setup.rebound_read_gap * d)
    return BounceResult(
        case=case, setup=setup, impact_speed=impact_speed, rebound_speed=rebound_speed,
        peak_rebound_speed=peak_rebound_speed, contact_speed=contact_speed,
        speed_at_two_cells=speed_at_two_cells,
        stokes=stokes_number(particle_density=STEEL_DENSITY, speed=impact_speed, diameter=d, viscosity=case.viscosity),
        touched=bool(any(touched_at)), rebound_gap=rebound_gap, fluid_dt=sim.plan.fluid_dt, dem_dt=sim.plan.dt,
        grid_shape=tuple(sim.stepper.grid.shape), simulated_time=simulated_time, wall_time=wall_time, time=time_,
        gap=gap, velocity=velocity)


def speed_at_gap_after_contact(gap: np.ndarray, velocity: np.ndarray, touched: np.ndarray, first_touch: int,
                               read_gap: float) -> float:
    """The rebound speed [m/s] where the sphere, moving away after its first contact, first passes
    the gap `read_gap` [m]: linear in gap between the two block ends around it. Per block end: gap
    [m], velocity (away from the wall > 0) [m/s], touched (any overlap during the block). 0 if the
    sphere never touched, never left the wall, or turned back before reaching the gap."""
    n = len(gap)
    if first_touch >= n:
        return 0.0
    free = np.flatnonzero(~touched[first_touch:])
    if free.size == 0:
        return 0.0
    start = first_touch + int(free[0]) - 1  # the last block end in contact (or at the separation)
    for k in range(start + 1, n):
        if touched[k] or velocity[k] <= 0.0:
            return 0.0  # back on the wall, or the apex, before the read gap
        if gap[k] >= read_gap:
            g0, v0 = gap[k - 1], velocity[k - 1]
            if g0 >= read_gap or gap[k] == g0:
                return float(velocity[k])
            return float(v0 + (velocity[k] - v0) * (read_gap - g0) / (gap[k] - g0))
    return 0.0
