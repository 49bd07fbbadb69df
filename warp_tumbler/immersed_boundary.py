"""Particle-liquid coupling, host side: Lagrangian markers and the launches of kernels/ibm.py.

``MarkerSet.for_spheres`` / ``MarkerSet.for_drum`` build the markers once (numpy, then device
arrays); ``ImmersedBoundary`` owns the coupling's device arrays (solid fraction of every face and
cell, per-sphere moments, the fitted rigid motion) and launches the kernels. Every method only
launches kernels on arrays allocated in a constructor: nothing is read back or allocated inside a
step, so a whole coupled step can be captured in a graph.

The order in which a coupled fluid step calls these primitives, for the default direct forcing and
for the seed's coupling, is in warp_tumbler/liquid.py's module docstring; docs/METHOD.md section 4
gives the method and docs/COUPLING.md the primitives and the reasons.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import warp as wp

from warp_tumbler.config import liquid_default
from warp_tumbler.fluid_grid import FaceField, FluidGrid
from warp_tumbler.kernels import ibm

__all__ = [
    "DELTA_KERNELS",
    "SOLID_FRACTION_METHODS",
    "CouplingOptions",
    "uhlmann_marker_count",
    "fibonacci_directions",
    "sphere_shell_volume",
    "MarkerSet",
    "ImmersedBoundary",
    "box_width_for",
]

DELTA_KERNELS = {"roma3": ibm.DELTA_ROMA3, "peskin4": ibm.DELTA_PESKIN4}
"""Regularised delta kernels by name: Roma et al. 1999 (3 points per axis), Peskin 2002 (4 points)."""
DELTA_SUPPORT = {"roma3": 3, "peskin4": 4}
"""Grid points per axis in each kernel's support."""
SOLID_FRACTION_METHODS = {"subsample": ibm.FRACTION_SUBSAMPLE, "corner": ibm.FRACTION_CORNER}

_CUDA_BLOCK = 256  # threads per block of the moment reduction on CUDA; the CPU runs 1


@dataclass(frozen=True, kw_only=True)
class CouplingOptions:
    """How the coupling primitives discretise (fixed when ``ImmersedBoundary`` is built)."""

    delta: str = liquid_default("delta_kernel")
    """Regularised delta kernel: "roma3" or "peskin4"."""
    solid_fraction: str = liquid_default("solid_fraction")
    """alpha of a cube: "subsample" (samples_per_axis^3 points of a smoothed indicator; default, see
    docs/COUPLING.md for the measured accuracy) or "corner" (Kempe & Froehlich 2012, 8 corners)."""
    samples_per_axis: int = 2
    """Sub-samples per axis for "subsample"; 2 costs what the corner formula costs."""
    marker_retraction: float = 0.0
    """Sphere markers sit this many cells inside the surface (Breugem 2012 retracts them by 0.3 h so
    the diffuse interface does not make the sphere act larger); 0 puts them on the surface."""

    def __post_init__(self):
        if self.delta not in DELTA_KERNELS:
            raise ValueError(f"CouplingOptions.delta must be one of {tuple(DELTA_KERNELS)}, got {self.delta!r}")
        if self.solid_fraction not in SOLID_FRACTION_METHODS:
            raise ValueError(f"CouplingOptions.solid_fraction must be one of {tuple(SOLID_FRACTION_METHODS)}, got {self.solid_fraction!r}")
        if not 1 <= self.samples_per_axis <= 16:
            raise ValueError(f"CouplingOptions.samples_per_axis must be in [1, 16], got {self.samples_per_axis}")
        if not 0.0 <= self.marker_retraction <= 1.0:
            raise ValueError(f"CouplingOptions.marker_retraction must be in [0, 1] cells, got {self.marker_retraction}")

    @property
    def delta_kind(self) -> int:
        return int(DELTA_KERNELS[self.delta])

    @property
    def smoothing_half_width_cells(self) -> float:
        """How far past the surface [cells] a sample's indicator reaches (0 for the corner formula)."""
        return 0.5 / self.samples_per_axis if self.solid_fraction == "subsample" else 0.0


# --- marker layout (host, numpy) -------------------------------------------------------------


