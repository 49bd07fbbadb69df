"""The run file (HDF5, layout in docs/FORMAT.md), written so that a finished snapshot is never lost.

The file is created and its static groups written first; once the per-snapshot datasets exist the
file switches to SWMR mode, after which every snapshot is appended (time last) and flushed. A
writer killed at any point leaves a file that opens, holding every snapshot flushed before.
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import socket
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np

FORMAT_NAME = "warp-tumbler-run"
FORMAT_VERSION = 1


def provenance(device_name: str) -> dict:
    """Where and with what a run was made."""
    import warp as wp

    from warp_tumbler import __version__

    info = {
        "package_version": __version__,
        "warp_version": wp.__version__,
        "python_version": platform.python_version(),
        "device": device_name,
        "host": socket.gethostname(),
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "command": " ".join(sys.argv),
    }
    try:
        here = Path(__file__).resolve().parent
        commit = subprocess.run(["git", "-C", str(here), "rev-parse", "--short", "HEAD"], capture_output=True,
                                text=True, timeout=5)
        if commit.returncode == 0:
            info["git_commit"] = commit.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        pass
    return info


def fresh_path(path: Path) -> Path:
    """`path` if free, else the first free `stem-N.suffix` (used for default output names)."""
    if not path.exists():
        return path
    n = 1
    while path.with_name(f"{path.stem}-{n}{path.suffix}").exists():
        n += 1
    return path.with_name(f"{path.stem}-{n}{path.suffix}")


class RunWriter:
    """Writes one run file. Use: create → write_attrs/write_dataset → start_snapshots → write_snapshot … → close.

    snapshot_fields: name -> (per-snapshot shape, dtype[, attrs dict]), e.g. {"position": ((N, 3), "f4")}.
    """

    def __init__(self, path: str | Path, *, overwrite: bool = False):
        self.path = Path(path)
        if self.path.exists() and not overwrite:
            raise FileExistsError(f"{self.path} exists; pass --overwrite to replace it, or choose --out")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # write to the final name directly: a crash then leaves a readable partial run, not nothing
        self.file = h5py.File(self.path, "w", libver="latest")
        self.file.attrs["format"] = FORMAT_NAME
        self.file.attrs["format_version"] = FORMAT_VERSION
        self.file.attrs["status"] = "running"
        self.snapshot_count = 0
        self._fields: dict[str, h5py.Dataset] = {}

    def write_attrs(self, group: str, attrs: dict):
        g = self.file.require_group(group) if group != "/" else self.file
        for k, v in attrs.items():
            g.attrs[k] = v

    def write_dataset(self, name: str, data):
        self.file.create_dataset(name, data=data)

    def start_snapshots(self, snapshot_fields: dict):
        """Create the growing datasets and enter SWMR mode (no new objects after this)."""
        g = self.file.require_group("snapshots")
        for name, (shape, dtype, *attrs) in snapshot_fields.items():
            shape = tuple(shape)
            self._fields[name] = g.create_dataset(
                name, shape=(0, *shape), maxshape=(None, *shape), dtype=dtype,
                chunks=(256,) if not shape else (1, *shape) if all(shape) else True)  # a scene may have no spheres
            for key, value in (attrs[0] if attrs else {}).items():
                self._fields[name].attrs[key] = value
        # attributes close() updates are created now: SWMR mode allows changing, not adding
        self.file.attrs["wall_time"] = 0.0
        self.file.attrs["substeps"] = np.int64(0)
        self.file.swmr_mode = True

    def start_checkpoint(self, checkpoint_fields: dict):
        """Create /checkpoint's fixed-shape datasets (name -> (shape, dtype)); call before
        start_snapshots (SWMR mode allows writing into them later, not creating them)."""
        g = self.file.require_group("checkpoint")
        g.attrs["time"] = float("nan")
        g.attrs["written"] = np.int64(0)
        self._checkpoint = {name: g.create_dataset(name, shape=tuple(shape), dtype=dtype)
                            for name, (shape, dtype) in checkpoint_fields.items()}

    def write_checkpoint(self, values: dict, *, time: float):
        """Overwrite /checkpoint with the full state at `time` [s] and flush."""
        for name, dataset in self._checkpoint.items():
            dataset[...] = values[name]
        g = self.file["checkpoint"]
        g.attrs["time"] = float(time)
        g.attrs["written"] = np.int64(g.attrs["written"] + 1)
        self.file.flush()

    def write_snapshot(self, values: dict):
        """Append one snapshot; 'time' is resized last so readers never see a half-written one."""
        k = self.snapshot_count
        order = [n for n in self._fields if n != "time"] + (["time"] if "time" in self._fields else [])
        for name in order:
            d = self._fields[name]
            d.resize(k + 1, axis=0)
            d[k] = np.asarray(values[name], dtype=d.dtype)
        self.snapshot_count = k + 1
        self.file.flush()

    def close(self, *, status: str, wall_time: float, substeps: int):
        if self.file is None:
            return
        self.file.attrs["status"] = status
        self.file.attrs["wall_time"] = float(wall_time)
        self.file.attrs["substeps"] = np.int64(substeps)
        self.file.flush()
        self.file.close()
        self.file = None


def resolved_json(cfg_dict: dict) -> str:
    return json.dumps(cfg_dict, indent=1, sort_keys=True)


def default_output_path(scene_name: str) -> Path:
    return fresh_path(Path(os.environ.get("WARP_TUMBLER_RUNS", "runs")) / f"{scene_name}.h5")
