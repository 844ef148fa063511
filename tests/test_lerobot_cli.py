"""End to end through LeRobot's own tools, in subprocesses: lerobot-train, --resume, lerobot-eval, Hub ids."""

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from benchmarks import serve_check

from .conftest import fits_sdp, make_tiny_pusht_dataset, save_ann
from .hub_cache import publish_to_cache

pytestmark = pytest.mark.slow  # every test here needs a LeRobot CLI run in a subprocess

BIN = Path(sys.executable).parent
TINY_POLICY = [
    "--policy.down_dims=[16,32,64]",
    "--policy.diffusion_step_embed_dim=16",
    "--policy.num_inference_steps=2",
    "--policy.device=cpu",
    "--policy.push_to_hub=false",
]
# a two-step run that saves its checkpoint and skips the env evaluation
TWO_STEPS = ["--steps=2", "--save_freq=2", "--batch_size=4", "--num_workers=0", "--env_eval_freq=0"]


def _run(tool, *args, env_extra=None, timeout=600):
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", **(env_extra or {})}
    proc = subprocess.run([str(BIN / tool), *args], capture_output=True, text=True, env=env, timeout=timeout)
    assert proc.returncode == 0, (
        f"{tool} failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-5000:]}"
    )
    return proc.stdout + proc.stderr


def _thresholds(model_file: Path) -> torch.Tensor:
    weights = load_file(model_file)
    m = torch.cat([v for k, v in sorted(weights.items()) if k.endswith(".m")])
    return m / torch.sqrt(1 + m**2)


def _flat_weights(model_file: Path) -> torch.Tensor:
    weights = load_file(model_file)
    return torch.cat([weights[k].flatten().float() for k in sorted(weights)])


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
        "--save_freq=2",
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
    # The weights go on from step 4 along the same path: steps 5-6 point the way steps 3-4 did
    # (Adam's restored momentum; measured cosine 0.96, as for an uninterrupted run). Re-initialised
    # weights with the same seed would retrace steps 1-2 from the start (cosine -1 to steps 3-4);
    # with another init they would land far away (a norm far above two steps').
    w2, w4, w6 = (
        _flat_weights(out / "checkpoints" / step / "pretrained_model" / "model.safetensors")
        for step in ("000002", "000004", "000006")
    )
    assert torch.nn.functional.cosine_similarity(w6 - w4, w4 - w2, dim=0) > 0.5
    assert (w6 - w4).norm() < (w4 - w2).norm()
    assert not torch.allclose(
        _thresholds(step6 / "pretrained_model" / "model.safetensors"), torch.tensor(0.5)
    )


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
        *TWO_STEPS,
        f"--output_dir={ft}",
    )
    assert (
        json.loads((ft / "checkpoints" / "000002" / "pretrained_model" / "config.json").read_text())["type"]
        == "sdp"
    )


def test_lerobot_train_warm_starts_from_an_ann_and_resumes_without_it(trained):
    tmp, data, _, _ = trained
    ann_dir = tmp / "ann"
    save_ann(ann_dir, seed=3, down_dims=(16, 32, 64), diffusion_step_embed_dim=16, **fits_sdp())
    out = tmp / "warm"
    args = ["--dataset.repo_id=local/tiny_pusht", f"--dataset.root={data}", "--env.type=pusht"]
    _run(
        "lerobot-train",
        "--policy.type=sdp",
        *args,
        "--env.obs_type=environment_state_agent_pos",
        *TINY_POLICY,
        f"--policy.init_from={ann_dir}",
        "--policy.optimizer_lr=1e-5",  # 2 Adam steps move a weight by about 2e-5
        *TWO_STEPS,
        f"--output_dir={out}",
    )
    ann = load_file(ann_dir / "model.safetensors")["diffusion.unet.mid_modules.0.conv1.block.0.weight"]
    step2 = out / "checkpoints" / "000002" / "pretrained_model"
    sdp = load_file(step2 / "model.safetensors")["diffusion.unet.mid_modules.0.conv1.weight"]
    assert torch.allclose(sdp, ann, atol=1e-3), (sdp - ann).abs().max()

    (ann_dir / "model.safetensors").unlink()  # resuming must not need it
    _run("lerobot-train", f"--config_path={step2 / 'train_config.json'}", "--resume=true", "--steps=4")
    assert (out / "checkpoints" / "000004" / "pretrained_model" / "model.safetensors").is_file()