def uhlmann_marker_count(radius: float, spacing: float) -> int:
    """N = (pi/3)(12 (r/h)^2 + 1), rounded (Uhlmann 2005): markers about h apart on a sphere of
    radius r [m] for cells of edge h [m]."""
    return max(1, int(round(math.pi / 3.0 * (12.0 * (radius / spacing) ** 2 + 1.0))))


def sphere_shell_volume(radius: float, thickness: float) -> float:
    """Volume [m^3] of the spherical shell of the given thickness centred on radius r:
    (4 pi/3)((r + t/2)^3 - (r - t/2)^3) = (pi t/3)(12 r^2 + t^2)."""
    return math.pi * thickness / 3.0 * (12.0 * radius**2 + thickness**2)


def fibonacci_directions(count: int) -> np.ndarray:
    """``count`` unit vectors on a golden-angle (Fibonacci) spiral: z_i = 1 - (2i + 1)/N, equal
    area per point, nearest-neighbour distances within ~13% of each other (no close pair at the
    poles, unlike the Saff-Kuijlaars spiral). Shape (count, 3), float64."""
    i = np.arange(count, dtype=np.float64)
    z = 1.0 - (2.0 * i + 1.0) / count
    theta = math.pi * (3.0 - math.sqrt(5.0)) * i
    s = np.sqrt(np.maximum(1.0 - z * z, 0.0))
    return np.stack([s * np.cos(theta), s * np.sin(theta), z], axis=-1)


