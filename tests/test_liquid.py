"""The liquid-immersed tumbler: spheres, liquid and drum coupled (warp_tumbler/liquid.py).

CPU device, coarse grids: each test names the physics it checks and why its bound is what it is.
"""

import h5py
import numpy as np
import pytest

from warp_tumbler.cli import main
from warp_tumbler.config import ConfigError, config_from_dict, load_config
from warp_tumbler.simulation import Simulation


def liquid_scene(*, count=0, diameter=0.01, drum_diameter=0.04, drum_width=0.012, rpm=30.0, nu=1.0e-3,
                 cells_per_diameter=4.0, time_step=5.0e-4, duration=0.15, interval=0.05, gravity=(0.0, -9.81, 0.0),
                 **liquid):
    """A small drum scene; `liquid`: more [liquid] keys."""
    return config_from_dict({
        "scene": {"name": "liquid_test", "gravity": list(gravity)},
        "drum": {"diameter": drum_diameter, "width": drum_width, "rotation_rpm": rpm, "spin_up_time": 0.0},
        "particles": {"count": count, "diameter": diameter, "density": 2490.0},
        "fill": {"settle": False},
        "contact": {"stiffness_normal": 2.0e4},
        "liquid": {"density": 1000.0, "kinematic_viscosity": nu, "cells_per_diameter": cells_per_diameter,
                   "margin_cells": 2, "time_step": time_step, **liquid},
        "run": {"duration": duration}, "output": {"snapshot_interval": interval}})


def polar(sim, plane):
    """(r, u_theta, u_r) on the mid-plane of the run's grid, as (ny, nx) arrays."""
    g = sim.stepper.grid
    nx, ny, _ = g.shape
    x = g.origin[0] + g.spacing * (np.arange(nx) + 0.5)
    y = g.origin[1] + g.spacing * (np.arange(ny) + 0.5)
    X, Y = np.meshgrid(x, y)
    r = np.hypot(X, Y)
    safe = np.maximum(r, 1e-12)
    return r, (-Y * plane[..., 0] + X * plane[..., 1]) / safe, (X * plane[..., 0] + Y * plane[..., 1]) / safe


def test_particle_free_drum_spins_up_to_rigid_rotation(device):
    """A liquid drum (nu = 1e-3 m^2/s, spin-up time R^2/(j1^2 nu) = 0.03 s) started impulsively
    turns rigidly after 0.15 s: everywhere inside r < R - 2h, |u_theta - Omega r| and |u_r| below
    1e-3 Omega R (measured 4e-7: the cylinder's body forcing and markers and the turning end plates
    all agree on Omega x r, so rigid rotation is an exact discrete steady state)."""
    cfg = liquid_scene()
    sim = Simulation(cfg, device=device)
    sim.settle()
    snaps = []
    sim.run(on_snapshot=snaps.append)
    omega, radius, h = cfg.drum.angular_velocity, cfg.drum.radius, sim.stepper.grid.spacing
    r, u_theta, u_r = polar(sim, snaps[-1]["liquid_velocity_midplane"])
    inside = r < radius - 2.0 * h
    assert np.abs(u_theta - omega * r)[inside].max() < 1e-3 * omega * radius
    assert np.abs(u_r)[inside].max() < 1e-3 * omega * radius
    # and it did spin up from rest: the first snapshot after the start is far from rigid
    r, u_theta, _ = polar(sim, snaps[1]["liquid_velocity_midplane"])
    assert np.abs(u_theta - omega * r)[inside].max() > 1e-3 * omega * radius or snaps[1]["time"] > 0.1


@pytest.mark.parametrize("body_retraction", [0.0, 0.5])
def test_coupling_hands_the_markers_reaction_back_to_the_spheres(device, body_retraction):
    """Newton's third law across the interface. Two spheres moving in liquid at rest, drum at rest,
    no gravity: one forcing pass (P2: volume part, then markers on the fluid share) and one rigid
    fit (P3) with the fluid solve left out. The volume part puts each sphere's forced body (its
    alpha-weighted grid mass m_s) at its velocity on the grid; the markers then push liquid along,
    and the spheres give exactly that back, so liquid plus spheres still hold the spheres' initial
    momentum, to float32 round-off (1e-5 relative), while the spheres have slowed. A sphere counts as
    m_s / f_m: with [liquid] body_retraction the forced ball of radius r - delta carries the share
    f_m = ((r - delta)/r)^3 of its mass (f_I = f_m ((r - delta)/r)^2 of its inertia), and P3 moves
    the whole sphere by f_m (f_I) of the fitted change (1 without retraction). The seed's coupling
    (tests/test_direct_forcing.py has the default's)."""
    cfg = liquid_scene(count=2, drum_diameter=0.06, drum_width=0.03, rpm=0.0, gravity=(0.0, 0.0, 0.0),
                       body_retraction=body_retraction, coupling="seed")
    position = np.array([[-0.012, 0.0, 0.015], [0.012, 0.003, 0.015]])
    velocity = np.array([[0.05, 0.01, 0.0], [-0.02, 0.0, 0.03]])
    sim = Simulation(cfg, device=device, position=position, velocity=velocity)
    st = sim.stepper
    fluid = st.fluid_states[0]
    st._mixture_into(fluid)
    st.force_to_spheres(fluid)
    st.rigidify(fluid)
    moments = st.ib.moments.numpy().astype(float)
    mass = moments[:, 0, :]  # per sphere, per axis: sum of alpha rho_face h^3 [kg]
    coupling = moments[:, 1:4, :]  # B_a = sum over a-faces of alpha rho_face h^3 (d x e_a) [kg m]
    after = sim.state.velocity.numpy().astype(float)
    spin = sim.state.angular_velocity.numpy().astype(float)
    radius, h = 0.5 * cfg.particles.diameter, st.grid.spacing
    share = ((radius - body_retraction * h) / radius) ** 3
    inertia_share = share * ((radius - body_retraction * h) / radius) ** 2
    np.testing.assert_allclose(st.forced_mass_share.numpy(), share, rtol=1e-6)
    np.testing.assert_allclose(st.forced_inertia_share.numpy(), inertia_share, rtol=1e-6)
    expected = np.sum(mass / share * velocity, axis=0)
    # the part of the spheres off the grid: (1/f_m - 1) m_s U, and the fit's small U-Omega coupling
    # on the discrete faces, B_a . Omega, scaled like the spin it comes with (1/f_I - 1)
    off_grid = (1.0 / share - 1.0) * mass * after + (1.0 / inertia_share - 1.0) * np.einsum("sak,sk->sa", coupling, spin)
    total = st.grid_momentum() + off_grid.sum(axis=0)
    np.testing.assert_allclose(total, expected, rtol=1e-5, atol=1e-5 * np.abs(expected).max())
    pushed = st.reaction_force.numpy()
    assert np.all(np.sum(pushed * velocity, axis=1) > 0.0)  # the markers pushed the liquid along
    assert np.all(np.linalg.norm(after, axis=1) < np.linalg.norm(velocity, axis=1))