def test_a_hybrid_trains_evaluates_and_is_priced_without_its_refiners_folder(trained):
    """``--policy.refiner_path`` at training puts the ANN's U-Net in the checkpoint; at evaluation
    it gives a trained SDP one; ``lerobot-sdp-energy`` charges the refiner's step."""
    tmp, data, plain, _ = trained
    refiner = tmp / "refiner"
    save_ann(refiner, down_dims=(8, 16, 32), diffusion_step_embed_dim=16, **fits_sdp())
    plain_sdp = plain / "checkpoints" / "000004" / "pretrained_model"
    alone = _eval(plain_sdp, tmp / "eval_alone")
    attached = _eval(
        plain_sdp, tmp / "eval_attached", f"--policy.refiner_path={refiner}", "--policy.refiner_steps=1"
    )
    videos = [
        [hashlib.sha256(Path(p).read_bytes()).hexdigest() for p in info["overall"]["video_paths"]]
        for info in (alone, attached)
    ]
    assert all(a != b for a, b in zip(*videos, strict=True))  # the refiner moved the agent
    out = tmp / "hybrid"
    _run(
        "lerobot-train",
        "--policy.type=sdp",
        "--dataset.repo_id=local/tiny_pusht",
        f"--dataset.root={data}",
        "--env.type=pusht",
        "--env.obs_type=environment_state_agent_pos",
        *TINY_POLICY,
        f"--policy.refiner_path={refiner}",
        "--policy.refiner_steps=1",
        *TWO_STEPS,
        f"--output_dir={out}",
    )
    hybrid = out / "checkpoints" / "000002" / "pretrained_model"
    weights = load_file(hybrid / "model.safetensors")
    ann = load_file(refiner / "model.safetensors")
    for key, value in ann.items():  # copied, and not trained
        assert torch.equal(weights[key.replace("diffusion.unet.", "diffusion.refiner.")], value), key
    assert json.loads((hybrid / "config.json").read_text())["refiner_down_dims"] == [8, 16, 32]
    (refiner / "model.safetensors").unlink()  # gone: evaluating and pricing must not need it
    _eval(hybrid, tmp / "eval_hybrid")
    report_dir = tmp / "energy_hybrid"
    log = _run(
        "lerobot-sdp-energy",
        f"--policy.path={hybrid}",
        "--dataset.repo_id=local/tiny_pusht",
        f"--dataset.root={data}",
        "--n-batches=1",
        "--batch-size=4",
        f"--output-dir={report_dir}",
    )
    assert "the float refiner takes the last 1 of the 2 steps" in log
    chunk = json.loads((report_dir / "energy.json").read_text())["totals"]["per_action_chunk"]
    assert chunk["refiner_steps"] == 1 and chunk["refiner_uJ"] > 0


def _eval(policy_path, out_dir, *flags, env_extra=None, obs_type="environment_state_agent_pos"):
    _run(
        "lerobot-eval",
        f"--policy.path={policy_path}",
        "--env.type=pusht",
        f"--env.obs_type={obs_type}",
        "--eval.n_episodes=2",
        "--eval.batch_size=2",
        "--eval.use_async_envs=false",
        "--policy.device=cpu",
        f"--output_dir={out_dir}",
        *flags,
        env_extra=env_extra,
    )
    info = json.loads((out_dir / "eval_info.json").read_text())
    overall = info["overall"]
    assert overall["n_episodes"] == 2
    assert 0.0 <= overall["avg_max_reward"] <= 1.0
    return info


def test_lerobot_eval_rolls_out_in_gym_pusht(trained):
    """The policy's actions drive the env: two checkpoints give other agent paths (the rendered
    episode videos differ) under the same env seeds; a rollout that ignored them would not."""
    tmp, _, out, _ = trained
    videos = {}
    for step in ("000002", "000004"):
        info = _eval(out / "checkpoints" / step / "pretrained_model", tmp / f"eval_local_{step}")
        metrics = info["per_task"][0]["metrics"]
        assert info["overall"]["avg_max_reward"] == pytest.approx(np.mean(metrics["max_rewards"]))
        assert all(s >= m for s, m in zip(metrics["sum_rewards"], metrics["max_rewards"], strict=True))
        paths = info["overall"]["video_paths"]
        assert len(paths) == 2
        videos[step] = [hashlib.sha256(Path(p).read_bytes()).hexdigest() for p in paths]
    assert all(a != b for a, b in zip(videos["000002"], videos["000004"], strict=True))


def test_lerobot_eval_from_hub_repo_id_offline(trained):
    tmp, _, out, _ = trained
    cache = tmp / "hf_cache"
    publish_to_cache(out / "checkpoints" / "000004" / "pretrained_model", "someuser/sdp-tiny", cache / "hub")
    _eval(
        "someuser/sdp-tiny",
        tmp / "eval_hub",
        env_extra={"HF_HOME": str(cache), "HF_HUB_CACHE": str(cache / "hub")},
    )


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
    assert result["provenance"]["command"].startswith("lerobot-sdp-energy --policy.path=")
    assert "--n-batches=1" in result["provenance"]["command"] and result["provenance"]["cpu_count"] >= 1
    for name in ("firing_rates.png", "thresholds.png", "energy.png"):
        assert (report_dir / name).stat().st_size > 5000


