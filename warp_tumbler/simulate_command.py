"""`warp-tumbler simulate`: run a scene and record it to HDF5, or continue a run with --resume."""

from __future__ import annotations

import argparse
import datetime
import json
import os
import sys
import time
from pathlib import Path

DEFAULT_SCENE = "quickstart"


def add_cli(sub):
    p = sub.add_parser("simulate", help="run a scene and write snapshots to an HDF5 file",
                       description="Fill the drum, settle the bed, spin the drum up and record snapshots; "
                                   "or, with --resume, continue a run from its last checkpoint.")
    p.add_argument("config", nargs="?", default=None,
                   help=f"scene file, or the name of a built-in scene (default: {DEFAULT_SCENE}; with --resume "
                        "the run's own scene, which a given CONFIG must match)")
    p.add_argument("--device", default="auto", help="cpu, cuda:0, ... (default: cuda:0 if present, else cpu)")
    p.add_argument("--out", type=Path, default=None,
                   help="output file, in an existing folder (default: runs/<scene>.h5, a fresh name if that exists)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace --out if it exists (a new file is renamed over it when the run starts; refused "
                        "while another process is writing it)")
    p.add_argument("--mkdir", action="store_true", help="create --out's folder (and its parents) if missing")
    p.add_argument("--duration", type=float, default=None, help="simulated time after spin-up starts [s]")
    p.add_argument("--start-from", type=Path, default=None, metavar="FILE",
                   help="start the spheres from FILE instead of the lattice fill ([fill] from_file; relative to the "
                        "current folder): a CSV with the header x,y,z or x,y,z,vx,vy,vz [m, m/s], or a run file, "
                        "whose last snapshot is taken (or --start-snapshot K)")
    p.add_argument("--start-snapshot", type=int, default=None, metavar="K",
                   help="with a run file as the start: its snapshot K, 0 the first, -1 the last ([fill] from_snapshot)")
    p.add_argument("--members", type=int, default=None, metavar="M",
                   help="run M drums of the scene at once, with fill seeds [fill] seed, seed + 1, ... (per point of "
                        "--sweep; [ensemble] members): one run file for all (docs/FORMAT.md, /members)")
    p.add_argument("--sweep", action="append", default=[], metavar="KEY=V1,V2,...",
                   help="vary a scene key across the ensemble, e.g. --sweep drum.rotation_rpm=2,5,20 --sweep "
                        "contact.friction=0.3,0.5 (the Cartesian product, each point with --members seeds; "
                        "[ensemble] sweep). Keys: drum.rotation_rpm, drum.spin_up_time, particles.count, contact.*")
    p.add_argument("--member-range", default=None, metavar="FIRST:STOP",
                   help="run only members FIRST to STOP-1 of the ensemble (one part of it; `warp-tumbler gather` "
                        "joins the parts' files into one ensemble file)")
    p.add_argument("--devices", default=None, metavar="DEV,DEV,...",
                   help="spread the ensemble's members over these devices (e.g. cuda:0,cuda:1), one process each "
                        "on contiguous member ranges, then gather their files into --out (the parts are kept "
                        "beside it as OUT.partK.h5 until the gather succeeds)")
    p.add_argument("--mpi", action="store_true",
                   help="one part of the ensemble per MPI rank (mpirun/srun -n K warp-tumbler simulate ... --mpi; "
                        "needs mpi4py): rank r runs the r-th member range on GPU (local rank mod GPUs), rank 0 "
                        "gathers the parts into --out, which every rank must see (a shared folder)")
    p.add_argument("--resume", type=Path, default=None, metavar="RUN.h5",
                   help="continue RUN.h5 from its last checkpoint, appending the remaining snapshots to it "
                        "(same scene and warp-tumbler version; the same device repeats the run bit for bit)")
    p.add_argument("--fluid-time-step", type=float, default=None, metavar="S",
                   help="liquid scenes: the fluid step [s] instead of the scene's [liquid] time_step; with --resume "
                        "the run goes on from its checkpoint at this step (after a stop on the fluid step's "
                        "explicit limits, the step the error suggests), and the file records the change")
    p.add_argument("--no-graph", action="store_true", help="launch kernels one by one (debugging)")
    p.add_argument("--readout", choices=("async", "sync"), default="async",
                   help="snapshot read-out: async (default: copied on the device's stream while the next slot "
                        "runs) or sync (the device waits for the host at each slot; for benchmarks). The file is "
                        "the same either way")
    p.add_argument("--deterministic", action="store_true",
                   help="compile the liquid kernels in Warp's run-to-run deterministic mode: a liquid run on a GPU "
                        "repeats bit for bit (slower; the CPU is deterministic anyway). With --resume the run's "
                        "own setting is kept")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    from warp_tumbler.viz.target import add_rerun_options  # argparse only: rerun is imported when asked for

    add_rerun_options(p)
    p.set_defaults(func=run_simulate)


