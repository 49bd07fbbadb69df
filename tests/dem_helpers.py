"""Small scenes for the contact-law tests: a few spheres in a large drum at rest.

The end plate z = 0 serves as a flat wall (gravity along -z in those tests), the drum is made
wide so the cylinder and the far plate are never touched unless a test wants them.
"""

from __future__ import annotations

import numpy as np

from warp_tumbler.config import config_from_dict
from warp_tumbler.model import build_model, dem_step_limits, make_state
from warp_tumbler.stepper import DEMStepper

DIAMETER = 0.0125  # m, the seed's beads
DENSITY = 2490.0  # kg/m^3
RADIUS = 0.5 * DIAMETER
MASS = DENSITY * np.pi / 6.0 * DIAMETER**3
G = 9.81


def scene(count: int, *, gravity=(0.0, 0.0, -G), drum_diameter=1.0, drum_width=0.5, rpm=0.0, **contact):
    contact.setdefault("steps_per_contact_time", 50.0)
    return config_from_dict({
        "scene": {"name": "test", "gravity": list(gravity)},
        "drum": {"diameter": drum_diameter, "width": drum_width, "rotation_rpm": rpm, "spin_up_time": 0.0},
        "particles": {"count": count, "diameter": DIAMETER, "density": DENSITY},
        "contact": contact,
        "run": {"duration": 1.0},
    })


def make_stepper(cfg, position, velocity=None, angular_velocity=None, *, device="cpu", substeps=2,
                 steps_per_contact_time=None):
    """A DEMStepper at the scene's DEM step (or contact time / steps_per_contact_time)."""
    t_c, dt = dem_step_limits(cfg)
    if steps_per_contact_time is not None:
        dt = t_c / steps_per_contact_time
    model = build_model(cfg, device=device, dt=dt)
    state = make_state(model, np.asarray(position, float), velocity, angular_velocity)
    return DEMStepper(model, state, substeps=substeps)


def run_recording(stepper, duration: float, fields=("position",)):
    """Advance block by block for `duration` [s], returning times and the requested host arrays."""
    blocks = int(round(duration / stepper.block_time))
    times = np.empty(blocks + 1)
    out = {f: np.empty((blocks + 1, stepper.model.particle_count, 3)) for f in fields}

    def grab(k):
        times[k] = k * stepper.block_time
        for f in fields:
            out[f][k] = getattr(stepper.state, f).numpy()

    grab(0)
    for k in range(1, blocks + 1):
        stepper.advance(1)
        grab(k)
    return times, out
