#!/usr/bin/env bash
# GPU timings of two trees in one call, for a change that must not move them: air_5rpm's DEM
# substep, the pressure solve on the seed grid (MG-PCG, shared layout) and oil_5rpm's fluid step
# (forward Euler at 0.4 ms, graph replay). BEFORE is the other tree (an unpacked `git archive` of
# the commit to compare with, carried to the machine); this tree runs second.
# There: source /tmp/devwarp/use.sh && BEFORE=$PWD/.gpu-before bash benchmarks/gpu_compare.sh
# Results in $OUT/{dem,pressure,liquid}_{before,after}.jsonl and one summary table.
set -uo pipefail
OUT=${OUT:-/tmp/bench-out}
mkdir -p "$OUT"
ROOT=$(cd "$(dirname "$0")/.." && pwd)
BEFORE=${BEFORE:?BEFORE=<tree to compare with>}
nvidia-smi --query-gpu=name,clocks.sm,clocks.mem --format=csv,noheader
for label in before after; do
  tree=$ROOT
  [ "$label" = before ] && tree=$(cd "$BEFORE" && pwd)
  (
    cd "$tree" || exit 1
    export PYTHONPATH="$tree${PYTHONPATH:+:$PYTHONPATH}"
    timeout 120 python3 benchmarks/bench_dem.py drum --scene air_5rpm --warm 0.5 --measure 1.0 \
      --out "$OUT/dem_$label.jsonl" > /dev/null 2>&1
    timeout 150 python3 benchmarks/bench_pressure.py solves --no-jacobi --layout shared \
      --out "$OUT/pressure_$label.jsonl" > /dev/null 2>&1
    timeout 150 python3 benchmarks/bench_liquid.py --scene oil_5rpm --warm 0.2 --measure 0.4 --profile-blocks 0 \
      --set 'liquid.time_scheme="euler"' --set liquid.cfl_number=0.5 --set liquid.time_step=4.0e-4 \
      --out "$OUT/liquid_$label.jsonl" > /dev/null 2>&1
  )
done
python3 - "$OUT" <<'PY'
import json, sys
from pathlib import Path
out = Path(sys.argv[1])
def rows(name):
    path = out / name
    return [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []
print("| measured | before | after |")
print("| --- | --- | --- |")
for label, name, key in (("air_5rpm, us per DEM substep", "dem", "us_per_substep"),
                         ("oil_5rpm Euler 0.4 ms, ms per fluid step", "liquid", "ms_per_fluid_step")):
    values = [rows(f"{name}_{side}.jsonl") for side in ("before", "after")]
    cells = [f"{r[-1][key]:.3f}" if r and key in r[-1] else "missing" for r in values]
    print(f"| {label} | {cells[0]} | {cells[1]} |")
before, after = rows("pressure_before.jsonl"), rows("pressure_after.jsonl")
for b, a in zip(before, after):
    if b.get("bench") != "pressure_solve":
        continue
    options = ", ".join(f"{k} {v}" for k, v in b["options"].items())
    print(f"| pressure solve, {b['problem']}, {b['start']}, {options}: ms ({b['iterations']} / {a['iterations']} it) "
          f"| {b['ms_per_solve']:.3f} | {a['ms_per_solve']:.3f} |")
PY
