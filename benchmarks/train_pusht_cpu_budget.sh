#!/usr/bin/env bash
# Train SDP (LCMT), SDP (fixed threshold) and the matched LeRobot `diffusion` ANN on the converted
# Push-T keypoints dataset, side by side, on a CPU budget far below the paper's: a small U-Net
# (64, 128, 256), batch 64, STEPS steps, one torch thread per run. Episodes 196-205 are held out
# (the configs train on 0-195) for the validation action MSE of benchmarks/validation_mse.py.
#
#   DATASET_ROOT=~/data/pusht_keypoints OUT=~/runs STEPS=3000 bash benchmarks/train_pusht_cpu_budget.sh
#
# RUNS picks a subset (default: "sdp sdp_fixed ann").
#
# Convert the dataset first: lerobot-sdp-convert-pusht ZARR --root "$DATASET_ROOT".
set -euo pipefail
here=$(cd "$(dirname "$0")/.." && pwd)
: "${DATASET_ROOT:?set DATASET_ROOT to a converted Push-T keypoints dataset}"
OUT=${OUT:-outputs/pusht_cpu_budget}
STEPS=${STEPS:-3000}
SAVE_FREQ=${SAVE_FREQ:-$((STEPS / 4))}
export HF_HUB_OFFLINE=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1

run() {  # name config
  lerobot-train --config_path="$here/configs/$2" \
    --dataset.repo_id=local/pusht_keypoints --dataset.root="$DATASET_ROOT" \
    --policy.down_dims='[64,128,256]' --policy.diffusion_step_embed_dim=128 \
    --batch_size=64 --steps="$STEPS" --save_freq="$SAVE_FREQ" --log_freq=100 \
    --env_eval_freq=0 --num_workers=1 --output_dir="$OUT/$1" > "$OUT/$1.log" 2>&1
}
declare -A CONFIG=(
  [sdp]=sdp_pusht_keypoints.json
  [sdp_fixed]=sdp_pusht_keypoints_fixed_threshold.json
  [ann]=diffusion_pusht_keypoints.json
)
mkdir -p "$OUT"
for name in ${RUNS:-sdp sdp_fixed ann}; do
  ( start=$(date +%s); run "$name" "${CONFIG[$name]}"
    echo "$name: $STEPS steps in $(( $(date +%s) - start )) s" | tee "$OUT/$name.wall_time" ) &
done
wait
