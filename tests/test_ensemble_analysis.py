"""Ensemble run files (docs/FORMAT.md, "Ensembles"): the Student-t interval, the reader, and
`warp-tumbler analyze` on an ensemble built from one-drum runs, whose members must come out exactly
as the one-drum files do."""

import json
import math
import re

import h5py
import numpy as np
import pytest

from test_analysis_cli import avalanching_run, file_digest, write_run_file

from warp_tumbler import cli
from warp_tumbler.analysis import AnalysisSettings, read_run
from warp_tumbler.analysis.ensemble import QUANTITIES, analyze_ensemble, member_runs, read_ensemble, read_member
from warp_tumbler.analysis.run_data import analyze_run
from warp_tumbler.analysis.statistics import MeanInterval, student_t_cdf, student_t_quantile
from warp_tumbler.config import builtin_scene_path
from warp_tumbler.run_file import RunFileError

PER_SNAPSHOT_PER_SPHERE = ("position", "velocity", "angular_velocity")
PER_SNAPSHOT_PER_MEMBER = ("contact_count", "max_overlap")


def write_ensemble(path, members, *, varied, statuses=None):
    """An ensemble run file of one-drum run files laid side by side, as docs/FORMAT.md describes it.

    members: [(one-drum path, point, {dotted key: value} of the varied keys but fill.seed)]; every
    file must share the drum and the snapshot times. The first file gives the base scene, the root
    attributes and the shared per-snapshot series. statuses: per member "ok" (default) or
    "failed: …" (failed_at then the time of the last snapshot).
    """
    statuses = statuses or ["ok"] * len(members)
    sources = [h5py.File(p, "r") for p, _, _ in members]
    try:
        base = sources[0]
        count = len(sources)
        time = base["snapshots/time"][...]
        for f in sources[1:]:
            np.testing.assert_array_equal(f["snapshots/time"][...], time)
        sizes = [f["particles/radius"].shape[0] for f in sources]
        with h5py.File(path, "w") as out:
            out.attrs.update(dict(base.attrs))
            scene = out.create_group("scene")
            scene.attrs.update(dict(base["scene"].attrs))
            scene.attrs["member_count"] = count
            particles = out.create_group("particles")
            particles.attrs.update(dict(base["particles"].attrs))
            particles.attrs["count"] = sum(sizes)
            for name in base["particles"]:
                particles.create_dataset(name, data=np.concatenate([f["particles"][name][...] for f in sources]))
            out.create_group("fill").attrs.update(dict(base["fill"].attrs))
            snapshots = out.create_group("snapshots")
            for name in base["snapshots"]:
                if name in PER_SNAPSHOT_PER_SPHERE:
                    data = np.concatenate([f["snapshots"][name][...] for f in sources], axis=1)
                elif name in PER_SNAPSHOT_PER_MEMBER:
                    data = np.stack([f["snapshots"][name][...] for f in sources], axis=1)
                else:
                    data = base["snapshots"][name][...]
                snapshots.create_dataset(name, data=data)
            g = out.create_group("members")
            g.attrs["count"] = count
            g.attrs["varied"] = json.dumps(varied)
            g.create_dataset("sphere_start", data=np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64))
            g.create_dataset("point", data=np.array([point for _, point, _ in members], dtype=np.int32))
            g.create_dataset("seed", data=np.array([f["fill"].attrs["seed"] for f in sources], dtype=np.int64))
            g.create_dataset("angular_velocity", data=[f["scene"].attrs["angular_velocity"] for f in sources])
            g.create_dataset("rotation_rpm", data=[f["scene"].attrs["angular_velocity"] * 30.0 / math.pi
                                                   for f in sources])
            g.create_dataset("spin_up_time", data=[f["scene"].attrs["spin_up_time"] for f in sources])
            for key in (k for k in varied if k != "fill.seed"):
                g.create_dataset(f"parameters/{key}", data=np.array([p[key] for _, _, p in members], dtype=np.float64))
            strings = h5py.string_dtype()
            overrides = [json.dumps({"fill.seed": int(f["fill"].attrs["seed"]), **p})
                         for f, (_, _, p) in zip(sources, members)]
            g.create_dataset("overrides", data=np.array(overrides, dtype=object), dtype=strings)
            g.create_dataset("status", data=np.array(statuses, dtype=object), dtype=strings)
            g.create_dataset("failed_at", data=[math.nan if s == "ok" else float(time[-1]) for s in statuses])
            for name in ("settled", "settle_time", "rms_speed"):
                g.create_dataset(name, data=[f["fill"].attrs[name] for f in sources])
    finally:
        for f in sources:
            f.close()


