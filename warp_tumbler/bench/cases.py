"""The measured cases behind `warp-tumbler bench`: each runs one setting on one device and returns its
cost (wall time per simulated second, per step) beside its error against a stated reference.

- settling_sphere: a glass sphere settling in a liquid-filled tube (the drum at rest, axis vertical);
  error: terminal speed against Stokes drag with Haberman & Sayre's wall factor (warp_tumbler.drag).
- dem_collision: the cost of the air_5rpm drum at a DEM step, and the error that step leaves in a
  sphere-sphere collision's restitution (analytic: the scene's e).
- oil_window: a short window of the oil_5rpm drum from one settled bed; error: sphere velocities
  at the window's end against the finest setting's.
- agreement: the same short runs on the CPU and on a device, and how far apart they end; against
  the committed CPU reference (consistency_cpu.npz beside this file, CONSISTENCY_VERSION) by default.
"""

from __future__ import annotations

import datetime
import functools
import math
import platform
import time
from pathlib import Path

import numpy as np
import warp as wp

from warp_tumbler.config import Config, config_from_dict, config_to_dict, load_config
from warp_tumbler.drag import terminal_speed_in_tube
from warp_tumbler.dem_model import build_model, dem_step_limits, make_state
from warp_tumbler.scene import Control
from warp_tumbler.simulation import Simulation
from warp_tumbler.stepper import DEMStepper


def device_label(device: str) -> str:
    return f"{device} ({wp.get_device(device).name})"


def timed_advance(stepper, blocks: int, device: str) -> float:
    """Wall time [s] of `blocks` graph replays, the device drained before and after."""
    wp.synchronize_device(device)
    start = time.perf_counter()
    stepper.advance(blocks)
    wp.synchronize_device(device)
    return time.perf_counter() - start


# -- settling sphere -------------------------------------------------------------------------------

SETTLING = dict(diameter=0.006, particle_density=2490.0, fluid_density=919.0, viscosity=0.4, gravity=9.81,
                tube_radius_over_d=2.0, tube_length_over_d=6.0)


def settling_scene(*, cells_per_diameter: float, time_step_fraction: float, pressure_tolerance: float,
                   duration: float, body_retraction: float = 0.0) -> Config:
    """One 6 mm glass sphere in a tube of 4 d x 6 d of a liquid 440 times as viscous as water (Re ~ 0.1:
    the Stokes regime, where the wall factor is known). The fluid step is `time_step_fraction` of the
    explicit viscous limit rho h^2 / (6 mu)."""
    s = SETTLING
    d = s["diameter"]
    h = d / cells_per_diameter
    time_step = min(1.0 / 3000.0, time_step_fraction * s["fluid_density"] * h * h / (6.0 * s["viscosity"]))
    return config_from_dict({
        "scene": {"name": "settling", "gravity": [0.0, 0.0, -s["gravity"]]},
        "drum": {"diameter": 2.0 * s["tube_radius_over_d"] * d, "width": s["tube_length_over_d"] * d, "rotation_rpm": 0.0},
        "particles": {"count": 1, "diameter": d, "density": s["particle_density"]},
        "fill": {"settle": False}, "contact": {"stiffness_normal": 2.0e4},
        "liquid": {"density": s["fluid_density"], "kinematic_viscosity": s["viscosity"] / s["fluid_density"],
                   "cells_per_diameter": cells_per_diameter, "margin_cells": 2, "time_step": time_step,
                   "pressure_tolerance": pressure_tolerance, "body_retraction": body_retraction},
        "run": {"duration": duration}, "output": {"snapshot_interval": duration / 6.0}})


def settling_expected_speed() -> float:
    s = SETTLING
    return terminal_speed_in_tube(diameter=s["diameter"], tube_radius=s["tube_radius_over_d"] * s["diameter"],
                                  particle_density=s["particle_density"], fluid_density=s["fluid_density"],
                                  viscosity=s["viscosity"], gravity=s["gravity"])


