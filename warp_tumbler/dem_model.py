"""DemModel (what does not change during a run) and DemState (what a step advances) for the DEM.

A DemModel is built from a Config, or from one Config per member for an ensemble of drums advanced
by the same launches (kernels/dem.py, "Members"); a DemState holds device arrays only, so that a
step is a fixed sequence of kernel launches (graph-capturable) and a checkpoint is a copy of the
DemState.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import warp as wp

from warp_tumbler.config import Config
from warp_tumbler.contact import contact_time, damping_ratio, lubrication_relaxation_time
from warp_tumbler.kernels import dem as dem_kernels


@dataclass(frozen=True, kw_only=True)
class Lubrication:
    """The sub-grid normal lubrication of a liquid scene (kernels/dem.py, lubrication_magnitude).

    viscosity = 0 is no lubrication (dry scenes, or [lubrication] enabled = false).
    """

    viscosity: float = 0.0  # dynamic viscosity mu of the liquid [Pa s]
    cutoff_gap: float = 0.0  # gap [m] from which the grid resolves the film: cutoff_cells x h
    min_gap_fraction: float = 0.0  # gap below which the force is held, / radius (mean radius of a pair)

    @property
    def enabled(self) -> bool:
        return self.viscosity > 0.0


def make_contact_law(*, stiffness_normal: float, stiffness_tangential: float, restitution: float,
                     friction: float, tangential_damping_ratio: float | None = None,
                     tangential_spring: bool = True,
                     lubrication: Lubrication | None = None) -> dem_kernels.ContactLaw:
    """Kernel parameters of one linear spring-dashpot law (see kernels/dem.py, ContactLaw).

    The tangential dashpot has the normal damping ratio unless given, measured on the tangential
    mode of two solid spheres (effective mass 2/7 m_eff); with the spring switched off it keeps
    that dashpot, so friction then acts only while the contact slips. Without `lubrication` (or
    with it switched off) the law has no lubrication force.
    """
    zeta_n = damping_ratio(restitution)
    zeta_t = zeta_n if tangential_damping_ratio is None else tangential_damping_ratio
    law = dem_kernels.ContactLaw()
    law.stiffness_normal = float(stiffness_normal)
    law.stiffness_tangential = float(stiffness_tangential) if tangential_spring else 0.0
    law.damping_normal = 2.0 * zeta_n * math.sqrt(stiffness_normal)
    law.damping_tangential = 2.0 * zeta_t * math.sqrt(2.0 / 7.0 * stiffness_tangential)
    law.friction = float(friction)
    lubrication = lubrication or Lubrication()
    law.lubrication_viscosity = float(lubrication.viscosity)
    law.lubrication_cutoff_gap = float(lubrication.cutoff_gap)
    law.lubrication_min_gap_fraction = float(lubrication.min_gap_fraction)
    return law


def scene_lubrication(cfg: Config) -> Lubrication:
    """The scene's lubrication: on only in liquid scenes with [lubrication] enabled, with the cutoff
    in metres on the scene's liquid grid."""
    if not (cfg.is_liquid and cfg.lubrication.enabled):
        return Lubrication()
    return Lubrication(viscosity=cfg.liquid.dynamic_viscosity,
                       cutoff_gap=cfg.lubrication.cutoff_cells * cfg.liquid_grid_spacing,
                       min_gap_fraction=cfg.lubrication.min_gap_fraction)


