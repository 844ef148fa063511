"""End to end through LeRobot's own tools, in subprocesses: lerobot-train, --resume, lerobot-eval, Hub ids."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from .hub_cache import publish_to_cache

BIN = Path(sys.executable).parent
TINY_POLICY = [
    "--policy.down_dims=[16,32,64]",
    "--policy.diffusion_step_embed_dim=16",
    "--policy.num_inference_steps=2",
    "--policy.device=cpu",
    "--policy.push_to_hub=false",
]


def _run(tool, *args, env_extra=None, timeout=600):
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", **(env_extra or {})}
    proc = subprocess.run(
        [str(BIN / tool), *args], capture_output=True, text=True, env=env, timeout=timeout
    )
    assert proc.returncode == 0, f"{tool} failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-5000:]}"
    return proc.stdout + proc.stderr


def make_tiny_pusht_dataset(root: Path, n_episodes: int = 2, length: int = 40):
    """A Push-T-shaped LeRobotDataset (keypoints in pixels) written with LeRobotDataset.create."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_sdp.convert_pusht import PUSHT_TASK, pusht_features

    rng = np.random.default_rng(0)
    dataset = LeRobotDataset.create("local/tiny_pusht", fps=10, features=pusht_features(False), root=root, use_videos=False)
    for _ in range(n_episodes):
        for i in range(length):
            dataset.add_frame(
                {
                    "observation.state": rng.uniform(0, 512, 2).astype(np.float32),
                    "observation.environment_state": rng.uniform(0, 512, 16).astype(np.float32),
                    "action": rng.uniform(0, 512, 2).astype(np.float32),
                    "next.reward": np.array([rng.uniform()], np.float32),
                    "next.success": np.array([False]),
                    "next.done": np.array([i == length - 1]),
                    "task": PUSHT_TASK,
                }
            )
        dataset.save_episode()
    dataset.finalize()
    return root


def _thresholds(model_file: Path) -> torch.Tensor:
    weights = load_file(model_file)
    m = torch.cat([v for k, v in sorted(weights.items()) if k.endswith(".m")])
    return m / torch.sqrt(1 + m**2)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """lerobot-train --policy.type=sdp for 4 steps on a dataset made in the test."""
    tmp = tmp_path_factory.mktemp("cli")
    data = make_tiny_pusht_dataset(tmp / "tiny_pusht")
    out = tmp / "train"
    log = _run(
        "lerobot-train",
        "--policy.type=sdp",
        "--dataset.repo_id=local/tiny_pusht",
        f"--dataset.root={data}",
        "--env.type=pusht",
        "--env.obs_type=environment_state_agent_pos",
        *TINY_POLICY,
        # a large learning rate and no warmup so that 4 steps visibly move the thresholds
        "--policy.optimizer_lr=0.01",
        "--policy.scheduler_warmup_steps=0",
        "--steps=4",
        "--save_freq=4",
        "--log_freq=2",
        "--batch_size=4",
        "--num_workers=0",
        "--env_eval_freq=0",
        f"--output_dir={out}",
    )
    return tmp, data, out, log


def test_lerobot_train_writes_an_sdp_checkpoint(trained):
    _, _, out, log = trained
    model_dir = out / "checkpoints" / "000004" / "pretrained_model"
    for name in ("config.json", "model.safetensors", "policy_preprocessor.json", "policy_postprocessor.json"):
        assert (model_dir / name).is_file(), name
    assert list(model_dir.glob("policy_preprocessor_step_*_normalizer_processor.safetensors"))
    assert list(model_dir.glob("policy_postprocessor_step_*_unnormalizer_processor.safetensors"))
    config = json.loads((model_dir / "config.json").read_text())
    assert config["type"] == "sdp" and config["snn_timesteps"] == 4
    assert config["normalization_mapping"]["ENV"] == "MIN_MAX"
    # the spiking diagnostics reach lerobot-train's log line
    assert "firing_rate:" in log and "threshold_mean:" in log
    assert not torch.allclose(_thresholds(model_dir / "model.safetensors"), torch.tensor(0.5))