def test_energy_report_is_reproducible_with_its_seed(trained):
    """The diffusion noise sets the firing rates, so an unseeded report moved between runs of
    the same command (0.1% on the README's checkpoint); --seed fixes the frames and the noise."""
    from lerobot_sdp.energy.cli import main as energy_main

    tmp, data, out, _ = trained
    args = [
        f"--policy.path={out / 'checkpoints' / '000004' / 'pretrained_model'}",
        "--dataset.repo_id=local/tiny_pusht",
        f"--dataset.root={data}",
        "--n-batches=1",
        "--batch-size=4",
        "--seed=3",
    ]
    reports = []
    for i in range(2):
        energy_main([*args, f"--output-dir={tmp / f'energy_seed_{i}'}"])
        reports.append(json.loads((tmp / f"energy_seed_{i}" / "energy.json").read_text()))
    assert (
        reports[0]["totals"] == reports[1]["totals"]
        and reports[0]["totals"]["per_denoising_step"]["sops"] > 0
    )
    # called with its arguments, the record names them, not the calling process's
    assert reports[0]["provenance"]["command"] == " ".join(
        ["lerobot-sdp-energy", *args, f"--output-dir={tmp / 'energy_seed_0'}"]
    )


def _train_two_steps(data: Path, out: Path, *extra: str) -> str:
    """lerobot-train --policy.type=sdp for 2 steps on a dataset made by make_tiny_pusht_dataset."""
    return _run(
        "lerobot-train",
        "--policy.type=sdp",
        f"--dataset.repo_id=local/{data.name}",
        f"--dataset.root={data}",
        *TINY_POLICY,
        *extra,
        *TWO_STEPS,
        f"--output_dir={out}",
    )


def test_two_process_data_parallel_run_trains_and_exits(trained):
    """torchrun --nproc_per_node 2 lerobot-train (gloo on CPU): both ranks train, rank 0 saves,
    and every process exits: a rank or a thread left waiting would run into the timeout."""
    tmp, data, _, _ = trained
    out = tmp / "train_ddp"
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}
    command = [str(BIN / "torchrun"), "--standalone", "--nproc_per_node=2", str(BIN / "lerobot-train")]
    try:
        proc = subprocess.run(
            [*command, "--policy.type=sdp", f"--dataset.repo_id=local/{data.name}", f"--dataset.root={data}",
             *TINY_POLICY, *TWO_STEPS, f"--output_dir={out}"],
            capture_output=True, text=True, env=env, timeout=300,
        )  # fmt: skip
    except subprocess.TimeoutExpired as e:
        pytest.fail(f"the two-process run did not exit within 300 s:\n{(e.stderr or b'')[-3000:]}")
    assert proc.returncode == 0, proc.stderr[-5000:]
    assert "Effective batch size: 4 x 2 = 8" in proc.stderr
    assert "End of training" in proc.stderr
    assert (out / "checkpoints" / "000002" / "pretrained_model" / "model.safetensors").is_file()


def test_lerobot_train_with_amp_on_cpu(trained):
    """--policy.use_amp=true trains in bf16 autocast on CPU; the thresholds are saved in fp32."""
    tmp, data, _, _ = trained
    out = tmp / "train_amp"
    log = _train_two_steps(
        data, out, "--policy.use_amp=true", "--policy.gradient_checkpointing=true", "--log_freq=1"
    )
    model_dir = out / "checkpoints" / "000002" / "pretrained_model"
    config = json.loads((model_dir / "config.json").read_text())
    assert config["use_amp"] is True and config["gradient_checkpointing"] is True
    weights = load_file(model_dir / "model.safetensors")
    thresholds = [v for k, v in weights.items() if k.endswith(".m")]
    assert thresholds and all(v.dtype == torch.float32 for v in thresholds)
    losses = [float(part.split(":")[1]) for part in log.split() if part.startswith("loss:")]
    assert losses and all(np.isfinite(losses))