MAX_STEP_RETRIES = 5  # automatic shorter-step restarts per command ([liquid] adapt_time_step)


class GoOnAtShorterStep(Exception):
    """A liquid run stopped on the fluid step's explicit limits with [liquid] adapt_time_step on and a
    checkpoint in its file: the caller resumes it at `fluid_time_step` [s]."""

    def __init__(self, out: Path, fluid_time_step: float):
        super().__init__(f"go on at {fluid_time_step:.3g} s")
        self.out, self.fluid_time_step = out, fluid_time_step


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
    """simulate: a fresh run or --resume; a liquid run that stops on its fluid step's limits with
    [liquid] adapt_time_step on goes on from its last checkpoint at the suggested step."""
    from warp_tumbler.errors import UserError

    if args.duration is not None and not args.duration > 0.0:
        raise UserError(f"--duration {args.duration}: must be > 0 s")
    if args.fluid_time_step is not None and not args.fluid_time_step > 0.0:
        raise UserError(f"--fluid-time-step {args.fluid_time_step}: must be > 0 s")
    from warp_tumbler.viz.target import check_recording_path, log_every_from, parse_rerun_target

    rerun_target = parse_rerun_target(args.rerun)
    log_every = log_every_from(args, rerun_target)
    check_recording_path(rerun_target, overwrite=args.overwrite)
    if rerun_target is not None:
        from warp_tumbler.viz.rerun_logger import RunLogger  # noqa: F401  UserError if rerun-sdk is missing
    try:
        if args.resume is not None:
            return resume(args, rerun_target, log_every)
        return start_run(args, rerun_target, log_every)
    except GoOnAtShorterStep as go_on:
        for _ in range(MAX_STEP_RETRIES):
            again = argparse.Namespace(**{**vars(args), "resume": go_on.out, "config": None, "out": None,
                                          "overwrite": False, "duration": None, "start_from": None,
                                          "start_snapshot": None,
                                          "fluid_time_step": go_on.fluid_time_step})
            try:
                return resume(again, rerun_target, log_every)
            except GoOnAtShorterStep as next_one:
                go_on = next_one
        print(f"warp-tumbler simulate: error: the fluid step was shortened {MAX_STEP_RETRIES} times in this command "
              f"and the run still stops on its explicit limits; {go_on.out} keeps its snapshots and last checkpoint: "
              f"resume it with --fluid-time-step {go_on.fluid_time_step:.3g} or less once the cause is understood",
              file=sys.stderr)
        return 1


def start_run(args: argparse.Namespace, rerun_target, log_every) -> int:
    """A fresh run of the scene (simulate without --resume)."""
    from warp_tumbler.config import load_config
    from warp_tumbler.errors import UserError

    overrides = {"run.duration": args.duration} if args.duration is not None else {}
    if args.start_from is not None:
        overrides["fill.from_file"] = str(args.start_from.resolve())
    if args.start_snapshot is not None:
        overrides["fill.from_snapshot"] = args.start_snapshot
    cfg = load_config(args.config or DEFAULT_SCENE, overrides)  # validated after the override
    if args.fluid_time_step is not None:
        cfg = with_fluid_time_step(cfg, args.fluid_time_step)
    cfg = with_ensemble(cfg, members=args.members, sweeps=args.sweep)
    if rerun_target is not None and cfg.ensemble is not None:
        raise UserError("--rerun: not with an ensemble (its drums would be drawn on top of one another); replay "
                        "one drum afterwards with `warp-tumbler view RUN.h5 --member K`")
    if args.devices is not None:
        return run_on_devices(args, cfg)
    if args.mpi and args.member_range is None:
        return run_mpi_rank(args, cfg)
    device = pick_device(args.device)
    apply_determinism(args.deterministic)

    from warp_tumbler.output import RunWriter, default_output_path

    out = args.out if args.out is not None else default_output_path(cfg.scene.name)
    check_out(out, overwrite=args.overwrite, make_folder=args.mkdir or args.out is None)
    # everything that can refuse the scene (fill, step limits) runs before the file is created
    member_range = None
    if args.member_range is not None:
        from warp_tumbler.ensemble import parse_member_range

        if cfg.ensemble is None:
            raise UserError("--member-range: needs an ensemble (--members, --sweep or an [ensemble] table)")
        member_range = parse_member_range(args.member_range)
    sim = build_simulation(cfg, device=device, use_graph=not args.no_graph, member_range=member_range)
    # before the run file exists: a viewer that cannot be reached leaves nothing behind
    logger = open_logger(sim, rerun_target, log_every)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)  # checked above: missing only where asked for
        writer = RunWriter(out, overwrite=args.overwrite)  # RunFileBusy (a UserError) if a writer came meanwhile
    except OSError as e:
        raise UserError(f"--out {out}: cannot create ({e.strerror or e})") from None
    return run_and_write(sim, writer, logger, rerun_target, out=out, quiet=args.quiet, device=device,
                  async_readout=args.readout == "async")


