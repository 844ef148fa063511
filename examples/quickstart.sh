#!/usr/bin/env bash
# Set up and run the main job: train SDP on the real Push-T demonstrations, watch it push the T,
# and price its spikes.
#
#   bash examples/quickstart.sh [ZARR]        (default ../shared/data/pusht/pusht_cchi_v7_replay.zarr)
#
# Creates .venv (Python 3.12 through pyenv) if it is missing, installs this package, converts the
# demonstrations to outputs/data/pusht_keypoints, trains SDP for STEPS steps with a small U-Net,
# evaluates it on EPISODES gym-pusht episodes with its default sampler, DDIM-10 (videos of the
# first ones), and runs the energy report on dataset frames. About 15 minutes on 2 CPU cores after the install.
#
# The budget is one variable away (each of STEPS, EPISODES, DOWN_DIMS, EMBED, BATCH also overrides):
#   BUDGET=cpu bash examples/quickstart.sh      # the CPU budget of docs/results.md: 3000 steps, 50 episodes
#   BUDGET=paper bash examples/quickstart.sh    # the paper's: 200k steps, U-Net (256, 512, 1024), batch 256 (a GPU)
set -euo pipefail
cd "$(dirname "$0")/.."
ZARR=${1:-../shared/data/pusht/pusht_cchi_v7_replay.zarr}
case ${BUDGET:-quick} in
  quick) steps=300 episodes=20 dims=[64,128,256] embed=128 batch=64 ;;
  cpu) steps=3000 episodes=50 dims=[64,128,256] embed=128 batch=64 ;;
  paper) steps=200000 episodes=50 dims=[256,512,1024] embed=256 batch=256 ;;
  *) echo "BUDGET must be quick, cpu or paper, got '$BUDGET'" >&2; exit 2 ;;
esac
STEPS=${STEPS:-$steps}
EPISODES=${EPISODES:-$episodes}
DOWN_DIMS=${DOWN_DIMS:-$dims}
EMBED=${EMBED:-$embed}
BATCH=${BATCH:-$batch}
# one torch thread beside one data-loader worker: on 2 cores, two threads and the worker run slower
export HF_HUB_OFFLINE=1 PYENV_VERSION=3.12.1 OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}

[ -x .venv/bin/python ] || python3.12 -m venv .venv
.venv/bin/pip install -q '.[test]'
export PATH="$PWD/.venv/bin:$PATH"

DATA=outputs/data/pusht_keypoints
[ -d "$DATA" ] || lerobot-sdp-convert-pusht "$ZARR" --repo-id local/pusht_keypoints --root "$DATA"

RUN=outputs/train/sdp_pusht_quickstart
EVAL=outputs/eval/sdp_pusht_quickstart
rm -rf "$RUN" "$EVAL"
lerobot-train --config_path=configs/sdp_pusht_keypoints.json \
  --dataset.repo_id=local/pusht_keypoints --dataset.root="$DATA" \
  --policy.down_dims="$DOWN_DIMS" --policy.diffusion_step_embed_dim="$EMBED" \
  --batch_size="$BATCH" --steps="$STEPS" --save_freq="$STEPS" --log_freq=100 --env_eval_freq=0 \
  --num_workers=1 --output_dir="$RUN"

MODEL="$RUN/checkpoints/last/pretrained_model"
lerobot-eval --policy.path="$MODEL" \
  --env.type=pusht --env.obs_type=environment_state_agent_pos \
  --eval.n_episodes="$EPISODES" --eval.batch_size="$EPISODES" --eval.use_async_envs=false --seed=1000 \
  --output_dir="$EVAL"

lerobot-sdp-energy --policy.path="$MODEL" --dataset.repo_id=local/pusht_keypoints --dataset.root="$DATA" \
  --n-batches 1 --batch-size 32 --output-dir "$EVAL/energy"

python - "$EVAL" <<'EOF'
import json, sys
from pathlib import Path

out = Path(sys.argv[1])
o = json.loads((out / "eval_info.json").read_text())["overall"]
e = json.loads((out / "energy" / "energy.json").read_text())["totals"]["per_action_chunk"]
videos = sorted((out / "videos").rglob("*.mp4"))
print(f"\nPush-T coverage {o['avg_max_reward']:.3f}, success {o['pc_success']:.0f}% over {o['n_episodes']} episodes (DDIM-10)")
print(f"videos: {videos[0].parent if videos else 'none'} ({len(videos)} files)")
print(f"energy per action chunk (fp32, 45 nm): SDP {e['energy_snn_uJ']:.1f} uJ, "
      f"the ANN of the same width {e['energy_ann_uJ']:.1f} uJ ({e['reduction_pct']:.1f}% less); report in {out / 'energy'}")
EOF
