#!/usr/bin/env bash
# The liquid's time schemes on a GPU, in parts (PARTS):
#   cost     bench_liquid on oil_5rpm, each at a fixed step: Euler at 0.4 ms, RK3 at 1.2 and 1.6 ms (cfl_number 1.7)
#   tencate  ten Cate E3 and E4 at d/h 10 with RK3, nu dt/h^2 0.2, 0.1, 0.05, 0.02 (Euler's rows: gpu_coupling.sh dt)
#   oil      the whole protocol of SCENE (default oil_5rpm) with RK3 at a fixed STEP (default 1.6 ms) for fill SEEDS
#            (default 1), then analyze
#   live     the whole protocol of SCENE (default oil_5rpm) with [liquid] step_control = "live" for each scheme in
#            LIVE (default "rk3"), the step at most LIVE_CAP (default 3.2 ms), for fill SEEDS; then the steps taken
#            over the recorded window and analyze; each viscous term in VISCOSITY (default "explicit"; "explicit
#            crank_nicolson" runs both)
# REPORT=1 also draws each run's report (analyze --report) and brings its figures back as NAME.report.tgz.
# There: source /tmp/devwarp/use.sh && PARTS="cost tencate" bash benchmarks/gpu_schemes.sh; results in $OUT
set -uo pipefail
OUT=${OUT:-/tmp/bench-out}
PARTS=${PARTS:-cost}
STEP=${STEP:-1.6e-3}
SEEDS=${SEEDS:-1}
SCENE=${SCENE:-oil_5rpm}
LIVE=${LIVE:-rk3}
LIVE_CAP=${LIVE_CAP:-3.2e-3}
VISCOSITY=${VISCOSITY:-explicit}
mkdir -p "$OUT"
cd "$(dirname "$0")/.."
has() { [[ " $PARTS " == *" $1 "* ]]; }
# scene SRC DST SEED STEP SCHEME CONTROL: an oil scene with its fill seed, fluid step, scheme and step
# control replaced ([liquid] is the file's last table, so the keys are appended there)
scene() {
  sed -e "s/^seed = 1$/seed = $3/" -e "s/^time_step = .*$/time_step = $4/" \
      -e '/^time_scheme = /d' -e '/^cfl_number = /d' -e '/^step_control = /d' "configs/$1.toml" > "$2"
  printf 'time_scheme = "%s"\nstep_control = "%s"\n' "$5" "$6" >> "$2"
  [ "$5" = rk3 ] && echo 'cfl_number = 1.7' >> "$2"
  return 0
}
# analyze NAME: Table 1 of $OUT/NAME.h5 into NAME.analysis.txt; with REPORT=1 also the report's figures
# (the liquid's mid-plane, the seed's Fig. 5) as NAME.report.tgz; the run file is too large to bring back
analyze() {
  local report=()
  [ "${REPORT:-0}" = 1 ] && report=(--report "$OUT/$1.report")
  warp-tumbler analyze "$OUT/$1.h5" "${report[@]}" 2>&1 | tail -n 25 > "$OUT/$1.analysis.txt"
  tail -n 12 "$OUT/$1.analysis.txt"
  if [ -d "$OUT/$1.report" ]; then tar -czf "$OUT/$1.report.tgz" -C "$OUT" "$1.report" && rm -rf "$OUT/$1.report"; fi
  rm -f "$OUT/$1.h5"
}
nvidia-smi --query-gpu=name,clocks.sm,clocks.mem --format=csv,noheader
RK3=(--set 'liquid.time_scheme="rk3"' --set liquid.cfl_number=1.7)
if has cost; then
  timeout 120 python3 benchmarks/bench_liquid.py --scene oil_5rpm --warm 0.2 --measure 0.4 --out "$OUT/schemes_cost.jsonl" \
    --set 'liquid.time_scheme="euler"' --set liquid.cfl_number=0.5 --set liquid.time_step=4.0e-4 \
    2>&1 | grep -v "^RESULT" | tail -n 3
  for step in 1.2e-3 1.6e-3; do
    timeout 120 python3 benchmarks/bench_liquid.py --scene oil_5rpm --warm 0.2 --measure 0.4 "${RK3[@]}" \
      --set liquid.time_step=$step --out "$OUT/schemes_cost.jsonl" 2>&1 | grep -v "^RESULT" | tail -n 3
  done
fi
if has tencate; then
  for case in E3 E4; do
    timeout 200 python3 benchmarks/bench_ten_cate.py --duration 1.4 --case $case --set time_scheme=rk3 --set cfl_number=1.7 \
      --viscous-number 0.2 0.1 0.05 0.02 --out "$OUT/schemes_tencate.jsonl" > /dev/null 2>"$OUT/err_tencate_$case.txt"
  done
  python3 benchmarks/ten_cate_summary.py "$OUT/schemes_tencate.jsonl"
fi
if has oil; then
  for seed in $SEEDS; do
    name="${SCENE}_rk3_fixed_s$seed"
    scene "$SCENE" "$OUT/$name.toml" "$seed" "$STEP" rk3 fixed
    start=$(date +%s)
    timeout 560 warp-tumbler simulate "$OUT/$name.toml" --out "$OUT/$name.h5" --quiet > "$OUT/$name.txt" 2>&1
    echo "$SCENE rk3 seed $seed step $STEP: exit $? wall $(( $(date +%s) - start )) s"
    tail -n 4 "$OUT/$name.txt"
    analyze "$name"
  done
fi
if has live; then
  for scheme in $LIVE; do
   for viscosity in $VISCOSITY; do
    for seed in $SEEDS; do
      name="${SCENE}_live_${scheme}_s$seed"
      [ "$viscosity" = explicit ] || name="${SCENE}_live_${scheme}_${viscosity}_s$seed"
      scene "$SCENE" "$OUT/$name.toml" "$seed" "$LIVE_CAP" "$scheme" live
      echo "viscosity_scheme = \"$viscosity\"" >> "$OUT/$name.toml"
      start=$(date +%s)
      timeout 560 warp-tumbler simulate "$OUT/$name.toml" --out "$OUT/$name.h5" --quiet > "$OUT/$name.txt" 2>&1
      echo "$SCENE live $scheme $viscosity viscosity seed $seed cap $LIVE_CAP: exit $? wall $(( $(date +%s) - start )) s"
      tail -n 3 "$OUT/$name.txt"
      python3 - "$OUT/$name.h5" <<'PY' | tee "$OUT/$name.steps.txt"
import sys, h5py, numpy as np
with h5py.File(sys.argv[1], "r") as f:
    s = f["snapshots"]
    dt, t = s["fluid_time_step"][1:], s["time"][1:]
    print(f"recorded window {t[0]:.2f}-{t[-1]:.2f} s: fluid step mean {dt.mean()*1e3:.3f} ms (time-weighted "
          f"{len(dt) / np.sum(1.0 / dt) * 1e3:.3f}), min {dt.min()*1e3:.3f}, max {dt.max()*1e3:.3f} ms; "
          f"rejections {int(s['fluid_step_rejections'][-1])}; worst dt/limit {float(s['fluid_worst_step_ratio'][-1]):.3f}; "
          f"wall {float(s['wall_time'][-1]):.1f} s")
PY
      analyze "$name"
    done
   done
  done
fi
