"""[fill] from_file: a scene's spheres start from a CSV or from a snapshot of another run file, and
what cannot be a start is refused with the key named. Start positions are compared exactly: the
file's centres are the state's, and a snapshot stores them as float32."""

import re
from pathlib import Path

import h5py
import numpy as np
import pytest

from warp_tumbler.cli import main
from warp_tumbler.config import ConfigError, builtin_scene_path, load_config
from warp_tumbler.fill import lattice_fill
from warp_tumbler.simulation import Simulation

COUNT, DIAMETER = 40, 0.006  # configs/test_tiny.toml


def tiny_scene(folder: Path, fill_lines: str, name="start") -> Path:
    """test_tiny without settling (t = 0 is the start itself), 0.04 s, with extra [fill] lines."""
    text = builtin_scene_path("test_tiny").read_text()
    text = text.replace("[fill]\n", f"[fill]\nsettle = false\n{fill_lines}\n", 1).replace("duration = 0.2",
                                                                                          "duration = 0.04")
    path = folder / f"{name}.toml"
    path.write_text(text)
    return path


def start_centres() -> np.ndarray:
    return lattice_fill(count=COUNT, diameter=DIAMETER, drum_radius=0.03, drum_width=0.02, lattice_spacing=1.05,
                        jitter=0.02, seed=3)


def write_csv(path, position, velocity=None, header=None):
    columns = position if velocity is None else np.hstack([position, velocity])
    header = header or ("x,y,z" if velocity is None else "x,y,z,vx,vy,vz")
    path.write_text(header + "\n" + "".join(",".join(repr(float(v)) for v in row) + "\n" for row in columns))


@pytest.fixture(scope="module")
def csv_run(tmp_path_factory):
    """A run started from a CSV given relative to its scene's folder (the command runs elsewhere)."""
    folder = tmp_path_factory.mktemp("csv_start")
    (folder / "starts").mkdir()
    position = start_centres()
    velocity = np.random.default_rng(1).uniform(-0.05, 0.05, (COUNT, 3))
    write_csv(folder / "starts" / "beads.csv", position, velocity)
    scene = tiny_scene(folder, 'from_file = "starts/beads.csv"')
    out = folder / "csv.h5"
    elsewhere = tmp_path_factory.mktemp("elsewhere")
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(elsewhere)
        assert main(["simulate", str(scene), "--device", "cpu", "--out", str(out), "--quiet"]) == 0
    return out, position, velocity, folder


def test_csv_start_is_the_first_snapshot(csv_run):
    out, position, velocity, folder = csv_run
    with h5py.File(out, "r") as f:
        assert f["snapshots/time"][0] == 0.0
        np.testing.assert_array_equal(f["snapshots/position"][0], position.astype(np.float32))
        np.testing.assert_array_equal(f["snapshots/velocity"][0], velocity.astype(np.float32))
        assert f["scene"].attrs["start_from"] == str((folder / "starts" / "beads.csv").resolve())
        assert "start_snapshot" not in f["scene"].attrs


def test_run_file_snapshot_start_reproduces_the_snapshot(csv_run, tmp_path, device):
    """`--start-from RUN.h5 --start-snapshot 1` over a lattice scene: snapshot 1's centres and velocities."""
    source = csv_run[0]
    out = tmp_path / "again.h5"
    assert main(["simulate", str(tiny_scene(tmp_path, "")), "--device", device, "--out", str(out), "--quiet",
                 "--start-from", str(source), "--start-snapshot", "1"]) == 0
    with h5py.File(source, "r") as a, h5py.File(out, "r") as b:
        for name in ("position", "velocity"):
            np.testing.assert_array_equal(b["snapshots"][name][0], a["snapshots"][name][1])
        scene = b["scene"].attrs
        assert scene["start_from"] == str(source) and scene["start_snapshot"] == 1
        assert scene["start_time"] == a["snapshots/time"][1]


def bad_start(folder, fill_lines, *, position=None, header=None, rows=None, text=None):
    """The ConfigError message of a scene whose start is the CSV start.csv (written from `position`)."""
    csv = folder / "start.csv"
    if text is not None:
        csv.write_text(text)
    elif position is not None:
        write_csv(csv, position, header=header)
        if rows is not None:
            csv.write_text(csv.read_text() + rows)
    with pytest.raises(ConfigError) as error:
        Simulation(load_config(tiny_scene(folder, fill_lines)), device="cpu")
    return str(error.value)


def moved(i, to):
    x = start_centres()
    x[i] = to
    return x


