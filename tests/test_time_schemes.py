"""The liquid's time schemes against their stability regions: the stage weights of fluid.STAGES on
the linear test equation and on central advection, with the viscous term explicit or
Crank-Nicolson, and the viscous limit of the solver itself, one step past the limit and one step
inside it (and ten times past it with Crank-Nicolson). (Temporal order on the manufactured flow:
tests/test_fluid_flows.py.)"""

import math

import numpy as np
import pytest
import warp as wp

from warp_tumbler.fluid import STAGES, FluidModel, FluidSolver
from warp_tumbler.fluid_grid import FluidGrid
from warp_tumbler.pressure_solver import PressureOptions
from warp_tumbler.kernels import grid as gk


def march(scheme: str, z: np.ndarray, steps: int, implicit: np.ndarray | float = 0.0) -> np.ndarray:
    """|u| after `steps` steps of du/dt = lambda u - mu u from u = 1, z = lambda dt (an array of
    modes) explicit and ``implicit`` = mu dt >= 0 Crank-Nicolson, with the stage rule the advance
    kernel and the viscous correction apply: u_{k+1} = u_k + dt (a G_k + b G_{k-1}) - c mu dt
    (u_{k+1} + u_k) / 2, G = lambda u; AB2's previous G is the last step's (its first step is Euler)."""
    z, implicit = np.broadcast_arrays(np.asarray(z, dtype=complex), np.asarray(implicit, dtype=float))
    u = np.ones_like(z, dtype=complex)
    previous = None
    for _ in range(steps):
        for stage in STAGES[scheme]:
            g = z * u
            half = 0.5 * stage.span * implicit
            u = (u * (1.0 - half) + stage.current * g + (stage.previous * previous if previous is not None else 0.0)) / (1.0 + half)
            previous = g
    return np.abs(u)


def test_stage_weights_reproduce_each_schemes_amplification():
    """One RK3 step multiplies by 1 + z + z^2/2 + z^3/6 (third order); the spans add to the step."""
    z = np.array([0.3 + 0.2j, -1.0 + 1.0j, -2.0])
    assert np.allclose(march("rk3", z, 1), np.abs(1 + z + z**2 / 2 + z**3 / 6), rtol=1e-12)
    assert np.allclose(march("euler", z, 1), np.abs(1 + z), rtol=1e-12)
    for stages in STAGES.values():
        assert math.isclose(sum(s.span for s in stages), 1.0, rel_tol=1e-12)
        assert math.isclose(sum(s.current + s.previous for s in stages), 1.0, rel_tol=1e-12)


def central_advection_modes(courant: float, viscous_number: float = 0.0) -> np.ndarray:
    """z of every Fourier mode of 1D central advection-diffusion on a periodic grid (64 cells):
    i C sin(theta) - 2 V (1 - cos(theta)), C = u dt / h, V = nu dt / h^2."""
    theta = 2.0 * np.pi * np.arange(64) / 64
    return 1j * courant * np.sin(theta) - 2.0 * viscous_number * (1.0 - np.cos(theta))


@pytest.mark.parametrize("factor, grows", [(1.05, True), (0.95, False)])
def test_rk3_central_advection_limit_is_sqrt3(factor, grows):
    """Without viscosity RK3 is stable up to a Courant number of sqrt(3) (gk.IMAGINARY_EXTENT_RK3):
    5% past it the fastest mode grows (|g| = 1.06 per step, x 3e12 in 500 steps), 5% inside nothing
    grows."""
    amplitude = march("rk3", central_advection_modes(factor * gk.IMAGINARY_EXTENT_RK3), 500).max()
    assert (amplitude > 1e3) if grows else (amplitude <= 1.0 + 1e-9), amplitude


def test_rk3_diamond_inside_its_region():
    """The check's combined limit, C / sqrt(3) + 12 V / 2.513 <= 1 (kernels/grid.py stability_limits):
    every eigenvalue z = -x + i y with x / 2.513 + |y| / sqrt(3) <= 1 has |g(z)| <= 1 (the edge
    touches the region's boundary only at its two corners, so the check is sufficient, and sharp
    there: 5% past a corner a mode grows). Sampled on the edge, where |g| is largest (convexity)."""
    s = np.linspace(0.0, 1.0, 2001)
    edge = -(1.0 - s) * gk.REAL_EXTENT_RK3 + 1j * s * gk.IMAGINARY_EXTENT_RK3
    assert march("rk3", edge, 1).max() <= 1.0 + 1e-12
    assert march("rk3", np.array([-1.05 * gk.REAL_EXTENT_RK3, 1.05j * gk.IMAGINARY_EXTENT_RK3]), 1).min() > 1.0
    # the 1D periodic grid on the edge (its modes fill the rectangle's interior, not its corner)
    for corner in (0.25, 0.5, 0.75):
        modes = central_advection_modes(corner * gk.IMAGINARY_EXTENT_RK3, (1.0 - corner) * gk.REAL_EXTENT_RK3 / 4.0)
        assert march("rk3", modes, 300).max() <= 1.0 + 1e-9


