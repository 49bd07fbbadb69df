"""The run file written (HDF5, layout in docs/FORMAT.md): `RunWriter` writes it; run_file.py reads it
(`RunFile`, `open_run`, `RunFile.resume_point`) and sets the format's names. Here also the
/snapshots layout of a scene (`snapshot_fields`), the provenance a run records, and the comparison
of two run files (`run_file_contents`, `dataset_difference`).

The file is written so that a finished snapshot is never lost.

The file is created under a hidden name beside its own and renamed to it at once, so that
`--overwrite` replaces an old file whole instead of writing into it (and is refused while another
live process writes that file: `live_writer`). Its static groups are written first; once the
per-snapshot datasets and the two checkpoint copies exist the file switches to SWMR mode, after
which every snapshot is appended (time last) and flushed. A writer killed at any point leaves a file that opens (with swmr=True, or
after `clear_write_flags`), holding every snapshot flushed before and at least one complete
checkpoint once the first has been written.

Checkpoints go to two groups in turn, /checkpoint_spare then /checkpoint, each marked incomplete
before it is overwritten and complete after a flush: a crash while writing one leaves the other
whole (`read_checkpoint` takes the newest complete one).
"""

from __future__ import annotations

import datetime
import errno
import json
import os
import platform
import socket
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np

from warp_tumbler.run_file import (CHECKPOINT_GROUPS, CHECKPOINT_PROGRESS, FORMAT_NAME, FORMAT_VERSION, RunFileBusy,
                                   live_writer)


# /members/status is fixed-length (written in place during the run): a stop's message is cut to this
MEMBER_STATUS_BYTES = 400


def snapshot_fields(particle_count: int, *, liquid_midplane: tuple | None = None, live_step: bool = False,
                    member_count: int | None = None, implicit_viscosity: bool = False) -> dict:
    """name -> (per-snapshot shape, dtype[, attrs]) of the growing /snapshots datasets.

    liquid_midplane: (ny, nx, origin (3,) [m], spacing [m]) of a liquid scene's mid-plane, None
    when dry; live_step: [liquid] step_control = "live" (the step and its rejections are kept);
    member_count: an ensemble's M (drum angle, contact count and largest overlap per member);
    implicit_viscosity: [liquid] viscosity_scheme = "crank_nicolson" (its Jacobi sweeps and capped solves)."""
    n = particle_count
    each = () if member_count is None else (member_count,)
    fields = {"time": ((), "f8"), "drum_angle": (each, "f8"), "wall_time": ((), "f8"),
              "position": ((n, 3), "f4"), "velocity": ((n, 3), "f4"), "angular_velocity": ((n, 3), "f4"),
              "contact_count": (each, "i4"), "max_overlap": (each, "f4")}
    if liquid_midplane is not None:
        ny, nx, origin, spacing = liquid_midplane
        fields["liquid_velocity_midplane"] = ((ny, nx, 3), "f4", {"origin": origin, "spacing": float(spacing)})
        fields["pressure_iterations"] = ((), "i4")
        fields["pressure_residual"] = ((), "f4")
        fields["fluid_worst_step_ratio"] = ((), "f4")
        fields["pressure_unconverged_solves"] = ((), "i4")
        if implicit_viscosity:
            fields["viscous_sweeps"] = ((), "i4")
            fields["viscous_capped_solves"] = ((), "i4")
    if live_step:
        fields["fluid_time_step"] = ((), "f8")
        fields["fluid_step_rejections"] = ((), "i4")
    return fields