@pytest.mark.parametrize("case, fill_lines, kwargs, expect", [
    ("missing", 'from_file = "nowhere.csv"', {}, r"\[fill\] from_file = '.*nowhere.csv': no such file"),
    ("header", 'from_file = "start.csv"', dict(position=start_centres(), header="x,y,z,vx"),
     r"\[fill\] from_file = .*header line is 'x,y,z,vx'"),
    ("columns", 'from_file = "start.csv"', dict(position=start_centres(), rows="0.0,0.0,0.01,1.0\n"),
     r"\[fill\] from_file = .*row 41 has 4 columns"),
    ("count", 'from_file = "start.csv"', dict(position=start_centres()[:39]),
     r"\[fill\] from_file = .*holds 39 spheres, \[particles\] count = 40"),
    ("nan", 'from_file = "start.csv"', dict(position=moved(5, np.nan)),
     r"\[fill\] from_file = .*sphere 5 has a centre that is not finite"),
    ("outside", 'from_file = "start.csv"', dict(position=moved(0, (0.0, 0.0, 0.025))),
     r"\[fill\] from_file = .*sphere 0 .* outside the drum"),
    # 0.2 d deep: twice the allowed d/10 (simulation.FILE_START_OVERLAP)
    ("overlap", 'from_file = "start.csv"', dict(position=moved(1, start_centres()[0] + (0.8 * DIAMETER, 0, 0))),
     r"\[fill\] from_file = .*overlap by .* more than 0.1 d"),
    ("wall", 'from_file = "start.csv"', dict(position=moved(0, (0.0, 0.0, 0.0015))),
     r"\[fill\] from_file = .*sphere 0 .* overlaps the drum's wall"),
    ("snapshot of a CSV", 'from_file = "start.csv"\nfrom_snapshot = 0', dict(position=start_centres()),
     r"\[fill\] from_snapshot = 0: only for a run file"),
])
def test_bad_start_names_the_key(tmp_path, case, fill_lines, kwargs, expect):
    message = bad_start(tmp_path, fill_lines, **kwargs)
    assert re.search(expect, message), message


def test_bad_run_file_start_names_the_key(csv_run, tmp_path):
    source = csv_run[0]
    message = bad_start(tmp_path, f'from_file = "{source}"\nfrom_snapshot = 9')
    assert "[fill] from_snapshot = 9: " in message and "holds 3 finished snapshots" in message, message
    not_a_run = tmp_path / "empty.h5"
    h5py.File(not_a_run, "w").close()
    message = bad_start(tmp_path, f'from_file = "{not_a_run}"')
    assert "[fill] from_file = " in message and "not a warp-tumbler run file" in message, message
    with pytest.raises(ConfigError, match=r"\[fill\] from_snapshot = 2: needs \[fill\] from_file"):
        load_config(tiny_scene(tmp_path, "from_snapshot = 2"))


def test_a_file_start_settles_when_the_scene_says_so(csv_run, tmp_path, device):
    """[fill] settle = true: the bed falls from the file's start and comes to rest before t = 0."""
    out = tmp_path / "settled.h5"
    scene = tiny_scene(tmp_path, f'from_file = "{csv_run[0]}"').read_text().replace("settle = false", "settle = true")
    (tmp_path / "settled.toml").write_text(scene)
    assert main(["simulate", str(tmp_path / "settled.toml"), "--device", device, "--out", str(out), "--quiet"]) == 0
    with h5py.File(out, "r") as f, h5py.File(csv_run[0], "r") as source:
        assert f["fill"].attrs["settle_time"] > 0.0
        assert not np.array_equal(f["snapshots/position"][0], source["snapshots/position"][-1])


def test_resume_reads_the_start_again_and_refuses_a_changed_one(tmp_path, device, capsys):
    """A resumed run rebuilds its scene, start included: the start's speeds set the runaway speed,
    so a start file that now gives another one is refused."""
    position = start_centres()
    write_csv(tmp_path / "start.csv", position, np.zeros_like(position))
    scene = tiny_scene(tmp_path, 'from_file = "start.csv"')
    scene.write_text(scene.read_text().replace("[output]", "[output]\ncheckpoint_interval = 0.02"))
    out = tmp_path / "run.h5"
    assert main(["simulate", str(scene), "--device", device, "--out", str(out), "--quiet"]) == 0
    with h5py.File(out, "a") as f:
        f.attrs["status"] = "interrupted"  # as if stopped after its last checkpoint
    assert main(["simulate", "--resume", str(out), "--device", device, "--quiet"]) == 0
    with h5py.File(out, "a") as f:
        f.attrs["status"] = "interrupted"
    write_csv(tmp_path / "start.csv", position, np.full_like(position, 0.5))
    assert main(["simulate", "--resume", str(out), "--device", device, "--quiet"]) == 2
    assert "[fill] from_file = " in capsys.readouterr().err
    # and the start cannot be given again with --resume
    assert main(["simulate", "--resume", str(out), "--start-from", str(tmp_path / "start.csv")]) == 2
    assert "--start-from cannot be given with --resume" in capsys.readouterr().err
