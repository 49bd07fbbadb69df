"""Solid volume fraction alpha (kernels/ibm.py, ImmersedBoundary.compute_solid_fraction) against the
exact sphere-cube volume, on every staggered family (u, v, w control volumes and pressure cells),
for both methods: the default smoothed 2^3 sub-sampling and the Kempe & Froehlich corner formula.

The exact reference (geometry.exact_ball_box_volume: exact disc-rectangle areas integrated in z
with breakpoints) is itself checked to tile the ball to ~1e-12 of its volume.
"""

import math

import numpy as np
import pytest
import warp as wp

from warp_tumbler.fluid_grid import FluidGrid
from warp_tumbler.geometry import exact_ball_box_volume, exact_solid_fraction
from warp_tumbler.immersed_boundary import CouplingOptions, ImmersedBoundary

H = 1.0e-3  # cell edge [m]
METHODS = {"subsample": CouplingOptions(), "corner": CouplingOptions(solid_fraction="corner")}


def centred_grid(radius_cells: float, margin: int = 3) -> FluidGrid:
    """A cube of cells around the origin with ``margin`` cells of room beyond the sphere."""
    n = int(math.ceil(2 * radius_cells)) + 2 * margin
    return FluidGrid(shape=(n, n, n), spacing=H, origin=(-0.5 * n * H,) * 3)


def fractions(ib: ImmersedBoundary, centres: np.ndarray, radii: np.ndarray, device) -> list[np.ndarray]:
    """alpha on the x-, y-, z-faces and the cells (host float64) for spheres at ``centres``."""
    ib.compute_solid_fraction(
        position=wp.array(np.atleast_2d(centres), dtype=wp.vec3d, device=device),
        radius=wp.array(np.atleast_1d(radii), dtype=wp.float32, device=device),
    )
    return [a.numpy().astype(np.float64) for _, a in ib.fraction_arrays()]


def test_exact_reference_tiles_the_ball():
    """The reference itself: cubes tiling space around a ball sum to its volume (to 1e-12, the
    Gauss rule's round-off), and one cube agrees with a Monte Carlo estimate (2e6 points: 3 sigma
    ~ 1e-3 of the cube)."""
    r = 1.0
    rng = np.random.default_rng(0)
    c = rng.uniform(0.0, 0.3, 3)
    idx = np.arange(-5, 5)
    lo = np.stack(np.meshgrid(idx, idx, idx, indexing="ij"), axis=-1) * 0.3 - c
    assert abs(exact_ball_box_volume(lo, lo + 0.3, r).sum() / (4 / 3 * math.pi) - 1.0) < 1e-12
    lo1 = np.array([-1.1, 0.2, -0.4])
    points = rng.uniform(lo1, lo1 + 0.7, size=(2_000_000, 3))
    monte_carlo = np.mean(np.sum(points**2, axis=1) < 1.0)
    assert abs(exact_ball_box_volume(lo1, lo1 + 0.7, r) / 0.7**3 - monte_carlo) < 1e-3


@pytest.mark.parametrize(
    "method, max_tol, rms_tol",
    # measured over 50 random positions at r/h = 5 (benchmarks/bench_ibm.py): subsample max 0.035,
    # rms 0.006; corner max 0.060, rms 0.029 (its corner pieces are badly estimated). Bounds ~1.2x.
    [("subsample", 0.045, 0.008), ("corner", 0.075, 0.035)],
)
def test_alpha_matches_exact_per_entry(device, method, max_tol, rms_tol):
    """'Accurate to a few percent of a cell': per-entry error vs the exact volume over every cut
    entry (0 < alpha < 1 in either) of all four families, r/h = 5, random sub-cell positions."""
    r = 5 * H
    grid = centred_grid(5)
    ib = ImmersedBoundary(grid, sphere_count=1, max_radius=r, options=METHODS[method], device=device)
    rng = np.random.default_rng(11)
    errors = []
    for centre in rng.uniform(-0.5 * H, 0.5 * H, size=(4, 3)):
        for location, alpha in enumerate(fractions(ib, centre, r, device)):
            exact = exact_solid_fraction(grid=grid, location=location, centre=centre, radius=r)
            eps = 1e-12  # the reference's round-off near 0 and 1
            cut = ((exact > eps) & (exact < 1 - eps)) | ((alpha > 0.0) & (alpha < 1.0))
            # entries wholly inside or outside are exactly 1 or 0 in both
            np.testing.assert_allclose(alpha[~cut], exact[~cut], atol=1e-9)
            errors.append(alpha[cut] - exact[cut])
    e = np.concatenate(errors)
    assert np.abs(e).max() < max_tol
    assert np.sqrt(np.mean(e**2)) < rms_tol


@pytest.mark.parametrize("method, bias", [("subsample", 0.1), ("corner", 0.5)])
@pytest.mark.parametrize("radius_cells", [4, 8, 12])
def test_alpha_sums_to_sphere_volume(device, method, bias, radius_cells):
    """sum(alpha) h^3 = 4/3 pi r^3 on each family, wherever the sphere sits. Both methods have a
    curvature bias ~ (h/r)^2 (measured: subsample +0.063 (h/r)^2, corner -0.33 (h/r)^2, i.e. the
    corner formula loses 1.3% of the volume at r/h = 5), so the tolerance is bias (h/r)^2."""
    r = radius_cells * H
    grid = centred_grid(radius_cells)
    ib = ImmersedBoundary(grid, sphere_count=1, max_radius=r, options=METHODS[method], device=device)
    volume = 4.0 / 3.0 * math.pi * r**3
    rng = np.random.default_rng(radius_cells)
    for centre in rng.uniform(-0.5 * H, 0.5 * H, size=(3, 3)):
        for alpha in fractions(ib, centre, r, device):
            assert abs(alpha.sum() * H**3 / volume - 1.0) < bias / radius_cells**2


