"""A scene from its Config: the DemModel, the liquid's LiquidScene (liquid scenes only) and the
drum's Control, in the manner of Newton's Model / State / Control.

Everything a run works out from the config once happens here: the grid and its spacing rule, the
drum's forced share and marker layouts, the spheres' forced radius and mass shares, and the liquid
solver's and coupling's options. The config's defaults (config.py) are the only defaults: the
options are mapped here, key by key.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import warp as wp

from warp_tumbler.config import Config, ConfigError, LiquidConfig
from warp_tumbler.fluid import FluidModel
from warp_tumbler.fluid_grid import FaceField, FluidGrid
from warp_tumbler.pressure_solver import PressureOptions
from warp_tumbler.geometry import disc_rectangle_area
from warp_tumbler.immersed_boundary import CouplingOptions, MarkerSet
from warp_tumbler.dem_model import DemModel, build_model


def fluid_grid_for(cfg: Config) -> FluidGrid:
    """The drum's bounding box with h close to d / cells_per_diameter and the width whole cells; for
    container = "box" the box itself holds the liquid, so it has no margin."""
    margin = 0 if cfg.liquid.container == "box" else cfg.liquid.margin_cells
    return FluidGrid.for_drum(diameter=cfg.drum.diameter, width=cfg.drum.width,
                              cells_across_width=cfg.liquid_cells_across_width, margin_cells=margin)


def drum_body_fraction(grid: FluidGrid, *, axis: int, drum_radius: float) -> np.ndarray:
    """Share of each `axis`-face control volume (a cube of edge h on the face) outside the cylinder
    of radius R about the z axis, exact (the disc-square area), shape grid.face_shape(axis)."""
    x, y, _ = grid.face_centres(axis)
    h = grid.spacing
    inside = disc_rectangle_area(drum_radius, x - 0.5 * h, x + 0.5 * h, y - 0.5 * h, y + 0.5 * h) / (h * h)
    return np.clip(1.0 - inside, 0.0, 1.0)


def pressure_options(liquid: LiquidConfig) -> PressureOptions:
    """The pressure solve as [liquid] asks for it."""
    return PressureOptions(method=liquid.pressure_method, tolerance=liquid.pressure_tolerance,
                           stage_tolerance=liquid.pressure_stage_tolerance,
                           max_iterations=liquid.pressure_max_iterations,
                           smoothing_sweeps=liquid.pressure_smoothing_sweeps)


def fluid_model(cfg: Config, grid: FluidGrid | None = None) -> FluidModel:
    """The liquid solver's model: grid, gravity, time scheme, CFL number and pressure options."""
    liquid = cfg.liquid
    return FluidModel(grid=grid or fluid_grid_for(cfg), gravity=tuple(cfg.scene.gravity),
                      time_scheme=liquid.time_scheme, cfl_number=liquid.cfl_number,
                      viscosity_scheme=liquid.viscosity_scheme, viscous_tolerance=liquid.viscous_tolerance,
                      viscous_max_sweeps=liquid.viscous_max_sweeps, pressure=pressure_options(liquid))


@dataclass(frozen=True, kw_only=True)
class Control:
    """The drum's drive: the end plates and cylinder reach drum_angular_velocity [rad/s] by a linear
    ramp over spin_up_time [s] (DemState.drum_drive holds it on the device)."""

    drum_angular_velocity: float
    spin_up_time: float

    @classmethod
    def from_config(cls, cfg: Config) -> Control:
        return cls(drum_angular_velocity=cfg.drum.angular_velocity, spin_up_time=cfg.drum.spin_up_time)