def settling_sphere(*, device: str, cells_per_diameter: float = 8.0, time_step_fraction: float = 0.4,
                    pressure_tolerance: float = 1.0e-6, duration: float = 0.3, body_retraction: float = 0.0) -> dict:
    """Release from rest 1.5 d below the top plate; the terminal speed is the last snapshot's (the
    sphere is terminal after ~0.05 s and still 3 d clear of the bottom plate at 0.3 s)."""
    cfg = settling_scene(cells_per_diameter=cells_per_diameter, time_step_fraction=time_step_fraction,
                         pressure_tolerance=pressure_tolerance, duration=duration, body_retraction=body_retraction)
    d = SETTLING["diameter"]
    sim = Simulation(cfg, device=device, position=np.array([[0.0, 0.0, cfg.drum.width - 1.5 * d]]))
    sim.settle()
    snaps = []
    start = time.perf_counter()
    sim.run(on_snapshot=snaps.append)
    wall = time.perf_counter() - start
    expected = settling_expected_speed()
    speed = float(-snaps[-1]["velocity"][0, 2])
    steps = round(duration / sim.plan.fluid_dt)
    nu_dt_h2 = SETTLING["viscosity"] / SETTLING["fluid_density"] * sim.plan.fluid_dt / sim.stepper.grid.spacing**2
    return {"grid": list(sim.stepper.grid.shape), "fluid_dt": sim.plan.fluid_dt, "viscous_number": nu_dt_h2,
            "simulated_s": duration,
            "wall_s": wall, "wall_s_per_sim_s": wall / duration, "ms_per_step": 1e3 * wall / steps,
            "value": speed, "reference": expected, "error": abs(speed / expected - 1.0),
            "signed_error": speed / expected - 1.0,
            "reynolds": SETTLING["fluid_density"] * speed * d / SETTLING["viscosity"]}


# -- DEM step: drum cost against collision error ----------------------------------------------------

def collision_restitution(cfg: Config, steps_per_contact_time: float, device: str) -> float:
    """Measured restitution of a head-on sphere-sphere collision at t_c / steps_per_contact_time."""
    c = config_to_dict(cfg)
    c["particles"]["count"] = 2
    c["scene"]["gravity"] = [0.0, 0.0, 0.0]
    c["contact"].update(friction=0.0, steps_per_contact_time=steps_per_contact_time)
    c["drum"].update(diameter=1.0, width=0.5, rotation_rpm=0.0)
    pair = config_from_dict(c)
    t_c, dt = dem_step_limits(pair)
    r, speed = pair.particles.radius, 0.2
    model = build_model(pair, device=device, dt=dt)
    state = make_state(model, np.array([[-1.001 * r, 0.0, 0.25], [1.001 * r, 0.0, 0.25]]),
                       np.array([[speed, 0.0, 0.0], [-speed, 0.0, 0.0]]), control=Control.from_config(pair))
    stepper = DEMStepper(model, state, substeps=2)
    blocks = math.ceil((2.0 * t_c + 0.004 * r / speed) / stepper.block_time)
    stepper.advance(blocks)
    v = state.velocity.numpy()
    return float((v[1, 0] - v[0, 0]) / (2.0 * speed))


def dem_collision(*, device: str, steps_per_contact_time: float = 50.0, scene: str = "air_5rpm",
                  warm: float = 0.5, measure: float = 0.5) -> dict:
    """Cost: the scene's drum after settling and `warm` s of rotation, timed over `measure` s."""
    cfg = load_config(scene, {"contact.steps_per_contact_time": steps_per_contact_time})
    sim = Simulation(cfg, device=device)
    sim.settle()
    block_time = sim.plan.block_time
    sim.stepper.advance(max(1, round(warm / block_time)))
    blocks = max(1, round(measure / block_time))
    wall = timed_advance(sim.stepper, blocks, device)
    sim.check_flags(during="benchmark")
    substeps = blocks * sim.plan.substeps_per_block
    measured = collision_restitution(cfg, steps_per_contact_time, device)
    e = cfg.contact.restitution
    return {"dt": sim.plan.dt, "simulated_s": blocks * block_time, "wall_s": wall,
            "wall_s_per_sim_s": wall / (blocks * block_time), "us_per_substep": 1e6 * wall / substeps,
            "value": measured, "reference": e, "error": abs(measured / e - 1.0), "signed_error": measured / e - 1.0,
            "max_overlap_over_d": sim.stepper.take_max_overlap() / cfg.particles.diameter}


