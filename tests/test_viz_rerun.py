"""The Rerun stream, read back through Rerun's own reader (rerun.chunk.RrdReader): entity paths, point
counts, true radii, positions and simulated times of a live run and of a replay, the liquid mid-plane
from a synthetic field, and the default layout. Skipped where rerun-sdk is not installed."""

import math
import shutil
import socket
import sys

import h5py
import numpy as np
import pytest

rr = pytest.importorskip("rerun")
pa = pytest.importorskip("pyarrow")
from rerun.chunk import RrdReader  # noqa: E402

from warp_tumbler.analysis import read_run  # noqa: E402
from warp_tumbler.analysis.core import analyze_snapshots  # noqa: E402
from warp_tumbler.cli import main  # noqa: E402
from warp_tumbler.errors import UserError  # noqa: E402
from warp_tumbler.viz import paths  # noqa: E402
from warp_tumbler.viz.colors import VIRIDIS_STOPS  # noqa: E402
from warp_tumbler.viz.rerun_logger import (LoggedScene, RunLogger, SliceGrid, open_recording,  # noqa: E402
                                           viewer_listening)
from warp_tumbler.viz.target import RerunTarget  # noqa: E402

DRY_ENTITIES = {paths.WORLD, paths.SPHERES, paths.DRUM_OUTLINE, paths.DRUM_MARK, paths.SPHERE_SCALE_BAR, paths.SPHERE_SCALE_LABELS,
                paths.BED_ANGLE, f"{paths.KINETIC_ENERGY}/translational", f"{paths.KINETIC_ENERGY}/rotational",
                f"{paths.KINETIC_ENERGY}/total", paths.CONTACTS, paths.MAX_OVERLAP, paths.STEP_SIZE, paths.SIM_RATE}


class Recording:
    """An .rrd file's recording store, by entity: static rows and temporal rows ordered by sim_time."""

    def __init__(self, path):
        self.reader = RrdReader(path)
        self.chunks = {}
        for chunk in self.reader.store().stream().to_chunks():
            self.chunks.setdefault(chunk.entity_path, []).append(chunk)

    @property
    def entities(self) -> set:
        return {e for e in self.chunks if not e.startswith("/__")}

    def timelines(self) -> set:
        return {t for chunks in self.chunks.values() for c in chunks for t in c.timeline_names}

    def temporal(self, entity: str, column: str) -> tuple[np.ndarray, list]:
        """(sim_time [s] of each row, the column's value of each row), in time order."""
        times, values = [], []
        for chunk in self.chunks[entity]:
            if chunk.is_static:
                continue
            batch = chunk.to_record_batch()
            if column not in batch.schema.names:
                continue
            times += list(batch.column("sim_time").cast(pa.int64()).to_numpy() * 1e-9)
            values += batch.column(column).to_pylist()
        order = np.argsort(times, kind="stable")
        return np.asarray(times)[order], [values[k] for k in order]

    def scalars(self, entity: str) -> tuple[np.ndarray, np.ndarray]:
        times, values = self.temporal(entity, "Scalars:scalars")
        return times, np.array([v[0] for v in values])

    def views(self) -> dict:
        """The blueprint's views: space origin -> class ("3D", "2D", "TimeSeries")."""
        (entry,) = self.reader.blueprints()
        found = {}
        for chunk in self.reader.store(store=entry).stream().to_chunks():
            batch = chunk.to_record_batch()
            if "ViewBlueprint:class_identifier" in batch.schema.names:
                kind = batch.column("ViewBlueprint:class_identifier").to_pylist()[0][0]
                origin = batch.column("ViewBlueprint:space_origin").to_pylist()[0][0]
                found[origin] = kind
        return found


