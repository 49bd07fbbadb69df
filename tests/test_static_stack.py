"""Static friction needs the tangential spring: a three-sphere stack on a rough floor.

Two spheres rest on the floor (plate z = 0, gravity along -z) with their centres s = 1.4 d apart
and a third rests on both. Let theta be the angle of each upper contact from the vertical,
sin(theta) = s / (2 d). In equilibrium the torque on a lower sphere about its centre makes the
tangential forces at its two contacts equal, T; horizontal balance of a lower sphere gives
N sin(theta) - T cos(theta) = T, so the upper contacts need

    T / N = tan(theta / 2) <= mu        (here tan(22.2 deg) = 0.408),

while the vertical balance of the top sphere gives N = m g / 2 and the floor needs only
T / N_floor = tan(theta/2) / 3. So the stack stands for mu = 0.5 and for 1.1 tan(theta/2), and
falls for 0.9 tan(theta/2). A Coulomb dashpot without the spring carries no force at zero slip:
with the spring switched off the same stack creeps apart.
"""

import numpy as np
import pytest

from dem_helpers import DIAMETER, RADIUS, make_stepper, run_recording, scene

SEPARATION = 1.4 * DIAMETER
THETA = np.arcsin(SEPARATION / (2.0 * DIAMETER))
CRITICAL_FRICTION = np.tan(THETA / 2.0)


def stack(device, friction, tangential_spring=True, duration=5.0):
    cfg = scene(3, friction=friction, friction_wall=friction, tangential_spring=tangential_spring)
    y = 0.25  # any plane of the wide drum's floor, far from the cylinder
    position = [[-SEPARATION / 2, y, RADIUS], [SEPARATION / 2, y, RADIUS],
                [0.0, y, RADIUS + DIAMETER * np.cos(THETA)]]
    stepper = make_stepper(cfg, position, device=device, substeps=1000)
    t, rec = run_recording(stepper, duration)
    x = rec["position"]
    return t, x[:, 1, 0] - x[:, 0, 0], x[:, 2, 2]


def test_stack_stands_with_tangential_spring(device):
    """mu = 0.5 > tan(theta/2): after loading (the springs take ~3e-7 m) nothing moves for 5 s.

    Bound: separation change below 1e-4 d over the last 4 s, 1e-3 d from the start.
    """
    t, separation, top = stack(device, 0.5)
    late = t >= 1.0
    assert np.ptp(separation[late]) < 1e-4 * DIAMETER
    assert np.ptp(top[late]) < 1e-4 * DIAMETER
    assert abs(separation[-1] - SEPARATION) < 1e-3 * DIAMETER


@pytest.mark.parametrize("factor, stands", [(1.1, True), (0.9, False)])
def test_stack_stability_condition_is_tan_half_angle(factor, stands, device):
    """The stack stands just above mu = tan(theta/2) and falls just below it."""
    t, separation, top = stack(device, factor * CRITICAL_FRICTION, duration=2.0)
    if stands:
        assert abs(separation[-1] - SEPARATION) < 1e-3 * DIAMETER
    else:
        assert separation[-1] - SEPARATION > 0.1 * DIAMETER


def test_stack_creeps_apart_without_tangential_spring(device):
    """Same stack, mu = 0.5, spring off: the dashpot needs slip to carry force, so it spreads."""
    t, separation, top = stack(device, 0.5, tangential_spring=False, duration=2.0)
    assert separation[-1] - SEPARATION > 0.1 * DIAMETER
    assert top[-1] < top[0] - 0.05 * DIAMETER