def test_student_t_quantile_known_values():
    """t_{0.975, ν} as tables give it, and the closed forms for ν = 1 (Cauchy) and ν = 2."""
    for nu, table in ((1, 12.706), (4, 2.776), (10, 2.228), (31, 2.040), (1000, 1.962)):
        assert student_t_quantile(0.975, nu) == pytest.approx(table, abs=6e-4)
    assert student_t_quantile(0.975, 1) == pytest.approx(math.tan(0.475 * math.pi), rel=1e-11)
    assert student_t_quantile(0.975, 2) == pytest.approx(0.95 / math.sqrt(2 * 0.975 * 0.025), rel=1e-11)
    assert student_t_quantile(0.975, 1e6) == pytest.approx(1.959966, abs=1e-5)  # the normal's 1.959964 …
    assert student_t_quantile(0.025, 4) == pytest.approx(-student_t_quantile(0.975, 4), rel=1e-12)
    assert student_t_cdf(student_t_quantile(0.9, 7), 7) == pytest.approx(0.9, abs=1e-12)


def test_mean_interval_of_a_known_sample():
    """Mean 5, s = √(32/7) = 2.138, t_{0.975,7} = 2.3646: half-width 1.787; one value: no interval."""
    values = [2.0, 4.0, 4.0, 4.0, 5.0, 5.0, 7.0, 9.0]
    interval = MeanInterval.of(values)
    assert interval.count == 8 and interval.mean == 5.0
    assert interval.std == pytest.approx(math.sqrt(32.0 / 7.0), rel=1e-12)
    assert interval.half_width == pytest.approx(2.364624 * math.sqrt(32.0 / 7.0) / math.sqrt(8.0), rel=1e-6)
    assert MeanInterval.of(values + [math.nan]) == interval  # a member without a value is left out
    one = MeanInterval.of([3.5])
    assert one.count == 1 and one.mean == 3.5 and math.isnan(one.half_width) and math.isnan(one.std)
    none = MeanInterval.of([])
    assert none.count == 0 and math.isnan(none.mean)


@pytest.fixture(scope="module")
def tiny_runs(tmp_path_factory, device):
    """Two runs of the tiny scene that differ only in the fill seed (7, 8), 0.1 s each (~2 s each)."""
    folder = tmp_path_factory.mktemp("tiny")
    paths = []
    for seed in (7, 8):
        scene = folder / f"tiny_seed{seed}.toml"
        scene.write_text(builtin_scene_path("test_tiny").read_text().replace("seed = 7", f"seed = {seed}"))
        path = folder / f"tiny_seed{seed}.h5"
        assert cli.main(["simulate", str(scene), "--device", device, "--out", str(path), "--duration", "0.1",
                         "--quiet"]) == 0
        paths.append(path)
    return paths


def members_content(path):
    """/members as text: every attribute and value (strings as text, NaN as 'nan')."""
    content = {}
    with h5py.File(path, "r") as f:
        f["members"].visititems(lambda name, obj: content.__setitem__(name, (
            dict(obj.attrs), obj.asstr()[...].tolist() if obj.dtype == object else obj[...].tolist())
            if isinstance(obj, h5py.Dataset) else dict(obj.attrs)))
        content[""] = dict(f["members"].attrs)
    return repr(content)


def summary_group(group):
    """A one-drum /analysis/summary as {name or 'sub.name': value}."""
    return {name: float(group.attrs[name]) for name in group.attrs} | {
        f"{sub}.{name}": float(group[sub].attrs[name]) for sub in group for name in group[sub].attrs}


def assert_same_analysis(member_group, run_group):
    """Every dataset and attribute of a one-drum /analysis (but its provenance attributes) is equal
    (NaN = NaN) in the member's group."""
    def visit(name, obj):
        other = member_group[name]
        assert set(other.attrs) == set(obj.attrs), name
        for key, value in obj.attrs.items():
            np.testing.assert_array_equal(other.attrs[key], value, err_msg=f"{name} attr {key}")
        if isinstance(obj, h5py.Dataset):
            np.testing.assert_array_equal(other[...], obj[...], err_msg=name)

    run_group.visititems(visit)
    assert set(member_group) == set(run_group)
    provenance = {"format", "format_version", "package_version", "created", "command"}
    assert set(member_group.attrs) == set(run_group.attrs) - provenance
    for key in member_group.attrs:
        np.testing.assert_array_equal(member_group.attrs[key], run_group.attrs[key], err_msg=f"attr {key}")


