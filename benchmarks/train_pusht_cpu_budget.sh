#!/usr/bin/env bash
# Train SDP, the matched LeRobot `diffusion` ANN and SDP's ablations on the converted Push-T keypoints
# dataset, side by side, on a CPU budget far below the paper's: a small U-Net (64, 128, 256), batch 64,
# STEPS steps, one torch thread per run, JOBS runs at a time. Episodes 196-205 are held out (the recipes
# train on 0-195) for benchmarks/validation_mse.py.
#
#   DATASET_ROOT=~/data/pusht_keypoints OUT=~/runs STEPS=3000 bash benchmarks/train_pusht_cpu_budget.sh
#
# RUNS picks runs by name (default: "sdp ann sdp_fixed sdp_ts1 sdp_ts2 sdp_ts8"; the names below), SEED
# (1000) the training seed, TRAIN_ARGS extra lerobot-train arguments for every run (e.g.
# --policy.lif_tau=1.0). Each run is a recipe of configs/ plus --policy.* overrides: the ablations are
# one-field changes of configs/sdp_pusht_keypoints.json. The ANN recipe matches SDP's training choices
# (sample prediction, lr 1e-3).
# Each run is then evaluated with lerobot-eval: EVAL_EPISODES (50) Push-T episodes, with the recipe's sampler
# (DDIM-10; the results' DDPM-100 runs predate that default: --policy.noise_scheduler_type=DDPM), seed 1000,
# written to "$OUT/$name.eval/eval_info.json" (EVAL_EPISODES=0 skips it).
#
# Convert the dataset first: lerobot-sdp-convert-pusht ZARR --root "$DATASET_ROOT".
set -euo pipefail
here=$(cd "$(dirname "$0")/.." && pwd)
: "${DATASET_ROOT:?set DATASET_ROOT to a converted Push-T keypoints dataset}"
OUT=${OUT:-outputs/pusht_cpu_budget}
STEPS=${STEPS:-3000}
SEED=${SEED:-1000}
JOBS=${JOBS:-2}
EVAL_EPISODES=${EVAL_EPISODES:-50}
SAVE_FREQ=${SAVE_FREQ:-$((STEPS / 4))}
export HF_HUB_OFFLINE=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1

run() {  # name config overrides...
  local name=$1 config=$2; shift 2
  local start; start=$(date +%s)
  lerobot-train --config_path="$here/configs/$config" "$@" \
    --dataset.repo_id=local/pusht_keypoints --dataset.root="$DATASET_ROOT" \
    --policy.down_dims='[64,128,256]' --policy.diffusion_step_embed_dim=128 \
    --batch_size=64 --steps="$STEPS" --save_freq="$SAVE_FREQ" --log_freq=100 --seed="$SEED" \
    --env_eval_freq=0 --num_workers=1 --output_dir="$OUT/$name" ${TRAIN_ARGS:-} > "$OUT/$name.log" 2>&1
  echo "$name: $STEPS steps in $(( $(date +%s) - start )) s" | tee "$OUT/$name.wall_time"
  [ "$EVAL_EPISODES" -gt 0 ] || return 0
  lerobot-eval --policy.path="$OUT/$name/checkpoints/$(printf %06d "$STEPS")/pretrained_model" \
    --env.type=pusht --env.obs_type=environment_state_agent_pos --eval.n_episodes="$EVAL_EPISODES" \
    --eval.batch_size="$EVAL_EPISODES" --eval.use_async_envs=false --seed=1000 \
    --output_dir="$OUT/$name.eval" > "$OUT/$name.eval.log" 2>&1
  python -c "import json,sys; o=json.load(open(sys.argv[1]))['overall']; \
print(f\"$name: coverage {o['avg_max_reward']:.3f}, success {o['pc_success']:.0f}%\")" "$OUT/$name.eval/eval_info.json"
}
sdp=sdp_pusht_keypoints.json
declare -A RECIPE=(  # name -> recipe and --policy.* overrides
  [sdp]="$sdp"
  [ann]=diffusion_pusht_keypoints.json
  [sdp_paper]=sdp_pusht_keypoints_paper.json
  [sdp_fixed]="$sdp --policy.threshold_mode=fixed"                   # Table II / IV: one fixed threshold
  [sdp_ts1]="$sdp --policy.snn_timesteps=1"                          # Table III: T_S = 1, 2, 8
  [sdp_ts2]="$sdp --policy.snn_timesteps=2"
  [sdp_ts8]="$sdp --policy.snn_timesteps=8"
  [sdp_no_skip]="$sdp --policy.condition_skip=false"                 # the defaults, one lever off
  [sdp_no_stagger]="$sdp --policy.threshold_stagger=0 --policy.norm_over_time=false"
  [sdp_no_levers]="$sdp --policy.threshold_stagger=0 --policy.norm_over_time=false --policy.condition_skip=false"
)
mkdir -p "$OUT"
for name in ${RUNS:-sdp ann sdp_fixed sdp_ts1 sdp_ts2 sdp_ts8}; do
  [ -n "${RECIPE[$name]:-}" ] || { echo "unknown run '$name'; known: ${!RECIPE[*]}" >&2; exit 2; }
  while [ "$(jobs -rp | wc -l)" -ge "$JOBS" ]; do wait -n; done
  # shellcheck disable=SC2086  # the recipe string is a config file and its overrides
  run "$name" ${RECIPE[$name]} &
done
wait
