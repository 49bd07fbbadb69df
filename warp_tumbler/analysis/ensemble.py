"""Ensemble run files (many drums in one file, docs/FORMAT.md "Ensembles"): each member as a run of
its own, and per parameter point the mean of every Table 1 quantity over its members with a 95%
confidence interval, and the pooled angles of repose.

A member is analysed exactly as a one-drum file of the same spheres would be (`read_member` slices
its spheres and takes its own Ω; `analyze_run` is the one-drum pipeline), so its numbers are the
ones the one-drum analysis gives. Members whose run failed are reported and left out, and so are
members the analysis cannot read (no free surface, say); a member without a value of some quantity
(no complete avalanche: no static angle) is left out of that quantity's mean only.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from warp_tumbler.analysis.avalanches import SampleStatistics
from warp_tumbler.analysis.core import AnalysisSettings, RunAnalysis, Summary
from warp_tumbler.analysis.run_data import (MEMBERS_GROUP, RunData, RunScene, analyze_run, fresh_analysis_group, run_medium,
                                            write_run_analysis)
from warp_tumbler.analysis.statistics import CONFIDENCE, MeanInterval
from warp_tumbler.run_file import RunFile, RunFileError

SEED_KEY = "fill.seed"  # varied, but never a parameter: members of one point differ only in it
REQUIRED_MEMBER_DATASETS = ("sphere_start", "point", "seed", "angular_velocity", "spin_up_time", "status")
ANGLE_BIN_WIDTH = math.radians(0.5)
"""[rad] width of the pooled angle histograms' bins (common to every point of an ensemble)."""
MEMBER_READ_BYTES = 1 << 29
"""Stored positions and velocities read at a time, several members together (member_runs)."""
PERCENTILE_LEVELS = (5.0, 25.0, 50.0, 75.0, 95.0)
"""[%] the percentiles reported of each point's pooled angles."""


@dataclass(frozen=True)
class Quantity:
    """One Table 1 number of a run's Summary, as the ensemble statistics and the tables name it."""

    name: str
    """As in /analysis summary and the ensemble layout."""
    label: str
    """Short column heading."""
    long_label: str
    """Axis label and report row."""
    scale: float
    """Display factor (degrees for angles); stored values stay SI."""
    terminal: bool
    """Shown in the terminal's per-point table (the report and /analysis have every quantity)."""

    def of(self, summary: Summary) -> float:
        value = getattr(summary, self.name)
        return float(value.mean if isinstance(value, SampleStatistics) else value)


DEGREES = 180.0 / math.pi
QUANTITIES = (
    Quantity("static_angle", "static [°]", "static angle of repose [°] (member mean)", DEGREES, True),
    Quantity("dynamic_angle", "dynamic [°]", "dynamic angle of repose [°] (member mean)", DEGREES, True),
    Quantity("bed_angle", "bed [°]", "bed angle, all snapshots [°] (member mean)", DEGREES, True),
    Quantity("thickness_in_diameters", "δ/d", "δ/d", 1.0, True),
    Quantity("surface_speed_ratio", "U/ΩR max", "U_surface/ΩR, mean profile max", 1.0, True),
    Quantity("speed_at_surface_ratio", "U/ΩR surface", "mean profile at the mean surface / ΩR", 1.0, True),
    Quantity("avalanche_peak_speed_ratio", "peaks/ΩR", "avalanche peak speed / ΩR (member mean)", 1.0, True),
    Quantity("avalanche_peak_speed_ratio_median", "peaks/ΩR median", "avalanche peak speed / ΩR (member median)",
             1.0, False),
    Quantity("flux_ratio", "flux ratio", "layer flux / rigid-rotation flux", 1.0, True),
)