def run_on_devices(args: argparse.Namespace, cfg) -> int:
    """simulate --devices: the ensemble's members in contiguous ranges, one `simulate --member-range`
    process per device, then their files gathered into one ensemble file (gather.py). A part that
    fails leaves every part's file in place, named, for --resume."""
    import subprocess

    from warp_tumbler.ensemble import build_ensemble, split_members
    from warp_tumbler.errors import UserError
    from warp_tumbler.output import default_output_path

    devices = [d.strip() for d in args.devices.split(",") if d.strip()]
    ensemble = build_ensemble(cfg)
    if ensemble is None or not devices:
        raise UserError("--devices: needs an ensemble (--members, --sweep or an [ensemble] table) and at least one "
                        "device")
    if args.member_range is not None or args.start_from is not None:
        raise UserError("--devices: not with --member-range or --start-from (it picks the ranges itself)")
    out = args.out if args.out is not None else default_output_path(cfg.scene.name)
    check_out(out, overwrite=args.overwrite, make_folder=args.mkdir or args.out is None)
    out.parent.mkdir(parents=True, exist_ok=True)
    ranges = split_members(ensemble.count, len(devices))
    parts = part_paths(out, len(ranges))
    command = [sys.executable, "-m", "warp_tumbler.cli", "simulate", args.config or DEFAULT_SCENE, "--quiet",
               "--overwrite"]
    if args.members is not None:
        command += ["--members", str(args.members)]
    for sweep in args.sweep:
        command += ["--sweep", sweep]
    if args.duration is not None:
        command += ["--duration", str(args.duration)]
    if args.no_graph:
        command.append("--no-graph")
    running = []
    for (first, stop), device, part in zip(ranges, devices, parts):
        print(f"warp-tumbler: members {first}..{stop - 1} on {device} -> {part}", file=sys.stderr)
        running.append(subprocess.Popen([*command, "--device", device, "--member-range", f"{first}:{stop}",
                                         "--out", str(part)]))
    codes = [p.wait() for p in running]
    return gather_parts(parts, codes, out, overwrite=args.overwrite, members=ensemble.count, source="devices")


def part_paths(out: Path, count: int) -> list[Path]:
    return [out.with_name(f"{out.stem}.part{k}{out.suffix}") for k in range(count)]


def gather_parts(parts: list[Path], codes: list[int], out: Path, *, overwrite: bool, members: int, source: str) -> int:
    """The parts' files (exit codes `codes`) gathered into `out` (with its XDMF), the parts then
    removed; a part that failed leaves every part's file, named, and exit 1."""
    from warp_tumbler.gather import gather_runs

    if any(codes):
        failed = ", ".join(f"{part} (exit {code})" for part, code in zip(parts, codes) if code)
        print(f"warp-tumbler simulate: error: a part did not finish: {failed}; every part's file is kept "
              f"(resume a part with --resume PART, then `warp-tumbler gather {' '.join(map(str, parts))} "
              f"--out {out}`)", file=sys.stderr)
        return 1
    gather_runs(parts, out, overwrite=overwrite)
    for part in parts:
        part.unlink()
        part.with_suffix(".xdmf").unlink(missing_ok=True)
    print(f"warp-tumbler: {members} members from {len(parts)} {source} gathered into {out}", file=sys.stderr)
    return 0


def run_mpi_rank(args: argparse.Namespace, cfg) -> int:
    """simulate --mpi on one rank: the rank's member range into its part file (its local rank picks
    the GPU unless --device names one), then rank 0 gathers the parts once every rank is done. MPI
    launches and places the ranks (mpirun, srun): the members are independent, so the ranks share
    only a barrier and the gather, through the file system."""
    from warp_tumbler.ensemble import build_ensemble, split_members
    from warp_tumbler.errors import UserError

    try:
        from mpi4py import MPI
    except ImportError:
        raise UserError("--mpi: needs mpi4py (pip install mpi4py, with an MPI library installed)") from None
    comm = MPI.COMM_WORLD
    rank, size = comm.Get_rank(), comm.Get_size()
    ensemble = build_ensemble(cfg)
    if ensemble is None or args.out is None:
        raise UserError("--mpi: needs an ensemble (--members, --sweep or an [ensemble] table) and --out")
    ranges = split_members(ensemble.count, size)
    parts = part_paths(args.out, len(ranges))
    code = 0
    if rank < len(ranges):
        device = args.device
        if device == "auto":
            local_rank = comm.Split_type(MPI.COMM_TYPE_SHARED).Get_rank()
            device = pick_device("auto")
            if device != "cpu":
                import warp as wp

                device = f"cuda:{local_rank % wp.get_cuda_device_count()}"
        first, stop = ranges[rank]
        part_args = argparse.Namespace(**{**vars(args), "mpi": False, "member_range": f"{first}:{stop}",
                                          "out": parts[rank], "device": device, "overwrite": True, "quiet": True})
        code = start_run(part_args, None, None)
    codes = comm.gather(code, root=0)
    if rank != 0:
        return code
    return gather_parts(parts, codes, args.out, overwrite=args.overwrite, members=ensemble.count, source="ranks")


