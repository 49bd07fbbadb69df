"""Towed sphere against Schiller-Naumann drag with Di Felice's tube factor: C_D at Re x d/h, its
error beside its cost. One sphere moves at constant U along the axis of a closed tube of liquid at
rest (warp_tumbler.drag.TowedSphere: D = 6 d, gravity off, started impulsively, drag averaged over
the last 5 d of 15 d of travel); the drag is minus the impulse its forcing gave the liquid
(LiquidStepper.hydrodynamic_impulse). Prints what ran and one 'RESULT {...}' line per case.

    python benchmarks/bench_drag.py --device cpu --cells-per-diameter 4
    python benchmarks/bench_drag.py --device cuda:0 --cells-per-diameter 4 6 8 12 16 --viscous-number 0.1 --max-wall 170
    python benchmarks/bench_drag.py --reynolds 10 --cells-per-diameter 8 --viscous-number 0.1 0.05 0.025   # time step
    python benchmarks/bench_drag.py --reynolds 0.5 --tube-ratio 4 --travel 4 --window 2   # Haberman's exact factor
    python benchmarks/bench_drag.py --reynolds 0.5 --tube-ratio 4 --travel 4 --window 2 --marker-passes 1 2 4   # multi-direct forcing

The drag depends on the fluid step through nu dt / h^2 (reported as viscous_number; docs/COUPLING.md),
so a resolution sweep is made at a fixed fraction of the explicit limits. Cases run cheapest first;
with --max-wall a case whose estimated time (cell-steps at the rate the largest case so far ran)
would end past the budget is skipped and reported as skipped.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
import warp as wp

from bench_common import emit  # noqa: E402  (a sibling script module)

from warp_tumbler.config import config_from_dict
from warp_tumbler.scene import fluid_grid_for
from warp_tumbler.drag import (TowedSphere, drag_coefficient, haberman_drag_coefficient, schiller_naumann,
                               tube_drag_factor)
from warp_tumbler.kernels import coupling as ck
from warp_tumbler.simulation import Simulation, SimulationError


def step_label(case: TowedSphere) -> str:
    if case.viscous_number is None:
        label = f"step {case.step_safety:g} of the limit"
    else:
        label = f"nu dt/h^2 {case.viscous_number:g} (cap {case.step_safety:g} of the limit)"
    return (f"{label}, {case.time_scheme}, {case.viscosity_scheme} viscosity, {case.coupling} coupling, {case.marker_passes or 'default'} marker pass(es), retraction "
            f"{'default' if case.marker_retraction is None else f'{case.marker_retraction:g} h'}, "
            f"body retraction {case.body_retraction:g} h")


def case_cost(case: TowedSphere) -> tuple[int, int]:
    """(cells, fluid steps) of a case, before building it."""
    cfg = config_from_dict(case.scene())
    steps = 2 * math.ceil(case.duration / case.time_step / 2.0)
    return fluid_grid_for(cfg).cell_count, steps


def run_case(case: TowedSphere, device: str) -> dict:
    """Build, run and measure one case."""
    start = time.perf_counter()
    cfg = config_from_dict(case.scene())
    sim = Simulation(cfg, device=device, position=np.array(case.start_position()))
    sim.settle()
    stepper = sim.stepper
    times, impulses, parts, angular = [], [], [], []

    def on_snapshot(snap):
        force_impulse, torque_impulse = stepper.hydrodynamic_impulse()
        times.append(snap["time"])
        impulses.append(force_impulse[0])
        angular.append(torque_impulse[0])
        parts.append(stepper.forcing_impulse.numpy()[0].astype(np.float64))

    setup = time.perf_counter() - start
    run_start = time.perf_counter()
    sim.run(on_snapshot=on_snapshot)
    wall = time.perf_counter() - run_start
    t = np.array(times)
    impulse, part, torque = np.array(impulses), np.array(parts), np.array(angular)
    t_a, t_b = case.averaging_window
    a, b = int(np.argmin(np.abs(t - t_a))), int(np.argmin(np.abs(t - t_b)))
    span = t[b] - t[a]
    force = (impulse[b] - impulse[a]) / span  # mean hydrodynamic force on the sphere [N]
    mid = int(np.argmin(np.abs(t - 0.5 * (t[a] + t[b]))))

    def coefficient(f):
        return drag_coefficient(force=-f, density=case.fluid_density, speed=case.speed, diameter=case.diameter)

    drag = coefficient(force[2])
    halves = ((coefficient((impulse[mid, 2] - impulse[a, 2]) / (t[mid] - t[a])),
               coefficient((impulse[b, 2] - impulse[mid, 2]) / (t[b] - t[mid]))) if a < mid < b else (1.0, 1.0))
    before_share = float((part[b, ck.FORCING_BEFORE, 2] - part[a, ck.FORCING_BEFORE, 2])
                         / (part[b, :, 2].sum() - part[a, :, 2].sum()))
    reference = case.reference_drag_coefficient
    stability = stepper.solver.stability()
    steps = round(t[-1] / sim.plan.fluid_dt)
    cells = stepper.grid.cell_count
    reynolds = case.fluid_density * case.speed * case.diameter / case.viscosity
    creeping = haberman_drag_coefficient(reynolds, 1.0 / case.tube_ratio)
    return {
        "bench": "drag", "device": f"{device} ({wp.get_device(device).name})",
        "reynolds": reynolds, "cells_per_diameter": case.cells_per_diameter, "tube_ratio": case.tube_ratio,
        "coupling": case.coupling, "marker_retraction": case.marker_retraction, "marker_passes": case.marker_passes,
        "time_scheme": case.time_scheme, "viscosity_scheme": case.viscosity_scheme, "step_safety": case.step_safety,
        "body_retraction": case.body_retraction,
        "requested_viscous_number": case.viscous_number,
        "grid": list(stepper.grid.shape), "cells": cells, "fluid_dt_d_over_U": sim.plan.fluid_dt * case.speed / case.diameter,
        "viscous_number": case.viscosity / case.fluid_density * sim.plan.fluid_dt / stepper.grid.spacing**2,
        "cell_reynolds": reynolds / case.cells_per_diameter,
        "fluid_steps": steps, "window_d": [t[a] * case.speed / case.diameter, t[b] * case.speed / case.diameter],
        "drag_coefficient": drag, "reference": reference, "relative_error": drag / reference - 1.0,
        "schiller_naumann": schiller_naumann(reynolds), "tube_factor": tube_drag_factor(1.0 / case.tube_ratio, reynolds),
        # creeping flow's exact answer in the tube (Haberman & Sayre), the reference as Re -> 0
        "haberman_stokes": creeping, "relative_to_haberman_stokes": drag / creeping - 1.0,
        "window_halves_drift": halves[1] / halves[0] - 1.0,
        "side_force_ratio": float(np.hypot(force[0], force[1]) / abs(force[2])),
        "torque_d_over_drag": float(np.linalg.norm((torque[b] - torque[a]) / span) / (abs(force[2]) * case.diameter)),
        "p2_volume_share": before_share,
        "worst_dt_over_limit": stability.worst_ratio,
        "setup_s": setup, "wall_s": wall, "ms_per_step": 1e3 * wall / steps,
        "cell_steps_per_s": cells * steps / wall,
    }


def main(argv=None):
    wp.config.log_level = wp.LOG_ERROR
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--reynolds", type=float, nargs="+", default=[10.0, 50.0, 100.0])
    p.add_argument("--cells-per-diameter", type=float, nargs="+", default=[4.0])
    p.add_argument("--tube-ratio", type=float, default=6.0, help="D/d")
    p.add_argument("--travel", type=float, default=15.0, help="distance run [d]")
    p.add_argument("--window", type=float, default=5.0, help="averaged over the last this many d")
    p.add_argument("--step-safety", type=float, nargs="+", default=[0.8],
                   help="fluid step over the smallest explicit limit (several: a time-step sweep)")
    p.add_argument("--viscous-number", type=float, nargs="+", default=[None],
                   help="nu dt / h^2 where the limits allow (several: a time-step sweep); default: the limit rule")
    p.add_argument("--coupling", nargs="+", default=["direct"], choices=["direct", "seed"],
                   help="[liquid] coupling (several: a sweep)")
    p.add_argument("--marker-retraction", type=float, nargs="+", default=[None],
                   help="[cells]; default: the coupling's (direct: Breugem's 0.3, seed: 0) (several: a sweep)")
    p.add_argument("--body-retraction", type=float, nargs="+", default=[0.0],
                   help="[liquid] body_retraction [cells]: the whole forced body this far in (several: a sweep)")
    p.add_argument("--marker-passes", type=int, nargs="+", default=[None],
                   help="[liquid] marker_forcing_passes, multi-direct forcing (several: a sweep)")
    p.add_argument("--time-scheme", nargs="+", default=["euler"], choices=["euler", "rk3"],
                   help="[liquid] time_scheme (several: a sweep); rk3 runs at cfl_number 1.7 within its own region")
    p.add_argument("--viscosity-scheme", nargs="+", default=["explicit"], choices=["explicit", "crank_nicolson"],
                   help="[liquid] viscosity_scheme (several: a sweep); crank_nicolson lifts the viscous limit")
    p.add_argument("--max-wall", type=float, default=None, help="skip cases that would end past this many s")
    p.add_argument("--device", default=None)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    wp.init()
    device = args.device or ("cuda:0" if wp.is_cuda_available() else "cpu")
    cases = [TowedSphere(reynolds=re, cells_per_diameter=n, tube_ratio=args.tube_ratio, travel=args.travel,
                         window=args.window, front_gap=args.tube_ratio, step_safety=safety,
                         viscous_number=r, marker_retraction=retraction, marker_passes=passes, body_retraction=body,
                         coupling=coupling, time_scheme=scheme, viscosity_scheme=viscosity)
             for scheme in args.time_scheme for viscosity in args.viscosity_scheme for coupling in args.coupling for n in args.cells_per_diameter for re in args.reynolds for safety in args.step_safety
             for r in args.viscous_number for retraction in args.marker_retraction for passes in args.marker_passes
             for body in args.body_retraction]
    costs = {c: case_cost(c) for c in cases}
    cases.sort(key=lambda c: costs[c][0] * costs[c][1])
    print(f"bench_drag on {device} ({wp.get_device(device).name}): towed sphere, D/d = {args.tube_ratio:g}, "
          f"travel {args.travel:g} d, window {args.window:g} d", flush=True)
    for c in cases:
        cells, steps = costs[c]
        print(f"  Re {c.reynolds:g}, d/h {c.cells_per_diameter:g}, {step_label(c)}: {cells} cells x {steps} steps",
              flush=True)
    begin = time.perf_counter()
    rate = None  # cell-steps per wall second of the largest case so far
    largest = 0
    for c in cases:
        cells, steps = costs[c]
        elapsed = time.perf_counter() - begin
        if args.max_wall is not None and rate is not None and elapsed + cells * steps / rate > args.max_wall:
            print(f"skipped Re {c.reynolds:g}, d/h {c.cells_per_diameter:g}, {step_label(c)}: ~{cells * steps / rate:.0f} s estimated, "
                  f"{args.max_wall - elapsed:.0f} s of the budget left", flush=True)
            emit({"bench": "drag", "skipped": True, "reynolds": c.reynolds, "cells_per_diameter": c.cells_per_diameter,
                  "estimated_s": cells * steps / rate}, args.out)
            continue
        try:
            result = run_case(c, device)
        except SimulationError as e:  # a blow-up ends this case only
            print(f"failed Re {c.reynolds:g}, d/h {c.cells_per_diameter:g}: {e}", flush=True)
            emit({"bench": "drag", "failed": str(e), "reynolds": c.reynolds, "cells_per_diameter": c.cells_per_diameter},
                 args.out)
            continue
        if cells >= largest:
            largest, rate = cells, result["cell_steps_per_s"]
        print(f"Re {result['reynolds']:g}, d/h {c.cells_per_diameter:g}, nu dt/h^2 {result['viscous_number']:.3g}, "
              f"{step_label(c)}: "
              f"C_D {result['drag_coefficient']:.4g} vs "
              f"{result['reference']:.4g} ({100 * result['relative_error']:+.2f}%), {result['fluid_steps']} steps in "
              f"{result['wall_s']:.1f} s ({result['ms_per_step']:.2f} ms/step)", flush=True)
        emit(result, args.out)


if __name__ == "__main__":
    main()
