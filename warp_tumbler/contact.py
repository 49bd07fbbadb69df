"""Linear spring-dashpot contact: damping from restitution, contact time, the DEM step.

Pure Python (no Warp): the host derives the numbers the kernels take. Formulas: docs/METHOD.md sec. 2.
"""

from __future__ import annotations

import math


def damping_ratio(restitution: float) -> float:
    """zeta = -ln e / sqrt(pi^2 + ln^2 e), the damping ratio of a linear oscillator with restitution e."""
    if not 0.0 < restitution <= 1.0:
        raise ValueError(f"restitution = {restitution!r}: must be in (0, 1]")
    log_e = math.log(restitution)
    return -log_e / math.sqrt(math.pi**2 + log_e**2)


def contact_time(stiffness_normal: float, effective_mass: float, restitution: float) -> float:
    """Duration of one linear spring-dashpot contact [s]: pi / (omega_0 sqrt(1 - zeta^2))."""
    zeta = damping_ratio(restitution)
    omega_0 = math.sqrt(stiffness_normal / effective_mass)
    return math.pi / (omega_0 * math.sqrt(1.0 - zeta**2))


def lubrication_relaxation_time(*, viscosity: float, effective_mass: float, effective_radius: float,
                                min_gap: float) -> float:
    """Shortest relaxation time m_eff / c of the normal relative speed in a lubrication film [s]: at the
    minimum gap, where the force is largest (upper bound c = 6 pi mu R_eff^2 / min_gap)."""
    return effective_mass * min_gap / (6.0 * math.pi * viscosity * effective_radius**2)
