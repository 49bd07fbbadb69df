"""Streams a run into the Rerun viewer: spheres, the drum, the liquid mid-plane and the monitors.

One ``RunLogger`` per recording. It logs snapshots that the run loop already copied to the host
(``Simulation.run`` hands each one to ``on_snapshot``), so logging adds no device-to-host copy and
never touches the captured step; ``log_every`` thins it to every k-th snapshot. Entity paths are in
warp_tumbler.viz.paths; the timeline is the simulated time ``sim_time`` [s].

The liquid mid-plane is one array per snapshot, ``velocity`` of shape (ny, nx, 3) float [m/s]: row
j along +y, column i along +x, components (u_x, u_y, u_z), entry [j, i] at
``SliceGrid.origin + SliceGrid.spacing * (i, j, 0)`` (cell centres of the plane z ≈ W/2). It is
shown as an image of |u| with a colour scale and as arrows of (u_x, u_y) on a thinned grid.
"""

from __future__ import annotations

import math
import os
import socket
import sys
import time as wallclock
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np

from warp_tumbler.errors import UserError
from warp_tumbler.viz import require_rerun

rr = require_rerun()

from warp_tumbler.viz import paths  # noqa: E402  (after the install check)
from warp_tumbler.viz.blueprint import TIMELINE, default_blueprint  # noqa: E402
from warp_tumbler.viz.colors import SpeedScale, speed_colors, viridis  # noqa: E402
from warp_tumbler.viz.monitors import BedAngleMonitor, kinetic_energy  # noqa: E402
from warp_tumbler.viz.target import RerunTarget  # noqa: E402

APPLICATION_ID = "warp-tumbler"
DEFAULT_URL = "rerun+http://127.0.0.1:9876/proxy"
DEFAULT_PORT = 9876
SPAWN_WAIT = 10.0  # [s] for a spawned viewer to open its port
FLUSH_TIMEOUT = 10.0  # [s] at close, for the viewer to take what is still queued
ARROWS_ACROSS = 20  # liquid arrows along the longer side of the slice
CIRCLE_SEGMENTS = 128
SCALE_SEGMENTS = 32
OUTLINE_COLOR = (150, 150, 150)
MARK_COLOR = (255, 140, 0)
ARROW_COLOR = (255, 255, 255)


@dataclass(frozen=True, kw_only=True)
class SliceGrid:
    """Where the liquid mid-plane slice lies."""

    origin: tuple[float, float, float]
    """[m]: position of entry [0, 0] (a cell centre)."""
    spacing: float
    """[m]: distance between neighbouring entries along x and along y (cubic cells)."""


@dataclass(frozen=True, kw_only=True)
class LoggedScene:
    """What the logger needs that does not change during a run."""

    name: str
    particle_radius: np.ndarray
    """(N,) [m]"""
    particle_mass: np.ndarray
    """(N,) [kg]"""
    particle_inertia: np.ndarray
    """(N,) [kg m²]"""
    drum_radius: float
    """[m]"""
    drum_width: float
    """[m]"""
    angular_velocity: float
    """[rad/s], + counter-clockwise about +z"""
    gravity: tuple[float, float, float]
    """[m/s²]"""
    dem_dt: float
    """[s]: the DEM step (fixed for a run)."""
    liquid_slice: SliceGrid | None = None
    """The mid-plane grid of a liquid run; None for a dry run."""

    @property
    def mean_diameter(self) -> float:
        return 2.0 * float(np.mean(self.particle_radius))


def scene_from_simulation(sim) -> LoggedScene:
    """The LoggedScene of a warp_tumbler.simulation.Simulation (one host copy of the radii, at setup)."""
    cfg, model = sim.cfg, sim.model
    return LoggedScene(name=cfg.scene.name, particle_radius=model.particle_radius.numpy().astype(np.float64),
                       particle_mass=np.asarray(model.particle_mass_host, dtype=np.float64),
                       particle_inertia=np.asarray(model.particle_inertia_host, dtype=np.float64),
                       drum_radius=cfg.drum.radius, drum_width=cfg.drum.width,
                       angular_velocity=cfg.drum.angular_velocity, gravity=tuple(cfg.scene.gravity),
                       dem_dt=sim.plan.dt,
                       liquid_slice=(SliceGrid(origin=tuple(sim.stepper.midplane_origin()),
                                               spacing=float(sim.stepper.grid.spacing)) if cfg.is_liquid else None))


