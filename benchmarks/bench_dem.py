"""DEM benchmarks: the seed drum (simulated s per wall s) and large drums (particle-substeps/s).
Prints what ran, on which device, and accuracy beside speed. (CPU-GPU agreement:
`warp-tumbler bench --suite consistency`.)

    python benchmarks/bench_dem.py drum  --scene air_5rpm --device cuda:0
    python benchmarks/bench_dem.py large --count 100000 --device cuda:0
    python benchmarks/bench_dem.py anatomy --device cuda:0    # a substep's launch and reductions alone
    python benchmarks/bench_dem.py ensemble --members 1,4,16,64,256,1024 --device cuda:0

Each prints one JSON line (prefixed 'RESULT ') and, with --out, appends it to a JSON-lines file.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

import numpy as np
import warp as wp

from bench_common import emit  # noqa: E402  (a sibling script module)

from warp_tumbler.bench.cases import device_label, timed_advance
from warp_tumbler.config import config_from_dict, config_to_dict, load_config
from warp_tumbler.simulation import Simulation


def apply_lanes(sim, lanes: int, group: int = 0, max_registers: int | None = None):
    """Force the substep kernel's lanes per sphere (warp_tumbler.stepper.contact_layout; 1 = one
    thread per sphere), spheres per block (group) and CUDA register cap for a comparison on one card;
    0 (None for the cap) keeps the automatic choice."""
    if not lanes and not group and max_registers is None:
        return
    for stepper in {id(s): s for s in (sim.stepper, getattr(sim, "settle_stepper", None)) if s is not None}.values():
        if lanes:
            stepper.contact_lanes = lanes
        if group:
            stepper.contact_group = group
        stepper.contact_max_registers = max_registers
        stepper.graph = None


def bench_drum(args):
    """A seed scene after settling and `warm` s of drum rotation (flowing), timed over `measure` s."""
    overrides = {"run.substeps_per_launch": args.substeps_per_launch}
    for item in args.set:
        key, value = item.split("=", 1)
        overrides[key] = json.loads(value)
    cfg = load_config(args.scene, overrides)
    sim = Simulation(cfg, device=args.device, use_graph=not args.no_graph)
    apply_lanes(sim, args.lanes)
    t0 = time.perf_counter()
    fill = sim.settle()
    settle_wall = time.perf_counter() - t0
    block_time = sim.plan.block_time
    sim.stepper.advance(max(1, round(args.warm / block_time)))
    sim.stepper.take_max_overlap()
    blocks = max(1, round(args.measure / block_time))
    wall = timed_advance(sim.stepper, blocks, args.device)
    substeps = blocks * sim.plan.substeps_per_block
    sim.check_flags(during="benchmark")
    max_overlap = sim.stepper.take_max_overlap()
    emit({
        "bench": "drum", "scene": args.scene, "device": device_label(args.device), "graph": not args.no_graph,
        "spheres": cfg.particles.count, "dt": sim.plan.dt, "substeps_per_launch": sim.plan.substeps_per_block,
        "settled": fill.settled, "settle_sim_s": fill.settle_time, "settle_wall_s": settle_wall,
        "measured_sim_s": substeps * sim.plan.dt, "wall_s": wall,
        "sim_s_per_wall_s": substeps * sim.plan.dt / wall, "substeps_per_s": substeps / wall,
        "us_per_substep": 1e6 * wall / substeps,
        "particle_substeps_per_s": substeps * cfg.particles.count / wall,
        "max_overlap_over_d": max_overlap / cfg.particles.diameter,
        "contacts": sim.stepper.contact_count(), "overrides": args.set,
        "mean_listed_neighbours": float(sim.state.neighbour_count.numpy().mean()),
        "lanes": sim.stepper.contact_lanes, "fast_math": args.fast_math,
    }, args.out)


@wp.kernel(enable_backward=False)
def probe_empty(out: wp.array(dtype=wp.vec3)):
    i, lane = wp.tid()
    if i < 0:  # never: the launch alone
        out[0] = wp.vec3(float(lane))


@wp.kernel(enable_backward=False)
def probe_reductions(values: wp.array(dtype=wp.vec3), out: wp.array(dtype=wp.vec3)):
    """The substep's three block reductions (force, torque, largest overlap) and lane 0's write, no contacts."""
    i, lane = wp.tid()
    force = values[i] * float(lane)
    torque = values[i] + wp.vec3(float(lane))
    largest = float(lane)
    force = wp.tile_sum(wp.tile(force, preserve_type=True))[0]
    torque = wp.tile_sum(wp.tile(torque, preserve_type=True))[0]
    largest = wp.tile_max(wp.tile(largest))[0]
    if lane == 0:
        out[i] = force + torque + wp.vec3(largest)


def bench_anatomy(args):
    """What a 16-lane substep's 8 us is made of, on the seed drum's 338 x lanes threads: a launch of the
    same shape that does nothing, then one doing only the three block reductions, each as graph
    replays of 200 launches (the real substep beside them: `drum`)."""
    device = args.device
    spheres, lanes, repeats = 338, args.lanes or 16, 200
    values = wp.full(spheres, wp.vec3(1.0, 2.0, 3.0), dtype=wp.vec3, device=device)
    out = wp.zeros(spheres, dtype=wp.vec3, device=device)
    cases = {"empty launch": (probe_empty, [out]), "three block reductions": (probe_reductions, [values, out])}
    rows = {}
    for name, (kernel, arguments) in cases.items():
        def launches():
            for _ in range(repeats):
                wp.launch_tiled(kernel, dim=[spheres], block_dim=lanes, inputs=arguments, device=device)
        launches()  # compile
        wp.synchronize_device(device)
        if wp.get_device(device).is_cuda:
            with wp.ScopedCapture(device) as capture:
                launches()
            run = lambda: wp.capture_launch(capture.graph)  # noqa: E731
        else:
            run = launches
        run()
        wp.synchronize_device(device)
        start = time.perf_counter()
        for _ in range(5):
            run()
        wp.synchronize_device(device)
        rows[name] = 1e6 * (time.perf_counter() - start) / (5 * repeats)
    emit({"bench": "anatomy", "device": device_label(device), "spheres": spheres, "lanes": lanes,
          "us_per_launch": rows}, args.out)


def large_scene(count: int, *, fill_fraction: float = 0.3):
    """`count` seed beads in a drum of the seed's diameter, made long enough for `fill_fraction`."""
    seed = load_config("air_5rpm")
    bead_volume = math.pi / 6.0 * seed.particles.diameter**3
    width = count * bead_volume / (fill_fraction * math.pi * seed.drum.radius**2)
    data = config_to_dict(seed)
    data["scene"]["name"] = f"large_{count}"
    data["drum"]["width"] = width
    data["particles"]["count"] = count
    # a touching lattice (no jitter) that gravity compresses: dense contacts from the first steps
    data["fill"].update(lattice_spacing=1.0, jitter=0.0, settle=False)
    data["run"]["duration"] = 1.0
    data["output"]["record_start"] = 0.0
    return config_from_dict(data)