def with_ensemble(cfg, *, members: int | None, sweeps: list[str]):
    """cfg with --members and --sweep folded into its [ensemble] table (a --sweep key replaces the
    scene's values of that key), so that the run file's resolved scene holds the whole ensemble."""
    from warp_tumbler.config import ConfigError, config_from_dict, config_to_dict
    from warp_tumbler.ensemble import parse_sweep

    if members is None and not sweeps:
        return cfg
    data = config_to_dict(cfg)
    table = data.setdefault("ensemble", {})
    if members is not None:
        table["members"] = members
    for text in sweeps:
        key, values = parse_sweep(text)
        table.setdefault("sweep", {})[key] = list(values)
    try:
        return config_from_dict(data, source=cfg.source, toml_text=cfg.toml_text)
    except ConfigError as e:
        raise ConfigError(f"--members/--sweep: {e}") from None


def build_simulation(cfg, *, device: str, use_graph: bool, member_range: tuple | None = None):
    """The Simulation of a scene (an ensemble when its [ensemble] table asks for one); what it
    refuses (the members, the fill, the fluid step's limits) is named with the scene file, as
    load_config names what it refuses."""
    from warp_tumbler.config import ConfigError
    from warp_tumbler.ensemble import build_ensemble
    from warp_tumbler.simulation import Simulation

    try:
        ensemble = build_ensemble(cfg)
        if ensemble is not None and member_range is not None:
            ensemble = ensemble.part(*member_range)
        return Simulation(cfg, device=device, use_graph=use_graph, ensemble=ensemble)
    except ConfigError as e:
        raise ConfigError(f"{cfg.source}: {e}") from None


def check_out(out: Path, *, overwrite: bool, make_folder: bool) -> None:
    """Refuse, before any work, an output path that cannot take a new run file: a folder, an existing
    file without --overwrite or one another live process is writing, and (unless make_folder: the
    default runs/ folder or --mkdir) a folder that does not exist."""
    from warp_tumbler.errors import UserError
    from warp_tumbler.run_file import live_writer

    if out.is_dir():
        raise UserError(f"--out {out}: is a folder; name a file in it (e.g. --out {out / 'run.h5'})")
    if out.exists():
        if not overwrite:
            raise UserError(f"{out} exists; pass --overwrite to replace it, or choose another --out")
        who = live_writer(out)
        if who is not None:
            raise UserError(f"--out {out}: {who} is still writing it; stop it first, or choose another --out")
    folder = out.parent
    if not folder.is_dir():
        if folder.exists():
            raise UserError(f"--out {out}: {folder} is not a folder")
        if not make_folder:
            raise UserError(f"--out {out}: the folder {folder} does not exist; create it, or pass --mkdir")


def with_fluid_time_step(cfg, step: float):
    """cfg with [liquid] time_step = step (--fluid-time-step), validated; a dry scene has no fluid step."""
    from warp_tumbler.config import ConfigError, config_from_dict, config_to_dict
    from warp_tumbler.errors import UserError

    if not cfg.is_liquid:
        raise UserError(f"--fluid-time-step: the scene {cfg.scene.name!r} is dry (no [liquid] section): it has no "
                        "fluid step")
    data = config_to_dict(cfg)
    data["liquid"]["time_step"] = float(step)
    try:
        return config_from_dict(data, source=cfg.source, toml_text=cfg.toml_text)
    except ConfigError as e:
        raise UserError(f"--fluid-time-step {step}: {e}") from None


def apply_determinism(deterministic: bool) -> None:
    """--deterministic: before the Simulation (its kernels and solvers) exists."""
    if deterministic:
        from warp_tumbler.determinism import enable_deterministic

        enable_deterministic("run_to_run")


def open_logger(sim, rerun_target, log_every):
    if rerun_target is None:
        return None
    from warp_tumbler.viz.rerun_logger import RunLogger, scene_from_simulation

    return RunLogger.open(rerun_target, scene_from_simulation(sim), log_every=log_every)


