"""Live fluid-step control ([liquid] step_control = "live", warp_tumbler/step_control.py): the
controller's rules, the plan's grain, and runs on the CPU that redo a rejected interval, repeat
bit for bit when the same steps are taken directly, and resume bit for bit."""

import math
import re

import h5py
import numpy as np
import pytest

from warp_tumbler.cli import main
from warp_tumbler.config import ConfigError, builtin_scene_path, load_config
from warp_tumbler.plan import plan_run
from warp_tumbler.simulation import Simulation
from warp_tumbler.step_control import LiveStepControl

from test_resume import assert_same_run, interrupt_after


def control(**overrides):
    values = dict(grain=30, dem_dt=7.0e-6, pairs_per_interval=79, max_rung=12, safety=0.6, first_rung=4)
    return LiveStepControl(**{**values, **overrides})


@pytest.mark.parametrize("pairs", [1, 7, 79, 474])
def test_an_interval_is_filled_by_the_fewest_blocks_of_near_equal_steps(pairs):
    c = control(pairs_per_interval=pairs, max_rung=pairs)
    for rung in range(1, pairs + 1):
        split = c.split(rung)
        assert sum(r * n for r, n in split) == pairs  # the interval exactly: snapshots stay on their times
        assert max(r for r, _ in split) <= rung
        assert sum(n for _, n in split) == math.ceil(pairs / rung)  # no block more than the rung needs
        assert max(r for r, _ in split) - min(r for r, _ in split) <= 1


def test_the_step_shrinks_at_once_and_grows_by_at_most_a_quarter_per_interval():
    c = control(max_rung=40, first_rung=20)
    rung_time = c.rung_time
    assert c.rung_for(0) == 20  # no limit measured before point 0: the first step
    c.accept(0, 0.0)  # the read-out after the fill: no fluid step checked
    assert c.rung_for(1) == 20
    c.accept(1, 0.6 / (5.0 * rung_time))  # the interval to point 1 allowed 5 rungs at the safety share
    assert c.rung_for(2) == 5  # interval 2 -> 3 from the limits of interval 0 -> 1, at once
    c.accept(2, 0.0)
    assert c.rung_for(3) == 5  # the interval to point 2 checked nothing: kept
    c.accept(3, 1.0e-9)  # a limit far away: growth alone bounds the step
    steps = [c.rung_for(4)]
    for point in range(4, 20):
        c.accept(point, 1.0e-9)
        steps.append(c.rung_for(point + 1))
    longest = [c.split(r)[0][0] for r in steps]
    assert all(b <= c.grown(a) for a, b in zip(longest, longest[1:]))
    assert all(b > a for a, b in zip(longest, longest[1:]) if a < c.max_rung)  # it does grow
    assert longest[-1] == c.max_rung
    # 79 pairs in 4 blocks take at most 20 rungs, in 3 blocks 27: 1.25 x 20 = 25 is still 4 blocks
    # of 20, where GROWTH alone would stall, so the next step is 3 blocks' 27
    assert c.split(25)[0][0] == 20 and c.grown(20) == 27 and c.split(27)[0][0] == 27


def test_a_rejected_interval_is_redone_shorter_and_the_choices_after_it_again():
    c = control(max_rung=12, first_rung=12)
    c.rung_for(0)
    c.accept(0, 0.0)
    c.rung_for(1)  # launched before point 1's read-out is known (asynchronous read-out)
    limit_rate = 1.0 / (8.0 * c.rung_time)  # the interval to point 1 found a limit of 8 rungs
    assert c.reject(1, limit_rate) == 4  # floor(0.6 * 8)
    assert 1 not in c.rungs and c.rejections == 1
    assert c.largest_rung(0) == 4
    tight = control(first_rung=1)
    tight.rung_for(0)
    assert tight.reject(1, 1.0 / (0.5 * tight.rung_time)) is None  # one rung is already too long


def test_a_record_gives_the_same_choices_after_it():
    """A checkpoint at point k is written once k's read-out is accepted, before the interval from
    k is chosen (checkpoint slots are synchronous): the record holds what that choice reads."""
    a = control(max_rung=30, first_rung=10)
    for point, peak in enumerate([0.0, 0.0, 1.0 / (20 * a.rung_time), 1.0 / (9 * a.rung_time)]):
        a.accept(point, peak)
        if point < 3:
            a.rung_for(point)
    b = control(max_rung=30, first_rung=1)
    b.load(a.record.numpy().copy())
    for point, peak in [(3, 1.0 / (40 * a.rung_time)), (4, 0.0), (5, 1.0 / (3 * a.rung_time))]:
        assert a.rung_for(point) == b.rung_for(point)
        a.accept(point + 1, peak)
        b.accept(point + 1, peak)
    np.testing.assert_array_equal(a.record.numpy(), b.record.numpy())


def live_scene(tmp_path, *, checkpoint_interval=1.0, scheme="euler"):
    """test_liquid_tiny at nu = 3e-4 m^2/s (explicit viscous limit h^2 / (6 nu) = 1.25 ms at h =
    1.5 mm) with a live step of at most 10 ms, 0.05 s long."""
    text = builtin_scene_path("test_liquid_tiny").read_text()
    text = text.replace("time_step = 1.0e-3", f'time_step = 1.0e-2\nstep_control = "live"\ntime_scheme = "{scheme}"')
    text = text.replace("kinematic_viscosity = 7.0e-5", "kinematic_viscosity = 3.0e-4")
    text = re.sub(r"^duration = .*$", "duration = 0.05", text, flags=re.M)
    text = text.replace("[output]", f"[output]\ncheckpoint_interval = {checkpoint_interval}")
    path = tmp_path / "live.toml"
    path.write_text(text)
    return path


