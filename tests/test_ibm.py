"""Coupling primitives (kernels/ibm.py via warp_tumbler.immersed_boundary): delta kernels, interpolation and
spreading, marker layouts, the rigid-motion fit, the straddling-cell rule, graph capture.

Tolerances: float32 fields and markers give ~1e-7 relative round-off per operation; a delta sum
has 27 or 64 terms, so "to round-off" means 1e-5 relative here. Host-side sums are float64.
"""

import math

import numpy as np
import pytest
import warp as wp
from fluid_helpers import marker_force_per_body

from warp_tumbler.fluid_grid import FaceField, FluidGrid
from warp_tumbler.kernels import ibm
from warp_tumbler.immersed_boundary import (
    DELTA_SUPPORT,
    CouplingOptions,
    ImmersedBoundary,
    MarkerSet,
    fibonacci_directions,
    sphere_shell_volume,
    uhlmann_marker_count,
)

wp.set_module_options({"enable_backward": False})

H = 1.0e-3  # cell edge [m]
DELTAS = ["roma3", "peskin4"]
SUPPORT = DELTA_SUPPORT  # grid points per axis: 3 (Roma), 4 (Peskin)


def box_grid(shape=(12, 10, 14), origin=(-4.0e-3, 2.0e-3, -7.0e-3)) -> FluidGrid:
    """A small box off the origin (so index arithmetic is exercised), cells of edge H."""
    return FluidGrid(shape=shape, spacing=H, origin=origin)


def face_points(grid: FluidGrid, axis: int) -> np.ndarray:
    return np.stack(grid.face_centres(axis), axis=-1)


def vec3d(a, device):
    return wp.array(np.atleast_2d(np.asarray(a, dtype=np.float64)), dtype=wp.vec3d, device=device)


def vec3(a, device):
    return wp.array(np.atleast_2d(np.asarray(a, dtype=np.float32)), dtype=wp.vec3, device=device)


def loose_markers(positions: np.ndarray, weights: np.ndarray, device) -> MarkerSet:
    """A marker set at arbitrary positions (one body at the origin holding them all)."""
    return MarkerSet.from_arrays(body=np.zeros(len(positions), dtype=np.int32), offset=positions, weight=weights, body_count=1, device=device)


def place(ib: ImmersedBoundary, markers: MarkerSet, device) -> None:
    """Positions of a loose set: its single body sits at the origin and is at rest."""
    ib.update_markers(markers=markers, position=vec3d([0, 0, 0], device), velocity=vec3([0, 0, 0], device), angular_velocity=vec3([0, 0, 0], device))


def face_density(rho_cell: np.ndarray, axis: int) -> np.ndarray:
    """Host copy of kernels/ibm.face_density: mean of the two cells, clamped at the walls."""
    pad = np.concatenate([rho_cell.take([0], axis), rho_cell, rho_cell.take([-1], axis)], axis)
    lo, hi = [slice(None)] * 3, [slice(None)] * 3
    lo[axis], hi[axis] = slice(0, -1), slice(1, None)
    return 0.5 * (pad[tuple(lo)] + pad[tuple(hi)])


# --- delta kernels ------------------------------------------------------------------------


@wp.kernel
def delta_sums(kind: int, offsets: wp.array(dtype=wp.float32), sums: wp.array(dtype=wp.vec3)):
    """Per offset t in [0, 1): (sum phi(t - j), sum (t - j) phi(t - j), sum phi^2) over j = -3..3."""
    i = wp.tid()
    t = offsets[i]
    s = wp.vec3()
    for j in range(-3, 4):
        r = t - float(j)
        p = ibm.delta_1d(kind, r)
        s += wp.vec3(p, r * p, p * p)
    sums[i] = s


@wp.kernel
def stencil_sums(kind: int, coordinates: wp.array(dtype=wp.float64), sums: wp.array(dtype=wp.vec3)):
    """Per index coordinate t: the stencil's (sum of weights, first moment, farthest point with a
    nonzero weight beyond the stencil: must be none, so 0)."""
    i = wp.tid()
    t = coordinates[i]
    first, weights = ibm.delta_stencil(kind, t)
    s = wp.vec3()
    width = ibm.delta_width(kind)
    for j in range(width):
        s += wp.vec3(weights[j], wp.float32(t - wp.float64(first + j)) * weights[j], 0.0)
    missed = ibm.delta_1d(kind, wp.float32(t - wp.float64(first - 1))) + ibm.delta_1d(kind, wp.float32(t - wp.float64(first + width)))
    sums[i] = wp.vec3(s[0], s[1], missed)


