#!/usr/bin/env bash
# Set everything up and run the main job: train SDP on the real Push-T demonstrations, evaluate it.
#
#   bash benchmarks/quickstart.sh [ZARR]        (default ../shared/data/pusht/pusht_cchi_v7_replay.zarr)
#
# Creates .venv (Python 3.12 through pyenv), installs this package, converts the demonstrations to
# outputs/data/pusht_keypoints, trains SDP with the CPU budget of the README's Results table
# (U-Net (64, 128, 256), batch 64, STEPS=3000) and evaluates it on 50 gym-pusht episodes.
# STEPS, DOWN_DIMS, EMBED and BATCH override the budget; the paper's setting is configs/sdp_pusht_keypoints.json as is.
set -euo pipefail
cd "$(dirname "$0")/.."
ZARR=${1:-../shared/data/pusht/pusht_cchi_v7_replay.zarr}
STEPS=${STEPS:-3000}
DOWN_DIMS=${DOWN_DIMS:-[64,128,256]}
BATCH=${BATCH:-64}
EMBED=${EMBED:-128}
export HF_HUB_OFFLINE=1 PYENV_VERSION=3.12.1

[ -x .venv/bin/python ] || python3.12 -m venv .venv
.venv/bin/pip install -q '.[test]'
export PATH="$PWD/.venv/bin:$PATH"

DATA=outputs/data/pusht_keypoints
[ -d "$DATA" ] || lerobot-sdp-convert-pusht "$ZARR" --repo-id local/pusht_keypoints --root "$DATA"

RUN=outputs/train/sdp_pusht_quickstart
rm -rf "$RUN"
lerobot-train --config_path=configs/sdp_pusht_keypoints.json \
  --dataset.repo_id=local/pusht_keypoints --dataset.root="$DATA" \
  --policy.down_dims="$DOWN_DIMS" --policy.diffusion_step_embed_dim="$EMBED" \
  --batch_size="$BATCH" --steps="$STEPS" --save_freq="$STEPS" --env_eval_freq=0 --num_workers=2 \
  --output_dir="$RUN"

lerobot-eval --policy.path="$RUN/checkpoints/last/pretrained_model" \
  --env.type=pusht --env.obs_type=environment_state_agent_pos \
  --eval.n_episodes=50 --eval.batch_size=50 --eval.use_async_envs=false --seed=1000 \
  --output_dir=outputs/eval/sdp_pusht_quickstart
python -c "import json; o = json.load(open('outputs/eval/sdp_pusht_quickstart/eval_info.json'))['overall']; \
print(f\"Push-T coverage (avg_max_reward) {o['avg_max_reward']:.3f}, success {o['pc_success']:.1f}% over {o['n_episodes']} episodes\")"
