"""Snapshot read-out: the wall time of a recorded window with the synchronous and the asynchronous
read-out (Simulation.run(async_readout=...), `warp-tumbler simulate --readout`), through the
simulate command's own path (HDF5 writer, checkpoints, overlapped writes).

    python benchmarks/bench_snapshots.py --scene air_5rpm --window 2.0 --device cuda:0

The scene records from t = 0 for `window` s (snapshots at its own interval, checkpoints at its
own interval); each round runs the modes in turn on a fresh Simulation (fill, settle, record). The
window's wall time is taken from the file's snapshots/wall_time (first to last snapshot), so
settling and compilation are left out. Prints one JSON line per run (prefixed 'RESULT ') and,
with --out, appends them to a JSON-lines file.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import h5py
import numpy as np
import warp as wp

from bench_common import emit  # noqa: E402  (a sibling script module)

from warp_tumbler.bench.cases import device_label
from warp_tumbler.config import load_config
from warp_tumbler.output import RunWriter
from warp_tumbler.simulate_command import run_and_write
from warp_tumbler.simulation import Simulation


def run_window(args, mode: str, out: Path) -> dict:
    cfg = load_config(args.scene, {"output.record_start": 0.0, "run.duration": args.window})
    sim = Simulation(cfg, device=args.device)
    writer = RunWriter(out, overwrite=True)
    assert run_and_write(sim, writer, None, None, out=out, quiet=True, device=args.device,
                  async_readout=mode == "async") == 0
    with h5py.File(out, "r") as f:
        wall = f["snapshots/wall_time"][:]
        position = f["snapshots/position"][:]
    intervals = len(wall) - 1
    window_wall = float(wall[-1] - wall[0])
    simulated = intervals * sim.plan.snapshot_interval
    return {"bench": "snapshots", "scene": args.scene, "device": device_label(args.device), "readout": mode,
            "snapshots": len(wall), "snapshot_interval_s": sim.plan.snapshot_interval,
            "blocks_per_snapshot": sim.plan.blocks_per_snapshot, "checkpoint_every": sim.plan.checkpoint_every,
            "window_sim_s": simulated, "window_wall_s": window_wall, "sim_s_per_wall_s": simulated / window_wall,
            "ms_per_snapshot_interval": 1e3 * window_wall / intervals,
            "_position": position}


def main(argv=None):
    wp.config.log_level = wp.LOG_ERROR  # no banner or per-module compile lines
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scene", default="air_5rpm")
    p.add_argument("--window", type=float, default=2.0, help="simulated s recorded from t = 0")
    p.add_argument("--rounds", type=int, default=2, help="each round runs sync then async")
    p.add_argument("--device", default="cuda:0" if wp.is_cuda_available() else "cpu")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    results = {"sync": [], "async": []}
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.rounds):
            for mode in ("sync", "async"):
                result = run_window(args, mode, Path(tmp) / f"{mode}.h5")
                position = result.pop("_position")
                reference = results["sync"][0][1] if results["sync"] else position
                # the same bits in every run: expected on the CPU; on CUDA if the kernels are deterministic
                result["positions_as_first_sync"] = bool(np.array_equal(position, reference))
                results[mode].append((result, position))
                emit(result, args.out)
    best = {mode: min(r["window_wall_s"] for r, _ in runs) for mode, runs in results.items()}
    print(f"best window wall: sync {best['sync']:.3f} s, async {best['async']:.3f} s "
          f"(async saves {100.0 * (1.0 - best['async'] / best['sync']):.1f}%)")


if __name__ == "__main__":
    main()