def test_members_equal_their_one_drum_runs(tiny_runs, tmp_path, capsys):
    """Two tiny runs (seeds 7, 8: point 0) and a copy of the second run marked failed (point 1):
    `analyze` of the ensemble gives each analysed member exactly its one-drum file's /analysis, the
    failed member is named and left out, and point 0's statistics are the mean and t interval of
    the two one-drum summaries."""
    first, second = tiny_runs
    ensemble_path = tmp_path / "ensemble.h5"
    write_ensemble(ensemble_path, [(first, 0, {"contact.friction": 0.5}), (second, 0, {"contact.friction": 0.5}),
                                   (second, 1, {"contact.friction": 0.3})],
                   varied=["fill.seed", "contact.friction"], statuses=["ok", "ok", "failed: sphere 3 too fast"])
    singles = []
    for path in tiny_runs:
        copy = tmp_path / path.name
        copy.write_bytes(path.read_bytes())
        assert cli.main(["analyze", str(copy)]) == 0
        singles.append(copy)
    capsys.readouterr()
    before = file_digest(ensemble_path), members_content(ensemble_path)
    assert cli.main(["analyze", str(ensemble_path)]) == 0
    assert (file_digest(ensemble_path), members_content(ensemble_path)) == before  # only /analysis is written
    out = capsys.readouterr().out
    assert "ensemble of 3 members" in out and "member 2 (point 1, seed 8): failed: sphere 3 too fast" in out
    lines = out.splitlines()
    table = lines[next(k for k, line in enumerate(lines) if line.split()[:2] == ["point", "contact.friction"]):]
    assert table[1].split()[:4] == ["0", "0.5", "2", "0"] and " ± " in table[1]
    assert table[2].split()[:5] == ["1", "0.3", "0", "1", "—"]

    with h5py.File(ensemble_path, "r") as f:
        a = f["analysis"]
        assert a.attrs["member_count"] == 3 and a.attrs["point_count"] == 2
        np.testing.assert_array_equal(a["members/used"][...], [True, True, False])
        assert a["members/note"].asstr()[2].startswith("failed: sphere 3 too fast")
        assert "2" not in a["members"]
        summaries = []
        for m, single in enumerate(singles):
            with h5py.File(single, "r") as g:
                assert_same_analysis(a[f"members/{m}"], g["analysis"])
                summaries.append(summary_group(g["analysis/summary"]))
        np.testing.assert_array_equal(a["points/used_count"][...], [2, 0])
        np.testing.assert_array_equal(a["points/failed_count"][...], [0, 1])
        np.testing.assert_array_equal(a["points/parameters/contact.friction"][...], [0.5, 0.3])
        for q in QUANTITIES:
            key = q.name if q.name in summaries[0] else f"{q.name}.mean"
            values = [s[key] for s in summaries]
            np.testing.assert_array_equal(a[f"members/summary/{q.name}"][:2], values)
            expected = MeanInterval.of(values)
            point = a[f"points/summary/{q.name}"]
            assert point["count"][0] == expected.count
            np.testing.assert_array_equal(point["mean"][0], expected.mean)
            np.testing.assert_array_equal(point["half_width"][0], expected.half_width)
            assert point["count"][1] == 0 and math.isnan(point["mean"][1])
        bed = MeanInterval.of([s["bed_angle.mean"] for s in summaries])
        assert bed.count == 2 and bed.half_width == pytest.approx(
            12.706204736 * abs(summaries[0]["bed_angle.mean"] - summaries[1]["bed_angle.mean"]) / 2.0, rel=1e-9)

    # the reader's member is the one-drum file's run, array for array
    ensemble = read_ensemble(ensemble_path)
    member, single = read_member(ensemble, 1), read_run(second)
    assert member.name == "test_tiny member 1" and ensemble.members[1].seed == 8
    for name in ("time", "position", "velocity", "radius", "gravity"):
        np.testing.assert_array_equal(getattr(member, name), getattr(single, name))
    assert (member.drum_radius, member.drum_width, member.angular_velocity, member.spin_up_time) == (
        single.drum_radius, single.drum_width, single.angular_velocity, single.spin_up_time)
    # members read together (one block) or one at a time (a block each) are the same arrays
    for (m, together), (k, alone) in zip(member_runs(ensemble), member_runs(ensemble, read_bytes=1)):
        assert m == k
        np.testing.assert_array_equal(together.position, alone.position)
        np.testing.assert_array_equal(together.radius, alone.radius)


