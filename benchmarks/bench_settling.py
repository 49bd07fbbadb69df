"""Settling sphere in a tube against Schiller-Naumann drag and the Haberman wall factor, at a given
d/h: the liquid coupling's accuracy beside its cost. Prints what ran and one 'RESULT {...}' line.

    python benchmarks/bench_settling.py --cells-per-diameter 4 --device cpu
    python benchmarks/bench_settling.py --cells-per-diameter 8 --device cuda:0
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import warp as wp

from bench_common import emit  # noqa: E402  (a sibling script module)

from warp_tumbler.config import config_from_dict
from warp_tumbler.drag import terminal_speed_in_tube
from warp_tumbler.simulation import Simulation


def main(argv=None):
    wp.config.log_level = wp.LOG_ERROR
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cells-per-diameter", type=float, default=4.0)
    p.add_argument("--duration", type=float, default=0.3, help="simulated s (terminal speed by ~0.05 s)")
    p.add_argument("--device", default=None)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    wp.init()
    device = args.device or ("cuda:0" if wp.is_cuda_available() else "cpu")
    d, rho_p, rho_f, mu, g = 0.006, 2490.0, 919.0, 0.4, 9.81
    tube_radius, length = 2.0 * d, 6.0 * d
    h = d / args.cells_per_diameter
    dt = min(1.0 / 3000.0, 0.4 * rho_f * h * h / (6.0 * mu))  # 40% of the explicit viscous limit
    cfg = config_from_dict({
        "scene": {"name": "settling", "gravity": [0.0, 0.0, -g]},
        "drum": {"diameter": 2.0 * tube_radius, "width": length, "rotation_rpm": 0.0},
        "particles": {"count": 1, "diameter": d, "density": rho_p},
        "fill": {"settle": False}, "contact": {"stiffness_normal": 2.0e4},
        "liquid": {"density": rho_f, "kinematic_viscosity": mu / rho_f, "cells_per_diameter": args.cells_per_diameter,
                   "margin_cells": 2, "time_step": dt},
        "run": {"duration": args.duration}, "output": {"snapshot_interval": 0.05}})
    sim = Simulation(cfg, device=device, position=np.array([[0.0, 0.0, length - 1.5 * d]]))
    sim.settle()
    snaps = []
    start = time.perf_counter()
    sim.run(on_snapshot=snaps.append)
    wall = time.perf_counter() - start
    expected = terminal_speed_in_tube(diameter=d, tube_radius=tube_radius, particle_density=rho_p,
                                      fluid_density=rho_f, viscosity=mu, gravity=g)
    speed = float(-snaps[-1]["velocity"][0, 2])
    result = {"bench": "settling", "device": f"{device} ({wp.get_device(device).name})",
              "cells_per_diameter": args.cells_per_diameter, "grid": list(sim.stepper.grid.shape),
              "fluid_dt": sim.plan.fluid_dt, "simulated_s": args.duration, "wall_s": wall,
              "terminal_speed": speed, "expected": expected, "relative_error": speed / expected - 1.0,
              "reynolds": rho_f * speed * d / mu}
    emit(result, args.out)


if __name__ == "__main__":
    main()