def layout_for(scene: LoggedScene):
    """The default blueprint for this scene (with the slice view only for a liquid run)."""
    return default_blueprint(liquid=scene.liquid_slice is not None, drum_radius=scene.drum_radius,
                             drum_width=scene.drum_width, dem_dt=scene.dem_dt)


# -- sinks -----------------------------------------------------------------------------------------


def viewer_listening(url: str, timeout: float = 1.0) -> bool:
    """Whether something accepts TCP connections at the host and port of a rerun URL."""
    parts = urlsplit(url)
    try:
        with socket.create_connection((parts.hostname or "127.0.0.1", parts.port or DEFAULT_PORT), timeout=timeout):
            return True
    except OSError:
        return False


def has_display() -> bool:
    """False on a Linux machine with no X or Wayland display (a spawned viewer would die at once)."""
    if not sys.platform.startswith("linux"):
        return True
    return any(os.environ.get(name) for name in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET"))


def viewer_executable() -> str | None:
    """The `rerun` viewer installed beside this Python (pip puts it there), if any."""
    candidate = Path(sys.executable).parent / ("rerun.exe" if sys.platform == "win32" else "rerun")
    return str(candidate) if candidate.exists() else None


def open_recording(target: RerunTarget, *, recording_name: str, blueprint=None):
    """A RecordingStream attached to the sink `target` names, with `blueprint` as the application's
    default layout; UserError if that sink cannot work."""
    rec = rr.RecordingStream(APPLICATION_ID)
    if target.mode == "save":
        rec.save(target.path, default_blueprint=blueprint)
    elif target.mode == "connect":
        url = target.url or DEFAULT_URL
        if not viewer_listening(url):
            raise UserError(f"--rerun connect: no Rerun viewer is listening at {url}; start one with `rerun` "
                            "(it listens on port 9876), or use --rerun spawn / --rerun save FILE.rrd")
        rec.connect_grpc(url, default_blueprint=blueprint)
    else:
        _spawn(rec, blueprint)
    rec.send_recording_name(recording_name)
    return rec


def _spawn(rec, blueprint) -> None:
    url = DEFAULT_URL
    if not viewer_listening(url):  # a viewer already there (or a tunnel to one) is used as it is
        if not has_display():
            raise UserError("--rerun spawn: this machine has no display (DISPLAY and WAYLAND_DISPLAY are unset); "
                            "use --rerun save FILE.rrd and open it with `rerun FILE.rrd` elsewhere, or run "
                            "`rerun` on your desktop and --rerun connect=rerun+http://HOST:9876/proxy")
        try:
            rr.spawn(port=DEFAULT_PORT, connect=False, executable_path=viewer_executable(), recording=rec)
        except RuntimeError as e:
            raise UserError(f"--rerun spawn: could not start the Rerun viewer ({str(e).splitlines()[0]})") from None
        deadline = wallclock.monotonic() + SPAWN_WAIT
        while not viewer_listening(url, timeout=0.2):
            if wallclock.monotonic() > deadline:
                raise UserError(f"--rerun spawn: the viewer did not open port {DEFAULT_PORT} within {SPAWN_WAIT:.0f} s "
                                "(see its messages above); try --rerun save FILE.rrd")
            wallclock.sleep(0.2)
    rec.connect_grpc(url, default_blueprint=blueprint)


# -- the logger ------------------------------------------------------------------------------------


class RunLogger:
    """Logs a run's snapshots into one RecordingStream (see the module docstring)."""

    def __init__(self, recording, scene: LoggedScene, *, log_every: int = 1, sphere_speed_max: float | None = None,
                 liquid_speed_max: float | None = None, send_layout: bool = True):
        if log_every < 1:
            raise ValueError(f"log_every = {log_every}: must be >= 1")
        self.rec = recording
        self.rec.set_log_time_enabled(False)  # simulated time is the only timeline that means anything here
        self.scene = scene
        self.log_every = log_every
        self.snapshots_seen = 0
        self.logged_count = 0
        self.log_seconds = 0.0
        """Wall time spent inside log_snapshot [s] (the logging cost, measured in place)."""
        self.sphere_scale = SpeedScale(sphere_speed_max)
        self.liquid_scale = SpeedScale(liquid_speed_max)
        self.bed = BedAngleMonitor(radius=scene.particle_radius, drum_radius=scene.drum_radius,
                                   drum_width=scene.drum_width, angular_velocity=scene.angular_velocity,
                                   gravity=scene.gravity)
        self._previous_clock: tuple[float, float] | None = None  # (sim time, wall time) of the last log
        self._midplane_shape: tuple[int, int] | None = None
        if send_layout:  # a recording opened by open_recording has it already
            self.rec.send_blueprint(layout_for(scene), make_active=False, make_default=True)
        self._log_static(liquid=scene.liquid_slice is not None)

    @classmethod
    def open(cls, target: RerunTarget, scene: LoggedScene, **options) -> "RunLogger":
        """A logger on a new recording sent to `target` (see warp_tumbler.viz.target)."""
        recording = open_recording(target, recording_name=scene.name, blueprint=layout_for(scene))
        return cls(recording, scene, send_layout=False, **options)

    # -- per snapshot ------------------------------------------------------------------------------

    def on_snapshot(self, snapshot: dict) -> None:
        """The run loop's callback: logs the 1st, (k+1)-th, (2k+1)-th, ... snapshot."""
        due = self.snapshots_seen % self.log_every == 0
        self.snapshots_seen += 1
        if due:
            self.log_snapshot(snapshot)

    def log_snapshot(self, snapshot: dict) -> None:
        """Log one snapshot dict (Simulation.snapshot() keys; see docs/VIEWER.md for the optional ones)."""
        start = wallclock.perf_counter()
        t = float(snapshot["time"])
        self.rec.set_time(TIMELINE, duration=t)
        self._log_spheres(np.asarray(snapshot["position"]), np.asarray(snapshot["velocity"]))
        if snapshot.get("drum_angle") is not None:
            self._log_drum_mark(float(snapshot["drum_angle"]))
        self._log_monitors(snapshot)
        if snapshot.get("liquid_velocity_midplane") is not None:
            self.log_liquid_midplane(snapshot["liquid_velocity_midplane"], time=t)
        self.logged_count += 1
        self.log_seconds += wallclock.perf_counter() - start

    def log_liquid_midplane(self, velocity: np.ndarray, *, time: float) -> None:
        """Log the mid-plane liquid velocity (ny, nx, 3) [m/s] at simulated time `time` [s]."""
        grid = self.scene.liquid_slice
        if grid is None:
            raise ValueError("a liquid mid-plane needs LoggedScene.liquid_slice (where the slice lies)")
        velocity = np.asarray(velocity, dtype=np.float64)
        if velocity.ndim != 3 or velocity.shape[2] != 3:
            raise ValueError(f"liquid mid-plane velocity of shape {velocity.shape}: want (ny, nx, 3)")
        self.rec.set_time(TIMELINE, duration=float(time))
        ny, nx = velocity.shape[:2]
        if self._midplane_shape != (ny, nx):
            self._midplane_shape = (ny, nx)
            self._log_midplane_static(ny, nx, grid)
        speed = np.linalg.norm(velocity, axis=2)
        if self.liquid_scale.update(speed):
            self._log_liquid_scale_labels(ny, nx)
        # image row 0 is drawn at the top: flip so that +y points up
        self.rec.log(paths.LIQUID_SPEED, rr.Image(speed_colors(speed, self.liquid_scale.value)[::-1]))
        self.rec.log(paths.LIQUID_ARROWS, rr.Arrows2D(**self._arrows(velocity)))

    def close(self) -> None:
        """Hand what is queued to the sink and detach; a viewer that went away is a warning, not an error."""
        try:
            self.rec.flush(timeout_sec=FLUSH_TIMEOUT)
        except RuntimeError as e:
            print(f"warp-tumbler: warning: the Rerun stream did not reach its viewer ({e})", file=sys.stderr)
        self.rec.disconnect()

    # -- pieces ------------------------------------------------------------------------------------

    def _log_static(self, *, liquid: bool) -> None:
        s = self.scene
        self.rec.log(paths.WORLD, rr.ViewCoordinates.RIGHT_HAND_Y_UP, static=True)  # scenes have gravity along -y
        ring = _circle(s.drum_radius)
        outline = [np.column_stack([ring, np.full(len(ring), z)]) for z in (0.0, s.drum_width)]
        outline.append(np.array([[0.0, 0.0, 0.0], [0.0, 0.0, s.drum_width]]))
        self.rec.log(paths.DRUM_OUTLINE, rr.LineStrips3D(outline, radii=s.drum_radius / 300.0, colors=OUTLINE_COLOR),
                     static=True)
        self._log_sphere_scale_bar()
        series = {paths.BED_ANGLE: "bed angle [°]", paths.CONTACTS: "contacts", paths.MAX_OVERLAP: "max overlap [% d]",
                  paths.STEP_SIZE: "dt [s]", paths.SIM_RATE: "sim s / wall s",
                  f"{paths.KINETIC_ENERGY}/translational": "translational [J]",
                  f"{paths.KINETIC_ENERGY}/rotational": "rotational [J]",
                  f"{paths.KINETIC_ENERGY}/total": "total [J]"}
        if liquid:
            series.update({paths.PRESSURE_ITERATIONS: "iterations", paths.PRESSURE_RESIDUAL: "residual"})
        for path, name in series.items():
            self.rec.log(path, rr.SeriesLines(names=name), static=True)

    def _log_spheres(self, position: np.ndarray, velocity: np.ndarray) -> None:
        speed = np.linalg.norm(velocity.astype(np.float64), axis=1)
        # labels are temporal (logged at a time), so they can follow the scale as it widens
        if self.sphere_scale.update(speed) or self.logged_count == 0:
            self._log_sphere_scale_labels()
        self.rec.log(paths.SPHERES, rr.Points3D(position.astype(np.float32),
                                                radii=self.scene.particle_radius.astype(np.float32),
                                                colors=speed_colors(speed, self.sphere_scale.value)))

    def _log_drum_mark(self, angle: float) -> None:
        r, w = self.scene.drum_radius, self.scene.drum_width
        rim = (r * math.cos(angle), r * math.sin(angle))
        strip = [[0.0, 0.0, 0.0], [*rim, 0.0], [*rim, w], [0.0, 0.0, w]]
        self.rec.log(paths.DRUM_MARK, rr.LineStrips3D([strip], radii=r / 150.0, colors=MARK_COLOR))

    def _log_monitors(self, snapshot: dict) -> None:
        s, rec = self.scene, self.rec
        angle = self.bed.bed_angle(snapshot["position"])
        if math.isfinite(angle):
            rec.log(paths.BED_ANGLE, rr.Scalars(math.degrees(angle)))
        if snapshot.get("angular_velocity") is not None:
            energy = kinetic_energy(snapshot["velocity"], snapshot["angular_velocity"], mass=s.particle_mass,
                                    inertia=s.particle_inertia)
            rec.log(f"{paths.KINETIC_ENERGY}/translational", rr.Scalars(energy.translational))
            rec.log(f"{paths.KINETIC_ENERGY}/rotational", rr.Scalars(energy.rotational))
            rec.log(f"{paths.KINETIC_ENERGY}/total", rr.Scalars(energy.total))
        optional = {paths.CONTACTS: "contact_count", paths.PRESSURE_ITERATIONS: "pressure_iterations",
                    paths.PRESSURE_RESIDUAL: "pressure_residual"}
        for path, key in optional.items():
            if snapshot.get(key) is not None:
                rec.log(path, rr.Scalars(float(snapshot[key])))
        if snapshot.get("max_overlap") is not None:
            rec.log(paths.MAX_OVERLAP, rr.Scalars(100.0 * float(snapshot["max_overlap"]) / s.mean_diameter))
        rec.log(paths.STEP_SIZE, rr.Scalars(snapshot.get("dt", s.dem_dt)))
        if snapshot.get("wall_time") is not None:
            clock = (float(snapshot["time"]), float(snapshot["wall_time"]))
            if self._previous_clock is not None and clock[1] > self._previous_clock[1]:
                rec.log(paths.SIM_RATE, rr.Scalars((clock[0] - self._previous_clock[0]) /
                                                   (clock[1] - self._previous_clock[1])))
            self._previous_clock = clock

    def _log_sphere_scale_bar(self) -> None:
        """A vertical colour bar beside the drum, from 0 (bottom) to the scale's top."""
        r = self.scene.drum_radius
        x, edges = 1.25 * r, np.linspace(-r, r, SCALE_SEGMENTS + 1)
        strips = [[[x, edges[k], 0.0], [x, edges[k + 1], 0.0]] for k in range(SCALE_SEGMENTS)]
        colors = viridis((np.arange(SCALE_SEGMENTS) + 0.5) / SCALE_SEGMENTS)
        self.rec.log(paths.SPHERE_SCALE_BAR, rr.LineStrips3D(strips, radii=r / 40.0, colors=colors), static=True)

    def _log_sphere_scale_labels(self) -> None:
        r = self.scene.drum_radius
        top = self.sphere_scale.value
        self.rec.log(paths.SPHERE_SCALE_LABELS, rr.Points3D(
            [[1.4 * r, -r, 0.0], [1.4 * r, r, 0.0]], radii=r / 100.0, colors=OUTLINE_COLOR, show_labels=True,
            labels=["0 m/s", f"{top:.3g} m/s  sphere speed{'' if self.sphere_scale.fixed else ' (auto)'}"]))

    def _log_midplane_static(self, ny: int, nx: int, grid: SliceGrid) -> None:
        """The drum wall in pixel space and the colour bar right of the slice (one bar pixel per row)."""
        h = grid.spacing
        centre = np.array([(0.0 - grid.origin[0]) / h + 0.5, ny - 0.5 - (0.0 - grid.origin[1]) / h])
        ring = _circle(self.scene.drum_radius / h) * np.array([1.0, -1.0]) + centre
        self.rec.log(paths.MIDPLANE_DRUM, rr.LineStrips2D([ring], radii=0.15, colors=OUTLINE_COLOR), static=True)
        bar_width = max(2, nx // 20)
        bar = np.repeat(viridis(np.linspace(1.0, 0.0, ny))[:, None, :], bar_width, axis=1)
        self.rec.log(paths.LIQUID_SCALE_BAR, rr.Image(bar), rr.Transform3D(translation=[nx + bar_width, 0.0, 0.0]),
                     static=True)
        self._log_liquid_scale_labels(ny, nx)

    def _log_liquid_scale_labels(self, ny: int, nx: int) -> None:
        bar_width = max(2, nx // 20)
        x = nx + 2.5 * bar_width
        top = self.liquid_scale.value
        self.rec.log(paths.LIQUID_SCALE_LABELS, rr.Points2D(
            [[x, 0.5], [x, ny - 0.5]], radii=0.1, colors=OUTLINE_COLOR, show_labels=True,
            labels=[f"{top:.3g} m/s  |u|{'' if self.liquid_scale.fixed else ' (auto)'}", "0 m/s"]))

    def _arrows(self, velocity: np.ndarray) -> dict:
        """In-plane arrows on every stride-th cell; an arrow of the scale's top speed spans 0.9 stride."""
        ny, nx = velocity.shape[:2]
        stride = max(1, math.ceil(max(nx, ny) / ARROWS_ACROSS))
        j, i = np.meshgrid(np.arange(stride // 2, ny, stride), np.arange(stride // 2, nx, stride), indexing="ij")
        j, i = j.ravel(), i.ravel()
        origins = np.column_stack([i + 0.5, ny - 0.5 - j])
        pixels_per_speed = 0.9 * stride / self.liquid_scale.value
        vectors = np.column_stack([velocity[j, i, 0], -velocity[j, i, 1]]) * pixels_per_speed  # image y is down
        return dict(origins=origins.astype(np.float32), vectors=vectors.astype(np.float32),
                    radii=0.06 * stride, colors=ARROW_COLOR)


def _circle(radius: float) -> np.ndarray:
    """(CIRCLE_SEGMENTS + 1, 2) points of a closed circle about the origin."""
    phi = np.linspace(0.0, 2.0 * np.pi, CIRCLE_SEGMENTS + 1)
    return radius * np.column_stack([np.cos(phi), np.sin(phi)])