@dataclass(frozen=True, kw_only=True)
class MemberInfo:
    """What /members says of one member (docs/FORMAT.md, "Ensembles")."""

    index: int
    point: int
    """Its parameter point: members of one point differ only in the fill seed."""
    seed: int
    """Fill seed."""
    parameters: dict
    """Dotted scene key -> value of every varied key but fill.seed."""
    overrides: dict
    """Dotted scene key -> value: the member's scene overrides of the base scene."""
    status: str
    """'ok' or 'failed: <message>'."""
    failed_at: float
    """[s] simulated time of the failure; NaN when ok."""
    sphere_start: int
    sphere_stop: int
    """Its spheres are sphere_start:sphere_stop of /particles and /snapshots."""
    angular_velocity: float
    """[rad/s]"""
    spin_up_time: float
    """[s]"""
    settled: bool | None = None
    settle_time: float = math.nan
    """[s]"""
    rms_speed: float = math.nan
    """[m/s]"""

    @property
    def ok(self) -> bool:
        return self.status == "ok"


@dataclass(frozen=True, kw_only=True)
class Ensemble(RunScene):
    """An ensemble run file's shared numbers (its base scene's name) and its members, without the
    snapshot arrays."""

    varied: tuple
    """Dotted scene keys that differ between members (fill.seed among them)."""
    members: tuple
    """MemberInfo per member."""
    snapshot_count: int
    time_span: tuple
    """(first, last) snapshot time [s]."""

    @property
    def parameter_keys(self) -> tuple:
        """The varied keys that set a point: all but fill.seed."""
        return tuple(key for key in self.varied if key != SEED_KEY)

    @property
    def points(self) -> tuple:
        """Point indices, ascending."""
        return tuple(sorted({m.point for m in self.members}))


def _damaged(path: Path, what: str) -> RunFileError:
    return RunFileError(f"{path}: damaged /members: {what} (layout: docs/FORMAT.md, \"Ensembles\")")


def _strings(dataset: h5py.Dataset) -> list[str]:
    try:
        return [str(s) for s in dataset.asstr()[...]]
    except TypeError:
        return [s.decode() if isinstance(s, bytes) else str(s) for s in dataset[...]]


def is_ensemble(path: str | Path) -> bool:
    """Whether the run file holds several drums (a /members group). RunFileError as RunFile raises."""
    with RunFile(path) as run, run.reading():
        return MEMBERS_GROUP in run