@wp.kernel
def delta_values(kind: int, r: wp.array(dtype=wp.float32), phi: wp.array(dtype=wp.float32)):
    i = wp.tid()
    phi[i] = ibm.delta_1d(kind, r[i])


@pytest.mark.parametrize("delta, square_sum", [("roma3", 0.5), ("peskin4", 3.0 / 8.0)])
def test_delta_partition_of_unity_and_zero_first_moment(device, delta, square_sum):
    """At 2000 random offsets: sum phi = 1 and sum r phi = 0 (to float32 round-off, 1e-6), and the
    sum of squares is each kernel's constant (1/2 Roma, 3/8 Peskin): the identity that tells the
    right formulas from near-misses."""
    kind = CouplingOptions(delta=delta).delta_kind
    t = np.random.default_rng(1).uniform(0.0, 1.0, 2000).astype(np.float32)
    sums = wp.zeros(len(t), dtype=wp.vec3, device=device)
    wp.launch(delta_sums, dim=len(t), inputs=[kind, wp.array(t, dtype=wp.float32, device=device), sums], device=device)
    s = sums.numpy()
    np.testing.assert_allclose(s[:, 0], 1.0, atol=1e-6)
    np.testing.assert_allclose(s[:, 1], 0.0, atol=1e-6)
    np.testing.assert_allclose(s[:, 2], square_sum, atol=1e-6)


@pytest.mark.parametrize("delta", DELTAS)
def test_delta_support_width(device, delta):
    """phi > 0 for |r| < w/2 and phi = 0 for |r| >= w/2, w = 3 (Roma) or 4 (Peskin) grid points;
    and the stencil a kernel loops over holds every nonzero weight (none just outside it), its
    weights summing to 1 with zero first moment, for index coordinates across a box (-3 to 60)."""
    kind = CouplingOptions(delta=delta).delta_kind
    half = 0.5 * SUPPORT[delta]
    r = np.concatenate([np.linspace(-half + 1e-3, half - 1e-3, 801), [half, -half, half + 0.3, -half - 1.0]]).astype(np.float32)
    phi = wp.zeros(len(r), dtype=wp.float32, device=device)
    wp.launch(delta_values, dim=len(r), inputs=[kind, wp.array(r, device=device), phi], device=device)
    p = phi.numpy()
    assert p[:801].min() > 0.0
    np.testing.assert_array_equal(p[801:], 0.0)

    t = np.random.default_rng(2).uniform(-3.0, 60.0, 3000)
    sums = wp.zeros(len(t), dtype=wp.vec3, device=device)
    wp.launch(stencil_sums, dim=len(t), inputs=[kind, wp.array(t, dtype=wp.float64, device=device), sums], device=device)
    s = sums.numpy()
    np.testing.assert_allclose(s[:, 0], 1.0, atol=1e-6)
    np.testing.assert_allclose(s[:, 1], 0.0, atol=1e-6)
    np.testing.assert_array_equal(s[:, 2], 0.0)


# --- interpolation and spreading ----------------------------------------------------------


def random_faces(grid: FluidGrid, rng) -> FaceField:
    return tuple(rng.standard_normal(grid.face_shape(a)).astype(np.float32) for a in range(3))


def interior_points(grid: FluidGrid, count: int, margin_cells: float, rng) -> np.ndarray:
    lo = np.asarray(grid.origin) + margin_cells * H
    hi = np.asarray(grid.origin) + np.asarray(grid.extent) - margin_cells * H
    return rng.uniform(lo, hi, size=(count, 3))


