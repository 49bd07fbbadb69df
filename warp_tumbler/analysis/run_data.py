"""Reading a run file (docs/FORMAT.md) and writing its /analysis group.

Reading never modifies the file. Writing opens the finished file in append mode and touches only
/analysis: an existing /analysis is unlinked and written afresh; /snapshots, /scene, /particles and
the root attributes are left as they are. (HDF5 does not reclaim the space of an unlinked group;
`h5repack` does, if repeated analyses ever make that matter.)
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import sys
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from warp_tumbler.analysis.core import AnalysisSettings, RunAnalysis, analyze_snapshots
from warp_tumbler.run_file import RunFile, RunFileError, repair_hint

ANALYSIS_GROUP = "analysis"
ANALYSIS_FORMAT = "warp-tumbler-analysis"
ANALYSIS_FORMAT_VERSION = 1
MEMBERS_GROUP = "members"  # present in an ensemble run file only (docs/FORMAT.md, "Ensembles")


@dataclass(frozen=True, kw_only=True)
class RunScene:
    """What a run file says of its scene and state, for one drum or an ensemble's shared drum."""

    path: Path
    name: str
    """Scene name (/scene attrs name), else the file's stem."""
    medium: str
    """'air' or 'oil' (see run_medium)."""
    status: str
    """/ attrs status: 'complete', 'interrupted', 'failed: …', 'running' or 'unknown'."""
    drum_radius: float
    """[m] (an ensemble's members share the drum and gravity: warp_tumbler.ensemble.VARIABLE_KEYS)"""
    drum_width: float
    """[m]"""
    gravity: np.ndarray
    """(3,) [m/s²]"""


@dataclass(frozen=True, kw_only=True)
class RunData(RunScene):
    """The parts of a run file the analysis reads."""

    angular_velocity: float
    """[rad/s], + counter-clockwise about +z."""
    spin_up_time: float
    """[s]: the drum reaches its speed at t = spin_up_time (0 in files that lack it)."""
    radius: np.ndarray
    """(N,) [m]"""
    time: np.ndarray
    """(T,) [s]: finished snapshots only."""
    position: np.ndarray
    """(T, N, 3) [m]"""
    velocity: np.ndarray
    """(T, N, 3) [m/s]"""

    @property
    def rotation_rpm(self) -> float:
        return self.angular_velocity * 60.0 / (2.0 * np.pi)

    def spin_up_note(self, time: np.ndarray) -> str | None:
        """A warning when analysed snapshots (times [s]) fall in the drum's spin-up: the bed is then
        still being lifted, not rolling steadily, and its angles and speeds are not the seed's."""
        early = int(np.count_nonzero(time < self.spin_up_time - 1e-9))
        if early == 0:
            return None
        return (f"{early} of the {time.size} snapshots are from the drum's spin-up (t < {self.spin_up_time:g} s), "
                "when the bed is still being lifted: its angles and speeds are not a steadily turning bed's; "
                "record from later ([output] record_start) before comparing with the seed's Table 1")


def run_medium(resolved: dict, name: str) -> str:
    """'oil' for a run with a liquid, else 'air'.

    Provisional until the liquid solver fixes its scene key: a non-empty [liquid] or [fluid] table
    in the resolved scene, or 'oil' in the scene name, marks a liquid run.
    """
    for key in ("liquid", "fluid"):
        if isinstance(resolved.get(key), dict) and resolved[key]:
            return "oil"
    return "oil" if "oil" in name.lower() else "air"


