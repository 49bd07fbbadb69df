"""The run file read (HDF5, layout in docs/FORMAT.md): `RunFile` reads it (the analysis, the XDMF,
the viewer, the report and `--resume` all read through it), `open_run` is the one open that
tolerates a writer that is still running or was killed, and `RunFile.resume_point` says whether a
run can be continued. The format's names (FORMAT_NAME, the checkpoint groups, LIQUID_MIDPLANE) are
set here; output.py's `RunWriter` writes what they name.

A writer killed at any point leaves a file that opens (with swmr=True, or after
`clear_write_flags`), holding every snapshot flushed before and at least one complete checkpoint
once the first has been written; `read_checkpoint` takes the newest complete one of the two copies.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import struct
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
            f"process writes it): python -c \"from warp_tumbler.run_file import clear_write_flags; "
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
    warp-tumbler run file', any other HDF5 failure (OSError or RuntimeError, or a KeyError HDF5 raises
    for an object header it cannot decode) RunFileError 'damaged'."""
    try:
        yield
    except KeyError as e:
        text = str(e.args[0]) if e.args else ""
        if not text.startswith("Unable to") or any(m in text for m in _MISSING):
            raise RunFileError(f"{path}: not a warp-tumbler run file (missing {text}; see docs/FORMAT.md)") from None
        raise damaged(path, e) from None
    except (OSError, RuntimeError) as e:  # h5py raises RuntimeError where a link check meets a bad header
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

    def member_stops(self) -> dict[int, tuple[str, float]]:
        """An ensemble's stopped members: member -> (why, simulated time [s]) from /members."""
        if "members" not in self.file:
            return {}
        group = self.file["members"]
        status = [s.decode(errors="replace") if isinstance(s, bytes) else str(s) for s in group["status"][()]]
        failed_at = group["failed_at"][()]
        return {m: (text.removeprefix("failed: "), float(failed_at[m])) for m, text in enumerate(status)
                if text != "ok"}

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