@dataclass(kw_only=True)
class DemModel:
    """Static description of a DEM scene on one device: one drum, or M members one after another.

    particle_radius: sphere radii [m], shape (N,)
    particle_inv_mass: 1/m [1/kg], shape (N,)
    particle_inv_inertia: 1/I with I = 2/5 m r^2 [1/(kg m^2)], shape (N,)
    particle_member: each sphere's member, int32 (N,); member m holds spheres member_start[m]:member_start[m + 1]
    particle_law_table, wall_law_table: the members' ContactLaws on the device, shape (M,)
    """

    device: str
    particle_count: int
    particle_radius: wp.array
    particle_inv_mass: wp.array
    particle_inv_inertia: wp.array
    particle_mass_host: np.ndarray  # [kg] (N,), for energies and output
    particle_inertia_host: np.ndarray  # [kg m^2] (N,)
    particle_member: wp.array
    member_start: np.ndarray  # (M + 1,) int64
    particle_laws: tuple  # one ContactLaw per member
    wall_laws: tuple
    particle_law_table: wp.array
    wall_law_table: wp.array
    drum: dem_kernels.DrumGeometry
    gravity: tuple  # [m/s^2]
    contact_time: float  # shortest contact duration in the scene [s]
    dt: float  # DEM step [s], exactly representable in float32
    skin: float  # gap [m] below which a pair is listed: the travel skin plus lubrication_range
    max_neighbours: int
    neighbour_check_interval: int  # substeps between rebuild checks (even)
    lubrication: Lubrication = dataclasses.field(default_factory=Lubrication)
    lubrication_range: float = 0.0  # gap [m] within which a pair interacts without touching (the cutoff)

    @property
    def member_count(self) -> int:
        return len(self.particle_laws)

    @property
    def particle_law(self) -> dem_kernels.ContactLaw:
        """The sphere-sphere law of a one-drum scene (member 0's)."""
        return self.particle_laws[0]

    @property
    def wall_law(self) -> dem_kernels.ContactLaw:
        return self.wall_laws[0]

    @property
    def search_radius(self) -> float:
        """Largest centre distance a listed pair can have [m]."""
        radius = self.particle_radius.numpy()
        return 2.0 * float(radius.max() if radius.size else 0.0) + self.skin

    @property
    def travel_skin(self) -> float:
        """The list's margin for motion [m] ([neighbours] skin): skin less the lubrication range."""
        return self.skin - self.lubrication_range

    @property
    def rebuild_distance(self) -> float:
        """Displacement since the last build that asks for a rebuild at the next check [m].

        A pair not in the list (gap >= travel skin + lubrication range at the build) can only come
        within the lubrication range once one of the two has moved travel_skin/2, so a rebuild
        requested at travel_skin/4 leaves travel_skin/4 of travel for the up to check_interval
        substeps until the check (6 m/s at the default 0.2 d skin, 10 substeps of 1e-5 s).
        """
        return 0.25 * self.travel_skin

    @property
    def overrun_distance(self) -> float:
        return 0.5 * self.travel_skin


def dem_step_limits(cfg: Config) -> tuple[float, float]:
    """(shortest contact time [s], largest allowed DEM step [s]) for a scene.

    The step is contact time / steps_per_contact_time, and with lubrication also at most a tenth
    of the film's shortest relaxation time m_eff / c_max (explicit damping: stable below 2, ~0.5%
    per step at 0.1; it binds only for very viscous liquids or tiny minimum gaps).
    """
    m = cfg.particles.mass
    t_pp = contact_time(cfg.contact.stiffness_normal, 0.5 * m, cfg.contact.restitution)
    t_pw = contact_time(cfg.contact.stiffness_normal, m, cfg.contact.restitution_wall)
    t_c = min(t_pp, t_pw)
    dt_max = t_c / cfg.contact.steps_per_contact_time
    lubrication = scene_lubrication(cfg)
    if lubrication.enabled:
        r = cfg.particles.radius
        min_gap = lubrication.min_gap_fraction * r
        t_pair = lubrication_relaxation_time(viscosity=lubrication.viscosity, effective_mass=0.5 * m,
                                             effective_radius=0.5 * r, min_gap=min_gap)
        t_wall = lubrication_relaxation_time(viscosity=lubrication.viscosity, effective_mass=m,
                                             effective_radius=r, min_gap=min_gap)
        dt_max = min(dt_max, 0.1 * min(t_pair, t_wall))
    return t_c, dt_max


