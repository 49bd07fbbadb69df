"""The viewer's parts that need no rerun-sdk (always run): the --rerun option, the colour map, the
monitors, and what happens when rerun is not installed or not asked for."""

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from warp_tumbler.analysis import synthetic
from warp_tumbler.cli import main
from warp_tumbler.errors import UserError
from warp_tumbler.viz.colors import VIRIDIS_STOPS, SpeedScale, speed_colors, viridis
from warp_tumbler.viz.monitors import BedAngleMonitor, kinetic_energy
from warp_tumbler.viz.target import RerunTarget, parse_rerun_target

R, W, D = 0.0897, 0.0456, 0.0125


# -- the --rerun option ----------------------------------------------------------------------------


@pytest.mark.parametrize("values, expected", [
    (["spawn"], RerunTarget(mode="spawn")),
    (["connect"], RerunTarget(mode="connect")),
    (["connect=rerun+http://10.1.2.3:9877/proxy"], RerunTarget(mode="connect", url="rerun+http://10.1.2.3:9877/proxy")),
    (["connect", "rerun://host:9876/proxy"], RerunTarget(mode="connect", url="rerun://host:9876/proxy")),
    (["save", "out/run.rrd"], RerunTarget(mode="save", path=Path("out/run.rrd"))),
    (["save=run.rrd"], RerunTarget(mode="save", path=Path("run.rrd"))),
])
def test_rerun_option_forms(values, expected):
    assert parse_rerun_target(values) == expected


@pytest.mark.parametrize("values, message", [
    (["show"], "unknown mode"),
    (["spawn", "test_tiny"], "give the scene or run file before --rerun"),  # argparse's nargs='+' swallowed the scene
    (["save"], "name the recording file"),
    (["save", "test_tiny"], "must end in .rrd"),
    (["save", "a.rrd", "b.rrd"], "unexpected"),
    (["connect=127.0.0.1:9876"], "must start with one of"),
])
def test_rerun_option_mistakes_are_named(values, message):
    with pytest.raises(UserError, match=message):
        parse_rerun_target(values)


def test_log_every_needs_rerun_and_a_positive_count(tmp_path, capsys):
    out = tmp_path / "never.h5"
    assert main(["simulate", "test_tiny", "--out", str(out), "--log-every", "2"]) == 2
    assert "--log-every applies to the Rerun stream" in capsys.readouterr().err
    assert main(["simulate", "test_tiny", "--out", str(out), "--rerun", "save", str(tmp_path / "a.rrd"),
                 "--log-every", "0"]) == 2
    assert "--log-every 0: must be >= 1" in capsys.readouterr().err
    assert not out.exists()


def test_existing_recording_is_not_replaced(tmp_path, capsys):
    recording = tmp_path / "keep.rrd"
    recording.write_bytes(b"precious")
    out = tmp_path / "never.h5"
    assert main(["simulate", "test_tiny", "--out", str(out), "--rerun", "save", str(recording)]) == 2
    assert "pass --overwrite" in capsys.readouterr().err
    assert recording.read_bytes() == b"precious" and not out.exists()


# -- without rerun ---------------------------------------------------------------------------------


@pytest.fixture
def rerun_missing(monkeypatch):
    """Make `import rerun` fail as it does where rerun-sdk is not installed."""
    monkeypatch.setitem(sys.modules, "rerun", None)
    for name in list(sys.modules):
        if name.startswith("warp_tumbler.viz.rerun_logger") or name.startswith("warp_tumbler.viz.blueprint"):
            monkeypatch.delitem(sys.modules, name)


def test_asking_for_the_viewer_without_rerun_says_how_to_install(tmp_path, capsys, rerun_missing):
    out = tmp_path / "never.h5"
    assert main(["simulate", "test_tiny", "--out", str(out), "--rerun", "spawn"]) == 2
    err = capsys.readouterr().err
    assert "pip install -e '.[viz]'" in err and "Traceback" not in err
    assert not out.exists()
    assert main(["view", str(tmp_path / "any.h5"), "--rerun", "save", str(tmp_path / "a.rrd")]) == 2
    assert "pip install -e '.[viz]'" in capsys.readouterr().err


