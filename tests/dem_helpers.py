"""Small scenes for the contact-law tests: a few spheres in a large drum at rest.

The end plate z = 0 serves as a flat wall (gravity along -z in those tests), the drum is made
wide so the cylinder and the far plate are never touched unless a test wants them.
"""

from __future__ import annotations

import numpy as np

from warp_tumbler.config import config_from_dict
from warp_tumbler.dem_model import build_model, dem_step_limits, make_state
from warp_tumbler.scene import Control
from warp_tumbler.stepper import DEMStepper

DIAMETER = 0.0125  # m, the seed's beads
DENSITY = 2490.0  # kg/m^3
RADIUS = 0.5 * DIAMETER
MASS = DENSITY * np.pi / 6.0 * DIAMETER**3
G = 9.81


def scene(count: int, *, gravity=(0.0, 0.0, -G), drum_diameter=1.0, drum_width=0.5, rpm=0.0, spin_up_time=0.0,
          **contact):
    contact.setdefault("steps_per_contact_time", 50.0)
    return config_from_dict({
        "scene": {"name": "test", "gravity": list(gravity)},
        "drum": {"diameter": drum_diameter, "width": drum_width, "rotation_rpm": rpm, "spin_up_time": spin_up_time},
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
    state = make_state(model, np.asarray(position, float), velocity, angular_velocity,
                       control=Control.from_config(cfg))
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


def simulate_with_a_kick(monkeypatch, capsys, path, out, device, *, trips_at: float, speed_limit: float,
                         at_time=0.06, speed=6.0) -> str:
    """`warp-tumbler simulate path` (test_tiny-like, [run] speed_limit = `speed_limit` below `speed`)
    with the highest sphere kicked upwards at `speed` [m/s] right after the slot at `at_time` [s]
    (free above it, it flies). Asserts that the run exits 1 with the runaway message naming the
    kicked sphere at its speed (a block later gravity took ~0.005 m/s off) at t = `trips_at` [s];
    returns stderr."""
    import re

    from warp_tumbler.cli import main

    original = DEMStepper.advance
    kicked = []

    def kick_then_advance(self, blocks=1):
        running = self.state.drum_drive.numpy()[0, 0] != 0.0  # not settling
        if running and not kicked and abs(self.time() - at_time) < 1e-6:
            top = int(np.argmax(self.state.position.numpy()[:, 1]))
            v = self.state.velocity.numpy().copy()
            v[top] = (0.0, speed, 0.0)
            self.state.velocity.assign(v)
            kicked.append(top)
        original(self, blocks)

    monkeypatch.setattr(DEMStepper, "advance", kick_then_advance)
    assert main(["simulate", str(path), "--device", device, "--out", str(out), "--quiet"]) == 1
    err = capsys.readouterr().err
    found = re.search(r"runaway: sphere (\d+) reached ([0-9.]+) m/s while running \(t = ([0-9.]+) s\), above "
                      r"the speed limit ([0-9.]+) m/s", err)
    assert kicked and found and int(found.group(1)) == kicked[0] and abs(float(found.group(2)) - speed) < 0.05, err
    assert abs(float(found.group(3)) - trips_at) < 1e-9 and float(found.group(4)) == speed_limit, err
    return err