# -- oil drum window --------------------------------------------------------------------------------

@functools.cache
def settled_bed(scene: str, device: str) -> np.ndarray:
    """Sphere centres of the scene's bed settled on `device` (DEM only, buoyant gravity), shared by
    every setting of a sweep in this process [m]."""
    sim = Simulation(load_config(scene), device=device)
    sim.settle()
    return sim.state.position.numpy().astype(np.float64).copy()


def oil_window(*, device: str, cells_per_diameter: float = 10.0, time_step: float = 4.0e-4,
               steps_per_contact_time: float = 50.0, pressure_tolerance: float = 1.0e-6, window: float = 0.3,
               scene: str = "oil_5rpm") -> dict:
    """The drum spun up over 0.1 s from the settled bed, liquid at rest; `window` s later the sphere
    velocities (value) are compared by the suite against its reference setting's."""
    # the suite's scheme: forward Euler at a fixed step (the scene's own may differ)
    cfg = load_config(scene, {"liquid.time_scheme": "euler", "liquid.step_control": "fixed", "liquid.cfl_number": 0.5,
                              "liquid.cells_per_diameter": cells_per_diameter, "liquid.time_step": time_step,
                              "contact.steps_per_contact_time": steps_per_contact_time,
                              "liquid.pressure_tolerance": pressure_tolerance, "fill.settle": False,
                              "drum.spin_up_time": 0.1, "run.duration": window,
                              "output.snapshot_interval": window, "output.record_start": 0.0})
    sim = Simulation(cfg, device=device, position=settled_bed(scene, device))
    sim.settle()  # settle = false: t = 0, drive on, liquid at rest around the bed
    blocks = sim.plan.blocks_per_snapshot
    sim.stepper.advance(1)  # capture and first replay (compiles) outside the timing
    wall = timed_advance(sim.stepper, blocks - 1, device)
    sim.check_flags(during="benchmark")
    simulated = (blocks - 1) * sim.plan.block_time
    return {"grid": list(sim.stepper.grid.shape), "fluid_dt": sim.plan.fluid_dt, "dem_dt": sim.plan.dt,
            "simulated_s": simulated, "wall_s": wall, "wall_s_per_sim_s": wall / simulated,
            "ms_per_step": 1e3 * wall / (2 * (blocks - 1)),
            "pressure_iterations_last": sim.stepper.pressure_stats().iterations,
            "sphere_velocity": sim.state.velocity.numpy().astype(np.float64).copy()}


def velocity_error(velocity: np.ndarray, reference: np.ndarray) -> float:
    """rms over spheres of |v - v_ref|, relative to the reference's rms speed."""
    rms_ref = math.sqrt(float(np.mean(np.sum(reference**2, axis=1))))
    return math.sqrt(float(np.mean(np.sum((velocity - reference) ** 2, axis=1)))) / rms_ref


# -- CPU-device agreement -----------------------------------------------------------------------------

AGREEMENT_TIMES = (0.005, 0.01, 0.02, 0.05)  # s: once collisions start the fill is chaotic, so
# round-off differences grow; several times show where they are still round-off


