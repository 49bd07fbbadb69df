"""Scene files: the shipped ones load, and every kind of bad input gets an error naming the key."""

import math

import pytest

from warp_tumbler.config import ConfigError, builtin_scene_names, config_from_dict, load_config
from warp_tumbler.dem_model import dem_step_limits


def base():
    return {"drum": {"diameter": 0.1794, "width": 0.0456},
            "particles": {"count": 338, "diameter": 0.0125, "density": 2490.0},
            "run": {"duration": 1.0}}


@pytest.mark.parametrize("name", ["air_2rpm", "air_5rpm", "air_20rpm", "quickstart", "test_tiny"])
def test_shipped_scenes_load(name):
    cfg = load_config(name)
    assert cfg.scene.name == name
    assert name in builtin_scene_names()


# the fastest liquid measured in each oil drum [m/s] (the run's worst dt/limit x 2 nu/dt, H100,
# 2026-12-13): 5 rpm 0.52 over its whole run (22 s), 2 rpm 0.35 over 8 s, 20 rpm 0.87 within 8 s
OIL_LIQUID_SPEED = {2.0: 0.52, 5.0: 0.52, 20.0: 0.87}


@pytest.mark.parametrize("name", [n for n in builtin_scene_names() if n.startswith("oil_")])
def test_oil_scenes_leave_the_advection_check_room_for_their_flow(name):
    """Fixed Euler steps: the device checks dt <= 2 nu / |u|^2 every fluid step over the liquid's share of the grid
    (kernels/grid.py stability_extrema; the beads' interiors, reset to rigid motion every step, do
    not count), and a run stops where it trips. A shipped oil scene's step must let the liquid reach
    the fastest speed measured at its drum speed (2 rpm taking 5 rpm's: its avalanches are the
    larger) with 5% to spare: at 0.4 ms oil_20rpm tripped at t = 1.07 s, and at 0.2 ms at 8 s."""
    cfg = load_config(name)
    speed = 1.05 * OIL_LIQUID_SPEED[cfg.drum.rotation_rpm]
    nu = cfg.liquid.kinematic_viscosity
    if cfg.liquid.step_control == "fixed":
        assert cfg.liquid.time_step <= 2.0 * nu / speed**2
        return
    # a live RK3 step follows the measured limit; its shortest step (one rung of DEM substeps)
    # must pass RK3's diamond with every component at that speed, so the controller always has one
    from warp_tumbler.scene import fluid_grid_for
    from warp_tumbler.kernels import grid as gk
    from warp_tumbler.plan import plan_run

    assert cfg.liquid.time_scheme == "rk3"
    h, plan = fluid_grid_for(cfg).spacing, plan_run(cfg)
    diamond = 1.0 / (3.0 * speed / (gk.IMAGINARY_EXTENT_RK3 * h) + 12.0 * nu / (gk.REAL_EXTENT_RK3 * h * h))
    assert plan.fluid_step_grain * plan.dt < 0.5 * diamond


@pytest.mark.parametrize("rpm", [2, 5, 20])
def test_seed_scenes_have_the_seed_numbers(rpm):
    """Drum, beads and friction of docs/METHOD.md sec. 1; recording after one turn, 300 snapshots at 30/s."""
    cfg = load_config(f"air_{rpm}rpm")
    assert (cfg.drum.diameter, cfg.drum.width) == (0.1794, 0.0456)
    assert (cfg.particles.count, cfg.particles.diameter, cfg.particles.density) == (338, 0.0125, 2490.0)
    assert cfg.contact.friction == cfg.contact.friction_wall == 0.5
    assert cfg.contact.restitution == cfg.contact.restitution_wall == 0.9
    assert cfg.contact.stiffness_tangential_value == pytest.approx(2.0 / 7.0 * cfg.contact.stiffness_normal)
    assert cfg.drum.rotation_rpm == rpm
    assert cfg.output.record_start == pytest.approx(60.0 / rpm)
    snapshots = (cfg.run.duration - cfg.output.record_start) / cfg.output.snapshot_interval
    assert round(snapshots) == 300
    t_c, dt = dem_step_limits(cfg)
    assert dt == pytest.approx(t_c / 50.0)


