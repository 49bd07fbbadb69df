"""Scene configuration: TOML files read into typed, validated, frozen dataclasses.

Every value is SI (metres, seconds, kilograms, newtons) except where the key's name says
otherwise (``rotation_rpm``). Each field carries its unit, range and a one-line description in
its metadata; ``load_config`` rejects unknown keys (naming the nearest valid one), wrong types
and out-of-range values, and every error names the offending key and value.

Below this layer the code takes these dataclasses or keyword arguments, never raw dicts.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, get_type_hints

__all__ = [
    "ConfigError",
    "SceneConfig",
    "DrumConfig",
    "ParticlesConfig",
    "ContactConfig",
    "NeighboursConfig",
    "FillConfig",
    "RunConfig",
    "OutputConfig",
    "LubricationConfig",
    "EnsembleConfig",
    "load_config",
    "config_from_dict",
    "config_to_dict",
    "builtin_scene_path",
    "builtin_scene_names",
]


class ConfigError(ValueError):
    """A scene file that cannot be run. The message names the key and the bad value."""


def param(default: Any = dataclasses.MISSING, *, unit: str = "", doc: str = "", gt=None, ge=None,
          lt=None, le=None, choices=None, length=None):
    """A config field with its unit, allowed range and description (used by the validator)."""
    meta = dict(unit=unit, doc=doc, gt=gt, ge=ge, lt=lt, le=le, choices=choices, length=length)
    if isinstance(default, list):
        return field(default_factory=lambda: tuple(default), metadata=meta)
    return field(default=default, metadata=meta)


@dataclass(frozen=True, kw_only=True)
class SceneConfig:
    """[scene]: what the scene is and the body force acting on it."""

    name: str = param("scene", doc="short name, used for default output file names")
    description: str = param("", doc="free text")
    gravity: tuple = param([0.0, -9.81, 0.0], unit="m/s^2", length=3,
                           doc="gravitational acceleration; the drum axis is z, so -y is down")


@dataclass(frozen=True, kw_only=True)
class DrumConfig:
    """[drum]: a closed cylinder, axis along z through x = y = 0, end plates at z = 0 and z = width."""

    diameter: float = param(unit="m", gt=0.0, doc="inner diameter of the cylinder")
    width: float = param(unit="m", gt=0.0, doc="inner axial width between the end plates")
    rotation_rpm: float = param(0.0, unit="rev/min", ge=-600.0, le=600.0,
                                doc="drum speed after spin-up, positive = counter-clockwise about +z")
    spin_up_time: float = param(0.5, unit="s", ge=0.0,
                                doc="linear ramp from rest to full speed after the bed has settled")

    @property
    def radius(self) -> float:
        return 0.5 * self.diameter

    @property
    def angular_velocity(self) -> float:
        """Drum speed after spin-up [rad/s]."""
        return self.rotation_rpm * 2.0 * math.pi / 60.0


@dataclass(frozen=True, kw_only=True)
class ParticlesConfig:
    """[particles]: monodisperse spheres."""

    count: int = param(unit="", ge=0, le=50_000_000, doc="number of spheres (0: a liquid-only drum)")
    diameter: float = param(unit="m", gt=0.0)
    density: float = param(unit="kg/m^3", gt=0.0)
    prescribed_velocity: tuple | None = param(None, unit="m/s", length=3,
                                              doc="liquid scenes: every sphere moves at this constant velocity "
                                                  "without spin (kinematic; the liquid's force on it is recorded)")

    @property
    def radius(self) -> float:
        return 0.5 * self.diameter

    @property
    def mass(self) -> float:
        return self.density * math.pi / 6.0 * self.diameter**3


@dataclass(frozen=True, kw_only=True)
class ContactConfig:
    """[contact]: linear spring-dashpot normal force, tangential spring with history, Coulomb limit."""

    stiffness_normal: float = param(5.0e4, unit="N/m", gt=0.0, doc="kappa_n")
    stiffness_tangential: float | None = param(None, unit="N/m", gt=0.0,
                                               doc="kappa_t; default 2/7 kappa_n (equal normal and tangential periods)")
    restitution: float = param(0.9, unit="", gt=0.0, le=1.0, doc="normal restitution, sphere-sphere")
    restitution_wall: float = param(0.9, unit="", gt=0.0, le=1.0, doc="normal restitution, sphere-wall")
    friction: float = param(0.5, unit="", ge=0.0, le=10.0, doc="Coulomb coefficient, sphere-sphere")
    friction_wall: float = param(0.5, unit="", ge=0.0, le=10.0, doc="Coulomb coefficient, sphere-wall")
    tangential_damping_ratio: float | None = param(None, unit="", ge=0.0, le=1.0,
                                                   doc="damping ratio of the tangential spring; default the normal one")
    tangential_spring: bool = param(True, doc="keep the tangential spring (history); false leaves only the dashpot")
    steps_per_contact_time: float = param(50.0, unit="", ge=20.0, le=1.0e6,
                                          doc="DEM step at most shortest contact time / this (>= 20 for accuracy), "
                                              "shortened so that a snapshot interval holds whole launches of "
                                              "substeps (the run's first line gives the step used, e.g. "
                                              "contact time / 50.4)")

    @property
    def stiffness_tangential_value(self) -> float:
        return self.stiffness_tangential if self.stiffness_tangential is not None else 2.0 / 7.0 * self.stiffness_normal


@dataclass(frozen=True, kw_only=True)
class NeighboursConfig:
    """[neighbours]: the Verlet list built from a uniform cell grid, kept while no sphere has moved far."""

    skin: float | None = param(None, unit="m", gt=0.0, doc="extra search distance; default 0.2 d")
    max_per_particle: int = param(24, ge=1, le=256, doc="neighbour slots per sphere (overflow stops the run)")
    check_interval: int = param(10, ge=2, le=10_000,
                                doc="substeps between checks whether the list must be rebuilt (even)")


@dataclass(frozen=True, kw_only=True)
class FillConfig:
    """[fill]: where the spheres start (a jittered lattice low in the drum, or a file) and their settling at rest."""

    from_file: str | None = param(None, doc="omitted: the lattice fill below; else the spheres start from this "
                                            "file (relative to the scene file's folder): a CSV with the header "
                                            "line x,y,z or x,y,z,vx,vy,vz and one row per sphere, centres [m] and "
                                            "velocities [m/s] (else at rest); or a warp-tumbler run file, whose "
                                            "snapshot from_snapshot gives centres and velocities. Centres must lie "
                                            "in the drum, overlaps be below d/10; the settling below still applies")
    from_snapshot: int = param(-1, doc="with a run file as from_file: which snapshot, 0 the first, -1 the last "
                                       "(negative counts from the end)")
    seed: int = param(1, ge=0, doc="random seed of the jitter (the fill is reproducible from it)")
    lattice_spacing: float = param(1.05, unit="d", ge=1.0, le=3.0, doc="lattice spacing in diameters")
    jitter: float = param(0.02, unit="d", ge=0.0, lt=0.5, doc="random offset of each site, in diameters")
    settle: bool = param(True, doc="let the spheres fall and come to rest before the drum turns")
    settle_rms_speed: float = param(2.0e-3, unit="m/s", gt=0.0, doc="settled once the rms sphere speed is below this")
    settle_time_max: float = param(3.0, unit="s", gt=0.0, doc="give up settling after this long (a warning)")
    settle_check_interval: float = param(0.05, unit="s", gt=0.0, doc="time between settle checks")


@dataclass(frozen=True, kw_only=True)
class RunConfig:
    """[run]: how long to simulate, counted from the start of spin-up."""

    duration: float = param(unit="s", gt=0.0)
    substeps_per_launch: int = param(100, ge=2, le=100_000,
                                     doc="DEM substeps per captured-graph launch (even)")
    speed_limit: float | None = param(None, unit="m/s", gt=0.0,
                                      doc="a sphere faster than this stops the run as a blow-up; default "
                                          "derived from the scene (docs/FORMAT.md, Robustness)")


@dataclass(frozen=True, kw_only=True)
class OutputConfig:
    """[output]: what goes into the HDF5 file and when."""

    snapshot_interval: float = param(1.0 / 30.0, unit="s", gt=0.0, doc="time between snapshots")
    record_start: float = param(0.0, unit="s", ge=0.0, doc="first snapshot time (seed: after one drum turn)")
    checkpoint_interval: float = param(1.0, unit="s", gt=0.0,
                                       doc="simulated time between full-state checkpoints (rounded to whole "
                                           "snapshot intervals; one more at the end); simulate --resume "
                                           "continues from the last")


# Breugem (2012, J. Comput. Phys. 231, 4469): two multi-direct forcing passes and the markers 0.3 h
# inside the surface, so the diffuse interface does not make the sphere act larger.
BREUGEM_MARKER_PASSES = 2
BREUGEM_MARKER_RETRACTION = 0.3


@dataclass(frozen=True, kw_only=True)
class LiquidConfig:
    """[liquid]: the interstitial liquid, solved on a staggered grid; absent for a dry scene."""

    density: float = param(unit="kg/m^3", gt=0.0, doc="liquid density (sunflower oil: 919)")
    kinematic_viscosity: float = param(unit="m^2/s", gt=0.0, doc="nu (sunflower oil at 25 C: 7.0e-5)")
    cells_per_diameter: float = param(10.0, unit="", ge=2.0, le=64.0,
                                      doc="d/h; h is then adjusted so the drum width is whole cells")
    margin_cells: int = param(3, ge=1, le=64, doc="cells between the drum and the grid's box walls")
    container: str = param("drum", choices=("drum", "box"),
                           doc="what holds the liquid: \"drum\", the drum's cylinder (its markers and the body "
                               "outside it) and end plates; \"box\", the grid's box alone, its walls no-slip and at "
                               "rest, its side the drum's diameter rounded up to whole cells (margin_cells unused): "
                               "for a sphere settling clear of the side walls, as in ten Cate et al. 2002; the "
                               "spheres' contacts still meet the cylinder, so the drum must be at rest")
    time_step: float = param(unit="s", gt=0.0, doc="fluid step (step_control = \"live\": the largest); DEM "
                                                    "substeps fill it evenly")
    adapt_time_step: bool = param(False, doc="true: a time_step above the explicit limits known before the run "
                                             "is lowered to 0.8 of the smallest (a warning), and a run that "
                                             "stops on the limits goes on from its last checkpoint at 0.8 of the "
                                             "step the worst check allowed (a warning; up to 5 times per command; "
                                             "the file's /scene time_step_changes records it); false: refused, "
                                             "and such a run stops")
    step_control: str = param("fixed", choices=("fixed", "live"),
                              doc="\"fixed\": one fluid step for the whole run; \"live\": each snapshot interval's "
                                  "step follows the explicit limits the device measured over the interval two "
                                  "before (step_safety of the smallest, at most time_step, growing at most "
                                  "1.25 times per interval), an interval that trips a limit redone from its start "
                                  "at a shorter step; the file's snapshots/fluid_time_step records it (euler or "
                                  "rk3; docs/METHOD.md sec. 3)")
    step_safety: float = param(0.8, gt=0.0, le=1.0,
                               doc="step_control = \"live\": the step is at most this share of the smallest "
                                   "explicit limit measured")
    time_scheme: str = param("euler", choices=("euler", "ab2", "rk3"),
                             doc="forward Euler (the seed's), Adams-Bashforth 2, or Wray's three-stage Runge-Kutta "
                                 "(a projection and the coupling in every stage; stable to a Courant number of "
                                 "sqrt(3); coupling = \"direct\" only)")
    cfl_number: float = param(0.5, gt=0.0, le=1.732, doc="C of the CFL limit dt <= C h / (|u| + |v| + |w|): a bound on "
                                                         "the Courant number (RK3's stability needs C <= sqrt(3))")
    viscosity_scheme: str = param("explicit", choices=("explicit", "crank_nicolson"),
                                  doc="the viscous term explicit in every stage, or its Laplacian part "
                                      "div(mu grad u) Crank-Nicolson over each stage (time_scheme \"euler\" or "
                                      "\"rk3\"): no viscous limit on the step, RK3 then stable to a Courant number "
                                      "of sqrt(3) at any viscosity (docs/METHOD.md sec. 3)")
    viscous_tolerance: float = param(1.0e-4, gt=0.0, lt=1.0,
                                     doc="viscosity_scheme = \"crank_nicolson\": the Jacobi error left, as a share "
                                         "of the implicit correction (max norm; the sweep count follows from the "
                                         "iteration's contraction bound, set on the device each stage)")
    viscous_max_sweeps: int = param(200, ge=1, le=100_000,
                                    doc="viscosity_scheme = \"crank_nicolson\": Jacobi sweeps per solve at most; "
                                        "a solve stopped there is counted in the run file")
    pressure_method: str = param("multigrid", choices=("multigrid", "jacobi"), doc="CG preconditioner")
    pressure_tolerance: float = param(1.0e-6, gt=0.0, lt=1.0, doc="relative residual of the pressure solve")
    pressure_stage_tolerance: float | None = param(None, gt=0.0, lt=1.0,
                                                   doc="time_scheme = \"rk3\": the relative residual of the "
                                                       "pressure solves of the first two stages (the last stage's "
                                                       "keeps pressure_tolerance, so every step ends as "
                                                       "divergence-free); default: pressure_tolerance")
    pressure_max_iterations: int = param(500, ge=1, le=100_000)
    pressure_unconverged: str = param("warn", choices=("warn", "stop"),
                                      doc="a pressure solve that stops at pressure_max_iterations above the "
                                          "tolerance: \"warn\" (a line on stderr at the snapshot that finds it; "
                                          "the run file counts them) or \"stop\" (the run stops there, keeping "
                                          "its last checkpoint)")
    pressure_smoothing_sweeps: int = param(1, ge=1, le=4, doc="multigrid: red-black Gauss-Seidel sweeps before and after each "
                                                              "coarse correction (2: fewer, dearer iterations)")
    delta_kernel: str = param("roma3", choices=("roma3", "peskin4"), doc="regularised delta of the markers")
    solid_fraction: str = param("subsample", choices=("subsample", "corner"),
                                doc="alpha of a cell: smoothed 2^3 sub-sampling or the corner formula")
    coupling: str = param("direct", choices=("direct", "seed"),
                          doc="particle-liquid coupling: \"direct\", direct forcing on the predicted velocity "
                              "with the particles' Newton-Euler equations (Uhlmann 2005; Breugem 2012; the "
                              "inner-fluid term of Kempe & Froehlich 2012); \"seed\", the seed's hybrid volume + "
                              "marker forcing with the particles fitted to the momentum inside them "
                              "(docs/COUPLING.md)")
    marker_retraction: float | None = param(None, unit="cells", ge=0.0, le=1.0,
                                            doc="sphere markers this far inside the surface; default: 0.3 with "
                                                "coupling = \"direct\" (Breugem 2012), 0 with \"seed\"")
    body_retraction: float = param(0.0, unit="cells", ge=0.0, le=2.0,
                                   doc="the whole forced body (solid fraction, volume force, rigid fit and markers) "
                                       "this far inside the surface; contacts, mass and weight keep the full sphere "
                                       "(docs/COUPLING.md, Body retraction); 0: off")
    marker_forcing_passes: int | None = param(None, ge=1, le=8,
                                              doc="multi-direct forcing: passes of the sphere markers per fluid step, "
                                                  "each interpolating the field the previous one left (Luo et al. "
                                                  "2007); default: 2 with coupling = \"direct\" (Breugem 2012), 1 "
                                                  "with \"seed\"; 3 or more blew up with RK3 in a dense bed at d/h 4 "
                                                  "(docs/COUPLING.md)")
    # The near-contact cure of Kempe & Froehlich (2012) and Biegert et al. (2017) as docs/VALIDATION.md
    # reads them: below ~2h (the lubrication cutoff) the grid cannot drain the film, and forcing that
    # holds the gap's liquid at the sphere's velocity over-damps the approach; while surfaces touch,
    # the liquid damps the rebound. The cure is exclusion_gap_cells = 2 with hydrodynamics_in_contact =
    # false; off by default (existing scenes unchanged) because it over-shoots: Gondret's St 27 bounce
    # goes from over- to under-damped (e/e_dry 0.66-0.68 against 0.27, docs/VALIDATION.md).
    exclusion_gap_cells: float = param(0.0, unit="cells", ge=0.0, le=16.0,
                                       doc="sphere markers closer than this to a wall or another sphere spread "
                                           "no force (0: off; the cure: 2, the lubrication cutoff)")
    exclusion_volume: bool = param(True, doc="with exclusion_gap_cells: the volume force and rigid fit also leave "
                                             "out cut faces that close to another surface")
    hydrodynamics_in_contact: bool = param(True, doc="false: while a sphere touches a wall or another sphere the "
                                                     "liquid's force on it is left out (buoyant weight kept)")

    @property
    def dynamic_viscosity(self) -> float:
        return self.density * self.kinematic_viscosity

    @property
    def direct_forcing(self) -> bool:
        return self.coupling == "direct"

    @property
    def sphere_marker_retraction(self) -> float:
        """marker_retraction [cells], or the coupling's published value when the key is absent."""
        if self.marker_retraction is not None:
            return self.marker_retraction
        return BREUGEM_MARKER_RETRACTION if self.direct_forcing else 0.0

    @property
    def sphere_marker_passes(self) -> int:
        """marker_forcing_passes, or the coupling's published value when the key is absent."""
        if self.marker_forcing_passes is not None:
            return self.marker_forcing_passes
        return BREUGEM_MARKER_PASSES if self.direct_forcing else 1


