"""A whole run: fill, settle at rest, spin up, record snapshots and checkpoints.

The step loop launches captured blocks only; the host looks at the device (flags, snapshot
arrays) once per snapshot slot and once per settle check, never per substep. A slot's read-out is
enqueued on the device's stream into host buffers (SlotReadout), so on CUDA the next slot can run
while the host waits for it, checks it and writes it. A flag that tripped is located (which
sphere, which cell) by a host search after the fact.

Guards (docs/FORMAT.md, "Robustness"):
- before the run: the DEM step is derived from the contact time ([contact] steps_per_contact_time
  >= 20); a fluid step above the explicit limits known in advance (viscous; CFL and central
  advection at the drum's rigid rotation) is refused, or lowered with [liquid] adapt_time_step;
- during the run, on the device: non-finite sphere state, runaway sphere speed, neighbour-list
  overflow and overrun, and every fluid step's CFL, viscous and central-advection limits and
  NaN/Inf in the liquid. A trip stops the run; the last checkpoint, written at a slot whose flags
  were clear, is kept.
"""

from __future__ import annotations

import json
import time as wallclock
from dataclasses import dataclass

import numpy as np
import warp as wp

from warp_tumbler.callbacks import Slot
from warp_tumbler.config import Config, ConfigError, config_to_dict
from warp_tumbler.errors import SimulationError, format_point
from warp_tumbler.fill import lattice_fill, start_from_file
from warp_tumbler.dem_model import make_state
from warp_tumbler.plan import RUNAWAY_SPEED_FACTOR, drum_angle, plan_run, runaway_speed_limit
from warp_tumbler.readout import SlotReadout
from warp_tumbler.scene import build_scene
from warp_tumbler.stepper import DEMStepper

# a start read from a file ([fill] from_file) may overlap a partner or a wall by at most this share
# of d: a settled bed of these contact laws overlaps by ~1% d, and d/10 is the impact overlap the
# runaway speed treats as unresolved (RUNAWAY_IMPACT_OVERLAP), so a deeper start is a file error
FILE_START_OVERLAP = 0.1


class _IntervalRejected(Exception):
    """A snapshot interval's check found its fluid step above a limit (live step control): it is
    redone from its start. error: what stops the run if it cannot be; peak_rate: the interval's
    largest 1/limit [1/s]."""

    def __init__(self, error: "SimulationError", peak_rate: float):
        super().__init__(str(error))
        self.error, self.peak_rate = error, peak_rate


def _rms(velocity: np.ndarray) -> float:
    v = velocity.astype(np.float64)
    return float(np.sqrt(np.mean(np.sum(v * v, axis=1))))


def scene_lattice_fill(cfg: Config) -> np.ndarray:
    """The jittered lattice fill of a scene (or member) [m], (N, 3)."""
    return lattice_fill(count=cfg.particles.count, diameter=cfg.particles.diameter, drum_radius=cfg.drum.radius,
                        drum_width=cfg.drum.width, lattice_spacing=cfg.fill.lattice_spacing, jitter=cfg.fill.jitter,
                        seed=cfg.fill.seed, gravity=cfg.scene.gravity)


def check_initial_state(cfg: Config, position: np.ndarray, velocity: np.ndarray | None, *,
                        label: str = "initial positions") -> np.ndarray:
    """Refuse given sphere centres [m] (N, 3) that are not finite or lie outside the drum, and
    velocities [m/s] that are not finite; returns the positions as float64. label: what the errors
    name as the source of the positions."""
    n = cfg.particles.count
    position = np.asarray(position, dtype=np.float64)
    if position.shape != (n, 3) or not np.isfinite(position).all():
        raise ConfigError(f"{label}: need {n} finite centres, shape ({n}, 3); got shape {position.shape}")
    if velocity is not None:
        velocity = np.asarray(velocity, dtype=np.float64)
        if velocity.shape != (n, 3) or not np.isfinite(velocity).all():
            raise ConfigError(f"initial velocities: need {n} finite vectors, shape ({n}, 3); got shape "
                              f"{velocity.shape}")
    drum = cfg.drum
    x, y, z = position.T
    outside = (np.hypot(x, y) > drum.radius) | (z < 0.0) | (z > drum.width)
    if outside.any():
        i = int(np.flatnonzero(outside)[0])
        raise ConfigError(f"{label}: sphere {i} at {format_point(position[i])} m has its centre outside the drum "
                          f"(radius {drum.radius!r} m, 0 <= z <= {drum.width!r} m)")
    return position