@pytest.mark.parametrize("delta", DELTAS)
def test_spread_is_the_adjoint_of_interpolate(device, delta):
    """For random marker forces F_m, weights dV_m and face velocities u:
    sum_m F_m . U(X_m) dV_m = sum_faces f . u h^3 (to float32 round-off, 1e-5 relative to the sum
    of |terms|), with markers anywhere in the box, walls and corners included: ghosts read mirrored
    values and spreading folds ghost shares back with the same signs (plates at rest, so the
    ghosts are linear in u). fluid_only=False: the plain operator pair."""
    grid = box_grid()
    rng = np.random.default_rng(3)
    ib = ImmersedBoundary(grid, sphere_count=0, max_radius=H, options=CouplingOptions(delta=delta), device=device)
    points = interior_points(grid, 300, 0.0, rng)
    markers = loose_markers(points, rng.uniform(0.5, 1.5, 300) * H**3, device)
    place(ib, markers, device)
    velocity = FaceField.zeros(grid, device=device)
    velocity.assign(random_faces(grid, rng))
    ib.interpolate(velocity=velocity, markers=markers)
    markers.force.assign(rng.standard_normal((300, 3)).astype(np.float32))
    force = FaceField.zeros(grid, device=device)
    ib.spread(markers=markers, force=force, fluid_only=False)

    weight = markers.weight.numpy().astype(np.float64)[:, None]
    lagrangian = markers.force.numpy().astype(np.float64) * markers.velocity.numpy() * weight
    eulerian = [f.astype(np.float64) * u * H**3 for f, u in zip(force.numpy(), velocity.numpy())]
    scale = np.abs(lagrangian).sum()
    assert abs(lagrangian.sum() - sum(e.sum() for e in eulerian)) < 1e-5 * scale


@pytest.mark.parametrize("delta", DELTAS)
def test_spreading_conserves_force_and_torque(device, delta):
    """Away from walls, the force and the torque (about an arbitrary point) the markers apply,
    sum F_m dV_m and sum (X_m - c) x F_m dV_m, equal what the grid receives, sum f h^3 and
    sum (x - c) x f h^3 (partition of unity and zero first moment; 1e-5 relative: round-off)."""
    grid = box_grid()
    rng = np.random.default_rng(4)
    ib = ImmersedBoundary(grid, sphere_count=0, max_radius=H, options=CouplingOptions(delta=delta), device=device)
    points = interior_points(grid, 200, 0.5 * SUPPORT[delta] + 0.01, rng)
    markers = loose_markers(points, rng.uniform(0.5, 1.5, 200) * H**3, device)
    place(ib, markers, device)
    markers.force.assign(rng.standard_normal((200, 3)).astype(np.float32))
    force = FaceField.zeros(grid, device=device)
    ib.spread(markers=markers, force=force, fluid_only=False)

    centre = np.array([1.0e-3, 5.0e-3, 0.5e-3])
    f_m = markers.force.numpy().astype(np.float64) * markers.weight.numpy()[:, None]
    applied_force = f_m.sum(axis=0)
    applied_torque = np.cross(markers.position.numpy() - centre, f_m).sum(axis=0)
    received_force = np.zeros(3)
    received_torque = np.zeros(3)
    for axis, f in enumerate(force.numpy()):
        e = np.zeros(3)
        e[axis] = 1.0
        df = f.astype(np.float64)[..., None] * e * H**3
        received_force += df.sum(axis=(0, 1, 2))
        received_torque += np.cross(face_points(grid, axis) - centre, df).sum(axis=(0, 1, 2))
    scale = np.abs(f_m).sum()
    np.testing.assert_allclose(received_force, applied_force, atol=1e-5 * scale)
    np.testing.assert_allclose(received_torque, applied_torque, atol=1e-5 * scale * np.linalg.norm(grid.extent))

    body_force, _ = marker_force_per_body(markers)
    np.testing.assert_allclose(body_force[0], applied_force, atol=1e-5 * scale)