def liquid_default(key: str):
    """The default of [liquid] `key`: the one default the solver's and coupling's options share."""
    return LiquidConfig.__dataclass_fields__[key].default


@dataclass(frozen=True, kw_only=True)
class LubricationConfig:
    """[lubrication]: sub-grid normal lubrication between spheres and walls (liquid scenes only).

    F = -6 pi mu R_eff^2 v_n (1/max(gap, min_gap) - 1/cutoff) n for 0 < gap < cutoff, R_eff =
    R1 R2/(R1 + R2) for a pair and R for a wall (Brenner 1961; the resolved part subtracted as in
    Breugem 2010 and Costa et al. 2015), off while the surfaces touch (kernels/dem.py).
    """

    # Defaults from the literature. Cutoff 2 h: Kempe & Froehlich 2012 and Biegert et al. 2017 (both
    # a diffuse IBM with Roma's delta, as here) apply it for 0 < gap <= 2h; sharper LBM couplings
    # resolve the film down to ~2/3 h (Rettinger & Ruede 2020). Minimum gap 1e-3 R: Costa et al. 2015
    # (roughness 1e-3 R); others use 5e-4 R (Rettinger & Ruede 2020) to 3e-3 R (Biegert et al. 2017,
    # calibrated on Gondret et al.'s St = 27 bounce); Gondret et al. 2002 report a roughness ~1e-4 R.
    enabled: bool = param(False, doc="add the force (needs [liquid]); false: only what the grid resolves")
    cutoff_cells: float = param(2.0, unit="h", gt=0.0, le=16.0,
                                doc="gap below which the grid does not resolve the film, in grid cells")
    min_gap_fraction: float = param(1.0e-3, unit="r", gt=0.0, lt=1.0,
                                    doc="gap below which the force is held constant, / sphere radius (roughness)")


