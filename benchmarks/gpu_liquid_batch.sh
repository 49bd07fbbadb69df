#!/usr/bin/env bash
# Would batching oil drums pay? (issue 24: ship liquid ensembles only at >= 1.5x throughput at 4 drums.)
# A proxy that needs no ensemble code: the oil_5rpm step (RK3, fixed STEP, default 1.2 ms) on the seed
# drum, then on one drum WIDTH_FACTOR (default 4) times as wide holding that many times the beads: the
# cells and spheres of 4 drums in one set of launches, which is what a liquid ensemble would launch
# (less the members' separating walls). Gain = factor x (one drum's ms per step) / (wide drum's).
# There: source /tmp/devwarp/use.sh && bash benchmarks/gpu_liquid_batch.sh      Results in $OUT: batch.jsonl
set -uo pipefail
OUT=${OUT:-/tmp/bench-out}
mkdir -p "$OUT"
cd "$(dirname "$0")/.."
STEP=${STEP:-1.2e-3}
F=${WIDTH_FACTOR:-4}
nvidia-smi --query-gpu=name --format=csv,noheader
WIDE=$(python3 -c "print(0.0456 * $F, 338 * $F)")
set -- $WIDE
(cd benchmarks && timeout 150 python3 bench_liquid.py --scene oil_5rpm --warm 0.1 --measure 0.3 --profile-blocks 0 \
   --set liquid.time_step=$STEP --out "$OUT/batch.jsonl" > "$OUT/batch_one.txt" 2>&1;
 timeout 240 python3 bench_liquid.py --scene oil_5rpm --warm 0.1 --measure 0.3 --profile-blocks 0 \
   --set liquid.time_step=$STEP --set drum.width=$1 --set particles.count=$2 --out "$OUT/batch.jsonl" > "$OUT/batch_wide.txt" 2>&1)
python3 - "$OUT/batch.jsonl" "$F" <<'PY'
import json, sys
rows = [json.loads(line) for line in open(sys.argv[1])]
factor = float(sys.argv[2])
for r in rows:
    print({k: r[k] for k in r if k in ("device", "grid", "spheres", "fluid_dt", "ms_per_fluid_step", "sim_s_per_wall_s", "pressure_iterations_last")})
if len(rows) >= 2:
    key = "ms_per_fluid_step"
    print(f"batch gain at {factor:g} drums: {factor * rows[0][key] / rows[1][key]:.2f}x")
PY
