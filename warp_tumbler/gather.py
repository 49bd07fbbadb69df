"""`warp-tumbler gather`: join the files of an ensemble's parts (simulate --member-range, or the
parts `simulate --devices` runs) into one ensemble file, as one process would have written it.

The parts must be of one ensemble (the same resolved scene, so the same plan and snapshot times)
and together hold every member once. Snapshot rows are copied a block at a time, the parts' spheres
side by side in member order; /members is joined member by member; the root, /scene and /fill
are the ensemble's (the root's device, host and wall time say each part's). Checkpoints are not
copied: a gathered file is finished, its parts are what --resume continues. The XDMF file is
written beside it.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import h5py
import numpy as np

from warp_tumbler.errors import UserError
from warp_tumbler.run_file import RunFileError, open_run
from warp_tumbler.xdmf import write_xdmf

# snapshots per block copied at once (a block of a 1024-member file is ~80 MB per part)
ROWS_PER_BLOCK = 64
# per-member snapshot fields (T, M) of an ensemble file; the others are (T, N, 3) per sphere or (T,)
MEMBER_FIELDS = ("drum_angle", "contact_count", "max_overlap")


def add_cli(sub):
    p = sub.add_parser("gather", help="join the run files of an ensemble's parts into one ensemble file",
                       description="Join the files of an ensemble's member ranges (simulate --member-range) "
                                   "into one ensemble run file, as one process would have written it.")
    p.add_argument("parts", nargs="+", type=Path, metavar="PART.h5")
    p.add_argument("--out", type=Path, required=True, help="the ensemble file to write")
    p.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    p.set_defaults(func=run_gather)


def run_gather(args: argparse.Namespace) -> int:
    gather_runs(args.parts, args.out, overwrite=args.overwrite)
    print(f"warp-tumbler: {len(args.parts)} parts gathered into {args.out}")
    return 0


def _part_order(files: list[h5py.File], paths: list[Path]) -> list[int]:
    """The parts sorted by first member, checked to be of one ensemble and to cover it once."""
    for f, path in zip(files, paths):
        if "members" not in f or "member_range" not in f["members"].attrs:
            raise UserError(f"{path}: not an ensemble part (no /members member_range)")
    ranges = [tuple(int(v) for v in f["members"].attrs["member_range"]) for f in files]
    order = sorted(range(len(files)), key=lambda k: ranges[k][0])
    total = int(files[0]["members"].attrs["ensemble_count"])
    resolved = files[0]["scene"].attrs["resolved_json"]
    expected = 0
    for k in order:
        f, path = files[k], paths[k]
        if f["scene"].attrs["resolved_json"] != resolved or int(f["members"].attrs["ensemble_count"]) != total:
            raise UserError(f"{path}: a part of another ensemble than {paths[order[0]]} (its scene or member count "
                            "differs)")
        first, stop = ranges[k]
        if first != expected:
            what = "overlaps the part before" if first < expected else f"leaves members {expected}..{first - 1} out"
            raise UserError(f"{path}: members {first}..{stop - 1} {what}")
        expected = stop
    if expected != total:
        raise UserError(f"the parts hold members 0..{expected - 1} of {total}: members {expected}..{total - 1} "
                        "are missing")
    return order


def gather_runs(parts: list[Path], out: Path, *, overwrite: bool = False) -> Path:
    """Write the ensemble file `out` from its parts' files (UserError naming what does not fit)."""
    parts = [Path(p) for p in parts]
    if out.exists() and not overwrite:
        raise UserError(f"{out} exists; pass --overwrite to replace it")
    if out.resolve() in [p.resolve() for p in parts]:
        raise UserError(f"--out {out}: is one of the parts")
    try:
        files = [open_run(p) for p in parts]
    except RunFileError as e:
        raise UserError(str(e)) from None
    try:
        order = _part_order(files, parts)
        files, parts = [files[k] for k in order], [parts[k] for k in order]
        counts = [int(f["snapshots/time"].shape[0]) for f in files]
        rows = min(counts)
        if rows == 0:
            raise UserError(f"{parts[counts.index(0)]}: holds no finished snapshot")
        time = files[0]["snapshots/time"][:rows]
        for f, path in zip(files[1:], parts[1:]):
            if not np.array_equal(f["snapshots/time"][:rows], time):
                raise UserError(f"{path}: its snapshot times differ from {parts[0]}'s")
        partial = out.with_name(f".{out.name}.gather")
        with h5py.File(partial, "w", libver="latest") as g:
            _write_gathered(g, files, parts, rows)
        partial.replace(out)
    finally:
        for f in files:
            f.close()
    write_xdmf(out)  # for ParaView, as simulate writes one beside every run file
    return out


