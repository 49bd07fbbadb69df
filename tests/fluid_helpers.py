"""Shared pieces of the fluid tests: a manufactured no-slip flow, exact derivatives, a float64
reference of the pressure operator, the markers' force per body. Host-side numpy only."""

from __future__ import annotations

import numpy as np

FD_STEP = 1.0e-3  # [m] step of the 4th-order central differences that stand in for exact derivatives


def derivative(f, x: tuple, axis: int, step: float = FD_STEP):
    """d f / d x_axis by 4th-order central differences (truncation ~ step^4 f^(5) / 30 ~ 1e-11 for
    the O(1)-wavenumber fields used here, far below the O(h^2) ~ 1e-3 errors the tests measure)."""

    def at(offset):
        shifted = list(x)
        shifted[axis] = shifted[axis] + offset
        return f(*shifted)

    return (-at(2 * step) + 8 * at(step) - 8 * at(-step) + at(-2 * step)) / (12 * step)


# --- a divergence-free flow that vanishes on every wall of the unit box ---------------------------
#
# U = curl(psi1 e_x + psi3 e_z), psi1 = sin(pi x) sin^2(pi y) sin^2(pi z), psi3 = sin^2(pi x) sin^2(pi y) sin(pi z):
# every component and the normal flux vanish on all six faces of [0, 1]^3 (no-slip, plates at rest).


def stream_x(x, y, z):
    return np.sin(np.pi * x) * np.sin(np.pi * y) ** 2 * np.sin(np.pi * z) ** 2


def stream_z(x, y, z):
    return np.sin(np.pi * x) ** 2 * np.sin(np.pi * y) ** 2 * np.sin(np.pi * z)


def box_flow(axis: int, x, y, z):
    """Component ``axis`` of U [m/s] (amplitude ~pi)."""
    p = np.pi
    if axis == 0:
        return np.sin(p * x) ** 2 * p * np.sin(2 * p * y) * np.sin(p * z)
    if axis == 1:
        return np.sin(p * x) * np.sin(p * y) ** 2 * p * np.sin(2 * p * z) - p * np.sin(2 * p * x) * np.sin(p * y) ** 2 * np.sin(p * z)
    return -np.sin(p * x) * p * np.sin(2 * p * y) * np.sin(p * z) ** 2


def box_flow_discrete_curl(grid, amplitude: float):
    """amplitude * U as the discrete curl of the vector potential sampled on cell edges: exactly
    divergence-free on the MAC grid (so the first projection does not change it), zero on walls."""
    h = grid.spacing
    fields = []
    for axis in range(3):
        x, y, z = grid.face_centres(axis)
        if axis == 0:  # u = d_y A_z
            f = (stream_z(x, y + h / 2, z) - stream_z(x, y - h / 2, z)) / h
        elif axis == 1:  # v = d_z A_x - d_x A_z
            f = (stream_x(x, y, z + h / 2) - stream_x(x, y, z - h / 2)) / h - (stream_z(x + h / 2, y, z) - stream_z(x - h / 2, y, z)) / h
        else:  # w = -d_y A_x
            f = -(stream_x(x, y + h / 2, z) - stream_x(x, y - h / 2, z)) / h
        fields.append(amplitude * f)
    return fields


def box_density(x, y, z):
    """Smooth density [kg/m^3] from 919 (oil) to 919 * 2.7: the drum's ratio."""
    return 919.0 * (1.0 + 0.85 * (1.0 + np.cos(np.pi * x) * np.cos(np.pi * y) * np.cos(np.pi * z)))


def box_viscosity(x, y, z, scale: float = 1.0):
    """Smooth dynamic viscosity [Pa s], varying by a factor 3 (tests the variable-mu stress), times ``scale``."""
    return scale * 18.0 * (1.0 + 0.5 * np.sin(np.pi * x) * np.sin(np.pi * y) * np.cos(np.pi * z) + 0.5 * x)


