#!/usr/bin/env bash
# The coupling's time and space convergence of docs/COUPLING.md on a GPU, in parts (PARTS):
#   dt       ten Cate E4 and E3 at d/h 10, nu dt/h^2 0.1, 0.05, 0.02, 0.01: direct forcing, 2 and 4 passes
#   dt_seed  the same with the seed's coupling at nu dt/h^2 0.1 and 0.01
#   dh       ten Cate E4 and E3 at nu dt/h^2 0.02, d/h 6, 8, 12, 16 (direct forcing; 10 is in dt)
#   cost     bench_liquid on oil_5rpm with each coupling
#   box      ten Cate E3 and E4 in their own box ([liquid] container = "box"): d/h 6-16 at nu dt/h^2 0.02, and
#            d/h 10 at 0.1 and 0.01
#   towed    the towed sphere at d/h 10 across nu dt/h^2: Re 0.5 (D = 4 d, Euler; 0.1, 0.05, 0.02), Re 10 and 50
#            (D = 6 d, RK3, whose step is free of Euler's central-advection cap; 0.1, 0.05, 0.02, 0.01)
#   stokes   the towed sphere in creeping flow, Re 0.05 in D = 4 d, d/h 6, 8, 10, 12 at nu dt/h^2 0.1, against
#            Haberman & Sayre's exact drag (bench_drag's relative_to_haberman_stokes; the tube screens inertia)
# There: source /tmp/devwarp/use.sh && PARTS="dt" bash benchmarks/gpu_coupling.sh; results in $OUT/coupling.jsonl
set -uo pipefail
OUT=${OUT:-/tmp/bench-out}
PARTS=${PARTS:-dt}
DURATION=${DURATION:-1.4}
mkdir -p "$OUT"
cd "$(dirname "$0")"
has() { [[ " $PARTS " == *" $1 "* ]]; }
nvidia-smi --query-gpu=name,clocks.sm,clocks.mem --format=csv,noheader
B="python3 bench_ten_cate.py --duration $DURATION --out $OUT/coupling.jsonl"
if has dt; then
  for case in E4 E3; do
    timeout 150 $B --case $case --coupling direct --set marker_forcing_passes=2,4 > /dev/null 2>"$OUT/err_dt_$case.txt"
  done
fi
if has dt_seed; then
  for case in E4 E3; do
    timeout 100 $B --case $case --coupling seed --viscous-number 0.1 0.01 > /dev/null 2>>"$OUT/err_dt_$case.txt"
  done
fi
if has dh; then
  for case in E4 E3; do
    timeout 150 $B --case $case --coupling direct --viscous-number 0.02 --cells-per-diameter 6 8 12 16 \
      > /dev/null 2>"$OUT/err_dh_$case.txt"
  done
fi
if has box; then
  for case in E3 E4; do
    timeout 150 $B --case $case --set container=box --viscous-number 0.02 --cells-per-diameter 6 8 10 12 16 \
      > /dev/null 2>"$OUT/err_box_$case.txt"
    timeout 60 $B --case $case --set container=box --viscous-number 0.1 0.01 --cells-per-diameter 10 \
      > /dev/null 2>>"$OUT/err_box_$case.txt"
  done
fi
if has towed; then
  D="python3 bench_drag.py --cells-per-diameter 10 --out $OUT/towed.jsonl"
  timeout 150 $D --reynolds 0.5 --tube-ratio 4 --travel 4 --window 2 --viscous-number 0.1 0.05 0.02 --max-wall 130 \
    2>&1 | grep -v "^RESULT" | tail -n 4
  timeout 150 $D --reynolds 10 50 --tube-ratio 6 --travel 8 --window 3 --time-scheme rk3 \
    --viscous-number 0.1 0.05 0.02 0.01 --max-wall 130 2>&1 | grep -v "^RESULT" | tail -n 9
fi
if has stokes; then
  timeout 300 python3 bench_drag.py --reynolds 0.05 --tube-ratio 4 --travel 3 --window 1 --viscous-number 0.1 \
    --cells-per-diameter 6 8 10 12 --max-wall 280 --out "$OUT/stokes.jsonl" 2>&1 | grep -v "^RESULT" | tail -n 5
  python3 -c "import json,sys; [print(r['cells_per_diameter'], round(r['drag_coefficient'], 3), round(r['haberman_stokes'], 3),
    f\"{100 * r['relative_to_haberman_stokes']:+.2f}%\") for r in map(json.loads, open(sys.argv[1])) if 'drag_coefficient' in r]" \
    "$OUT/stokes.jsonl"
fi
if has cost; then  # the oil drum's step: the seed's coupling and direct forcing on the same card
  for coupling in seed direct; do
    timeout 100 python3 bench_liquid.py --scene oil_5rpm --warm 0.2 --measure 0.2 --set liquid.coupling='"'$coupling'"' \
      --out "$OUT/cost.jsonl" 2>&1 | grep -v "^RESULT" | tail -n 4
  done
fi
[ -f "$OUT/coupling.jsonl" ] && python3 ten_cate_summary.py "$OUT/coupling.jsonl"
tail -n 3 "$OUT"/err_*.txt 2>/dev/null | grep -v "^$" | tail -n 12