def avalanching_members(folder, rpms, seeds, snapshot_count=60):
    """One-drum files of the synthetic avalanching bed (test_analysis_cli) at each rpm and bed seed."""
    members = []
    for point, rpm in enumerate(rpms):
        for seed in seeds:
            time, position, velocity, radius, _, _ = avalanching_run(rpm, seed=seed)
            time = 2.0 + np.arange(snapshot_count) / 30.0  # one time grid: sawtooths cut or their last bed kept
            path = folder / f"bed_{rpm:g}rpm_{seed}.h5"
            sawtooth = min(time.size, position.shape[0])
            pad = time.size - sawtooth
            position = np.concatenate([position[:sawtooth], np.repeat(position[sawtooth - 1:sawtooth], pad, 0)])
            velocity = np.concatenate([velocity[:sawtooth], np.repeat(velocity[sawtooth - 1:sawtooth], pad, 0)])
            write_run_file(path, time=time, position=position, velocity=velocity, radius=radius, rpm=rpm,
                           name="air_bed")
            with h5py.File(path, "a") as f:
                f["fill"].attrs["seed"] = seed
            members.append((path, point, {"drum.rotation_rpm": rpm}))
    return members


def test_points_pool_angles_and_report(tmp_path, capsys):
    """Synthetic avalanching beds, 3 seeds at each of 2 rpm: per point the member means with their
    interval, the pooled static and dynamic angles (histogram over common bins, percentiles), the
    printed table, and the report with its figures."""
    pytest.importorskip("matplotlib")
    members = avalanching_members(tmp_path, rpms=(5.0, 10.0), seeds=(1, 2, 3))
    path = tmp_path / "beds.h5"
    write_ensemble(path, members, varied=["fill.seed", "drum.rotation_rpm"])
    report = tmp_path / "report"
    assert cli.main(["analyze", str(path), "--report", str(report)]) == 0
    out = capsys.readouterr().out
    assert "ensemble of 6 members of scene air_bed at 2 parameter points" in out and "drum.rotation_rpm" in out
    with h5py.File(path, "r") as f:
        points, stored = f["analysis/points"], f["analysis/members"]
        np.testing.assert_array_equal(points["parameters/drum.rotation_rpm"][...], [5.0, 10.0])
        for p in range(2):
            group = [stored[str(m)] for m in range(3 * p, 3 * p + 3)]
            static = MeanInterval.of([g["summary/static_angle"].attrs["mean"] for g in group])
            assert static.count == 3 and points["summary/static_angle/mean"][p] == static.mean
            assert points["summary/static_angle/half_width"][p] == static.half_width
            pooled = np.concatenate([g["surface/angle"][...][g["avalanches/peak_index"][...]] for g in group])
            start = points["angles/static_angle_start"][...]
            np.testing.assert_array_equal(points["angles/static_angle_values"][start[p]:start[p + 1]], pooled)
            edges = points["angles/edges"][...]
            np.testing.assert_array_equal(points["angles/static_angle_counts"][p], np.histogram(pooled, edges)[0])
            np.testing.assert_allclose(points["angles/static_angle_percentiles"][p],
                                       np.percentile(pooled, [5, 25, 50, 75, 95]), rtol=1e-12)
            assert pooled.size >= 9  # 3 or 4 avalanches a member
        # and a member is its one-drum file here too (every array: test_members_equal_their_one_drum_runs)
        alone = analyze_run(read_run(members[0][0]), AnalysisSettings())
        np.testing.assert_array_equal(stored["0/surface/angle"][...], alone.surface.angle)
    # members analysed in worker processes: the same numbers
    parallel = analyze_ensemble(read_ensemble(path), AnalysisSettings(), jobs=2)
    serial = analyze_ensemble(read_ensemble(path), AnalysisSettings())
    for a, b in zip(parallel.points, serial.points):
        assert a.quantities == b.quantities
    text = (report / "report.md").read_text()
    for png in ("against_drum.rotation_rpm.png", "angles.png"):
        assert (report / png).stat().st_size > 1000 and f"({png})" in text
    assert "| 1 | 10 | 3 | 0 | " in text


