"""What a live fluid step ([liquid] step_control = "live") costs beside the steps themselves: the
graphs captured (one per fluid step length the intervals take), their capture time, the intervals
redone, and the steps taken, over DURATION s of a scene after its fill.

    python benchmarks/bench_live_step.py --scene oil_5rpm --duration 3 --set 'liquid.time_scheme="rk3"'
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import warp as wp

from warp_tumbler.config import builtin_scene_path, load_config
from warp_tumbler.liquid import LiquidStepper
from warp_tumbler.simulation import Simulation


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scene", default="oil_5rpm")
    p.add_argument("--duration", type=float, default=3.0, help="simulated seconds after the fill [s]")
    p.add_argument("--device", default="cuda:0" if wp.is_cuda_available() else "cpu")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="scene override (TOML value)")
    args = p.parse_args()
    import tomllib

    overrides = {"liquid.step_control": "live", "run.duration": args.duration, "output.record_start": 0.0}
    for item in args.set:
        key, value = item.split("=", 1)
        overrides[key] = tomllib.loads(f"v = {value}")["v"]
    cfg = load_config(builtin_scene_path(args.scene), overrides)
    captures = []
    original = LiquidStepper.capture

    def timed_capture(self):
        wp.synchronize_device(self.device)
        start = time.perf_counter()
        original(self)
        wp.synchronize_device(self.device)
        captures.append((self.substeps_per_fluid_step, time.perf_counter() - start))

    LiquidStepper.capture = timed_capture
    sim = Simulation(cfg, device=args.device)
    sim.settle()
    snapshots = []
    start = time.perf_counter()
    sim.run(on_snapshot=snapshots.append, overlap_writes=True)
    wall = time.perf_counter() - start
    steps = np.array([s["fluid_time_step"] for s in snapshots[1:]])
    result = {
        "scene": args.scene, "device": f"{args.device} ({wp.get_device(args.device).name})", "overrides": overrides,
        "simulated_s": args.duration, "wall_s": wall, "simulated_per_wall": args.duration / wall,
        "graphs": len(captures), "capture_s": sum(t for _, t in captures),
        "capture_ms_each": [round(1e3 * t, 1) for _, t in captures],
        "step_ms_mean": 1e3 * float(steps.mean()), "step_ms_min": 1e3 * float(steps.min()),
        "step_ms_max": 1e3 * float(steps.max()), "rejections": int(snapshots[-1]["fluid_step_rejections"]),
        "dem_dt": sim.plan.dt, "rung_s": sim.step_control.rung_time,
    }
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