def read_ensemble(path: str | Path) -> Ensemble:
    """The members of an ensemble run file, checked against /particles and /snapshots; RunFileError
    naming what does not fit when /members is damaged."""
    path = Path(path)
    with RunFile(path) as run, run.reading():
        f = run.file
        if MEMBERS_GROUP not in f:
            raise RunFileError(f"{path}: one drum, not an ensemble (no /members): read it with read_run")
        g = f[MEMBERS_GROUP]
        scene = run.scene
        count = g.attrs.get("count")
        if count is None or int(count) < 1:
            raise _damaged(path, f"attribute count is {count!r}, want the number of members (>= 1)")
        count = int(count)
        if "member_count" in scene and int(scene["member_count"]) != count:
            raise _damaged(path, f"count {count} but /scene member_count {int(scene['member_count'])}")
        try:
            varied = json.loads(g.attrs.get("varied", "[]"))
        except (TypeError, json.JSONDecodeError) as e:
            raise _damaged(path, f"attribute varied is not a JSON list ({e})") from None
        if not isinstance(varied, list) or not all(isinstance(key, str) for key in varied):
            raise _damaged(path, f"attribute varied is {varied!r}, want a JSON list of dotted scene keys")
        missing = [name for name in REQUIRED_MEMBER_DATASETS if name not in g]
        missing += [f"parameters/{key}" for key in varied if key != SEED_KEY and f"parameters/{key}" not in g]
        if missing:
            raise _damaged(path, f"missing {', '.join(missing)}")

        def column(name: str, length: int = count) -> h5py.Dataset:
            dataset = g[name]
            if dataset.shape != (length,):
                raise _damaged(path, f"{name} has shape {dataset.shape}, want ({length},)")
            return dataset

        sphere_start = np.asarray(column("sphere_start", count + 1)[...], dtype=np.int64)
        sphere_total = f["particles/radius"].shape[0]
        stored = f["snapshots/position"].shape[1] if f["snapshots/position"].ndim == 3 else None
        if sphere_start[0] != 0 or np.any(np.diff(sphere_start) < 1) or sphere_start[-1] != sphere_total:
            shown = f"{sphere_start.tolist()[:8]}{'…' if count > 7 else ''}"
            raise _damaged(path, f"sphere_start {shown} must rise from 0 by at least one sphere per member to the "
                                 f"{sphere_total} spheres of /particles/radius")
        if stored != sphere_total:
            raise _damaged(path, f"/snapshots/position holds {stored} spheres per snapshot, /particles/radius "
                                 f"{sphere_total}")
        point = np.asarray(column("point")[...], dtype=np.int64)
        if np.any(point < 0):
            raise _damaged(path, f"point holds negative indices {sorted(set(point[point < 0].tolist()))}")
        seed = np.asarray(column("seed")[...], dtype=np.int64)
        angular_velocity = np.asarray(column("angular_velocity")[...], dtype=np.float64)
        spin_up_time = np.asarray(column("spin_up_time")[...], dtype=np.float64)
        status = _strings(column("status"))
        bad = [s for s in status if s != "ok" and not s.startswith("failed")]
        if bad:
            raise _damaged(path, f"status {bad[0]!r}: want 'ok' or 'failed: <message>'")
        parameters = {key: np.asarray(column(f"parameters/{key}")[...], dtype=np.float64)
                      for key in varied if key != SEED_KEY}
        failed_at = np.asarray(column("failed_at")[...], dtype=np.float64) if "failed_at" in g \
            else np.full(count, math.nan)
        overrides = [{}] * count
        if "overrides" in g:
            try:
                overrides = [json.loads(text) for text in _strings(column("overrides"))]
            except json.JSONDecodeError as e:
                raise _damaged(path, f"overrides holds text that is not JSON ({e})") from None
        optional = {name: np.asarray(column(name)[...]) for name in ("settled", "settle_time", "rms_speed")
                    if name in g}
        time = f["snapshots/time"]
        snapshot_count = time.shape[0]
        time_span = (float(time[0]), float(time[snapshot_count - 1])) if snapshot_count else (math.nan, math.nan)
        name = str(scene.get("name", path.stem))
        members = tuple(MemberInfo(
            index=m, point=int(point[m]), seed=int(seed[m]),
            parameters={key: float(values[m]) for key, values in parameters.items()}, overrides=overrides[m],
            status=status[m], failed_at=float(failed_at[m]),
            sphere_start=int(sphere_start[m]), sphere_stop=int(sphere_start[m + 1]),
            angular_velocity=float(angular_velocity[m]), spin_up_time=float(spin_up_time[m]),
            settled=bool(optional["settled"][m]) if "settled" in optional else None,
            settle_time=float(optional["settle_time"][m]) if "settle_time" in optional else math.nan,
            rms_speed=float(optional["rms_speed"][m]) if "rms_speed" in optional else math.nan)
            for m in range(count))
        ensemble = Ensemble(
            path=path, name=name, medium=run_medium(run.resolved_scene(), name),
            status=str(run.attrs.get("status", "unknown")), drum_radius=float(scene["drum_radius"]),
            drum_width=float(scene["drum_width"]),
            gravity=np.asarray(scene.get("gravity", (0.0, -9.81, 0.0)), dtype=np.float64), varied=tuple(varied),
            members=members, snapshot_count=snapshot_count, time_span=time_span)
    _check_points(ensemble)
    return ensemble


def _check_points(ensemble: Ensemble) -> None:
    """Members of one point must have the same parameters (else their mean would mix two scenes)."""
    first = {}
    for member in ensemble.members:
        other = first.setdefault(member.point, member)
        for key in ensemble.parameter_keys:
            a, b = other.parameters[key], member.parameters[key]
            if not (a == b or (math.isnan(a) and math.isnan(b))):
                raise _damaged(ensemble.path, f"members {other.index} and {member.index} share point {member.point} "
                                              f"but have {key} = {a:g} and {b:g}")


