"""A sphere settling from rest in a closed container of still liquid: ten Cate et al. (2002, Phys.
Fluids 14, 4012), the standard test of a particle-resolved coupling (Breugem 2012; Kempe &
Froehlich 2012). Built through the public config: the drum at rest, its axis vertical.

ten Cate's box is 100 x 100 x 160 mm. By default the container is the drum, a cylinder of 100 mm
across and 160 mm high, whose side walls are up to 2^(1/2) closer in the corners' directions;
liquid={"container": "box"} gives their box: the grid's own no-slip walls, its side 100 mm
rounded up to whole cells (within h/2 of it).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from warp_tumbler.config import Config, config_from_dict


@dataclass(frozen=True)
class TenCateCase:
    """One of ten Cate's four silicone oils: density [kg/m^3], dynamic viscosity [Pa s], and u_inf
    [m/s], the terminal speed their 15 mm nylon sphere (1120 kg/m^3) would reach in an unbounded
    liquid, as their table gives it (Abraham's drag law reproduces it: abraham_terminal_speed). Their
    Re and St are formed with u_inf. It is a drag law's number, not a peak measured in their box (side
    6.7 d): measured_peak_speed is that, where a digitisation of their measured curve is at hand
    (docs/COUPLING.md)."""

    name: str
    fluid_density: float
    viscosity: float
    terminal_speed: float
    measured_peak_speed: float | None = None
    """The peak of their measured settling speed in the box [m/s], digitised (None: not at hand)."""

    @property
    def reynolds(self) -> float:
        return self.fluid_density * self.terminal_speed * TEN_CATE_DIAMETER / self.viscosity


TEN_CATE_DIAMETER = 0.015
TEN_CATE_PARTICLE_DENSITY = 1120.0
# measured peaks: E1 from SedFoam's digitisation of their Fig. 5b (tutorialsDyM/Py/DATA/
# tenCate2002velocityRe1.5.csv, its largest point); E4 from Lethe's (examples/sharp-immersed-boundary/
# sedimentation-1-particle/ten-cate-E4.dat, 12.315 cm/s at 0.87-0.96 s, digitised to 0.02 cm/s)
TEN_CATE_CASES = {c.name: c for c in (
    TenCateCase("E1", 970.0, 0.373, 0.038, measured_peak_speed=0.03828),
    TenCateCase("E2", 965.0, 0.212, 0.060),
    TenCateCase("E3", 962.0, 0.113, 0.091),
    TenCateCase("E4", 960.0, 0.058, 0.128, measured_peak_speed=0.12315),
)}


def abraham_terminal_speed(case: TenCateCase, *, diameter: float = TEN_CATE_DIAMETER,
                           particle_density: float = TEN_CATE_PARTICLE_DENSITY, gravity: float = 9.81) -> float:
    """Terminal speed [m/s] of the sphere in an unbounded liquid with Abraham's (1970) drag law,
    C_D = 24 / 9.06^2 (1 + 9.06 / Re^(1/2))^2: the buoyant weight balanced by the drag (bisection)."""
    weight = (particle_density - case.fluid_density) * gravity * math.pi / 6.0 * diameter**3
    low, high = 0.0, 10.0
    for _ in range(100):
        speed = 0.5 * (low + high)
        reynolds = case.fluid_density * speed * diameter / case.viscosity
        drag_coefficient = 24.0 / 9.06**2 * (1.0 + 9.06 / math.sqrt(reynolds)) ** 2
        drag = 0.5 * case.fluid_density * speed**2 * math.pi / 4.0 * diameter**2 * drag_coefficient
        low, high = (speed, high) if drag < weight else (low, speed)
    return 0.5 * (low + high)


CONTAINER_DIAMETER = 0.100
CONTAINER_HEIGHT = 0.160
RELEASE_HEIGHT = 0.120  # the sphere's centre above the bottom [m]


def settling_container_scene(case: TenCateCase, *, cells_per_diameter: float, viscous_number: float,
                             duration: float, liquid: dict | None = None, diameter: float = TEN_CATE_DIAMETER,
                             particle_density: float = TEN_CATE_PARTICLE_DENSITY) -> Config:
    """The container scene with the fluid step nu dt / h^2 = viscous_number (h: the grid the drum's
    height in whole cells gives) and snapshots every whole block near 0.01 s. Scaled cases (tests)
    shrink the sphere and the container together through `diameter`."""
    scale = diameter / TEN_CATE_DIAMETER
    height = CONTAINER_HEIGHT * scale
    cells = max(2, round(height * cells_per_diameter / diameter))
    h = height / cells
    nu = case.viscosity / case.fluid_density
    dt = viscous_number * h * h / nu
    interval = 2.0 * dt * max(1, math.ceil(0.01 * scale / (2.0 * dt) - 1e-9))
    duration = interval * max(1, round(duration / interval))
    return config_from_dict({
        "scene": {"name": f"settling_{case.name}", "gravity": [0.0, 0.0, -9.81]},
        "drum": {"diameter": CONTAINER_DIAMETER * scale, "width": height, "rotation_rpm": 0.0},
        "particles": {"count": 1, "diameter": diameter, "density": particle_density},
        "fill": {"settle": False}, "contact": {"stiffness_normal": 2.0e4 * scale},
        "liquid": {"density": case.fluid_density, "kinematic_viscosity": nu, "cells_per_diameter": cells_per_diameter,
                   "margin_cells": 2, "time_step": dt, **(liquid or {})},
        "run": {"duration": duration}, "output": {"snapshot_interval": interval}})


def settle_in_container(case: TenCateCase, *, device: str, cells_per_diameter: float, viscous_number: float,
                        duration: float = 0.9, liquid: dict | None = None, diameter: float = TEN_CATE_DIAMETER,
                        particle_density: float = TEN_CATE_PARTICLE_DENSITY) -> dict:
    """Release from rest on the axis, RELEASE_HEIGHT (scaled) above the bottom; returns the speed
    series and its peak beside ten Cate's u_inf (for the unscaled case): peak_over_terminal is
    peak / u_inf, peak_over_measured peak / their measured peak where it is at hand (TenCateCase)."""
    from warp_tumbler.simulation import Simulation

    cfg = settling_container_scene(case, cells_per_diameter=cells_per_diameter, viscous_number=viscous_number,
                                   duration=duration, liquid=liquid, diameter=diameter,
                                   particle_density=particle_density)
    scale = diameter / TEN_CATE_DIAMETER
    sim = Simulation(cfg, device=device, position=np.array([[0.0, 0.0, RELEASE_HEIGHT * scale]]))
    sim.settle()
    times, speeds = [], []

    def record(snapshot):
        times.append(float(snapshot["time"]))
        speeds.append(float(-snapshot["velocity"][0, 2]))

    start = time.perf_counter()
    sim.run(on_snapshot=record)
    wall = time.perf_counter() - start
    grid = sim.stepper.grid
    nu = case.viscosity / case.fluid_density
    peak = max(speeds)
    return {"case": case.name, "grid": list(grid.shape), "cells_per_diameter": diameter / grid.spacing,
            "fluid_dt": sim.plan.fluid_dt, "viscous_number": nu * sim.plan.fluid_dt / grid.spacing**2,
            "simulated_s": times[-1], "wall_s": wall, "time": times, "speed": speeds, "peak_speed": peak,
            "peak_time": times[int(np.argmax(speeds))], "terminal_speed": case.terminal_speed,
            "peak_over_terminal": peak / case.terminal_speed,
            "peak_over_measured": None if case.measured_peak_speed is None or scale != 1.0 else peak / case.measured_peak_speed}
