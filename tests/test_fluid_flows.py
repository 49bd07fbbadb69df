"""Liquid solver against known flows: operator order, a manufactured no-slip flow (space and time
order), the steady flow under a rotating end plate, a stratified liquid at rest, stability limits,
and graph capture of a whole step. On the ``device`` fixture (the CPU unless
WARP_TUMBLER_TEST_DEVICE is set), 48x48x6 to 32^3 grids."""

import math

import numpy as np
import pytest
import warp as wp

import fluid_helpers as fh
from warp_tumbler.fluid import FluidModel, FluidSolver, FluidStabilityError, stage_starts
from warp_tumbler.fluid_grid import FaceField, FluidGrid
from warp_tumbler.pressure_solver import PressureOptions

AMPLITUDE = 0.3  # manufactured flow: |u| up to ~1.4 m/s in the unit box
OMEGA = 20.0  # [rad/s] its time modulation T(t) = 1 + 0.5 sin(OMEGA t)


def unit_box_solver(n, *, device, scheme="euler", tolerance=1e-7, cfl_number=0.5, viscosity_scheme="explicit",
                    viscosity_scale=1.0):
    grid = FluidGrid(shape=(n, n, n), spacing=1.0 / n)
    model = FluidModel(grid=grid, gravity=(0.0, 0.0, 0.0), time_scheme=scheme, cfl_number=cfl_number,
                       viscosity_scheme=viscosity_scheme, viscous_tolerance=1e-6,
                       pressure=PressureOptions(tolerance=tolerance))
    solver = FluidSolver(model, device=device)
    x = grid.cell_centres()
    states = [solver.state(density=fh.box_density(*x), viscosity=fh.box_viscosity(*x, viscosity_scale)) for _ in range(2)]
    return grid, solver, states


def interior(a, axis):
    """The faces of component ``axis`` off the walls."""
    return np.take(a, range(1, a.shape[axis] - 1), axis=axis)


@pytest.mark.parametrize("n", [16])
def test_momentum_operator_second_order(n, device):
    """G = -div(rho u u) + div(mu (grad u + grad u^T)) with variable rho (ratio 2.7) and mu (ratio 3):
    the discrete operator on a smooth field converges to the exact one at second order in the max
    norm over all interior faces (walls included). Measured rates 3.6 -> 3.9 error ratios (8/16/32);
    asserted: error ratio >= 3.5 from n to 2n (order >= 1.8)."""
    errors = []
    for m in (n, 2 * n):
        grid, solver, (state_in, state_out) = unit_box_solver(m, device=device)
        state_in.velocity.assign([fh.box_flow(a, *grid.face_centres(a)).astype(np.float32) for a in range(3)])
        solver.advance_momentum(state_in=state_in, state_out=state_out, dt=1.0)  # p = 0, g = 0, rho^{n+1} = rho^n
        rho_cells = fh.box_density(*grid.cell_centres())
        worst = 0.0
        for axis in range(3):
            r = np.moveaxis(rho_cells, axis, 0)
            rho_face = np.moveaxis(0.5 * (r[1:] + r[:-1]), 0, axis)
            u_old = fh.box_flow(axis, *grid.face_centres(axis))
            g_discrete = rho_face * (interior(state_out.velocity.components[axis].numpy(), axis) - interior(u_old, axis))
            _, advective, viscous = fh.momentum_terms(axis, *[interior(c, axis) for c in grid.face_centres(axis)])
            g_exact = viscous - advective
            worst = max(worst, np.abs(g_discrete - g_exact).max() / np.abs(g_exact).max())
        errors.append(worst)
    assert errors[0] / errors[1] >= 3.5, errors