def _member_run(ensemble: Ensemble, member: MemberInfo, time: np.ndarray, position: np.ndarray,
                velocity: np.ndarray, radius: np.ndarray) -> RunData:
    """The member's RunData from its spheres' arrays as stored (converted to float64 as read_run does)."""
    status = ensemble.status if member.ok else member.status
    return RunData(path=ensemble.path, name=f"{ensemble.name} member {member.index}", medium=ensemble.medium,
                   status=status, drum_radius=ensemble.drum_radius, drum_width=ensemble.drum_width,
                   angular_velocity=member.angular_velocity, spin_up_time=member.spin_up_time,
                   gravity=np.asarray(ensemble.gravity, dtype=np.float64),
                   radius=np.asarray(radius, dtype=np.float64), time=np.asarray(time, dtype=np.float64),
                   position=np.asarray(position, dtype=np.float64), velocity=np.asarray(velocity, dtype=np.float64))


def member_runs(ensemble: Ensemble, indices=None, read_bytes: int = MEMBER_READ_BYTES):
    """Yield (index, RunData) of the members `indices` (default all), ascending.

    Consecutive members are read together, up to `read_bytes` of stored positions and velocities
    at a time: a snapshot row holds every member's spheres, so reading members one by one would
    read each row once per member.
    """
    indices = sorted(range(len(ensemble.members)) if indices is None else set(indices))
    if ensemble.snapshot_count == 0:
        raise RunFileError(f"{ensemble.path}: holds no finished snapshot")
    row_bytes = 2 * 3 * 4 * ensemble.snapshot_count  # position and velocity of one sphere, float32
    blocks, block, block_spheres = [], [], 0
    for m in indices:
        spheres = ensemble.members[m].sphere_stop - ensemble.members[m].sphere_start
        if block and (m != block[-1] + 1 or (block_spheres + spheres) * row_bytes > read_bytes):
            blocks.append(block)
            block, block_spheres = [], 0
        block.append(m)
        block_spheres += spheres
    if block:
        blocks.append(block)
    for block in blocks:
        first, last = ensemble.members[block[0]], ensemble.members[block[-1]]
        spheres = slice(first.sphere_start, last.sphere_stop)
        with RunFile(ensemble.path) as run, run.reading():
            count = run.snapshot_count
            snapshots = run.file["snapshots"]
            time = snapshots["time"][:count]
            position = snapshots["position"][:count, spheres]
            velocity = snapshots["velocity"][:count, spheres]
            radius = run.file["particles/radius"][spheres]
        for m in block:
            member = ensemble.members[m]
            own = slice(member.sphere_start - first.sphere_start, member.sphere_stop - first.sphere_start)
            yield m, _member_run(ensemble, member, time, position[:, own], velocity[:, own], radius[own])


def read_member(ensemble: Ensemble, index: int) -> RunData:
    """Member `index` as the RunData of a one-drum run: its spheres' slice of /particles and
    /snapshots, its own Ω and spin-up time; the drum and gravity are the ensemble's."""
    return next(member_runs(ensemble, [index]))[1]


@dataclass(frozen=True, kw_only=True)
class MemberResult:
    """One member's analysis, or why there is none."""

    member: MemberInfo
    analysis: RunAnalysis | None
    note: str
    """'' when analysed; else the run's failure or the analysis's error."""
    spin_up_snapshots: int = 0
    """Analysed snapshots from before the member's drum reached its speed."""

    @property
    def used(self) -> bool:
        return self.analysis is not None

    def value(self, quantity: Quantity) -> float:
        return quantity.of(self.analysis.summary()) if self.analysis is not None else math.nan


@dataclass(frozen=True, kw_only=True)
class AngleDistribution:
    """The static or dynamic angles of every avalanche of a point's analysed members, pooled."""

    values: np.ndarray
    """(K,) [rad]"""
    counts: np.ndarray
    """(B,) int: histogram over the ensemble's common bin edges."""
    percentiles: np.ndarray
    """(len(PERCENTILE_LEVELS),) [rad]; NaN without angles."""


@dataclass(frozen=True, kw_only=True)
class PointStatistics:
    """One parameter point: its members and the mean ± interval of every quantity over them."""

    point: int
    parameters: dict
    """Dotted key -> value (the varied keys but fill.seed)."""
    members: tuple
    """Indices of all its members."""
    used: tuple
    """Indices of the members analysed."""
    failed: tuple
    """Indices of the members whose run failed or that the analysis could not read."""
    quantities: dict
    """Quantity name -> MeanInterval over the used members (those with a finite value)."""
    static_angle: AngleDistribution
    dynamic_angle: AngleDistribution