def test_resume_keeps_optimizer_state_and_thresholds(trained):
    _, _, out, _ = trained
    _run(
        "lerobot-train",
        f"--config_path={out / 'checkpoints' / '000004' / 'pretrained_model' / 'train_config.json'}",
        "--resume=true",
        "--steps=6",
        "--save_freq=2",
    )
    step6 = out / "checkpoints" / "000006"
    assert json.loads((step6 / "training_state" / "training_step.json").read_text())["step"] == 6
    adam = load_file(step6 / "training_state" / "optimizer_state.safetensors")
    assert {float(v) for k, v in adam.items() if k.endswith("/step")} == {6.0}  # 4 restored + 2 new
    before = _thresholds(out / "checkpoints" / "000004" / "pretrained_model" / "model.safetensors")
    after = _thresholds(step6 / "pretrained_model" / "model.safetensors")
    moved_in_training = (before - 0.5).abs().mean()
    # two more steps move thresholds far less than a restart from theta = 0.5 would undo
    assert (after - before).abs().mean() < moved_in_training


def test_finetune_from_sdp_checkpoint(trained):
    tmp, data, out, _ = trained
    model_dir = out / "checkpoints" / "000004" / "pretrained_model"
    ft = tmp / "finetune"
    _run(
        "lerobot-train",
        f"--policy.path={model_dir}",
        "--policy.push_to_hub=false",
        "--dataset.repo_id=local/tiny_pusht",
        f"--dataset.root={data}",
        "--env.type=pusht",
        "--env.obs_type=environment_state_agent_pos",
        "--steps=2",
        "--save_freq=2",
        "--batch_size=4",
        "--num_workers=0",
        "--env_eval_freq=0",
        f"--output_dir={ft}",
    )
    assert json.loads((ft / "checkpoints" / "000002" / "pretrained_model" / "config.json").read_text())["type"] == "sdp"


def _eval(policy_path, out_dir, env_extra=None):
    _run(
        "lerobot-eval",
        f"--policy.path={policy_path}",
        "--env.type=pusht",
        "--env.obs_type=environment_state_agent_pos",
        "--eval.n_episodes=2",
        "--eval.batch_size=2",
        "--eval.use_async_envs=false",
        "--policy.device=cpu",
        f"--output_dir={out_dir}",
        env_extra=env_extra,
    )
    info = json.loads((out_dir / "eval_info.json").read_text())
    overall = info["overall"]
    assert overall["n_episodes"] == 2
    assert 0.0 <= overall["avg_max_reward"] <= 1.0
    return info


def test_lerobot_eval_rolls_out_in_gym_pusht(trained):
    tmp, _, out, _ = trained
    _eval(out / "checkpoints" / "000004" / "pretrained_model", tmp / "eval_local")


def test_lerobot_eval_from_hub_repo_id_offline(trained):
    tmp, _, out, _ = trained
    cache = tmp / "hf_cache"
    publish_to_cache(out / "checkpoints" / "000004" / "pretrained_model", "someuser/sdp-tiny", cache / "hub")
    _eval("someuser/sdp-tiny", tmp / "eval_hub", env_extra={"HF_HOME": str(cache), "HF_HUB_CACHE": str(cache / "hub")})


def test_energy_command_on_a_trained_checkpoint(trained):
    tmp, data, out, _ = trained
    report_dir = tmp / "energy"
    log = _run(
        "lerobot-sdp-energy",
        f"--policy.path={out / 'checkpoints' / '000004' / 'pretrained_model'}",
        "--dataset.repo_id=local/tiny_pusht",
        f"--dataset.root={data}",
        "--n-batches=1",
        "--batch-size=4",
        f"--output-dir={report_dir}",
    )
    assert "reduction" in log and "Measuring firing rates" in log
    result = json.loads((report_dir / "energy.json").read_text())
    assert result["n_samples"] == 4 and result["totals"]["per_action_chunk"]["num_inference_steps"] == 2
    assert all(0 <= r["firing_rate"] <= 1 for r in result["snn_layers"] if r["kind"] == "spike")
    for name in ("firing_rates.png", "thresholds.png", "energy.png"):
        assert (report_dir / name).stat().st_size > 5000