def check_spheres(recording: Recording, run_path, snapshot_indices):
    """The logged point clouds are the run file's snapshots: same times, count, radii and centres."""
    with h5py.File(run_path, "r") as f:
        time = f["snapshots/time"][:]
        position = f["snapshots/position"][:]
        radius = f["particles/radius"][:]
    times, clouds = recording.temporal(paths.SPHERES, "Points3D:positions")
    _, radii = recording.temporal(paths.SPHERES, "Points3D:radii")
    _, colors = recording.temporal(paths.SPHERES, "Points3D:colors")
    # Rerun keeps time in whole nanoseconds
    np.testing.assert_allclose(times, time[snapshot_indices], atol=1e-9)
    for k, cloud, cloud_radii, cloud_colors in zip(snapshot_indices, clouds, radii, colors):
        assert len(cloud) == len(cloud_radii) == len(cloud_colors) == radius.shape[0]
        np.testing.assert_array_equal(np.array(cloud, dtype=np.float32), position[k])
        np.testing.assert_array_equal(np.array(cloud_radii, dtype=np.float32), radius.astype(np.float32))


@pytest.fixture(scope="module")
def run_file(tmp_path_factory, device):
    out = tmp_path_factory.mktemp("viz") / "tiny.h5"
    assert main(["simulate", "test_tiny", "--device", device, "--out", str(out), "--duration", "0.08", "--quiet"]) == 0
    return out


def test_simulate_streams_every_kth_snapshot(tmp_path, device, capsys):
    """`simulate --rerun save FILE.rrd --log-every 2`: snapshots 0, 2, 4 of 5, with the dry entities only,
    simulated time as the only timeline, and the default layout (no slice view for a dry run)."""
    out, rrd = tmp_path / "live.h5", tmp_path / "live.rrd"
    assert main(["simulate", "test_tiny", "--device", device, "--out", str(out), "--duration", "0.08",
                 "--rerun", "save", str(rrd), "--log-every", "2"]) == 0
    assert "Rerun: 3 snapshots logged in" in capsys.readouterr().err
    recording = Recording(rrd)
    assert recording.entities == DRY_ENTITIES
    assert recording.timelines() == {"sim_time"}
    check_spheres(recording, out, [0, 2, 4])
    with h5py.File(out, "r") as f:
        contacts = f["snapshots/contact_count"][::2]
        dem_dt = f["scene"].attrs["dem_dt"]
    np.testing.assert_array_equal(recording.scalars(paths.CONTACTS)[1], contacts)
    np.testing.assert_allclose(recording.scalars(paths.STEP_SIZE)[1], dem_dt, rtol=1e-12)
    assert recording.views() == {paths.WORLD: "3D", paths.BED_ANGLE: "TimeSeries",
                                 paths.KINETIC_ENERGY: "TimeSeries", paths.CONTACTS: "TimeSeries",
                                 paths.MAX_OVERLAP: "TimeSeries", paths.STEP_SIZE: "TimeSeries",
                                 paths.SIM_RATE: "TimeSeries"}


def test_view_replays_the_run_file(run_file, tmp_path):
    """`view RUN.h5 --rerun save`: every snapshot; kinetic energy as computed here from the file, and the
    bed angle exactly the analysis's (`warp-tumbler analyze` and the live plot agree)."""
    rrd = tmp_path / "replay.rrd"
    assert main(["view", str(run_file), "--rerun", "save", str(rrd)]) == 0
    recording = Recording(rrd)
    assert recording.entities == DRY_ENTITIES
    check_spheres(recording, run_file, list(range(5)))
    with h5py.File(run_file, "r") as f:
        velocity = f["snapshots/velocity"][:].astype(np.float64)
        mass = f["particles/mass"][:]
    expected = 0.5 * np.sum(mass * np.sum(velocity**2, axis=2), axis=1)
    np.testing.assert_allclose(recording.scalars(f"{paths.KINETIC_ENERGY}/translational")[1], expected, rtol=1e-12)
    run = read_run(run_file)
    analysis = analyze_snapshots(run.time, run.position, run.velocity, run.radius, drum_radius=run.drum_radius,
                                 drum_width=run.drum_width, angular_velocity=run.angular_velocity, gravity=run.gravity)
    times, angles = recording.scalars(paths.BED_ANGLE)
    np.testing.assert_allclose(times, run.time, atol=1e-9)
    # 1e-3°: both refine until the tilt correction is < 1e-5 rad, from slightly different starts
    np.testing.assert_allclose(angles, np.degrees(analysis.surface.angle), atol=1e-3)


