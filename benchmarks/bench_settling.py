"""Settling sphere in a tube against Schiller-Naumann drag and the Haberman wall factor, at a given
d/h: the liquid coupling's accuracy beside its cost. Prints what ran and one 'RESULT {...}' line.

    python benchmarks/bench_settling.py --cells-per-diameter 4 --device cpu
    python benchmarks/bench_settling.py --cells-per-diameter 8 --device cuda:0
"""

from __future__ import annotations

import argparse

import warp as wp

from bench_common import emit  # noqa: E402  (a sibling script module)

from warp_tumbler.bench.cases import device_label, settling_sphere


def main(argv=None):
    wp.config.log_level = wp.LOG_ERROR
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cells-per-diameter", type=float, default=4.0)
    p.add_argument("--duration", type=float, default=0.3, help="simulated s (terminal speed by ~0.05 s)")
    p.add_argument("--body-retraction", type=float, nargs="+", default=[0.0],
                   help="[liquid] body_retraction [cells] (several: a sweep)")
    p.add_argument("--device", default=None)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    wp.init()
    device = args.device or ("cuda:0" if wp.is_cuda_available() else "cpu")
    # the scene and its step rule (40% of the explicit viscous limit) are the bench suite's
    for body_retraction in args.body_retraction:
        r = settling_sphere(device=device, cells_per_diameter=args.cells_per_diameter, duration=args.duration,
                            body_retraction=body_retraction)
        emit({"bench": "settling", "device": device_label(device), "cells_per_diameter": args.cells_per_diameter,
              "body_retraction": body_retraction, "grid": r["grid"], "fluid_dt": r["fluid_dt"],
              "viscous_number": r["viscous_number"], "simulated_s": args.duration, "wall_s": r["wall_s"],
              "terminal_speed": r["value"], "expected": r["reference"], "relative_error": r["signed_error"],
              "reynolds": r["reynolds"]}, args.out)


if __name__ == "__main__":
    main()