@dataclass(kw_only=True)
class LiquidScene:
    """The liquid half of a scene: what does not change during a run, on the model's device.

    Arrays of faces are FaceFields; per-sphere arrays have shape (N,).
    """

    fluid: FluidModel
    coupling: CouplingOptions
    fluid_density: float
    """rho_f [kg/m^3]."""
    fluid_viscosity: float
    """mu_f [Pa s]."""
    particle_density: float
    """rho_p [kg/m^3]."""
    direct: bool
    """[liquid] coupling = "direct": markers only, on u~, and Newton-Euler for the spheres; False: the
    seed's hybrid forcing and rigid fit (liquid.py's module doc)."""
    marker_passes: int
    """Passes of the sphere markers per fluid step (multi-direct forcing); the drum's markers make one
    with the seed's coupling and take part in every pass with direct forcing."""
    sphere_markers: MarkerSet | None
    drum_markers: MarkerSet | None
    """None for container = "box": the grid's walls hold the liquid."""
    drum_fraction: FaceField
    """Share of each face outside the drum's cylinder (zero for a box)."""
    drum_body_share: FaceField
    """The share of each face the drum's body drives to its rigid motion (see build_liquid_scene)."""
    forcing_radius: wp.array
    """The radius the forcing sees [m]: the model's, less [liquid] body_retraction."""
    forced_mass_share: wp.array
    forced_inertia_share: wp.array
    prescribed: wp.array
    """1 for a kinematic sphere ([particles] prescribed_velocity), int32."""
    prescribed_velocity: wp.array
    prescribed_count: int
    contact_model: DemModel
    """The model the DEM substeps use: prescribed spheres infinitely heavy, so contacts do not move
    them (the scene's DemModel itself when none is prescribed)."""
    drum_radius: float
    drum_width: float
    exclusion_gap: float
    """[liquid] exclusion_gap_cells in metres (0: off)."""
    exclusion_volume: bool
    dry_contacts: bool
    pressure_unconverged: str
    """[liquid] pressure_unconverged: "warn" or "stop"."""
    """[liquid] hydrodynamics_in_contact = false (with spheres present)."""

    @property
    def grid(self) -> FluidGrid:
        return self.fluid.grid

    @property
    def drum_forced(self) -> bool:
        return self.drum_markers is not None

    @property
    def mixture_particle_density(self) -> float:
        """The spheres' density on the grid: with direct forcing they are no dense fluid there, so
        the liquid's density is uniform."""
        return self.fluid_density if self.direct else self.particle_density

    @property
    def buoyant_gravity(self) -> tuple[float, float, float]:
        """Gravity less the liquid's buoyancy, (1 - rho_f / rho_p) g [m/s^2]: what the spheres feel
        at rest in the liquid."""
        buoyancy = 1.0 - self.fluid_density / self.particle_density
        return tuple(buoyancy * g for g in self.fluid.gravity)

    def buoyant_gravity_step(self, fluid_dt: float) -> tuple[float, float, float]:
        """The weight less buoyancy over one fluid step, per unit mass [m/s] (the liquid's hydrostatic
        share): what P3 adds for the unforced shell, and what a touching sphere keeps with
        hydrodynamics_in_contact = false."""
        return tuple(g * fluid_dt for g in self.buoyant_gravity)


def _face_field(shares, device) -> FaceField:
    return FaceField(**{name: wp.array(share, dtype=wp.float32, device=device) for name, share in zip("xyz", shares)})


def _forced_radius(cfg: Config, radius: np.ndarray, h: float) -> tuple[np.ndarray, float]:
    """The radius the forcing sees (host, float64) and the retraction [m]; refuses a forced body
    under half a cell."""
    liquid = cfg.liquid
    retraction = liquid.body_retraction * h
    forced = radius - retraction
    innermost = forced - liquid.sphere_marker_retraction * h
    if radius.size and innermost.min() < 0.5 * h:
        raise ConfigError(
            f"[liquid] body_retraction = {liquid.body_retraction} (with marker_retraction = "
            f"{liquid.sphere_marker_retraction}) cells leaves a forced radius of {innermost.min() / h:.2f} "
            f"cells; it must stay at least 0.5 cells (the spheres are {2.0 * radius.min() / h:.1f} "
            f"cells across)")
    return forced, retraction


def _contact_model(model: DemModel, free: np.ndarray) -> DemModel:
    if free.all():
        return model
    return dataclasses.replace(model, **{
        name: wp.array(np.where(free, getattr(model, name).numpy(), 0.0), dtype=float, device=model.device)
        for name in ("particle_inv_mass", "particle_inv_inertia")})