# -- the liquid mid-plane, from a synthetic field --------------------------------------------------

NY, NX, H = 24, 30, 0.002
ORIGIN = (-0.02, -0.03, 0.01)  # the drum axis (x = y = 0) falls on entry [j, i] = [15, 10]
OMEGA = 3.0  # [rad/s]


def liquid_scene() -> LoggedScene:
    count = 4
    return LoggedScene(name="synthetic", particle_radius=np.full(count, 0.003), particle_mass=np.ones(count),
                       particle_inertia=np.ones(count), drum_radius=0.04, drum_width=0.02, angular_velocity=OMEGA,
                       gravity=(0.0, -9.81, 0.0), dem_dt=1e-5, liquid_slice=SliceGrid(origin=ORIGIN, spacing=H))


def rigid_rotation_midplane() -> np.ndarray:
    """(ny, nx, 3): u = Ω ẑ × r about the drum axis, on the slice's cell centres."""
    j, i = np.meshgrid(np.arange(NY), np.arange(NX), indexing="ij")
    x, y = ORIGIN[0] + H * i, ORIGIN[1] + H * j
    return np.stack([-OMEGA * y, OMEGA * x, np.zeros_like(x)], axis=-1)


def log_synthetic(tmp_path, snapshots) -> Recording:
    rec = rr.RecordingStream("warp-tumbler-test")
    memory = rec.memory_recording()
    logger = RunLogger(rec, liquid_scene())
    for snapshot in snapshots:
        logger.log_snapshot(snapshot)
    rec.flush()
    path = tmp_path / "memory.rrd"
    path.write_bytes(memory.drain_as_bytes())
    return Recording(path)


def synthetic_snapshot(time, **extra) -> dict:
    rng = np.random.default_rng(1)
    return {"time": time, "position": rng.uniform(-0.01, 0.01, (4, 3)), "velocity": rng.normal(size=(4, 3)),
            "angular_velocity": np.zeros((4, 3)), **extra}