def _write_gathered(g: h5py.File, files: list[h5py.File], parts: list[Path], rows: int) -> None:
    first = files[0]
    for key, value in first.attrs.items():
        g.attrs[key] = value
    statuses = [str(f.attrs.get("status", "unknown")) for f in files]
    g.attrs["status"] = "complete" if all(s == "complete" for s in statuses) else next(
        s for s in statuses if s != "complete")
    g.attrs["wall_time"] = max(float(f.attrs.get("wall_time", 0.0)) for f in files)
    g.attrs["substeps"] = np.int64(max(int(f.attrs.get("substeps", 0)) for f in files))
    g.attrs["gathered_from"] = json.dumps([{"path": str(p), "device": str(f.attrs.get("device", "")),
                                            "host": str(f.attrs.get("host", "")), "status": s,
                                            "wall_time": float(f.attrs.get("wall_time", 0.0))}
                                           for p, f, s in zip(parts, files, statuses)])
    first.copy("scene", g)
    g["scene"].attrs["member_count"] = sum(int(f["members"].attrs["count"]) for f in files)
    # /particles: the members' spheres one part after another
    particles = g.create_group("particles")
    for key, value in first["particles"].attrs.items():
        particles.attrs[key] = value
    particles.attrs["count"] = sum(int(f["particles"].attrs["count"]) for f in files)
    offsets = np.cumsum([0] + [int(f["members"].attrs["count"]) for f in files[:-1]])
    for name in first["particles"]:
        columns = [f["particles"][name][()] + (offset if name == "member" else 0) for f, offset in zip(files, offsets)]
        particles.create_dataset(name, data=np.concatenate(columns).astype(first["particles"][name].dtype))
    _gather_members(g, files)
    _gather_fill(g, files)
    _gather_snapshots(g, files, rows)


def _gather_members(g: h5py.File, files: list[h5py.File]) -> None:
    members = g.create_group("members")
    for key, value in files[0]["members"].attrs.items():
        members.attrs[key] = value
    count = sum(int(f["members"].attrs["count"]) for f in files)
    members.attrs["count"] = count
    members.attrs["member_range"] = np.array([0, count], dtype=np.int64)
    names = []
    files[0]["members"].visit(lambda name: names.append(name) if isinstance(files[0]["members"][name], h5py.Dataset)
                              else None)
    for name in names:
        columns = [f["members"][name][()] for f in files]
        if name == "sphere_start":  # each part's starts at 0: shift by the spheres before it
            shifted, offset = [np.zeros(1, dtype=np.int64)], 0
            for column in columns:
                shifted.append(column[1:] + offset)
                offset += int(column[-1])
            data = np.concatenate(shifted)
        else:
            data = np.concatenate(columns)
        dtype = files[0]["members"][name].dtype
        members.create_dataset(name, data=data, dtype=h5py.string_dtype() if dtype.kind == "O" else dtype)


def _gather_fill(g: h5py.File, files: list[h5py.File]) -> None:
    fills = [dict(f["fill"].attrs) for f in files]
    fill = g.create_group("fill")
    fill.attrs.update(fills[0])
    fill.attrs["settled"] = all(bool(a["settled"]) for a in fills)
    fill.attrs["settle_time"] = max(float(a["settle_time"]) for a in fills)
    fill.attrs["rms_speed"] = max(float(a["rms_speed"]) for a in fills)


def _gather_snapshots(g: h5py.File, files: list[h5py.File], rows: int) -> None:
    snapshots = g.create_group("snapshots")
    source = files[0]["snapshots"]
    for name in source:
        d = source[name]
        columns = [f["snapshots"][name] for f in files]
        if name in MEMBER_FIELDS or d.ndim == 3:
            shape = (rows, sum(c.shape[1] for c in columns), *d.shape[2:])
        else:
            shape = (rows, *d.shape[1:])
        out = snapshots.create_dataset(name, shape=shape, dtype=d.dtype,
                                       chunks=(1, *shape[1:]) if len(shape) > 1 else (max(1, min(rows, 256)),))
        for key, value in d.attrs.items():
            out.attrs[key] = value
        for start in range(0, rows, ROWS_PER_BLOCK):
            stop = min(rows, start + ROWS_PER_BLOCK)
            if len(shape) >= 2 and (name in MEMBER_FIELDS or d.ndim == 3):
                out[start:stop] = np.concatenate([c[start:stop] for c in columns], axis=1)
            elif name == "wall_time":  # the parts ran side by side: the slowest part's clock
                out[start:stop] = np.max([c[start:stop] for c in columns], axis=0)
            else:
                out[start:stop] = d[start:stop]
