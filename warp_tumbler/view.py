"""`warp-tumbler view`: replay a run file into the Rerun viewer, or (--xdmf) write its XDMF for ParaView.

The replay logs the same entities as a live `simulate --rerun`, snapshot by snapshot (each read
from the file only when it is logged, so a long run needs no more memory than one snapshot).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

# per-snapshot datasets the logger understands; any that a run file lacks are skipped
SNAPSHOT_KEYS = ("drum_angle", "position", "velocity", "angular_velocity", "contact_count", "max_overlap",
                 "wall_time", "pressure_iterations", "pressure_residual", "liquid_velocity_midplane")


def add_cli(sub):
    from warp_tumbler.viz.target import add_rerun_options

    p = sub.add_parser("view", help="replay a run file into the Rerun viewer, or write its XDMF for ParaView",
                       description="Replay a run file (finished, or still being written) into the Rerun viewer "
                                   "(default: --rerun spawn); with --xdmf, write RUN.xdmf beside it instead.")
    p.add_argument("run", type=Path, help="run file (.h5) written by warp-tumbler simulate")
    add_rerun_options(p)
    p.add_argument("--xdmf", action="store_true",
                   help="only (re)write the XDMF file beside the run file, for ParaView; needs no viewer")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --rerun save file")
    p.add_argument("--member", type=int, default=None, metavar="K",
                   help="an ensemble file: replay its member K (0 the first), as the run of that drum alone")
    p.set_defaults(func=run_view)


def run_view(args: argparse.Namespace) -> int:
    from warp_tumbler.errors import UserError
    from warp_tumbler.run_file import RunFile
    from warp_tumbler.viz.target import RerunTarget, check_recording_path, log_every_from, parse_rerun_target
    from warp_tumbler.xdmf import write_xdmf

    if args.xdmf:
        if args.rerun is not None or args.log_every is not None:
            raise UserError("--xdmf only writes the XDMF file; leave out --rerun and --log-every")
        try:
            path = write_xdmf(args.run)  # RunFileError (a UserError) for a file it cannot read
        except OSError as e:
            raise UserError(str(e)) from None
        print(f"warp-tumbler view: wrote {path} (open it in ParaView)", file=sys.stderr)
        return 0

    target = parse_rerun_target(args.rerun) or RerunTarget(mode="spawn")
    every = log_every_from(args, target)
    check_recording_path(target, overwrite=args.overwrite)
    from warp_tumbler.viz.rerun_logger import RunLogger  # a UserError here if rerun-sdk is missing

    with RunFile(args.run) as run:  # RunFileError: missing, not a run file, damaged
        scene, count = read_scene(run)
        pick = member_view(run, args.member)
        if pick is not None:
            scene, pick = pick(scene)
        logger = RunLogger.open(target, scene, log_every=every)
        try:
            for k in range(0, count, every):
                snapshot = run.snapshot(k, SNAPSHOT_KEYS)
                logger.log_snapshot(snapshot if pick is None else pick(snapshot))
        finally:
            logger.close()
    print(f"warp-tumbler view: {logger.logged_count} of {count} snapshots of {args.run} -> {target.describe()}",
          file=sys.stderr)
    return 0


def member_view(run, member: int | None):
    """For an ensemble file and --member K: a function of the LoggedScene giving (member K's
    LoggedScene, a function of a snapshot giving member K's); None for a one-drum file. UserError
    without --member on an ensemble (its drums would be drawn on top of one another), or with a
    member that is not there."""
    import dataclasses

    from warp_tumbler.errors import UserError

    with run.reading():
        members = run.file["members"] if "members" in run.file else None
        if members is None:
            if member is not None:
                raise UserError(f"--member {member}: {run.path} holds one drum, not an ensemble")
            return None
        count = int(members.attrs["count"])
        if member is None or not 0 <= member < count:
            raise UserError(f"{run.path}: an ensemble of {count} drums; name one with --member K, 0 <= K < {count}"
                            + ("" if member is None else f" (got {member})"))
        start = members["sphere_start"][()]
        spheres = slice(int(start[member]), int(start[member + 1]))
        angular_velocity = float(members["angular_velocity"][member])

    def scene_of(scene):
        one = dataclasses.replace(scene, name=f"{scene.name} member {member}",
                                  particle_radius=scene.particle_radius[spheres],
                                  particle_mass=scene.particle_mass[spheres],
                                  particle_inertia=scene.particle_inertia[spheres], angular_velocity=angular_velocity)

        def snapshot_of(snapshot):
            out = dict(snapshot)
            for key in ("position", "velocity", "angular_velocity"):
                if key in out:
                    out[key] = out[key][spheres]
            for key in ("drum_angle", "contact_count", "max_overlap"):
                if key in out:
                    out[key] = out[key][member]
            return out

        return one, snapshot_of

    return scene_of


def read_scene(run):
    """The LoggedScene of an open RunFile, and its number of finished snapshots."""
    from warp_tumbler.errors import UserError
    from warp_tumbler.run_file import LIQUID_MIDPLANE
    from warp_tumbler.viz.rerun_logger import LoggedScene, SliceGrid

    with run.reading():  # RunFileError (a UserError): not a run file, or damaged
        scene = run.scene
        count = run.snapshot_count
        liquid = None
        if LIQUID_MIDPLANE in run:
            origin, spacing = run.midplane_geometry()
            liquid = SliceGrid(origin=tuple(origin), spacing=spacing)
        particles = run.particles()
        logged = LoggedScene(
            name=str(scene.get("name", run.path.stem)),
            particle_radius=particles["radius"], particle_mass=particles["mass"], particle_inertia=particles["inertia"],
            drum_radius=float(scene["drum_radius"]), drum_width=float(scene["drum_width"]),
            angular_velocity=float(scene["angular_velocity"]),
            gravity=tuple(np.asarray(scene.get("gravity", (0.0, -9.81, 0.0)), dtype=np.float64)),
            dem_dt=float(scene["dem_dt"]), liquid_slice=liquid)
    if count == 0:
        raise UserError(f"{run.path}: holds no finished snapshot")
    return logged, count