@pytest.mark.parametrize("delta", DELTAS)
def test_interpolation_reproduces_linear_fields(device, delta):
    """Away from walls a field linear in x, y, z (a different gradient per component, sampled on
    its own faces) interpolates exactly at random markers: the kernels' zero first moment. Error
    bound 1e-5 of the field's range: float32 round-off of 27 or 64 terms."""
    grid = box_grid()
    rng = np.random.default_rng(5)
    ib = ImmersedBoundary(grid, sphere_count=0, max_radius=H, options=CouplingOptions(delta=delta), device=device)
    points = interior_points(grid, 200, 0.5 * SUPPORT[delta] + 0.01, rng)
    markers = loose_markers(points, np.full(200, H**3), device)
    place(ib, markers, device)
    base = rng.standard_normal(3)
    gradient = rng.standard_normal((3, 3)) * 100.0  # [1/s]: changes of ~1 m/s across the box
    velocity = FaceField.zeros(grid, device=device)
    velocity.assign(tuple((base[a] + face_points(grid, a) @ gradient[a]).astype(np.float32) for a in range(3)))
    ib.interpolate(velocity=velocity, markers=markers)
    exact = base + points @ gradient.T
    scale = max(np.abs(c).max() for c in velocity.numpy())
    np.testing.assert_allclose(markers.velocity.numpy(), exact, atol=1e-5 * scale)


@pytest.mark.parametrize("delta", DELTAS)
def test_drum_markers_near_end_plates_read_the_wall(device, delta):
    """Walls: a liquid in rigid rotation with the drum, u = Omega e_z x r, is what the mirrored
    ghosts extend exactly past the turning end plates (the field minus the wall velocity is odd
    about each plate), so drum markers whose supports cross the plates interpolate their target
    velocity Omega e_z x X_m to round-off (1e-5 of Omega R), and none reads outside the arrays."""
    radius, width = 6.0e-3, 5.0e-3
    grid = FluidGrid(shape=(18, 18, 5), spacing=H, origin=(-9.0e-3, -9.0e-3, 0.0))
    omega = 3.0  # [rad/s]
    ib = ImmersedBoundary(grid, sphere_count=0, max_radius=H, options=CouplingOptions(delta=delta), device=device)
    wall_omega = wp.array([omega, omega], dtype=wp.float32, device=device)
    markers = MarkerSet.for_drum(radius=radius, width=width, spacing=0.5 * H, layer_thickness=H, device=device)
    ib.update_markers(markers=markers, wall_omega=wall_omega)
    rigid = []
    for axis in range(3):
        x = face_points(grid, axis)
        rigid.append((omega * np.stack([-x[..., 1], x[..., 0], 0.0 * x[..., 2]], axis=-1)[..., axis]).astype(np.float32))
    velocity = FaceField.zeros(grid, device=device)
    velocity.assign(tuple(rigid))
    ib.interpolate(velocity=velocity, markers=markers, wall_omega=wall_omega)
    target = markers.target_velocity.numpy()
    position = markers.position.numpy()
    np.testing.assert_allclose(target, omega * np.stack([-position[:, 1], position[:, 0], 0 * position[:, 2]], axis=-1), atol=1e-6)
    np.testing.assert_allclose(markers.velocity.numpy(), target, atol=1e-5 * omega * radius)


# --- marker layouts -------------------------------------------------------------------------


def nearest_neighbour_distances(points: np.ndarray) -> np.ndarray:
    d = np.linalg.norm(points[:, None, :] - points[None, :, :], axis=-1)
    np.fill_diagonal(d, np.inf)
    return d.min(axis=1)


@pytest.mark.parametrize("radius_cells", [4, 5, 8, 12])
def test_sphere_marker_layout(device, radius_cells):
    """Uhlmann's layout: N within 1 of (pi/3)(12 (r/h)^2 + 1) (rounding), all on the surface,
    nearest-neighbour distances between 0.8 h and 1.05 h (a Fibonacci spiral at that density:
    measured 0.87-0.99 h; a hexagonal lattice would give 1.07 h), weights summing to the shell of
    thickness h (float32 storage: 1e-6)."""
    r = radius_cells * H
    markers = MarkerSet.for_spheres(radius=np.array([r, 0.5 * r]), spacing=H, device=device)
    n = uhlmann_marker_count(r, H)
    assert abs(n - math.pi / 3 * (12 * radius_cells**2 + 1)) <= 1.0
    assert markers.markers_per_body[0] == n and markers.count == n + uhlmann_marker_count(0.5 * r, H)
    offsets = markers.offset.numpy()[:n].astype(np.float64)
    np.testing.assert_allclose(np.linalg.norm(offsets, axis=1), r, rtol=1e-6)
    nn = nearest_neighbour_distances(offsets)
    assert 0.8 * H <= nn.min() and nn.max() <= 1.05 * H
    weight = markers.weight.numpy().astype(np.float64)
    assert abs(weight[:n].sum() / sphere_shell_volume(r, H) - 1.0) < 1e-6
    assert abs(weight[:n].mean() / H**3 - 1.0) < 0.02  # dV_m ~ h^3 (exactly 1 + O((h/r)^2)/12)
    assert np.all(markers.body.numpy()[:n] == 0) and np.all(markers.body.numpy()[n:] == 1)