def test_simulate_without_the_viewer_never_imports_rerun(tmp_path):
    """`import warp_tumbler` and a plain simulate leave rerun unimported (it costs ~0.5 s and may be absent)."""
    out = tmp_path / "plain.h5"
    code = ("import sys\n"
            "import warp_tumbler, warp_tumbler.viz, warp_tumbler.viz.target, warp_tumbler.xdmf\n"
            "from warp_tumbler.cli import main\n"
            f"assert main(['simulate', 'test_tiny', '--device', 'cpu', '--out', {str(out)!r}, '--duration', '0.02', "
            "'--quiet']) == 0\n"
            "print(sorted(m for m in sys.modules if m == 'rerun' or m.startswith('rerun.')))\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[]"
    assert out.with_suffix(".xdmf").is_file()


# -- colours ---------------------------------------------------------------------------------------


def test_viridis_ends_and_order():
    """0 and 1 map to viridis' end colours; lightness rises monotonically (the map's point)."""
    np.testing.assert_array_equal(viridis(np.array([0.0, 1.0])), VIRIDIS_STOPS[[0, -1]].astype(np.uint8))
    rgb = viridis(np.linspace(0.0, 1.0, 200)).astype(np.float64)
    luma = rgb @ [0.2126, 0.7152, 0.0722]
    assert np.all(np.diff(luma) >= -0.5)  # -0.5: rounding to whole sRGB steps
    np.testing.assert_array_equal(speed_colors(np.array([-1.0, np.nan, 5.0]), 2.0),
                                  VIRIDIS_STOPS[[0, 0, -1]].astype(np.uint8))


def test_viridis_matches_matplotlib():
    """Within 6/255 per channel of matplotlib's 256-entry table (17 stops, linear between them)."""
    matplotlib = pytest.importorskip("matplotlib")
    t = np.linspace(0.0, 1.0, 1001)
    reference = matplotlib.colormaps["viridis"](t)[:, :3] * 255.0
    assert np.abs(viridis(t).astype(np.float64) - reference).max() <= 6.0


def test_speed_scale_widens_robustly_and_never_shrinks():
    scale = SpeedScale()
    speeds = np.full(1000, 0.1)
    speeds[0] = 50.0  # one sphere flung out does not set the scale
    assert scale.update(speeds) and scale.value == pytest.approx(0.1)
    assert not scale.update(np.full(1000, 0.05)) and scale.value == pytest.approx(0.1)
    assert scale.update(np.full(1000, 0.3)) and scale.value == pytest.approx(0.3)
    fixed = SpeedScale(2.0)
    assert not fixed.update(np.full(10, 9.0)) and fixed.value == 2.0
    with pytest.raises(ValueError):
        SpeedScale(0.0)


# -- monitors --------------------------------------------------------------------------------------


def test_kinetic_energy_of_two_spheres():
    """By hand: ½·2·(3² + 4²) + ½·1·1² = 25.5 J translational, ½·0.5·2² + ½·0.25·(1² + 2²) J rotational."""
    energy = kinetic_energy(velocity=np.array([[3.0, 4.0, 0.0], [0.0, 0.0, 1.0]]),
                            angular_velocity=np.array([[0.0, 0.0, 2.0], [1.0, 2.0, 0.0]]),
                            mass=np.array([2.0, 1.0]), inertia=np.array([0.5, 0.25]))
    assert energy.translational == pytest.approx(25.5, rel=1e-15)
    assert energy.rotational == pytest.approx(1.0 + 0.625, rel=1e-15)
    assert energy.total == pytest.approx(27.125, rel=1e-15)


@pytest.mark.parametrize("rpm", [5.0, -2.0])
def test_bed_angle_monitor_recovers_a_planar_bed(rpm):
    """A crystal-faced bed at 25°, lifted on the side the wall carries up (+x for Ω > 0, −x for Ω < 0):
    +25° either way, to the analysis' own 0.5° (the face's 0.05 d jitter)."""
    rng = np.random.default_rng(4)
    bed = synthetic.crystal_bed(drum_radius=R, drum_width=W, diameter=D, bed_angle=math.radians(25.0), rng=rng)
    if rpm < 0:
        bed[:, 0] *= -1.0
    monitor = BedAngleMonitor(radius=np.full(bed.shape[0], 0.5 * D), drum_radius=R, drum_width=W,
                              angular_velocity=rpm * 2.0 * math.pi / 60.0, gravity=(0.0, -9.81, 0.0))
    assert math.degrees(monitor.bed_angle(bed)) == pytest.approx(25.0, abs=0.5)
    assert monitor.last_angle == pytest.approx(math.radians(25.0), abs=0.01)