def test_spheres_of_several_radii_share_one_launch(device):
    """Each sphere's box is sized by the largest radius, so smaller spheres in the same launch are
    complete too: two disjoint spheres (r/h = 4 and 2.5) sum to their volumes (subsample bias
    0.1 (h/r)^2 each), and alpha never exceeds 1."""
    grid = FluidGrid(shape=(24, 14, 14), spacing=H, origin=(-12 * H, -7 * H, -7 * H))
    radii = np.array([4.0, 2.5]) * H
    centres = np.array([[-6.2 * H, 0.3 * H, -0.1 * H], [5.4 * H, -0.2 * H, 0.45 * H]])
    ib = ImmersedBoundary(grid, sphere_count=2, max_radius=radii.max(), device=device)
    volume = 4.0 / 3.0 * math.pi * np.sum(radii**3)
    for alpha in fractions(ib, centres, radii, device):
        assert alpha.max() <= 1.0
        assert abs(alpha.sum() * H**3 / volume - 1.0) < 0.1 / 2.5**2


def test_overlapping_spheres_clamp_at_one(device):
    """Fractions from several spheres add and clamp at 1: two spheres overlapping by half a radius
    give alpha <= 1 everywhere, 1 in the lens, and their union's volume to within the method's
    tolerance (the lens is not counted twice)."""
    r = 4 * H
    grid = FluidGrid(shape=(22, 14, 14), spacing=H, origin=(-11 * H, -7 * H, -7 * H))
    centres = np.array([[-0.75 * r, 0.1 * H, 0.0], [0.75 * r, -0.2 * H, 0.3 * H]])
    gap = np.linalg.norm(centres[1] - centres[0])
    cap = math.pi * (2 * r - gap) ** 2 * (4 * r + gap) / 12  # lens volume of two equal balls
    union = 2 * 4.0 / 3.0 * math.pi * r**3 - cap
    ib = ImmersedBoundary(grid, sphere_count=2, max_radius=r, device=device)
    for alpha in fractions(ib, centres, np.array([r, r]), device):
        assert alpha.max() <= 1.0
        assert abs(alpha.sum() * H**3 / union - 1.0) < 0.1 / 4**2


@pytest.mark.parametrize("method", ["subsample", "corner"])
def test_alpha_is_smooth_as_a_sphere_moves(device, method):
    """'Smooth as a sphere moves across cells': move an r/h = 5 sphere by one cell along an oblique
    line in 100 steps of 0.01 h; no entry of any family may change by more than 2 x 0.01 per step.
    Why 2: the exact alpha changes at (sphere area inside the cube)/h^3 per unit of travel, at most
    ~1.4/h (the largest plane section of a cube is sqrt(2) h^2); measured 1.32 (exact), 1.49
    (subsample), 1.33 (corner). A sharp 2^3 sample count would jump by 1/8 = 0.125."""
    r = 5 * H
    grid = centred_grid(5)
    ib = ImmersedBoundary(grid, sphere_count=1, max_radius=r, options=METHODS[method], device=device)
    direction = np.array([1.0, 0.7, 0.3]) / np.linalg.norm([1.0, 0.7, 0.3])
    start = np.array([0.13, 0.41, -0.27]) * H
    steps = 100
    previous = None
    largest = 0.0
    for s in range(steps + 1):
        current = np.concatenate([a.ravel() for a in fractions(ib, start + direction * H * s / steps, r, device)])
        assert current.min() >= 0.0 and current.max() <= 1.0
        if previous is not None:
            largest = max(largest, np.abs(current - previous).max())
        previous = current
    assert 0.0 < largest <= 2.0 / steps


def test_mixture_fields_from_cell_fraction(device):
    """rho = rho_f + alpha (rho_p - rho_f) per cell (to float32 round-off); mu defaults to mu_f
    everywhere (the documented choice), or mixes the same way when mu_p is given."""
    r = 4 * H
    grid = centred_grid(4)
    ib = ImmersedBoundary(grid, sphere_count=1, max_radius=r, device=device)
    alpha = fractions(ib, np.array([0.2, -0.1, 0.05]) * H, r, device)[3]
    rho = wp.zeros(grid.shape, dtype=wp.float32, device=device)
    mu = wp.zeros(grid.shape, dtype=wp.float32, device=device)
    ib.compute_mixture_fields(fluid_density=919.0, particle_density=2490.0, fluid_viscosity=0.0643, density_out=rho, viscosity_out=mu)
    np.testing.assert_allclose(rho.numpy(), 919.0 + alpha * (2490.0 - 919.0), rtol=1e-6)
    np.testing.assert_allclose(mu.numpy(), 0.0643, rtol=1e-6)
    ib.compute_mixture_fields(fluid_density=919.0, particle_density=2490.0, fluid_viscosity=0.0643, particle_viscosity=1.0,
                              density_out=rho, viscosity_out=mu)
    np.testing.assert_allclose(mu.numpy(), 0.0643 + alpha * (1.0 - 0.0643), rtol=1e-6)