def test_fibonacci_directions_are_unit_and_balanced():
    """Unit vectors with a centroid near 0 (|mean| < 1/N: equal area per point)."""
    d = fibonacci_directions(315)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, rtol=1e-12)
    assert np.linalg.norm(d.mean(axis=0)) < 1.0 / 315


@pytest.mark.parametrize("spacing_cells", [0.5, 1.0])
def test_drum_marker_layout(device, spacing_cells):
    """Cylinder markers: on radius R, strictly between the end plates, at a spacing within
    [s/2, s] of the asked s (staggered rings: arc and ring steps are at most s), weights summing to
    the shell 2 pi R W h whatever s (float32 storage: 1e-6)."""
    radius, width, s = 0.0897, 0.0456, spacing_cells * 1.25e-3
    markers = MarkerSet.for_drum(radius=radius, width=width, spacing=s, layer_thickness=1.25e-3, device=device)
    x = markers.offset.numpy().astype(np.float64)
    np.testing.assert_allclose(np.hypot(x[:, 0], x[:, 1]), radius, rtol=1e-6)
    assert x[:, 2].min() > 0.0 and x[:, 2].max() < width
    ring = x[np.isclose(x[:, 2], x[0, 2])]
    arc = 2 * math.pi * radius / len(ring)
    dz = np.diff(np.unique(np.round(x[:, 2], 9))).max()
    assert 0.5 * s <= arc <= s and 0.5 * s <= dz <= s
    assert abs(markers.weight.numpy().astype(np.float64).sum() / (2 * math.pi * radius * width * 1.25e-3) - 1.0) < 1e-5


# --- rigid-motion fit and volume forcing -----------------------------------------------------


def sphere_scene(device, centres, radius, options=CouplingOptions(), grid=None):
    grid = grid or FluidGrid(shape=(16, 16, 16), spacing=H, origin=(-8.0e-3,) * 3)
    n = len(centres)
    ib = ImmersedBoundary(grid, sphere_count=n, max_radius=radius, options=options, device=device)
    position = vec3d(centres, device)
    radii = wp.array(np.full(n, radius), dtype=wp.float32, device=device)
    ib.compute_solid_fraction(position=position, radius=radii)
    rho = wp.zeros(grid.shape, dtype=wp.float32, device=device)
    mu = wp.zeros(grid.shape, dtype=wp.float32, device=device)
    ib.compute_mixture_fields(fluid_density=919.0, particle_density=2490.0, fluid_viscosity=0.064, density_out=rho, viscosity_out=mu)
    return grid, ib, position, radii, rho


def rigid_field(grid, centre, velocity, omega):
    return tuple((velocity[a] + np.cross(omega, face_points(grid, a) - centre)[..., a]).astype(np.float32) for a in range(3))