@pytest.mark.parametrize("scheme", ["euler", "ab2"])
def test_schemes_without_imaginary_extent_need_viscosity(scheme):
    """Euler and AB2 grow central advection at any Courant number without viscosity; Euler's
    dt <= 2 nu / u^2 (V >= C^2 / 2) holds it."""
    assert march(scheme, central_advection_modes(0.3), 4000).max() > 1.01
    if scheme == "euler":
        assert march(scheme, central_advection_modes(0.3, 0.3**2 / 2.0 / 0.95), 4000).max() <= 1.0 + 1e-9


def test_rk3_with_crank_nicolson_viscosity_keeps_sqrt3_at_any_viscosity():
    """Advection explicit, viscosity Crank-Nicolson: every mode with |Im z| <= sqrt(3) and any
    viscous number from 0 to 1e4 keeps |g| <= 1 over 200 steps (the region of kernels/grid.py
    stability_limits with implicit_viscosity); at zero viscosity 5% past sqrt(3) still grows."""
    advection = 1j * np.linspace(-1.0, 1.0, 201)[:, None] * gk.IMAGINARY_EXTENT_RK3
    viscous = np.concatenate([[0.0], np.logspace(-3, 4, 200)])[None, :]
    assert march("rk3", advection, 200, viscous).max() <= 1.0 + 1e-9
    assert march("rk3", np.array([1.05j * gk.IMAGINARY_EXTENT_RK3]), 200, 0.0).max() > 1e3


@pytest.mark.parametrize("courant", [0.3, 3.0])
def test_euler_with_crank_nicolson_viscosity_keeps_its_advection_limit(courant):
    """Euler with central advection explicit and viscosity Crank-Nicolson: |g|^2 <= 1 exactly when
    C^2 (1 + cos theta) <= 4 V, so dt <= 2 nu / u^2 is still the limit (Courant numbers 0.3 and 3):
    5% inside it no mode grows, 5% past it the slowest ones do."""
    theta = 2.0 * np.pi * np.arange(64) / 64
    for factor, grows in ((0.95, False), (1.05, True)):
        viscous_number = courant**2 / 2.0 / factor
        modes = 1j * courant * np.sin(theta)
        amplitude = march("euler", modes, 4000, 2.0 * viscous_number * (1.0 - np.cos(theta))).max()
        assert (amplitude > 1.01) if grows else (amplitude <= 1.0 + 1e-9), (factor, amplitude)


def perturbed_box(scheme: str, viscosity_scheme: str, device, *, tolerance: float = 1e-4, max_sweeps: int = 200):
    """A liquid at rest with a small divergence-free perturbation in a 12^3 no-slip box (h = 1 mm,
    nu = 1e-3 m^2/s): (solver, state, scratch)."""
    n, h, nu, rho = 12, 1.0e-3, 1.0e-3, 1000.0
    grid = FluidGrid(shape=(n, n, n), spacing=h)
    solver = FluidSolver(FluidModel(grid=grid, gravity=(0.0, 0.0, 0.0), time_scheme=scheme, viscosity_scheme=viscosity_scheme,
                                    viscous_tolerance=tolerance, viscous_max_sweeps=max_sweeps,
                                    pressure=PressureOptions(tolerance=1e-7)), device=device)
    state, scratch = (solver.state(density=rho, viscosity=nu * rho) for _ in range(2))
    rng = np.random.default_rng(3)
    scratch.velocity.assign([1e-6 * rng.standard_normal(grid.face_shape(a)).astype(np.float32) for a in range(3)])
    solver.project(state_in=state, state_out=scratch, dt=1.0)  # the divergence-free part
    state.velocity.assign(scratch.velocity)
    return solver, state, scratch


