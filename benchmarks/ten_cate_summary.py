"""One line per ten Cate run of a bench_ten_cate.py JSONL file: case, settings, peak speed and its
ratio to the unbounded terminal speed u_inf and, where at hand, to their measured peak (or why the run
failed). Usage: python3 ten_cate_summary.py FILE."""

import json
import sys

for line in open(sys.argv[1]):
    r = json.loads(line)
    where = f"d/h {r['cells_per_diameter']:.2f} nu_dt/h2 {r['viscous_number']:.4f}"
    if "failed" in r:
        print(r["case"], r["liquid"], f"{where} FAILED: {r['failed'][:160]}")
        continue
    print(r["case"], r["liquid"], f"{where} peak {r['peak_speed']:.5f} at {r['peak_time']:.3f} s, "
          f"peak / u_inf {r['peak_over_terminal']:.4f}"
          + (f", peak / measured {r['peak_over_measured']:.4f}" if r.get("peak_over_measured") else "")
          + f", wall {r['wall_s']:.1f} s")
