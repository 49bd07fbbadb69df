"""Asynchronous snapshot read-outs (Simulation.run(async_readout=True), `simulate --readout`): the
file is the very file of the synchronous read-out, the read-out holds what the device reads give,
and a slot whose flags tripped is still never written."""

import re

import h5py
import numpy as np
import pytest

from dem_helpers import simulate_with_a_kick

from warp_tumbler.cli import main
from warp_tumbler.config import builtin_scene_path, load_config
from warp_tumbler.determinism import enable_deterministic
from warp_tumbler.output import run_file_contents
from warp_tumbler.simulation import Simulation


def scene_file(tmp_path, name: str, output_lines: str, duration: float | None = None):
    text = builtin_scene_path(name).read_text().replace("[output]", f"[output]\n{output_lines}", 1)
    if duration is not None:
        text = re.sub(r"^duration = .*$", f"duration = {duration}", text, flags=re.M)
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize("scene, lines, duration", [
    # unrecorded slots, recorded ones, checkpoint slots between them (synchronous) and the last one
    ("test_tiny", "record_start = 0.04\ncheckpoint_interval = 0.06", 0.14),
    ("test_liquid_tiny", "record_start = 0.01\ncheckpoint_interval = 0.02", 0.04),
])
def test_async_and_sync_readout_write_the_same_file(tmp_path, monkeypatch, device, scene, lines, duration):
    path = scene_file(tmp_path, scene, lines, duration)
    finished_at = []  # the slot the state is at when a slot's read-out is waited for
    original = Simulation._read_slot

    def spy(self, *args, **kwargs):
        finished_at[-1].append(self.snapshot_index)
        return original(self, *args, **kwargs)

    monkeypatch.setattr(Simulation, "_read_slot", spy)
    # On CUDA the liquid's atomics (spreading, reductions) add in no fixed order, so two liquid runs
    # differ by rounding whatever the read-out (H200, 2026-12-13: a sphere's spin off by 0.26 of
    # 4.7 rad/s after 0.04 s); in Warp's deterministic mode they repeat bit for bit. The CPU and
    # the dry DEM are deterministic as they are.
    deterministic = device != "cpu" and load_config(str(path)).is_liquid
    contents = {}
    try:
        for mode in ("sync", "async"):
            finished_at.append([])
            out = tmp_path / f"{mode}.h5"
            flags = ["--deterministic"] if deterministic else []
            assert main(["simulate", str(path), "--device", device, "--out", str(out), "--quiet", "--readout", mode,
                         *flags]) == 0
            contents[mode] = run_file_contents(out)
    finally:
        enable_deterministic("off")  # process-wide: later tests run Warp's default
    plan = Simulation(load_config(str(path)), device=device).plan
    slots = list(range(plan.last_snapshot + 1))
    assert finished_at[0] == slots  # synchronous: every slot waited for before the next is launched
    # asynchronous: waited for with the next slot launched, but at checkpoint slots and the last one
    checkpoints = {k for k in slots if k == plan.last_snapshot or (k > 0 and k % plan.checkpoint_every == 0)}
    assert finished_at[1] == [k if k in checkpoints else k + 1 for k in slots]
    assert checkpoints - {plan.last_snapshot} and set(slots) - checkpoints
    (sync_data, sync_attrs), (async_data, async_attrs) = contents["sync"], contents["async"]
    assert sync_data.keys() == async_data.keys() and "snapshots/position" in sync_data
    for name in sync_data:
        assert sync_data[name] == async_data[name], name
    assert sync_attrs == async_attrs
    with h5py.File(tmp_path / "async.h5", "r") as f:
        assert len(f["snapshots/time"]) == plan.snapshot_count and f["snapshots/max_overlap"][:].max() > 0.0


def test_readout_holds_what_the_device_reads_give(device):
    """Each recorded slot's read-out against the synchronous reads of stepper and state, taken in
    the callback before the next slot is launched (overlap_writes=False); the overlap record is
    reset after its copy."""
    cfg = load_config("test_liquid_tiny", {"run.duration": 0.02})
    sim = Simulation(cfg, device=device)
    sim.settle()
    checked = []

    def on_snapshot(snapshot):
        stepper = sim.stepper
        assert snapshot["time"] == stepper.time()
        for name in ("position", "velocity", "angular_velocity"):
            assert np.array_equal(snapshot[name], getattr(sim.state, name).numpy())
        assert snapshot["contact_count"] == stepper.contact_count()
        assert not sim.state.max_overlap.numpy().any()  # the record starts again after the copy
        assert np.array_equal(snapshot["liquid_velocity_midplane"], stepper.midplane_velocity())
        stats = stepper.pressure_stats()
        assert (snapshot["pressure_iterations"], snapshot["pressure_residual"]) == (stats.iterations,
                                                                                  stats.relative_residual)
        checked.append(snapshot["time"])

    sim.run(on_snapshot=on_snapshot)
    assert len(checked) == sim.plan.snapshot_count


def test_a_tripped_slot_is_not_written_with_async_readout(tmp_path, monkeypatch, capsys, device):
    """test_tiny with [run] speed_limit = 2 m/s and no checkpoint before the end, so every slot's
    read-out is waited for after the next slot is launched: a sphere kicked right after slot 3
    (t = 0.06 s) trips slot 4's flag; the run stops there with the message of the synchronous
    read-out, naming the kicked sphere from slot 4's copies, and slot 4 is not written."""
    path = scene_file(tmp_path, "test_tiny", "")
    path.write_text(path.read_text().replace("[run]", "[run]\nspeed_limit = 2.0", 1))
    out = tmp_path / "runaway.h5"
    err = simulate_with_a_kick(monkeypatch, capsys, path, out, device, trips_at=0.08, speed_limit=2.0)
    assert "no checkpoint was written" in err
    with h5py.File(out, "r") as f:
        assert f.attrs["status"].startswith("failed: runaway: sphere")
        assert len(f["snapshots/time"]) == 4
        assert np.abs(f["snapshots/velocity"][:]).max() < 2.0  # the kick is after slot 3's copies