@dataclass(frozen=True, kw_only=True)
class EnsembleConfig:
    """[ensemble] (optional): many drums of this scene in one run, each member a fill seed at a parameter point (warp_tumbler/ensemble.py)."""

    members: int = param(1, ge=1, le=65536, doc="drums per parameter point, with fill seeds [fill] seed, seed + 1, ...")
    sweep: dict = param(None, doc="table of dotted scene key -> array of values (e.g. \"drum.rotation_rpm\" = "
                                  "[2, 5, 20]): the points are their Cartesian product; keys that may vary: "
                                  "drum.rotation_rpm, drum.spin_up_time, particles.count and every [contact] key")


@dataclass(frozen=True, kw_only=True)
class Config:
    """A whole scene file."""

    scene: SceneConfig = field(default_factory=SceneConfig)
    drum: DrumConfig = field(default=None)
    particles: ParticlesConfig = field(default=None)
    contact: ContactConfig = field(default_factory=ContactConfig)
    neighbours: NeighboursConfig = field(default_factory=NeighboursConfig)
    fill: FillConfig = field(default_factory=FillConfig)
    run: RunConfig = field(default=None)
    output: OutputConfig = field(default_factory=OutputConfig)
    liquid: LiquidConfig | None = field(default=None)
    lubrication: LubricationConfig = field(default_factory=LubricationConfig)
    ensemble: EnsembleConfig | None = field(default=None)
    source: str = field(default="<dict>", compare=False, metadata=dict(internal=True))
    toml_text: str = field(default="", compare=False, metadata=dict(internal=True))

    @property
    def sections(self):
        """The tables present (an absent optional table such as [liquid] is left out)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                if not f.metadata.get("internal") and getattr(self, f.name) is not None}

    @property
    def is_liquid(self) -> bool:
        return self.liquid is not None

    @property
    def liquid_cells_across_width(self) -> int:
        """The liquid grid's cells across the drum's width: h = width / this, close to
        d / cells_per_diameter, so both end plates lie on grid planes (liquid scenes only)."""
        return max(2, round(self.drum.width * self.liquid.cells_per_diameter / self.particles.diameter))

    @property
    def liquid_grid_spacing(self) -> float:
        """h [m] of the liquid grid (liquid scenes only)."""
        return self.drum.width / self.liquid_cells_across_width


_REQUIRED_SECTIONS = ("drum", "particles", "run")


# --------------------------------------------------------------------------------------------
# validation


def _check_value(where: str, name: str, value: Any, tp, meta: dict) -> Any:
    """Coerce and range-check one value; raise ConfigError naming `where.name`."""
    key = f"[{where}] {name}"
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key} = {value!r}: must be true or false")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key} = {value!r}: must be an integer")
    elif tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key} = {value!r}: must be a number")
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(f"{key} = {value!r}: must be finite")
    elif tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key} = {value!r}: must be a string")
    elif tp is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{key} = {value!r}: must be a table")
        for name, values in value.items():
            if (not isinstance(values, list) or not values
                    or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)):
                raise ConfigError(f"{key}: \"{name}\" = {values!r}: must be a non-empty array of numbers")
        value = {name: tuple(values) for name, values in value.items()}
    elif tp is tuple:
        n = meta.get("length")
        if not isinstance(value, (list, tuple)) or (n is not None and len(value) != n):
            raise ConfigError(f"{key} = {value!r}: must be an array of {n} numbers")
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value):
            raise ConfigError(f"{key} = {value!r}: every entry must be a finite number")
        value = tuple(float(v) for v in value)
    unit = f" {meta['unit']}" if meta.get("unit") else ""
    if tp in (int, float):
        for bound, ok, word in (("gt", lambda v, b: v > b, ">"), ("ge", lambda v, b: v >= b, ">="),
                                ("lt", lambda v, b: v < b, "<"), ("le", lambda v, b: v <= b, "<=")):
            b = meta.get(bound)
            if b is not None and not ok(value, b):
                raise ConfigError(f"{key} = {value!r}: must be {word} {b}{unit}")
    if meta.get("choices") is not None and value not in meta["choices"]:
        raise ConfigError(f"{key} = {value!r}: must be one of {', '.join(map(repr, meta['choices']))}")
    return value


def _unknown_key_error(where: str, key: str, valid) -> ConfigError:
    near = difflib.get_close_matches(key, list(valid), n=1, cutoff=0.5)
    hint = f"; did you mean '{near[0]}'?" if near else f"; valid keys: {', '.join(sorted(valid))}"
    label = f"[{where}] {key}" if where else f"[{key}]"
    return ConfigError(f"unknown key {label}{hint}")


def _section_from_table(cls, where: str, table: Any):
    if not isinstance(table, dict):
        raise ConfigError(f"[{where}] must be a table, got {table!r}")
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for key in table:
        if key not in fields:
            raise _unknown_key_error(where, key, fields)
    values = {}
    for name, f in fields.items():
        if name in table:
            tp = hints[name]
            base = tp
            if getattr(tp, "__args__", None) and type(None) in tp.__args__:  # X | None
                base = next(a for a in tp.__args__ if a is not type(None))
            values[name] = _check_value(where, name, table[name], base, f.metadata)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ConfigError(f"[{where}] {name}: missing (required, {f.metadata.get('doc') or f.metadata.get('unit')})")
    return cls(**values)


_SECTION_TYPES = {
    "scene": SceneConfig,
    "drum": DrumConfig,
    "particles": ParticlesConfig,
    "contact": ContactConfig,
    "neighbours": NeighboursConfig,
    "fill": FillConfig,
    "run": RunConfig,
    "output": OutputConfig,
    "liquid": LiquidConfig,
    "lubrication": LubricationConfig,
    "ensemble": EnsembleConfig,
}
_OPTIONAL_SECTIONS = ("liquid", "ensemble")


def config_from_dict(data: dict, *, source: str = "<dict>", toml_text: str = "") -> Config:
    """Build and validate a Config from a parsed TOML document (a dict of tables)."""
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: a scene must be a TOML document of tables")
    for key in data:
        if key not in _SECTION_TYPES:
            raise _unknown_key_error("", key, _SECTION_TYPES)
    for key in _REQUIRED_SECTIONS:
        if key not in data:
            raise ConfigError(f"[{key}]: missing section (required)")
    sections = {name: _section_from_table(cls, name, data.get(name, {})) for name, cls in _SECTION_TYPES.items()
                if name not in _OPTIONAL_SECTIONS or name in data}
    cfg = Config(**sections, source=source, toml_text=toml_text)
    _check_scene(cfg)
    return cfg


def _check_scene(cfg: Config) -> None:
    """Cross-field checks: refuse scenes that cannot be built or run, naming the keys involved."""
    d, drum, p = cfg.particles.diameter, cfg.drum, cfg.particles
    if d >= drum.width:
        raise ConfigError(f"[particles] diameter = {d!r}: must be smaller than [drum] width = {drum.width!r} m")
    if d >= drum.diameter:
        raise ConfigError(f"[particles] diameter = {d!r}: must be smaller than [drum] diameter = {drum.diameter!r} m")
    # spheres must fit: their volume at random close packing (0.64) within the drum
    drum_volume = math.pi * drum.radius**2 * drum.width
    bed_volume = p.count * math.pi / 6.0 * d**3 / 0.64
    if bed_volume > drum_volume:
        raise ConfigError(
            f"[particles] count = {p.count}: {p.count} spheres of {d} m need {bed_volume:.3g} m^3 at close "
            f"packing, more than the drum's {drum_volume:.3g} m^3")
    if p.count == 0 and cfg.liquid is None:
        raise ConfigError("[particles] count = 0: a dry scene needs at least one sphere (count 0 is for a "
                          "liquid-only drum, with a [liquid] table)")
    if cfg.run.substeps_per_launch % 2:
        raise ConfigError(f"[run] substeps_per_launch = {cfg.run.substeps_per_launch}: must be even "
                          "(positions ping-pong between two buffers)")
    if cfg.neighbours.check_interval % 2:
        raise ConfigError(f"[neighbours] check_interval = {cfg.neighbours.check_interval}: must be even")
    skin = cfg.neighbours.skin
    if skin is not None and skin > 2.0 * d:
        raise ConfigError(f"[neighbours] skin = {skin!r}: larger than 2 d = {2 * d!r} m would list far more "
                          "partners than can touch")
    if p.prescribed_velocity is not None and (cfg.liquid is None or cfg.fill.settle):
        raise ConfigError(f"[particles] prescribed_velocity = {list(p.prescribed_velocity)!r}: needs a [liquid] table "
                          "and [fill] settle = false (the dry DEM and the settling fill move spheres freely)")
    if cfg.liquid is not None and cfg.liquid.direct_forcing and cfg.liquid.body_retraction > 0.0:
        raise ConfigError(f"[liquid] body_retraction = {cfg.liquid.body_retraction!r}: only for coupling = \"seed\" "
                          "(direct forcing moves the spheres by Newton's equations, not by a fit of a forced body)")
    if cfg.liquid is not None and cfg.liquid.step_control == "live" and cfg.liquid.time_scheme == "ab2":
        raise ConfigError("[liquid] step_control = \"live\": needs time_scheme = \"euler\" or \"rk3\" (AB2's "
                          "extrapolation assumes equal steps)")
    if cfg.liquid is not None and cfg.liquid.viscosity_scheme == "crank_nicolson" and cfg.liquid.time_scheme == "ab2":
        raise ConfigError("[liquid] viscosity_scheme = \"crank_nicolson\": needs time_scheme = \"euler\" or \"rk3\" "
                          "(AB2 with implicit viscosity still needs a Courant limit, not derived here)")
    if cfg.liquid is not None and cfg.liquid.pressure_stage_tolerance is not None and cfg.liquid.time_scheme != "rk3":
        raise ConfigError(f"[liquid] pressure_stage_tolerance = {cfg.liquid.pressure_stage_tolerance!r}: needs "
                          f"time_scheme = \"rk3\" (\"{cfg.liquid.time_scheme}\" has one stage per step)")
    if cfg.liquid is not None and cfg.liquid.time_scheme == "rk3" and not cfg.liquid.direct_forcing:
        raise ConfigError("[liquid] time_scheme = \"rk3\": needs coupling = \"direct\" (the seed's volume forcing and "
                          "rigid fit are a one-stage scheme)")
    if cfg.liquid is not None and cfg.liquid.container == "box" and cfg.drum.rotation_rpm != 0.0:
        raise ConfigError(f"[liquid] container = \"box\": needs [drum] rotation_rpm = 0 (got {cfg.drum.rotation_rpm!r}; "
                          "the box's walls are at rest)")
    f = cfg.fill
    if f.from_file is not None and not f.from_file.strip():
        raise ConfigError(f"[fill] from_file = {f.from_file!r}: must name a file (leave it out for the lattice fill)")
    if f.from_file is None and f.from_snapshot != -1:
        raise ConfigError(f"[fill] from_snapshot = {f.from_snapshot}: needs [fill] from_file, a run file")
    if cfg.lubrication.enabled and cfg.liquid is None:
        raise ConfigError("[lubrication] enabled = true: needs a [liquid] table (lubrication acts in liquid only)")
    if cfg.output.record_start > cfg.run.duration:
        raise ConfigError(f"[output] record_start = {cfg.output.record_start!r}: after the end of the run "
                          f"([run] duration = {cfg.run.duration!r} s)")
    if cfg.output.snapshot_interval > cfg.run.duration:
        raise ConfigError(f"[output] snapshot_interval = {cfg.output.snapshot_interval!r}: longer than "
                          f"[run] duration = {cfg.run.duration!r} s")


def load_config(path: str | Path, overrides: dict | None = None) -> Config:
    """Read a scene file (a path, or the name of a built-in scene such as 'air_5rpm')."""
    path = resolve_scene_path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise ConfigError(f"{path}: cannot read ({e.strerror})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML ({e})") from None
    for dotted, value in (overrides or {}).items():
        section, key = dotted.split(".", 1)
        data.setdefault(section, {})[key] = value
    start = data.get("fill", {}).get("from_file") if isinstance(data.get("fill"), dict) else None
    if isinstance(start, str) and start.strip():  # relative to the scene file, once: the resolved scene keeps it
        data["fill"]["from_file"] = str(path.resolve().parent / start)
    try:
        return config_from_dict(data, source=str(path), toml_text=text)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None


def config_to_dict(cfg: Config) -> dict:
    """The resolved scene (defaults filled in) as plain TOML-able data; None values are left out."""
    out = {}
    for name, section in cfg.sections.items():
        table = {}
        for f in dataclasses.fields(section):
            v = getattr(section, f.name)
            if v is not None:
                table[f.name] = (list(v) if isinstance(v, tuple) else
                                 {k: list(x) for k, x in v.items()} if isinstance(v, dict) else v)
        out[name] = table
    return out


def builtin_scene_names() -> list[str]:
    return sorted(p.name[:-5] for p in resources.files("warp_tumbler.configs").iterdir() if p.name.endswith(".toml"))


def builtin_scene_path(name: str) -> Path:
    return Path(str(resources.files("warp_tumbler.configs") / f"{name}.toml"))


def resolve_scene_path(path: str | Path) -> Path:
    p = Path(path)
    if p.exists():
        return p
    if p.suffix == "" and builtin_scene_path(str(path)).exists():
        return builtin_scene_path(str(path))
    names = builtin_scene_names()
    near = difflib.get_close_matches(str(path), names, n=1)
    hint = f"; did you mean '{near[0]}'?" if near else f"; built-in scenes: {', '.join(names)}"
    raise ConfigError(f"scene file '{path}' not found{hint}")


def reference_markdown() -> str:
    """Every scene key with its type, default, unit, range and meaning (docs/CONFIG.md)."""
    lines = ["# Scene file reference", "",
             "Scenes are TOML files with the tables below (generated from `warp_tumbler/config.py` by",
             "`python -m warp_tumbler.config > docs/CONFIG.md`; a test checks it is current). Units are SI",
             "unless the key says otherwise. Unknown keys, wrong types and values out of range are refused",
             "with the key and value named.", ""]
    for section, cls in _SECTION_TYPES.items():
        hints = get_type_hints(cls)
        required = (" (required)" if section in _REQUIRED_SECTIONS
                    else " (optional: its presence makes a liquid scene)" if section == "liquid"
                    else " (optional)" if section in _OPTIONAL_SECTIONS else "")
        lines += [f"## [{section}]{required}", "", (cls.__doc__ or "").strip().split("\n")[0].split(": ", 1)[-1], "",
                  "| key | type | default | unit | allowed | meaning |", "| --- | --- | --- | --- | --- | --- |"]
        for f in dataclasses.fields(cls):
            m = f.metadata
            tp = hints[f.name]
            base = getattr(tp, "__args__", None)
            type_name = (" or ".join("none" if a is type(None) else a.__name__ for a in base) if base
                         else tp.__name__).replace("tuple", "array").replace("dict", "table").replace("none", "omitted")
            if f.default is not dataclasses.MISSING:
                default = "derived" if f.default is None else repr(f.default).replace("True", "true").replace("False", "false")
            elif f.default_factory is not dataclasses.MISSING:
                default = str(list(f.default_factory()))
            else:
                default = "required"
            bounds = [f"{op} {m[k]}" for k, op in (("gt", ">"), ("ge", ">="), ("lt", "<"), ("le", "<=")) if m.get(k) is not None]
            if m.get("choices"):
                bounds.append(" or ".join(f"`{c!r}`" for c in m["choices"]))
            lines.append(f"| `{f.name}` | {type_name} | {default} | {m.get('unit', '')} | {', '.join(bounds)} | {m.get('doc', '')} |")
        lines.append("")
    return "\n".join(lines)


if __name__ == "__main__":
    print(reference_markdown(), end="")