@dataclass(frozen=True, kw_only=True)
class EnsembleAnalysis:
    """Every member's analysis and the per-point statistics of an ensemble run file."""

    ensemble: Ensemble
    members: tuple
    """MemberResult per member."""
    points: tuple
    """PointStatistics per point, ascending."""
    angle_edges: np.ndarray
    """(B + 1,) [rad]: bin edges of every AngleDistribution (empty when no avalanche was found)."""
    confidence: float = CONFIDENCE
    quantities: tuple = field(default=QUANTITIES)

    @property
    def used(self) -> tuple:
        return tuple(r for r in self.members if r.used)


def pooled_angles(results, which: str) -> np.ndarray:
    """The static ('peak_index') or dynamic ('trough_index') angles [rad] of every avalanche of `results`."""
    values = [r.analysis.surface.angle[getattr(r.analysis.avalanches, which)] for r in results if r.used]
    values = np.concatenate(values) if values else np.zeros(0)
    return values[np.isfinite(values)]


def angle_bin_edges(values: np.ndarray, width: float = ANGLE_BIN_WIDTH) -> np.ndarray:
    """Edges on multiples of `width` [rad] spanning `values`; empty when there are none."""
    if values.size == 0:
        return np.zeros(0)
    low, high = math.floor(values.min() / width), math.ceil(values.max() / width)
    return width * np.arange(low, max(high, low + 1) + 1)


def angle_distribution(values: np.ndarray, edges: np.ndarray) -> AngleDistribution:
    counts = np.histogram(values, bins=edges)[0] if edges.size else np.zeros(0, dtype=np.int64)
    percentiles = np.percentile(values, PERCENTILE_LEVELS) if values.size else np.full(len(PERCENTILE_LEVELS), np.nan)
    return AngleDistribution(values=values, counts=counts.astype(np.int64), percentiles=np.asarray(percentiles))


def failed_member(member: MemberInfo) -> MemberResult:
    when = f" at t = {member.failed_at:.4g} s" if math.isfinite(member.failed_at) else ""
    return MemberResult(member=member, analysis=None, note=f"{member.status}{when}")


def analyze_member(member: MemberInfo, run: RunData, settings: AnalysisSettings) -> MemberResult:
    """One member as its own run; a member the analysis cannot read gives a note."""
    try:
        analysis = analyze_run(run, settings)
    except ValueError as e:
        return MemberResult(member=member, analysis=None, note=f"analysis: {e}")
    early = int(np.count_nonzero(analysis.time < run.spin_up_time - 1e-9))
    return MemberResult(member=member, analysis=analysis, note="", spin_up_snapshots=early)


def point_statistics(ensemble: Ensemble, results, edges: np.ndarray, confidence: float = CONFIDENCE) -> tuple:
    """PointStatistics per point of `results` (MemberResult per member, in member order)."""
    points = []
    for point in ensemble.points:
        group = [r for r in results if r.member.point == point]
        used = [r for r in group if r.used]
        points.append(PointStatistics(
            point=point, parameters=dict(group[0].member.parameters), members=tuple(r.member.index for r in group),
            used=tuple(r.member.index for r in used), failed=tuple(r.member.index for r in group if not r.used),
            quantities={q.name: MeanInterval.of([r.value(q) for r in used], confidence) for q in QUANTITIES},
            static_angle=angle_distribution(pooled_angles(used, "peak_index"), edges),
            dynamic_angle=angle_distribution(pooled_angles(used, "trough_index"), edges)))
    return tuple(points)