@pytest.mark.parametrize("section, key, value, message", [
    ("drum", "diameter", -1.0, "[drum] diameter = -1.0: must be > 0.0 m"),
    ("drum", "width", "wide", "[drum] width = 'wide': must be a number"),
    ("particles", "count", 3.5, "[particles] count = 3.5: must be an integer"),
    ("particles", "count", True, "[particles] count = True: must be an integer"),
    ("contact", "restitution", 1.5, "[contact] restitution = 1.5: must be <= 1.0"),
    ("contact", "friction", -0.1, "[contact] friction = -0.1: must be >= 0.0"),
    ("contact", "steps_per_contact_time", 10, "[contact] steps_per_contact_time = 10.0: must be >= 20.0"),
    ("contact", "tangential_spring", 1, "[contact] tangential_spring = 1: must be true or false"),
    ("scene", "gravity", [0.0, -9.81], "[scene] gravity = [0.0, -9.81]: must be an array of 3 numbers"),
    ("run", "duration", math.inf, "[run] duration = inf: must be finite"),
    ("run", "substeps_per_launch", 101, "[run] substeps_per_launch = 101: must be even"),
    ("run", "speed_limit", 0.0, "[run] speed_limit = 0.0: must be > 0.0 m/s"),
    ("output", "checkpoint_interval", -1.0, "[output] checkpoint_interval = -1.0: must be > 0.0 s"),
    ("particles", "count", 0, "[particles] count = 0: a dry scene needs at least one sphere"),
])
def test_bad_values_name_key_and_value(section, key, value, message):
    data = base()
    data.setdefault(section, {})[key] = value
    with pytest.raises(ConfigError) as err:
        config_from_dict(data)
    assert message in str(err.value)


def test_unknown_keys_suggest_the_nearest():
    data = base()
    data["contact"] = {"restituion": 0.9}
    with pytest.raises(ConfigError, match=r"unknown key \[contact\] restituion; did you mean 'restitution'\?"):
        config_from_dict(data)
    data = base()
    data["partcles"] = {}
    with pytest.raises(ConfigError, match=r"unknown key \[partcles\]; did you mean 'particles'\?"):
        config_from_dict(data)


def test_missing_required():
    data = base()
    del data["particles"]["density"]
    with pytest.raises(ConfigError, match=r"\[particles\] density: missing"):
        config_from_dict(data)
    data = base()
    del data["run"]
    with pytest.raises(ConfigError, match=r"\[run\]: missing section"):
        config_from_dict(data)


def test_impossible_scenes_are_refused():
    data = base()
    data["particles"]["count"] = 3000  # far more than the drum holds
    with pytest.raises(ConfigError, match=r"\[particles\] count = 3000: .* more than the drum"):
        config_from_dict(data)
    data = base()
    data["particles"]["diameter"] = 0.05  # wider than the drum
    with pytest.raises(ConfigError, match=r"\[particles\] diameter = 0.05: must be smaller than \[drum\] width"):
        config_from_dict(data)
    data = base()
    data["drum"]["rotation_rpm"] = 5.0
    data["liquid"] = {"density": 919.0, "kinematic_viscosity": 7.0e-5, "time_step": 4.0e-4, "container": "box"}
    with pytest.raises(ConfigError, match=r"\[liquid\] container = \"box\": needs \[drum\] rotation_rpm = 0 \(got 5.0"):
        config_from_dict(data)
    data = base()
    data["liquid"] = {"density": 919.0, "kinematic_viscosity": 7.0e-5, "time_step": 4.0e-4,
                      "pressure_stage_tolerance": 1e-2}
    with pytest.raises(ConfigError, match=r"\[liquid\] pressure_stage_tolerance = 0.01: needs time_scheme = \"rk3\""):
        config_from_dict(data)
    data = base()
    data["liquid"] = {"density": 919.0, "kinematic_viscosity": 7.0e-5, "time_step": 4.0e-4, "time_scheme": "ab2",
                      "viscosity_scheme": "crank_nicolson"}
    with pytest.raises(ConfigError, match=r"\[liquid\] viscosity_scheme = \"crank_nicolson\": needs time_scheme"):
        config_from_dict(data)
    data = base()
    data["output"] = {"record_start": 5.0}
    with pytest.raises(ConfigError, match=r"\[output\] record_start = 5.0: after the end of the run"):
        config_from_dict(data)


def test_file_errors(tmp_path):
    with pytest.raises(ConfigError, match="scene file 'air_5rmp' not found; did you mean 'air_5rpm'"):
        load_config("air_5rmp")
    bad = tmp_path / "bad.toml"
    bad.write_text("[drum\ndiameter = 1")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)


def test_config_reference_is_current():
    """docs/CONFIG.md is generated from the dataclasses; regenerate it when a key changes."""
    from pathlib import Path

    from warp_tumbler.config import reference_markdown

    doc = Path(__file__).resolve().parents[1] / "docs" / "CONFIG.md"
    assert doc.read_text() == reference_markdown(), "run: python -m warp_tumbler.config > docs/CONFIG.md"