@dataclass(kw_only=True)
class FillInfo:
    settled: bool
    settle_time: float  # simulated time spent settling [s]
    rms_speed: float  # rms sphere speed when settling stopped [m/s]
    seed: int


class Simulation:
    """One scene on one device: DemModel, DemState and stepper, plus fill, flag checks, checkpoints and
    the recording loop; with `ensemble` (ensemble.build_ensemble, dry scenes), its M drums at once.

    An ensemble's members settle each as it would alone (a settled member is held still while the
    others settle, so each starts t = 0 from its own settled bed), share the clock and the plan, and
    a member whose flags trip is stopped, reported (member_stop_listeners) and held, while the
    others run on; the run stops only when every member has.

    `position` / `velocity` (N, 3) replace the lattice fill and the rest it starts from; centres
    outside the drum and spheres overlapping by more than their smaller radius are refused. Without
    them, [fill] from_file gives the start (overlaps above FILE_START_OVERLAP d refused), else the
    lattice fill. `start_record`: what /scene records of where the start came from."""

    def __init__(self, cfg: Config, *, device: str, duration: float | None = None, use_graph: bool = True,
                 position: np.ndarray | None = None, velocity: np.ndarray | None = None, ensemble=None):
        self.cfg = cfg
        self.device = device
        self.ensemble = ensemble
        member_configs = ensemble.configs if ensemble is not None else None
        self.member_configs = member_configs or [cfg]
        self.plan = plan_run(cfg, duration, members=member_configs)
        self.scene = build_scene(cfg, device=device, dt=self.plan.dt, members=member_configs)
        self.model = self.scene.model
        if ensemble is not None and position is not None:
            raise ValueError("an ensemble fills each member on the lattice with its own seed")
        given = position is not None
        overlap_limit, label = None, "initial positions"
        self.start_record = {"start_from": "arrays" if given else "lattice"}
        if not given and cfg.fill.from_file is not None:
            start = start_from_file(path=cfg.fill.from_file, snapshot=cfg.fill.from_snapshot,
                                    count=cfg.particles.count)
            position, velocity, self.start_record = start.position, start.velocity, start.record
            overlap_limit, label, given = FILE_START_OVERLAP, f"[fill] from_file = {cfg.fill.from_file!r}", True
        if given:
            position = check_initial_state(cfg, position, velocity, label=label)
        else:
            position = np.concatenate([scene_lattice_fill(member) for member in self.member_configs])
        self.state = make_state(self.model, position, velocity, control=self.scene.controls)
        if cfg.is_liquid:
            from warp_tumbler.liquid import LiquidStepper

            self.stepper = LiquidStepper(self.scene.liquid, self.model, self.state, fluid_dt=self.plan.fluid_dt,
                                         substeps_per_fluid_step=self.plan.substeps_per_fluid_step,
                                         use_graph=use_graph)
            # the fill settles with the DEM alone under buoyancy-reduced gravity: the liquid at rest
            # would add only drag, which changes how fast the bed settles, not where
            self.settle_stepper = DEMStepper(self.model, self.state, substeps=self.plan.substeps_per_block,
                                             use_graph=use_graph, gravity=self.scene.liquid.buoyant_gravity)
            dem_steppers = (self.stepper.dem, self.settle_stepper)
        else:
            self.stepper = DEMStepper(self.model, self.state, substeps=self.plan.substeps_per_block,
                                      use_graph=use_graph)
            self.settle_stepper = self.stepper
            dem_steppers = (self.stepper,)
        initial_overlap = self._deepest_initial_overlap(share_of_diameter=overlap_limit, label=label) if given else 0.0
        initial_speed = float(np.linalg.norm(velocity, axis=1).max(initial=0.0)) if velocity is not None else 0.0
        self.speed_limits = np.array([runaway_speed_limit(member, initial_speed=initial_speed,
                                                          initial_overlap=initial_overlap)
                                      for member in self.member_configs])
        self.speed_limit = float(self.speed_limits[0])  # one drum's
        for stepper in dem_steppers:
            stepper.speed_limit = self.speed_limits
        self._dem_steppers = dem_steppers
        self.step_control = None
        if self.plan.live:
            from warp_tumbler.step_control import LiveStepControl

            self.step_control = LiveStepControl.for_plan(self.plan, safety=cfg.liquid.step_safety)
        self._interval_starts = {}  # live: point parity -> the device copy a rejected interval is redone from
        self.fill_info: FillInfo | None = None
        self.member_fill: list[FillInfo] = []  # each member's, after settle
        self.member_stops: dict[int, tuple[str, float]] = {}  # stopped member -> (why, simulated time [s])
        self.member_stop_listeners = []  # called as listener(member, why, time) when a member is stopped
        self.substeps_done = 0
        self.snapshot_index = 0  # the slot the state is at: time = snapshot_index * snapshot_interval
        self._slot_done = False  # whether that slot's snapshot and checkpoint are done (a restored one)
        self.wall_time_offset = 0.0  # wall seconds of the run before this process (a resumed run)
        self.readout = SlotReadout(self)  # after the steppers: it holds their read-out arrays

    def _deepest_initial_overlap(self, *, share_of_diameter: float | None = None,
                                 label: str = "initial positions") -> float:
        """Deepest sphere-sphere or sphere-wall overlap of the initial positions [m] (host, from the
        neighbour list just built); refuses a pair overlapping by more than its smaller radius, which
        no soft contact resolves (the spheres would be shot apart), or, with share_of_diameter, a
        pair or a wall overlapping by more than that share of d."""
        x = self.state.position.numpy()
        r = self.model.particle_radius.numpy().astype(np.float64)
        partner, count = self.state.neighbour_partner.numpy(), self.state.neighbour_count.numpy()
        listed = np.arange(partner.shape[0])[:, None] < count[None, :]
        i = np.broadcast_to(np.arange(partner.shape[1]), partner.shape)[listed]
        j = partner[listed]
        overlap = r[i] + r[j] - np.linalg.norm(x[j] - x[i], axis=1)
        if share_of_diameter is None:
            limit, what = np.minimum(r[i], r[j]), "a radius"
        else:
            limit, what = share_of_diameter * (r[i] + r[j]), f"{share_of_diameter:g} d"
        too_deep = overlap > limit
        if too_deep.any():
            k = int(np.flatnonzero(too_deep)[0])
            raise ConfigError(f"{label}: spheres {i[k]} and {j[k]} overlap by {overlap[k]:.3g} m, more than "
                              f"{what} ({limit[k]:.3g} m); separate them")
        drum = self.cfg.drum
        wall = np.stack([np.hypot(x[:, 0], x[:, 1]) + r - drum.radius, r - x[:, 2], x[:, 2] + r - drum.width])
        if share_of_diameter is not None and wall.size:
            deepest = wall.max(axis=0)
            k = int(np.argmax(deepest))
            if deepest[k] > share_of_diameter * 2.0 * r[k]:
                raise ConfigError(f"{label}: sphere {k} at {format_point(x[k])} m overlaps the drum's wall by "
                                  f"{deepest[k]:.3g} m, more than {share_of_diameter:g} d "
                                  f"({share_of_diameter * 2.0 * r[k]:.3g} m)")
        return float(max(overlap.max(initial=0.0), wall.max(initial=0.0)))

    # -- phases ---------------------------------------------------------------------------------

    @property
    def member_count(self) -> int:
        return self.model.member_count

    def member_spheres(self, member: int) -> slice:
        start = self.model.member_start
        return slice(int(start[member]), int(start[member + 1]))

    def _set_drives(self, drives):
        """Each member's (target angular velocity [rad/s], spin-up time [s])."""
        self.state.drum_drive.assign(np.array(drives, dtype=np.float32).reshape(self.member_count, 2))

    def _hold_members(self, held: np.ndarray):
        """Run (False) or hold still (True) each member; a stopped member stays held."""
        held = np.asarray(held, dtype=bool).copy()
        held[list(self.member_stops)] = True
        self.state.member_active.assign((~held).astype(np.int32))

    def member_rms_speeds(self) -> np.ndarray:
        """Each member's rms sphere speed [m/s] (host copy)."""
        v = self.state.velocity.numpy()
        return np.array([_rms(v[self.member_spheres(m)]) for m in range(self.member_count)])

    def settle(self, progress=None) -> FillInfo:
        """Let the fill fall and come to rest with the drum still; then t = 0 and the drum may turn.
        An ensemble's member is held from the check at which it settled (alone, its run would end
        there), so every member starts from the bed it would have alone."""
        f, count = self.cfg.fill, self.member_count
        self._set_drives([(0.0, 0.0)] * count)
        blocks_per_check = max(1, round(f.settle_check_interval / self.plan.block_time))
        settled = np.full(count, not f.settle or self.model.particle_count == 0)
        settle_time = np.zeros(count)
        elapsed = 0.0
        rms = self.member_rms_speeds() if self.model.particle_count else np.zeros(count)
        if progress is not None and not settled.all():
            progress.settling(elapsed, float(rms.max()), f.settle_rms_speed, f.settle_time_max)
        while not settled.all() and elapsed < f.settle_time_max:
            self.settle_stepper.advance(blocks_per_check)
            elapsed += blocks_per_check * self.plan.block_time
            self.substeps_done += blocks_per_check * self.plan.substeps_per_block
            now = self.member_rms_speeds()
            rms = np.where(settled, rms, now)  # a held member keeps the speed it settled at
            self.check_flags(during="settling")
            done = (rms < f.settle_rms_speed) | np.isin(np.arange(count), list(self.member_stops))
            settle_time[done & ~settled] = elapsed
            settled |= done
            if count > 1 and not settled.all():
                self._hold_members(settled)
            if progress is not None:
                progress.settling(elapsed, float(rms[~settled].max(initial=rms.min())), f.settle_rms_speed,
                                  f.settle_time_max)
        settle_time[~settled] = elapsed
        self.state.step_counter.zero_()
        self.stepper.take_max_overlap()
        self._set_drives([(c.drum_angular_velocity, c.spin_up_time) for c in self.scene.controls])
        if count > 1:
            self._hold_members(np.zeros(count, dtype=bool))
        self.stepper.start_run()
        stopped = np.isin(np.arange(count), list(self.member_stops))
        settled &= ~stopped
        self.member_fill = [FillInfo(settled=bool(settled[m]), settle_time=float(settle_time[m]),
                                     rms_speed=float(rms[m]), seed=c.fill.seed)
                            for m, c in enumerate(self.member_configs)]
        self.fill_info = (self.member_fill[0] if count == 1 else
                          FillInfo(settled=bool(settled[~stopped].all()), settle_time=elapsed,
                                   rms_speed=float(rms[~stopped].max(initial=0.0)), seed=f.seed))
        return self.fill_info

    # -- flags ------------------------------------------------------------------------------------

    def check_flags(self, during: str, readout: dict | None = None):
        """Raise SimulationError naming what tripped and where, if a device flag is up; in an
        ensemble, stop the members whose flags are up (SimulationError once every member has).

        readout: a slot's SlotReadout.wait(), whose flags and sphere state are checked (the spheres
        are named from it); None reads the device now. The liquid's trips are located on the
        device as it is now, which in an asynchronous run is a slot later (the record is sticky)."""
        if readout is None:
            readout = self.readout.read(recorded=False)
        if self.ensemble is None:
            why = self._dem_trip(readout, 0, during, nonfinite=self.stepper.nonfinite_locations(readout))
            if why is not None:
                raise SimulationError(why)
            self.stepper.check_limits(readout, during)
            return
        for m, member in enumerate(self.ensemble.members):
            if m in self.member_stops:
                continue
            why = self._dem_trip(readout, m, during)
            if why is not None:
                self._stop_member(m, f"{self.ensemble.describe(member)}: {why}", self.readout_time(readout))
        if len(self.member_stops) == self.member_count:
            first = self.member_stops[min(self.member_stops)][0]
            raise SimulationError(f"every member of the ensemble has stopped; the first, {first}")

    def _stop_member(self, member: int, why: str, time: float):
        self.member_stops[member] = (why, time)
        self.state.member_active[member:member + 1].fill_(0)  # in stream order: held from the next launch on
        for listener in self.member_stop_listeners:
            listener(member, why, time)

    def _dem_trip(self, readout: dict, member: int, during: str, nonfinite: list | None = None) -> str | None:
        """What member's device flags (and `nonfinite`, the scene's own non-finite findings) say
        went wrong, naming its spheres by their index in the member; None if nothing did."""
        spheres = self.member_spheres(member)
        status = DEMStepper.status_from_flags(readout["status_flags"][member])
        position, velocity = readout["position"][spheres], readout["velocity"][spheres]
        nonfinite = list(nonfinite or [])
        if status["nonfinite"]:
            nonfinite.append(self._locate_nonfinite_sphere(readout, spheres))
        if nonfinite:
            return (f"non-finite values while {during}: {'; '.join(nonfinite)}. The step is unstable: "
                    "raise [contact] steps_per_contact_time or lower the stiffness" + self.stepper.unstable_step_advice)
        if status["runaway"]:
            # the running stepper's peaks as read with the flags; another's (settling) do not change
            peaks = [readout["peak_speed"]] + [s.peak_speed.numpy() for s in self._dem_steppers
                                               if s is not self.readout.dem]
            peak = np.max(peaks, axis=0)[spheres]
            i = int(np.argmax(peak))
            now = float(np.linalg.norm(velocity[i]))
            return (f"runaway: sphere {i} reached {peak[i]:.3g} m/s while {during}, above the speed limit "
                    f"{self.speed_limits[member]:.3g} m/s ([run] speed_limit; the default is {RUNAWAY_SPEED_FACTOR:g} "
                    f"times the fastest the scene can move a sphere); it is now at {format_point(position[i])} m, "
                    f"moving at {now:.3g} m/s. The step is unstable or a force is wrong")
        if status["neighbour_overflow"]:
            return (f"a sphere had more than [neighbours] max_per_particle = {self.model.max_neighbours} partners "
                    f"within the skin while {during}; raise it")
        if status["skin_overrun"]:
            return (f"a sphere moved more than skin/2 = {self.model.overrun_distance:.3g} m between "
                    f"neighbour-list checks while {during}; lower [neighbours] check_interval or raise [neighbours] skin")
        outside = self._outside_drum(position)
        if outside.size:
            i = int(outside[0])
            return (f"{outside.size} sphere(s) left the drum while {during}, the first sphere {i} at "
                    f"{format_point(position[i])} m")
        return None

    def _locate_nonfinite_sphere(self, readout: dict, spheres: slice = slice(None)) -> str:
        arrays = {name: readout[name][spheres] for name in ("position", "velocity", "angular_velocity")}
        bad = {name: ~np.isfinite(a).all(axis=1) for name, a in arrays.items()}
        spheres = np.flatnonzero(np.logical_or.reduce(list(bad.values())))
        if spheres.size == 0:  # flagged in the other ping-pong half only
            return "a sphere's state (found by the step, not in the current buffers)"
        i = int(spheres[0])
        fields = ", ".join(f"{name} {format_point(arrays[name][i])}" for name in arrays if bad[name][i])
        return f"{spheres.size} sphere(s), the first sphere {i}: {fields}"

    def _outside_drum(self, x: np.ndarray) -> np.ndarray:
        """Indices of spheres whose centre is outside the drum (they can only get there through a wall),
        of the positions x [m] (N, 3), a host copy."""
        drum = self.cfg.drum
        return np.flatnonzero((np.hypot(x[:, 0], x[:, 1]) > drum.radius) | (x[:, 2] < 0.0) | (x[:, 2] > drum.width))

    # -- snapshots and checkpoints -------------------------------------------------------------------

    def snapshot(self) -> dict:
        """The current state as host arrays, with its time and monitors (resets the overlap record)."""
        return self.snapshot_from(self.readout.read(recorded=True))

    def readout_time(self, readout: dict) -> float:
        """The time of a slot's read-out [s] (stepper.time() when it was taken)."""
        return float(readout["step_counter"][0]) * self.readout.dem.model.dt

    def snapshot_from(self, readout: dict) -> dict:
        """The snapshot dict (snapshot_fields, less wall_time) of a recorded slot's read-out."""
        t = self.readout_time(readout)
        angles = np.array([drum_angle(t, c.drum_angular_velocity, c.spin_up_time) for c in self.scene.controls])
        overlap = readout["max_overlap"]
        if self.ensemble is None:
            per_member = {"drum_angle": float(angles[0]), "contact_count": int(readout["contact_total"][0]),
                          "max_overlap": float(overlap.max(initial=0.0))}
        else:
            per_member = {"drum_angle": angles, "contact_count": readout["contact_total"].copy(),
                          "max_overlap": np.array([overlap[self.member_spheres(m)].max(initial=0.0)
                                                   for m in range(self.member_count)])}
        snapshot = {
            "time": t,
            "position": readout["position"],
            "velocity": readout["velocity"],
            "angular_velocity": readout["angular_velocity"],
            **per_member,
            **self.stepper.snapshot_values(readout),
        }
        if self.step_control is not None:
            point = int(readout["step_counter"][0]) // self.plan.substeps_per_snapshot
            snapshot.update(fluid_time_step=self.step_control.fluid_time_step(point),
                            fluid_step_rejections=self.step_control.rejections)
        return snapshot

    def checkpoint_arrays(self) -> dict:
        """name -> device array of everything a later step reads (DEM state and, in liquid, the
        liquid's): the full-state checkpoint (docs/FORMAT.md /checkpoint). With it a resumed run
        repeats the uninterrupted one bit for bit on the same device."""
        arrays = self.stepper.checkpoint_arrays()
        if self.step_control is not None:
            arrays["step_control/record"] = self.step_control.record
        return arrays

    def checkpoint_fields(self) -> dict:
        """name -> (shape, dtype) of the checkpoint arrays as stored."""
        fields = {}
        for name, array in self.checkpoint_arrays().items():
            host = array.numpy()
            fields[name] = (host.shape, host.dtype)
        return fields

    def checkpoint_values(self) -> dict:
        return {name: array.numpy().copy() for name, array in self.checkpoint_arrays().items()}

    def progress_record(self, wall_time: float) -> dict:
        """Where the run stands, stored beside a checkpoint (output.CHECKPOINT_PROGRESS, less the
        writer's snapshot_count)."""
        return {"time": self.stepper.time(), "snapshot_index": self.snapshot_index, "substeps": self.substeps_done,
                "wall_time": wall_time, "fill_seed": self.cfg.fill.seed}

    def restore(self, values: dict, progress: dict, fill_info: FillInfo, *, retimed: bool = False):
        """Put a checkpoint (checkpoint_values' names, a progress record) back; `run` then goes on
        from the slot after it.

        retimed: the checkpoint was written under another fluid step (`simulate --resume
        --fluid-time-step`). The drum's clock (DEM substeps since t = 0) is recounted in this plan's
        substeps, exact since a checkpoint sits on snapshot slot k, t = k snapshot_interval; an AB2
        history is dropped (its tendency belongs to the old step), so the first step is forward
        Euler. Everything else a step reads is a state, not a rate, and carries over."""
        for name, array in self.checkpoint_arrays().items():
            if array.size:
                array.assign(np.asarray(values[name]).reshape(array.numpy().shape))
        self.substeps_done = int(progress["substeps"])
        self.snapshot_index = int(progress["snapshot_index"])
        if retimed:
            per_slot = self.plan.substeps_per_block * self.plan.blocks_per_snapshot
            self.state.step_counter.assign(np.array([self.snapshot_index * per_slot], dtype=np.int64))
        self.stepper.restored(retimed=retimed)
        self._slot_done = True
        if self.step_control is not None:
            self.step_control.load(self.step_control.record.numpy())
        self.wall_time_offset = float(progress["wall_time"])
        self.fill_info = fill_info

    def snapshot_fields(self) -> dict:
        """name -> (per-snapshot shape, dtype[, attrs]) of the growing datasets (output.snapshot_fields)."""
        from warp_tumbler.output import snapshot_fields

        return snapshot_fields(self.model.particle_count, liquid_midplane=self.stepper.midplane_geometry(),
                               live_step=self.step_control is not None,
                               member_count=self.member_count if self.ensemble is not None else None,
                               implicit_viscosity=self.stepper.implicit_viscosity)

    def is_checkpoint_slot(self, k: int) -> bool:
        return k == self.plan.last_snapshot or (k > 0 and k % self.plan.checkpoint_every == 0)

    def run(self, on_snapshot=None, progress=None, on_checkpoint=None, overlap_writes: bool = False,
            async_readout: bool = True, callbacks=()):
        """Advance slot by slot to the last planned snapshot, from t = 0 after `settle` or from a
        restored checkpoint: at each slot read it out, check its flags, then call the callbacks
        due there (callbacks.py), then launch the next interval.

        on_snapshot / on_checkpoint / progress: shorthands for OnSnapshot (reading the device at
        its slot unless overlap_writes), Checkpointer and ProgressReport, appended to `callbacks`
        in that order. A slot where no callback reads the device is not waited for: its next
        interval is launched before the slot's callbacks run, so on CUDA the device does not idle
        while the host writes. With async_readout the launch comes even before the host waits for
        the slot's read-out (SlotReadout: flags, sphere state, monitors), so the device also runs
        while the copies land; a tripped slot is still never handed over (its flags travel with
        its copies and are checked first), and the device has then run one slot further, which the
        error's location search of the liquid sees. Checkpoint slots (which read the full state)
        and the last slot are waited for. async_readout=False is `warp-tumbler simulate
        --readout sync`."""
        from warp_tumbler.callbacks import Checkpointer, OnSnapshot, ProgressReport

        callbacks = list(callbacks)
        if on_snapshot is not None:
            callbacks.append(OnSnapshot(on_snapshot, reads_device=not overlap_writes))
        if on_checkpoint is not None:
            callbacks.append(Checkpointer(on_checkpoint))
        if progress is not None:
            callbacks.append(ProgressReport(progress))
        start = wallclock.perf_counter()
        while True:
            k = self.snapshot_index
            slot = self._slot(k, callbacks)
            if self._slot_done:  # a restored or redone slot: read and handed over already
                due = [c for c in callbacks if c.schedule == "every"]
                launched = False
            else:
                due = [c for c in callbacks if c.due(slot)]
                launched = not slot.last and not any(c.reads_device for c in due)
                self.readout.enqueue(recorded=slot.recorded)
                if launched and async_readout:
                    self._launch_interval(k)  # the device runs the next interval while the host reads this slot
                try:
                    slot = self._read_slot(slot, start)
                except _IntervalRejected as rejected:
                    self._redo_interval(k, rejected)
                    continue
                if launched and not async_readout:
                    self._launch_interval(k)
                if not launched:
                    self._slot_done = True
            for callback in due:
                callback(self, slot)
            if slot.last:
                break
            if not launched:
                self._launch_interval(k)
        wp.synchronize_device(self.device)

    def _slot(self, k: int, callbacks) -> Slot:
        plan = self.plan
        return Slot(index=k, time=k * plan.snapshot_interval, end_time=plan.last_snapshot * plan.snapshot_interval,
                    recorded=k >= plan.first_snapshot and any(c.schedule == "recorded" for c in callbacks),
                    checkpoint=self.is_checkpoint_slot(k) and any(c.schedule == "checkpoint" for c in callbacks),
                    last=k >= plan.last_snapshot)

    def _launch_interval(self, k: int):
        """Launch the interval from slot k to k + 1 (launches only)."""
        self._advance_interval(k)
        self.substeps_done += self.plan.substeps_per_snapshot
        self.snapshot_index = k + 1
        self._slot_done = False

    def _read_slot(self, slot: Slot, start: float) -> Slot:
        """Wait for the enqueued read-out of `slot`, check its flags (SimulationError: nothing of the
        slot is handed over; _IntervalRejected: the interval to it is to be redone) and build its
        snapshot if it is recorded."""
        readout = self.readout.wait()
        wall = self.wall_time_offset + wallclock.perf_counter() - start
        try:
            self.check_flags(during=f"running (t = {self.readout_time(readout):.4g} s)", readout=readout)
        except SimulationError as e:
            if self.step_control is None or e.fluid_time_step is None:  # not a step above a limit
                raise
            raise _IntervalRejected(e, self._peak_rate(readout)) from None
        if self.step_control is not None:
            self.step_control.accept(slot.index, self._peak_rate(readout))
        snapshot = None
        if slot.recorded:
            snapshot = self.snapshot_from(readout)
            snapshot["wall_time"] = wall
        return slot.read(readout=readout, snapshot=snapshot, wall_time=wall)

    # -- live step control -------------------------------------------------------------------------

    @staticmethod
    def _peak_rate(readout: dict) -> float:
        from warp_tumbler.fluid import StabilityReport

        return StabilityReport.from_host(readout["stability_record"]).peak_rate

    def _advance_interval(self, point: int):
        """Launch the snapshot interval from `point`: the plan's blocks, or (live) the controller's
        fluid step, the interval's start kept on the device first."""
        if self.step_control is None:
            self.stepper.advance(self.plan.blocks_per_snapshot)
            return
        self._keep_interval_start(point)
        self.stepper.advance_blocks(self.step_control.blocks_for(point))

    def _state_arrays(self) -> dict:
        """name -> device array of what a step reads (the checkpoint's, less the controller's record)."""
        return {name: a for name, a in self.checkpoint_arrays().items() if not name.startswith("step_control/")}

    def _keep_interval_start(self, point: int):
        """Copy the state at `point` on the device (launches only). Two are kept: with the
        asynchronous read-out the interval after a rejected one is already running."""
        arrays = {name: a for name, a in self._state_arrays().items() if a.size}
        kept = self._interval_starts.get(point % 2)
        if kept is None:
            kept = self._interval_starts[point % 2] = {"arrays": {name: wp.empty_like(a) for name, a in arrays.items()}}
        for name, array in arrays.items():
            wp.copy(kept["arrays"][name], array)
        kept.update(point=point, substeps_done=self.substeps_done)

    def _redo_interval(self, point: int, rejected: _IntervalRejected):
        """The interval to `point` tripped a limit: put its start back and go on from there at the
        controller's shorter step; SimulationError when one rung was already too long."""
        if self.step_control.reject(point, rejected.peak_rate) is None:
            raise rejected.error
        kept = self._interval_starts.get((point - 1) % 2)
        if kept is None or kept["point"] != point - 1:
            raise RuntimeError(f"no copy of the state at slot {point - 1} to redo the interval from")
        for name, array in self._state_arrays().items():
            if array.size:
                wp.copy(array, kept["arrays"][name])
        self.snapshot_index, self._slot_done, self.substeps_done = point - 1, True, kept["substeps_done"]

    # -- metadata ----------------------------------------------------------------------------------

    def static_metadata(self) -> dict:
        cfg, m, plan = self.cfg, self.model, self.plan
        return {
            "scene": {
                "name": cfg.scene.name,
                "drum_radius": cfg.drum.radius,
                "drum_width": cfg.drum.width,
                "angular_velocity": cfg.drum.angular_velocity,
                "rotation_rpm": cfg.drum.rotation_rpm,
                "spin_up_time": cfg.drum.spin_up_time,
                "gravity": np.asarray(cfg.scene.gravity),
                "dem_dt": plan.dt,
                "contact_time": plan.contact_time,
                "substeps_per_snapshot": plan.substeps_per_block * plan.blocks_per_snapshot,
                "snapshot_interval": plan.snapshot_interval,
                "checkpoint_interval": plan.checkpoint_every * plan.snapshot_interval,
                **({"speed_limit": self.speed_limit} if self.ensemble is None else {"member_count": self.member_count}),
                "skin": m.skin,
                **self.start_record,
                **({"max_fluid_dt": plan.max_substeps_per_fluid_step * plan.dt} if plan.live else {}),
                **({"fluid_dt": plan.fluid_dt, "substeps_per_fluid_step": plan.substeps_per_fluid_step}
                   if plan.fluid_dt is not None else {}),
                **self.stepper.metadata(),
            },
            "resolved": config_to_dict(cfg),
        }

    def member_metadata(self) -> tuple[dict, dict]:
        """An ensemble's /members (docs/FORMAT.md): (attrs, name -> array), what the members were
        given and, after settle, how their fills settled; the stops are written as they happen."""
        e, count = self.ensemble, self.member_count
        attrs = {"count": count, "varied": json.dumps(e.varied_keys), "members_per_point": e.members_per_point,
                 "sweep": json.dumps([[key, list(values)] for key, values in e.sweep]),
                 "ensemble_count": e.total_count,
                 "member_range": np.array(e.member_range or (0, count), dtype=np.int64)}
        arrays = {
            "index": np.array([m.index for m in e.members], dtype=np.int64),
            "sphere_start": self.model.member_start.astype(np.int64),
            "point": np.array([m.point for m in e.members], dtype=np.int32),
            "seed": np.array([m.seed for m in e.members], dtype=np.int64),
            "angular_velocity": np.array([m.cfg.drum.angular_velocity for m in e.members]),
            "rotation_rpm": np.array([m.cfg.drum.rotation_rpm for m in e.members]),
            "spin_up_time": np.array([m.cfg.drum.spin_up_time for m in e.members]),
            "speed_limit": self.speed_limits.astype(np.float64),
            "overrides": np.array([json.dumps(m.overrides) for m in e.members], dtype=object),
            **{f"parameters/{key}": np.array([float(m.overrides[key]) for m in e.members])
               for key, _ in e.sweep},
        }
        if self.member_fill:
            arrays.update(settled=np.array([f.settled for f in self.member_fill]),
                          settle_time=np.array([f.settle_time for f in self.member_fill]),
                          rms_speed=np.array([f.rms_speed for f in self.member_fill]))
        return attrs, arrays
