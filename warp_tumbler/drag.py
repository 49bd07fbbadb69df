"""Published drag laws the liquid coupling is checked against (docs/METHOD.md sec. 5), and the towed-sphere
drag case built on them. Pure Python (the case is a scene dict; running it is the caller's)."""

from __future__ import annotations

import math
from dataclasses import dataclass

RK3_CFL = 1.7
"""[liquid] cfl_number of an RK3 towed sphere, as the oil scenes run (RK3's bound is sqrt(3))."""


def schiller_naumann(reynolds: float) -> float:
    """Drag coefficient of a sphere, C_D = 24/Re (1 + 0.15 Re^0.687) (Re up to ~800)."""
    return 24.0 / reynolds * (1.0 + 0.15 * reynolds**0.687)


def haberman_factor(radius_ratio: float) -> float:
    """Drag on a sphere on the axis of a tube over unbounded Stokes drag, x = r/R (Haberman & Sayre
    1958): [1 - 0.75857 x^5] / [1 + f(x)], f = -2.1050x + 2.0865x^3 - 1.7068x^5 + 0.72603x^6."""
    x = radius_ratio
    f = -2.1050 * x + 2.0865 * x**3 - 1.7068 * x**5 + 0.72603 * x**6
    return (1.0 - 0.75857 * x**5) / (1.0 + f)


def haberman_drag_coefficient(reynolds: float, radius_ratio: float) -> float:
    """C_D of creeping flow past a sphere on the axis of a tube, 24/Re times Haberman & Sayre's
    factor at x = r/R: exact as Re -> 0, where the tube also screens the Oseen inertia that
    Schiller-Naumann's 0.15 Re^0.687 adds unbounded."""
    return 24.0 / reynolds * haberman_factor(radius_ratio)


def di_felice_speed_factor(diameter_ratio: float, reynolds: float) -> float:
    """Terminal speed of a sphere settling on the axis of a long tube over its unbounded terminal
    speed, lambda = d/D (Di Felice 1996, Int. J. Multiphase Flow 22, 527; data Re 0.1-1000):
    ((1 - lambda)/(1 - 0.33 lambda))^alpha with (3.3 - alpha)/(alpha - 0.85) = 0.1 Re, i.e.
    alpha = (3.3 + 0.085 Re)/(1 + 0.1 Re): 3.3 in creeping flow (then within 1% of Haberman's factor
    for lambda <= 0.2), 0.85 at high Re."""
    alpha = (3.3 + 0.085 * reynolds) / (1.0 + 0.1 * reynolds)
    return ((1.0 - diameter_ratio) / (1.0 - 0.33 * diameter_ratio)) ** alpha


def tube_drag_factor(diameter_ratio: float, reynolds: float) -> float:
    """Drag on a sphere moving at U along the axis of a long tube of liquid at rest over the unbounded
    Schiller-Naumann drag at the same U (Re = rho U d / mu). A sphere settling at U in the tube
    settles at U/k unbounded under the same net weight (k = di_felice_speed_factor, its alpha taken
    at this Re), so F_tube(U) = F_unbounded(U/k), and with F ~ mu d U (1 + 0.15 Re^0.687):
    (1/k) (1 + 0.15 (Re/k)^0.687) / (1 + 0.15 Re^0.687)."""
    k = di_felice_speed_factor(diameter_ratio, reynolds)
    return (1.0 + 0.15 * (reynolds / k) ** 0.687) / (k * (1.0 + 0.15 * reynolds**0.687))


def drag_coefficient(*, force: float, density: float, speed: float, diameter: float) -> float:
    """C_D = F / (rho U^2 pi d^2 / 8): force [N] on a sphere of diameter d [m] at speed U [m/s]."""
    return force / (0.5 * density * speed**2 * math.pi * diameter**2 / 4.0)


