"""Multi-direct forcing of the sphere markers ([liquid] marker_forcing_passes, warp_tumbler/liquid.py),
in the seed's coupling (coupling = "seed"), whose P2 these tests take apart.

Each pass interpolates the field the previous passes left at the markers, forces, spreads on the
fluid share and applies; the spheres take back the sum over passes of what their markers gave the
liquid. CPU device, the towed sphere's smallest tube (d/h = 4, D = 4 d: 20 x 20 x 26 cells).
"""

import dataclasses

import numpy as np
import pytest
import warp as wp

from test_liquid import liquid_scene
from warp_tumbler import determinism
from warp_tumbler.config import ConfigError, config_from_dict
from warp_tumbler.drag import TowedSphere
from warp_tumbler.kernels import coupling as ck
from warp_tumbler.simulation import Simulation

CASE = TowedSphere(reynolds=0.5, cells_per_diameter=4.0, tube_ratio=4.0, travel=1.0, window=0.5, front_gap=4.0,
                   viscous_number=0.067, coupling="seed", marker_retraction=0.0, marker_passes=1)


def towed(device, passes: int) -> Simulation:
    """The towed sphere at rest liquid, before its first step, with `passes` marker passes."""
    case = dataclasses.replace(CASE, marker_passes=passes)
    sim = Simulation(config_from_dict(case.scene()), device=device, position=np.array(case.start_position()))
    sim.settle()
    return sim


def with_passes(cfg, passes: int):
    return dataclasses.replace(cfg, liquid=dataclasses.replace(cfg.liquid, marker_forcing_passes=passes))


def marker_slip(stepper) -> float:
    """rms over the sphere's markers of |U_target(X_m) - U(X_m)| / U, U(X_m) interpolated now."""
    m = stepper.sphere_markers
    stepper.ib.interpolate(velocity=stepper.fluid.velocity, markers=m, wall_omega=stepper.solver.wall_angular_velocity)
    slip = m.target_velocity.numpy().astype(np.float64) - m.velocity.numpy()
    return float(np.sqrt((slip**2).sum(axis=1).mean())) / CASE.speed


def test_marker_passes_are_validated():
    scene = CASE.scene()
    for bad in (0, 9, 1.5):
        scene["liquid"]["marker_forcing_passes"] = bad
        with pytest.raises(ConfigError, match="marker_forcing_passes"):
            config_from_dict(scene)
    assert config_from_dict(CASE.scene()).liquid.sphere_marker_passes == 1
    default = CASE.scene()
    for key in ("coupling", "marker_forcing_passes", "marker_retraction"):
        del default["liquid"][key]
    liquid = config_from_dict(default).liquid  # direct forcing with Breugem's (2012) two passes and 0.3 h
    assert (liquid.coupling, liquid.sphere_marker_passes, liquid.sphere_marker_retraction) == ("direct", 2, 0.3)


def test_one_pass_is_the_single_direct_forcing_bit_for_bit(device):
    """passes = 1 (the default) is the one documented pass (immersed_boundary.py's module doc) built from the
    ImmersedBoundary primitives: interpolate, F_m = rho_f (U_target - U(X_m))/dt, spread on the
    fluid share, apply; the reaction F_m dV_m times the landed share. Exactly equal arrays, after
    a few steps so the liquid moves (the change kept default behaviour bit for bit). On the CPU the
    atomics of one launch add in a fixed order; on CUDA the float atomics of spreading and the
    volume force add in arrival order, so there the liquid kernels run in Warp's run-to-run
    deterministic mode for this test (warp_tumbler/determinism.py)."""
    if wp.get_device(device).is_cuda:
        determinism.enable_deterministic("run_to_run")
        try:
            _one_pass_bit_for_bit(device)
        finally:
            determinism.enable_deterministic("off")
    else:
        _one_pass_bit_for_bit(device)


def _one_pass_bit_for_bit(device):
    sims = [towed(device, 1) for _ in range(2)]
    for sim in sims:
        sim.stepper.advance(2)
        st = sim.stepper
        st._mixture_into(st.fluid)
        st._volume_force(st.fluid, sim.state.velocity, sim.state.angular_velocity)
        st.ib.update_markers(markers=st.sphere_markers, position=sim.state.position, velocity=sim.state.velocity,
                             angular_velocity=sim.state.angular_velocity)
    st = sims[0].stepper
    st._sphere_marker_passes(st.fluid)
    ref, ib, m = sims[1].stepper, sims[1].stepper.ib, sims[1].stepper.sphere_markers
    ib.interpolate(velocity=ref.fluid.velocity, markers=m, wall_omega=ref.solver.wall_angular_velocity)
    ib.compute_marker_force(markers=m, density=ref.fluid_density, dt=ref.fluid_dt)
    force = ref.force
    for c in force.components:
        c.zero_()
    ib.spread(markers=m, force=force, fluid_only=True)
    ib.apply_force(velocity=ref.fluid.velocity, force=force, density=ref.fluid.density, dt=ref.fluid_dt)
    for solid, share in zip(ib.solid_fraction.components, ref.fluid_share.components):
        wp.launch(ck.fluid_fraction, dim=solid.shape, inputs=[solid], outputs=[share], device=device)
    ib.interpolate(velocity=ref.fluid_share, markers=m)
    ref.reaction_force.zero_()
    ref.reaction_torque.zero_()
    wp.launch(ck.marker_reaction_per_body, dim=m.count, device=device,
              inputs=[m.body, m.offset, m.force, m.weight, m.velocity],
              outputs=[ref.reaction_force, ref.reaction_torque])
    for a, b in zip(st.fluid.velocity.numpy(), ref.fluid.velocity.numpy()):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(st.reaction_force.numpy(), ref.reaction_force.numpy())
    np.testing.assert_array_equal(st.reaction_torque.numpy(), ref.reaction_torque.numpy())