def run_box_flow(n, *, scheme, dt, steps, device, tolerance=1e-7, cfl_number=0.5, omega=OMEGA, viscosity_scheme="explicit",
                 viscosity_scale=1.0):
    """March the manufactured flow from its exact (discretely solenoidal) initial field; the forcing
    is one of the explicit terms, evaluated at each stage's start (t_n; RK3 also t_n + 8/15 dt and
    t_n + 2/3 dt)."""
    grid, solver, (state, scratch) = unit_box_solver(n, scheme=scheme, tolerance=tolerance, cfl_number=cfl_number,
                                                     viscosity_scheme=viscosity_scheme, viscosity_scale=viscosity_scale,
                                                     device=device)
    forcing = fh.BoxFlowForcing(grid, amplitude=AMPLITUDE, omega=omega, viscosity_scale=viscosity_scale)
    state.velocity.assign([f.astype(np.float32) for f in fh.box_flow_discrete_curl(grid, AMPLITUDE * forcing.time_factor(0.0)[0])])
    starts = stage_starts(solver.stages)
    stage_forces = [FaceField.zeros(grid, device=device) for _ in starts]

    def force_of_step(k):
        def at(start):
            field = stage_forces[starts.index(start)]
            field.assign(forcing.force((k + start) * dt))
            return field
        return at

    for k in range(steps):
        solver.step(state_in=state, state_out=scratch, dt=dt, force=force_of_step(k))
        state, scratch = scratch, state
    report = solver.raise_if_unstable()
    assert report.worst_ratio <= 1.0
    return grid, state, forcing.exact(steps * dt)


def test_manufactured_flow_second_order_in_space(device):
    """Forced, time-modulated 3D flow in a no-slip box (every wall at rest), variable rho and mu,
    AB2 with dt proportional to h (so the O(dt^2) time error also falls as h^2). Max-norm velocity
    error after 0.04 s: rate >= 1.8 from 16^3 to 32^3 (measured 1.93-1.99 with Euler at dt ~ h^2;
    the no-slip ghost has an O(1) truncation error in the wall layer, which still gives O(h^2)
    globally -- this test is where that would show)."""
    errors = []
    for n, dt in ((16, 0.002), (32, 0.001)):
        _, state, exact = run_box_flow(n, scheme="ab2", dt=dt, steps=int(round(0.04 / dt)), device=device)
        errors.append(max(np.abs(state.velocity.components[a].numpy() - exact[a]).max() for a in range(3)) / max(np.abs(e).max() for e in exact))
    rate = math.log2(errors[0] / errors[1])
    assert rate >= 1.8, (errors, rate)


@pytest.mark.parametrize("scheme, order, dts, omega", [
    ("euler", 1.0, (0.003, 0.0015, 0.00075), OMEGA),
    ("ab2", 2.0, (0.003, 0.0015, 0.00075), OMEGA),
    # RK3's error at those steps is below float32 round-off (changes of 1.4e-6 |u|): larger steps
    # (Courant number up to 0.4, inside its limit) and a faster modulation bring it out
    ("rk3", 3.0, (0.012, 0.006, 0.003), 100.0),
])
def test_time_error_shrinks_at_scheme_order(scheme, order, dts, omega, device):
    """Same flow on a fixed 16^3 grid to t = 0.048 s with three steps a factor 2 apart: the change
    between successive halvings (Richardson, so the space error cancels) falls by 2^order. Measured
    0.98-0.99 (Euler), 1.95-2.01 (AB2) and 3.07 (RK3, the velocity third order with a projection
    per stage); asserted within 0.2 of the order. Solver tolerance 1e-7 keeps the projection's
    error far below the smallest change (~2e-5 of |u| for AB2)."""
    runs = []
    for dt in dts:
        _, state, _ = run_box_flow(16, scheme=scheme, dt=dt, steps=int(round(0.048 / dt)), omega=omega,
                                   cfl_number=1.7, device=device)
        runs.append([c.numpy().astype(np.float64) for c in state.velocity.components])
    changes = [max(np.abs(a - b).max() for a, b in zip(runs[i], runs[i + 1])) for i in range(2)]
    rate = math.log2(changes[0] / changes[1])
    assert abs(rate - order) <= 0.2, (changes, rate)


