"""`warp-tumbler analyze` end to end on run files written here exactly as docs/FORMAT.md lays them out."""

import hashlib
import json
import math

import h5py
import numpy as np
import pytest

from warp_tumbler import cli
from warp_tumbler.analysis import analyze_snapshots, read_run
from warp_tumbler.analysis import synthetic

R, W, D = 0.0897, 0.0456, 0.0125
RPM = 2.0 * math.pi / 60.0
SNAPSHOT_INTERVAL = 1.0 / 30.0
LAYER_DEPTH = 3.7 * D
PEAK_SPEED_RATIO = 12.0  # avalanche peak surface speed / ΩR prescribed in the synthetic run


def write_run_file(path, *, time, position, velocity, radius, rpm, name, status="complete", torn=False,
                   midplane=None):
    """A run file as `warp-tumbler simulate` writes it (docs/FORMAT.md): static groups, then growing
    snapshot datasets in SWMR mode, time resized last. torn=True leaves the other datasets one
    snapshot longer than time, as a writer killed between the two resizes does."""
    snapshots, count = time.shape[0], radius.shape[0]
    mass = 2490.0 * 4.0 / 3.0 * math.pi * radius**3
    resolved = {"scene": {"name": name, "gravity": [0.0, -9.81, 0.0]},
                "drum": {"diameter": 2 * R, "width": W, "rotation_rpm": rpm, "spin_up_time": 0.5},
                "particles": {"count": count, "diameter": D, "density": 2490.0}}
    with h5py.File(path, "w", libver="latest") as f:
        f.attrs.update(format="warp-tumbler-run", format_version=1, package_version="0.1.0", warp_version="1.19.0",
                       device="cpu", created="2025-01-01T00:00:00+00:00", command="warp-tumbler simulate test",
                       status="running")
        scene = f.create_group("scene")
        scene.attrs.update(toml="# synthetic", resolved_json=json.dumps(resolved), name=name, drum_radius=R,
                           drum_width=W, angular_velocity=rpm * RPM, spin_up_time=0.5,
                           gravity=np.array([0.0, -9.81, 0.0]), dem_dt=1e-5, contact_time=5e-4,
                           substeps_per_snapshot=3333)
        particles = f.create_group("particles")
        particles.create_dataset("radius", data=radius.astype(np.float64))
        particles.create_dataset("mass", data=mass)
        particles.create_dataset("inertia", data=0.4 * mass * radius**2)
        particles.attrs.update(count=count, density=2490.0)
        f.create_group("fill").attrs.update(settled=True, settle_time=0.4, rms_speed=1e-3, seed=1)
        g = f.create_group("snapshots")
        per_snapshot = {"time": ((), "f8"), "drum_angle": ((), "f8"), "position": ((count, 3), "f4"),
                        "velocity": ((count, 3), "f4"), "angular_velocity": ((count, 3), "f4"),
                        "wall_time": ((), "f8"), "contact_count": ((), "i4"), "max_overlap": ((), "f4")}
        data = {n: g.create_dataset(n, shape=(0, *s), maxshape=(None, *s), dtype=t, chunks=(1, *s) if s else (256,))
                for n, (s, t) in per_snapshot.items()}
        f.attrs["wall_time"] = 0.0
        f.attrs["substeps"] = np.int64(0)
        f.swmr_mode = True
        values = {"time": time, "drum_angle": rpm * RPM * time, "position": position, "velocity": velocity,
                  "angular_velocity": np.zeros_like(position), "wall_time": 0.1 * np.arange(snapshots),
                  "contact_count": np.full(snapshots, 600), "max_overlap": np.full(snapshots, 1e-5)}
        for k in range(snapshots + (1 if torn else 0)):
            for n in [n for n in data if n != "time"] + ["time"]:
                if n == "time" and k == snapshots:
                    break
                data[n].resize(k + 1, axis=0)
                data[n][k] = values[n][min(k, snapshots - 1)]
            f.flush()
        if midplane is not None:  # (T, ny, nx, 3), as a liquid run records it
            plane = g.create_dataset("liquid_velocity_midplane", data=midplane.astype(np.float32))
            plane.attrs.update(origin=np.array([-R, -R, 0.5 * W]), spacing=2.0 * R / (midplane.shape[2] - 1))
        f.attrs["status"] = status
        f.attrs["wall_time"] = 12.5
        f.attrs["substeps"] = np.int64(snapshots * 3333)


