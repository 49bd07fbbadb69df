"""Live control of the liquid's step ([liquid] step_control = "live", docs/METHOD.md sec. 3).

The fluid step is chosen once per snapshot interval, on the host, from what the device measured:
the smallest explicit limit any step's check saw over an interval (kernels/grid.py LIM_PEAK_RATE,
read with the interval's read-out). The DEM step and the snapshot times stay the plan's: a fluid
step is a whole number of rungs of `grain` DEM substeps (liquid.substep_multiple), and an
interval of M pairs of rungs (a block is two fluid steps) is filled by the fewest blocks whose step
is at most the rung chosen, as even as whole rungs allow: two step lengths a rung apart at most.
Nothing goes back to the host inside an interval.

The step of interval k -> k+1 depends on the limits read at point k-1 (the interval two before):
with the asynchronous read-out, interval k -> k+1 is launched before point k's read-out is waited
for, and the rule is the same with the synchronous one, so both give the same run. An interval
whose check finds its step above a limit is redone from its start (a copy kept on the device) at
a shorter step; the run stops only when one rung is still too long.
"""

from __future__ import annotations

import math

import numpy as np
import warp as wp

# a fluid step lowered by adapt_time_step (or suggested after a stop on the limits) is this share
# of the smallest limit: the CFL and advection limits are taken at the drum's speed, which avalanches exceed
LIQUID_STEP_SAFETY = 0.8
# the step grows at most this much per interval (or to the next step that one block fewer per
# interval gives): the limits it follows are two intervals old, and an avalanche speeds up over several
GROWTH = 1.25
RECORD_SIZE = 5  # the controller's checkpoint record: point, rung, two peak rates, rejections


class LiveStepControl:
    """The fluid step of each snapshot interval, in rungs of `grain` DEM substeps of `dem_dt` [s].

    rungs[k] is the step of the interval from point k to k+1; peaks[k] the largest 1/limit [1/s]
    the checks of the interval ending at point k saw (0: none ran)."""

    def __init__(self, *, grain: int, dem_dt: float, pairs_per_interval: int, max_rung: int, safety: float,
                 first_rung: int, start_point: int = 0):
        self.grain, self.dem_dt, self.max_rung, self.safety = int(grain), float(dem_dt), int(max_rung), float(safety)
        self.pairs_per_interval = int(pairs_per_interval)
        self.rungs = {start_point - 1: int(first_rung)}
        self.peaks = {start_point - 1: 0.0}
        self.rejections = 0
        self.record = wp.zeros(RECORD_SIZE, dtype=wp.float64, device="cpu")
        """The state a resumed run needs (its checkpoint's step_control/record), as of the last accepted point."""

    @classmethod
    def for_plan(cls, plan, *, safety: float) -> "LiveStepControl":
        """The controller of a live RunPlan (plan._live_plan), starting at its first step."""
        grain = plan.fluid_step_grain
        return cls(grain=grain, dem_dt=plan.dt, pairs_per_interval=plan.substeps_per_snapshot // (2 * grain),
                   max_rung=plan.max_substeps_per_fluid_step // grain, safety=safety,
                   first_rung=plan.substeps_per_fluid_step // grain)

    @property
    def rung_time(self) -> float:
        """One rung [s]."""
        return self.grain * self.dem_dt

    def rung_within(self, limit_rate: float) -> int:
        """The largest rung at most `safety` of the limit 1/limit_rate (rate in 1/s), in [0, max_rung]."""
        if limit_rate <= 0.0:
            return self.max_rung
        return min(self.max_rung, math.floor(self.safety / (limit_rate * self.rung_time) + 1e-9))

    def rung_for(self, point: int) -> int:
        """The longest step [rungs] of the interval from `point` on (chosen once, then kept)."""
        if point not in self.rungs:
            before = self.largest_rung(point - 1)
            peak = self.peaks.get(point - 1, 0.0)
            wanted = before if peak == 0.0 else self.rung_within(peak)
            self.rungs[point] = max(1, min(wanted, self.grown(before), self.max_rung))
        return self.rungs[point]

    def grown(self, rung: int) -> int:
        """The longest step [rungs] an interval may take after one whose longest was `rung`: GROWTH
        times it, or the next that one block fewer per interval gives, whichever is longer."""
        blocks = math.ceil(self.pairs_per_interval / rung)
        fewer = math.ceil(self.pairs_per_interval / (blocks - 1)) if blocks > 1 else rung
        return max(fewer, math.floor(GROWTH * rung))

    def split(self, rung: int) -> list[tuple[int, int]]:
        """(fluid step [rungs], blocks) filling an interval with the fewest blocks of steps of at most
        `rung`, the longer steps first."""
        blocks = math.ceil(self.pairs_per_interval / rung)
        short, longer = divmod(self.pairs_per_interval, blocks)
        return [(r, n) for r, n in ((short + 1, longer), (short, blocks - longer)) if n]

    def largest_rung(self, point: int) -> int:
        """The longest step [rungs] the interval from `point` on takes (at most its chosen rung)."""
        return self.split(self.rungs[point])[0][0]

    def blocks_for(self, point: int) -> list[tuple[int, int]]:
        """(fluid step [DEM substeps], blocks) of the interval from `point` on."""
        return [(r * self.grain, n) for r, n in self.split(self.rung_for(point))]

    def fluid_time_step(self, point: int) -> float:
        """The longest step of the interval that ended at `point` [s]."""
        return self.largest_rung(point - 1) * self.grain * self.dem_dt

    def accept(self, point: int, peak_rate: float):
        """Point `point`'s read-out passed its checks: keep its limits, forget what no later choice reads."""
        self.peaks[point] = float(peak_rate)
        for table in (self.rungs, self.peaks):
            for old in [k for k in table if k < point - 2]:
                del table[old]
        self.record.numpy()[:] = (point, self.rungs[point - 1], self.peaks.get(point - 1, 0.0), self.peaks[point],
                                  self.rejections)

    def reject(self, point: int, peak_rate: float) -> int | None:
        """The interval ending at `point` tripped a limit (its largest 1/limit `peak_rate`): its new
        rung, below the old one and within the limit it met, or None when one rung was too long.
        The choices after it are made again."""
        rung = min(self.largest_rung(point - 1) - 1, self.rung_within(peak_rate))
        if rung < 1:
            return None
        self.rungs[point - 1] = rung
        for table in (self.rungs, self.peaks):
            for later in [k for k in table if k >= point]:
                del table[later]
        self.rejections += 1
        return rung

    def load(self, record: np.ndarray):
        """Take up the state of a checkpoint's record (the run goes on from the point it names)."""
        point, rung, earlier, latest, rejections = (float(x) for x in np.asarray(record).reshape(RECORD_SIZE))
        point = int(round(point))
        self.rungs = {point - 1: max(1, min(int(round(rung)), self.max_rung))}
        self.peaks = {point - 1: earlier, point: latest}
        self.rejections = int(round(rejections))
        self.record.numpy()[:] = record