@pytest.mark.parametrize("scheme", ["euler", "rk3"])
@pytest.mark.parametrize("factor, grows", [(1.08, True), (0.9, False)])
def test_solver_viscous_limit(scheme, factor, grows, device):
    """The solver itself (advance and projection per stage) on a liquid at rest with a small
    divergence-free perturbation in a 12^3 no-slip box: at 1.08 times the scheme's viscous limit
    (R rho h^2 / (12 mu); Euler R = 2, RK3 2.513) the grid-scale modes grow, at 0.9 they decay.
    The wall box's fastest mode sits 1.7% below 12 nu / h^2, so 8% past the limit is ~6% past it."""
    solver, state, scratch = perturbed_box(scheme, "explicit", device)
    h, nu = solver.model.grid.spacing, 1.0e-3
    start = max(np.abs(c.numpy()).max() for c in state.velocity.components)
    solver.check_stability(state=state, dt=1.0)
    dt = factor * solver.stability().dt_viscous
    solver.reset_stability()
    assert dt == pytest.approx(factor * (2.0 if scheme == "euler" else gk.REAL_EXTENT_RK3) * h * h / (12.0 * nu), rel=1e-5)
    for _ in range(60):
        solver.step(state_in=state, state_out=scratch, dt=dt)
        state, scratch = scratch, state
    end = max(np.abs(c.numpy()).max() for c in state.velocity.components)
    assert (end > 10.0 * start) if grows else (end < start), (start, end)
    assert (solver.stability().violations > 0) == grows


@pytest.mark.parametrize("scheme", ["euler", "rk3"])
def test_crank_nicolson_viscosity_lifts_the_viscous_limit(scheme, device):
    """Ten times the explicit scheme's viscous limit, with the viscous term Crank-Nicolson: the
    perturbation decays, the check finds no violation and reports no viscous limit, and the Jacobi
    solves took the sweeps the contraction bound asks for (b = 6 beta nu / h^2 at the last stage)."""
    solver, state, scratch = perturbed_box(scheme, "crank_nicolson", device)
    h, nu = solver.model.grid.spacing, 1.0e-3
    dt = 10.0 * (2.0 if scheme == "euler" else gk.REAL_EXTENT_RK3) * h * h / (12.0 * nu)
    start = max(np.abs(c.numpy()).max() for c in state.velocity.components)
    for _ in range(30):
        solver.step(state_in=state, state_out=scratch, dt=dt)
        state, scratch = scratch, state
    end = max(np.abs(c.numpy()).max() for c in state.velocity.components)
    report = solver.stability()
    assert end < 0.1 * start, (start, end)
    assert report.violations == 0 and report.dt_viscous > 1e30
    b = 6.0 * 0.5 * solver.stages[-1].span * dt * nu / (h * h)
    needed = math.ceil(math.log(1e-4) / math.log(b / (1.0 + b)))
    sweeps, capped = solver.viscous_counters.numpy()
    assert needed <= sweeps <= needed + 1 and capped == 0, (needed, sweeps)


def test_crank_nicolson_jacobi_meets_its_tolerance_and_counts_a_capped_solve(device):
    """One Euler step at 20 times the explicit limit (b = 6 beta nu / h^2 = 60: the bound asks for
    ~830 sweeps at 1e-6): the correction at tolerance 1e-2 lies within 1e-2 of the one at 1e-6 (max
    norm, relative to the correction: what the sweep count promises), with fewer sweeps; capped at
    20 sweeps, the solve is counted."""
    corrections, counters = [], []
    for tolerance, cap in ((1e-6, 5000), (1e-2, 5000), (1e-6, 20)):
        solver, state, scratch = perturbed_box("euler", "crank_nicolson", device, tolerance=tolerance, max_sweeps=cap)
        h = solver.model.grid.spacing
        dt = 20.0 * h * h / (6.0 * 1.0e-3)
        wp.copy(scratch.density, state.density)
        wp.copy(scratch.viscosity, state.viscosity)
        solver.advance_momentum(state_in=state, state_out=scratch, dt=dt)
        solver.viscous_correction(state_in=state, state_out=scratch, dt=dt)
        corrections.append([d.numpy().astype(np.float64) for d in solver.viscous_delta.components])
        counters.append(solver.viscous_counters.numpy().copy())
    reference = corrections[0]
    scale = max(np.abs(c).max() for c in reference)
    loose = max(np.abs(a - b).max() for a, b in zip(corrections[1], reference)) / scale
    assert loose <= 1e-2, loose
    assert counters[1][0] < counters[0][0] and counters[0][1] == counters[1][1] == 0, counters
    assert counters[2][1] == 1 and counters[2][0] <= 21, counters