def avalanching_run(rpm, *, seed=0):
    """An intermittently avalanching bed: (time, position, velocity, radius, static, dynamic [rad]).

    A crystal-faced bed turns rigidly to each static angle, then slumps back to the dynamic angle
    over 6 snapshots while a layer of depth 3.7 d flows on top, its surface speed rising to
    PEAK_SPEED_RATIO·ΩR at the avalanche's middle snapshot.
    """
    rng = np.random.default_rng(seed)
    omega = rpm * RPM
    static = np.radians([32.0, 33.5, 31.0, 32.5])
    dynamic = np.radians([25.0, 26.0, 24.5, 25.5, 25.0])
    angle, peaks, troughs = synthetic.sawtooth_angles(snapshot_interval=SNAPSHOT_INTERVAL, angular_velocity=omega,
                                                      static_angles=static, dynamic_angles=dynamic, fall_snapshots=6)
    bed = synthetic.crystal_bed(drum_radius=R, drum_width=W, diameter=D, bed_angle=dynamic[0], rng=rng)
    time = 2.0 + SNAPSHOT_INTERVAL * np.arange(angle.size)  # recording starts after a turn or so
    position = synthetic.rotate_about_axis(bed[None], (angle - dynamic[0])[:, None])
    velocity = np.zeros_like(position)
    velocity[..., 0], velocity[..., 1] = -omega * position[..., 1], omega * position[..., 0]
    for p, q in zip(peaks, troughs):
        for k in range(p + 1, q):
            surge = PEAK_SPEED_RATIO * omega * R * math.sin(math.pi * (k - p) / (q - p))
            velocity[k] += synthetic.bed_frame_velocity(
                position[k], bed_angle=angle[k],
                streamwise=lambda along, h: surge * np.clip(1.0 - (0.0 - h) / LAYER_DEPTH, 0.0, None))
    return time, position, velocity, np.full(bed.shape[0], 0.5 * D), static, dynamic


@pytest.fixture
def analyze_cli(monkeypatch):
    """Run `warp-tumbler …` through cli.main with only the analyze sub-command registered (the
    simulator's own module is tested on its own)."""
    monkeypatch.setattr(cli, "COMMAND_MODULES", ["warp_tumbler.analysis"])
    return cli.main


def file_digest(path, names=("snapshots", "scene", "particles", "fill")):
    """Hash of every dataset and attribute outside /analysis."""
    h = hashlib.sha256()
    with h5py.File(path, "r") as f:
        for k, v in sorted(f.attrs.items()):
            h.update(f"{k}={v}".encode())

        def visit(name, obj):
            if name.split("/")[0] not in names:
                return
            h.update(name.encode())
            for k, v in sorted(obj.attrs.items()):
                h.update(f"{k}={v}".encode())
            if isinstance(obj, h5py.Dataset):
                h.update(obj[...].tobytes())

        f.visititems(visit)
    return h.hexdigest()


@pytest.fixture
def run_2rpm(tmp_path):
    time, position, velocity, radius, static, dynamic = avalanching_run(2.0)
    path = tmp_path / "air_2rpm.h5"
    write_run_file(path, time=time, position=position, velocity=velocity, radius=radius, rpm=2.0, name="air_2rpm",
                   torn=True)
    return path, static, dynamic


def test_analyze_writes_analysis_and_leaves_snapshots(analyze_cli, run_2rpm, capsys):
    """The command exits 0, writes /analysis, and leaves every byte outside /analysis as it was.

    The static and dynamic angles come back as the sawtooth made them: four avalanches, means
    within 0.5° (the crystal face's fit error is a fixed offset of up to ~0.35°, as in
    test_analysis).
    """
    path, static, dynamic = run_2rpm
    before = file_digest(path)
    assert analyze_cli(["analyze", str(path)]) == 0
    out = capsys.readouterr().out
    assert "air_2rpm" in out and "δ/d" in out
    assert file_digest(path) == before
    with h5py.File(path, "r") as f:
        a = f["analysis"]
        assert a.attrs["format"] == "warp-tumbler-analysis"
        assert a["surface/angle"].shape == (f["snapshots/time"].shape[0],)  # the torn extra snapshot is not read
        assert a["avalanches/static_angle"].attrs["count"] == 4
        assert a["avalanches/dynamic_angle"].attrs["count"] == 4
        assert math.degrees(a["avalanches/static_angle"].attrs["mean"]) == pytest.approx(
            math.degrees(static.mean()), abs=0.5)
        assert math.degrees(a["avalanches/dynamic_angle"].attrs["mean"]) == pytest.approx(
            math.degrees(dynamic[1:].mean()), abs=0.5)
        assert a["profile/velocity"].shape == (30,)
        assert {"layer", "mass_flux", "sliding_box", "summary", "settings", "surface_speed"} <= set(a)


