#!/usr/bin/env bash
# Train image SDP and the image LeRobot `diffusion` ANN (configs/*_pusht_image.json: ResNet-18 from
# scratch, crop 84, GroupNorm, spatial softmax) side by side on a CPU budget far below the recipes'
# 200k steps: U-Net (64, 128, 256), batch BATCH (32), STEPS steps, one torch thread per run, both at
# once. A run resumes from its last checkpoint (a finished one is kept). Then `benchmarks.steps_frontier eval` prices
# each policy's chunk (the image encoder included) and scores it with lerobot-eval on image Push-T
# (pixels_agent_pos), EVAL_EPISODES (100) episodes at each env seed of EVAL_SEEDS ("1000 2000"),
# DDIM-10, into "$OUT/image_<run>.json" (EVAL_EPISODES=0 skips it).
#
#   DATASET_ROOT=~/data/pusht_image OUT=~/runs/image STEPS=1500 bash benchmarks/train_pusht_image_cpu_budget.sh
#
# RUNS picks runs by name ("sdp ann"; also sdp_spiking_encoder), SEED (1000) the training seed,
# THREADS (1) the torch threads per run, TRAIN_ARGS extra lerobot-train arguments for every run.
# Convert the dataset first:
# lerobot-sdp-convert-pusht ZARR --images --repo-id local/pusht_image --root "$DATASET_ROOT".
set -euo pipefail
here=$(cd "$(dirname "$0")/.." && pwd)
: "${DATASET_ROOT:?set DATASET_ROOT to a converted Push-T image dataset (--images)}"
OUT=${OUT:-outputs/pusht_image_cpu_budget}
STEPS=${STEPS:-1500}
BATCH=${BATCH:-32}
SEED=${SEED:-1000}
EVAL_EPISODES=${EVAL_EPISODES:-100}
EVAL_SEEDS=${EVAL_SEEDS:-1000 2000}
THREADS=${THREADS:-1}
export HF_HUB_OFFLINE=1 OMP_NUM_THREADS=$THREADS MKL_NUM_THREADS=$THREADS
declare -A RECIPE=(
  [sdp]="sdp_pusht_image.json"
  [ann]="diffusion_pusht_image.json"
  [sdp_spiking_encoder]="sdp_pusht_image.json --policy.vision_backbone=spiking_resnet18"
)

run() {  # name config overrides...
  local name=$1 config=$2; shift 2
  local last="$OUT/$name/checkpoints/last/pretrained_model"
  if [ -d "$OUT/$name/checkpoints/$(printf %06d "$STEPS")" ]; then
    return 0  # trained
  elif [ -f "$last/train_config.json" ]; then  # resume: the saved config carries every override
    lerobot-train --config_path="$last/train_config.json" --resume=true >> "$OUT/$name.log" 2>&1
  else
    lerobot-train --config_path="$here/configs/$config" "$@" \
      --dataset.repo_id=local/pusht_image --dataset.root="$DATASET_ROOT" \
      --policy.down_dims='[64,128,256]' --batch_size="$BATCH" --steps="$STEPS" \
      --save_freq=$((STEPS / 3)) --log_freq=50 --seed="$SEED" --env_eval_freq=0 --num_workers=1 \
      --output_dir="$OUT/$name" ${TRAIN_ARGS:-} > "$OUT/$name.log" 2>&1
  fi
}

mkdir -p "$OUT"
OUT=$(cd "$OUT" && pwd) DATASET_ROOT=$(cd "$DATASET_ROOT" && pwd)
for name in ${RUNS:-sdp ann}; do
  [ -n "${RECIPE[$name]:-}" ] || { echo "unknown run '$name'; known: ${!RECIPE[*]}" >&2; exit 2; }
  # shellcheck disable=SC2086  # the recipe string is a config file and its overrides
  run "$name" ${RECIPE[$name]} &
done
wait
[ "$EVAL_EPISODES" -gt 0 ] || exit 0
cd "$here"  # benchmarks/ is run from the checkout
for name in ${RUNS:-sdp ann}; do  # one record per policy, both at once
  # shellcheck disable=SC2086  # EVAL_SEEDS is a list
  python -m benchmarks.steps_frontier eval "$OUT/image_$name.json" --samplers DDIM-10 \
    --policy "$name=$OUT/$name/checkpoints/$(printf %06d "$STEPS")/pretrained_model" \
    --dataset.repo_id=local/pusht_image --dataset.root="$DATASET_ROOT" --env-seeds $EVAL_SEEDS \
    --episodes "$EVAL_EPISODES" > "$OUT/image_$name.eval.log" 2>&1 &
done
wait
cat "$OUT"/image_*.eval.log | grep "env seed"