def dry_agreement_run(device: str, times=AGREEMENT_TIMES) -> tuple[Config, dict]:
    """Positions and velocities of the unsettled air_5rpm fill falling into a turning drum at `times`."""
    cfg = load_config("air_5rpm", {"run.duration": 1.0, "output.record_start": 0.0})
    sim = Simulation(cfg, device=device)
    sim.state.drum_drive.assign(np.array([[cfg.drum.angular_velocity, 0.0]], np.float32))
    out, done = {}, 0
    for t in times:
        blocks = round(t / sim.plan.block_time)
        sim.stepper.advance(blocks - done)
        done = blocks
        out[t] = (sim.state.position.numpy().astype(np.float64).copy(), sim.state.velocity.numpy().copy())
    return cfg, out


def liquid_agreement_run(device: str, scene: str = "test_liquid_tiny", duration: float = 0.04) -> dict:
    """The tiny liquid drum `duration` s after release from the fill lattice (no settling: a DEM
    settle is chaotic, so two devices would start the liquid from different beds): spheres and the
    liquid mid-plane."""
    cfg = load_config(scene, {"run.duration": duration, "fill.settle": False})
    sim = Simulation(cfg, device=device)
    sim.settle()
    snaps = []
    sim.run(on_snapshot=snaps.append)
    return {"position": snaps[-1]["position"].astype(np.float64), "velocity": snaps[-1]["velocity"],
            "midplane": snaps[-1]["liquid_velocity_midplane"], "diameter": cfg.particles.diameter}


def agreement_runs(device: str) -> dict:
    """name -> host array of the consistency runs on `device` (saved as a reference with numpy.savez)."""
    cfg, dry = dry_agreement_run(device)
    out = {"diameter": np.array(cfg.particles.diameter), "times": np.array(AGREEMENT_TIMES)}
    for k, t in enumerate(AGREEMENT_TIMES):
        out[f"dry_position_{k}"], out[f"dry_velocity_{k}"] = dry[t]
    liquid = liquid_agreement_run(device)
    for name in ("position", "velocity", "midplane"):
        out[f"liquid_{name}"] = liquid[name]
    out["liquid_diameter"] = np.array(liquid["diameter"])
    return out


def agreement(device: str, reference: dict) -> list[dict]:
    """Rows: how far `device` ends from `reference` (agreement_runs of another device) on the dry
    fill (several times) and the tiny liquid drum."""
    mine = agreement_runs(device)
    rows = []
    d = float(reference["diameter"])
    for k, t in enumerate(reference["times"]):
        dx = np.linalg.norm(mine[f"dry_position_{k}"] - reference[f"dry_position_{k}"], axis=1)
        dv = np.linalg.norm(mine[f"dry_velocity_{k}"] - reference[f"dry_velocity_{k}"], axis=1)
        rows.append({"case": "air_5rpm fill falling", "time_s": float(t), "max_position_diff_over_d": float(dx.max() / d),
                     "median_position_diff_over_d": float(np.median(dx) / d), "max_velocity_diff_m_s": float(dv.max())})
    dx = np.linalg.norm(mine["liquid_position"] - reference["liquid_position"], axis=1)
    dv = np.linalg.norm(mine["liquid_velocity"] - reference["liquid_velocity"], axis=1)
    du = np.abs(mine["liquid_midplane"] - reference["liquid_midplane"])
    rows.append({"case": "test_liquid_tiny", "time_s": 0.04,
                 "max_position_diff_over_d": float(dx.max() / float(reference["liquid_diameter"])),
                 "median_position_diff_over_d": float(np.median(dx) / float(reference["liquid_diameter"])),
                 "max_velocity_diff_m_s": float(dv.max()), "max_midplane_velocity_diff_m_s": float(du.max()),
                 "midplane_speed_max_m_s": float(np.linalg.norm(reference["liquid_midplane"], axis=-1).max())})
    return rows


# -- the committed CPU reference ----------------------------------------------------------------------

# Bump when the consistency runs change on purpose (their scenes, times, or the physics), and write the
# reference again: warp-tumbler bench --suite consistency --device cpu --save-reference REFERENCE_PATH
CONSISTENCY_VERSION = 2
REFERENCE_PATH = Path(__file__).with_name("consistency_cpu.npz")