def test_file_result_equals_array_api(analyze_cli, run_2rpm):
    """What the command stores is what analyze_snapshots returns on the same arrays (float32 as stored)."""
    path, _, _ = run_2rpm
    assert analyze_cli(["analyze", str(path)]) == 0
    run = read_run(path)
    direct = analyze_snapshots(run.time, run.position, run.velocity, run.radius, drum_radius=R, drum_width=W,
                               angular_velocity=2.0 * RPM)
    with h5py.File(path, "r") as f:
        np.testing.assert_array_equal(f["analysis/surface/angle"][...], direct.surface.angle)
        assert f["analysis/layer"].attrs["thickness"] == direct.layer.thickness
        assert f["analysis/summary"].attrs["surface_speed_ratio"] == direct.summary().surface_speed_ratio


def test_time_window_analyses_those_snapshots_only(analyze_cli, run_2rpm, capsys):
    """--start/--end: the stored analysis is analyze_snapshots of the snapshots in [start, end];
    a window with none is a user error naming it."""
    path, _, _ = run_2rpm
    run = read_run(path)
    start, end = float(run.time[5]), float(run.time[-6])
    assert analyze_cli(["analyze", str(path), "--start", str(start), "--end", str(end)]) == 0
    kept = (run.time >= start) & (run.time <= end)
    assert 0 < kept.sum() < run.time.size
    direct = analyze_snapshots(run.time[kept], run.position[kept], run.velocity[kept], run.radius, drum_radius=R,
                               drum_width=W, angular_velocity=2.0 * RPM)
    with h5py.File(path, "r") as f:
        np.testing.assert_array_equal(f["analysis/surface/angle"][...], direct.surface.angle)
        assert f["analysis/time"].shape == (kept.sum(),)
    capsys.readouterr()
    assert analyze_cli(["analyze", str(path), "--start", str(run.time[-1] + 1.0)]) == 2
    assert "no snapshot between --start" in capsys.readouterr().err


def test_avalanche_peak_speeds(analyze_cli, run_2rpm):
    """Each avalanche's peak surface speed is found, and the mean profile's maximum is far below it.

    The surface band (d) holds the crystal's top row, r below the surface, where the prescribed
    layer runs at (1 − r/δ_l) of its surface speed, plus rigid rotation's −Ωr: expected peak
    PEAK_SPEED_RATIO (1 − 0.5 d/3.7 d) − r/R in units of ΩR, within 3% (the 0.05 d jitter and the
    fitted surface's ~0.05 d offset move the band's speed ~1.5%).
    """
    path, _, _ = run_2rpm
    assert analyze_cli(["analyze", str(path), "--no-write"]) == 0
    run = read_run(path)
    result = analyze_snapshots(run.time, run.position, run.velocity, run.radius, drum_radius=R, drum_width=W,
                               angular_velocity=2.0 * RPM)
    summary = result.summary()
    expected = PEAK_SPEED_RATIO * (1.0 - 0.5 * D / LAYER_DEPTH) - 0.5 * D / R
    assert summary.avalanche_peak_speed_ratio.count == 4
    assert summary.avalanche_peak_speed_ratio.mean == pytest.approx(expected, rel=0.03)
    # the layer flows 3 of every ~22 snapshots: its time average is a few times smaller than the peaks
    assert summary.surface_speed_ratio < 0.5 * summary.avalanche_peak_speed_ratio.mean