def test_rigid_fit_returns_rigid_motion(device):
    """For u = U + Omega x r on the faces (variable rho from alpha), the alpha rho-weighted fit
    returns U and Omega to float32 round-off (1e-5 of |U| + |Omega| r). The naive ratios differ
    by what the discrete control volumes' centroid and inertia differ from the sphere's: P_a/m_a
    within 0.01 |Omega| h of U_a (measured 0.004), and L over the diagonal of the discrete inertia
    within 1% of |Omega| (measured 0.4%: the cubes make a slightly anisotropic body). The record's mass is sum alpha rho_face h^3 on each family (1e-5): the grid's own mass
    inside the sphere, which is below rho_p 4/3 pi r^3 (by 9% at r/h = 4) because straddling faces
    hold mixture density."""
    r = 4.0 * H
    centre = np.array([0.31, -0.17, 0.42]) * H
    grid, ib, position, radii, rho = sphere_scene(device, [centre], r)
    velocity_p, omega_p = np.array([0.12, -0.05, 0.31]), np.array([40.0, -25.0, 60.0])
    velocity = FaceField.zeros(grid, device=device)
    velocity.assign(rigid_field(grid, centre, velocity_p, omega_p))
    ib.fit_rigid_motion(velocity=velocity, density=rho, position=position, radius=radii)
    scale = np.linalg.norm(velocity_p) + np.linalg.norm(omega_p) * r
    np.testing.assert_allclose(ib.rigid_velocity.numpy()[0], velocity_p, atol=1e-5 * scale)
    np.testing.assert_allclose(ib.rigid_angular_velocity.numpy()[0] * r, omega_p * r, atol=1e-5 * scale)

    m = ib.moments.numpy()[0]
    mass = m[ibm.MOM_MASS]
    rc = rho.numpy().astype(np.float64)
    grid_mass = [np.sum(a.numpy() * face_density(rc, axis)) * H**3 for axis, a in enumerate(ib.solid_fraction.components)]
    np.testing.assert_allclose(mass, grid_mass, rtol=1e-5)
    assert np.all(mass < 2490.0 * 4 / 3 * math.pi * r**3)
    np.testing.assert_allclose(m[ibm.MOM_LINEAR] / mass, velocity_p, atol=0.01 * np.linalg.norm(omega_p) * H)
    np.testing.assert_allclose(m[ibm.MOM_ANGULAR] / m[ibm.MOM_INERTIA_DIAG], omega_p, atol=0.01 * np.linalg.norm(omega_p))


def test_rigidification_conserves_momentum(device):
    """P3: fit (U, Omega) to a random (non-rigid) field inside two spheres in contact, then blend each face
    u += alpha_s (u_rigid - u) (add_volume_force with the fitted motion, then apply_force).
    The grid's momentum sum rho_face u h^3 and angular momentum sum rho_face (x - c) x u h^3 are
    unchanged (the fit's normal equations with weights alpha rho are exactly these sums), to 1e-5
    of the sum of |terms| over the blended faces (float32 round-off of u); the blend itself moves
    the interior far (it is no identity)."""
    r = 3.5 * H
    centres = np.array([[-3.4e-3, 0.2e-3, 0.1e-3], [3.4e-3, -0.1e-3, 0.3e-3]])  # overlapping by 2.7% of d
    grid, ib, position, radii, rho = sphere_scene(device, centres, r)
    rng = np.random.default_rng(7)
    velocity = FaceField.zeros(grid, device=device)
    velocity.assign(tuple(0.1 * c for c in random_faces(grid, rng)))
    ib.fit_rigid_motion(velocity=velocity, density=rho, position=position, radius=radii)
    dt = 1.0e-3
    force = FaceField.zeros(grid, device=device)
    ib.add_volume_force(velocity=velocity, density=rho, position=position, radius=radii, sphere_velocity=ib.rigid_velocity,
                        sphere_angular_velocity=ib.rigid_angular_velocity, dt=dt, force=force)
    before = [u.astype(np.float64) for u in velocity.numpy()]
    ib.apply_force(velocity=velocity, force=force, density=rho, dt=dt)
    after = [u.astype(np.float64) for u in velocity.numpy()]
    rc = rho.numpy().astype(np.float64)
    centre = np.array([0.7e-3, -2.0e-3, 1.1e-3])
    change_p, change_l, scale = np.zeros(3), np.zeros(3), 0.0
    for axis in range(3):
        mass = face_density(rc, axis) * H**3
        e = np.zeros(3)
        e[axis] = 1.0
        arm = np.cross(face_points(grid, axis) - centre, e)  # (x - c) x e_a
        delta = mass * (after[axis] - before[axis])
        change_p[axis] = delta.sum()
        change_l += (delta[..., None] * arm).sum(axis=(0, 1, 2))
        blended = force.components[axis].numpy() != 0.0
        scale += np.abs(mass * before[axis])[blended].sum()
    assert np.abs(change_p).max() < 1e-5 * scale
    assert np.abs(change_l).max() < 1e-5 * scale * np.linalg.norm(grid.extent)
    moved = max(np.abs(a - b).max() for a, b in zip(after, before))
    assert moved > 0.1