def bench_large(args):
    """A dense lattice of `count` spheres collapsing under gravity in a long, turning drum."""
    cfg = large_scene(args.count)
    t0 = time.perf_counter()
    sim = Simulation(cfg, device=args.device, use_graph=not args.no_graph)
    apply_lanes(sim, args.lanes)
    sim.settle()  # settle = false: only sets t = 0 and the drive
    build_wall = time.perf_counter() - t0
    # the lattice first falls onto the cylinder (its lowest row sits ~5 mm above it): ~0.04 s
    warm_blocks = max(1, round(args.warm / sim.plan.block_time))
    sim.stepper.advance(warm_blocks)
    blocks = max(1, args.substeps // sim.plan.substeps_per_block)
    wall = timed_advance(sim.stepper, blocks, args.device)
    substeps = blocks * sim.plan.substeps_per_block
    sim.check_flags(during="benchmark")
    counts = sim.state.neighbour_count.numpy()
    emit({
        "bench": "large", "device": device_label(args.device), "spheres": args.count, "graph": not args.no_graph,
        "drum_width_m": cfg.drum.width, "dt": sim.plan.dt, "substeps": substeps, "wall_s": wall,
        "build_wall_s": build_wall, "us_per_substep": 1e6 * wall / substeps,
        "particle_substeps_per_s": substeps * args.count / wall,
        "warm_sim_s": warm_blocks * sim.plan.block_time,
        "mean_listed_neighbours": float(counts.mean()), "contacts_per_sphere": 2.0 * sim.stepper.contact_count() / args.count,
        "max_overlap_over_d": sim.stepper.take_max_overlap() / cfg.particles.diameter,
        "lanes": sim.stepper.contact_lanes,
    }, args.out)


# bytes a substep moves per sphere from DRAM, partner gathers taken as cache hits: its own state read
# (x 24, v 12, w 12, radius/mass/inertia 12, member 4, count 4, x at build 24, overlap 4 + 4) and
# written (48), its wall springs read and written (72), and per listed partner its index (4) and
# tangential spring read and written (24)
SPHERE_BYTES, PARTNER_BYTES = 100 + 48 + 72, 28


def parse_layouts(text: str):
    """'auto,1x1,4x32:128' -> [None, (1, 1, None), (4, 32, 128)]: lanes x spheres per block of the
    substep kernel, and after a colon its CUDA register cap."""
    layouts = []
    for item in text.split(","):
        if item == "auto":
            layouts.append(None)
        else:
            shape, _, registers = item.partition(":")
            lanes, group = shape.split("x")
            layouts.append((int(lanes), int(group), int(registers) if registers else None))
    return layouts


def bench_ensemble(args):
    """M drums of a scene in one set of launches (fill seeds 1..M): settled, `warm` s of rotation,
    then `measure` s timed for each layout of --layouts in turn (the bed flows on between them).
    Accuracy: member 0 against the same drum run alone (M = 1, first in the list), the largest
    centre offset / d after the same time (first layout only; on the CPU 0: bit for bit), and the
    deepest overlap / d. Floor: SPHERE_BYTES + PARTNER_BYTES per listed partner, per sphere and
    substep, over --bandwidth."""
    from warp_tumbler.ensemble import build_ensemble

    alone = None
    for members in [int(m) for m in args.members.split(",")]:
        cfg = load_config(args.scene, {"run.substeps_per_launch": args.substeps_per_launch})
        ensemble = build_ensemble(cfg, members=members)
        t0 = time.perf_counter()
        sim = Simulation(cfg, device=args.device, use_graph=not args.no_graph, ensemble=ensemble)
        fill = sim.settle()
        settle_wall = time.perf_counter() - t0
        block_time = sim.plan.block_time
        warm_blocks = max(1, round(args.warm / block_time))
        sim.stepper.advance(warm_blocks)
        sim.stepper.take_max_overlap()
        for index, layout in enumerate(parse_layouts(args.layouts)):
            if layout is not None:
                apply_lanes(sim, *layout)
                sim.stepper.advance(1)  # compile and capture outside the timing
            blocks = max(1, round(args.measure / block_time))
            wall = timed_advance(sim.stepper, blocks, args.device)
            substeps = blocks * sim.plan.substeps_per_block
            sim.check_flags(during="benchmark")
            first = sim.state.position.numpy()[sim.member_spheres(0)]
            if members == 1 and index == 0:
                alone = first
            n = sim.model.particle_count
            listed = float(sim.state.neighbour_count.numpy().mean())
            floor_s = substeps * n * (SPHERE_BYTES + PARTNER_BYTES * listed) / args.bandwidth
            simulated = substeps * sim.plan.dt
            emit({
                "bench": "ensemble", "scene": args.scene, "device": device_label(args.device), "members": members,
                "spheres": n, "dt": sim.plan.dt, "substeps_per_launch": sim.plan.substeps_per_block,
                "settle_sim_s": fill.settle_time, "settle_wall_s": settle_wall, "warm_sim_s": warm_blocks * block_time,
                "measured_sim_s": simulated, "wall_s": wall, "us_per_substep": 1e6 * wall / substeps,
                "drum_sim_s_per_wall_s": members * simulated / wall, "particle_substeps_per_s": substeps * n / wall,
                "floor_us_per_substep": 1e6 * floor_s / substeps,
                "floor_drum_sim_s_per_wall_s": members * simulated / floor_s,
                "bandwidth_B_per_s": args.bandwidth, "mean_listed_neighbours": listed,
                "lanes": sim.stepper.contact_lanes, "spheres_per_block": sim.stepper.contact_group,
                "max_registers": sim.stepper.contact_max_registers,
                "member0_offset_from_alone_over_d": (float(np.abs(first - alone).max() / cfg.particles.diameter)
                                                     if alone is not None and index == 0 else None),
                "max_overlap_over_d": sim.stepper.take_max_overlap() / cfg.particles.diameter,
                "stopped_members": len(sim.member_stops),
            }, args.out)


def main(argv=None):
    wp.config.log_level = wp.LOG_ERROR  # no banner or per-module compile lines
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="what", required=True)
    d = sub.add_parser("drum")
    d.add_argument("--scene", default="air_5rpm")
    d.add_argument("--warm", type=float, default=2.0, help="simulated s of rotation before timing")
    d.add_argument("--measure", type=float, default=1.0, help="simulated s timed")
    d.add_argument("--substeps-per-launch", type=int, default=100)
    d.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=JSON",
                   help="override a scene setting, e.g. --set neighbours.skin=0.00125")
    g = sub.add_parser("large")
    g.add_argument("--count", type=int, default=100_000)
    g.add_argument("--substeps", type=int, default=2000)
    g.add_argument("--warm", type=float, default=0.06, help="simulated s before timing (bed forms)")
    a = sub.add_parser("anatomy")
    e = sub.add_parser("ensemble")
    e.add_argument("--scene", default="air_5rpm")
    e.add_argument("--members", default="1,2,4,8,16,32,64,128,256,512,1024", help="comma-separated M, 1 first")
    e.add_argument("--warm", type=float, default=1.0, help="simulated s of rotation before timing")
    e.add_argument("--measure", type=float, default=0.5, help="simulated s timed")
    e.add_argument("--substeps-per-launch", type=int, default=100)
    e.add_argument("--layouts", default="auto",
                   help="substep layouts timed in turn: auto, or LANESxSPHERES_PER_BLOCK[:REGISTER_CAP], comma-separated")
    e.add_argument("--bandwidth", type=float, default=3.35e12, help="DRAM bandwidth for the floor [B/s] (H100 SXM)")
    for q in (d, g, a, e):
        q.add_argument("--device", default="cuda:0" if wp.is_cuda_available() else "cpu")
        q.add_argument("--no-graph", action="store_true")
        q.add_argument("--lanes", type=int, default=0, choices=(0, 1, 2, 4, 8, 16),
                       help="threads per sphere in the substep kernel (0: by sphere count, warp_tumbler.stepper.contact_lanes)")
        q.add_argument("--fast-math", action="store_true",
                       help="compile the substep kernels with CUDA fast math (a probe of the contact chain's arithmetic)")
        q.add_argument("--out", default=None)
    args = p.parse_args(argv)
    wp.init()
    if args.fast_math:
        from warp_tumbler.kernels import dem

        for layout in ((1, 1), (16, 1)):  # each its own ("unique") module, with and without the film
            for lubrication in (True, False):
                dem.dem_substep_kernel(*layout, lubrication=lubrication).module.options["fast_math"] = True
    {"drum": bench_drum, "large": bench_large, "anatomy": bench_anatomy, "ensemble": bench_ensemble}[args.what](args)


if __name__ == "__main__":
    sys.exit(main())