def terminal_speed_in_tube(*, diameter: float, tube_radius: float, particle_density: float, fluid_density: float,
                           viscosity: float, gravity: float) -> float:
    """Settling speed [m/s] where weight less buoyancy equals the Schiller-Naumann drag times the
    Haberman wall factor. The wall factor is Stokes'; using it with the inertial correction is an
    approximation good to a few per cent at Re <~ 1."""
    r = 0.5 * diameter
    weight = (particle_density - fluid_density) * gravity * 4.0 / 3.0 * math.pi * r**3
    wall = haberman_factor(r / tube_radius)
    speed = weight / (6.0 * math.pi * viscosity * r * wall)
    for _ in range(200):  # fixed point: the correction is mild, so this converges quickly
        reynolds = fluid_density * speed * diameter / viscosity
        speed = weight / (6.0 * math.pi * viscosity * r * wall * (1.0 + 0.15 * reynolds**0.687))
    return speed


@dataclass(frozen=True, kw_only=True)
class TowedSphere:
    """A sphere towed at constant speed U along the axis of a long closed tube of liquid at rest (the
    drum at rest, its width along z), gravity off: in the sphere's frame a sphere held in a uniform
    stream, the tube wall moving past at -U. It starts impulsively at ``start_gap`` from the plate
    z = 0; the drag is averaged over the last ``window`` of the ``travel`` (lengths in diameters),
    when the sphere's centre is still ``front_gap`` from the far plate."""

    reynolds: float
    cells_per_diameter: float
    tube_ratio: float = 6.0
    """D/d."""
    diameter: float = 0.01
    """[m]"""
    speed: float = 0.01
    """U [m/s]; d/U = 1 s at the defaults."""
    fluid_density: float = 1000.0
    density_ratio: float = 1.0
    """rho_p / rho_f: irrelevant at constant velocity (the momentum inside is constant); 1 keeps the
    explicit limits those of the liquid (nu_min = mu/rho_p enters the advection limit)."""
    travel: float = 15.0
    window: float = 5.0
    start_gap: float = 1.5
    """Centre to the plate z = 0 at the start [d]."""
    front_gap: float = 6.0
    """Centre to the far plate at the end [d] (the tube's disturbance decays over ~R)."""
    snapshots_per_diameter: int = 4
    step_safety: float = 0.8
    """Fluid step = this times the smallest explicit limit, with the largest speed taken as
    ``peak_speed_ratio`` U."""
    peak_speed_ratio: float = 1.6
    viscous_number: float | None = None
    """If set, the fluid step is nu dt / h^2 = this where the limits allow (they stay the cap): the
    drag depends on it (docs/COUPLING.md), so a resolution sweep keeps it fixed."""
    coupling: str = "direct"
    """[liquid] coupling."""
    time_scheme: str = "euler"
    """[liquid] time_scheme; "rk3" runs at cfl_number RK3_CFL and its step obeys RK3's own region."""
    viscosity_scheme: str = "explicit"
    """[liquid] viscosity_scheme; "crank_nicolson" drops the viscous limit from the step rule."""
    marker_retraction: float | None = None
    """[liquid] marker_retraction [cells] (None: the coupling's default)."""
    marker_passes: int | None = None
    """[liquid] marker_forcing_passes (multi-direct forcing; None: the coupling's default)."""
    body_retraction: float = 0.0
    """[liquid] body_retraction [cells]."""

    @property
    def viscosity(self) -> float:
        """mu [Pa s] from Re = rho U d / mu."""
        return self.fluid_density * self.speed * self.diameter / self.reynolds

    @property
    def spacing(self) -> float:
        return self.diameter / self.cells_per_diameter

    @property
    def length(self) -> float:
        """Tube length [m], whole cells."""
        cells = math.ceil((self.start_gap + self.travel + self.front_gap) * self.cells_per_diameter - 1e-9)
        return cells * self.spacing

    @property
    def duration(self) -> float:
        return self.travel * self.diameter / self.speed

    @property
    def averaging_window(self) -> tuple[float, float]:
        """(start, end) of the averaging [s]."""
        return ((self.travel - self.window) * self.diameter / self.speed, self.duration)

    @property
    def time_step(self) -> float:
        """Fluid step [s]: step_safety times the smallest of the explicit viscous limit rho h^2/(6 mu),
        the central-advection limit 2 nu/u^2 and the CFL limit 0.5 h/(|u|+|v|+|w|), at
        u = peak_speed_ratio U; with viscous_number, nu dt / h^2 = viscous_number below that cap."""
        h, nu = self.spacing, self.viscosity / self.fluid_density
        peak = self.peak_speed_ratio * self.speed
        implicit = self.viscosity_scheme == "crank_nicolson"  # no viscous limit (kernels/grid.py stability_limits)
        if self.time_scheme == "rk3":  # advection and viscosity together
            from warp_tumbler.kernels.grid import REAL_EXTENT_RK3

            viscous_rate = 0.0 if implicit else 12.0 * nu / (REAL_EXTENT_RK3 * h * h)
            stable = self.step_safety / (peak / (RK3_CFL * h) + viscous_rate)
        else:
            stable = self.step_safety * min(math.inf if implicit else h * h / (6.0 * nu), 2.0 * nu / peak**2, 0.5 * h / peak)
        return stable if self.viscous_number is None else min(stable, self.viscous_number * h * h / nu)

    @property
    def reference_drag_coefficient(self) -> float:
        """Schiller-Naumann times the tube factor at this Re and d/D."""
        return schiller_naumann(self.reynolds) * tube_drag_factor(1.0 / self.tube_ratio, self.reynolds)

    def scene(self) -> dict:
        """The scene as a config dict (config_from_dict): one sphere, prescribed velocity U e_z."""
        d, rho = self.diameter, self.fluid_density
        dt = self.time_step
        mass = self.density_ratio * rho * math.pi / 6.0 * d**3
        # contacts never happen: a stiffness soft enough that two DEM substeps fill a fluid step
        # (contact time of two spheres >= 30 dt, steps_per_contact_time 50)
        stiffness = 0.5 * mass * (math.pi / (30.0 * dt)) ** 2
        return {
            "scene": {"name": f"towed_sphere_re{self.reynolds:g}_dh{self.cells_per_diameter:g}", "gravity": [0.0, 0.0, 0.0]},
            "drum": {"diameter": self.tube_ratio * d, "width": self.length, "rotation_rpm": 0.0},
            "particles": {"count": 1, "diameter": d, "density": self.density_ratio * rho,
                          "prescribed_velocity": [0.0, 0.0, self.speed]},
            "fill": {"settle": False},
            "contact": {"stiffness_normal": stiffness},
            "liquid": {"density": rho, "kinematic_viscosity": self.viscosity / rho,
                       "cells_per_diameter": self.cells_per_diameter, "margin_cells": 2, "time_step": dt,
                       "coupling": self.coupling, "body_retraction": self.body_retraction,
                       "time_scheme": self.time_scheme, **({"cfl_number": RK3_CFL} if self.time_scheme == "rk3" else {}),
                       "viscosity_scheme": self.viscosity_scheme,
                       **({} if self.marker_retraction is None else {"marker_retraction": self.marker_retraction}),
                       **({} if self.marker_passes is None else {"marker_forcing_passes": self.marker_passes})},
            "run": {"duration": self.duration},
            "output": {"snapshot_interval": self.snapshot_interval},
        }

    @property
    def snapshot_interval(self) -> float:
        """About d/U / snapshots_per_diameter [s], a whole number of two-step blocks, so the run takes
        exactly time_step (the plan shortens the step to fit whole blocks into an interval)."""
        block = 2.0 * self.time_step
        return block * max(1, round(self.diameter / self.speed / self.snapshots_per_diameter / block))

    def start_position(self) -> list[list[float]]:
        """Sphere centre at the start [m], shape (1, 3)."""
        return [[0.0, 0.0, self.start_gap * self.diameter]]


def towed_body_retraction(viscous_number: float) -> float:
    """[liquid] body_retraction [cells] that zeroed the towed sphere's drag error at this
    nu dt/h^2 (Re 0.5, D = 4 d, d/h 4, against SN x Haberman; docs/notes/body_retraction.md):
    delta* = -0.171 - 0.156 ln(nu dt/h^2), fitted over 0.0083-0.067 and extrapolated outside it,
    clamped to [0, 1.5]. At Re 10 the zero lies ~0.2 h lower (docs/COUPLING.md, Body retraction):
    a starting point for a calibration, not a law."""
    return min(1.5, max(0.0, -0.171 - 0.156 * math.log(viscous_number)))