def test_the_plan_keeps_the_dem_step_and_snapshot_times(tmp_path):
    for scheme in ("euler", "rk3"):
        cfg = load_config(live_scene(tmp_path, scheme=scheme))
        plan = plan_run(cfg)
        grain = 2 if scheme == "euler" else 30
        assert plan.fluid_step_grain == grain and plan.substeps_per_snapshot % (2 * grain) == 0
        assert plan.substeps_per_snapshot * plan.dt == pytest.approx(cfg.output.snapshot_interval, rel=1e-6)
        assert plan.dt <= plan.contact_time / cfg.contact.steps_per_contact_time
        viscous = 1.5e-3**2 / (6.0 * 3.0e-4) if scheme == "euler" else 2.5127 * 1.5e-3**2 / (12.0 * 3.0e-4)
        assert plan.fluid_dt <= cfg.liquid.step_safety * viscous < plan.max_substeps_per_fluid_step * plan.dt
        assert plan.max_substeps_per_fluid_step * plan.dt <= cfg.liquid.time_step
    ab2 = live_scene(tmp_path, scheme="ab2")
    with pytest.raises(ConfigError, match='step_control = "live": needs time_scheme'):
        load_config(ab2)


def run_live(cfg, *, first_rung=None, rungs=None, async_readout=True):
    """The scene's Simulation, its snapshots and the rung each interval took last; first_rung: the
    controller starts there; rungs: point -> the interval's rung, taken instead of the controller's."""
    sim = Simulation(cfg, device="cpu")
    if first_rung is not None:
        sim.step_control.rungs[-1] = first_rung
    taken = {}
    choose = sim.step_control.blocks_for

    def blocks_for(point):
        if rungs is not None:
            sim.step_control.rungs[point] = rungs[point]
        blocks = choose(point)
        taken[point] = sim.step_control.rungs[point]
        return blocks

    sim.step_control.blocks_for = blocks_for
    sim.settle()
    snapshots = []
    sim.run(on_snapshot=snapshots.append, overlap_writes=True, async_readout=async_readout)
    return sim, snapshots, taken


def test_an_interval_past_the_limit_is_redone_at_a_shorter_step(tmp_path):
    """Started at 5 ms, four times the viscous limit (1.25 ms, a limit no flow changes), the first
    interval trips it and is redone from its start at step_safety of the limit; every step after
    keeps within it. Taking the accepted steps directly (with the synchronous read-out) gives the
    same run bit for bit on the CPU: the redo starts from the very state the interval started from."""
    cfg = load_config(live_scene(tmp_path))
    sim, redone, taken = run_live(cfg, first_rung=474)
    viscous = sim.stepper.grid.spacing**2 / (6.0 * cfg.liquid.kinematic_viscosity)
    assert viscous == pytest.approx(1.25e-3)
    assert [s["fluid_step_rejections"] for s in redone[1:]] == [1] * (len(redone) - 1)
    steps = [s["fluid_time_step"] for s in redone[1:]]
    assert max(steps) <= cfg.liquid.step_safety * viscous
    assert min(steps) >= 0.5 * cfg.liquid.step_safety * viscous  # not needlessly short
    assert max(s["fluid_worst_step_ratio"] for s in redone) <= cfg.liquid.step_safety
    _, direct, _ = run_live(cfg, rungs=taken, async_readout=False)
    assert len(direct) == len(redone) == 6
    for a, b in zip(redone[1:], direct[1:]):
        for name in ("time", "position", "velocity", "liquid_velocity_midplane", "fluid_time_step"):
            np.testing.assert_array_equal(a[name], b[name])


def test_a_live_run_resumes_bit_for_bit(tmp_path, monkeypatch):
    """The controller's state travels in the checkpoint (step_control/record): a run stopped after
    its checkpoint at 0.02 s and resumed equals the uninterrupted one in every dataset, the steps
    included, bit for bit on the CPU."""
    scene = live_scene(tmp_path, checkpoint_interval=0.02)
    reference, stopped = tmp_path / "reference.h5", tmp_path / "stopped.h5"
    assert main(["simulate", str(scene), "--device", "cpu", "--out", str(reference), "--quiet"]) == 0
    interrupt_after(monkeypatch, 4)
    assert main(["simulate", str(scene), "--device", "cpu", "--out", str(stopped), "--quiet"]) == 130
    monkeypatch.undo()
    assert main(["simulate", "--resume", str(stopped), "--device", "cpu", "--quiet"]) == 0
    assert_same_run(reference, stopped, exact=True)
    with h5py.File(reference, "r") as f:
        steps = f["snapshots/fluid_time_step"][:]
        assert f["snapshots/fluid_step_rejections"][-1] == 0
        assert "step_control/record" in f["checkpoint"]
        assert f["scene"].attrs["max_fluid_dt"] <= 1.0e-2
    assert (steps <= load_config(scene).liquid.step_safety * 1.25e-3).all()