def warn(message: str):
    print(f"warp-tumbler: warning: {message}", file=sys.stderr)


def run_and_write(sim, writer, logger, rerun_target, *, out: Path, quiet: bool, device: str, resumed: bool = False,
           async_readout: bool = True) -> int:
    """Settle (a fresh run), then run to the end writing snapshots and checkpoints; the file is
    closed with the run's status whatever happens. async_readout: Simulation.run's (the writer uses
    the snapshot dict alone)."""
    from warp_tumbler.progress import Progress
    from warp_tumbler.simulation import SimulationError

    progress = Progress(enabled=not quiet)
    start = time.perf_counter()
    status = "failed: before the first snapshot"
    for note in sim.plan.notes:
        warn(note)
    try:
        if not quiet:
            announce(sim, out=out, device=device, resumed=resumed)
        if sim.ensemble is not None:
            sim.member_stop_listeners.append(lambda member, why, t: warn(f"stopped at t = {t:.4g} s: {why}"))
        if not resumed:
            write_start(sim, writer, progress, device=device)
        if sim.ensemble is not None:
            sim.member_stop_listeners.append(writer.write_member_stop)
        sim.run(callbacks=run_callbacks(sim, writer, logger, progress), async_readout=async_readout)
        status = "complete"
    except SimulationError as e:
        status = f"failed: {e}"
        return report_failure(e, sim, writer, out=out)  # or GoOnAtShorterStep
    except KeyboardInterrupt:
        status = "interrupted"  # the last periodic checkpoint stands: the state is between slots now
        raise
    finally:
        wall = sim.wall_time_offset + time.perf_counter() - start
        lost = writer.replaced()
        writer.close(status=status, wall_time=wall, substeps=sim.substeps_done)
        if logger is not None:
            logger.close()
        if not lost:  # the XDMF would describe the other process's file
            write_xdmf_beside(out, writer.snapshot_count)
    if lost:
        print(f"warp-tumbler simulate: error: {out} no longer names this run's file (replaced, moved or removed "
              f"while the run wrote it): its {writer.snapshot_count} snapshots are not there", file=sys.stderr)
        return 1
    if not quiet:
        report_done(sim, writer, logger, rerun_target, out=out, here=time.perf_counter() - start, wall=wall,
                    resumed=resumed)
    return 0


def announce(sim, *, out: Path, device: str, resumed: bool) -> None:
    """The run's one line on stderr before it starts: scene, device, steps, snapshots, file."""
    import warp as wp

    cfg, plan = sim.cfg, sim.plan
    where = (f"resuming at t = {sim.stepper.time():.4g} s (snapshot slot {sim.snapshot_index} of "
             f"{plan.last_snapshot}) in" if resumed else "->")
    liquid = f", fluid dt = {plan.fluid_dt:.3e} s" if cfg.is_liquid else ""
    if plan.live:
        liquid = (f", fluid dt live from {plan.fluid_dt:.3e} s up to "
                  f"{plan.max_substeps_per_fluid_step * plan.dt:.3e} s")
    spheres = f"{cfg.particles.count} spheres"
    if sim.ensemble is not None:
        e = sim.ensemble
        spheres = (f"{e.count} drums ({e.point_count} points x {e.members_per_point} seeds), "
                   f"{sim.model.particle_count} spheres")
    print(f"warp-tumbler: {cfg.scene.name} on {device} ({wp.get_device(device).name}): "
          f"{spheres}, dt = {plan.dt:.3e} s (contact time / "
          f"{plan.contact_time / plan.dt:.1f}){liquid}, {plan.snapshot_count} snapshots every "
          f"{plan.snapshot_interval:.4g} s to t = {plan.last_snapshot * plan.snapshot_interval:.4g} s "
          f"{where} {out}",
          file=sys.stderr)


