"""Published drag laws the liquid coupling is checked against (DESIGN.md sec. 5). Pure Python."""

from __future__ import annotations

import math


def schiller_naumann(reynolds: float) -> float:
    """Drag coefficient of a sphere, C_D = 24/Re (1 + 0.15 Re^0.687) (Re up to ~800)."""
    return 24.0 / reynolds * (1.0 + 0.15 * reynolds**0.687)


def haberman_factor(radius_ratio: float) -> float:
    """Drag on a sphere on the axis of a tube over unbounded Stokes drag, x = r/R (Haberman & Sayre
    1958): [1 - 0.75857 x^5] / [1 + f(x)], f = -2.1050x + 2.0865x^3 - 1.7068x^5 + 0.72603x^6."""
    x = radius_ratio
    f = -2.1050 * x + 2.0865 * x**3 - 1.7068 * x**5 + 0.72603 * x**6
    return (1.0 - 0.75857 * x**5) / (1.0 + f)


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
