"""Checkpoints and `simulate --resume` (docs/FORMAT.md): a resumed run repeats the uninterrupted one,
a run killed with SIGKILL keeps every finished snapshot and resumes, a crash while a checkpoint is
written leaves the other copy whole, and a file that cannot be resumed is refused."""

import contextlib
import io
import json
import re
import shutil
import signal
import subprocess
import sys
import time
import types
from pathlib import Path

import h5py
import numpy as np
import pytest

from warp_tumbler import run_file
from warp_tumbler.cli import main
from warp_tumbler.config import builtin_scene_path
from warp_tumbler.output import RunWriter
from warp_tumbler.run_file import clear_write_flags, open_run, read_checkpoint, write_flags
from warp_tumbler.simulation import Simulation


def scene_file(tmp_path, name, *, checkpoint_interval, duration=None):
    """A built-in scene with checkpoints every `checkpoint_interval` s."""
    text = builtin_scene_path(name).read_text()
    text = text.replace("[output]", f"[output]\ncheckpoint_interval = {checkpoint_interval}")
    if duration is not None:
        text = re.sub(r"^duration = .*$", f"duration = {duration}", text, flags=re.M)
    path = tmp_path / f"{name}_ck.toml"
    path.write_text(text)
    return path


def interrupt_after(monkeypatch, count):
    """Ctrl-C once `count` snapshots are in the file (the run stops between slots)."""
    original = RunWriter.write_snapshot

    def write_then_interrupt(self, values):
        original(self, values)
        if self.snapshot_count == count:
            raise KeyboardInterrupt

    monkeypatch.setattr(RunWriter, "write_snapshot", write_then_interrupt)


def assert_same_run(reference: Path, resumed: Path, *, exact: bool):
    """Every snapshot dataset (but wall time) and every checkpoint array equal."""
    with h5py.File(reference, "r") as a, h5py.File(resumed, "r") as b:
        assert b.attrs["status"] == "complete" and b.attrs["resume_count"] == 1
        names = sorted(set(a["snapshots"]) - {"wall_time"})
        assert names == sorted(set(b["snapshots"]) - {"wall_time"})
        pairs = [(a["snapshots"][n][:], b["snapshots"][n][:]) for n in names]
        pairs += [(a["checkpoint"][n][()], b["checkpoint"][n][()]) for n in run_file.checkpoint_layout(a)]
        assert len(a["snapshots/time"]) == len(b["snapshots/time"]) > 0
        for x, y in pairs:
            if exact:
                np.testing.assert_array_equal(x, y)
            else:
                np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-6 * max(float(np.abs(x).max(initial=0.0)), 1e-30))
        assert (np.diff(b["snapshots/wall_time"][:]) > 0).all()


def test_dry_resume_repeats_the_run_bit_for_bit(tmp_path, monkeypatch, device):
    """test_tiny with a checkpoint every 2 snapshots, stopped after 7 of 11 snapshots (the last
    checkpoint at snapshot slot 4): the resumed file equals an uninterrupted run in every array,
    bit for bit (the DEM is deterministic: sorted neighbour lists, no atomics in the forces), and
    so do the final checkpoints."""
    scene = scene_file(tmp_path, "test_tiny", checkpoint_interval=0.04)
    reference, stopped = tmp_path / "reference.h5", tmp_path / "stopped.h5"
    assert main(["simulate", str(scene), "--device", device, "--out", str(reference), "--quiet"]) == 0
    interrupt_after(monkeypatch, 7)
    assert main(["simulate", str(scene), "--device", device, "--out", str(stopped), "--quiet"]) == 130
    monkeypatch.undo()
    with h5py.File(stopped, "r") as f:
        assert f.attrs["status"] == "interrupted" and len(f["snapshots/time"]) == 7
        _, _, progress = read_checkpoint(f)
        assert progress["snapshot_index"] == 4 and progress["snapshot_count"] == 5
        assert f["checkpoint"].attrs["written"] == 2  # slots 2 and 4
    # the scene given again is accepted: it is the run's
    assert main(["simulate", str(scene), "--resume", str(stopped), "--device", device, "--quiet"]) == 0
    assert_same_run(reference, stopped, exact=True)