def test_resume_from_a_missing_checkpoint_is_refused(tmp_path):
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}
    missing = tmp_path / "nowhere" / "train_config.json"
    proc = subprocess.run(
        [str(BIN / "lerobot-train"), f"--config_path={missing}", "--resume=true"],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert proc.returncode != 0
    assert str(missing) in proc.stdout + proc.stderr
    assert not (tmp_path / "nowhere").exists()  # nothing created in its place


def test_image_sdp_trains_and_evaluates_on_pixels(tmp_path):
    """observation.image through LeRobot's ResNet-18 encoder (random init, no download), then
    lerobot-eval on gym-pusht's rendered pixels."""
    data = make_tiny_pusht_dataset(tmp_path / "tiny_pusht_images", length=30, images=True)
    out = tmp_path / "train_images"
    _train_two_steps(data, out)
    model_dir = out / "checkpoints" / "000002" / "pretrained_model"
    config = json.loads((model_dir / "config.json").read_text())
    assert config["input_features"]["observation.image"]["shape"] == [3, 96, 96]
    assert config["pretrained_backbone_weights"] is None
    assert any(
        k.startswith("diffusion.rgb_encoder.0.backbone.") for k in load_file(model_dir / "model.safetensors")
    )
    _eval(model_dir, tmp_path / "eval_pixels", obs_type="pixels_agent_pos")


def test_the_image_recipe_trains_the_spiking_encoder_and_evaluates_on_pixels(tmp_path):
    """configs/sdp_pusht_image.json (crop 84, GroupNorm, spatial softmax) with the spiking
    ResNet-18, through lerobot-train and lerobot-eval; lerobot-sdp-energy counts its spikes."""
    data = make_tiny_pusht_dataset(tmp_path / "tiny_pusht_images", length=30, images=True)
    out = tmp_path / "train_spiking_encoder"
    recipe = Path(__file__).parents[1] / "configs" / "sdp_pusht_image.json"
    _run(
        "lerobot-train",
        f"--config_path={recipe}",
        f"--dataset.repo_id=local/{data.name}",
        f"--dataset.root={data}",
        "--dataset.episodes=null",
        "--policy.vision_backbone=spiking_resnet18",
        *TINY_POLICY,
        *TWO_STEPS,
        f"--output_dir={out}",
    )
    model_dir = out / "checkpoints" / "000002" / "pretrained_model"
    config = json.loads((model_dir / "config.json").read_text())
    assert (config["vision_backbone"], config["crop_shape"]) == ("spiking_resnet18", [84, 84])
    weights = load_file(model_dir / "model.safetensors")
    assert "diffusion.rgb_encoder.backbone.blocks.7.lif2.m" in weights  # one encoder, its LCMT thresholds
    _eval(model_dir, tmp_path / "eval_pixels", obs_type="pixels_agent_pos")
    log = _run(
        "lerobot-sdp-energy",
        f"--policy.path={model_dir}",
        f"--dataset.repo_id=local/{data.name}",
        f"--dataset.root={data}",
        "--n-batches=1",
        "--batch-size=2",
        f"--output-dir={tmp_path / 'energy'}",
    )
    whole = json.loads((tmp_path / "energy" / "energy.json").read_text())["whole_policy_per_chunk_uJ"]
    sdp, ann = whole["fp32-45nm"]["SDP"], whole["fp32-45nm"]["ANN"]
    assert 0 < sdp["observation encoder"] < ann["observation encoder"]
    assert "whole policy per action chunk" in log
    # served by lerobot-sdp-policy-server to a client whose camera is renamed onto observation.image
    served = serve_check.check(str(model_dir), f"local/{data.name}", str(data), starts=2, chunks=2)
    assert [r["frame"] for r in served["frames"]] == [0, 59]  # first and last of 2 x 30
    assert served["max_abs_diff"] < 1e-3, served  # pixels: the same actions as select_action's
    latency = served["latency"]  # timed as the server runs a chunk: one new frame, history queued
    assert 0 < latency["predict_action_chunk_online_p50_s"] <= latency["predict_action_chunk_online_p99_s"]
    assert 0 < latency["served_p50_s"] <= latency["served_p99_s"]


@pytest.mark.parametrize(
    "flag, message",
    [
        ("--policy.snn_timesteps=0", "`snn_timesteps` must be an integer >= 1, got 0"),
        ("--policy.surrogate=aton", "`surrogate` must be one of"),
        ("--policy.kernel_size=4", "`kernel_size` must be an odd integer"),
    ],
)
def test_lerobot_train_shows_the_config_fields_message(tmp_path, flag, message):
    """draccus replaces a __post_init__ error with its own "could not decode" message; ours is logged."""
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}
    proc = subprocess.run(
        [
            str(BIN / "lerobot-train"),
            "--policy.type=sdp",
            flag,
            "--dataset.repo_id=local/none",
            f"--dataset.root={tmp_path / 'none'}",
            f"--output_dir={tmp_path / 'out'}",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert proc.returncode != 0
    assert message in proc.stdout + proc.stderr
    assert not (tmp_path / "out").exists()
