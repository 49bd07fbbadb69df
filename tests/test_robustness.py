"""Robustness (issue 8): impossible scenes refused before anything is written, steps past the
stability limits refused or lowered as documented, and blow-ups caught on the device, located,
and stopped with the last good checkpoint kept."""

import re
import subprocess
import sys

import h5py
import numpy as np
import pytest
from warp_tumbler.kernels import dem as dem_kernels

from dem_helpers import simulate_with_a_kick

from warp_tumbler.cli import main
from warp_tumbler.config import ConfigError, builtin_scene_path, config_from_dict, load_config
from warp_tumbler.scene import fluid_grid_for
from warp_tumbler.plan import liquid_step_limits, plan_run, runaway_speed_limit
from warp_tumbler.run_file import read_checkpoint
from warp_tumbler.simulation import Simulation, SimulationError
from warp_tumbler.step_control import LIQUID_STEP_SAFETY


def edited(tmp_path, scene, edits, name="scene.toml"):
    """A built-in scene edited: ("[table]", line) adds a line to a table, ("key", line) replaces the
    one line setting that key, ("key = value", line) that exact line."""
    text = builtin_scene_path(scene).read_text()
    for old, new in edits:
        if old.startswith("["):
            assert old in text, old
            text = text.replace(old, f"{old}\n{new}", 1)
        else:
            pattern = rf"^{re.escape(old)}$" if " = " in old else rf"^{re.escape(old)} = .*$"
            text, n = re.subn(pattern, new, text, flags=re.M)
            assert n == 1, old
    path = tmp_path / name
    path.write_text(text)
    return path


# each class of bad input: (scene, edits, what the message must say)
REFUSED = {
    "unknown key": ("test_tiny", [("[contact]", "stifness_normal = 1.0")],
                    "unknown key [contact] stifness_normal; did you mean 'stiffness_normal'?"),
    "wrong type": ("test_tiny", [("count", "count = \"forty\"")], "[particles] count = 'forty': must be an integer"),
    "zero density": ("test_tiny", [("density", "density = 0.0")], "[particles] density = 0.0: must be > 0.0 kg/m^3"),
    "negative viscosity": ("test_liquid_tiny", [("kinematic_viscosity", "kinematic_viscosity = -7e-5")],
                           "[liquid] kinematic_viscosity = -7e-05: must be > 0.0 m^2/s"),
    "zero liquid density": ("test_liquid_tiny", [("density = 919.0", "density = 0.0")],
                            "[liquid] density = 0.0: must be > 0.0 kg/m^3"),
    # 40 -> 400 spheres of 6 mm: 4.5e-5 m^3 of glass, 7.1e-5 m^3 at close packing, > 5.65e-5 m^3 of drum
    "spheres do not fit": ("test_tiny", [("count", "count = 400")],
                           "[particles] count = 400: 400 spheres of 0.006 m need 7.07e-05 m^3 at close packing, "
                           "more than the drum's 5.65e-05 m^3"),
    # 250 pass the close-packing bound (320) but the lattice at 1.05 d holds only 191 (3 layers), and
    # no closer spacing the jitter allows holds more
    "lattice fill fails": ("test_tiny", [("count", "count = 250")],
                           "[particles] count = 250: the fill lattice holds only 191 spheres in this drum at [fill] "
                           "lattice_spacing = 1.05; the closest spacing [fill] jitter = 0.02 allows (just above "
                           "1 + 2 jitter = 1.04) holds 191: use fewer spheres or a larger drum"),
    # at 1.5 d the lattice holds 61 of the 100; the closest spacing the jitter allows holds 191
    "lattice too wide": ("test_tiny", [("count", "count = 100"), ("[fill]", "lattice_spacing = 1.5")],
                         "[particles] count = 100: the fill lattice holds only 61 spheres in this drum at [fill] "
                         "lattice_spacing = 1.5; lower [fill] lattice_spacing (at just above 1 + 2 jitter = 1.04 it "
                         "holds 191)"),
    "sphere wider than the drum": ("test_tiny", [("diameter = 0.006", "diameter = 0.025")],
                                   "[particles] diameter = 0.025: must be smaller than [drum] width = 0.02 m"),
    "no spheres in a dry drum": ("test_tiny", [("count", "count = 0")],
                                 "[particles] count = 0: a dry scene needs at least one sphere"),
    "DEM step past the contact-time limit": ("test_tiny", [("[contact]", "steps_per_contact_time = 10")],
                                             "[contact] steps_per_contact_time = 10.0: must be >= 20.0"),
    # drum at rest, h = 1.5 mm: rho h^2 / (6 mu) = 2.25e-6 / (6 x 7e-5) = 5.36 ms
    "fluid step past the viscous limit": ("test_liquid_tiny", [("time_step", "time_step = 0.01"),
                                                               ("rotation_rpm", "rotation_rpm = 0.0")],
                                          "[liquid] time_step = 0.01: above the explicit viscous limit rho_min h^2 / "
                                          "(6 mu) at h = 0.0015 m = 0.00536 s; lower it, or set [liquid] "
                                          "adapt_time_step = true"),
    # 300 rpm: the liquid by the wall moves at Omega R = 0.63 m/s, 2 nu / u^2 = 0.36 ms < 1 ms (CFL 0.51 ms)
    "fluid step past the central-advection limit": ("test_liquid_tiny", [("rotation_rpm", "rotation_rpm = 300.0")],
                                                    "[liquid] time_step = 0.001: above the central-advection limit"),
    "record start after the end": ("test_tiny", [("[output]", "record_start = 1.0")],
                                   "[output] record_start = 1.0: after the end of the run"),
    "checkpoint interval not positive": ("test_tiny", [("[output]", "checkpoint_interval = 0.0")],
                                         "[output] checkpoint_interval = 0.0: must be > 0.0 s"),
}


