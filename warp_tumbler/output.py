"""The run file (HDF5, layout in docs/FORMAT.md): the one module that knows its layout.

`RunWriter` writes it, `RunFile` reads it (the analysis, the XDMF, the viewer, the report and
`--resume` all read through it), `open_run` is the one open that tolerates a writer that is still
running or was killed, and `RunFile.resume_point` says whether a run can be continued.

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

import contextlib
import datetime
import errno
import json
import os
import platform
import socket
import struct
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from warp_tumbler.errors import UserError

FORMAT_NAME = "warp-tumbler-run"
FORMAT_VERSION = 2  # 2: periodic checkpoints in two copies with a progress record

# written first, then the main copy: one of them is always complete (docs/FORMAT.md)
CHECKPOINT_GROUPS = ("checkpoint_spare", "checkpoint")
# what a checkpoint says about the run beside the state arrays: name -> dtype
CHECKPOINT_PROGRESS = {"time": "f8", "snapshot_index": "i8", "snapshot_count": "i8", "substeps": "i8",
                       "wall_time": "f8", "fill_seed": "i8"}
LIQUID_MIDPLANE = "snapshots/liquid_velocity_midplane"


def snapshot_fields(particle_count: int, *, liquid_midplane: tuple | None = None, live_step: bool = False) -> dict:
    """name -> (per-snapshot shape, dtype[, attrs]) of the growing /snapshots datasets.

    liquid_midplane: (ny, nx, origin (3,) [m], spacing [m]) of a liquid scene's mid-plane, None
    when dry; live_step: [liquid] step_control = "live" (the step and its rejections are kept)."""
    n = particle_count
    fields = {"time": ((), "f8"), "drum_angle": ((), "f8"), "wall_time": ((), "f8"),
              "position": ((n, 3), "f4"), "velocity": ((n, 3), "f4"), "angular_velocity": ((n, 3), "f4"),
              "contact_count": ((), "i4"), "max_overlap": ((), "f4")}
    if liquid_midplane is not None:
        ny, nx, origin, spacing = liquid_midplane
        fields["liquid_velocity_midplane"] = ((ny, nx, 3), "f4", {"origin": origin, "spacing": float(spacing)})
        fields["pressure_iterations"] = ((), "i4")
        fields["pressure_residual"] = ((), "f4")
        fields["fluid_worst_step_ratio"] = ((), "f4")
        fields["pressure_unconverged_solves"] = ((), "i4")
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


# --------------------------------------------------------------------------------------------
# a writer that died: the superblock's write flags


_SIGNATURE = b"\x89HDF\r\n\x1a\n"
_MASK = 0xFFFFFFFF


def _rotate(x: int, k: int) -> int:
    return ((x << k) | (x >> (32 - k))) & _MASK


def lookup3(data: bytes, initval: int = 0) -> int:
    """Bob Jenkins' lookup3 hash (hashlittle), HDF5's metadata checksum (H5_checksum_lookup3)."""
    length = len(data)
    a = b = c = (0xDEADBEEF + length + initval) & _MASK
    offset = 0
    v = [a, b, c]  # a, b, c
    while length > 12:
        v = [(x + w) & _MASK for x, w in zip(v, struct.unpack_from("<III", data, offset))]
        # mix(a, b, c): x -= y; x ^= rot(y, k); y += z
        for x, y, z, k in ((0, 2, 1, 4), (1, 0, 2, 6), (2, 1, 0, 8), (0, 2, 1, 16), (1, 0, 2, 19), (2, 1, 0, 4)):
            v[x] = ((v[x] - v[y]) & _MASK) ^ _rotate(v[y], k)
            v[y] = (v[y] + v[z]) & _MASK
        length -= 12
        offset += 12
    if length == 0:
        return v[2]
    v = [(x + w) & _MASK for x, w in zip(v, struct.unpack("<III", data[offset:offset + length].ljust(12, b"\0")))]
    # final(a, b, c): x ^= y; x -= rot(y, k)
    for x, y, k in ((2, 1, 14), (0, 2, 11), (1, 0, 25), (2, 1, 16), (0, 2, 4), (1, 0, 14), (2, 1, 24)):
        v[x] = ((v[x] ^ v[y]) - _rotate(v[y], k)) & _MASK
    return v[2]


def _superblock(path: Path) -> tuple[bytearray, int]:
    """The version 2/3 superblock (bytes up to and with its checksum) and the checksum's offset."""
    with open(path, "rb") as f:
        head = bytearray(f.read(64))
    if head[:8] != _SIGNATURE or head[8] not in (2, 3):
        raise ValueError(f"{path}: not an HDF5 file with a version 2/3 superblock at offset 0")
    end = 12 + 4 * head[9]  # signature..flags, then four addresses of size_of_offsets bytes
    if struct.unpack_from("<I", head, end)[0] != lookup3(bytes(head[:end])):
        raise ValueError(f"{path}: superblock checksum does not match")
    return head[:end + 4], end


