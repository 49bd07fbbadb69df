"""Direct forcing, the default coupling ([liquid] coupling = "direct", warp_tumbler/liquid.py):
the markers drive the predicted liquid, the spheres move by Newton-Euler with the change of the
liquid's momentum inside them (Kempe & Froehlich 2012). CPU device, coarse grids; the convergence
in dt and h at d/h 6-16 is a GPU benchmark (docs/COUPLING.md, benchmarks/bench_ten_cate.py)."""

import numpy as np
import pytest

from test_liquid import liquid_scene
from warp_tumbler.config import ConfigError
from warp_tumbler.settling import (RELEASE_HEIGHT, TEN_CATE_CASES, abraham_terminal_speed, settle_in_container,
                                   settling_container_scene)
from warp_tumbler.simulation import Simulation


def test_defaults_are_breugems_and_the_seed_stays_selectable():
    """Direct forcing is the default with Breugem's (2012) two passes and 0.3 h retraction; the seed's
    coupling keeps its one pass on the surface; body retraction belongs to the seed's fit only."""
    direct, seed = liquid_scene().liquid, liquid_scene(coupling="seed").liquid
    assert (direct.coupling, direct.sphere_marker_passes, direct.sphere_marker_retraction) == ("direct", 2, 0.3)
    assert (seed.coupling, seed.sphere_marker_passes, seed.sphere_marker_retraction) == ("seed", 1, 0.0)
    assert liquid_scene(marker_forcing_passes=3, marker_retraction=0.1).liquid.sphere_marker_passes == 3
    with pytest.raises(ConfigError, match=r"\[liquid\] body_retraction = 0.5: only for coupling = \"seed\""):
        liquid_scene(body_retraction=0.5)
    with pytest.raises(ConfigError, match="coupling"):
        liquid_scene(coupling="hybrid")


def test_ten_cates_reference_speeds_are_the_unbounded_terminal_speeds():
    """ten Cate's tabulated speeds (TEN_CATE_CASES) are u_inf, the terminal speed in an unbounded
    liquid from Abraham's drag law, not peaks measured in their box: the law gives each to within
    half a unit of the table's last digit (0.5 mm/s; it gives 38.3, 59.9, 90.6, 128.4 mm/s). So a
    simulated peak in the box is reported as a ratio to u_inf (settle_in_container's
    peak_over_terminal), not as an error against a measurement."""
    for case in TEN_CATE_CASES.values():
        assert abs(abraham_terminal_speed(case) - case.terminal_speed) <= 5.0e-4, case.name
    # and the bisection is the drag law's root: drag = buoyant weight at the returned speed
    e4 = TEN_CATE_CASES["E4"]
    speed = abraham_terminal_speed(e4)
    reynolds = e4.fluid_density * speed * 0.015 / e4.viscosity
    drag = 0.5 * e4.fluid_density * speed**2 * np.pi / 4 * 0.015**2 * 24 / 9.06**2 * (1 + 9.06 / reynolds**0.5) ** 2
    assert drag == pytest.approx((1120.0 - e4.fluid_density) * 9.81 * np.pi / 6 * 0.015**3, rel=1e-9)


def test_spheres_take_back_what_their_markers_gave_and_the_inside_liquid_returns(device):
    """Momentum across the interface, one forcing (all passes) and one Newton-Euler step without the
    fluid solve, two spheres moving in liquid at rest, no gravity, far from the drum's wall (so its
    markers see liquid at rest and push nothing). The grid gains what the markers delivered, dt sum
    F_m dV_m; each sphere loses that and gains back the change of the liquid's momentum inside it,
    so grid + spheres - inside liquid keeps the spheres' initial momentum to float32 round-off
    (1e-5 relative). A dropped or doubled part (markers' reaction, inside liquid) breaks it by >10%:
    the inside liquid's change is about a third of what the markers gave (measured)."""
    cfg = liquid_scene(count=2, drum_diameter=0.06, drum_width=0.03, rpm=0.0, gravity=(0.0, 0.0, 0.0))
    position = np.array([[-0.012, 0.0, 0.015], [0.012, 0.003, 0.015]])
    velocity = np.array([[0.05, 0.01, 0.0], [-0.02, 0.0, 0.03]])
    sim = Simulation(cfg, device=device, position=position, velocity=velocity)
    st = sim.stepper
    assert st.direct
    fluid = st.fluid_states[0]
    st._mixture_into(fluid)
    st.force_to_surfaces(fluid)
    st.move_spheres(fluid)
    mass = sim.model.particle_mass_host.astype(np.float64)[:, None]
    spheres = (mass * sim.state.velocity.numpy().astype(np.float64)).sum(axis=0)
    inside = st.inner_momentum.numpy()[:, 0, :].sum(axis=0)
    initial = (mass * velocity).sum(axis=0)
    total = st.grid_momentum() + spheres - inside
    np.testing.assert_allclose(total, initial, rtol=1e-5, atol=1e-5 * np.abs(initial).max())
    delivered = st.fluid_dt * st.reaction_force.numpy().astype(np.float64)
    assert np.all(np.sum(delivered * velocity, axis=1) > 0.0)  # the markers pushed the liquid along
    assert 0.1 * np.abs(delivered).max() < np.abs(st.inner_momentum.numpy()[:, 0, :]).max() < np.abs(delivered).max()


