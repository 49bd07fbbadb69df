"""`warp-tumbler simulate`: run a scene and record it to HDF5."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

DEFAULT_SCENE = "quickstart"


def add_cli(sub):
    p = sub.add_parser("simulate", help="run a scene and write snapshots to an HDF5 file",
                       description="Fill the drum, settle the bed, spin the drum up and record snapshots.")
    p.add_argument("config", nargs="?", default=DEFAULT_SCENE,
                   help=f"scene file, or the name of a built-in scene (default: {DEFAULT_SCENE})")
    p.add_argument("--device", default="auto", help="cpu, cuda:0, ... (default: cuda:0 if present, else cpu)")
    p.add_argument("--out", type=Path, default=None, help="output file (default: runs/<scene>.h5, never overwritten)")
    p.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    p.add_argument("--duration", type=float, default=None, help="simulated time after spin-up starts [s]")
    p.add_argument("--no-graph", action="store_true", help="launch kernels one by one (debugging)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=run_simulate)


def pick_device(name: str) -> str:
    """Resolve 'auto' and check that the device exists."""
    import warp as wp

    from warp_tumbler.errors import UserError

    wp.config.log_level = wp.LOG_ERROR  # no banner or per-module compile lines
    wp.init()
    if name == "auto":
        return "cuda:0" if wp.is_cuda_available() else "cpu"
    try:
        return str(wp.get_device(name))
    except (RuntimeError, ValueError):
        names = ", ".join(str(d) for d in wp.get_devices())
        raise UserError(f"--device {name}: no such device here (available: {names})") from None


def run_simulate(args: argparse.Namespace) -> int:
    from warp_tumbler.errors import UserError
    from warp_tumbler.config import load_config

    if args.duration is not None and not args.duration > 0.0:
        raise UserError(f"--duration {args.duration}: must be > 0 s")
    overrides = {"run.duration": args.duration} if args.duration is not None else {}
    cfg = load_config(args.config, overrides)  # validated after the override
    device = pick_device(args.device)

    import warp as wp

    from warp_tumbler.output import RunWriter, default_output_path, provenance, resolved_json
    from warp_tumbler.progress import Progress
    from warp_tumbler.simulation import Simulation, SimulationError

    out = args.out if args.out is not None else default_output_path(cfg.scene.name)
    if out.exists() and not args.overwrite:
        raise UserError(f"{out} exists; pass --overwrite to replace it, or choose another --out")
    # everything that can refuse the scene (fill, step limits) runs before the file is created
    sim = Simulation(cfg, device=device, use_graph=not args.no_graph)
    plan = sim.plan
    try:
        writer = RunWriter(out, overwrite=args.overwrite)
    except OSError as e:
        raise UserError(f"--out {out}: cannot create ({e.strerror or e})") from None

    progress = Progress(enabled=not args.quiet)
    start = time.perf_counter()
    status = "failed: before the first snapshot"
    try:
        if not args.quiet:
            print(f"warp-tumbler: {cfg.scene.name} on {device} ({wp.get_device(device).name}): "
                  f"{cfg.particles.count} spheres, dt = {plan.dt:.3e} s (contact time / "
                  f"{plan.contact_time / plan.dt:.1f}), {plan.snapshot_count} snapshots every "
                  f"{plan.snapshot_interval:.4g} s to t = {plan.last_snapshot * plan.snapshot_interval:.4g} s -> {out}",
                  file=sys.stderr)
        meta = sim.static_metadata()
        writer.write_attrs("/", provenance(f"{device} ({wp.get_device(device).name})"))
        writer.write_attrs("scene", {**meta["scene"], "toml": cfg.toml_text,
                                     "resolved_json": resolved_json(meta["resolved"]),
                                     "source": cfg.source})
        writer.write_dataset("particles/radius", sim.model.particle_radius.numpy().astype("f8"))
        writer.write_dataset("particles/mass", sim.model.particle_mass_host)
        writer.write_dataset("particles/inertia", sim.model.particle_inertia_host)
        writer.write_attrs("particles", {"count": cfg.particles.count, "density": cfg.particles.density})
        fill = sim.settle(progress)
        if progress.enabled and progress.tty:
            print(file=sys.stderr)
        if not fill.settled and cfg.fill.settle:
            print(f"warp-tumbler: warning: the bed did not settle within [fill] settle_time_max = "
                  f"{cfg.fill.settle_time_max} s (rms speed {fill.rms_speed:.2e} m/s); running anyway",
                  file=sys.stderr)
        writer.write_attrs("fill", {"settled": fill.settled, "settle_time": fill.settle_time,
                                    "rms_speed": fill.rms_speed, "seed": fill.seed})
        writer.start_snapshots(sim.snapshot_fields())
        sim.run(on_snapshot=writer.write_snapshot, progress=progress)
        status = "complete"
    except SimulationError as e:
        status = f"failed: {e}"
        print(f"warp-tumbler simulate: error: {e} (snapshots so far kept in {out})", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        status = "interrupted"
        raise
    finally:
        wall = time.perf_counter() - start
        writer.close(status=status, wall_time=wall, substeps=sim.substeps_done)
    if not args.quiet:
        rate = sim.substeps_done / wall
        print(f"warp-tumbler: done in {wall:.1f} s wall, {sim.substeps_done} substeps ({rate:.3g}/s), "
              f"{writer.snapshot_count} snapshots in {out}", file=sys.stderr)
    return 0