def test_liquid_midplane_image_arrows_and_pressure_series(tmp_path):
    """A rigidly rotating liquid: the image is ny × nx with the still point (the axis) drawn at row
    ny-1-15 (so +y is up), column 10; every arrow points along (u_x, −u_y) at its own cell (image y runs
    down); the optional pressure series are logged as given."""
    recording = log_synthetic(tmp_path, [
        synthetic_snapshot(0.1, liquid_velocity_midplane=rigid_rotation_midplane(), pressure_iterations=12,
                           pressure_residual=3e-7)])
    assert {paths.LIQUID_SPEED, paths.LIQUID_ARROWS, paths.MIDPLANE_DRUM, paths.LIQUID_SCALE_BAR,
            paths.LIQUID_SCALE_LABELS, paths.PRESSURE_ITERATIONS, paths.PRESSURE_RESIDUAL} <= recording.entities

    _, formats = recording.temporal(paths.LIQUID_SPEED, "Image:format")
    _, buffers = recording.temporal(paths.LIQUID_SPEED, "Image:buffer")
    assert (formats[0][0]["width"], formats[0][0]["height"]) == (NX, NY)
    image = np.array(buffers[0][0], dtype=np.uint8).reshape(NY, NX, 3).astype(np.float64)
    darkest = np.unravel_index(np.argmin(np.sum((image - VIRIDIS_STOPS[0]) ** 2, axis=2)), (NY, NX))
    assert darkest == (NY - 1 - 15, 10)

    _, origins = recording.temporal(paths.LIQUID_ARROWS, "Arrows2D:origins")
    _, vectors = recording.temporal(paths.LIQUID_ARROWS, "Arrows2D:vectors")
    origins, vectors = np.array(origins[0]), np.array(vectors[0])
    stride = math.ceil(max(NX, NY) / 20)
    assert origins.shape == (len(range(stride // 2, NY, stride)) * len(range(stride // 2, NX, stride)), 2)
    x = ORIGIN[0] + H * (origins[:, 0] - 0.5)  # pixel centre -> the cell's position
    y = ORIGIN[1] + H * (NY - 0.5 - origins[:, 1])
    expected = np.column_stack([-OMEGA * y, -OMEGA * x])  # (u_x, -u_y)
    moving = np.hypot(x, y) > 0.5 * H
    unit = lambda v: v / np.linalg.norm(v, axis=1, keepdims=True)  # noqa: E731
    np.testing.assert_allclose(unit(vectors[moving]), unit(expected[moving]), atol=1e-5)

    times, iterations = recording.scalars(paths.PRESSURE_ITERATIONS)
    assert times.tolist() == [pytest.approx(0.1, abs=1e-9)] and iterations.tolist() == [12.0]
    assert recording.scalars(paths.PRESSURE_RESIDUAL)[1].tolist() == [pytest.approx(3e-7, rel=1e-12)]
    views = recording.views()
    assert views[paths.MIDPLANE] == "2D" and views[paths.PRESSURE_ITERATIONS] == "TimeSeries"


def test_liquid_colour_scale_follows_the_field(tmp_path):
    """The scale label states the top speed in use: the 99th percentile of |u| of the first field, then
    widened (never narrowed) by a faster one."""
    field = rigid_rotation_midplane()
    recording = log_synthetic(tmp_path, [synthetic_snapshot(0.0, liquid_velocity_midplane=field),
                                         synthetic_snapshot(0.1, liquid_velocity_midplane=0.5 * field),
                                         synthetic_snapshot(0.2, liquid_velocity_midplane=2.0 * field)])
    _, labels = recording.temporal(paths.LIQUID_SCALE_LABELS, "Points2D:labels")
    top = np.percentile(np.linalg.norm(field, axis=2), 99.0)
    assert labels[-1][0].startswith(f"{2.0 * top:.3g} m/s")
    assert all(label[1] == "0 m/s" for label in labels)
    assert [float(label[0].split()[0]) for label in labels] == sorted(float(label[0].split()[0]) for label in labels)


def test_view_replays_a_liquid_run_file(run_file, tmp_path):
    """A run file with the liquid datasets of docs/VIEWER.md (added here to a dry run): `view` logs the
    slice at every snapshot time and the pressure series as stored, and lays out the slice view."""
    liquid_run = tmp_path / "liquid.h5"
    shutil.copy(run_file, liquid_run)
    with h5py.File(liquid_run, "a") as f:
        count = f["snapshots/time"].shape[0]
        field = f.create_dataset("snapshots/liquid_velocity_midplane",
                                 data=np.repeat(rigid_rotation_midplane()[None], count, axis=0).astype("f4"))
        field.attrs["origin"] = np.array(ORIGIN)
        field.attrs["spacing"] = H
        f["snapshots/pressure_iterations"] = np.arange(count, dtype="i4") + 7
        f["snapshots/pressure_residual"] = np.full(count, 1e-6, dtype="f4")
        time = f["snapshots/time"][:]
    rrd = tmp_path / "liquid.rrd"
    assert main(["view", str(liquid_run), "--rerun", "save", str(rrd)]) == 0
    recording = Recording(rrd)
    times, formats = recording.temporal(paths.LIQUID_SPEED, "Image:format")
    np.testing.assert_allclose(times, time, atol=1e-9)
    assert all((f[0]["width"], f[0]["height"]) == (NX, NY) for f in formats)
    np.testing.assert_array_equal(recording.scalars(paths.PRESSURE_ITERATIONS)[1], np.arange(count) + 7)
    assert recording.views()[paths.MIDPLANE] == "2D"


def test_liquid_midplane_shape_and_placement_are_checked(tmp_path):
    logger = RunLogger(rr.RecordingStream("warp-tumbler-test"), liquid_scene())
    with pytest.raises(ValueError, match=r"want \(ny, nx, 3\)"):
        logger.log_liquid_midplane(np.zeros((NX, NY, 2)), time=0.0)
    dry = LoggedScene(**{**liquid_scene().__dict__, "liquid_slice": None})
    with pytest.raises(ValueError, match="liquid_slice"):
        RunLogger(rr.RecordingStream("warp-tumbler-test"), dry).log_liquid_midplane(rigid_rotation_midplane(), time=0.0)


# -- sinks -----------------------------------------------------------------------------------------


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_viewer_listening_sees_a_listening_port():
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen()
        assert viewer_listening(f"rerun+http://127.0.0.1:{server.getsockname()[1]}/proxy")
    assert not viewer_listening(f"rerun+http://127.0.0.1:{free_port()}/proxy", timeout=0.5)


def test_connect_without_a_viewer_is_refused_before_the_run(tmp_path, device, capsys):
    out = tmp_path / "never.h5"
    url = f"rerun+http://127.0.0.1:{free_port()}/proxy"
    assert main(["simulate", "test_tiny", "--device", device, "--out", str(out), "--rerun", f"connect={url}"]) == 2
    assert f"no Rerun viewer is listening at {url}" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the display check is for Linux")
def test_spawn_without_a_display_is_refused(monkeypatch):
    for name in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setattr("warp_tumbler.viz.rerun_logger.viewer_listening", lambda url, timeout=1.0: False)
    with pytest.raises(UserError, match="no display.*--rerun save FILE.rrd"):
        open_recording(RerunTarget(mode="spawn"), recording_name="x")


def test_simulate_streams_a_real_liquid_run(tmp_path, device):
    """`simulate test_liquid_tiny --rerun save`: the mid-plane image (one pixel per liquid cell) and
    the pressure series are logged at every snapshot, equal to what the run file holds."""
    out, rrd = tmp_path / "liquid.h5", tmp_path / "liquid.rrd"
    assert main(["simulate", "test_liquid_tiny", "--device", device, "--out", str(out), "--quiet",
                 "--rerun", "save", str(rrd)]) == 0
    with h5py.File(out, "r") as f:
        time = f["snapshots/time"][:]
        _, ny, nx, _ = f["snapshots/liquid_velocity_midplane"].shape
        iterations = f["snapshots/pressure_iterations"][:]
    recording = Recording(rrd)
    times, formats = recording.temporal(paths.LIQUID_SPEED, "Image:format")
    np.testing.assert_allclose(times, time, atol=1e-9)
    assert all((f[0]["width"], f[0]["height"]) == (nx, ny) for f in formats)
    np.testing.assert_array_equal(recording.scalars(paths.PRESSURE_ITERATIONS)[1], iterations)
    assert recording.views()[paths.MIDPLANE] == "2D"


def test_view_replays_one_member_of_an_ensemble(run_file, tmp_path, device, capsys):
    """`view ENSEMBLE.h5 --member 0`: member 0 of a two-member test_tiny ensemble is the fixture's run
    (seed 7, bit for bit on the CPU), so its replay logs the fixture's spheres, centres and radii;
    without --member the ensemble is refused, naming its size."""
    if device != "cpu":
        pytest.skip("member 0 is the drum alone bit for bit on the CPU")
    ensemble, rrd = tmp_path / "ensemble.h5", tmp_path / "member.rrd"
    assert main(["simulate", "test_tiny", "--device", device, "--out", str(ensemble), "--duration", "0.08",
                 "--members", "2", "--quiet"]) == 0
    assert main(["view", str(ensemble), "--member", "0", "--rerun", "save", str(rrd)]) == 0
    recording = Recording(rrd)
    assert recording.entities == DRY_ENTITIES
    check_spheres(recording, run_file, list(range(5)))
    capsys.readouterr()
    assert main(["view", str(ensemble), "--rerun", "save", str(tmp_path / "all.rrd")]) == 2
    assert "an ensemble of 2 drums; name one with --member K" in capsys.readouterr().err
