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
    from warp_tumbler.viz.target import add_rerun_options  # argparse only: rerun is imported when asked for

    add_rerun_options(p)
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
    from warp_tumbler.viz.target import check_recording_path, log_every_from, parse_rerun_target

    rerun_target = parse_rerun_target(args.rerun)
    log_every = log_every_from(args, rerun_target)
    check_recording_path(rerun_target, overwrite=args.overwrite)
    if rerun_target is not None:
        from warp_tumbler.viz.rerun_logger import RunLogger, scene_from_simulation  # UserError if rerun-sdk is missing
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
    # before the run file exists: a viewer that cannot be reached leaves nothing behind
    logger = None if rerun_target is None else RunLogger.open(rerun_target, scene_from_simulation(sim),
                                                              log_every=log_every)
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
        writer.start_checkpoint(sim.checkpoint_fields())
        writer.start_snapshots(sim.snapshot_fields())
        on_snapshot = writer.write_snapshot
        if logger is not None:
            def on_snapshot(snapshot):
                writer.write_snapshot(snapshot)  # the file first: logging never costs a snapshot
                logger.on_snapshot(snapshot)
        sim.run(on_snapshot=on_snapshot, progress=progress)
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
        if status in ("complete", "interrupted") and writer.snapshot_count:
            # the full state at the end (a failed run's state may hold the NaN that stopped it)
            writer.write_checkpoint(sim.checkpoint_values(), time=sim.stepper.time())
        writer.close(status=status, wall_time=wall, substeps=sim.substeps_done)
        if logger is not None:
            logger.close()
        write_xdmf_beside(out, writer.snapshot_count)
    if not args.quiet:
        rate = sim.substeps_done / wall
        print(f"warp-tumbler: done in {wall:.1f} s wall, {sim.substeps_done} substeps ({rate:.3g}/s), "
              f"{writer.snapshot_count} snapshots in {out}", file=sys.stderr)
        if logger is not None:
            print(f"warp-tumbler: Rerun: {logger.logged_count} snapshots logged in {logger.log_seconds:.2f} s "
                  f"({100.0 * logger.log_seconds / wall:.1f}% of the wall time), {rerun_target.describe()}",
                  file=sys.stderr)
    return 0


def write_xdmf_beside(out: Path, snapshot_count: int) -> None:
    """RUN.xdmf beside the run file for ParaView; a failure is a warning (the run file is what counts)."""
    from warp_tumbler.xdmf import XdmfError, write_xdmf

    if snapshot_count == 0:
        return
    try:
        write_xdmf(out)
    except (XdmfError, OSError) as e:
        print(f"warp-tumbler: warning: no XDMF file written beside {out} ({e})", file=sys.stderr)
