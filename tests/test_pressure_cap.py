"""Pressure solves that stop at the iteration cap ([liquid] pressure_max_iterations) are counted in
the run file and said or stop the run ([liquid] pressure_unconverged); Crank-Nicolson viscous
solves stopped at [liquid] viscous_max_sweeps are counted and said. CPU device, test_liquid_tiny."""

import h5py

from warp_tumbler.cli import main
from warp_tumbler.config import builtin_scene_path


def tiny(tmp_path, capsys, device, on_unconverged="warn"):
    """test_liquid_tiny with one CG iteration per solve and a tolerance no single iteration reaches."""
    text = builtin_scene_path("test_liquid_tiny").read_text()
    text = text.replace("time_step = 1.0e-3", "time_step = 1.0e-3\npressure_max_iterations = 1\n"
                        f"pressure_tolerance = 1.0e-9\npressure_unconverged = \"{on_unconverged}\"")
    text = text.replace("duration = 0.04", "duration = 0.02")
    scene = tmp_path / "capped.toml"
    scene.write_text(text)
    out = tmp_path / "capped.h5"
    code = main(["simulate", str(scene), "--device", device, "--out", str(out), "--quiet"])
    return code, out, capsys.readouterr().err


def test_capped_solves_are_counted_and_said(tmp_path, capsys, device):
    """One CG iteration cannot reach 1e-9: every solve stops at the cap. The run finishes, the file
    counts the capped solves per snapshot (non-decreasing, at least the fluid steps since the
    liquid started: two per block), and stderr names the cap."""
    code, out, err = tiny(tmp_path, capsys, device)
    assert code == 0
    assert "pressure solve(s) stopped at [liquid] pressure_max_iterations = 1" in err
    with h5py.File(out, "r") as f:
        counts = f["snapshots/pressure_unconverged_solves"][:]
        assert (counts[1:] >= counts[:-1]).all() and counts[-1] > 0


def test_capped_solves_stop_the_run_when_the_scene_says_so(tmp_path, capsys, device):
    """With pressure_unconverged = "stop" the same run stops at the first snapshot that finds one
    (exit 1), naming the key, and its file is kept."""
    code, out, err = tiny(tmp_path, capsys, device, "stop")
    assert code == 1
    assert "pressure_unconverged" in err and "pressure_max_iterations" in err
    assert out.exists()


def test_capped_viscous_solves_are_counted_and_said(tmp_path, capsys, device):
    """RK3 with Crank-Nicolson viscosity and one Jacobi sweep allowed: every solve (three per fluid
    step) stops at the cap. The run finishes; the file keeps the sweeps of the last solve and the
    sticky count of capped solves per snapshot; stderr names the key."""
    text = builtin_scene_path("test_liquid_tiny").read_text()
    text = text.replace("[liquid]", "[liquid]\ntime_scheme = \"rk3\"\nviscosity_scheme = \"crank_nicolson\"\n"
                        "viscous_max_sweeps = 1", 1).replace("duration = 0.04", "duration = 0.02")
    scene = tmp_path / "capped_viscous.toml"
    scene.write_text(text)
    out = tmp_path / "capped_viscous.h5"
    assert main(["simulate", str(scene), "--device", device, "--out", str(out), "--quiet"]) == 0
    assert "viscous solve(s) stopped at [liquid] viscous_max_sweeps = 1" in capsys.readouterr().err
    with h5py.File(out, "r") as f:
        counts = f["snapshots/viscous_capped_solves"][:]
        assert (counts[1:] >= counts[:-1]).all() and counts[-1] > 0
        assert f["snapshots/viscous_sweeps"][-1] == 1