def test_liquid_resume_repeats_the_run(tmp_path, monkeypatch, device, liquid_runs):
    """test_liquid_tiny (0.04 s, a checkpoint every 0.02 s), stopped after 4 of 5 snapshots and
    resumed from slot 2. On the CPU the resumed run is bit for bit the uninterrupted one (the
    checkpoint holds both ping-pong liquid fields' successor, the pressure warm start, the solver
    records; the CPU's atomics run in order), measured so. On a GPU the spreading's atomics add in
    any order: there the bound is float32 round-off grown over 0.02 s, 1e-4 relative."""
    scene, reference, stopped = liquid_runs.scene, liquid_runs.reference, tmp_path / "stopped.h5"
    interrupt_after(monkeypatch, 4)
    assert main(["simulate", str(scene), "--device", device, "--out", str(stopped), "--quiet"]) == 130
    monkeypatch.undo()
    assert main(["simulate", "--resume", str(stopped), "--device", device, "--quiet"]) == 0
    with h5py.File(stopped, "r") as f:
        assert "liquid/pressure_increment" in f["checkpoint"] and "liquid/stability_record" in f["checkpoint"]
    assert_same_run(reference, stopped, exact=device == "cpu")


def test_killed_run_keeps_its_snapshots_and_resumes(tmp_path, device):
    """A real `simulate` process killed with SIGKILL once at least 4 snapshots are in its file: the
    file opens (with swmr=True; plainly once the killed writer's flags are cleared), holds every
    snapshot seen before the kill, each equal to an uninterrupted run's, and --resume completes it
    to that run exactly."""
    scene = scene_file(tmp_path, "test_tiny", checkpoint_interval=0.04, duration=1.0)
    killed, reference = tmp_path / "killed.h5", tmp_path / "reference.h5"
    child = subprocess.Popen([sys.executable, "-m", "warp_tumbler.cli", "simulate", str(scene), "--device", device,
                              "--out", str(killed), "--quiet"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    seen = 0
    deadline = time.monotonic() + 240.0
    try:
        while seen < 4 and time.monotonic() < deadline and child.poll() is None:
            time.sleep(0.02)
            try:
                with h5py.File(killed, "r", swmr=True) as f:
                    seen = len(f["snapshots/time"])
            except (OSError, KeyError):
                pass  # not created, or not yet in SWMR mode
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait()
    assert child.returncode == -signal.SIGKILL, child.stderr.read().decode()
    assert seen >= 4
    assert write_flags(killed) != 0  # the killed writer left the file marked open ...
    with pytest.raises(OSError, match="already open for write"):
        h5py.File(killed, "r")  # ... which a plain open refuses
    assert main(["simulate", str(scene), "--device", device, "--out", str(reference), "--quiet"]) == 0
    with open_run(killed) as f, h5py.File(reference, "r") as ref:
        assert f.attrs["status"] == "running"
        count = len(f["snapshots/time"])
        assert seen <= count < len(ref["snapshots/time"])
        for name in ref["snapshots"]:
            assert f["snapshots"][name].shape[0] >= count  # time is resized last
            if name != "wall_time":
                np.testing.assert_array_equal(f["snapshots"][name][:count], ref["snapshots"][name][:count])
        assert read_checkpoint(f) is not None
    assert clear_write_flags(killed) and write_flags(killed) == 0  # the superblock checksum redone
    assert run_file.lookup3(b"Four score and seven years ago") == 0x17770551  # Jenkins' test vector
    with h5py.File(killed, "r") as f:
        assert len(f["snapshots/time"]) == count
    assert main(["simulate", "--resume", str(killed), "--device", device, "--quiet"]) == 0
    assert_same_run(reference, killed, exact=True)


def test_a_crash_while_writing_a_checkpoint_leaves_a_complete_copy(tmp_path):
    """A checkpoint write that dies half way through either copy: the other copy is complete and
    read_checkpoint returns it whole (all arrays from one checkpoint, never a mix)."""
    fields = {"dem/a": ((4, 3), "f8"), "dem/b": ((5,), "i4"), "liquid/c": ((2, 2, 2), "f4")}

    def state(value):
        return {name: np.full(shape, value, dtype) for name, (shape, dtype) in fields.items()}

    def progress(k):
        return {"time": 0.1 * k, "snapshot_index": k, "snapshot_count": k + 1, "substeps": 10 * k,
                "wall_time": 1.0 * k, "fill_seed": 3}

    class DiesAt(dict):
        """Values whose `dies`-th array (counted over both copies, 3 each) is never written: a crash
        in the middle of a copy."""

        def __init__(self, values, dies):
            super().__init__(values)
            self.handed, self.dies = 0, dies

        def items(self):
            for item in super().items():
                if self.handed == self.dies:
                    raise RuntimeError("crash")
                self.handed += 1
                yield item

    # torn spare copy: the main one (checkpoint 1) stands; torn main copy: the spare (2); no crash: 2
    for dies, expect in ((1, 1), (4, 2), (99, 2)):
        path = tmp_path / f"crash{dies}.h5"
        writer = RunWriter(path)
        writer.start_checkpoint(fields)
        writer.start_snapshots({"time": ((), "f8")})
        writer.write_checkpoint(state(1.0), progress=progress(1))
        try:
            writer.write_checkpoint(DiesAt(state(2.0), dies), progress=progress(2))
        except RuntimeError:
            pass
        writer.file.close()  # what a crash leaves: whatever reached the file
        with h5py.File(path, "r") as f:
            _, values, record = read_checkpoint(f)
        assert record["snapshot_index"] == expect
        for name in fields:
            assert (values[name] == expect).all(), (dies, name)


def test_resume_refuses_what_it_cannot_continue(tmp_path, monkeypatch, device, capsys):
    """Each refusal names the file and why, exits 2 and leaves the file as it was."""
    scene = scene_file(tmp_path, "test_tiny", checkpoint_interval=0.04)
    complete, early, stopped = tmp_path / "complete.h5", tmp_path / "early.h5", tmp_path / "stopped.h5"
    assert main(["simulate", str(scene), "--device", device, "--out", str(complete), "--quiet",
                 "--duration", "0.04"]) == 0
    for path, count in ((early, 2), (stopped, 4)):  # stopped before the first checkpoint (slot 2), after it
        interrupt_after(monkeypatch, count)
        assert main(["simulate", str(scene), "--device", device, "--out", str(path), "--quiet"]) == 130
        monkeypatch.undo()
    other = tmp_path / "other.toml"
    other.write_text(scene.read_text().replace("rotation_rpm = 30.0", "rotation_rpm = 31.0"))
    capsys.readouterr()

    def refused(arguments, message, path):
        before = path.read_bytes() if path.exists() else None
        assert main(["simulate", *arguments, "--device", device, "--quiet"]) == 2
        assert message in capsys.readouterr().err
        assert (path.read_bytes() if path.exists() else None) == before

    refused(["--resume", str(complete)], "the run is complete; nothing to resume", complete)
    refused(["--resume", str(early)], "holds no complete checkpoint", early)
    refused(["--resume", str(tmp_path / "none.h5")], "no such file", tmp_path / "none.h5")
    refused(["--resume", str(early), "--out", str(tmp_path / "x.h5")], "--out cannot be given with --resume", early)
    refused(["--resume", str(early), "--duration", "1"], "--duration cannot be given with --resume", early)
    # a resumable file, but another scene, version or format, or still being written
    refused([str(other), "--resume", str(stopped)],
            "the scene differs from the run's: [drum] rotation_rpm = 31.0 here, 30.0 in the run", stopped)
    monkeypatch.setattr("warp_tumbler.__version__", "0.0.0-other")
    refused(["--resume", str(stopped)], "a checkpoint is resumed by the version that wrote it", stopped)
    monkeypatch.undo()
    with h5py.File(stopped, "a") as f:
        f.attrs["format_version"] = 1
    refused(["--resume", str(stopped)], "this warp-tumbler resumes format 2 only", stopped)
    writer = subprocess.Popen(["sleep", "60"])  # a live process on this host, as the file's writer
    try:
        with h5py.File(stopped, "a") as f:
            f.attrs["format_version"] = 2
            f.attrs["status"] = "running"
            f.attrs["pid"] = np.int64(writer.pid)
        refused(["--resume", str(stopped)], f"process {writer.pid} on this host is still writing it", stopped)
    finally:
        writer.kill()
        writer.wait()
    not_a_run = tmp_path / "plain.h5"
    with h5py.File(not_a_run, "w") as f:
        f["x"] = 1
    refused(["--resume", str(not_a_run)], "not a warp-tumbler run file", not_a_run)


def test_restore_puts_every_checkpoint_array_back(device):
    """Simulation.restore is the inverse of checkpoint_values for every array, liquid included."""
    from warp_tumbler.config import load_config

    cfg = load_config("test_liquid_tiny")
    sim = Simulation(cfg, device=device)
    rng = np.random.default_rng(0)
    values = {name: (rng.random(a.shape) * 10).astype(a.dtype) for name, a in sim.checkpoint_values().items()}
    progress = {"time": 0.0, "snapshot_index": 3, "snapshot_count": 4, "substeps": 99, "wall_time": 2.5, "fill_seed": 3}
    sim.restore(values, progress, fill_info=None)
    for name, value in sim.checkpoint_values().items():
        np.testing.assert_array_equal(value, values[name], err_msg=name)
    assert (sim.snapshot_index, sim.substeps_done, sim.wall_time_offset) == (3, 99, 2.5)


def fail_after(monkeypatch, count, *, fluid_time_step, once=False):
    """The run stops as on a fluid step past its explicit limits once `count` snapshots are in the
    file (the error is raised where Simulation.check_flags raises it: between slots); with `once`,
    only the first time."""
    from warp_tumbler.simulation import SimulationError

    original, tripped = RunWriter.write_snapshot, []

    def write_then_fail(self, values):
        original(self, values)
        if self.snapshot_count == count and not (once and tripped):
            tripped.append(True)
            raise SimulationError("while running (test): fluid dt exceeded an explicit limit",
                                  fluid_time_step=fluid_time_step)

    monkeypatch.setattr(RunWriter, "write_snapshot", write_then_fail)


@pytest.fixture(scope="module")
def liquid_runs(tmp_path_factory, device):
    """test_liquid_tiny with a checkpoint every 0.02 s (0.04 s, 1 ms fluid step), run once each way
    for the tests below: `reference` uninterrupted; `stopped` stopped by a fluid-step error (0.5 ms
    suggested) once 4 snapshots are in the file (fail_after), its checkpoint at slot 2, with what
    the command said on stderr (`stopped_err`). A test that resumes a stopped run works on a copy
    (copy_of): the file that running the same command again would write."""
    folder = tmp_path_factory.mktemp("liquid_runs")
    scene = scene_file(folder, "test_liquid_tiny", checkpoint_interval=0.02)
    reference, stopped = folder / "reference.h5", folder / "stopped.h5"
    assert main(["simulate", str(scene), "--device", device, "--out", str(reference), "--quiet"]) == 0
    err = io.StringIO()
    with pytest.MonkeyPatch.context() as patch, contextlib.redirect_stderr(err):
        fail_after(patch, 4, fluid_time_step=5.0e-4)
        assert main(["simulate", str(scene), "--device", device, "--out", str(stopped), "--quiet"]) == 1
    return types.SimpleNamespace(scene=scene, reference=reference, stopped=stopped, stopped_err=err.getvalue())


def copy_of(path: Path, target: Path) -> Path:
    shutil.copyfile(path, target)
    return target


def test_resume_at_a_shorter_fluid_step_goes_on_from_the_checkpoint(tmp_path, device, liquid_runs):
    """test_liquid_tiny (1 ms fluid step, 0.04 s, a checkpoint every 0.02 s) stopped by a fluid-step
    error after 4 snapshots: the message names the command that goes on, and `--resume
    --fluid-time-step` runs from slot 2 to the end at the new step. Checked: snapshot times and the
    drum's angle stay on the run's clock (slot k at k x 0.01 s: the DEM substeps since t = 0 are
    recounted); the plan attributes and the resolved scene hold the new step, `time_step_changes`
    the change, and a later resume rebuilds at it. The continuation converges as the step shrinks:
    from the one checkpoint, the positions at 0.04 s differ between 1 and 0.5 ms by 7.4% of the
    spheres' motion since the checkpoint and between 0.5 and 0.25 ms by 4.9% (measured; the
    coupling's known step dependence, docs/COUPLING.md), bounds 15% and 'smaller than the first'.
    A resume through the option at the run's own step is the plain resume (bit for bit on the CPU)."""
    scene, reference = liquid_runs.scene, liquid_runs.reference
    assert f"warp-tumbler simulate --resume {liquid_runs.stopped} --fluid-time-step 0.0005" in liquid_runs.stopped_err
    runs = {step: copy_of(liquid_runs.stopped, tmp_path / f"stopped_{step}.h5") for step in ("1e-3", "5e-4", "2.5e-4")}
    for step, out in runs.items():
        given = [str(scene)] if step == "5e-4" else []  # the scene file is accepted beside the new step
        assert main(["simulate", *given, "--resume", str(out), "--fluid-time-step", step, "--device", device,
                     "--quiet"]) == 0

    with h5py.File(reference, "r") as a, h5py.File(runs["1e-3"], "r") as b:
        if device == "cpu":
            for name in ("position", "velocity", "liquid_velocity_midplane"):
                np.testing.assert_array_equal(a["snapshots"][name][:], b["snapshots"][name][:])
    files = {step: h5py.File(out, "r") for step, out in runs.items()}
    try:
        with h5py.File(reference, "r") as a:
            for f in files.values():
                assert f.attrs["status"] == "complete" and f.attrs["resume_count"] == 1
                np.testing.assert_allclose(f["snapshots/time"][:], a["snapshots/time"][:], rtol=1e-6)
                np.testing.assert_allclose(f["snapshots/drum_angle"][:], a["snapshots/drum_angle"][:], atol=1e-7)
                assert "time_step = 1.0e-3" in f["scene"].attrs["toml"]  # the scene as first given
            half = files["5e-4"]["scene"].attrs
            assert half["fluid_dt"] == pytest.approx(5.0e-4, rel=1e-6) and half["dem_dt"] < a["scene"].attrs["dem_dt"]
            assert json.loads(half["resolved_json"])["liquid"]["time_step"] == 5.0e-4
            changes = json.loads(half["time_step_changes"])
            assert len(changes) == 1 and changes[0]["time"] == pytest.approx(0.02)
            assert changes[0]["time_step_before"] == 1e-3 and changes[0]["time_step"] == 5e-4
        x = {step: f["snapshots/position"][:] for step, f in files.items()}
        np.testing.assert_array_equal(x["5e-4"][:3], x["1e-3"][:3])  # up to the checkpoint: the same run
        moved = np.abs(x["1e-3"][-1] - x["1e-3"][2]).max()
        first = np.abs(x["5e-4"][-1] - x["1e-3"][-1]).max()
        second = np.abs(x["2.5e-4"][-1] - x["5e-4"][-1]).max()
        assert moved > 0 and first < 0.15 * moved and second < first
        assert all(np.isfinite(f["snapshots/liquid_velocity_midplane"][:]).all() for f in files.values())
    finally:
        for f in files.values():
            f.close()
    assert rebuilt_from(runs["5e-4"], device).plan.fluid_dt == pytest.approx(5.0e-4, rel=1e-6)


def test_retimed_run_stopped_before_its_next_checkpoint_resumes_at_the_new_step(tmp_path, monkeypatch, device,
                                                                                 liquid_runs):
    """A run resumed at 0.5 ms from its 1 ms checkpoint at slot 2 and interrupted again before the
    next checkpoint: its file now names the new step, its checkpoint is still the old step's. A
    plain --resume recounts the clock for the new step from `time_step_changes` and gives the run
    that went on at 0.5 ms uninterrupted: bit for bit on the CPU, the change recorded once."""
    direct, twice = (copy_of(liquid_runs.stopped, tmp_path / name) for name in ("direct.h5", "twice.h5"))
    assert main(["simulate", "--resume", str(direct), "--fluid-time-step", "5e-4", "--device", device, "--quiet"]) == 0
    interrupt_after(monkeypatch, 4)
    assert main(["simulate", "--resume", str(twice), "--fluid-time-step", "5e-4", "--device", device, "--quiet"]) == 130
    monkeypatch.undo()
    assert main(["simulate", "--resume", str(twice), "--device", device, "--quiet"]) == 0
    with h5py.File(direct, "r") as a, h5py.File(twice, "r") as b:
        assert b.attrs["status"] == "complete" and b.attrs["resume_count"] == 2
        assert len(json.loads(b["scene"].attrs["time_step_changes"])) == 1
        np.testing.assert_allclose(b["snapshots/drum_angle"][:], a["snapshots/drum_angle"][:], atol=1e-7)
        for name in ("position", "velocity", "liquid_velocity_midplane"):
            if device == "cpu":
                np.testing.assert_array_equal(a["snapshots"][name][:], b["snapshots"][name][:])
            else:
                np.testing.assert_allclose(a["snapshots"][name][:], b["snapshots"][name][:], rtol=1e-3, atol=1e-6)


def test_adapt_time_step_goes_on_at_the_shorter_step_by_itself(tmp_path, monkeypatch, device, capsys, liquid_runs):
    """[liquid] adapt_time_step = true: a run that stops on the fluid step's limits after 4 snapshots
    (once) warns, goes on from its checkpoint at slot 2 at the suggested 0.5 ms within the same
    command, and finishes: exit 0, status complete, one resume and one change recorded, the
    snapshots those of the same stop resumed by hand with `--fluid-time-step 5e-4` (bit for bit on
    the CPU). A run that keeps stopping is given up after MAX_STEP_RETRIES shorter steps with an
    error that says so, its file failed but resumable."""
    from warp_tumbler.simulate_command import MAX_STEP_RETRIES

    adapting = tmp_path / "adapting.toml"
    adapting.write_text(liquid_runs.scene.read_text().replace("[liquid]", "[liquid]\nadapt_time_step = true"))
    manual = copy_of(liquid_runs.stopped, tmp_path / "manual.h5")  # the plain scene's run, stopped the same way
    automatic, stubborn = tmp_path / "automatic.h5", tmp_path / "stubborn.h5"
    fail_after(monkeypatch, 4, fluid_time_step=5.0e-4)
    assert main(["simulate", str(adapting), "--device", device, "--out", str(stubborn), "--quiet"]) == 1
    assert f"shortened {MAX_STEP_RETRIES} times in this command" in capsys.readouterr().err
    monkeypatch.undo()
    fail_after(monkeypatch, 4, fluid_time_step=5.0e-4, once=True)
    assert main(["simulate", str(adapting), "--device", device, "--out", str(automatic), "--quiet"]) == 0
    monkeypatch.undo()
    assert "going on from the checkpoint at t = 0.02 s at a fluid step of 0.0005 s" in capsys.readouterr().err
    assert main(["simulate", "--resume", str(manual), "--fluid-time-step", "5e-4", "--device", device, "--quiet"]) == 0
    with h5py.File(manual, "r") as a, h5py.File(automatic, "r") as b, h5py.File(stubborn, "r") as c:
        assert b.attrs["status"] == "complete" and b.attrs["resume_count"] == 1
        assert len(json.loads(b["scene"].attrs["time_step_changes"])) == 1
        for name in ("time", "position", "velocity", "liquid_velocity_midplane"):
            if device == "cpu":
                np.testing.assert_array_equal(a["snapshots"][name][:], b["snapshots"][name][:])
            else:
                np.testing.assert_allclose(a["snapshots"][name][:], b["snapshots"][name][:], rtol=1e-3, atol=1e-6)
        assert c.attrs["status"].startswith("failed: ") and c.attrs["resume_count"] == MAX_STEP_RETRIES
        assert read_checkpoint(c)[2]["snapshot_index"] == 2


def rebuilt_from(path, device):
    """The Simulation a later --resume of `path` builds (from the file's resolved scene)."""
    from warp_tumbler.config import config_from_dict

    with h5py.File(path, "r") as f:
        resolved = json.loads(f["scene"].attrs["resolved_json"])
    return Simulation(config_from_dict(resolved), device=device)


def test_fluid_time_step_option_is_checked(tmp_path, device, capsys):
    """--fluid-time-step: refused at <= 0 and on a dry scene, each naming the option; on a fresh
    liquid run it replaces [liquid] time_step (the run file's resolved scene says so)."""
    assert main(["simulate", "test_liquid_tiny", "--fluid-time-step", "0", "--out", str(tmp_path / "a.h5")]) == 2
    assert "--fluid-time-step 0.0: must be > 0 s" in capsys.readouterr().err
    assert main(["simulate", "test_tiny", "--fluid-time-step", "1e-3", "--out", str(tmp_path / "b.h5")]) == 2
    assert "--fluid-time-step: the scene 'test_tiny' is dry" in capsys.readouterr().err
    out = tmp_path / "c.h5"
    assert main(["simulate", "test_liquid_tiny", "--fluid-time-step", "5e-4", "--duration", "0.01", "--device", device,
                 "--out", str(out), "--quiet"]) == 0
    with h5py.File(out, "r") as f:
        assert json.loads(f["scene"].attrs["resolved_json"])["liquid"]["time_step"] == 5.0e-4
        assert f["scene"].attrs["fluid_dt"] == pytest.approx(5.0e-4, rel=1e-6)