# --- the straddling-cell rule ---------------------------------------------------------------


def forcing_drive(device, centres, delta, fluid_only, marker_density, radius=4.0 * H):
    """One forcing pass on a fluid at rest towards spheres translating at U e_x, in the documented
    order: volume part (weight alpha_s) applied, then markers interpolate the result, F_m =
    rho_marker (U - U(X_m))/dt, spread (fluid_only or not), applied. Returns the x-faces'
    u_after/U, alpha, the volume force and the marker force."""
    grid = FluidGrid(shape=(24, 16, 16), spacing=H, origin=(-12.0e-3, -8.0e-3, -8.0e-3))
    grid, ib, position, radii, rho = sphere_scene(device, centres, radius, CouplingOptions(delta=delta), grid=grid)
    n = len(centres)
    speed, dt = 0.2, 1.0e-4
    sphere_velocity = vec3(np.tile([speed, 0.0, 0.0], (n, 1)), device)
    sphere_omega = vec3(np.zeros((n, 3)), device)
    velocity = FaceField.zeros(grid, device=device)
    volume_force = FaceField.zeros(grid, device=device)
    ib.add_volume_force(velocity=velocity, density=rho, position=position, radius=radii, sphere_velocity=sphere_velocity,
                        sphere_angular_velocity=sphere_omega, dt=dt, force=volume_force)
    ib.apply_force(velocity=velocity, force=volume_force, density=rho, dt=dt)
    markers = MarkerSet.for_spheres(radius=np.full(n, radius), spacing=H, device=device)
    ib.update_markers(markers=markers, position=position, velocity=sphere_velocity, angular_velocity=sphere_omega)
    ib.interpolate(velocity=velocity, markers=markers)
    ib.compute_marker_force(markers=markers, density=marker_density, dt=dt)
    marker_force = FaceField.zeros(grid, device=device)
    ib.spread(markers=markers, force=marker_force, fluid_only=fluid_only)
    ib.apply_force(velocity=velocity, force=marker_force, density=rho, dt=dt)
    after = velocity.numpy()
    return after[0] / speed, ib.solid_fraction.x.numpy(), volume_force.x.numpy(), marker_force.x.numpy()


@pytest.mark.parametrize("delta", DELTAS)
def test_no_face_is_driven_past_its_target(device, delta):
    """The straddling-cell rule: the volume part drives the solid part alpha of a face, the markers
    (spread with weight 1 - alpha, force density from rho_f) only its fluid part, so a pass from
    rest never carries a face past the sphere's velocity (drive <= 1 + 1e-5, float32), faces wholly
    inside reach it exactly and get no marker force, wholly fluid faces get no volume force. Also
    for two spheres touching, and overlapping by 2% of d (where alpha_1 + alpha_2 > 1 each is
    divided by the overlap divisor; without it those faces overshoot by 7%). Without the rule (full-weight spreading with the rho_p of
    docs/METHOD.md's F = rho_p (U_p - U)/dt) faces overshoot by >= 20% (measured 1.28-1.32): the check
    has teeth."""
    one = [[0.23e-3, -0.31e-3, 0.17e-3]]
    direction = np.array([1.0, 0.3, -0.2]) / np.linalg.norm([1.0, 0.3, -0.2])
    first = np.array([-4.1e-3, 0.2e-3, -0.1e-3])
    touching = [first, first + 8.0e-3 * direction]
    overlapping = [first, first + 0.98 * 8.0e-3 * direction]  # a contact overlap of 2% of d
    for centres in (one, touching, overlapping):
        drive, alpha, volume_force, marker_force = forcing_drive(device, centres, delta, True, 919.0)
        assert drive.max() <= 1.0 + 1e-5
        assert drive.min() >= -1e-6
        solid, fluid = alpha >= 1.0, alpha <= 0.0
        np.testing.assert_allclose(drive[solid & (np.abs(volume_force) > 0)], 1.0, atol=1e-5)
        assert np.all(marker_force[solid] == 0.0)
        assert np.all(volume_force[fluid] == 0.0)
        assert np.abs(marker_force[~solid]).max() > 0.0
    drive, *_ = forcing_drive(device, one, delta, False, 2490.0)
    assert drive.max() > 1.2


