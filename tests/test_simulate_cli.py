"""`warp-tumbler simulate` end to end on the tiny scene: the HDF5 file of docs/FORMAT.md, the
progress output, and clear refusals that write nothing."""

import os
import subprocess
import sys

import h5py
import numpy as np
import pytest

from warp_tumbler.cli import main
from warp_tumbler.config import builtin_scene_path


def test_simulate_writes_the_run_file(tmp_path, capsys, device):
    out = tmp_path / "tiny.h5"
    assert main(["simulate", "test_tiny", "--device", device, "--out", str(out), "--duration", "0.1"]) == 0
    err = capsys.readouterr().err
    assert "sim-s/s" in err and "ETA" in err and "snapshots in" in err
    with h5py.File(out, "r") as f:
        assert f.attrs["format"] == "warp-tumbler-run" and f.attrs["status"] == "complete"
        for key in ("package_version", "warp_version", "device", "created", "command"):
            assert f.attrs[key]
        assert f.attrs["wall_time"] > 0.0 and f.attrs["substeps"] > 0
        assert f["scene"].attrs["toml"] == builtin_scene_path("test_tiny").read_text()
        assert f["scene"].attrs["drum_radius"] == pytest.approx(0.03)
        n = f["particles"].attrs["count"]
        assert f["particles/radius"].shape == (n,)
        s = f["snapshots"]
        t = s["time"][:]
        np.testing.assert_allclose(t, 0.02 * np.arange(6), atol=1e-9)
        for name in ("position", "velocity", "angular_velocity"):
            assert s[name].shape == (6, n, 3) and np.isfinite(s[name][:]).all()
        assert s["drum_angle"][-1] > 0.0 and s["contact_count"][0] > 0
        assert bool(f["fill"].attrs["settled"])
        assert (np.diff(s["wall_time"][:]) > 0).all()


def run_cli(*args, env=None):
    return subprocess.run([sys.executable, "-m", "warp_tumbler.cli", *args], capture_output=True, text=True,
                          env={**os.environ, **(env or {})}, timeout=300)


def test_bad_input_is_refused_without_traceback_or_output(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(builtin_scene_path("test_tiny").read_text().replace("density = 2490.0", "density = -1.0"))
    out = tmp_path / "never.h5"
    r = run_cli("simulate", str(bad), "--out", str(out))
    assert r.returncode == 2
    assert "[particles] density = -1.0: must be > 0.0 kg/m^3" in r.stderr
    assert "Traceback" not in r.stderr and not out.exists()

    r = run_cli("simulate", "test_tiny", "--device", "cuda:7", "--out", str(out))
    assert r.returncode == 2 and "--device cuda:7" in r.stderr and not out.exists()


def test_existing_output_is_never_overwritten(tmp_path, device):
    out = tmp_path / "keep.h5"
    out.write_bytes(b"precious")
    assert main(["simulate", "test_tiny", "--device", device, "--out", str(out), "--quiet"]) == 2
    assert out.read_bytes() == b"precious"


def test_default_output_names_are_fresh(tmp_path, monkeypatch, device):
    monkeypatch.setenv("WARP_TUMBLER_RUNS", str(tmp_path))
    for _ in range(2):
        assert main(["simulate", "test_tiny", "--device", device, "--duration", "0.02", "--quiet"]) == 0
    # each run file gets its XDMF (docs/VIEWER.md) under the same fresh name
    assert sorted(p.name for p in tmp_path.iterdir()) == ["test_tiny-1.h5", "test_tiny-1.xdmf", "test_tiny.h5",
                                                          "test_tiny.xdmf"]
