"""What a run does at its snapshot slots (Simulation.run): small objects called in turn, each on
its schedule, after the slot's read-out has passed the flag checks.

A slot k is the state at t = k snapshot_interval. Schedules: "recorded" (the slots from [output]
record_start on: a snapshot is built for them), "checkpoint" (every [output] checkpoint_interval
and the last slot) and "every". A callback that reads the device at its slot says so
(reads_device): the next interval is then launched after it; one that uses only the slot's host
read-out runs while the device goes on.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable


@dataclass(frozen=True, kw_only=True)
class Slot:
    """The slot the run stands at, and once read: its read-out (host copies), its snapshot (recorded
    slots) and the run's wall time when it was read [s]."""

    index: int
    time: float
    """[s]"""
    end_time: float
    """Time of the last slot [s]."""
    recorded: bool
    checkpoint: bool
    last: bool
    readout: dict | None = None
    snapshot: dict | None = None
    wall_time: float | None = None

    def read(self, **fields) -> Slot:
        return replace(self, **fields)


class Callback:
    """Called as callback(sim, slot) at the slots its schedule names."""

    schedule = "recorded"
    reads_device = False

    def due(self, slot: Slot) -> bool:
        return {"recorded": slot.recorded, "checkpoint": slot.checkpoint, "every": True}[self.schedule]

    def __call__(self, sim, slot: Slot) -> None:
        raise NotImplementedError


class OnSnapshot(Callback):
    """func(snapshot) at every recorded slot: a dict of host arrays (Simulation.snapshot_fields'
    names). reads_device=False when func uses the dict alone (a file writer, a viewer), so it can
    run while the device goes on; True when it also reads the simulation as it stands at the slot."""

    def __init__(self, func: Callable[[dict], None], *, reads_device: bool = True):
        self.func = func
        self.reads_device = reads_device

    def __call__(self, sim, slot: Slot) -> None:
        self.func(slot.snapshot)


class Checkpointer(Callback):
    """func(progress_record) at checkpoint slots, after that slot's snapshot: func reads the full
    state on the device (Simulation.checkpoint_values) with the record of where the run stands."""

    schedule = "checkpoint"
    reads_device = True

    def __init__(self, func: Callable[[dict], None]):
        self.func = func

    def __call__(self, sim, slot: Slot) -> None:
        self.func(sim.progress_record(slot.wall_time))


class ProgressReport(Callback):
    """progress.running(t, t_end) at every slot (progress.Progress)."""

    schedule = "every"

    def __init__(self, progress):
        self.progress = progress

    def __call__(self, sim, slot: Slot) -> None:
        self.progress.running(slot.time, slot.end_time)