def speed_at(result, time):
    assert result["time"][0] <= time <= result["time"][-1]  # read between two snapshots, never held at the last
    return float(np.interp(time, result["time"], result["speed"]))


# settling_container_scene rounds a duration to whole snapshot intervals (0.014-0.038 s here): from
# 0.185 s that keeps the snapshot after 0.18 s (speed_at checks it is there), so the speed read at
# 0.18 s is the one of a longer run, bit for bit
READ_DURATION = 0.185


def test_settling_speed_converges_as_the_fluid_step_shrinks(device):
    """ten Cate's E3 (a nylon sphere 1.16 times as dense as the oil, Re 12 at its peak) settling in
    the closed container at d/h = 4: the speed 0.18 s after release at nu dt/h^2 = 0.08, 0.04, 0.02.
    The answer must converge as dt -> 0: it moves one way (smaller steps enforce no-slip better:
    slower), and each halving of the step moves it less than 0.8 times the previous one (first order
    would be 0.5; measured 0.60). Bound on the size, 15% from 0.08 to 0.02 (measured 10.4%): the
    slip the projection leaves each step is O(nu dt/h^2) of the sphere's speed times the share h/d
    of its forced shell, so here, at d/h = 4 and in the accelerating phase, it is large; at the oil
    drum's d/h = 10 the peak speed moves 0.86% from nu dt/h^2 = 0.1 to 0.01, where the seed's
    coupling moves it 23% (H100, docs/COUPLING.md)."""
    case = TEN_CATE_CASES["E3"]
    numbers = (0.08, 0.04, 0.02)
    runs = [settle_in_container(case, device=device, cells_per_diameter=4.0, viscous_number=number,
                                duration=READ_DURATION) for number in numbers]
    for r, number in zip(runs, numbers):
        assert r["viscous_number"] == pytest.approx(number, rel=1e-3)
    speeds = [speed_at(r, 0.18) for r in runs]
    assert speeds[-1] > 0.3 * case.terminal_speed  # it is settling, well past the start
    first, second = speeds[0] - speeds[1], speeds[1] - speeds[2]
    assert first > 0.0 and second > 0.0
    assert second < 0.8 * first
    assert speeds[0] / speeds[2] - 1.0 < 0.15


def test_rk3_settling_speed_barely_moves_with_a_four_times_larger_step(device):
    """The same E3 settling at d/h = 4 with RK3 (the forcing and the spheres' Newton-Euler step in
    each of its three stages): the speed 0.18 s after release at nu dt/h^2 = 0.16 and 0.04 differs
    by less than 3% (measured 1.8%; 0.16 -> 0.08 -> 0.04 -> 0.02: 0.04509, 0.04476, 0.04429,
    0.04396 m/s), where Euler moves 10.4% from 0.08 to 0.02 (the test above) and lies 6% above
    RK3's answer at 0.02 even there (Euler 0.0460 m/s, its Richardson limit 0.0433).

    In ten Cate's own container, [liquid] container = "box" (a square of side D where the drum is
    the inscribed cylinder of diameter D), the side walls are further off in the corners'
    directions, so the sphere meets less wall drag and settles faster, but only by a share of the
    whole wall effect at d/D = 0.15 (measured +0.6% at nu dt/h^2 0.04; bound 5%)."""
    case = TEN_CATE_CASES["E3"]
    rk3 = {"time_scheme": "rk3", "cfl_number": 1.7}
    runs = {(number, container): settle_in_container(case, device=device, cells_per_diameter=4.0,
                                                     viscous_number=number, duration=READ_DURATION,
                                                     liquid={**rk3, "container": container})
            for number, container in ((0.16, "drum"), (0.04, "drum"), (0.16, "box"))}
    speeds = {key: speed_at(r, 0.18) for key, r in runs.items()}
    assert speeds[0.04, "drum"] > 0.3 * case.terminal_speed
    assert abs(speeds[0.16, "drum"] / speeds[0.04, "drum"] - 1.0) < 0.03, speeds
    box, drum = runs[0.16, "box"]["grid"], runs[0.16, "drum"]["grid"]
    assert box[2] == drum[2] and box[0] < drum[0]  # the same h; the box has no margin around the drum
    assert 0.0 < speeds[0.16, "box"] / speeds[0.16, "drum"] - 1.0 < 0.05, speeds