def write_flags(path: str | Path) -> int:
    """The superblock's file-consistency flags: nonzero while a writer has the file open (1 write,
    4 SWMR write), and left set by a writer that was killed."""
    head, _ = _superblock(Path(path))
    return head[11]


def clear_write_flags(path: str | Path) -> bool:
    """Clear the flags a killed writer left (what `h5clear -s` does), so that the file opens without
    swmr=True and can be appended to. Only for a file no process is writing. Returns whether any
    flag was set. The checksum is recomputed; one that did not match before is refused."""
    path = Path(path)
    head, end = _superblock(path)
    if head[11] == 0:
        return False
    head[11] = 0
    head[end:end + 4] = struct.pack("<I", lookup3(bytes(head[:end])))
    with open(path, "r+b") as f:
        f.write(head)
        f.flush()
        os.fsync(f.fileno())
    return True


class RunFileError(UserError):
    """A run file that cannot be read or written as asked: missing, not a run file, damaged, not
    readable yet, or being written by another process. The message names the file, why, and what to
    do."""


class RunFileBusy(RunFileError):
    """The run file is being written by another live process; `who` names it ("process N on this
    host")."""

    def __init__(self, message: str, *, who: str):
        super().__init__(message)
        self.who = who


def repair_hint(path: str | Path) -> str:
    """How to clear the write flags a killed writer left, with the pure-Python repair."""
    return (f"if its writer was killed, clearing the write flags it left may make it readable (only while no "
            f"process writes it): python -c \"from warp_tumbler.output import clear_write_flags; "
            f"clear_write_flags('{path}')\"")


def damaged(path: str | Path, error: BaseException) -> RunFileError:
    """The RunFileError for a file HDF5 cannot read (a torn or overwritten file)."""
    text = str(error.args[0] if isinstance(error, KeyError) and error.args else error).strip()
    reason = text.splitlines()[0] if text else type(error).__name__
    return RunFileError(f"{path}: damaged: HDF5 cannot read it ({reason}); {repair_hint(path)}; otherwise what "
                        "it held is lost: run the scene again")


