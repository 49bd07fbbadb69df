"""Coupling-primitive benchmarks (kernels/ibm.py via warp_tumbler.immersed_boundary): accuracy and cost of the
two solid-fraction methods at the seed's resolution, and the cost of the marker operations for the
seed's 338 spheres. Prints what ran, on which device, and accuracy beside speed.

    python benchmarks/bench_ibm.py --device cpu
    python benchmarks/bench_ibm.py --device cuda:0 --positions 200

Accuracy: one sphere of radius r = 5 h (the seed's d/h ~ 10) at random positions; alpha on the
three face families and the cells against the exact sphere-cube volume (float64, host), over the
cut entries (exact alpha strictly between 0 and 1): max and rms error [fraction of a cell], and the
error of the sphere's total volume. Cost: the seed grid (152 x 152 x 37 cells, h = 1.25 mm) with
338 non-overlapping spheres in the lower half of the drum; time of one accumulate launch per
sphere, of a whole compute_solid_fraction (4 locations, zero + clamp passes included), and of the
marker operations (update, interpolate, force, spread, per Roma and Peskin), the volume force and
the rigid fit. Each timing is the shortest of --repeat runs after a warm-up, synchronised; on CUDA
also replayed from a captured graph (no Python launch cost).

Each result is printed as one JSON line prefixed 'RESULT ' (and appended to --out if given).
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np
import warp as wp

from warp_tumbler.fluid_grid import FaceField, FluidGrid
from warp_tumbler.geometry import exact_solid_fraction
from warp_tumbler.immersed_boundary import CouplingOptions, ImmersedBoundary, MarkerSet

METHODS = [("corner", 2), ("subsample", 2), ("subsample", 3), ("subsample", 4)]


def emit(result: dict, out: str | None) -> None:
    line = json.dumps(result)
    print("RESULT " + line, flush=True)
    if out:
        with open(out, "a") as f:
            f.write(line + "\n")


def timed(fn, *, device, repeat: int, graph: bool = False) -> float:
    """Shortest wall time [s] of ``repeat`` runs of fn() (or replays of its captured graph),
    synchronised: the least disturbed by other load on a shared machine."""
    fn()  # warm-up: compiles and loads modules
    wp.synchronize_device(device)
    launch = fn
    if graph:
        with wp.ScopedCapture(device=device) as cap:
            fn()
        launch = lambda: wp.capture_launch(cap.graph)  # noqa: E731
        launch()
        wp.synchronize_device(device)
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        launch()
        wp.synchronize_device(device)
        times.append(time.perf_counter() - t0)
    return min(times)


def accuracy(args) -> None:
    """alpha error vs exact for each method, one sphere of r = radius_cells h at random positions."""
    h = 1.0e-3
    r = args.radius_cells * h
    n = int(math.ceil(2 * args.radius_cells)) + 6
    grid = FluidGrid(shape=(n, n, n), spacing=h, origin=(-0.5 * n * h,) * 3)
    rng = np.random.default_rng(args.seed)
    centres = rng.uniform(-0.5 * h, 0.5 * h, size=(args.positions, 3))
    exact = {loc: [exact_solid_fraction(grid=grid, location=loc, centre=c, radius=r) for c in centres] for loc in range(4)}
    volume = 4.0 / 3.0 * math.pi * r**3
    for method, samples in METHODS:
        options = CouplingOptions(solid_fraction=method, samples_per_axis=samples)
        ib = ImmersedBoundary(grid, sphere_count=1, max_radius=r, options=options, device=args.device)
        radius = wp.array([r], dtype=wp.float32, device=args.device)
        errors, volume_errors = [], []
        for index, c in enumerate(centres):
            position = wp.array([c], dtype=wp.vec3d, device=args.device)
            ib.compute_solid_fraction(position=position, radius=radius)
            for loc, alpha in ib.fraction_arrays():
                a = alpha.numpy().astype(np.float64)
                ref = exact[loc][index]
                cut = (ref > 0.0) & (ref < 1.0)
                errors.append((a - ref)[cut])
                volume_errors.append(a.sum() * h**3 / volume - 1.0)
        e = np.concatenate(errors)
        v = np.asarray(volume_errors)
        emit(
            dict(
                bench="ibm_alpha_accuracy", device=args.device, method=method, samples_per_axis=samples if method == "subsample" else None,
                radius_cells=args.radius_cells, positions=args.positions, cut_entries=int(e.size),
                max_error=float(np.abs(e).max()), rms_error=float(np.sqrt(np.mean(e**2))), mean_error=float(e.mean()),
                volume_error_max=float(np.abs(v).max()), volume_error_mean=float(v.mean()),
            ),
            args.out,
        )


def seed_spheres(count: int, radius: float, drum_radius: float, width: float, rng) -> np.ndarray:
    """The ``count`` lowest points of a cubic lattice of pitch 2.02 r inside the drum (a packed bed
    like the seed's), each jittered by up to 0.005 r so the spheres sit at random sub-cell offsets."""
    pitch = 2.02 * radius
    ring = drum_radius - radius
    axis = np.arange(-ring, ring + 1e-12, pitch)
    zs = np.arange(radius + 0.01 * radius, width - radius, pitch)
    x, y, z = np.meshgrid(axis, axis, zs, indexing="ij")
    points = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=-1)
    points = points[np.hypot(points[:, 0], points[:, 1]) <= ring]
    if len(points) < count:
        raise RuntimeError(f"only {len(points)} lattice sites in the drum for {count} spheres")
    points = points[np.argsort(points[:, 1], kind="stable")[:count]]
    return points + rng.uniform(-0.005 * radius, 0.005 * radius, size=points.shape)