def test_crank_nicolson_viscosity_converges_to_the_explicit_solution_at_the_schemes_order(device):
    """The manufactured flow with 20 times the viscosity (nu up to 0.78 m^2/s; explicit RK3's
    viscous limit 1.05 ms on 16^3): explicit RK3 at 0.6 ms as the reference, then RK3 and Euler with
    Crank-Nicolson viscosity at 24, 12 and 6 ms, 6 to 23 times past that limit. Their distance
    from the reference falls at the order of the scheme with implicit viscosity, 2 (Rai & Moin's
    RK3-CN) and 1: measured 2.00 and 1.98, 0.93 and 0.98; asserted within 0.2 (RK3) and 0.15
    (Euler's first halving is still 0.93), so the implicit part converges to the same discrete
    operator as the explicit one."""
    kwargs = dict(omega=50.0, cfl_number=1.7, viscosity_scale=20.0, device=device)
    _, reference, _ = run_box_flow(16, scheme="rk3", dt=0.0006, steps=80, **kwargs)
    reference = [c.numpy().astype(np.float64) for c in reference.velocity.components]
    for scheme, order, tolerance in (("rk3", 2.0, 0.2), ("euler", 1.0, 0.15)):
        distances = []
        for dt in (0.024, 0.012, 0.006):
            _, state, _ = run_box_flow(16, scheme=scheme, dt=dt, steps=int(round(0.048 / dt)),
                                       viscosity_scheme="crank_nicolson", **kwargs)
            distances.append(max(np.abs(c.numpy() - r).max() for c, r in zip(state.velocity.components, reference)))
        rates = [math.log2(distances[i] / distances[i + 1]) for i in range(2)]
        assert all(abs(rate - order) <= tolerance for rate in rates), (scheme, distances, rates)


def test_rotating_end_plate_reaches_steady_lubrication_flow(device):
    """A liquid between a plate at rest (z = 0) and an end plate turning at Omega (z = W), in a box
    8 W wide with side walls at rest, Re = Omega W^2 / nu = 0.014 (Stokes). Far from the side walls the
    steady solution is plane Couette Omega (z/W) e_z x r plus the lubrication flow that returns the
    Couette flux the square side walls block (fluid_helpers.rotating_lid_lubrication, solved exactly
    on the same horizontal grid); the 3D wall layers it omits decay like exp(-pi d / W).

    Checked after t = W^2/nu (the start-up transient, exp(-pi^2 nu t / W^2), is then 5e-5):
    - steady: |du/dt| W^2 / nu <= 1e-3 Omega W;
    - in the central W x W square (d >= 3.5 W from the side walls): |u - reference| <= 2e-3 Omega W
      (measured 6.6e-4: the exp(-pi d/W) wall modes plus the O((h/W)^2) ~ 3% discretisation error of
      the Poiseuille part on 6 cells), while plain Couette is off by more (measured 4.7e-3);
    - w stays O(Re) there: |w| <= 2e-3 Omega W.
    This exercises the rotating-wall ghost (exact for the linear profile), viscosity, and the
    pressure coupling that produces the lubrication flow.
    """
    nz, aspect, width = 6, 8, 0.012
    h = width / nz
    n_xy = aspect * nz
    grid = FluidGrid(shape=(n_xy, n_xy, nz), spacing=h, origin=(-0.5 * n_xy * h, -0.5 * n_xy * h, 0.0))
    density, nu, omega = 919.0, 1.0e-4, 0.01
    solver = FluidSolver(FluidModel(grid=grid, gravity=(0.0, 0.0, 0.0), pressure=PressureOptions(tolerance=1e-6)), device=device)
    solver.set_wall_angular_velocity(bottom=0.0, top=omega)
    state, scratch = (solver.state(density=density, viscosity=nu * density) for _ in range(2))
    dt = 0.8 * h * h / (6.0 * nu)
    steps = int(width**2 / nu / dt)
    for _ in range(steps):
        solver.step(state_in=state, state_out=scratch, dt=dt)
        state, scratch = scratch, state
    solver.raise_if_unstable()
    scale = omega * width
    velocity, previous = state.velocity.numpy(), scratch.velocity.numpy()
    rate = max(np.abs(a - b).max() for a, b in zip(velocity, previous)) / dt
    assert rate * width**2 / nu <= 1e-3 * scale

    reference = fh.rotating_lid_lubrication(grid, omega=omega, viscosity=nu * density)
    half = 0.5 * n_xy * h
    deviation_reference = deviation_couette = 0.0
    for axis in range(2):
        x, y, z = grid.face_centres(axis)
        core = np.minimum(half - np.abs(x), half - np.abs(y)) >= 3.5 * width
        couette = -omega * y * z / width if axis == 0 else omega * x * z / width
        deviation_reference = max(deviation_reference, np.abs(velocity[axis] - reference[axis])[core].max())
        deviation_couette = max(deviation_couette, np.abs(velocity[axis] - couette)[core].max())
    assert deviation_reference <= 2e-3 * scale, deviation_reference / scale
    assert deviation_reference < 0.5 * deviation_couette
    x, y, _ = grid.face_centres(2)
    core = np.minimum(half - np.abs(x), half - np.abs(y)) >= 3.5 * width
    assert np.abs(velocity[2][core]).max() <= 2e-3 * scale


