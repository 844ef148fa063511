#!/usr/bin/env bash
# Train SDP and the matched LeRobot `diffusion` ANN on scripted robosuite demonstrations of one
# RoboMimic task, side by side, on a CPU budget: the recipes' settings (Chi et al.'s low-dim
# setting) with a small U-Net (64, 128, 256), batch 64, STEPS steps, one torch thread per run. Each
# run is then evaluated with lerobot-eval on EVAL_EPISODES (50) episodes of the task, seed 1000,
# batches of 10 envs, DDPM-100, written to "$OUT/$name.eval/eval_info.json"; python -m benchmarks.robosuite_summary
# then collects the folder into "$OUT/summary.json" and prints a table.
#
#   lerobot-sdp-robosuite-demos --task Lift --n-episodes 200 --root ~/data/robosuite_lift
#   TASK=lift DATASET_ROOT=~/data/robosuite_lift OUT=~/runs/robosuite STEPS=2000 bash benchmarks/train_robosuite_cpu_budget.sh
#
# TASK: lift or can (PickPlaceCan); RUNS (default "sdp ann"), SEED (1000), JOBS (2), TRAIN_ARGS extra
# lerobot-train arguments for every run. The SDP recipes train SDP's defaults; docs/robosuite.md's rows
# without the levers add TRAIN_ARGS="--policy.threshold_stagger=0 --policy.norm_over_time=false
# --policy.condition_skip=false".
set -euo pipefail
here=$(cd "$(dirname "$0")/.." && pwd)
: "${DATASET_ROOT:?set DATASET_ROOT to a dataset written by lerobot-sdp-robosuite-demos}"
TASK=${TASK:-lift}
declare -A ROBOSUITE_TASK=([lift]=Lift [can]=PickPlaceCan)
[ -n "${ROBOSUITE_TASK[$TASK]:-}" ] || { echo "unknown TASK '$TASK'; known: ${!ROBOSUITE_TASK[*]}" >&2; exit 2; }
OUT=${OUT:-outputs/robosuite_cpu_budget}
STEPS=${STEPS:-2000}
SEED=${SEED:-1000}
JOBS=${JOBS:-2}
EVAL_EPISODES=${EVAL_EPISODES:-50}
SAVE_FREQ=${SAVE_FREQ:-$STEPS}
export HF_HUB_OFFLINE=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 MUJOCO_GL=${MUJOCO_GL:-egl}

run() {  # name config
  local start; start=$(date +%s)
  lerobot-train --config_path="$here/configs/$2" \
    --dataset.repo_id="local/robosuite_${ROBOSUITE_TASK[$TASK],,}" --dataset.root="$DATASET_ROOT" \
    --policy.down_dims='[64,128,256]' --policy.diffusion_step_embed_dim=128 \
    --batch_size=64 --steps="$STEPS" --save_freq="$SAVE_FREQ" --log_freq=100 --seed="$SEED" \
    --env_eval_freq=0 --num_workers=1 --output_dir="$OUT/$1" ${TRAIN_ARGS:-} > "$OUT/$1.log" 2>&1
  echo "$1: $STEPS steps in $(( $(date +%s) - start )) s" | tee "$OUT/$1.wall_time"
  [ "$EVAL_EPISODES" -gt 0 ] || return 0
  start=$(date +%s)
  lerobot-eval --policy.path="$OUT/$1/checkpoints/$(printf %06d "$STEPS")/pretrained_model" \
    --env.type=robosuite --env.task="${ROBOSUITE_TASK[$TASK]}" --eval.n_episodes="$EVAL_EPISODES" \
    --eval.batch_size=10 --eval.use_async_envs=false --seed=1000 \
    --output_dir="$OUT/$1.eval" > "$OUT/$1.eval.log" 2>&1
  python -c "import json,sys; o=json.load(open(sys.argv[1]))['overall']; \
print(f\"$1: success {o['pc_success']:.0f}% over {o['n_episodes']} episodes, eval $(( $(date +%s) - start )) s\")" \
    "$OUT/$1.eval/eval_info.json" | tee "$OUT/$1.eval.summary"
}
declare -A CONFIG=([sdp]=sdp_robosuite_$TASK.json [ann]=diffusion_robosuite_$TASK.json)
mkdir -p "$OUT"
for name in ${RUNS:-sdp ann}; do
  [ -n "${CONFIG[$name]:-}" ] || { echo "unknown run '$name'; known: ${!CONFIG[*]}" >&2; exit 2; }
  while [ "$(jobs -rp | wc -l)" -ge "$JOBS" ]; do wait -n; done
  run "$name" "${CONFIG[$name]}" &
done
wait
PYTHONPATH="$here" python -m benchmarks.robosuite_summary "$OUT" --output "$OUT/summary.json"