def has_hdf5_signature(path: Path) -> bool:
    """Whether HDF5's signature is where HDF5 looks for it (offset 0, 512, 1024, 2048, ...)."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        offset = 0
        while offset + len(_SIGNATURE) <= size:
            f.seek(offset)
            if f.read(len(_SIGNATURE)) == _SIGNATURE:
                return True
            offset = 512 if offset == 0 else 2 * offset
    return False


def open_run(path: str | Path) -> h5py.File:
    """Open a run file read-only: plainly, or with swmr=True while a writer has it open or after one
    was killed (HDF5 refuses a plain open of a file whose write flags are set). A file that cannot be
    opened raises RunFileError saying why: missing, a folder, not HDF5, locked by its writer (a run
    before its first snapshot), or damaged. Read it inside `reading(path)`, which does the same for
    what fails once it is open."""
    path = Path(path)
    if path.is_dir():
        raise RunFileError(f"{path}: is a folder, not a run file")
    if not path.is_file():
        raise RunFileError(f"{path}: no such run file")
    try:
        return h5py.File(path, "r")
    except OSError as e:
        error = e
    if not has_hdf5_signature(path):
        raise RunFileError(f"{path}: not an HDF5 file (not a run file of warp-tumbler simulate)")
    if "unable to lock file" in str(error):
        raise _locked(path)
    if "already open for write" in str(error):
        try:
            return h5py.File(path, "r", swmr=True)
        except OSError as e:
            if "not already open for SWMR writing" not in str(e):
                raise damaged(path, e) from None
        raise RunFileError(f"{path}: open for writing and not readable yet: its writer is still filling and "
                           f"settling the bed (no snapshot yet), or was killed then; {repair_hint(path)}")
    raise damaged(path, error)


def _locked(path: Path) -> RunFileBusy:
    holder = lock_holder(path)
    who = f"process {holder} on this host" if holder is not None else "another process"
    return RunFileBusy(f"{path}: {who} has it open for writing (HDF5's lock on it is held: a run before its "
                       "first snapshot); wait, or stop that process first", who=who)


def lock_holder(path: str | Path) -> int | None:
    """The pid of a process holding an exclusive lock on the file (Linux's /proc/locks), or None."""
    try:
        st = os.stat(path)
        locks = Path("/proc/locks").read_text()
    except OSError:
        return None
    inode = f"{os.major(st.st_dev):02x}:{os.minor(st.st_dev):02x}:{st.st_ino}"
    for line in locks.splitlines():
        fields = line.split()  # 1: FLOCK ADVISORY WRITE pid maj:min:inode start end
        if inode in fields and "WRITE" in fields:
            try:
                return int(fields[fields.index(inode) - 1])
            except (ValueError, IndexError):
                return None
    return None


# what h5py's KeyError says of an object or attribute that is not there (any other: a damaged file)
_MISSING = ("doesn't exist", "can't locate attribute", "component not found")


@contextlib.contextmanager
def reading(path: str | Path):
    """Around the reads of an open run file: a missing object or attribute raises RunFileError 'not a
    warp-tumbler run file', any other HDF5 failure (OSError, or a KeyError HDF5 raises for an object
    header it cannot decode) RunFileError 'damaged'."""
    try:
        yield
    except KeyError as e:
        text = str(e.args[0]) if e.args else ""
        if not text.startswith("Unable to") or any(m in text for m in _MISSING):
            raise RunFileError(f"{path}: not a warp-tumbler run file (missing {text}; see docs/FORMAT.md)") from None
        raise damaged(path, e) from None
    except OSError as e:
        raise damaged(path, e) from None


def live_writer(path: str | Path) -> str | None:
    """Who is writing the run file at `path` now ("process N on this host"), or None: a process
    holding HDF5's lock on it (a run before its first snapshot), or the writer its attributes name
    (status "running") if that process is alive on this host. A killed writer's file, a finished
    one, a damaged one and a file that is not a run have none."""
    path = Path(path)
    try:
        with open_run(path) as f, reading(path):
            attrs = dict(f.attrs)
    except RunFileBusy as e:
        return e.who
    except RunFileError:
        return None
    if str(attrs.get("status", "")) != "running":
        return None
    pid = writer_alive(attrs)
    return f"process {pid} on this host" if pid is not None else None


def writer_alive(attrs) -> int | None:
    """The pid of the process that was writing the run (from its attrs), if it runs on this host
    now; None otherwise."""
    pid, host = attrs.get("pid"), attrs.get("host")
    if pid is None or host != socket.gethostname() or int(pid) == os.getpid():
        return None
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return None
    except PermissionError:
        return int(pid)
    try:  # a zombie has finished writing
        if Path(f"/proc/{int(pid)}/stat").read_text().split(")")[-1].split()[0] == "Z":
            return None
    except (OSError, IndexError):
        pass
    return int(pid)


# --------------------------------------------------------------------------------------------
# checkpoints


def read_checkpoint(f: h5py.File) -> tuple[str, dict, dict] | None:
    """(group name, name -> array, progress) of the newest complete checkpoint copy, or None."""
    best = None
    for name in CHECKPOINT_GROUPS:
        g = f.get(name)
        if g is None or "progress" not in g or not int(g["progress/complete"][()]):
            continue
        progress = {key: g["progress"][key][()].item() for key in CHECKPOINT_PROGRESS}
        if best is None or progress["snapshot_index"] > best[2]["snapshot_index"]:
            best = (name, g, progress)
    if best is None:
        return None
    name, g, progress = best
    values = {}
    g.visititems(lambda key, obj: values.__setitem__(key, obj[()])
                 if isinstance(obj, h5py.Dataset) and not key.startswith("progress") else None)
    return name, values, progress


def checkpoint_layout(f: h5py.File) -> dict:
    """name -> (shape, dtype) of the state arrays in /checkpoint."""
    layout = {}
    f["checkpoint"].visititems(lambda key, obj: layout.__setitem__(key, (obj.shape, obj.dtype))
                               if isinstance(obj, h5py.Dataset) and not key.startswith("progress") else None)
    return layout


def recorded_scene(resolved: dict) -> dict:
    """A run file's resolved scene as this version reads it: a liquid scene recorded before [liquid]
    coupling existed ran the seed's coupling, so it resumes with that (its checkpoint holds no
    direct-forcing state)."""
    if "liquid" in resolved and "coupling" not in resolved["liquid"]:
        resolved = {**resolved, "liquid": {**resolved["liquid"], "coupling": "seed"}}
    return resolved


@dataclass(frozen=True, kw_only=True)
class ResumePoint:
    """What `simulate --resume` continues from: a run file that passed RunFile.resume_point."""

    path: Path
    attrs: dict
    """The root attributes."""
    scene: dict
    """/scene attributes."""
    resolved: dict
    """The resolved scene (recorded_scene of /scene resolved_json)."""
    values: dict
    """name -> array of the newest complete checkpoint copy."""
    progress: dict
    """Its progress record (CHECKPOINT_PROGRESS)."""
    layout: dict
    """name -> (shape, dtype) of the /checkpoint arrays."""
    fill: dict
    """/fill attributes."""

    def check_layout(self, expected: dict) -> None:
        """RunFileError unless the checkpoint's arrays are the scene's (name -> (shape, dtype))."""
        want = {name: (tuple(shape), np.dtype(dtype)) for name, (shape, dtype) in expected.items()}
        stored = {name: (tuple(shape), np.dtype(dtype)) for name, (shape, dtype) in self.layout.items()}
        if want != stored:
            name = sorted(set(want) ^ set(stored)) or sorted(n for n in want if want[n] != stored[n])
            raise RunFileError(f"{self.path}: its checkpoint does not fit this scene's state (first difference: "
                               f"{name[0]})")


class RunFile:
    """A run file open for reading (docs/FORMAT.md); every reader goes through it. Opened by
    `open_run` (also while its writer runs or after it was killed); each read raises RunFileError
    ('not a warp-tumbler run file', 'damaged') instead of what h5py raises. Only the finished
    snapshots are read: the length of /snapshots/time."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.file = open_run(self.path)

    def close(self):
        self.file.close()

    def __enter__(self) -> RunFile:
        return self

    def __exit__(self, *exc):
        self.close()

    def reading(self):
        """Around reads of `file` itself (`output.reading`)."""
        return reading(self.path)

    def __contains__(self, name: str) -> bool:
        with self.reading():
            return name in self.file

    @property
    def attrs(self) -> dict:
        """The root attributes (format, provenance, status)."""
        with self.reading():
            return dict(self.file.attrs)

    @property
    def scene(self) -> dict:
        """/scene attributes."""
        with self.reading():
            return dict(self.file["scene"].attrs)

    def resolved_scene(self) -> dict:
        """/scene resolved_json as a dict ({} when the file lacks it)."""
        scene = self.scene
        return json.loads(scene["resolved_json"]) if "resolved_json" in scene else {}

    def particles(self) -> dict:
        """radius [m], mass [kg], inertia [kg m²] (N,) float64 of /particles (those present)."""
        with self.reading():
            g = self.file["particles"]
            return {name: np.asarray(g[name][...], dtype=np.float64) for name in ("radius", "mass", "inertia")
                    if name in g}

    @property
    def snapshot_count(self) -> int:
        """Finished snapshots: the length of /snapshots/time."""
        with self.reading():
            return self.file["snapshots/time"].shape[0]

    def snapshots(self, *names: str) -> dict:
        """name -> the finished rows of /snapshots/<name>, as stored."""
        count = self.snapshot_count
        with self.reading():
            return {name: self.file["snapshots"][name][:count] for name in names}

    def snapshot(self, k: int, names=None) -> dict:
        """Snapshot k: time (float) and the per-snapshot arrays of `names` that the file holds (all
        when None)."""
        with self.reading():
            g = self.file["snapshots"]
            row = {"time": float(g["time"][k])}
            for name in (names if names is not None else [n for n in g if n != "time"]):
                if name in g:
                    row[name] = g[name][k]
            return row

    def dataset(self, name: str) -> h5py.Dataset:
        """A dataset of the file by path, unread (for readers that take one row at a time, or cite it)."""
        with self.reading():
            return self.file[name]

    def midplane_geometry(self) -> tuple[np.ndarray, float]:
        """(origin (3,) [m], spacing [m]) of /snapshots/liquid_velocity_midplane; RunFileError if the
        slice cannot be placed."""
        velocity = self.dataset(LIQUID_MIDPLANE)
        where = f"{self.path}:/{LIQUID_MIDPLANE}"
        if velocity.ndim != 4 or velocity.shape[3] != 3:
            raise RunFileError(f"{where} has shape {velocity.shape}: want (T, ny, nx, 3)")
        missing = [name for name in ("origin", "spacing") if name not in velocity.attrs]
        if missing:
            raise RunFileError(f"{where} lacks the attribute(s) {', '.join(missing)} that place the slice (origin: "
                               "(3,) [m], position of entry [0, 0]; spacing: [m]; see docs/VIEWER.md)")
        origin = np.asarray(velocity.attrs["origin"], dtype=np.float64).ravel()
        spacing = np.asarray(velocity.attrs["spacing"], dtype=np.float64).ravel()
        if origin.shape != (3,) or spacing.shape != (1,) or not spacing[0] > 0.0:
            raise RunFileError(f"{where}: attribute origin {origin} must have 3 entries and spacing {spacing} be one "
                               "number > 0")
        return origin, float(spacing[0])

    def checkpoint(self) -> tuple[str, dict, dict] | None:
        """read_checkpoint of the file: the newest complete copy, or None."""
        with self.reading():
            return read_checkpoint(self.file) if "checkpoint" in self.file else None

    @classmethod
    def resume_point(cls, path: str | Path) -> ResumePoint:
        """The run's scene and newest complete checkpoint, or RunFileError saying why it cannot be
        continued: not a run file, another format or warp-tumbler version, no complete checkpoint,
        complete, or still written by another live process."""
        from warp_tumbler import __version__

        path = Path(path)
        with cls(path) as run, run.reading():
            attrs = dict(run.file.attrs)
            if attrs.get("format") != FORMAT_NAME:
                raise RunFileError(f"{path}: not a warp-tumbler run file")
            if attrs.get("format_version") != FORMAT_VERSION:
                raise RunFileError(f"{path}: written in run-file format {attrs.get('format_version')}, this "
                                   f"warp-tumbler resumes format {FORMAT_VERSION} only")
            if attrs.get("package_version") != __version__:
                raise RunFileError(f"{path}: written by warp-tumbler {attrs.get('package_version')}, this is "
                                   f"{__version__}: a checkpoint is resumed by the version that wrote it")
            scene = dict(run.file["scene"].attrs)
            resolved = recorded_scene(json.loads(scene["resolved_json"]))
            checkpoint = read_checkpoint(run.file) if "checkpoint" in run.file else None
            if checkpoint is None:
                raise RunFileError(f"{path}: the file holds no complete checkpoint (the first is written after "
                                   "[output] checkpoint_interval of simulated time); run the scene again")
            layout = checkpoint_layout(run.file)
            fill = dict(run.file["fill"].attrs)
        status = str(attrs.get("status", ""))
        who = live_writer(path) if status == "running" else None
        if who is not None:
            raise RunFileError(f"{path}: {who} is still writing it; stop it first")
        if status == "complete":
            raise RunFileError(f"{path}: the run is complete; nothing to resume")
        _, values, progress = checkpoint
        return ResumePoint(path=path, attrs=attrs, scene=scene, resolved=resolved, values=values, progress=progress,
                           layout=layout, fill=fill)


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
