#!/usr/bin/env bash
# The budget trend: SDP's recipe alone, a pure SNN (the same-width ANN's weights as warm start, that
# ANN as teacher, the spike budget; --refiner_down_dims=none) and that ANN, trained by
# `lerobot-sdp-train-with-teacher` at U-Net WIDTH ([32,64,128]) for each of STEPS_LIST ("3000 10000
# 20000") lerobot-train steps and each training seed of SEEDS ("1000 1001"), batch 64, one torch
# thread per run, the seeds side by side. Then `benchmarks.steps_frontier eval` scores each policy
# at DDIM-10 with lerobot-eval, EVAL_EPISODES (100) episodes at each env seed of EVAL_SEEDS ("1000
# 2000 4000"), into "$RESULTS/trend_<steps>_s<seed>.json" (the episodes' videos stay in OUT), and
# `benchmarks.steps_frontier trend` draws "$RESULTS/budget_trend.png" from every record there.
#
#   DATASET_ROOT=outputs/data/pusht_keypoints STEPS_LIST="3000 10000" bash benchmarks/train_budget_trend.sh
#
# Every stage resumes: a run from its last checkpoint, an evaluation from its last env seed. A point's
# record lands as soon as its evaluation does, so commit each as it lands. Convert the dataset first:
# lerobot-sdp-convert-pusht ZARR --repo-id local/pusht_keypoints --root "$DATASET_ROOT".
set -euo pipefail
here=$(cd "$(dirname "$0")/.." && pwd)
: "${DATASET_ROOT:?set DATASET_ROOT to a converted Push-T keypoints dataset}"
OUT=${OUT:-outputs/budget_trend}
RESULTS=${RESULTS:-$here/benchmarks/results/budget_trend}
WIDTH=${WIDTH:-[32,64,128]}
STEPS_LIST=${STEPS_LIST:-3000 10000 20000}
SEEDS=${SEEDS:-1000 1001}
EVAL_EPISODES=${EVAL_EPISODES:-100}
EVAL_SEEDS=${EVAL_SEEDS:-1000 2000 4000}
export HF_HUB_OFFLINE=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
mkdir -p "$OUT" "$RESULTS"
OUT=$(cd "$OUT" && pwd) DATASET_ROOT=$(cd "$DATASET_ROOT" && pwd)
cd "$here"  # benchmarks/ and configs/ are read from the checkout

point() {  # steps seed
  local steps=$1 seed=$2 run="$OUT/steps$1_s$2"
  lerobot-sdp-train-with-teacher --dataset.repo_id=local/pusht_keypoints --dataset.root="$DATASET_ROOT" \
    --output_dir="$run" --seed="$seed" --steps="$steps" --policy.down_dims="$WIDTH" \
    --refiner_down_dims=none > "$run.log" 2>&1
  # shellcheck disable=SC2086  # EVAL_SEEDS is a list
  python -m benchmarks.steps_frontier eval "$OUT/trend_${steps}_s$seed.json" --samplers DDIM-10 \
    --dataset.root="$DATASET_ROOT" --env-seeds $EVAL_SEEDS --episodes "$EVAL_EPISODES" \
    --policy "ANN $WIDTH, $steps steps, seed $seed=$run/ann/checkpoints/last/pretrained_model" \
    --policy "SDP recipe $WIDTH, $steps steps, seed $seed=$run/sdp/checkpoints/last/pretrained_model" \
    > "$run.eval.log" 2>&1
  cp "$OUT/trend_${steps}_s$seed.json" "$RESULTS/"  # the record; its episodes' videos stay in $OUT
  grep "env seed" "$run.eval.log"
}

for seed in $SEEDS; do  # one process per training seed, its budgets in turn
  (for steps in $STEPS_LIST; do point "$steps" "$seed"; done) &
done
wait
python -m benchmarks.steps_frontier trend "$RESULTS"/trend_*.json --output "$RESULTS/budget_trend.png"