def test_crank_nicolson_viscosity_in_the_coupling_converges_and_costs_step_consistency(device):
    """E3 at d/h = 4 with RK3 and the viscous term Crank-Nicolson ([liquid] viscosity_scheme; the
    markers force u~ before the implicit correction, Uhlmann 2005): at nu dt/h^2 = 0.04 the speed
    0.18 s after release lies within 1% of explicit RK3's (measured +0.4%: the two schemes meet as
    dt -> 0). The fluid step moves it more than explicit RK3's 1.8% from 0.04 to 0.16 (measured
    +3.8%: the correction leaves a slip at the markers of order nu dt/h^2 of the stage's change of
    velocity): a regression band of 6%, which fails if that slip grows."""
    case = TEN_CATE_CASES["E3"]
    rk3 = {"time_scheme": "rk3", "cfl_number": 1.7}
    speeds = {(number, scheme): speed_at(settle_in_container(case, device=device, cells_per_diameter=4.0,
                                                             viscous_number=number, duration=READ_DURATION,
                                                             liquid={**rk3, "viscosity_scheme": scheme}), 0.18)
              for number, scheme in ((0.04, "explicit"), (0.04, "crank_nicolson"), (0.16, "crank_nicolson"))}
    assert speeds[0.04, "explicit"] > 0.3 * case.terminal_speed
    assert abs(speeds[0.04, "crank_nicolson"] / speeds[0.04, "explicit"] - 1.0) < 0.01, speeds
    assert 0.0 < speeds[0.16, "crank_nicolson"] / speeds[0.04, "crank_nicolson"] - 1.0 < 0.06, speeds


@pytest.mark.xfail(strict=True, reason="three or more marker passes blow up with RK3 in a dense bed at d/h 4 "
                   "(test_liquid_tiny at 30 rpm: three passes at about 0.2 s, four at 0.04 s, the spheres' "
                   "angular velocities growing first); two passes (the default) run, so do three with Euler, "
                   "and three or four at d/h 6; not traced further")
def test_three_marker_passes_stay_finite_in_a_dense_bed(tmp_path, device):
    """test_liquid_tiny (12 spheres in a 20 mm drum at 30 rpm, d/h 4) with RK3 and
    marker_forcing_passes = 3 for 0.3 s: the run should finish as it does with two passes."""
    from warp_tumbler.cli import main
    from warp_tumbler.config import builtin_scene_path

    text = builtin_scene_path("test_liquid_tiny").read_text()
    text = text.replace("[liquid]", "[liquid]\ntime_scheme = \"rk3\"\ncfl_number = 1.7\nmarker_forcing_passes = 3", 1)
    scene = tmp_path / "three_passes.toml"
    scene.write_text(text.replace("duration = 0.04", "duration = 0.3"))
    assert main(["simulate", str(scene), "--device", device, "--out", str(tmp_path / "three.h5"), "--quiet"]) == 0


def test_rk3_first_stages_solved_looser_keep_the_answer_for_fewer_iterations(device):
    """[liquid] pressure_stage_tolerance: RK3's first two pressure solves to 1e-2, the last to
    pressure_tolerance (1e-4 here), so each step still ends as divergence-free. E3 at d/h 4,
    nu dt/h^2 0.16: the speed 0.18 s after release moves by less than 1e-4 of itself (measured
    4e-5) and a step takes fewer pressure iterations (measured 14.7 -> 10.4 per step)."""
    case = TEN_CATE_CASES["E3"]
    results = {}
    for stage_tolerance in (None, 1e-2):
        liquid = {"time_scheme": "rk3", "cfl_number": 1.7, "pressure_tolerance": 1e-4,
                  **({"pressure_stage_tolerance": stage_tolerance} if stage_tolerance else {})}
        cfg = settling_container_scene(case, cells_per_diameter=4.0, viscous_number=0.16, duration=0.2, liquid=liquid)
        sim = Simulation(cfg, device=device, position=np.array([[0.0, 0.0, RELEASE_HEIGHT]]))
        sim.settle()
        times, speeds = [], []
        sim.run(on_snapshot=lambda s: (times.append(float(s["time"])), speeds.append(float(-s["velocity"][0, 2]))))
        steps = round(times[-1] / sim.plan.fluid_dt)
        results[stage_tolerance] = (float(np.interp(0.18, times, speeds)), sim.stepper.pressure_stats().total_iterations / steps)
    (speed, iterations), (loose_speed, loose_iterations) = results[None], results[1e-2]
    assert speed > 0.3 * case.terminal_speed
    assert abs(loose_speed / speed - 1.0) < 1e-4, results
    assert loose_iterations < 0.85 * iterations, results


def test_a_liquid_run_recorded_before_the_coupling_key_resumes_with_the_seeds():
    """Run files written before [liquid] coupling existed ran the seed's coupling; their recorded
    scene reads as that on --resume (a direct-forcing resume would miss its checkpoint state), and a
    scene that names its coupling, or has no liquid, is read as it is."""
    from warp_tumbler.config import config_to_dict
    from warp_tumbler.run_file import recorded_scene

    old = config_to_dict(liquid_scene())
    del old["liquid"]["coupling"]
    assert recorded_scene(old)["liquid"]["coupling"] == "seed"
    assert "coupling" not in old["liquid"]  # the record itself is not changed
    new = config_to_dict(liquid_scene())
    assert recorded_scene(new)["liquid"]["coupling"] == "direct"
    dry = {k: v for k, v in new.items() if k != "liquid"}
    assert recorded_scene(dry) == dry