def provenance(device_name: str) -> dict:
    """Where and with what a run was made."""
    import warp as wp

    from warp_tumbler import __version__
    from warp_tumbler.determinism import deterministic_mode

    info = {
        "package_version": __version__,
        "warp_version": wp.__version__,
        "python_version": platform.python_version(),
        "device": device_name,
        "host": socket.gethostname(),
        "pid": np.int64(os.getpid()),
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "command": " ".join(sys.argv),
        # Warp's deterministic mode of the liquid kernels (simulate --deterministic), or "off"
        "deterministic": deterministic_mode(),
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
    """Writes one run file. Use: create → write_attrs/write_dataset → start_checkpoint →
    start_snapshots → write_snapshot/write_checkpoint … → close; or `reopen` a file to continue it.

    snapshot_fields: name -> (per-snapshot shape, dtype[, attrs dict]), e.g. {"position": ((N, 3), "f4")}.
    """

    def __init__(self, path: str | Path, *, overwrite: bool = False):
        """Create the run file in an existing folder. It is created under a hidden name beside `path`
        and renamed to `path` at once, so that `overwrite` replaces an old file whole and never
        writes into it (a process still reading the old one keeps what it reads). FileExistsError
        without `overwrite`; RunFileBusy while another live process writes `path` (live_writer)."""
        self.path = Path(path)
        if self.path.is_dir():
            raise IsADirectoryError(errno.EISDIR, "is a folder", str(self.path))
        if self.path.exists():
            if not overwrite:
                raise FileExistsError(f"{self.path} exists; pass --overwrite to replace it, or choose --out")
            who = live_writer(self.path)
            if who is not None:
                raise RunFileBusy(f"{self.path}: {who} is still writing it; stop it first, or choose another "
                                  "--out", who=who)
        partial = self.path.with_name(f".{self.path.name}.{os.getpid()}.partial")
        # renamed at once: from then on a crash leaves a readable partial run under the final name
        self.file = h5py.File(partial, "w", libver="latest")
        try:
            self.file.attrs["format"] = FORMAT_NAME
            self.file.attrs["format_version"] = FORMAT_VERSION
            self.file.attrs["status"] = "running"
            self.file.attrs["resume_count"] = np.int64(0)
            self.file.flush()
            if not overwrite and self.path.exists():  # created by another process meanwhile
                raise FileExistsError(f"{self.path} exists; pass --overwrite to replace it, or choose --out")
            os.replace(partial, self.path)
        except BaseException:
            self.file.close()
            partial.unlink(missing_ok=True)
            raise
        self._identity = _identity(self.path)
        self.snapshot_count = 0
        self._fields: dict[str, h5py.Dataset] = {}
        self._checkpoint: dict[str, h5py.Group] = {}
        self.checkpoint_time: float | None = None  # simulated time of the newest complete checkpoint [s]

    @classmethod
    def reopen(cls, path: str | Path, *, snapshot_count: int, checkpoint_time: float, attrs: dict,
               scene_attrs: dict | None = None) -> RunWriter:
        """Continue a run file: snapshots past `snapshot_count` (after its checkpoint) are dropped,
        `attrs` set on the root and `scene_attrs` on /scene (a changed time step), and the file goes
        back to SWMR mode (no attribute can be added after that). Clear a killed writer's flags
        first (clear_write_flags)."""
        self = cls.__new__(cls)
        self.path = Path(path)
        self.file = h5py.File(self.path, "a", libver="latest")
        self._identity = _identity(self.path)
        g = self.file["snapshots"]
        # time first: a reader never sees a row of time without its data
        names = ["time"] + sorted(n for n in g if n != "time")
        for name in names:
            g[name].resize(snapshot_count, axis=0)
        self._fields = {name: g[name] for name in names[1:] + names[:1]}
        self.snapshot_count = snapshot_count
        self._checkpoint = {name: self.file[name] for name in CHECKPOINT_GROUPS}
        self.checkpoint_time = checkpoint_time
        for key, value in attrs.items():
            self.file.attrs[key] = value
        for key, value in (scene_attrs or {}).items():
            self.file["scene"].attrs[key] = value
        self.file.attrs["status"] = "running"
        self.file.attrs["resume_count"] = np.int64(self.file.attrs.get("resume_count", 0) + 1)
        self.file.flush()
        self.file.swmr_mode = True
        return self

    def write_attrs(self, group: str, attrs: dict):
        g = self.file.require_group(group) if group != "/" else self.file
        for k, v in attrs.items():
            g.attrs[k] = v

    def write_dataset(self, name: str, data):
        self.file.create_dataset(name, data=data)

    def write_scene(self, numbers: dict, *, toml: str, resolved: dict, source: str, device_name: str):
        """The root's provenance and /scene: the plan's and the scene's numbers (Simulation.static_metadata),
        the scene file as given, the resolved scene and where the scene file was."""
        self.write_attrs("/", provenance(device_name))
        self.write_attrs("scene", {**numbers, "toml": toml, "resolved_json": resolved_json(resolved),
                                   "source": source})

    def write_particles(self, *, radius, mass, inertia, count: int, density: float):
        """/particles: per-sphere radius [m], mass [kg], inertia [kg m²] (N,) float64."""
        self.write_dataset("particles/radius", np.asarray(radius).astype("f8"))
        self.write_dataset("particles/mass", mass)
        self.write_dataset("particles/inertia", inertia)
        self.write_attrs("particles", {"count": count, "density": density})

    def write_fill(self, *, settled: bool, settle_time: float, rms_speed: float, seed: int):
        """/fill: how the settling ended."""
        self.write_attrs("fill", {"settled": settled, "settle_time": settle_time, "rms_speed": rms_speed,
                                  "seed": seed})

    def write_members(self, attrs: dict, arrays: dict):
        """An ensemble's /members (Simulation.member_metadata), with each member's status "ok" and
        failed_at NaN, which write_member_stop changes in place (SWMR mode allows that)."""
        self.write_attrs("members", attrs)
        group = self.file["members"]
        for name, data in arrays.items():
            if name in group:
                del group[name]
            if data.dtype == object:
                group.create_dataset(name, data=data, dtype=h5py.string_dtype())
            else:
                group.create_dataset(name, data=data)
        count = int(attrs["count"])
        if "status" not in group:
            group.create_dataset("status", data=np.full(count, b"ok", dtype=f"S{MEMBER_STATUS_BYTES}"))
            group.create_dataset("failed_at", data=np.full(count, np.nan))

    def write_member_stop(self, member: int, why: str, time: float):
        """Member `member` was stopped at simulated `time` [s] for `why`."""
        group = self.file["members"]
        group["status"][member] = f"failed: {why}".encode()[:MEMBER_STATUS_BYTES]
        group["failed_at"][member] = time
        self.file.flush()

    def clear_member_stop(self, member: int):
        """Member `member` runs again (a resumed run goes back before its stop)."""
        group = self.file["members"]
        group["status"][member] = b"ok"
        group["failed_at"][member] = np.nan
        self.file.flush()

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
        """Create both checkpoint copies' datasets (name -> (shape, dtype)) and their progress
        records; call before start_snapshots (SWMR mode allows writing into them later, not creating
        them). The arrays are written once now, so that their file space exists: a checkpoint then
        only overwrites data in place and changes no metadata."""
        for group_name in CHECKPOINT_GROUPS:
            g = self.file.require_group(group_name)
            for name, (shape, dtype) in checkpoint_fields.items():
                g.create_dataset(name, data=np.zeros(tuple(shape), dtype=dtype))
            progress = g.require_group("progress")
            for name, dtype in CHECKPOINT_PROGRESS.items():
                progress.create_dataset(name, data=np.zeros((), dtype=dtype))
            progress.create_dataset("complete", data=np.int8(0))
            self._checkpoint[group_name] = g
        main = self._checkpoint["checkpoint"]
        main.attrs["time"] = float("nan")
        main.attrs["written"] = np.int64(0)

    def _sync(self):
        """Flush HDF5's buffers and the OS's: the order of the steps below holds on disk too."""
        self.file.flush()
        try:
            os.fsync(self.file.id.get_vfd_handle())
        except (OSError, TypeError, ValueError):
            pass  # a driver without a file descriptor: the flush is what it has

    def write_checkpoint(self, values: dict, *, progress: dict):
        """Write the full state (name -> array) and its progress record (CHECKPOINT_PROGRESS) into
        /checkpoint_spare, then /checkpoint; each copy is marked incomplete while it is written."""
        for group_name in CHECKPOINT_GROUPS:
            g = self._checkpoint[group_name]
            g["progress/complete"][()] = 0
            self._sync()
            for name, array in values.items():
                g[name][...] = array
            for name in CHECKPOINT_PROGRESS:
                g["progress"][name][()] = progress[name]
            self._sync()
            g["progress/complete"][()] = 1
            self._sync()
        main = self._checkpoint["checkpoint"]
        main.attrs["time"] = float(progress["time"])
        main.attrs["written"] = np.int64(main.attrs["written"] + 1)
        self.file.flush()
        self.checkpoint_time = float(progress["time"])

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

    def replaced(self) -> bool:
        """Whether `path` no longer names the file this writer writes: another process replaced or
        removed it (its snapshots then went to a file no name reaches)."""
        try:
            return _identity(self.path) != self._identity
        except OSError:
            return True

    def close(self, *, status: str, wall_time: float, substeps: int):
        if self.file is None:
            return
        self.file.attrs["status"] = status
        self.file.attrs["wall_time"] = float(wall_time)
        self.file.attrs["substeps"] = np.int64(substeps)
        self.file.flush()
        self.file.close()
        self.file = None


def _identity(path: Path) -> tuple[int, int]:
    st = os.stat(path)
    return st.st_dev, st.st_ino


# what differs between two runs of one scene whatever else: wall clocks and provenance
VOLATILE_DATASETS = ("snapshots/wall_time", "checkpoint/progress/wall_time", "checkpoint_spare/progress/wall_time")
VOLATILE_ROOT_ATTRS = ("created", "pid", "command", "wall_time")


def run_file_contents(path: str | Path) -> tuple[dict, dict]:
    """(dataset name -> (raw bytes or value, dtype, shape), object name -> attrs) of a run file, the
    volatile ones left out: two runs of one scene compare with ==."""
    datasets, attrs = {}, {}
    with h5py.File(path, "r") as f:
        attrs["/"] = {k: v for k, v in f.attrs.items() if k not in VOLATILE_ROOT_ATTRS}

        def visit(name, obj):
            attrs[name] = {k: (v.tobytes() if isinstance(v, np.ndarray) else v) for k, v in obj.attrs.items()}
            if isinstance(obj, h5py.Dataset) and name not in VOLATILE_DATASETS:
                data = obj[()]
                datasets[name] = (data.tobytes() if isinstance(data, np.ndarray) else data, obj.dtype, obj.shape)

        f.visititems(visit)
    return datasets, attrs


def dataset_difference(a: tuple, b: tuple) -> tuple[float, float] | None:
    """(max |a - b|, max |a|) of two numeric entries of run_file_contents; None where the entry is
    not numeric (compare those with ==). Raises ValueError on a dtype or shape mismatch."""
    (x, dtype, shape), (y, dtype_b, shape_b) = a, b
    if (dtype, shape) != (dtype_b, shape_b):
        raise ValueError(f"dtype/shape {dtype}{shape} against {dtype_b}{shape_b}")
    if not isinstance(x, bytes) or dtype.kind not in "fiu":
        return None
    x, y = (np.frombuffer(v, dtype=dtype).astype(np.float64) for v in (x, y))
    return float(np.abs(x - y).max(initial=0.0)), float(np.abs(x).max(initial=0.0))


def resolved_json(cfg_dict: dict) -> str:
    return json.dumps(cfg_dict, indent=1, sort_keys=True)


def default_output_path(scene_name: str) -> Path:
    return fresh_path(Path(os.environ.get("WARP_TUMBLER_RUNS", "runs")) / f"{scene_name}.h5")