@dataclass(kw_only=True)
class MarkerSet:
    """Lagrangian markers, each fixed in the frame of one body (a sphere, or the drum).

    A sphere's frame translates with it (the layout is isotropic, so it need not turn); the drum's
    frame is the lab frame (the cylinder is axisymmetric). All device arrays; M = count markers,
    B = body_count bodies.
    """

    count: int
    """M, markers in the set."""
    body_count: int
    """B, bodies the markers belong to (spheres, or 1 for the drum)."""
    body: wp.array
    """Body index of each marker, int32, shape (M,)."""
    offset: wp.array
    """Marker position minus its body centre [m], vec3, shape (M,)."""
    weight: wp.array
    """Volume dV_m of each marker's share of the forcing layer [m^3], float32, shape (M,): the
    layer is the shell of thickness h (one cell) around the surface, so dV_m ~ h^3 at spacing h."""
    position: wp.array
    """Marker positions X_m [m], vec3d, shape (M,) (written by ImmersedBoundary.update_markers)."""
    target_velocity: wp.array
    """Rigid-body velocity of the surface at X_m [m/s], vec3, shape (M,) (update_markers)."""
    velocity: wp.array
    """Fluid velocity interpolated to X_m [m/s], vec3, shape (M,) (ImmersedBoundary.interpolate)."""
    force: wp.array
    """Forcing density F_m [N/m^3], vec3, shape (M,) (compute_marker_force); spreads as
    f(x) = sum_m F_m delta_h(x - X_m) dV_m."""
    markers_per_body: np.ndarray
    """Host copy: markers of each body, int, shape (B,)."""
    frame_position: wp.array | None = None
    """Drum sets only: the frame's origin (the drum axis at z = 0) [m], vec3d, shape (1,)."""
    frame_velocity: wp.array | None = None
    """Drum sets only: zero [m/s], vec3, shape (1,)."""
    frame_angular_velocity: wp.array | None = None
    """Drum sets only: (0, 0, Omega) [rad/s], vec3, shape (1,), set from wall_omega on update."""

    @classmethod
    def from_arrays(cls, *, body: np.ndarray, offset: np.ndarray, weight: np.ndarray, body_count: int, device=None, drum: bool = False) -> MarkerSet:
        """A set from host arrays: body index (M,), offset from the body centre [m] (M, 3), weight
        dV_m [m^3] (M,). ``drum``: give the set its own one-body frame (see for_drum)."""
        m = len(body)
        vec3 = lambda a: wp.array(np.ascontiguousarray(a, dtype=np.float32), dtype=wp.vec3, device=device)  # noqa: E731
        zeros3 = lambda n: wp.zeros(n, dtype=wp.vec3, device=device)  # noqa: E731
        frames = {}
        if drum:
            frames = dict(
                frame_position=wp.zeros(1, dtype=wp.vec3d, device=device),
                frame_velocity=zeros3(1),
                frame_angular_velocity=zeros3(1),
            )
        return cls(
            count=m,
            body_count=body_count,
            body=wp.array(body.astype(np.int32), dtype=wp.int32, device=device),
            offset=vec3(offset),
            weight=wp.array(weight.astype(np.float32), dtype=wp.float32, device=device),
            position=wp.array(np.asarray(offset, dtype=np.float64), dtype=wp.vec3d, device=device),
            target_velocity=zeros3(m),
            velocity=zeros3(m),
            force=zeros3(m),
            markers_per_body=np.bincount(body, minlength=body_count),
            **frames,
        )

    @classmethod
    def for_spheres(cls, *, radius: np.ndarray, spacing: float, retraction: float = 0.0, device=None) -> MarkerSet:
        """Markers on spheres of the given radii [m] (shape (N,)) for cells of edge ``spacing`` h [m]:
        uhlmann_marker_count(r, h) per sphere on a Fibonacci spiral at radius r, each weighted
        dV_m = sphere_shell_volume(r, h) / N (so dV_m ~ h^3, and the weights of a sphere sum to the
        shell of thickness h, Uhlmann's choice). retraction [m]: the markers sit on r - retraction
        instead (Breugem 2012), counted and weighted for that radius."""
        radius = np.atleast_1d(np.asarray(radius, dtype=np.float64)) - float(retraction)
        bodies, offsets, weights = [], [], []
        for b, r in enumerate(radius):
            n = uhlmann_marker_count(r, spacing)
            bodies.append(np.full(n, b))
            offsets.append(r * fibonacci_directions(n))
            weights.append(np.full(n, sphere_shell_volume(r, spacing) / n))
        return cls.from_arrays(
            body=np.concatenate(bodies), offset=np.concatenate(offsets), weight=np.concatenate(weights), body_count=len(radius), device=device
        )

    @classmethod
    def for_drum(cls, *, radius: float, width: float, spacing: float, layer_thickness: float, device=None) -> MarkerSet:
        """Markers on the drum's cylinder (radius R [m], axis z through x = y = 0, z in [0, W]) on a
        staggered ring lattice at about ``spacing`` [m] (docs/METHOD.md asks h/2 to h): n_z rings at
        z = (k + 1/2) W / n_z, n_theta markers per ring, alternate rings turned by half a step.
        Weights: area per marker times ``layer_thickness`` (h), so they sum to the shell
        2 pi R W h whatever the spacing."""
        n_theta = max(3, math.ceil(2.0 * math.pi * radius / spacing - 1e-9))
        n_z = max(1, math.ceil(width / spacing - 1e-9))
        k, j = np.meshgrid(np.arange(n_z), np.arange(n_theta), indexing="ij")
        theta = 2.0 * math.pi * (j + 0.5 * (k % 2)) / n_theta
        z = (k + 0.5) * width / n_z
        offset = np.stack([radius * np.cos(theta), radius * np.sin(theta), z], axis=-1).reshape(-1, 3)
        weight = np.full(len(offset), (2.0 * math.pi * radius / n_theta) * (width / n_z) * layer_thickness)
        return cls.from_arrays(body=np.zeros(len(offset), dtype=np.int32), offset=offset, weight=weight, body_count=1, device=device, drum=True)


# --- launches --------------------------------------------------------------------------------


def box_width_for(*, max_radius: float, spacing: float, smoothing_half_width_cells: float = 0.0) -> int:
    """Entries per axis of the local box around a sphere: all control volumes that can meet the ball
    of radius r + smoothing lie in floor(2 R) + 2 consecutive entries, R = (r + smoothing)/h."""
    reach = max_radius / spacing + smoothing_half_width_cells
    return int(math.floor(2.0 * reach + 1e-9)) + 2