def build_liquid_scene(cfg: Config, model: DemModel) -> LiquidScene:
    """The liquid half of a scene on the model's device."""
    liquid, device = cfg.liquid, model.device
    grid = fluid_grid_for(cfg)
    h = grid.spacing
    direct = liquid.direct_forcing
    radius = model.particle_radius.numpy().astype(np.float64)
    forced, retraction = _forced_radius(cfg, radius, h)
    share = np.ones_like(radius) if retraction == 0.0 else (forced / radius) ** 3

    n, velocity = model.particle_count, cfg.particles.prescribed_velocity
    flag = np.full(n, velocity is not None, dtype=np.int32)
    target = np.tile(np.asarray(velocity if velocity is not None else (0.0, 0.0, 0.0), dtype=np.float32), (n, 1))

    drum_forced = liquid.container == "drum"
    outside = [drum_body_fraction(grid, axis=a, drum_radius=cfg.drum.radius) if drum_forced
               else np.zeros(grid.face_shape(a)) for a in range(3)]
    drum_fraction = _face_field(outside, device)
    # B, the drum's body. The seed blends each face towards the drum's motion by its share
    # outside the cylinder, and so, once per step, turns its cut faces more rigid the shorter
    # the step. Direct forcing resets only the faces wholly outside (a projection: the same at
    # any step) and leaves the cut faces to the cylinder's markers, as it does a sphere's.
    drum_body_share = (drum_fraction if not direct else
                       _face_field([(s >= 1.0 - 1e-6).astype(np.float32) for s in outside], device))
    return LiquidScene(
        fluid=fluid_model(cfg, grid),
        coupling=CouplingOptions(delta=liquid.delta_kernel, solid_fraction=liquid.solid_fraction,
                                 marker_retraction=liquid.sphere_marker_retraction),
        fluid_density=liquid.density, fluid_viscosity=liquid.dynamic_viscosity,
        particle_density=cfg.particles.density, direct=direct,
        marker_passes=int(liquid.sphere_marker_passes),
        sphere_markers=(MarkerSet.for_spheres(radius=radius, spacing=h,
                                              retraction=(liquid.sphere_marker_retraction + liquid.body_retraction) * h,
                                              device=device) if n else None),
        drum_markers=(MarkerSet.for_drum(radius=cfg.drum.radius, width=cfg.drum.width, spacing=h,
                                         layer_thickness=h, device=device) if drum_forced else None),
        drum_fraction=drum_fraction, drum_body_share=drum_body_share,
        forcing_radius=(model.particle_radius if retraction == 0.0 else
                        wp.array(forced.astype(np.float32), dtype=float, device=device)),
        forced_mass_share=wp.array(share.astype(np.float32), dtype=float, device=device),
        forced_inertia_share=wp.array((share * (forced / radius) ** 2).astype(np.float32), dtype=float, device=device),
        prescribed=wp.array(flag, dtype=wp.int32, device=device),
        prescribed_velocity=wp.array(target, dtype=wp.vec3, device=device),
        prescribed_count=int(flag.sum()),
        contact_model=_contact_model(model, flag == 0),
        drum_radius=cfg.drum.radius, drum_width=cfg.drum.width,
        exclusion_gap=liquid.exclusion_gap_cells * h, exclusion_volume=liquid.exclusion_volume,
        dry_contacts=not liquid.hydrodynamics_in_contact and n > 0,
        pressure_unconverged=liquid.pressure_unconverged,
    )


@dataclass(kw_only=True)
class Scene:
    """What a run is built from: the DEM model, the liquid's (None for a dry scene) and the drive of
    each member (one drum: one)."""

    model: DemModel
    liquid: LiquidScene | None
    controls: tuple

    @property
    def control(self) -> Control:
        """The drive of a one-drum scene (member 0's)."""
        return self.controls[0]


def build_scene(cfg: Config, *, device: str, dt: float, members=None) -> Scene:
    """The scene of a config with DEM step `dt` [s] on `device`; members: an ensemble's member
    Configs (dry scenes only)."""
    model = build_model(cfg, device=device, dt=dt, members=members)
    return Scene(model=model, liquid=build_liquid_scene(cfg, model) if cfg.is_liquid else None,
                 controls=tuple(Control.from_config(member) for member in (members or [cfg])))