def read_run(path: str | Path) -> RunData:
    """Read a run's scene numbers and finished snapshots (the length of /snapshots/time)."""
    path = Path(path)
    with RunFile(path) as run, run.reading():  # RunFileError: missing, not a run file, damaged
        if MEMBERS_GROUP in run.file:
            raise RunFileError(f"{path}: an ensemble of {run.file[MEMBERS_GROUP].attrs.get('count', '?')} drums, "
                               "not one run: read its members with warp_tumbler.analysis.ensemble.read_ensemble")
        scene = run.scene
        name = str(scene.get("name", path.stem))
        snapshots = run.snapshots("time", "position", "velocity")
        data = RunData(
            path=path, name=name, medium=run_medium(run.resolved_scene(), name),
            status=str(run.attrs.get("status", "unknown")),
            drum_radius=float(scene["drum_radius"]), drum_width=float(scene["drum_width"]),
            angular_velocity=float(scene["angular_velocity"]), spin_up_time=float(scene.get("spin_up_time", 0.0)),
            gravity=np.asarray(scene.get("gravity", (0.0, -9.81, 0.0)), dtype=np.float64),
            radius=run.particles()["radius"],
            **{key: np.asarray(value, dtype=np.float64) for key, value in snapshots.items()})
    if data.time.size == 0:
        raise RunFileError(f"{path}: holds no finished snapshot")
    return data


def _write_dataclass(group: h5py.Group, value) -> None:
    """Arrays become datasets, numbers and strings attributes, nested dataclasses sub-groups."""
    for field in dataclasses.fields(value):
        item = getattr(value, field.name)
        if dataclasses.is_dataclass(item):
            _write_dataclass(group.create_group(field.name), item)
        elif isinstance(item, np.ndarray):
            group.create_dataset(field.name, data=item)
        elif item is not None:
            group.attrs[field.name] = item


def analyze_run(run: RunData, settings: AnalysisSettings) -> RunAnalysis:
    """Analyse a run read by read_run (or an ensemble member read by ensemble.read_member), its
    snapshots within the settings' start_time and end_time; ValueError if none is."""
    chosen = np.ones(run.time.size, dtype=bool)
    if settings.start_time is not None:
        chosen &= run.time >= settings.start_time - 1e-9
    if settings.end_time is not None:
        chosen &= run.time <= settings.end_time + 1e-9
    if not chosen.any():
        raise ValueError(f"no snapshot between --start {settings.start_time} s and --end {settings.end_time} s "
                         f"(the run's are at {run.time[0]:.4g} to {run.time[-1]:.4g} s)")
    return analyze_snapshots(run.time[chosen], run.position[chosen], run.velocity[chosen], run.radius,
                             drum_radius=run.drum_radius, drum_width=run.drum_width,
                             angular_velocity=run.angular_velocity, gravity=run.gravity, settings=settings)


def write_run_analysis(group: h5py.Group, analysis: RunAnalysis) -> None:
    """One run's results into `group`: the RunAnalysis fields, its summary and the flux ratio."""
    _write_dataclass(group, analysis)
    _write_dataclass(group.create_group("summary"), analysis.summary())
    group["mass_flux"].attrs["ratio"] = analysis.mass_flux.ratio


@contextlib.contextmanager
def fresh_analysis_group(path: str | Path):
    """The run file opened for appending with an empty /analysis group (provenance attributes set),
    an earlier one deleted; yields the group. RunFileError when the file cannot be written."""
    from warp_tumbler import __version__

    path = Path(path)
    try:
        f = h5py.File(path, "a")
    except OSError as e:
        raise RunFileError(
            f"{path}: cannot open for writing ({e}). If the simulator is still writing it, wait, or analyse "
            f"with --no-write; {repair_hint(path)}") from None
    with f:
        if ANALYSIS_GROUP in f:
            del f[ANALYSIS_GROUP]
        group = f.create_group(ANALYSIS_GROUP)
        group.attrs["format"] = ANALYSIS_FORMAT
        group.attrs["format_version"] = ANALYSIS_FORMAT_VERSION
        group.attrs["package_version"] = __version__
        group.attrs["created"] = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
        group.attrs["command"] = " ".join(sys.argv)
        yield group


def write_analysis(path: str | Path, analysis: RunAnalysis) -> None:
    """Write `analysis` into the run file's /analysis group, replacing an existing one."""
    with fresh_analysis_group(path) as group:
        write_run_analysis(group, analysis)
