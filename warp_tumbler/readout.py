"""What the host reads of the device at a snapshot slot (SlotReadout), copied on the device's stream."""

from __future__ import annotations

from typing import TYPE_CHECKING

import warp as wp

if TYPE_CHECKING:
    from warp_tumbler.simulation import Simulation

class SlotReadout:
    """What the host reads of the device at a snapshot slot, copied on the device's stream into
    host buffers allocated once (pinned on CUDA, which makes the copies asynchronous), an event
    recorded after the copies: `enqueue` issues the small kernels and copies and returns at once,
    `wait` blocks on that event alone and returns numpy copies (the next enqueue reuses the
    buffers). On the CPU every launch and copy runs before it returns and there is no event: the
    same code, synchronous.

    Every slot: the status flags, the step counter, the sphere state and the running stepper's
    peak speeds (the flag checks name a sphere from them) and, in liquid, the stability record.
    Recorded slots add the contact count (a kernel first), the overlap record (reset on the stream
    right after its copy: the next snapshot's record starts there) and, in liquid, the mid-plane (a
    kernel) and the pressure solve's statistics."""

    def __init__(self, sim: "Simulation"):
        self.device = wp.get_device(sim.device)
        self.stepper = sim.stepper
        self.dem = sim.stepper.dem
        s = sim.state
        every_slot, recorded_only = self.stepper.readout_arrays()
        self.every_slot = {"status_flags": s.status_flags, "step_counter": s.step_counter, "position": s.position,
                           "velocity": s.velocity, "angular_velocity": s.angular_velocity,
                           "peak_speed": self.dem.peak_speed, **every_slot}
        self.recorded_only = {"contact_total": self.dem.contact_total, "max_overlap": s.max_overlap}
        self.stepper_recorded = recorded_only
        pinned = self.device.is_cuda  # what makes a CUDA copy asynchronous; the CPU device has no driver for it
        self.host = {name: wp.empty(a.shape, dtype=a.dtype, device="cpu", pinned=pinned)
                     for name, a in {**self.every_slot, **self.recorded_only, **recorded_only}.items()}
        self.event = wp.Event(self.device) if self.device.is_cuda else None
        self.pending: bool | None = None  # whether the enqueued read-out is a recorded slot's; None: none
        # live step control reads the smallest limit of each interval: its record starts anew here
        self.reset_peak_rate = sim.step_control is not None

    def enqueue(self, *, recorded: bool):
        """Issue this slot's read-out on the device's stream (launches and copies only)."""
        for name, array in self.every_slot.items():
            wp.copy(self.host[name], array)
        if self.reset_peak_rate:
            self.stepper.reset_peak_rate()
        if recorded:
            wp.copy(self.host["contact_total"], self.dem.enqueue_contact_count())
            self.dem.enqueue_take_max_overlap(self.host["max_overlap"])
            self.stepper.enqueue_recorded_readout()
            for name, array in self.stepper_recorded.items():
                wp.copy(self.host[name], array)
        if self.event is not None:
            wp.get_stream(self.device).record_event(self.event)
        self.pending = recorded

    def wait(self) -> dict:
        """name -> host copy of the enqueued read-out, once its copies have landed (work enqueued
        after them, such as the next slot, may still be running)."""
        if self.pending is None:
            raise RuntimeError("SlotReadout.wait: nothing enqueued")
        if self.event is not None:
            wp.synchronize_event(self.event)
        names = [*self.every_slot, *((*self.recorded_only, *self.stepper_recorded) if self.pending else ())]
        self.pending = None
        # copies: the buffers are the next slot's
        return {name: self.host[name].numpy().copy() for name in names}

    def read(self, *, recorded: bool) -> dict:
        """The read-out of the device as it is now (enqueue, then wait)."""
        self.enqueue(recorded=recorded)
        return self.wait()