def write_start(sim, writer, progress, *, device: str) -> None:
    """A fresh run's static groups (scene, particles), the fill settled and recorded, then the
    checkpoint copies and the growing snapshot datasets."""
    import warp as wp

    import numpy as np

    cfg = sim.cfg
    meta = sim.static_metadata()
    writer.write_scene(meta["scene"], toml=cfg.toml_text, resolved=meta["resolved"], source=cfg.source,
                       device_name=f"{device} ({wp.get_device(device).name})")
    writer.write_particles(radius=sim.model.particle_radius.numpy(), mass=sim.model.particle_mass_host,
                           inertia=sim.model.particle_inertia_host, count=sim.model.particle_count,
                           density=cfg.particles.density)
    if sim.ensemble is not None:
        writer.write_dataset("particles/member", sim.model.particle_member.numpy().astype(np.int32))
        writer.write_members(*sim.member_metadata())
    fill = sim.settle(progress)
    if progress.enabled and progress.tty:
        print(file=sys.stderr)
    if not fill.settled and cfg.fill.settle:
        warn(f"the bed did not settle within [fill] settle_time_max = {cfg.fill.settle_time_max} s "
             f"(rms speed {fill.rms_speed:.2e} m/s); running anyway")
    writer.write_fill(settled=fill.settled, settle_time=fill.settle_time, rms_speed=fill.rms_speed,
                      seed=fill.seed)
    if sim.ensemble is not None:
        writer.write_members(*sim.member_metadata())
        for member, (why, t) in sorted(sim.member_stops.items()):
            writer.write_member_stop(member, why, t)
    writer.start_checkpoint(sim.checkpoint_fields())
    writer.start_snapshots(sim.snapshot_fields())


def run_callbacks(sim, writer, logger, progress) -> list:
    """What the run loop calls at slots: the file's snapshot, the viewer's, checkpoints, progress."""
    from warp_tumbler.callbacks import Checkpointer, OnSnapshot, ProgressReport

    def write_checkpoint(progress_record):
        writer.write_checkpoint(sim.checkpoint_values(),
                                progress={**progress_record, "snapshot_count": writer.snapshot_count})

    # the writer and the viewer use the snapshot dict alone; the file first: logging never costs a snapshot
    callbacks = [OnSnapshot(writer.write_snapshot, reads_device=False)]
    if logger is not None:
        callbacks.append(OnSnapshot(logger.on_snapshot, reads_device=False))
    callbacks += [Checkpointer(write_checkpoint), ProgressReport(progress)]
    return callbacks


def report_failure(e, sim, writer, *, out: Path) -> int:
    """A run stopped by a SimulationError: GoOnAtShorterStep where [liquid] adapt_time_step goes on
    from the last checkpoint by itself, else the error on stderr (with how to go on) and 1."""
    kept = ("no checkpoint was written" if writer.checkpoint_time is None else
            f"the last checkpoint, at t = {writer.checkpoint_time:.4g} s, is kept")
    can_go_on = e.fluid_time_step is not None and writer.checkpoint_time is not None
    if can_go_on and sim.cfg.liquid.adapt_time_step:  # a fluid-step stop: the scene is liquid
        warn(f"{e}; going on from the checkpoint at t = {writer.checkpoint_time:.4g} s at a fluid step of "
             f"{e.fluid_time_step:.3g} s ([liquid] adapt_time_step = true)")
        raise GoOnAtShorterStep(out, e.fluid_time_step) from None
    go_on = ""
    if can_go_on:
        go_on = (f"; to go on from it at a shorter fluid step: warp-tumbler simulate --resume {out} "
                 f"--fluid-time-step {e.fluid_time_step:.3g}")
    print(f"warp-tumbler simulate: error: {e} (snapshots so far kept in {out}; {kept}{go_on})", file=sys.stderr)
    return 1


def report_done(sim, writer, logger, rerun_target, *, out: Path, here: float, wall: float, resumed: bool) -> None:
    """The finished run's lines on stderr; here: this command's wall time [s], wall: the run's."""
    rate = sim.substeps_done / wall
    took = (f"{here:.1f} s wall in this command ({wall:.1f} s over the whole run, the earlier commands "
            f"included)" if resumed else f"{wall:.1f} s wall")
    print(f"warp-tumbler: done in {took}, {sim.substeps_done} substeps since the fill ({rate:.3g}/s), "
          f"{writer.snapshot_count} snapshots in {out}", file=sys.stderr)
    if sim.ensemble is not None:
        simulated = sim.plan.last_snapshot * sim.plan.snapshot_interval
        running = sim.member_count - len(sim.member_stops)
        print(f"warp-tumbler: {running} of {sim.member_count} members ran to the end"
              f"{'' if running == sim.member_count else ' (the others stopped: /members/status)'}; "
              f"{sim.member_count * simulated / wall:.3g} drum-simulated seconds per wall second", file=sys.stderr)
    if logger is not None:
        print(f"warp-tumbler: Rerun: {logger.logged_count} snapshots logged in {logger.log_seconds:.2f} s "
              f"({100.0 * logger.log_seconds / here:.1f}% of the wall time), {rerun_target.describe()}",
              file=sys.stderr)