def test_marker_slip_shrinks_geometrically_with_the_passes(device):
    """A sphere set moving at U in liquid at rest, one P2 forcing. A pass is a fixed linear map of
    the markers' slip s -> (I - A) s, A = interpolate . (rho_f/rho_face)(1 - alpha) . spread, so
    repeated passes shrink the slip geometrically, by the share r that one pass removes (measured
    r = 0.27: the landed marker sum at a marker, Roma's S <= 0.75 times the fluid share of the cut
    faces, times the delta's weight back at the marker). The test measures r from the first pass
    (slip after the volume part against after one pass), then asks that from 1 to N = 2, 4, 8
    passes the slip shrinks per pass by 1 - r on geometric average, to 0.03 (measured 0.730,
    0.733, 0.742: the slowest modes of A are a little slower than the uniform one), so that
    N = 4 leaves less than half the one-pass slip: reused forces, or a pass that does not
    re-interpolate, fail this."""
    slips = {}
    for passes in (1, 2, 4, 8):
        sim = towed(device, passes)
        st = sim.stepper
        st._mixture_into(st.fluid)
        if passes == 1:
            st._volume_force(st.fluid, sim.state.velocity, sim.state.angular_velocity)
            st.ib.update_markers(markers=st.sphere_markers, position=sim.state.position, velocity=sim.state.velocity,
                                 angular_velocity=sim.state.angular_velocity)
            before = marker_slip(st)
            sim = towed(device, passes)
            st = sim.stepper
            st._mixture_into(st.fluid)
        st.force_to_spheres(st.fluid)
        slips[passes] = marker_slip(st)
    shrink = 1.0 - slips[1] / before  # r, the share one pass removes
    assert 0.1 < shrink < 0.9
    for passes in (2, 4, 8):  # per pass, the geometric mean of the contraction is 1 - r
        assert abs((slips[passes] / slips[1]) ** (1.0 / (passes - 1)) - (1.0 - shrink)) < 0.03
    assert slips[1] > slips[2] > slips[4] > slips[8]
    assert slips[4] < 0.5 * slips[1]


def test_three_passes_hand_the_summed_reaction_back_to_the_spheres(device):
    """Newton's third law with N = 3 (test_liquid.py's momentum test, the same scene): two spheres
    moving in liquid at rest, one P2 forcing (volume part, then three marker passes) and one P3 fit,
    without the fluid solve. The spheres take back the sum over passes of what their markers gave
    the liquid, so the grid's total momentum is still the spheres' initial momentum to float32
    round-off (1e-5 relative); the extra passes pushed more liquid than one pass did."""
    base = liquid_scene(count=2, drum_diameter=0.06, drum_width=0.03, rpm=0.0, gravity=(0.0, 0.0, 0.0), coupling="seed")
    position = np.array([[-0.012, 0.0, 0.015], [0.012, 0.003, 0.015]])
    velocity = np.array([[0.05, 0.01, 0.0], [-0.02, 0.0, 0.03]])
    pushed = {}
    for passes in (1, 3):
        sim = Simulation(with_passes(base, passes), device=device, position=position, velocity=velocity)
        st = sim.stepper
        assert st.marker_passes == passes
        fluid = st.fluid_states[0]
        st._mixture_into(fluid)
        st.force_to_spheres(fluid)
        pushed[passes] = st.reaction_force.numpy().astype(np.float64)
        st.rigidify(fluid)
        mass = st.ib.moments.numpy()[:, 0, :]
        expected = np.sum(mass * velocity, axis=0)
        np.testing.assert_allclose(st.grid_momentum(), expected, rtol=1e-5, atol=1e-5 * np.abs(expected).max())
    along = {n: np.sum(p * velocity, axis=1) for n, p in pushed.items()}
    assert np.all(along[3] > 1.2 * along[1]) and np.all(along[1] > 0.0)


def test_three_passes_capture_and_replay_like_eager_launches(device):
    """The passes are a Python loop of launches at capture time: a captured block replays what the
    same launches issued eagerly give (CPU: exactly; atomics in a fixed order)."""
    fields = []
    for use_graph in (True, False):
        sim = towed(device, 3)
        sim.stepper.use_graph = use_graph
        sim.stepper.advance(2)
        fields.append([c.numpy() for c in sim.stepper.fluid.velocity.components]
                      + [sim.stepper.forcing_impulse.numpy()])
    for a, b in zip(*fields):
        if device == "cpu":
            np.testing.assert_array_equal(a, b)
        else:
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-7)
