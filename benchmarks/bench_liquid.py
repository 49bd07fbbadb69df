"""The oil tumbler's cost: simulated s per wall s of a whole coupled step replayed as one graph, and
the GPU time of each phase (DEM, forcing, advance, pressure) from CUDA activity timing of an eager
step. Prints what ran, on which device, and the state it ran on. One 'RESULT {...}' line.

    python benchmarks/bench_liquid.py --scene oil_5rpm --device cuda:0
    python benchmarks/bench_liquid.py --scene test_liquid_tiny --device cpu --warm 0.01 --measure 0.01

--deterministic compiles the liquid kernels in Warp's run-to-run deterministic mode (what
`simulate --deterministic` does), to measure its cost beside a run without it. The phase split
comes from eager launches, where each deterministic launch also waits for the host once.
"""

from __future__ import annotations

import argparse
import contextlib
import time
import tomllib
from collections import defaultdict

import numpy as np
import warp as wp

from bench_common import emit  # noqa: E402  (sibling script modules)
from bench_pressure import BANDWIDTH, GRAPH_NODE_S, floor_estimate  # noqa: E402

from warp_tumbler.bench.cases import device_label, timed_advance
from warp_tumbler.config import load_config
from warp_tumbler.simulation import Simulation


def phase_floors(stepper, iterations: int, launches: dict) -> dict:
    """Lower bound [us] on each phase's GPU time per fluid step: max(bytes / bandwidth, launches x graph
    node), with bytes counted from what the phase must read and write at least once per cell:
    advance: u, v, w, rho, mu in, u~ out, the stability reduction's read of u (44 B/cell);
    pressure: rhs (u~ in, b out: 16 B), beta from rho (4 + 12 B), the iterations (floor_estimate),
    correction (phi, beta, u rw: 40 B); forcing: alpha out per face, rho and mu out (20 B/cell);
    dem: the substeps' graph nodes (338 spheres move a few kB each)."""
    cells = stepper.grid.cell_count
    floors = floor_estimate(stepper.grid)
    options = stepper.solver.pressure.options
    per_iteration = (floors["multigrid"][options.multigrid_layout]["mg_floor_us"] if options.method == "multigrid"
                     else floors["jacobi_floor_us"])
    bytes_floor = {"advance": 44 * cells, "pressure": 72 * cells, "forcing": 20 * cells, "dem": 0}
    out = {}
    for name, n in launches.items():
        out[name] = max(1e6 * bytes_floor.get(name, 0) / BANDWIDTH, 1e6 * n * GRAPH_NODE_S)
    if "pressure" in out:
        out["pressure"] += iterations * per_iteration
    return out


# The phases of a stage (liquid.LiquidStepper._stage) by the stepper's and solver's methods that launch them
PHASE_METHODS = {
    "dem": lambda stepper: [(stepper.dem, "issue_block")],
    "forcing": lambda stepper: [(stepper, name) for name in ("_drive_walls", "_mixture_into", "force_to_spheres",
                                                             "force_to_surfaces", "force_to_drum", "move_spheres",
                                                             "rigidify")],
    "advance": lambda stepper: [(stepper.solver, "check_stability"), (stepper.solver, "advance_momentum")],
    "pressure": lambda stepper: [(stepper.solver, "project")],
}


@contextlib.contextmanager
def phases_timed(stepper, timer):
    """Each phase method of `stepper` runs inside timer(phase) while this is open (instance
    attributes shadow the methods; removed on exit)."""
    wrapped = []
    for phase, methods in PHASE_METHODS.items():
        for owner, name in methods(stepper):
            method = getattr(owner, name)

            def timed(*args, _method=method, _phase=phase, **kwargs):
                with timer(_phase):
                    return _method(*args, **kwargs)

            setattr(owner, name, timed)
            wrapped.append((owner, name))
    try:
        yield
    finally:
        for owner, name in wrapped:
            delattr(owner, name)


class PhaseTimer:
    """GPU kernel time per phase name, summed over the eager launches inside each `with`."""

    def __init__(self):
        self.ms = defaultdict(float)
        self.launches = defaultdict(int)
        self.kernel_ms = defaultdict(float)  # (phase, kernel name) -> ms: where inside a phase the time goes
        self.kernel_launches = defaultdict(int)
        self.active = False

    @contextlib.contextmanager
    def __call__(self, name: str):
        if self.active:
            wp.timing_begin(cuda_filter=wp.TIMING_KERNEL)
        yield
        if self.active:
            for r in wp.timing_end():
                self.ms[name] += r.elapsed
                self.launches[name] += 1
                self.kernel_ms[name, r.name] += r.elapsed
                self.kernel_launches[name, r.name] += 1


