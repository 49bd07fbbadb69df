"""Progress on stderr: simulated time, rate (simulated s per wall s) and ETA.

On a terminal one line is redrawn in place; otherwise (logs, CI) a line is printed every 10%.
"""

from __future__ import annotations

import sys
import time


def _clock(seconds: float) -> str:
    if seconds != seconds or seconds == float("inf"):
        return "--:--"
    seconds = int(round(seconds))
    h, rest = divmod(seconds, 3600)
    m, s = divmod(rest, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m:02d}:{s:02d}"


class Progress:
    def __init__(self, stream=None, enabled: bool = True, width: int = 24):
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.width = width
        self.start = None
        self.last_decile = -1
        self.settle_start = None

    def _emit(self, line: str, final: bool = False):
        if not self.enabled:
            return
        if self.tty:
            self.stream.write("\r" + line.ljust(100)[:100] + ("\n" if final else ""))
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def settling(self, elapsed: float, rms_speed: float, target: float, limit: float):
        now = time.perf_counter()
        if self.settle_start is None:
            self.settle_start = now
            return
        rate = elapsed / max(now - self.settle_start, 1e-9)
        self._emit(f"settling  t = {elapsed:6.3f} s (max {limit:g})  rms speed {rms_speed:.2e} m/s "
                   f"(target {target:.1e})  {rate:.3g} sim-s/s")

    def running(self, sim_time: float, sim_end: float):
        now = time.perf_counter()
        if self.start is None:
            self.start = (now, sim_time)
            if not self.tty:
                self._emit(f"running   0% of {sim_end:g} s")
            return
        wall0, sim0 = self.start
        rate = (sim_time - sim0) / max(now - wall0, 1e-9)
        eta = (sim_end - sim_time) / rate if rate > 0 else float("inf")
        frac = sim_time / sim_end if sim_end > 0 else 1.0
        done = sim_time >= sim_end
        if self.tty:
            filled = int(round(frac * self.width))
            bar = "#" * filled + "." * (self.width - filled)
            self._emit(f"running [{bar}] t = {sim_time:.3f}/{sim_end:g} s  {rate:.3g} sim-s/s  "
                       f"ETA {_clock(eta)}", final=done)
        else:
            decile = int(frac * 10)
            if decile > self.last_decile or done:
                self.last_decile = decile
                self._emit(f"running {100 * frac:3.0f}%  t = {sim_time:.3f}/{sim_end:g} s  {rate:.3g} sim-s/s  "
                           f"ETA {_clock(eta)}")