class ImmersedBoundary:
    """The coupling primitives on one grid and device (warp_tumbler/liquid.py calls them in a step's order).

    Arrays it owns (float32 unless said):
    - ``solid_fraction``: alpha on each face family's control volumes (FaceField).
    - ``cell_solid_fraction``: alpha per pressure cell, shape grid.shape.
    - ``overlap_divisor``: max(1, sum over spheres of alpha_s) per face (FaceField): where spheres
      overlap (contacts) the volume force and the rigid fit weight each sphere by alpha_s / divisor.
    - ``moments``: per-sphere moment record, vec3d (float64), shape (N, ibm.MOMENT_SLOTS) (slots ibm.MOM_*).
    - ``rigid_velocity`` [m/s], ``rigid_angular_velocity`` [rad/s]: vec3, shape (N,), the fit.
    - ``wall_omega``: zeros(2), used when no end-plate angular velocity is passed.
    """

    def __init__(self, grid: FluidGrid, *, sphere_count: int, max_radius: float, options: CouplingOptions = CouplingOptions(), device=None):
        """grid: the fluid's FluidGrid; sphere_count: N, the length of the sphere arrays every call
        passes; max_radius: the largest radius [m] any call will pass (it sizes each sphere's box:
        a larger sphere would lose its outer cells); options: fixed for this object."""
        self.grid = grid
        self.options = options
        self.device = wp.get_device(device)
        self.sphere_count = int(sphere_count)
        self._grid = grid.device_struct()
        self.rule = ibm.FractionRule()
        self.rule.method = int(SOLID_FRACTION_METHODS[options.solid_fraction])
        self.rule.samples = int(options.samples_per_axis)
        self.rule.box_width = box_width_for(
            max_radius=max_radius, spacing=grid.spacing, smoothing_half_width_cells=options.smoothing_half_width_cells
        )
        self.box_entries = self.rule.box_width**3
        """Entries per sphere each sphere-centred launch covers."""
        self._delta = options.delta_kind
        dev = self.device
        self.solid_fraction = FaceField.zeros(grid, device=dev)
        self.overlap_divisor = FaceField.zeros(grid, device=dev)
        for divisor in self.overlap_divisor.components:
            divisor.fill_(1.0)
        self.cell_solid_fraction = wp.zeros(grid.shape, dtype=wp.float32, device=dev)
        n = max(self.sphere_count, 1)
        self.moments = wp.zeros((n, ibm.MOMENT_SLOTS), dtype=wp.vec3d, device=dev)
        self.rigid_velocity = wp.zeros(n, dtype=wp.vec3, device=dev)
        self.rigid_angular_velocity = wp.zeros(n, dtype=wp.vec3, device=dev)
        self.wall_omega = wp.zeros(2, dtype=wp.float32, device=dev)
        self._block = _CUDA_BLOCK if self.device.is_cuda else 1
        self.near_surface = self._near_surface_rule(gap=0.0, volume=True, drum_radius=0.0, drum_width=0.0)
        """ibm.NearSurfaceRule: the forcing left out near other surfaces (off until
        set_near_surface_exclusion)."""

    # -- forcing left out near other surfaces (docs/VALIDATION.md, Gondret bounces) --

    def _near_surface_rule(self, *, gap, volume, drum_radius, drum_width, position=None, radius=None,
                           neighbour_partner=None, neighbour_count=None) -> ibm.NearSurfaceRule:
        dev = self.device
        rule = ibm.NearSurfaceRule()
        rule.gap = float(gap)
        rule.volume = int(bool(volume))
        rule.drum_radius = float(drum_radius)
        rule.drum_width = float(drum_width)
        # placeholders while off: the kernels read nothing from them (gap 0 returns first)
        rule.sphere_position = position if position is not None else wp.zeros(1, dtype=wp.vec3d, device=dev)
        rule.sphere_radius = radius if radius is not None else wp.zeros(1, dtype=wp.float32, device=dev)
        rule.neighbour_partner = (neighbour_partner if neighbour_partner is not None
                                  else wp.full((1, 1), -1, dtype=wp.int32, device=dev))
        rule.neighbour_count = neighbour_count if neighbour_count is not None else wp.zeros(1, dtype=wp.int32, device=dev)
        return rule

    def set_near_surface_exclusion(self, *, gap: float, volume: bool, drum_radius: float, drum_width: float,
                                   position: wp.array, radius: wp.array, neighbour_partner: wp.array,
                                   neighbour_count: wp.array) -> None:
        """Leave out sphere forcing closer than ``gap`` [m] to a drum wall or a partner sphere (0: off):
        exclude_near_surface_markers zeroes such markers' force; with ``volume`` the volume force and
        the rigid fit also drop such cut faces (0 < alpha < 1). The drum: cylinder of ``drum_radius``
        about z, end plates z = 0 and ``drum_width`` [m]. position, radius: the spheres, the arrays
        the step passes (vec3d, float32, (N,)); neighbour_partner (K, N) int32 and
        neighbour_count (N,): the DEM's Verlet list, where partners are looked up."""
        self.near_surface = self._near_surface_rule(
            gap=gap, volume=volume, drum_radius=drum_radius, drum_width=drum_width, position=position, radius=radius,
            neighbour_partner=neighbour_partner, neighbour_count=neighbour_count)

    def exclude_near_surface_markers(self, *, markers: MarkerSet) -> None:
        """markers.force = 0 for sphere markers closer than the rule's gap to another surface (after
        compute_marker_force; nothing while the exclusion is off)."""
        if self.near_surface.gap > 0.0:
            wp.launch(ibm.exclude_near_surface_markers, dim=markers.count, device=self.device,
                      inputs=[self.near_surface, markers.body, markers.position], outputs=[markers.force])

    def keep_motion_in_contact(self, *, prescribed: wp.array, buoyant_gravity_step, velocity_after_contacts: wp.array,
                               angular_velocity_after_contacts: wp.array, velocity: wp.array,
                               angular_velocity: wp.array) -> None:
        """P3 for free spheres that touch a wall or a partner: the motion after their contacts plus
        buoyant_gravity_step = (1 - rho_f/rho_p) g dt [m/s], in place of the rigid fit in
        velocity / angular_velocity (needs set_near_surface_exclusion for the geometry)."""
        if self.sphere_count == 0:
            return
        wp.launch(ibm.keep_motion_in_contact, dim=self.sphere_count, device=self.device,
                  inputs=[self.near_surface, prescribed, wp.vec3(*buoyant_gravity_step), velocity_after_contacts,
                          angular_velocity_after_contacts], outputs=[velocity, angular_velocity])

    # -- solid fraction and mixture fields --

    def fraction_arrays(self) -> list[tuple[int, wp.array]]:
        """(location, alpha array) of the three face families and the cells."""
        return [*enumerate(self.solid_fraction.components), (int(ibm.CELLS), self.cell_solid_fraction)]

    def _divisor(self, location: int) -> wp.array:
        return self.overlap_divisor.components[location] if location < 3 else self.cell_solid_fraction

    def accumulate_solid_fraction(self, *, location: int, position: wp.array, radius: wp.array, fraction: wp.array) -> None:
        """fraction += alpha of every sphere on ``location`` (0, 1, 2 faces, ibm.CELLS cells); no zeroing
        or clamping (for tests and benchmarks)."""
        wp.launch(
            ibm.accumulate_solid_fraction,
            dim=(self.sphere_count, self.box_entries),
            inputs=[int(location), self._grid, self.rule, position, radius, fraction],
            device=self.device,
        )

    def compute_solid_fraction(self, *, position: wp.array, radius: wp.array) -> None:
        """alpha of every face control volume and pressure cell: sum over spheres, clamped at 1 (and
        the faces' overlap_divisor). position: sphere centres [m], vec3d (N,); radius [m], float32 (N,)."""
        for location, fraction in self.fraction_arrays():
            fraction.zero_()
            if self.sphere_count > 0:
                self.accumulate_solid_fraction(location=location, position=position, radius=radius, fraction=fraction)
            keep = int(location < 3)
            wp.launch(ibm.clamp_fraction, dim=fraction.shape, inputs=[keep, fraction, self._divisor(location)], device=self.device)

    def compute_mixture_fields(
        self, *, fluid_density: float, particle_density: float, fluid_viscosity: float, particle_viscosity: float | None = None,
        density_out: wp.array, viscosity_out: wp.array,
    ) -> None:
        """rho = rho_f + alpha (rho_p - rho_f), mu = mu_f + alpha (mu_p - mu_f) per cell from
        cell_solid_fraction. Densities [kg/m^3], viscosities [Pa s]; mu_p defaults to mu_f (see
        docs/COUPLING.md: the interior is rigidified every step, and a larger mu_p would only shrink
        the explicit viscous step)."""
        mu_p = fluid_viscosity if particle_viscosity is None else particle_viscosity
        wp.launch(
            ibm.mixture_fields,
            dim=self.grid.shape,
            inputs=[self.cell_solid_fraction, float(fluid_density), float(particle_density), float(fluid_viscosity), float(mu_p), density_out, viscosity_out],
            device=self.device,
        )

    # -- volume forcing and the rigid fit --

    def add_volume_force(
        self, *, velocity: FaceField, density: wp.array, position: wp.array, radius: wp.array, sphere_velocity: wp.array,
        sphere_angular_velocity: wp.array, dt: float, force: FaceField,
    ) -> None:
        """force += alpha_s rho_face (U_s + Omega_s x r - u)/dt on every face inside sphere s [N/m^3]
        (adds; zero ``force`` first; alpha_s divided by overlap_divisor, so compute_solid_fraction
        must have run for these positions). velocity: the face velocity to correct (u~) [m/s]; density:
        cell rho [kg/m^3] (rho_face is the mean of the two cells, as in the momentum kernel);
        sphere_velocity [m/s], sphere_angular_velocity [rad/s]: vec3 (N,). Applied as
        u += dt force / rho_face, each face moves the fraction alpha_s of the way to the rigid motion,
        so the same call with the fitted motion rigidifies the particle (P3)."""
        if self.sphere_count == 0:
            return
        for axis in range(3):
            wp.launch(
                ibm.add_volume_force[axis],
                dim=(self.sphere_count, self.box_entries),
                inputs=[self._grid, self.rule, float(dt), position, radius, sphere_velocity, sphere_angular_velocity, density,
                        self.overlap_divisor.components[axis], velocity.components[axis], self.near_surface,
                        force.components[axis]],
                device=self.device,
            )

    def apply_force(self, *, velocity: FaceField, force: FaceField, density: wp.array, dt: float) -> None:
        """velocity += dt force / rho_face on every interior face (in place; wall faces untouched):
        u~ after a forcing pass, the same update advance_momentum makes with its force argument.
        density: cell rho^{n+1} [kg/m^3]; force [N/m^3]; dt [s]."""
        n = wp.vec3i(*self.grid.shape)
        for axis in range(3):
            wp.launch(
                ibm.apply_face_force[axis],
                dim=self.grid.face_shape(axis),
                inputs=[n, float(dt), density, force.components[axis], velocity.components[axis]],
                device=self.device,
            )

    def accumulate_moments(self, *, velocity: FaceField, density: wp.array, position: wp.array, radius: wp.array) -> None:
        """``moments`` of the face velocity inside each sphere (slots ibm.MOM_*, weights
        w = alpha_s/divisor rho_face h^3, the weights add_volume_force uses), without the fit: with
        them sum_faces w (U + Omega x r - u) = m U + B^T Omega - P is what a volume-forcing pass to
        (U, Omega) gives the grid (kernels/coupling.py, add_forcing_impulse)."""
        if self.sphere_count == 0:
            return
        self.moments.zero_()
        chunks = (self.box_entries + self._block - 1) // self._block
        wp.launch_tiled(
            ibm.accumulate_rigid_moments,
            dim=[self.sphere_count, chunks],
            inputs=[self._grid, self.rule, position, radius, density, *self.overlap_divisor.components, *velocity.components,
                    self.near_surface, self.moments],
            block_dim=self._block,
            device=self.device,
        )

    def fit_rigid_motion(self, *, velocity: FaceField, density: wp.array, position: wp.array, radius: wp.array,
                         reaction: tuple | None = None) -> None:
        """Per sphere, the alpha rho-weighted moments of the face velocity inside it (``moments``:
        mass, linear momentum P = sum alpha rho u h^3, angular momentum L = sum alpha rho r x u h^3 and
        the discrete inertia) and the rigid motion (``rigid_velocity``, ``rigid_angular_velocity``)
        that carries the same P and L. reaction = (force [N], torque [N m], dt [s]): per-sphere
        force and torque the sphere gave away (its markers' push on the liquid); P and L lose
        dt force and dt torque before the fit, so blending to the fit hands them back."""
        if self.sphere_count == 0:
            return
        self.accumulate_moments(velocity=velocity, density=density, position=position, radius=radius)
        if reaction is not None:
            force, torque, dt = reaction
            wp.launch(ibm.add_reaction_to_moments, dim=self.sphere_count, inputs=[force, torque, float(dt)],
                      outputs=[self.moments], device=self.device)
        wp.launch(
            ibm.rigid_motion_from_moments, dim=self.sphere_count, inputs=[self.moments, self.rigid_velocity, self.rigid_angular_velocity], device=self.device
        )

    # -- markers --

    def update_markers(
        self, *, markers: MarkerSet, position: wp.array | None = None, velocity: wp.array | None = None,
        angular_velocity: wp.array | None = None, wall_omega: wp.array | None = None,
    ) -> None:
        """Marker positions and target velocities from their bodies. Spheres: position [m] vec3d,
        velocity [m/s], angular_velocity [rad/s] vec3, shape (N,). Drum sets: the frame turns at
        Omega = wall_omega[0] [rad/s] (the fluid solver's end-plate array; both plates turn with the
        drum), or 0 if none is given."""
        if markers.frame_position is not None:
            omega = self.wall_omega if wall_omega is None else wall_omega
            wp.launch(ibm.set_axial_spin, dim=1, inputs=[omega, 0, markers.frame_angular_velocity], device=self.device)
            position, velocity, angular_velocity = markers.frame_position, markers.frame_velocity, markers.frame_angular_velocity
        wp.launch(
            ibm.update_markers,
            dim=markers.count,
            inputs=[markers.body, markers.offset, position, velocity, angular_velocity, markers.position, markers.target_velocity],
            device=self.device,
        )

    def interpolate(self, *, velocity: FaceField, markers: MarkerSet, wall_omega: wp.array | None = None) -> None:
        """markers.velocity = U(X_m) = sum_q u_q delta_h(x_q - X_m) h^3, each component on its own
        faces; supports past a wall read mirrored ghosts (no-slip, with the end plates turning at
        wall_omega [rad/s], the fluid solver's array; at rest if None)."""
        omega = self.wall_omega if wall_omega is None else wall_omega
        for axis in range(3):
            wp.launch(
                ibm.interpolate_component[axis],
                dim=markers.count,
                inputs=[self._grid, self._delta, omega, velocity.components[axis], markers.position, markers.velocity],
                device=self.device,
            )

    def compute_marker_force(self, *, markers: MarkerSet, density: float, dt: float) -> None:
        """markers.force = rho (U_target - U(X_m)) / dt [N/m^3]. density [kg/m^3]: the density of what
        the force will move; with fluid_only spreading that is the fluid's rho_f (docs/COUPLING.md)."""
        wp.launch(
            ibm.marker_force_density,
            dim=markers.count,
            inputs=[float(density), float(dt), markers.target_velocity, markers.velocity, markers.force],
            device=self.device,
        )

    def spread(self, *, markers: MarkerSet, force: FaceField, fluid_only: bool = True) -> None:
        """force += sum_m F_m delta_h(x - X_m) dV_m on each face family [N/m^3] (adds; zero it first).
        fluid_only: multiply each face's share by 1 - alpha_face (solid_fraction must be current),
        so a face is driven by the markers only for its fluid part (the straddling-cell rule);
        False gives the plain adjoint of ``interpolate``."""
        for axis in range(3):
            wp.launch(
                ibm.spread_component[axis],
                dim=markers.count,
                inputs=[self._grid, self._delta, markers.position, markers.force, markers.weight, int(fluid_only),
                        self.solid_fraction.components[axis], force.components[axis]],
                device=self.device,
            )