def test_body_retraction_is_validated(device):
    """The key and the forced radius it leaves are checked, and the error names them."""
    with pytest.raises(ConfigError, match=r"\[liquid\] body_retraction = 2.5"):
        liquid_scene(body_retraction=2.5, coupling="seed")
    cfg = liquid_scene(count=1, cells_per_diameter=3.0, gravity=(0.0, 0.0, 0.0), body_retraction=1.2, coupling="seed")
    with pytest.raises(ConfigError, match=r"body_retraction = 1.2 .* forced radius of 0.4\d cells; it must stay at least 0.5"):
        Simulation(cfg, device=device, position=np.array([[0.0, 0.0, 0.006]]))  # the test device: a GPU machine may have no CPU compiler


def test_liquid_run_file_has_the_midplane_and_solver_record(tmp_path, device):
    """`simulate` on a liquid scene records the mid-plane velocity (with where it lies), the
    pressure solver's iterations and residual, and opens in the XDMF writer's terms."""
    out = tmp_path / "liquid.h5"
    assert main(["simulate", "test_liquid_tiny", "--device", device, "--out", str(out), "--quiet"]) == 0
    cfg = load_config("test_liquid_tiny")
    with h5py.File(out, "r") as f:
        s = f["snapshots"]
        plane = s["liquid_velocity_midplane"]
        assert plane.shape[0] == len(s["time"]) == 5 and plane.shape[-1] == 3
        assert plane.attrs["spacing"] == pytest.approx(f["scene"].attrs["grid_spacing"])
        assert plane.attrs["origin"][2] == pytest.approx(0.5 * cfg.drum.width)
        assert np.isfinite(plane[:]).all() and np.abs(plane[-1]).max() > 0.0
        assert (s["pressure_iterations"][1:] > 0).all()
        assert (s["pressure_residual"][1:] <= cfg.liquid.pressure_tolerance).all()
        # the run's worst fluid dt / limit so far: sticky, so never falling; a finished run stayed below 1
        ratio = s["fluid_worst_step_ratio"][1:]
        assert (np.diff(ratio) >= 0.0).all() and 0.0 < ratio[-1] < 1.0
        # the full state at the end: every DEM and liquid array, at the last snapshot's time
        c = f["checkpoint"]
        assert c.attrs["written"] == 1 and c.attrs["time"] == pytest.approx(s["time"][-1])
        np.testing.assert_array_equal(c["dem/position"][:].astype("f4"), s["position"][-1])
        nx, ny, nz = f["scene"].attrs["grid_shape"]
        assert c["liquid/velocity_x"].shape == (nx + 1, ny, nz) and c["liquid/pressure"].shape == (nx, ny, nz)
    assert (tmp_path / "liquid.xdmf").exists()


def test_oil_scenes_plan_whole_steps():
    """The seed's oil scenes: oil numbers, d/h near 10, the fluid step filled by whole DEM
    substeps and snapshots on block ends."""
    from warp_tumbler.scene import fluid_grid_for
    from warp_tumbler.plan import plan_run

    for rpm in (2, 5, 20):
        cfg = load_config(f"oil_{rpm}rpm")
        assert (cfg.liquid.density, cfg.liquid.kinematic_viscosity) == (919.0, 7.0e-5)
        grid = fluid_grid_for(cfg)
        assert cfg.particles.diameter / grid.spacing == pytest.approx(10.0, rel=0.02)
        assert grid.shape[2] * grid.spacing == pytest.approx(cfg.drum.width)
        plan = plan_run(cfg)
        assert plan.fluid_dt == pytest.approx(plan.substeps_per_fluid_step * plan.dt)
        assert plan.fluid_dt <= cfg.liquid.time_step
        assert plan.snapshot_interval == pytest.approx(cfg.output.snapshot_interval, rel=1e-6)
