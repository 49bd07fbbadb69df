"""A sphere settling in a closed container (ten Cate et al. 2002) across fluid steps and grids: how
the coupling's peak settling speed moves with nu dt / h^2 and with d/h, beside ten Cate's unbounded terminal speed u_inf (warp_tumbler.settling.TenCateCase).
Prints what ran and one 'RESULT {...}' line per run.

    python benchmarks/bench_ten_cate.py --case E4 --cells-per-diameter 10 --viscous-number 0.1 0.05 0.02 0.01
    python benchmarks/bench_ten_cate.py --case E3 E4 --coupling seed direct --set marker_forcing_passes=4
"""

from __future__ import annotations

import argparse
import time

import warp as wp

from bench_common import emit  # noqa: E402  (a sibling script module)

from warp_tumbler.bench.cases import device_label
from warp_tumbler.settling import TEN_CATE_CASES, settle_in_container
from warp_tumbler.simulation import SimulationError


def parse_value(text: str):
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return {"true": True, "false": False}.get(text, text)


def main(argv=None):
    wp.config.quiet = True
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--case", nargs="+", default=["E4"], choices=sorted(TEN_CATE_CASES))
    p.add_argument("--cells-per-diameter", type=float, nargs="+", default=[10.0])
    p.add_argument("--viscous-number", type=float, nargs="+", default=[0.1, 0.05, 0.02, 0.01], help="nu dt / h^2")
    p.add_argument("--coupling", nargs="+", default=["direct"], choices=["direct", "seed"])
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="more [liquid] keys (a sweep: v1,v2)")
    p.add_argument("--duration", type=float, default=0.9)
    p.add_argument("--device", default=None)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    wp.init()
    device = args.device or ("cuda:0" if wp.is_cuda_available() else "cpu")
    sweeps = [[]]
    for item in args.set:
        key, values = item.split("=", 1)
        sweeps = [s + [(key, parse_value(v))] for s in sweeps for v in values.split(",")]
    for name in args.case:
        for cpd in args.cells_per_diameter:
            for coupling in args.coupling:
                for extra in sweeps:
                    for number in args.viscous_number:
                        liquid = {"coupling": coupling, **dict(extra)}
                        start = time.perf_counter()
                        try:
                            r = settle_in_container(TEN_CATE_CASES[name], device=device, cells_per_diameter=cpd,
                                                    viscous_number=number, duration=args.duration, liquid=liquid)
                        except SimulationError as e:  # a run that stops is a result too: say where and why
                            emit({"bench": "ten_cate", "device": device_label(device), "case": name, "liquid": liquid,
                                  "cells_per_diameter": cpd, "viscous_number": number, "failed": str(e)[:300]}, args.out)
                            continue
                        emit({"bench": "ten_cate", "device": device_label(device), "liquid": liquid,
                              **{k: v for k, v in r.items() if k not in ("time", "speed")},
                              "total_wall_s": time.perf_counter() - start,
                              "speed_series": [round(v, 5) for v in r["speed"]]}, args.out)


if __name__ == "__main__":
    main()