# Rounding-level bounds on how far another device (or a CPU of another instruction set) may end from
# the reference, per row: (max |dx| / d, median |dx| / d, max |dv| [m/s], max |du| mid-plane [m/s]).
# Measured on an H200 against the CPU (docs/BENCHMARKS.md): the dry fill identical to the last bit
# at 0.005 and 0.01 s and 1.4e-9 d at 0.02 s (few contacts yet), so 1e-6 d is ~700 times the
# rounding seen; by 0.05 s the collisions have amplified it chaotically to 3.6% d (median 0.41% d),
# so there only "the same flow": median below 0.05 d, nothing a diameter off. The liquid drum:
# 1.5e-6 d, 6.9e-6 m/s and 1.9e-5 m/s, bounded at ~50-70 times that.
ROUNDING_BOUNDS = {
    "air_5rpm fill falling": lambda t: (1.0e-6, 1.0e-6, 1.0e-4, None) if t <= 0.02 + 1e-9 else (1.0, 0.05, None, None),
    "test_liquid_tiny": lambda t: (1.0e-4, 1.0e-4, 1.0e-3, 1.0e-3),
}
ROW_KEYS = ("max_position_diff_over_d", "median_position_diff_over_d", "max_velocity_diff_m_s",
            "max_midplane_velocity_diff_m_s")


def rounding_excess(row: dict) -> list[str]:
    """What in one agreement row exceeds ROUNDING_BOUNDS (empty: the row agrees to rounding)."""
    bounds = ROUNDING_BOUNDS[row["case"]](row["time_s"])
    return [f"{key} = {row[key]:.3g} > {bound:.3g}" for key, bound in zip(ROW_KEYS, bounds)
            if bound is not None and key in row and not row[key] <= bound]


def cpu_target() -> str:
    """What fixes the CPU's results to the bit: Warp's version and its CPU code target. Warp compiles
    CPU kernels for the host's instruction set (-march=native), so with or without fused multiply-add
    the last bits differ. Empty where Warp does not say (then no exact agreement is claimed)."""
    try:
        from warp._src import context

        flags = context._resolve_cpu_compiler_flags(None, wp.config.cpu_compiler_flags)
        target = context._get_cpu_target_hash(flags)
    except (ImportError, AttributeError, TypeError):
        return ""
    return f"warp {wp.__version__}, {platform.machine()}, cpu target {target}" if target else ""


def save_reference(path: Path, device: str = "cpu") -> dict:
    """Run the consistency runs on `device` and save them with their provenance (numpy .npz)."""
    runs = agreement_runs(device)
    meta = {"version": np.array(CONSISTENCY_VERSION), "device": np.array(device_label(device)),
            "cpu_target": np.array(cpu_target() if device == "cpu" else ""),
            "date": np.array(datetime.date.today().isoformat()), "warp": np.array(wp.__version__)}
    np.savez_compressed(path, **meta, **runs)
    return runs


class StaleReference(Exception):
    """A saved consistency reference of another CONSISTENCY_VERSION."""


def load_reference(path: Path | None = None) -> dict:
    """A saved consistency reference (default: the committed CPU one): the runs, and under "meta" the
    version, device label, CPU target and date it was made with."""
    path = REFERENCE_PATH if path is None else Path(path)
    with np.load(path) as data:
        out = {k: data[k] for k in data.files}
    meta = {k: (out.pop(k).item() if k in out else None) for k in ("version", "device", "cpu_target", "date", "warp")}
    if meta["version"] is not None and int(meta["version"]) != CONSISTENCY_VERSION:
        raise StaleReference(f"{path}: consistency reference version {meta['version']}, the code's is "
                             f"{CONSISTENCY_VERSION}: write it again with `warp-tumbler bench --suite consistency "
                             f"--device cpu --save-reference {path}`")
    out["meta"] = meta
    return out