def member_laws(cfg: Config, lubrication: Lubrication) -> tuple:
    """(sphere-sphere, sphere-wall) ContactLaw of one scene or member."""
    c = cfg.contact
    common = dict(stiffness_normal=c.stiffness_normal, stiffness_tangential=c.stiffness_tangential_value,
                  tangential_damping_ratio=c.tangential_damping_ratio, tangential_spring=c.tangential_spring,
                  lubrication=lubrication)
    return (make_contact_law(restitution=c.restitution, friction=c.friction, **common),
            make_contact_law(restitution=c.restitution_wall, friction=c.friction_wall, **common))


def build_model(cfg: Config, *, device: str, dt: float, members: Sequence[Config] | None = None) -> DemModel:
    """The DemModel of a scene with DEM step `dt` (at most dem_step_limits' limit of every member).

    members: one Config per drum of an ensemble (warp_tumbler.ensemble builds them from `cfg`,
    differing only where a member may); None is the one drum `cfg`. The drum, gravity, neighbour
    list and lubrication are `cfg`'s."""
    members = [cfg] if members is None else list(members)
    limits = [dem_step_limits(member) for member in members]
    t_c, dt_max = min(t for t, _ in limits), min(limit for _, limit in limits)
    if dt > dt_max * (1.0 + 1e-6):
        raise ValueError(f"dt = {dt!r} s exceeds the DEM limit {dt_max!r} s (contact time / steps_per_contact_time)")
    counts = [member.particles.count for member in members]
    n = sum(counts)
    radius = np.concatenate([np.full(m.particles.count, m.particles.radius) for m in members])
    mass = np.concatenate([np.full(m.particles.count, m.particles.mass) for m in members])
    inertia = 0.4 * mass * radius**2
    member_start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    lubrication = scene_lubrication(cfg)
    laws = [member_laws(member, lubrication) for member in members]
    drum = dem_kernels.DrumGeometry()
    drum.radius = cfg.drum.radius
    drum.width = cfg.drum.width
    travel_skin = cfg.neighbours.skin if cfg.neighbours.skin is not None else 0.2 * cfg.particles.diameter
    lubrication_range = lubrication.cutoff_gap if lubrication.enabled else 0.0
    return DemModel(
        device=device,
        particle_count=n,
        particle_radius=wp.array(radius, dtype=float, device=device),
        particle_inv_mass=wp.array(1.0 / mass, dtype=float, device=device),
        particle_inv_inertia=wp.array(1.0 / inertia, dtype=float, device=device),
        particle_mass_host=mass,
        particle_inertia_host=inertia,
        particle_member=wp.array(np.repeat(np.arange(len(members)), counts), dtype=wp.int32, device=device),
        member_start=member_start,
        particle_laws=tuple(law for law, _ in laws),
        wall_laws=tuple(law for _, law in laws),
        particle_law_table=wp.array([law for law, _ in laws], dtype=dem_kernels.ContactLaw, device=device),
        wall_law_table=wp.array([law for _, law in laws], dtype=dem_kernels.ContactLaw, device=device),
        drum=drum,
        gravity=tuple(cfg.scene.gravity),
        contact_time=t_c,
        dt=float(np.float32(dt)),
        skin=travel_skin + lubrication_range,
        max_neighbours=cfg.neighbours.max_per_particle,
        neighbour_check_interval=cfg.neighbours.check_interval,
        lubrication=lubrication,
        lubrication_range=lubrication_range,
    )