def test_rerun_replaces_analysis_and_no_write_leaves_file(analyze_cli, run_2rpm):
    """Analysing twice leaves one /analysis (the second's settings); --no-write changes nothing."""
    path, _, _ = run_2rpm
    assert analyze_cli(["analyze", str(path)]) == 0
    assert analyze_cli(["analyze", str(path), "--sublayers", "20"]) == 0
    with h5py.File(path, "r") as f:
        assert f["analysis/profile/velocity"].shape == (20,)
        assert f["analysis/settings"].attrs["sublayer_count"] == 20
    with open(path, "rb") as f:
        before = hashlib.sha256(f.read()).hexdigest()
    assert analyze_cli(["analyze", str(path), "--no-write", "--sublayers", "40"]) == 0
    with open(path, "rb") as f:
        assert hashlib.sha256(f.read()).hexdigest() == before


def test_user_errors_exit_2_without_traceback(analyze_cli, tmp_path, capsys):
    """A missing file, a file that is no run, a bad setting: a one-line message and exit code 2."""
    assert analyze_cli(["analyze", str(tmp_path / "nothing.h5")]) == 2
    assert "no such run file" in capsys.readouterr().err
    not_a_run = tmp_path / "empty.h5"
    h5py.File(not_a_run, "w").close()
    assert analyze_cli(["analyze", str(not_a_run)]) == 2
    assert "not a warp-tumbler run file" in capsys.readouterr().err
    text = tmp_path / "notes.h5"
    text.write_text("hello")
    assert analyze_cli(["analyze", str(text)]) == 2
    assert "not an HDF5 file" in capsys.readouterr().err


def test_bad_setting_is_a_user_error(analyze_cli, run_2rpm, capsys):
    path, _, _ = run_2rpm
    assert analyze_cli(["analyze", str(path), "--fit-fraction", "1.5"]) == 2
    assert "fit_fraction" in capsys.readouterr().err


def test_report_and_table_over_several_runs(analyze_cli, tmp_path, capsys):
    """Two runs (air, 2 and 5 rpm): report.md with Table 1 beside the seed's, and every PNG it links."""
    pytest.importorskip("matplotlib")
    paths = []
    for rpm in (2.0, 5.0):
        time, position, velocity, radius, _, _ = avalanching_run(rpm, seed=int(rpm))
        path = tmp_path / f"air_{rpm:g}rpm.h5"
        write_run_file(path, time=time, position=position, velocity=velocity, radius=radius, rpm=rpm,
                       name=f"air_{rpm:g}rpm", status="interrupted" if rpm == 5.0 else "complete")
        paths.append(str(path))
    report_dir = tmp_path / "report"
    assert analyze_cli(["analyze", *paths, "--report", str(report_dir)]) == 0
    out = capsys.readouterr().out
    assert "interrupted" in out
    report = (report_dir / "report.md").read_text()
    table = [line for line in report.splitlines() if line.startswith("| 2 |") or line.startswith("| 5 |")
             or line.startswith("| 20 |")]
    assert len(table) == 3  # the runs' 2 and 5 rpm, and the seed's 20 rpm row
    assert "| 3.76 |" in table[0] and "13.64" in table[0]
    for png in ["table1.png", "profiles.png", "air_2rpm_angle.png", "air_2rpm_profile.png", "air_5rpm_angle.png"]:
        assert (report_dir / png).stat().st_size > 1000
        assert f"({png})" in report
    assert "| 5 |" in out  # the side-by-side table is printed too


def test_single_run_report_warns_of_the_spin_up_and_draws_its_profile_once(analyze_cli, tmp_path, capsys):
    """One run (2 rpm, spin-up 0.5 s): recorded from t = 0 its snapshots before 0.5 s are the
    spin-up's, and both the terminal summary and the report warn before any comparison with the
    seed; recorded from 1 s there is no warning. One run's profile is profiles.png alone (its own
    figure would be the same picture)."""
    pytest.importorskip("matplotlib")
    time, position, velocity, radius, _, _ = avalanching_run(2.0, seed=2)
    time = time - time[0]
    early = int(np.count_nonzero(time < 0.5))
    assert early > 0
    for start, warned in ((0.0, True), (1.0, False)):
        path, report_dir = tmp_path / f"from_{start:g}.h5", tmp_path / f"report_{start:g}"
        write_run_file(path, time=time + start, position=position, velocity=velocity, radius=radius, rpm=2.0,
                       name="air_2rpm")
        assert analyze_cli(["analyze", str(path), "--report", str(report_dir)]) == 0
        out, report = capsys.readouterr().out, (report_dir / "report.md").read_text()
        note = f"{early} of the {time.size} snapshots are from the drum's spin-up (t < 0.5 s)"
        assert (f"warning: {note}" in out) == warned and (f"**Warning**: {note}" in report) == warned
        assert "(profiles.png)" in report and "_profile.png" not in report
        assert sorted(p.name for p in report_dir.iterdir()) == ["air_2rpm_angle.png", "profiles.png", "report.md",
                                                              "table1.png"]