# --- graph capture ---------------------------------------------------------------------------


def test_coupling_sequence_captures_and_replays(device):
    """Every launch function is capturable (no allocation, no read-back): the whole P2 + P3 sequence
    captured once and replayed gives the eager results bit for bit on the CPU (to round-off on CUDA,
    whose atomics add in any order)."""
    r = 3.0 * H
    grid = FluidGrid(shape=(14, 12, 12), spacing=H, origin=(-7.0e-3, -6.0e-3, 0.0))
    centres = np.array([[-2.9e-3, 0.1e-3, 6.2e-3], [3.2e-3, -0.3e-3, 6.0e-3]])
    rng = np.random.default_rng(9)
    ib = ImmersedBoundary(grid, sphere_count=2, max_radius=r, device=device)
    position = vec3d(centres, device)
    radii = wp.array([r, r], dtype=wp.float32, device=device)
    sphere_velocity = vec3(rng.standard_normal((2, 3)) * 0.1, device)
    sphere_omega = vec3(rng.standard_normal((2, 3)) * 10.0, device)
    markers = MarkerSet.for_spheres(radius=np.array([r, r]), spacing=H, device=device)
    drum = MarkerSet.for_drum(radius=5.0e-3, width=12.0e-3, spacing=H, layer_thickness=H, device=device)
    wall_omega = wp.array([2.0, 2.0], dtype=wp.float32, device=device)
    velocity = FaceField.zeros(grid, device=device)
    initial = FaceField.zeros(grid, device=device)
    initial.assign(random_faces(grid, rng))
    force = FaceField.zeros(grid, device=device)
    rho = wp.zeros(grid.shape, dtype=wp.float32, device=device)
    mu = wp.zeros(grid.shape, dtype=wp.float32, device=device)

    def sequence():
        velocity.assign(initial)  # device-to-device copies are capturable
        for c in force.components:
            c.zero_()
        ib.compute_solid_fraction(position=position, radius=radii)
        ib.compute_mixture_fields(fluid_density=919.0, particle_density=2490.0, fluid_viscosity=0.064, density_out=rho, viscosity_out=mu)
        ib.add_volume_force(velocity=velocity, density=rho, position=position, radius=radii, sphere_velocity=sphere_velocity,
                            sphere_angular_velocity=sphere_omega, dt=1e-4, force=force)
        ib.apply_force(velocity=velocity, force=force, density=rho, dt=1e-4)
        for m in (markers, drum):
            ib.update_markers(markers=m, position=position, velocity=sphere_velocity, angular_velocity=sphere_omega, wall_omega=wall_omega)
            ib.interpolate(velocity=velocity, markers=m, wall_omega=wall_omega)
            ib.compute_marker_force(markers=m, density=919.0, dt=1e-4)
            ib.spread(markers=m, force=force, fluid_only=True)
        ib.fit_rigid_motion(velocity=velocity, density=rho, position=position, radius=radii)

    def snapshot():
        return [*force.numpy(), *velocity.numpy(), rho.numpy(), markers.velocity.numpy(), drum.force.numpy(), marker_force_per_body(markers)[0],
                ib.moments.numpy(), ib.rigid_velocity.numpy()]

    sequence()
    eager = snapshot()
    with wp.ScopedCapture(device) as capture:
        sequence()
    for c in force.components:
        c.fill_(7.0)
    ib.moments.zero_()
    wp.capture_launch(capture.graph)
    exact = not wp.get_device(device).is_cuda  # CUDA atomics add in any order: equal to round-off
    for a, b in zip(snapshot(), eager):
        if exact:
            np.testing.assert_array_equal(a, b)
        else:
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5 * np.abs(b).max())
    assert np.abs(eager[0]).max() > 0.0