def momentum_terms(axis: int, x, y, z, viscosity_scale: float = 1.0):
    """At the given points, for the d = ``axis`` component of U:
    (rho U_d, div(rho U U_d), div(mu (grad U_d + d_d U))) [kg/m^2/s, N/m^3 per (m/s)^2, N/m^3 per m/s]."""
    pts = (x, y, z)
    rho_u = box_density(*pts) * box_flow(axis, *pts)
    advective = sum(
        derivative(lambda a, b, c, j=j: box_density(a, b, c) * box_flow(j, a, b, c) * box_flow(axis, a, b, c), pts, j) for j in range(3)
    )

    def stress(j):
        return lambda a, b, c: box_viscosity(a, b, c, viscosity_scale) * (
            derivative(lambda *q: box_flow(axis, *q), (a, b, c), j) + derivative(lambda *q: box_flow(j, *q), (a, b, c), axis)
        )

    viscous = sum(derivative(stress(j), pts, j) for j in range(3))
    return rho_u, advective, viscous


class BoxFlowForcing:
    """Body force that makes u(x, t) = T(t) amplitude U(x) an exact solution (p = 0, g = 0) of
    d(rho u)/dt + div(rho u u) = div(mu (grad u + grad u^T)) + f, with T(t) = 1 + 0.5 sin(omega t),
    mu = box_viscosity times ``viscosity_scale``."""

    def __init__(self, grid, *, amplitude: float, omega: float, viscosity_scale: float = 1.0):
        self.amplitude = amplitude
        self.omega = omega
        self.terms = [momentum_terms(axis, *grid.face_centres(axis), viscosity_scale) for axis in range(3)]
        self.exact_shape = [box_flow(axis, *grid.face_centres(axis)) for axis in range(3)]

    def time_factor(self, t):
        return 1.0 + 0.5 * np.sin(self.omega * t), 0.5 * self.omega * np.cos(self.omega * t)

    def force(self, t):
        """f at time t on the three face families [N/m^3], float32."""
        T, dT = self.time_factor(t)
        a = self.amplitude
        return [
            (dT * a * rho_u + T * T * a * a * adv - T * a * visc).astype(np.float32)
            for rho_u, adv, visc in self.terms
        ]

    def exact(self, t):
        """u(t) on the three face families [m/s] (float64)."""
        T, _ = self.time_factor(t)
        return [T * self.amplitude * U for U in self.exact_shape]


# --- float64 reference of the pressure operator -------------------------------------------------


def apply_pressure_operator(x: np.ndarray, rho: np.ndarray) -> np.ndarray:
    """(A x)_c = sum over open faces of beta_f (x_c - x_nb), beta_f = 2 / (rho_c + rho_nb), walls closed."""
    out = np.zeros_like(x, dtype=np.float64)
    for axis in range(3):
        xa = np.moveaxis(x.astype(np.float64), axis, 0)
        ra = np.moveaxis(rho.astype(np.float64), axis, 0)
        oa = np.moveaxis(out, axis, 0)
        flux = 2.0 / (ra[1:] + ra[:-1]) * (xa[1:] - xa[:-1])
        oa[:-1] -= flux
        oa[1:] += flux
    return out


def divergence(u, v, w, h):
    """Cell divergence of a face velocity [1/s] (float64)."""
    u, v, w = (np.asarray(a, dtype=np.float64) for a in (u, v, w))
    return (np.diff(u, axis=0) + np.diff(v, axis=1) + np.diff(w, axis=2)) / h