def cost(args) -> None:
    device = wp.get_device(args.device)
    graph = device.is_cuda and not args.no_graph
    radius = 6.25e-3
    h = radius / args.radius_cells
    drum_radius, width = 0.0897, 0.0456
    nxy = int(math.ceil(2 * drum_radius / h)) + 6
    nz = int(round(width / h))
    grid = FluidGrid(shape=(nxy, nxy, nz), spacing=h, origin=(-0.5 * nxy * h, -0.5 * nxy * h, 0.0))
    rng = np.random.default_rng(args.seed)
    centres = seed_spheres(args.spheres, radius, drum_radius, nz * h, rng)
    n = len(centres)
    position = wp.array(centres, dtype=wp.vec3d, device=device)
    radii = wp.array(np.full(n, radius), dtype=wp.float32, device=device)
    sphere_velocity = wp.array(rng.standard_normal((n, 3)) * 0.05, dtype=wp.vec3, device=device)
    sphere_omega = wp.array(rng.standard_normal((n, 3)) * 5.0, dtype=wp.vec3, device=device)
    velocity = FaceField.zeros(grid, device=device)
    velocity.assign(tuple((rng.standard_normal(grid.face_shape(a)) * 0.01).astype(np.float32) for a in range(3)))
    force = FaceField.zeros(grid, device=device)
    density = wp.full(grid.shape, 919.0, dtype=wp.float32, device=device)
    viscosity = wp.full(grid.shape, 0.064, dtype=wp.float32, device=device)
    common = dict(device=args.device, grid=list(grid.shape), spacing=h, spheres=n, radius_cells=args.radius_cells, graph=graph)

    for method, samples in METHODS:
        options = CouplingOptions(solid_fraction=method, samples_per_axis=samples)
        ib = ImmersedBoundary(grid, sphere_count=n, max_radius=radius, options=options, device=device)
        scratch = ib.solid_fraction.x
        t_one = timed(lambda: ib.accumulate_solid_fraction(location=0, position=position, radius=radii, fraction=scratch),
                      device=device, repeat=args.repeat, graph=graph)
        t_all = timed(lambda: ib.compute_solid_fraction(position=position, radius=radii), device=device, repeat=args.repeat, graph=graph)
        emit(dict(bench="ibm_alpha_cost", method=method, samples_per_axis=samples if method == "subsample" else None,
                  box_entries=ib.box_entries, us_per_sphere_one_location=1e6 * t_one / n, ms_one_location=1e3 * t_one,
                  ms_compute_solid_fraction=1e3 * t_all, **common), args.out)

    ib = ImmersedBoundary(grid, sphere_count=n, max_radius=radius, options=CouplingOptions(), device=device)
    ib.compute_solid_fraction(position=position, radius=radii)
    t_mix = timed(lambda: ib.compute_mixture_fields(fluid_density=919.0, particle_density=2490.0, fluid_viscosity=0.064,
                                                     density_out=density, viscosity_out=viscosity), device=device, repeat=args.repeat, graph=graph)
    t_volume = timed(lambda: ib.add_volume_force(velocity=velocity, density=density, position=position, radius=radii, sphere_velocity=sphere_velocity,
                                                 sphere_angular_velocity=sphere_omega, dt=1e-4, force=force), device=device, repeat=args.repeat, graph=graph)
    t_fit = timed(lambda: ib.fit_rigid_motion(velocity=velocity, density=density, position=position, radius=radii),
                  device=device, repeat=args.repeat, graph=graph)
    emit(dict(bench="ibm_volume_cost", ms_mixture_fields=1e3 * t_mix, ms_volume_force=1e3 * t_volume, ms_fit_rigid_motion=1e3 * t_fit, **common), args.out)

    for delta in ("roma3", "peskin4"):
        ib = ImmersedBoundary(grid, sphere_count=n, max_radius=radius, options=CouplingOptions(delta=delta), device=device)
        ib.compute_solid_fraction(position=position, radius=radii)
        markers = MarkerSet.for_spheres(radius=np.full(n, radius), spacing=h, device=device)
        t_update = timed(lambda: ib.update_markers(markers=markers, position=position, velocity=sphere_velocity, angular_velocity=sphere_omega),
                         device=device, repeat=args.repeat, graph=graph)
        t_interp = timed(lambda: ib.interpolate(velocity=velocity, markers=markers), device=device, repeat=args.repeat, graph=graph)
        t_force = timed(lambda: ib.compute_marker_force(markers=markers, density=919.0, dt=1e-4), device=device, repeat=args.repeat, graph=graph)
        t_spread = timed(lambda: ib.spread(markers=markers, force=force, fluid_only=True), device=device, repeat=args.repeat, graph=graph)
        emit(dict(bench="ibm_marker_cost", delta=delta, markers=markers.count, ms_update=1e3 * t_update, ms_interpolate=1e3 * t_interp,
                  ms_marker_force=1e3 * t_force, ms_spread=1e3 * t_spread, **common), args.out)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--radius-cells", type=float, default=5.0, help="r/h (the seed: d/h ~ 10)")
    parser.add_argument("--positions", type=int, default=50, help="random sphere positions for the accuracy part")
    parser.add_argument("--spheres", type=int, default=338)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--no-graph", action="store_true", help="on CUDA, time eager launches instead of a replayed graph")
    parser.add_argument("--skip", choices=("accuracy", "cost"), default=None)
    parser.add_argument("--out", default=None, help="append the JSON lines here")
    args = parser.parse_args(argv)
    wp.config.log_level = wp.LOG_ERROR
    wp.init()
    print(f"device {args.device} ({wp.get_device(args.device).name}), warp {wp.__version__}", flush=True)
    if args.skip != "accuracy":
        accuracy(args)
    if args.skip != "cost":
        cost(args)


if __name__ == "__main__":
    main()