def test_stratified_liquid_stays_at_rest(device):
    """Oil (919) over a glass-density layer (2490), a tanh interface two cells wide, gravity -y, 100
    steps of half the viscous limit. rho = rho(y) makes rho_face g an exact discrete gradient, so
    the discrete hydrostatic state is exact and only the projection's residual (tol 1e-6 relative
    to div u~) and float32 round-off can stir the liquid. Bound: |u| <= 1e-5 g dt, ten times the
    tolerance applied to one step of free fall (measured ~5e-7 g dt). Also the pressure is
    hydrostatic: dp/dy = -rho_face g to 1e-5 of rho g."""
    n, h = 16, 0.005
    grid = FluidGrid(shape=(n, n, n), spacing=h)
    solver = FluidSolver(FluidModel(grid=grid, gravity=(0.0, -9.81, 0.0), pressure=PressureOptions(tolerance=1e-6)), device=device)
    _, y, _ = grid.cell_centres()
    rho = 919.0 + (2490.0 - 919.0) * 0.5 * (1.0 - np.tanh((y - 0.5 * n * h) / (2.0 * h)))
    mu = 919.0 * 7.0e-5
    state, scratch = (solver.state(density=rho, viscosity=mu) for _ in range(2))
    dt = 0.5 * 919.0 * h * h / (6.0 * mu)
    for _ in range(100):
        solver.step(state_in=state, state_out=scratch, dt=dt)
        state, scratch = scratch, state
    solver.raise_if_unstable()
    speed = max(np.abs(c).max() for c in state.velocity.numpy())
    assert speed <= 1e-5 * 9.81 * dt, speed / (9.81 * dt)
    p = state.pressure.numpy().astype(np.float64)
    rho_face = 0.5 * (rho[:, 1:] + rho[:, :-1])
    assert np.abs(np.diff(p, axis=1) / h + rho_face * 9.81).max() <= 1e-5 * rho.max() * 9.81


def test_stability_limits_reported_and_enforced(device):
    """check_stability computes the three limits on the device: CFL C h / max(|u|+|v|+|w|),
    viscous rho_min h^2 / (6 mu_max), central advection 2 / max over cells of |u|^2 / nu_cell (values
    checked against the formulas to float32 precision); a dt above any of them is recorded and
    raise_if_unstable raises, a dt below is not."""
    grid = FluidGrid(shape=(8, 8, 8), spacing=0.01)
    solver = FluidSolver(FluidModel(grid=grid, cfl_number=0.5), device=device)
    rho = np.full(grid.shape, 919.0)
    rho[0] = 2490.0
    mu = np.full(grid.shape, 0.064)
    mu[-1] = 0.2
    state = solver.state(density=rho, viscosity=mu)
    u = np.zeros(grid.face_shape(0), np.float32)
    u[4, 3, 3] = 0.5  # one face: |u| + |v| + |w| = 0.5 and |u|^2 = 0.25 in its two cells
    state.velocity.x.assign(u)
    dt_cfl = 0.5 * 0.01 / 0.5
    dt_viscous = 919.0 * 0.01**2 / (6.0 * 0.2)
    # local: the face's two cells are liquid (nu = 0.064 / 919); the dense slab at x = 0 is at rest
    dt_advection = 2.0 * (0.064 / 919.0) / 0.25
    solver.check_stability(state=state, dt=1e-5)
    report = solver.raise_if_unstable()
    assert report.dt_cfl == pytest.approx(dt_cfl, rel=1e-6)
    assert report.dt_viscous == pytest.approx(dt_viscous, rel=1e-6)
    assert report.dt_advection == pytest.approx(dt_advection, rel=1e-6)
    assert report.dt_max == pytest.approx(min(dt_cfl, dt_viscous, dt_advection), rel=1e-6)
    solver.check_stability(state=state, dt=1.5 * report.dt_max)
    with pytest.raises(FluidStabilityError):
        solver.raise_if_unstable()
    assert solver.stability().worst_ratio == pytest.approx(1.5, rel=1e-5)