@dataclass(kw_only=True)
class DemState:
    """Everything a DEM step advances, on the device.

    position, velocity, angular_velocity: [m] (vec3d), [m/s], [rad/s] (vec3), shape (N,). Their *_alt twins
    are the other half of the ping-pong pair; after an even number of substeps the state is in
    the primary arrays.
    neighbour_partner (K, N), neighbour_count (N,), tangential_spring (K, N) [m],
    wall_spring (3, N) [m]: contact history (see kernels/dem.py).
    step_counter (1,) int64: substeps since t = 0 (the drums' clock).
    drum_drive (M, 2): each member's [target angular velocity rad/s, spin-up time s];
    member_active (M,) int32: 0 holds a member still (settled while others settle, or stopped);
    member_rebuild (M,) int32: 1 where a member's neighbour list is due for a rebuild (rebuild_flag (1,):
    where any is, the graph's conditional node);
    status_flags (M, STATUS_FLAG_COUNT) int32: each member's device flags.
    """

    position: wp.array
    velocity: wp.array
    angular_velocity: wp.array
    position_alt: wp.array
    velocity_alt: wp.array
    angular_velocity_alt: wp.array
    neighbour_partner: wp.array
    neighbour_count: wp.array
    tangential_spring: wp.array
    wall_spring: wp.array
    position_at_build: wp.array
    step_counter: wp.array
    drum_drive: wp.array
    member_active: wp.array
    max_overlap: wp.array  # largest overlap seen by each sphere since the last reset [m]
    rebuild_flag: wp.array
    member_rebuild: wp.array
    status_flags: wp.array

    # arrays a checkpoint must hold to restart exactly
    CHECKPOINT_FIELDS = ("position", "velocity", "angular_velocity", "neighbour_partner", "neighbour_count",
                         "tangential_spring", "wall_spring", "position_at_build", "step_counter", "drum_drive")


def make_state(model: DemModel, position: np.ndarray, velocity: np.ndarray | None = None,
               angular_velocity: np.ndarray | None = None, *, control) -> DemState:
    """A DemState at the given sphere centres [m] (velocities default to rest), with no contact history,
    driven by `control` (a scene.Control, or one per member)."""
    n, k, device = model.particle_count, model.max_neighbours, model.device
    controls = list(control) if isinstance(control, Sequence) else [control] * model.member_count
    if len(controls) != model.member_count:
        raise ValueError(f"{len(controls)} controls for {model.member_count} members")
    position = np.asarray(position, dtype=np.float64).reshape(n, 3)
    velocity = np.zeros((n, 3), np.float32) if velocity is None else np.asarray(velocity, np.float32).reshape(n, 3)
    angular_velocity = (np.zeros((n, 3), np.float32) if angular_velocity is None
                        else np.asarray(angular_velocity, np.float32).reshape(n, 3))

    def vec3(a):
        return wp.array(a, dtype=wp.vec3, device=device)

    def vec3d(a):
        return wp.array(a, dtype=wp.vec3d, device=device)

    return DemState(
        position=vec3d(position),
        velocity=vec3(velocity),
        angular_velocity=vec3(angular_velocity),
        position_alt=vec3d(position),
        velocity_alt=vec3(velocity),
        angular_velocity_alt=vec3(angular_velocity),
        neighbour_partner=wp.full((k, n), -1, dtype=wp.int32, device=device),
        neighbour_count=wp.zeros(n, dtype=wp.int32, device=device),
        tangential_spring=wp.zeros((k, n), dtype=wp.vec3, device=device),
        wall_spring=wp.zeros((dem_kernels.WALL_SLOTS, n), dtype=wp.vec3, device=device),
        position_at_build=vec3d(position),
        step_counter=wp.zeros(1, dtype=wp.int64, device=device),
        drum_drive=wp.array([[c.drum_angular_velocity, max(c.spin_up_time, 0.0)] for c in controls], dtype=float,
                            device=device),
        member_active=wp.ones(model.member_count, dtype=wp.int32, device=device),
        max_overlap=wp.zeros(n, dtype=float, device=device),
        rebuild_flag=wp.ones(1, dtype=wp.int32, device=device),
        member_rebuild=wp.ones(model.member_count, dtype=wp.int32, device=device),
        status_flags=wp.zeros((model.member_count, dem_kernels.STATUS_FLAG_COUNT), dtype=wp.int32, device=device),
    )
