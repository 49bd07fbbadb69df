"""Liquid-solver step benchmark: cost of a fluid step on the seed grid, and step cost against grid
error for the manufactured no-slip flow of the tests (a resolution sweep).

    python benchmarks/bench_fluid.py seed --device cuda:0 --out results.jsonl
    python benchmarks/bench_fluid.py mms  --device cuda:0 --out results.jsonl

seed: the seed drum's box (152 x 152 x 37), oil with the bed's density (bench_pressure.bed_density),
both end plates at 5 rpm, dt = 1 ms, and no gravity: without the particle forcing of the coupled
solver the "spheres" are only dense liquid, which under gravity free-falls past the explicit limits
within ~50 steps; the end plates alone drive a flow of the drum's speed (Omega R = 0.047 m/s). A
step = check_stability + advance_momentum + project, two steps (ping-pong states) captured as one
CUDA graph and replayed. Reported per step: wall time, pressure iterations (device counters), the
time of the advance and check phases alone, and the explicit limits (a violation is reported, not
raised).

mms: tests/fluid_helpers.py's forced flow in the unit box (variable rho and mu, every wall no-slip),
AB2 with dt proportional to h, to t = 0.04 s: max velocity error against the exact solution, and the
cost of one step at that resolution (a captured step with the force held fixed).

Prints one JSON line per case ('RESULT {...}'); --out appends them to a JSON-lines file.
"""

from __future__ import annotations

import argparse
import math
import pathlib
import sys
import time

import numpy as np
import warp as wp

from bench_common import emit, replay  # noqa: E402  (a sibling script module)

from warp_tumbler.fluid import FluidModel, FluidSolver
from warp_tumbler.fluid_grid import FaceField, FluidGrid
from warp_tumbler.pressure_solver import PressureOptions

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "tests"))
import bench_pressure as bp  # noqa: E402
import fluid_helpers as fh  # noqa: E402




def timed(device, fn, repeats: int) -> float:
    fn()
    wp.synchronize_device(device)
    t0 = time.perf_counter()
    for _ in range(repeats):
        fn()
    wp.synchronize_device(device)
    return (time.perf_counter() - t0) / repeats


def bench_seed(args):
    device = wp.get_device(args.device)
    grid = bp.seed_grid(args.cells_across_width)
    rho = bp.bed_density(grid)
    omega = bp.RPM * 2 * math.pi / 60
    cases = [("multigrid", True, "euler"), ("multigrid", False, "euler"), ("multigrid", True, "ab2"),
             ("jacobi", True, "euler"), ("jacobi", False, "euler")]
    for method, warm, scheme in cases:
        model = FluidModel(grid=grid, gravity=(0.0, 0.0, 0.0), time_scheme=scheme,
                           pressure=PressureOptions(method=method, tolerance=args.tolerance, warm_start=warm))
        solver = FluidSolver(model, device=device)
        solver.set_wall_angular_velocity(bottom=omega, top=omega)
        a, b = (solver.state(density=rho, viscosity=bp.OIL_VISCOSITY) for _ in range(2))
        for _ in range(args.warm_steps):  # past the first, hydrostatic, solve
            solver.step(state_in=a, state_out=b, dt=bp.DT)
            a, b = b, a

        def two_steps():
            solver.step(state_in=a, state_out=b, dt=bp.DT)
            solver.step(state_in=b, state_out=a, dt=bp.DT)

        run = replay(device, two_steps)
        before = solver.pressure.stats()
        per_step = timed(device, run, args.repeats) / 2
        after = solver.pressure.stats()
        iterations = (after.total_iterations - before.total_iterations) / max(1, after.solves - before.solves)
        advance = replay(device, lambda: solver.advance_momentum(state_in=a, state_out=b, dt=bp.DT))
        advance_s = timed(device, advance, args.repeats)
        check = replay(device, lambda: solver.check_stability(state=a, dt=bp.DT))
        check_s = timed(device, check, args.repeats)
        report = solver.stability()
        emit(dict(bench="fluid_seed_step", device=f"{device} ({device.name})", grid=list(grid.shape), method=method, warm_start=warm,
                  scheme=scheme, tolerance=args.tolerance, ms_per_step=1e3 * per_step, advance_ms=1e3 * advance_s, check_ms=1e3 * check_s,
                  project_ms=1e3 * (per_step - advance_s - check_s), iterations_per_solve=iterations,
                  relative_residual=after.relative_residual, unconverged=after.unconverged_solves, restarts=after.restarts,
                  steps_timed=2 * (args.repeats + 1), warm_steps=args.warm_steps, dt=bp.DT, dt_max=report.dt_max,
                  worst_dt_ratio=report.worst_ratio, violations=report.violations, sim_s_per_wall_s=bp.DT / per_step), args.out)


def bench_mms(args):
    device = wp.get_device(args.device)
    for n in args.sizes:
        grid = FluidGrid(shape=(n, n, n), spacing=1.0 / n)
        dt = 0.002 * 16 / n
        steps = int(round(0.04 / dt))
        model = FluidModel(grid=grid, gravity=(0.0, 0.0, 0.0), time_scheme="ab2", pressure=PressureOptions(tolerance=1e-7))
        solver = FluidSolver(model, device=device)
        x = grid.cell_centres()
        a, b = (solver.state(density=fh.box_density(*x), viscosity=fh.box_viscosity(*x)) for _ in range(2))
        t0 = time.perf_counter()
        forcing = fh.BoxFlowForcing(grid, amplitude=0.3, omega=20.0)
        setup_s = time.perf_counter() - t0
        a.velocity.assign([f.astype(np.float32) for f in fh.box_flow_discrete_curl(grid, 0.3 * forcing.time_factor(0.0)[0])])
        force = FaceField.zeros(grid, device=device)
        for k in range(steps):
            force.assign(forcing.force((k + 0.5) * dt))
            solver.step(state_in=a, state_out=b, dt=dt, force=force)
            a, b = b, a
        exact = forcing.exact(steps * dt)
        error = max(np.abs(a.velocity.components[i].numpy() - exact[i]).max() for i in range(3)) / max(np.abs(e).max() for e in exact)
        report = solver.raise_if_unstable()

        def two_steps():
            solver.step(state_in=a, state_out=b, dt=dt, force=force)
            solver.step(state_in=b, state_out=a, dt=dt, force=force)

        run = replay(device, two_steps)
        before = solver.pressure.stats()
        per_step = timed(device, run, args.repeats) / 2
        after = solver.pressure.stats()
        emit(dict(bench="fluid_mms", device=f"{device} ({device.name})", n=n, dt=dt, steps=steps, max_velocity_error=float(error),
                  ms_per_step=1e3 * per_step, iterations_per_solve=(after.total_iterations - before.total_iterations) / max(1, after.solves - before.solves),
                  worst_dt_ratio=report.worst_ratio, forcing_setup_s=setup_s), args.out)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("what", choices=("seed", "mms"))
    parser.add_argument("--device", default=None)
    parser.add_argument("--cells-across-width", type=int, default=37)
    parser.add_argument("--tolerance", type=float, default=1e-6)
    parser.add_argument("--warm-steps", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=25)
    parser.add_argument("--sizes", type=int, nargs="+", default=[16, 32, 64])
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    wp.config.log_level = wp.LOG_ERROR  # no banner or per-module compile lines
    wp.init()
    if args.device is None:
        args.device = "cuda:0" if wp.is_cuda_available() else "cpu"
    bench_seed(args) if args.what == "seed" else bench_mms(args)


if __name__ == "__main__":
    main()