def analyze_ensemble(ensemble: Ensemble, settings: AnalysisSettings, confidence: float = CONFIDENCE,
                     progress=None, jobs: int = 1) -> EnsembleAnalysis:
    """Analyse every member whose run did not fail (progress(done, total), if given, after each) and
    gather the points; jobs > 1 analyses that many members at once in worker processes (the same
    function on the same arrays: the same numbers)."""
    total = len(ensemble.members)
    by_index = {m.index: failed_member(m) for m in ensemble.members if not m.ok}
    runs = member_runs(ensemble, [m.index for m in ensemble.members if m.ok])
    if jobs > 1:
        from concurrent.futures import ProcessPoolExecutor, as_completed

        with ProcessPoolExecutor(max_workers=jobs) as pool:
            pending = {pool.submit(analyze_member, ensemble.members[index], run, settings): index
                       for index, run in runs}
            for future in as_completed(pending):
                by_index[pending[future]] = future.result()
                if progress is not None:
                    progress(len(by_index), total)
    else:
        for index, run in runs:
            by_index[index] = analyze_member(ensemble.members[index], run, settings)
            if progress is not None:
                progress(len(by_index), total)
    results = [by_index[m] for m in range(total)]
    edges = angle_bin_edges(np.concatenate([pooled_angles(results, "peak_index"),
                                            pooled_angles(results, "trough_index")]))
    return EnsembleAnalysis(ensemble=ensemble, members=tuple(results),
                            points=point_statistics(ensemble, results, edges, confidence), angle_edges=edges,
                            confidence=confidence)


def _string_dataset(group: h5py.Group, name: str, values) -> None:
    group.create_dataset(name, data=np.array(list(values), dtype=object), dtype=h5py.string_dtype())


def write_ensemble_analysis(path: str | Path, result: EnsembleAnalysis) -> None:
    """Write the ensemble's results into its /analysis (replacing an earlier one): per member the
    one-drum layout under members/<m> and a column per quantity, per point the means and intervals
    and the pooled angles (docs/ANALYSIS.md)."""
    ensemble = result.ensemble
    with fresh_analysis_group(path) as group:
        group.attrs.update(member_count=len(result.members), point_count=len(result.points),
                           varied=json.dumps(list(ensemble.varied)),
                           parameter_keys=json.dumps(list(ensemble.parameter_keys)), confidence=result.confidence,
                           quantities=json.dumps([q.name for q in QUANTITIES]))
        members = group.create_group("members")
        members.create_dataset("point", data=np.array([r.member.point for r in result.members], dtype=np.int32))
        members.create_dataset("used", data=np.array([r.used for r in result.members], dtype=bool))
        _string_dataset(members, "note", (r.note for r in result.members))
        summary = members.create_group("summary")
        for q in QUANTITIES:
            summary.create_dataset(q.name, data=np.array([r.value(q) for r in result.members], dtype=np.float64))
        for r in result.members:
            if r.used:
                write_run_analysis(members.create_group(str(r.member.index)), r.analysis)

        points = group.create_group("points")
        stats = result.points
        points.create_dataset("point", data=np.array([p.point for p in stats], dtype=np.int32))
        for name, values in (("member_count", [len(p.members) for p in stats]),
                             ("used_count", [len(p.used) for p in stats]),
                             ("failed_count", [len(p.failed) for p in stats])):
            points.create_dataset(name, data=np.array(values, dtype=np.int64))
        parameters = points.create_group("parameters")
        for key in ensemble.parameter_keys:
            parameters.create_dataset(key, data=np.array([p.parameters[key] for p in stats], dtype=np.float64))
        summary = points.create_group("summary")
        summary.attrs["confidence"] = result.confidence
        for q in QUANTITIES:
            g = summary.create_group(q.name)
            for part in ("mean", "half_width", "std"):
                g.create_dataset(part, data=np.array([getattr(p.quantities[q.name], part) for p in stats]))
            g.create_dataset("count", data=np.array([p.quantities[q.name].count for p in stats], dtype=np.int64))
        angles = points.create_group("angles")
        angles.create_dataset("edges", data=result.angle_edges)
        angles.create_dataset("percentile_levels", data=np.array(PERCENTILE_LEVELS))
        for which in ("static_angle", "dynamic_angle"):
            distributions = [getattr(p, which) for p in stats]
            sizes = [d.values.size for d in distributions]
            angles.create_dataset(f"{which}_values", data=np.concatenate([d.values for d in distributions]))
            angles.create_dataset(f"{which}_start", data=np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64))
            bins = max(result.angle_edges.size - 1, 0)
            angles.create_dataset(f"{which}_counts", data=np.array(
                [d.counts for d in distributions], dtype=np.int64).reshape(len(stats), bins))
            angles.create_dataset(f"{which}_percentiles", data=np.array([d.percentiles for d in distributions]))