@pytest.mark.parametrize("case", sorted(REFUSED))
def test_impossible_input_is_refused_before_anything_is_written(case, tmp_path, capsys, device):
    scene, edits, message = REFUSED[case]
    path = edited(tmp_path, scene, edits)
    out = tmp_path / "never.h5"
    assert main(["simulate", str(path), "--device", device, "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert message in err, err
    assert f"error: {path}: " in err  # every refusal names the scene file, those of the fill and plan too
    assert not out.exists() and not out.with_suffix(".xdmf").exists()


def test_user_errors_exit_2_without_a_traceback(tmp_path):
    """The real command line: a physically impossible scene, exit code 2, one line, no traceback."""
    path = edited(tmp_path, "test_tiny", [("count", "count = 400")])
    out = tmp_path / "never.h5"
    r = subprocess.run([sys.executable, "-m", "warp_tumbler.cli", "simulate", str(path), "--out", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "Traceback" not in r.stderr and not out.exists()
    assert "error:" in r.stderr and "[particles] count = 400" in r.stderr


def test_given_positions_outside_or_through_each_other_are_refused(device):
    cfg = config_from_dict({"drum": {"diameter": 0.06, "width": 0.02}, "particles": {"count": 2, "diameter": 0.006,
                            "density": 2490.0}, "contact": {"stiffness_normal": 2.0e4}, "run": {"duration": 0.1}})
    with pytest.raises(ConfigError, match=r"sphere 1 at \(0\.031, 0, 0\.01\) m has its centre outside the drum"):
        Simulation(cfg, device=device, position=[[0.0, 0.0, 0.01], [0.031, 0.0, 0.01]])
    with pytest.raises(ConfigError, match=r"spheres 0 and 1 overlap by 0\.004 m, more than a radius \(0\.003 m\)"):
        Simulation(cfg, device=device, position=[[0.0, 0.0, 0.01], [0.002, 0.0, 0.01]])
    with pytest.raises(ConfigError, match="initial velocities"):
        Simulation(cfg, device=device, position=[[0.0, 0.0, 0.01], [0.01, 0.0, 0.01]],
                   velocity=[[np.nan, 0.0, 0.0], [0.0, 0.0, 0.0]])
    # a shallow overlap is a scene (a hard case), and it raises the runaway bound by what it releases
    sim = Simulation(cfg, device=device, position=[[0.0, 0.0, 0.01], [0.0055, 0.0, 0.01]])
    assert sim.speed_limit > runaway_speed_limit(cfg)


def test_fluid_step_past_the_limits_is_lowered_when_the_scene_allows(tmp_path, capsys, device):
    """adapt_time_step = true, liquid 10 times less viscous than the oil (7e-6 m^2/s): time_step =
    10 ms is past the central-advection limit of the liquid at the drum's wall, 2 nu / (Omega R)^2
    (3.55 ms at 30 rpm, R = 20 mm; below CFL 5.13 ms over the 31 x 31 cells of 1.5 mm and viscous
    53.6 ms). It becomes 0.8 of that, which the plan shortens to whole blocks per snapshot (2.5 ms);
    the run says so and finishes without a stability trip on the device, which checks every fluid
    step."""
    path = edited(tmp_path, "test_liquid_tiny", [("time_step", "time_step = 0.01\nadapt_time_step = true"),
                                                 ("kinematic_viscosity", "kinematic_viscosity = 7.0e-6")])
    cfg = load_config(path)
    limits = liquid_step_limits(cfg, fluid_grid_for(cfg))
    expected = 2.0 * 7.0e-6 / (np.pi * 0.02) ** 2
    assert limits["central-advection"][0] == pytest.approx(expected, rel=1e-9)
    assert limits["explicit viscous"][0] == pytest.approx(0.0015**2 / (6.0 * 7.0e-6), rel=1e-9)
    assert min(value for value, _ in limits.values()) == limits["central-advection"][0]
    plan = plan_run(cfg)
    assert plan.fluid_dt <= LIQUID_STEP_SAFETY * expected and plan.fluid_dt == pytest.approx(2.5e-3, rel=1e-6)
    assert "using 0.00284 s" in plan.notes[0]
    out = tmp_path / "adapted.h5"
    assert main(["simulate", str(path), "--device", device, "--out", str(out), "--quiet", "--duration", "0.02"]) == 0
    assert "warning: [liquid] time_step = 0.01 s is above the central-advection limit" in capsys.readouterr().err
    with h5py.File(out, "r") as f:
        assert f.attrs["status"] == "complete" and f["scene"].attrs["fluid_dt"] == pytest.approx(2.5e-3, rel=1e-6)


def test_crank_nicolson_viscosity_drops_the_viscous_limit_from_the_plan(tmp_path):
    """test_liquid_tiny at nu = 3e-4 m^2/s with RK3: the explicit viscous limit (2.513 h^2 / (12 nu)
    = 1.57 ms at h = 1.5 mm) and the combined diamond bind the plan; with viscosity_scheme =
    "crank_nicolson" only RK3's advection limit sqrt(3) h / S is left, so a step of 3 ms is planned
    as asked."""
    edits = [("kinematic_viscosity", "kinematic_viscosity = 3.0e-4\ntime_scheme = \"rk3\"\ncfl_number = 1.7"),
             ("time_step", "time_step = 3.0e-3")]
    explicit = load_config(edited(tmp_path, "test_liquid_tiny", edits))
    limits = liquid_step_limits(explicit, fluid_grid_for(explicit))
    h = fluid_grid_for(explicit).spacing
    assert limits["explicit viscous"][0] == pytest.approx(2.5127453266183286 * h * h / (12.0 * 3.0e-4), rel=1e-9)
    with pytest.raises(ConfigError, match="above the"):
        plan_run(explicit)
    implicit = load_config(edited(tmp_path, "test_liquid_tiny", edits + [("[liquid]", "viscosity_scheme = \"crank_nicolson\"")]))
    limits = liquid_step_limits(implicit, fluid_grid_for(implicit))
    assert set(limits) == {"CFL", "RK3 advection"}
    speed_sum = abs(implicit.drum.angular_velocity) * 0.5 * h * (fluid_grid_for(implicit).shape[0] + fluid_grid_for(implicit).shape[1])
    assert limits["RK3 advection"][0] == pytest.approx(np.sqrt(3.0) * h / speed_sum, rel=1e-6)
    assert plan_run(implicit).fluid_dt <= 3.0e-3


def test_runaway_stops_the_run_and_keeps_the_last_good_checkpoint(tmp_path, capsys, monkeypatch, device):
    """test_tiny with [run] speed_limit = 2 m/s (its flow stays under 0.3 m/s) and a checkpoint
    every snapshot; right after slot 3 (t = 0.06 s) is recorded, the highest sphere is kicked
    upwards at 6 m/s. The next slot's flag check stops the run: exit 1, the message names a sphere faster than
    2 m/s, the file keeps its 4 snapshots with status 'failed: runaway ...' and the checkpoint of
    slot 3, as recorded before the kick."""
    path = edited(tmp_path, "test_tiny", [("[run]", "speed_limit = 2.0"), ("[output]", "checkpoint_interval = 0.02")])
    out = tmp_path / "runaway.h5"
    err = simulate_with_a_kick(monkeypatch, capsys, path, out, device, trips_at=0.08, speed_limit=2.0)
    assert "the last checkpoint, at t = 0.06 s, is kept" in err
    with h5py.File(out, "r") as f:
        assert f.attrs["status"].startswith("failed: runaway: sphere")
        assert len(f["snapshots/time"]) == 4
        _, values, progress = read_checkpoint(f)
        assert progress["snapshot_index"] == 3 and np.isfinite(values["dem/position"]).all()
        assert f["checkpoint"].attrs["written"] == 3  # slots 1, 2, 3
        # the checkpoint is slot 3's state as recorded, before the kick
        np.testing.assert_array_equal(values["dem/velocity"], f["snapshots/velocity"][3])


def test_default_runaway_bound_comes_from_the_scene():
    """10 x (rim speed 0.094 m/s + fall across the drum sqrt(2 g D) = 1.085 m/s) = 11.8 m/s for
    test_tiny, above the 7.1 m/s at which a head-on impact would overlap d/10."""
    cfg = load_config("test_tiny")
    expected = 10.0 * (np.pi * 0.03 + np.sqrt(2.0 * 9.81 * 0.06))
    assert runaway_speed_limit(cfg) == pytest.approx(expected, rel=1e-12)


def test_nonfinite_spheres_are_caught_and_located(device):
    """A NaN in one sphere's spin: the device flag stops the run at the next slot, and the host
    search names the sphere and the field."""
    cfg = load_config("test_tiny", {"run.duration": 0.1})
    sim = Simulation(cfg, device=device)
    sim.settle()
    # where: the flag up by hand, the search finds sphere 5's spin
    w = sim.state.angular_velocity.numpy().copy()
    w[5, 1] = np.nan
    sim.state.angular_velocity.assign(w)
    flags = sim.state.status_flags.numpy().copy()
    flags[0, dem_kernels.FLAG_NONFINITE] = 1
    sim.state.status_flags.assign(flags)
    with pytest.raises(SimulationError, match=r"non-finite values while testing: 1 sphere\(s\), the first sphere 5: "
                                              r"angular_velocity \([^)]*nan[^)]*\)"):
        sim.check_flags(during="testing")
    # the device's own flag: the NaN spreads through the step and the run stops
    sim.state.status_flags.zero_()
    with pytest.raises(SimulationError, match=r"non-finite values while running \(t = 0\.02 s\): .*sphere"):
        sim.run()


def test_a_fluid_step_past_its_limit_stops_with_the_step_that_would_pass(device):
    """A liquid face at 3 m/s in test_liquid_tiny (its 1 ms step allows the liquid 0.37 m/s): the
    device check records dt/limit, the flag check stops the run and names a step, 0.8 dt/worst, at
    which the same check on the same flow passes with dt/limit 0.8."""
    cfg = load_config("test_liquid_tiny")
    sim = Simulation(cfg, device=device)
    sim.settle()
    solver, fluid = sim.stepper.solver, sim.stepper.fluid_states[0]
    v = fluid.velocity.y.numpy().copy()
    v[15, 15, 4] = 3.0
    fluid.velocity.y.assign(v)
    solver.check_stability(state=fluid, dt=sim.plan.fluid_dt)
    worst = solver.stability().worst_ratio
    assert worst > 1.0
    with pytest.raises(SimulationError, match=r"lower \[liquid\] time_step to ([0-9.e-]+) s or less") as err:
        sim.check_flags(during="testing")
    suggested = float(re.search(r"time_step to ([0-9.e-]+) s", str(err.value)).group(1))
    assert suggested == pytest.approx(0.8 * sim.plan.fluid_dt / worst, rel=1e-2)
    solver.reset_stability()
    solver.check_stability(state=fluid, dt=suggested)
    assert solver.stability().worst_ratio == pytest.approx(0.8, rel=1e-2)


def test_nonfinite_liquid_is_caught_and_located(device):
    """A NaN in one face of the liquid: the stability check's flag (run on the device before every
    fluid step) trips, and the host search names the field, the face and where it is."""
    cfg = load_config("test_liquid_tiny")
    sim = Simulation(cfg, device=device)
    sim.settle()
    fluid = sim.stepper.fluid_states[0]
    v = fluid.velocity.y.numpy().copy()
    v[5, 6, 3] = np.inf
    fluid.velocity.y.assign(v)
    sim.stepper.solver.check_stability(state=fluid, dt=sim.plan.fluid_dt)
    assert sim.stepper.solver.stability().nonfinite_checks == 1
    g = sim.stepper.grid
    where = f"({g.origin[0] + 5.5 * g.spacing:.4g}, {g.origin[1] + 6.0 * g.spacing:.4g}, {3.5 * g.spacing:.4g}) m"
    with pytest.raises(SimulationError) as err:
        sim.check_flags(during="testing")
    assert f"1 value(s) of liquid velocity_y, the first at face (5, 6, 3), at {where}" in str(err.value)
    # in the run: the flag trips at the first fluid step and the run stops at the next slot
    sim.stepper.solver.reset_stability()
    with pytest.raises(SimulationError, match=r"non-finite values while running \(t = 0\.01 s\): .*liquid"):
        sim.run()