def resume(args: argparse.Namespace, rerun_target, log_every) -> int:
    """simulate --resume RUN.h5: the run's scene from the file, the state from its newest complete
    checkpoint, snapshots after it dropped and computed again, then on to the end in the same file."""
    from warp_tumbler.errors import UserError
    from warp_tumbler.run_file import RunFile, RunFileError

    path = args.resume
    label = f"--resume {path}"
    check_resume_options(args, label)
    try:
        point = RunFile.resume_point(path)
    except RunFileError as e:
        raise UserError(f"--resume {e}") from None
    cfg, changes, checkpoint_step, changed = resumed_config(args, point, label)
    # a checkpoint written before the last change (a retimed run stopped before its next checkpoint)
    # was written at the earlier step too: retimed either way
    retimed = cfg.is_liquid and cfg.liquid.time_step != checkpoint_step
    device = pick_device(args.device)
    # a deterministic run stays so when resumed (the same kernels, so the same bits on the same device)
    apply_determinism(args.deterministic or point.attrs.get("deterministic") == "run_to_run")
    sim = restored_simulation(cfg, point, label, device=device, use_graph=not args.no_graph, retimed=retimed)
    progress = point.progress
    scene_attrs = (retimed_scene_attrs(sim, changes, checkpoint_step, float(progress["time"]))
                   if changed or retimed else None)
    logger = open_logger(sim, rerun_target, log_every)
    writer = reopen_writer(path, progress, label, device=device, scene_attrs=scene_attrs)
    if sim.ensemble is not None:
        with RunFile(path) as run, run.reading():
            recorded_stops = run.member_stops()
        for member in set(recorded_stops) - set(sim.member_stops):
            writer.clear_member_stop(member)
    return run_and_write(sim, writer, logger, rerun_target, out=path, quiet=args.quiet, device=device, resumed=True,
                  async_readout=args.readout == "async")


def check_resume_options(args: argparse.Namespace, label: str) -> None:
    """UserError for an option --resume cannot take (the run keeps its file and scene), or no file."""
    from warp_tumbler.errors import UserError

    for option, given in (("--out", args.out is not None), ("--overwrite", args.overwrite),
                          ("--duration", args.duration is not None), ("--start-from", args.start_from is not None),
                          ("--start-snapshot", args.start_snapshot is not None)):
        if given:
            raise UserError(f"{label}: {option} cannot be given with --resume (the run keeps its file and scene)")
    if not args.resume.exists():
        raise UserError(f"{label}: no such file")


def resumed_config(args: argparse.Namespace, point, label: str) -> tuple:
    """(cfg, time_step_changes, the [liquid] time_step of the checkpoint, whether --fluid-time-step
    changed the step) of a run to resume: its recorded scene, checked against a scene file given with
    it, at the step --fluid-time-step gives."""
    from warp_tumbler.config import config_from_dict, config_to_dict, load_config
    from warp_tumbler.errors import UserError

    scene, progress = point.scene, point.progress
    cfg = config_from_dict(point.resolved, source=str(scene.get("source", point.path)),
                           toml_text=str(scene.get("toml", "")))
    if args.config is not None:
        given = config_to_dict(load_config(args.config))
        if cfg.is_liquid and "liquid" in given and (args.fluid_time_step is not None or "time_step_changes" in scene):
            given["liquid"]["time_step"] = cfg.liquid.time_step  # the step is what --fluid-time-step changes
        difference = first_difference(given, config_to_dict(cfg))
        if difference:
            raise UserError(f"{label}: the scene differs from the run's: {difference}")
    changes = json.loads(str(scene.get("time_step_changes", "[]")))
    checkpoint_step = step_at(changes, float(progress["time"]), cfg.liquid.time_step) if cfg.is_liquid else None
    changed = False
    if args.fluid_time_step is not None:
        retimed_cfg = with_fluid_time_step(cfg, args.fluid_time_step)
        changed = retimed_cfg.liquid.time_step != cfg.liquid.time_step
        cfg = retimed_cfg
    return cfg, changes, checkpoint_step, changed


def restored_simulation(cfg, point, label: str, *, device: str, use_graph: bool, retimed: bool):
    """The Simulation of the resumed scene with the checkpoint's state put back; UserError where the
    start file or the checkpoint's arrays no longer fit the scene."""
    from warp_tumbler.errors import UserError
    from warp_tumbler.run_file import RunFile, RunFileError
    from warp_tumbler.simulation import FillInfo

    scene, fill = point.scene, point.fill
    member_range = None
    with RunFile(point.path) as run, run.reading():
        if "members" in run.file and "member_range" in run.file["members"].attrs:
            member_range = tuple(int(v) for v in run.file["members"].attrs["member_range"])
    sim = build_simulation(cfg, device=device, use_graph=use_graph, member_range=member_range)
    if cfg.fill.from_file is not None and sim.speed_limit != float(scene.get("speed_limit", sim.speed_limit)):
        # the start sets the runaway speed (its speeds and overlaps): a changed file would change the run
        raise UserError(f"{label}: [fill] from_file = {cfg.fill.from_file!r} differs from the file the run started "
                        f"from (runaway speed {sim.speed_limit:.6g} m/s, the run's {float(scene['speed_limit']):.6g})")
    try:
        point.check_layout(sim.checkpoint_fields())
    except RunFileError as e:
        raise UserError(f"--resume {e}") from None
    fill_info = FillInfo(settled=bool(fill["settled"]), settle_time=float(fill["settle_time"]),
                         rms_speed=float(fill["rms_speed"]), seed=int(fill["seed"]))
    sim.restore(point.values, point.progress, fill_info, retimed=retimed)
    if sim.ensemble is not None:
        with RunFile(point.path) as run, run.reading():
            sim.member_stops = run.member_stops()  # stopped before the checkpoint: held in it
        for member, (why, t) in list(sim.member_stops.items()):
            if t > float(point.progress["time"]):  # stopped after it: that stretch is run again
                del sim.member_stops[member]
    return sim