def solve_pressure_reference(b: np.ndarray, rho: np.ndarray, tolerance: float = 1e-12) -> np.ndarray:
    """A x = b (mean of b removed) by Jacobi-preconditioned CG in float64; mean-zero x."""
    b = np.asarray(b, dtype=np.float64) - np.mean(b)
    diag = np.zeros_like(b)
    for axis in range(3):  # diagonal: sum of the open-face coefficients
        ra = np.moveaxis(rho.astype(np.float64), axis, 0)
        da = np.moveaxis(diag, axis, 0)
        beta = 2.0 / (ra[1:] + ra[:-1])
        da[:-1] += beta
        da[1:] += beta
    x = np.zeros_like(b)
    r = b.copy()
    z = r / diag
    p = z.copy()
    rz = np.sum(r * z)
    for _ in range(20 * b.size):
        q = apply_pressure_operator(p, rho)
        alpha = rz / np.sum(p * q)
        x += alpha * p
        r -= alpha * q
        if np.linalg.norm(r) <= tolerance * np.linalg.norm(b):
            break
        z = r / diag
        rz_new = np.sum(r * z)
        p = z + rz_new / rz * p
        rz = rz_new
    return x - x.mean()


def rotating_lid_lubrication(grid, *, omega: float, viscosity: float):
    """Steady Stokes flow under a lid z = W turning at omega about the z axis, plate z = 0 and the
    side walls at rest, far (several W) from the side walls: plane Couette omega (z/W) e_z x r plus
    the lubrication (Hele-Shaw) flow that returns the Couette depth flux (omega W / 2) e_z x r the
    square side walls block: u_h = omega (z/W) e_z x r - z (W - z) grad(p) / (2 mu), with the
    depth-integrated continuity (W^3 / 12 mu) lap(p) = 0 and zero total normal flux at the walls,
    solved discretely on the grid's cells. Returns (u, v) on x- and y-faces [m/s]."""
    nx, ny, nz = grid.shape
    h = grid.spacing
    W = nz * h
    xc = grid.origin[0] + h * (np.arange(nx) + 0.5)
    yc = grid.origin[1] + h * (np.arange(ny) + 0.5)
    half_flux = 0.5 * omega * W  # depth flux of the Couette profile per unit (e_z x r)
    # (kappa / h) A2 p = depth flux the walls block, per wall cell; A2 = the unit-coefficient 2D
    # operator (apply_pressure_operator with rho = 1)
    blocked = np.zeros((nx, ny, 1))
    blocked[0, :, 0] += half_flux * yc  # Q_x = -half_flux y leaves through x = x0 with outward normal -x
    blocked[-1, :, 0] -= half_flux * yc
    blocked[:, 0, 0] -= half_flux * xc
    blocked[:, -1, 0] += half_flux * xc
    kappa = W**3 / (12.0 * viscosity)
    p = solve_pressure_reference(blocked * h / kappa, np.ones((nx, ny, 1)))[:, :, 0]
    out = []
    for axis in range(2):
        X, Y, Z = grid.face_centres(axis)
        grad = np.zeros(grid.face_shape(axis))
        if axis == 0:
            grad[1:-1] = ((p[1:] - p[:-1]) / h)[:, :, None]
            couette = -omega * Y * Z / W
        else:
            grad[:, 1:-1] = ((p[:, 1:] - p[:, :-1]) / h)[:, :, None]
            couette = omega * X * Z / W
        out.append(couette - grad * Z * (W - Z) / (2.0 * viscosity))
    return out


# --- what the markers push on the liquid, per body ------------------------------------------------


def marker_force_per_body(markers) -> tuple[np.ndarray, np.ndarray]:
    """Per body of a MarkerSet: sum_m F_m dV_m [N] and sum_m offset_m x F_m dV_m [N m] (about the
    body centre), shapes (B, 3). float32 and summed in marker order, as a one-thread-per-marker
    kernel with float32 atomics adds them on the CPU."""
    body = markers.body.numpy()
    f = markers.force.numpy() * markers.weight.numpy()[:, None]
    torque = np.cross(markers.offset.numpy(), f)
    body_force = np.zeros((markers.body_count, 3), dtype=np.float32)
    body_torque = np.zeros((markers.body_count, 3), dtype=np.float32)
    np.add.at(body_force, body, f)
    np.add.at(body_torque, body, torque)
    return body_force, body_torque