def test_reads_what_the_simulator_writes(tmp_path, device):
    """The simulator's own file (tiny built-in scene, 0.2 s) analyses end to end and keeps its snapshots.

    Guards the reader against drift from warp_tumbler.output: the numbers of a 0.2 s spin-up mean
    nothing; a finite bed angle in every snapshot and an untouched run are the check.
    """
    path = tmp_path / "tiny.h5"
    assert cli.main(["simulate", "test_tiny", "--device", device, "--out", str(path), "--quiet"]) == 0
    before = file_digest(path)
    assert cli.main(["analyze", str(path)]) == 0
    assert file_digest(path) == before
    with h5py.File(path, "r") as f:
        assert np.all(np.isfinite(f["analysis/surface/angle"][...]))
        assert f["analysis/surface/angle"].shape == f["snapshots/time"].shape


def test_without_matplotlib(analyze_cli, run_2rpm, monkeypatch, capsys, tmp_path):
    """No matplotlib: analysis still runs; --report is refused before any work, naming the install command."""
    import sys

    for name in [n for n in sys.modules if n == "matplotlib" or n.startswith("matplotlib.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # makes `import matplotlib` raise ImportError
    path, _, _ = run_2rpm
    assert analyze_cli(["analyze", str(path)]) == 0
    assert analyze_cli(["analyze", str(path), "--report", str(tmp_path / "report")]) == 2
    assert "pip install -e '.[plot]'" in capsys.readouterr().err
    assert not (tmp_path / "report").exists()


def test_liquid_run_report_draws_the_midplane_flow_time_averaged_and_at_an_avalanche(analyze_cli, tmp_path):
    """A run with a mid-plane liquid record (the seed's Fig. 5): the report links its figure, and the
    two fields it draws are the mean over the analysed snapshots and the snapshot at the fastest
    avalanche's peak surface speed. Each snapshot's field here holds its own index k, so the mean
    must be the mean of the analysed indices and the avalanche field one index, the analysed
    snapshot whose surface speed is the largest of the avalanche peaks."""
    pytest.importorskip("matplotlib")
    from warp_tumbler.analysis import AnalysisSettings
    from warp_tumbler.analysis.command import analyze_run
    from warp_tumbler.analysis.report import avalanche_peak_snapshots, midplane_flow

    time, position, velocity, radius, _, _ = avalanching_run(2.0, seed=3)
    midplane = np.broadcast_to(np.arange(time.size, dtype=np.float64)[:, None, None, None], (time.size, 9, 11, 3))
    path = tmp_path / "wet.h5"
    write_run_file(path, time=time, position=position, velocity=velocity, radius=radius, rpm=2.0, name="oil_2rpm",
                   midplane=midplane)
    run = read_run(path)
    analysis = analyze_run(run, AnalysisSettings())
    flow = midplane_flow(run, analysis)
    analysed = np.array([int(np.argmin(np.abs(time - t))) for t in analysis.time])
    np.testing.assert_allclose(flow.mean, analysed.mean(), rtol=1e-12)
    peaks = avalanche_peak_snapshots(analysis)
    assert peaks.size > 0
    speeds = analysis.surface_speed.series
    k = int(flow.avalanche[0, 0, 0])
    assert k in analysed[peaks] and speeds[np.flatnonzero(analysed == k)[0]] == np.nanmax(speeds[peaks])
    assert flow.avalanche_time == pytest.approx(time[k])
    report_dir = tmp_path / "report"
    assert analyze_cli(["analyze", str(path), "--report", str(report_dir)]) == 0
    assert (report_dir / "oil_2rpm_liquid.png").stat().st_size > 1000
    assert "(oil_2rpm_liquid.png)" in (report_dir / "report.md").read_text()