def reopen_writer(path: Path, progress: dict, label: str, *, device: str, scene_attrs: dict | None):
    """RunWriter.reopen of the run file after its checkpoint, a killed writer's flags cleared first."""
    import numpy as np
    import warp as wp

    from warp_tumbler.errors import UserError
    from warp_tumbler.output import RunWriter
    from warp_tumbler.run_file import clear_write_flags, damaged

    stamp = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    try:
        clear_write_flags(path)  # a killed writer left them: HDF5 would refuse to append
        return RunWriter.reopen(path, snapshot_count=int(progress["snapshot_count"]),
                                checkpoint_time=float(progress["time"]), attrs={
            "pid": np.int64(os.getpid()),
            "resumed": f"{stamp} on {device} ({wp.get_device(device).name}) at t = {progress['time']:.6g} s: "
                       + " ".join(sys.argv)}, scene_attrs=scene_attrs)
    except (ValueError, KeyError) as e:  # a superblock checksum that does not match; /snapshots unreadable
        raise UserError(f"--resume {damaged(path, e)}") from None
    except OSError as e:
        raise UserError(f"{label}: cannot append to it ({e})") from None


def step_at(changes: list, time: float, latest: float) -> float:
    """[liquid] time_step under which a checkpoint at simulated `time` was written, from /scene
    time_step_changes. A checkpoint at a change's own time predates it (the run went on from it)."""
    step = latest
    for change in reversed(changes):
        if time < change["time"] + 1e-9:
            step = change["time_step_before"]
    return step


def retimed_scene_attrs(sim, changes: list, old_step: float, time: float) -> dict:
    """/scene attributes after a resume at another fluid step: the plan's numbers and the resolved
    scene (which a later resume rebuilds from) become the new step's; `time_step_changes` (JSON)
    lists every change: from which simulated time, the [liquid] time_step before and after, and the
    planned fluid and DEM steps from then on. `toml` stays the scene file as first given."""
    from warp_tumbler.output import resolved_json

    meta = sim.static_metadata()
    keys = ("dem_dt", "substeps_per_snapshot", "snapshot_interval", "fluid_dt", "substeps_per_fluid_step")
    changes = [c for c in changes if c["time"] < time - 1e-9]  # a change after this checkpoint is undone
    if sim.cfg.liquid.time_step != old_step:
        changes.append({"time": time, "time_step_before": old_step, "time_step": sim.cfg.liquid.time_step,
                        "fluid_dt": sim.plan.fluid_dt, "dem_dt": sim.plan.dt})
    return {**{k: meta["scene"][k] for k in keys}, "resolved_json": resolved_json(meta["resolved"]),
            "time_step_changes": json.dumps(changes)}


def first_difference(a: dict, b: dict, where: str = "") -> str | None:
    """'[section] key = a vs b' for the first key whose value differs between two resolved scenes."""
    for key in sorted(set(a) | set(b)):
        label = f"[{key}]" if not where else f"{where} {key}"
        if isinstance(a.get(key), dict) or isinstance(b.get(key), dict):
            found = first_difference(a.get(key) or {}, b.get(key) or {}, label)
            if found:
                return found
        elif a.get(key) != b.get(key):
            return f"{label} = {a.get(key)!r} here, {b.get(key)!r} in the run"
    return None


def write_xdmf_beside(out: Path, snapshot_count: int) -> None:
    """RUN.xdmf beside the run file for ParaView; a failure is a warning (the run file is what counts)."""
    from warp_tumbler.run_file import RunFileError
    from warp_tumbler.xdmf import write_xdmf

    if snapshot_count == 0:
        return
    try:
        write_xdmf(out)
    except (RunFileError, OSError) as e:
        warn(f"no XDMF file written beside {out} ({e})")