def test_one_member_per_point_gives_no_interval(tmp_path, capsys):
    """A point with one member has a mean but no interval, said so, and nothing crashes; a member
    the analysis cannot read (its spheres outside the drum: no free surface) is named and left out,
    and an ensemble of such members only is a user error."""
    members = avalanching_members(tmp_path, rpms=(5.0, 10.0), seeds=(1,))
    lost = tmp_path / "lost.h5"
    with h5py.File(members[0][0], "r") as f:
        time, position = f["snapshots/time"][...], f["snapshots/position"][...] + np.array([5.0, 0.0, 0.0])
        radius = f["particles/radius"][...]
    write_run_file(lost, time=time, position=position, velocity=np.zeros_like(position), radius=radius, rpm=20.0,
                   name="air_bed")
    path = tmp_path / "single.h5"
    write_ensemble(path, members + [(lost, 2, {"drum.rotation_rpm": 20.0})], varied=["fill.seed", "drum.rotation_rpm"])
    result = analyze_ensemble(read_ensemble(path), AnalysisSettings())
    for point in result.points[:2]:
        interval = point.quantities["static_angle"]
        assert interval.count == 1 and np.isfinite(interval.mean) and math.isnan(interval.half_width)
    assert result.members[2].note.startswith("analysis: no free surface")
    assert result.points[2].failed == (2,) and result.points[2].quantities["static_angle"].count == 0
    before = path.read_bytes()
    assert cli.main(["analyze", str(path), "--no-write"]) == 0
    assert path.read_bytes() == before
    out = capsys.readouterr().out
    assert "member 2 (point 2, seed 1): analysis: no free surface" in out
    rows = [line.split() for line in out.splitlines() if line.split()[:1] in (["0"], ["1"], ["2"])]
    assert rows[0][4:6] == ["32.33", "(n=1)"] and rows[2][1:5] == ["20", "0", "1", "—"]
    only_lost = tmp_path / "lost_ensemble.h5"
    write_ensemble(only_lost, [(lost, 0, {})], varied=["fill.seed"])
    assert cli.main(["analyze", str(only_lost)]) == 2
    assert "no member could be analysed (member 0: analysis: no free surface" in capsys.readouterr().err


def test_damaged_members_are_a_user_error(tiny_runs, tmp_path, capsys):
    """sphere_start that does not end at /particles' count, a missing dataset, a point whose members
    disagree: one message naming /members, exit code 2, nothing written; read_run refuses an ensemble."""
    first, second = tiny_runs
    path = tmp_path / "ensemble.h5"
    write_ensemble(path, [(first, 0, {}), (second, 0, {})], varied=["fill.seed"])
    with pytest.raises(RunFileError, match="ensemble of 2 drums"):
        read_run(path)
    for damage, message in (
            (lambda g: g["sphere_start"].__setitem__(2, 79), "sphere_start .* the 80 spheres of /particles/radius"),
            (lambda g: g.__delitem__("point"), "missing point"),
            (lambda g: g["status"].__setitem__(1, "fine"), "status 'fine'"),
            (lambda g: g.attrs.__setitem__("count", 3), "count 3 but /scene member_count 2")):
        broken = tmp_path / "broken.h5"
        broken.write_bytes(path.read_bytes())
        with h5py.File(broken, "a") as f:
            damage(f["members"])
        assert cli.main(["analyze", str(broken)]) == 2
        err = capsys.readouterr().err
        assert "damaged /members" in err and "Traceback" not in err
        assert re.search(message, err), err
        with h5py.File(broken, "r") as f:
            assert "analysis" not in f
    mixed = tmp_path / "mixed.h5"
    write_ensemble(mixed, [(first, 0, {"contact.friction": 0.5}), (second, 0, {"contact.friction": 0.4})],
                   varied=["fill.seed", "contact.friction"])
    assert cli.main(["analyze", str(mixed)]) == 2
    assert "members 0 and 1 share point 0 but have contact.friction = 0.5 and 0.4" in capsys.readouterr().err