def test_advection_limit_counts_only_the_liquid_share_of_a_face(device):
    """With a forced fraction alpha per face (the share a forcing resets to rigid motion every
    step), the central-advection limit counts each face's u^2 times 1 - alpha: a face three
    quarters inside a sphere moving at 0.5 m/s gives 4 times the liquid's limit, a fully solid
    face none, while CFL still sees the solid's speed. The same face unweighted gives the liquid's
    2 nu / u^2."""
    grid = FluidGrid(shape=(8, 8, 8), spacing=0.01)
    solver = FluidSolver(FluidModel(grid=grid, cfl_number=0.5), device=device)
    state = solver.state(density=919.0, viscosity=0.064)
    u = np.zeros(grid.face_shape(0), np.float32)
    u[4, 3, 3] = 0.5
    state.velocity.x.assign(u)
    liquid_limit = 2.0 * (0.064 / 919.0) / 0.25
    forced = FaceField.zeros(grid, device=device)
    for alpha, expected in ((0.0, liquid_limit), (0.75, 4.0 * liquid_limit), (1.0, None)):
        fraction = np.zeros(grid.face_shape(0), np.float32)
        fraction[4, 3, 3] = alpha
        forced.x.assign(fraction)
        solver.check_stability(state=state, dt=1e-5, forced_fraction=forced)
        report = solver.stability()
        if expected is None:
            assert report.dt_advection > 1e30  # no liquid moves: no limit
        else:
            assert report.dt_advection == pytest.approx(expected, rel=1e-6)
        assert report.dt_cfl == pytest.approx(0.5 * 0.01 / 0.5, rel=1e-6)
    solver.check_stability(state=state, dt=1e-5)
    assert solver.stability().dt_advection == pytest.approx(liquid_limit, rel=1e-6)


@pytest.mark.parametrize("scheme", ["euler", "ab2"])
def test_captured_step_matches_eager(scheme, device):
    """A whole step (check, advance, project with its device-side CG loop) captured as one graph
    replays to the eager steps, including the end-plate angular velocity read from the device
    array (changed between replays, as a spin-up kernel would inside the graph). Same bits on the
    CPU; on CUDA (float64 atomics in any order) to 1e-5 of the largest value."""
    grid = FluidGrid(shape=(12, 10, 8), spacing=0.005, origin=(-0.03, -0.025, 0.0))
    results = []
    for captured in (False, True):
        solver = FluidSolver(FluidModel(grid=grid, time_scheme=scheme), device=device)
        _, y, _ = grid.cell_centres()
        state, scratch = (solver.state(density=np.where(y < 0, 2490.0, 919.0), viscosity=0.064) for _ in range(2))
        dt = 0.01

        def two_steps():
            solver.step(state_in=state, state_out=scratch, dt=dt)
            solver.step(state_in=scratch, state_out=state, dt=dt)

        if captured:
            with wp.ScopedCapture(device) as capture:
                two_steps()
        for omega in (0.5, 1.0):
            solver.set_wall_angular_velocity(bottom=omega, top=omega)
            if captured:
                wp.capture_launch(capture.graph)
            else:
                two_steps()
        results.append([c.numpy() for c in state.velocity.components] + [state.pressure.numpy()])
        assert solver.pressure.stats().unconverged_solves == 0
    for eager, replayed in zip(*results):
        if wp.get_device(device).is_cpu:
            np.testing.assert_array_equal(replayed, eager)
        else:
            np.testing.assert_allclose(replayed, eager, rtol=0, atol=1e-5 * np.abs(eager).max())
    assert np.abs(results[0][0]).max() > 0.0  # the plates did drive a flow