def main(argv=None):
    wp.config.log_level = wp.LOG_ERROR
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scene", default="oil_5rpm")
    p.add_argument("--warm", type=float, default=0.4, help="simulated s of rotation before timing")
    p.add_argument("--measure", type=float, default=1.0, help="simulated s timed (graph replay)")
    p.add_argument("--profile-blocks", type=int, default=3, help="eager blocks under CUDA activity timing")
    p.add_argument("--top-kernels", type=int, default=25, help="kernels listed by GPU time in the phase split")
    p.add_argument("--device", default=None)
    p.add_argument("--out", default=None)
    p.add_argument("--deterministic", action="store_true", help="Warp's run-to-run deterministic liquid kernels")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a scene key (a TOML value), e.g. liquid.pressure_smoothing_sweeps=2; repeatable")
    args = p.parse_args(argv)
    wp.init()
    device = args.device or ("cuda:0" if wp.is_cuda_available() else "cpu")
    if args.deterministic:
        from warp_tumbler.determinism import enable_deterministic

        enable_deterministic("run_to_run")  # before the Simulation builds its solvers and graphs
    overrides = {}
    for item in args.set:
        key, _, value = item.partition("=")
        overrides[key.strip()] = tomllib.loads(f"v = {value.strip()}")["v"]
    overrides.setdefault("liquid.step_control", "fixed")  # the cost of one step: a live scene's at its time_step
    cfg = load_config(args.scene, overrides)
    sim = Simulation(cfg, device=device)
    t0 = time.perf_counter()
    fill = sim.settle()
    settle_wall = time.perf_counter() - t0
    stepper = sim.stepper
    block_time = sim.plan.block_time
    t0 = time.perf_counter()
    stepper.advance(1)  # capture and first replay (compiles every module)
    wp.synchronize_device(device)
    first_wall = time.perf_counter() - t0
    stepper.advance(max(1, round(args.warm / block_time)))
    blocks = max(1, round(args.measure / block_time))
    wall = timed_advance(stepper, blocks, device)
    sim.check_flags(during="benchmark")
    stats = stepper.pressure_stats()
    fluid_steps = 2 * blocks

    phases, top_kernels = {}, []
    if wp.get_device(device).is_cuda and args.profile_blocks > 0:
        timer = PhaseTimer()
        with phases_timed(stepper, timer):
            stepper.issue_block()  # eager warm-up (the eager path's own first launches)
            timer.active = True
            iterations_before = stepper.pressure_stats().total_iterations
            for _ in range(args.profile_blocks):
                stepper.issue_block()
            wp.synchronize_device(device)
        steps = 2 * args.profile_blocks
        launches = {name: timer.launches[name] / steps for name in timer.ms}
        iterations = (stepper.pressure_stats().total_iterations - iterations_before) / steps
        floors = phase_floors(stepper, iterations, launches)
        phases = {name: {"gpu_ms_per_step": ms / steps, "launches_per_step": launches[name],
                         "floor_ms_per_step": 1e-3 * floors[name], "fraction_of_floor": 1e-3 * floors[name] / (ms / steps)}
                  for name, ms in timer.ms.items()}
        kernels = sorted(timer.kernel_ms.items(), key=lambda item: -item[1])
        top_kernels = [{"phase": phase, "kernel": kernel, "gpu_us_per_step": 1e3 * ms / steps,
                        "launches_per_step": timer.kernel_launches[phase, kernel] / steps}
                       for (phase, kernel), ms in kernels[:args.top_kernels]]
        for row in top_kernels:
            print(f"# {row['phase']:9s} {row['gpu_us_per_step']:8.1f} us/step {row['launches_per_step']:6.1f} launches  {row['kernel']}")
    speeds = np.linalg.norm(sim.state.velocity.numpy(), axis=1)
    result = {
        "bench": "liquid", "scene": args.scene, "overrides": overrides, "device": device_label(device), "deterministic": args.deterministic,
        "grid": list(stepper.grid.shape), "spheres": cfg.particles.count, "fluid_dt": sim.plan.fluid_dt,
        "dem_substeps_per_fluid_step": sim.plan.substeps_per_fluid_step,
        "settled": fill.settled, "settle_sim_s": fill.settle_time, "settle_wall_s": settle_wall,
        "first_block_wall_s": first_wall, "measured_sim_s": blocks * block_time, "wall_s": wall,
        "sim_s_per_wall_s": blocks * block_time / wall, "ms_per_fluid_step": 1e3 * wall / fluid_steps,
        "pressure_iterations_last": stats.iterations, "pressure_residual_last": stats.relative_residual,
        "max_sphere_speed": float(speeds.max()), "phases": phases,
        "phase_gpu_ms_sum": sum(v["gpu_ms_per_step"] for v in phases.values()),
        "launches_per_step": sum(v["launches_per_step"] for v in phases.values()),
        "top_kernels": top_kernels,
    }
    emit(result, args.out)


if __name__ == "__main__":
    main()
