#!/usr/bin/env bash
# The oracle benchmark: `alva train --evaluator oracle` on the four workspaces, then the report.
#
#   bench/trainer/run_oracle.sh                     # BUDGET=480 s per run, SEEDS="0 1"
#   BUDGET=600 SEEDS="0 1 2" bench/trainer/run_oracle.sh
#
# Runs are sequential, one torch thread each, at nice 10 (the CPU is shared). Each run stops at
# its wall-clock budget (demos and evaluations included). A run whose folder exists is resumed
# (and so skipped once finished). Writes bench/trainer/README.md, curves.png, table.md and copies
# each run's config.json + metrics.csv to bench/trainer/results/ (checkpoints stay in runs/).
set -euo pipefail
cd "$(dirname "$0")/../.."
BUDGET=${BUDGET:-480}
SEEDS=${SEEDS:-"0 1"}
WORKSPACES=${WORKSPACES:-"PickupPutNext OpenPickup KeyUnlock GoToPickup"}
RUNS=${RUNS:-bench/trainer/runs}
PY=${PYTHON:-python}
OUT=bench/trainer

for seed in $SEEDS; do
  for ws in $WORKSPACES; do
    run="$RUNS/oracle-$ws-s$seed"
    if [ -f "$run/finished" ]; then echo "== $ws seed $seed: done already"; else
    resume=()
    [ -f "$run/checkpoint.pt" ] && resume=(--resume)
    echo "== $ws seed $seed (budget ${BUDGET}s) $(date +%T)"
    nice -n 10 "$PY" -m trainer --evaluator oracle --workspace "$ws" --seed "$seed" \
      --config "$OUT/oracle.toml" --time-budget "$BUDGET" --run-dir "$run" --no-progress "${resume[@]}"
    touch "$run/finished"; fi
    mkdir -p "$OUT/results/oracle-$ws-s$seed"
    cp "$run/config.json" "$run/metrics.csv" "$OUT/results/oracle-$ws-s$seed/"
  done
done

"$PY" -m trainer report "$OUT/results" --out "$OUT" --random-baseline --report-name README.md \
  --title "Oracle benchmark: IQL with ground-truth rewards" --preamble "$OUT/preamble.md"
