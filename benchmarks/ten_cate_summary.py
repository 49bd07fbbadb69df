"""One line per ten Cate run of a bench_ten_cate.py JSONL file: case, settings, peak speed and its
error against the measured peak (or why the run failed). Usage: python3 ten_cate_summary.py FILE."""

import json
import sys

for line in open(sys.argv[1]):
    r = json.loads(line)
    where = f"d/h {r['cells_per_diameter']:.2f} nu_dt/h2 {r['viscous_number']:.4f}"
    if "failed" in r:
        print(r["case"], r["liquid"], f"{where} FAILED: {r['failed'][:160]}")
        continue
    print(r["case"], r["liquid"], f"{where} peak {r['peak_speed']:.5f} at {r['peak_time']:.3f} s, "
          f"error {100 * r['error']:+.2f}%, wall {r['wall_s']:.1f} s")
