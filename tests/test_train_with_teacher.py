"""``lerobot-sdp-train-with-teacher``: the ANN, SDP from it with its teacher and budget, both evaluated."""

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from lerobot_sdp.train_with_teacher import (
    ann_recipe,
    main,
    parse_args,
    refiner_widths,
    route_flags,
    sdp_recipe_flags,
)

from .conftest import make_tiny_pusht_dataset

BIN = Path(sys.executable).parent
CONFIG = Path(__file__).parents[1] / "configs" / "sdp_pusht_keypoints.json"
TINY = [
    "--budget=quick",
    "--steps=4",
    "--save_freq=2",
    "--log_freq=1",
    "--batch_size=4",
    "--num_workers=0",
    "--dataset.episodes=[0,1]",
    "--policy.down_dims=[16,32,64]",
    "--policy.diffusion_step_embed_dim=16",
    "--env.episode_length=8",
    "--eval_episodes=1",
]


def _recipe(data: Path, out: Path, *extra: str) -> str:
    command = [
        str(BIN / "lerobot-sdp-train-with-teacher"),
        "--dataset.repo_id=local/tiny",
        f"--dataset.root={data}",
        f"--output_dir={out}",
        f"--config_path={CONFIG}",
        *TINY,
        *extra,
    ]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}
    proc = subprocess.run(command, capture_output=True, text=True, env=env, timeout=900)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc.stdout


@pytest.mark.slow
def test_one_command_trains_both_evaluates_both_and_resumes(tmp_path):
    """The default is the hybrid: the refiner at half the ANN's (16, 32, 64) is trained too. SDP
    samples with the recipe's 4 DDIM steps and the ANN with its 10, each priced at its own."""
    data = make_tiny_pusht_dataset(tmp_path / "tiny")
    out = tmp_path / "recipe"
    hybrid = ["--sdp.refiner_steps=1"]
    log = _recipe(data, out, *hybrid)
    result = json.loads((out / "comparison.json").read_text())
    ann, sdp = result["policies"]["ann"], result["policies"]["sdp"]
    for row, sampler in ((ann, "DDIM-10"), (sdp, "DDIM-4")):
        assert 0 <= row["coverage"] <= 1 and row["n_episodes"] == 1 and row["sampler"] == sampler
    report = json.loads((out / "sdp.energy" / "energy.json").read_text())["totals"]
    assert report["per_action_chunk"]["num_inference_steps"] == 4
    ann_at_10 = (
        10 * report["per_denoising_step"]["energy_ann_uJ"] + report["per_action_chunk"]["condition_ann_uJ"]
    )
    assert ann["energy_per_chunk_uJ"] == pytest.approx(ann_at_10)
    assert sdp["energy_per_chunk_uJ"] == pytest.approx(report["per_action_chunk"]["energy_snn_uJ"])
    assert result["energy_reduction_pct"] == pytest.approx(
        100 * (1 - sdp["energy_per_chunk_uJ"] / ann["energy_per_chunk_uJ"])
    )
    assert "lerobot-sdp-train-with-teacher" in result["provenance"]["command"]
    assert (out / "comparison.png").read_bytes()[:4] == b"\x89PNG"
    assert (
        "| SDP (warm start, ANN teacher, spike budget) + ANN (8, 16, 32) for the last 1 steps | (16, 32, 64) | DDIM-4 |"
        in (out / "comparison.md").read_text()
    )
    # SDP was trained by lerobot-train from the ANN that lerobot-train trained first
    ann_ckpt = out / "ann" / "checkpoints" / "last" / "pretrained_model"
    assert json.loads((ann_ckpt / "config.json").read_text())["type"] == "diffusion"
    sdp_config = json.loads(
        (out / "sdp" / "checkpoints" / "000004" / "pretrained_model" / "config.json").read_text()
    )
    assert sdp_config["init_from"] == sdp_config["teacher_path"] == str(ann_ckpt)
    refiner_ckpt = out / "refiner" / "checkpoints" / "last" / "pretrained_model"
    refiner_config = json.loads((refiner_ckpt / "config.json").read_text())
    assert (refiner_config["type"], refiner_config["down_dims"]) == ("diffusion", [8, 16, 32])
    assert sdp_config["refiner_path"] == str(refiner_ckpt) and sdp_config["refiner_down_dims"] == [8, 16, 32]
    energy = json.loads((out / "sdp.energy" / "energy.json").read_text())["totals"]["per_action_chunk"]
    assert energy["refiner_steps"] == 1 and energy["refiner_uJ"] > 0
    assert (sdp_config["spike_rate_weight"], sdp_config["spike_rate_target"]) == (0.5, 0.13)
    assert "teacher_loss:" in (out / "sdp.log").read_text()

    # interrupted after SDP's step-2 checkpoint: the same command resumes there, redoes what
    # followed, and skips the ANN
    checkpoints = out / "sdp" / "checkpoints"
    (checkpoints / "last").unlink()
    (checkpoints / "last").symlink_to("000002")
    for path in (checkpoints / "000004", out / "sdp.eval", out / "sdp.energy"):
        subprocess.run(["rm", "-rf", str(path)], check=True)
    log = _recipe(data, out, *hybrid)
    assert "[1/5] ann: trained" in log and "[1/5] refiner: trained" in log and "(skipped)" in log
    assert "[2/5] sdp: resuming lerobot-train from 000002" in log
    assert "[3/5] ann: evaluated" in log and "[3/5] sdp: lerobot-eval" in log
    assert (checkpoints / "000004" / "pretrained_model" / "model.safetensors").is_file()
    assert json.loads((out / "comparison.json").read_text())["policies"]["ann"] == ann


def test_the_ann_recipe_decodes_to_sdps_values_in_every_field_they_share():
    """Not only the fields the recipe file names: where it leaves one to the default and the two
    classes' defaults differ (lr 1e-3 against LeRobot's 1e-4, the ImageNet backbone), the ANN
    gets SDP's value."""
    import draccus
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

    sdp_recipe = json.loads(CONFIG.read_text())
    recipe = ann_recipe(sdp_recipe)
    ann = draccus.decode(PreTrainedConfig, recipe["policy"])
    sdp = draccus.decode(PreTrainedConfig, sdp_recipe["policy"])
    assert type(ann) is DiffusionConfig and sdp.type == "sdp"
    for f in dataclasses.fields(DiffusionConfig):
        assert getattr(ann, f.name) == getattr(sdp, f.name), f.name
    assert ann.optimizer_lr == 1e-3 and ann.pretrained_backbone_weights is None
    assert "snn_timesteps" not in recipe["policy"] and recipe["dataset"] == sdp_recipe["dataset"]


def test_flags_go_to_the_tool_they_name():
    routes = route_flags(
        [
            "--steps=10",
            "--sdp.snn_timesteps=2",
            "--ann.optimizer_lr=1e-4",
            "--env.episode_length=50",
            "--eval.batch_size=5",
        ]
    )
    assert routes == {
        "train": ["--steps=10", "--env.episode_length=50"],
        "sdp": ["--policy.snn_timesteps=2"],
        "ann": ["--policy.optimizer_lr=1e-4"],
        "eval": ["--env.episode_length=50", "--eval.batch_size=5"],
    }


def test_the_recipe_gives_sdp_four_ddim_steps_unless_a_flag_names_them():
    assert "--policy.num_inference_steps=4" in sdp_recipe_flags(route_flags([]))
    for flag in ("--policy.num_inference_steps=10", "--sdp.num_inference_steps=10"):
        flags = sdp_recipe_flags(route_flags([flag, "--policy.spike_rate_target=0.2"]))
        assert not any(
            f.startswith(("--policy.num_inference_steps=", "--policy.spike_rate_target=")) for f in flags
        )
        assert "--policy.teacher_weight=1.0" in flags


def test_a_dataset_root_that_is_not_there_is_named_before_anything_runs(tmp_path, capsys):
    """Not LeRobot's `OfflineModeIsEnabled` from deep in lerobot-train."""
    with pytest.raises(SystemExit) as exit_info:
        main(
            [
                "--dataset.repo_id=local/x",
                f"--dataset.root={tmp_path / 'nothing'}",
                f"--output_dir={tmp_path / 'out'}",
            ]
        )
    assert exit_info.value.code == 2
    assert "no LeRobotDataset there (no meta/info.json)" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
    with pytest.raises(SystemExit):
        main(["--dataset.repo_id=local/x", "--steps", "10"])
    assert "take the form --name=value" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--dataset.repo_id=local/x", "--refiner_down_dims=32,64"])
    assert (
        "--refiner_down_dims 32,64: give the widths as [32,64,128], or half, or none"
        in capsys.readouterr().err
    )


def test_the_refiner_is_half_the_anns_widths_unless_named_or_none(tmp_path):
    args, _ = parse_args(["--dataset.repo_id=local/x"])
    assert args.refiner_down_dims == "half"
    assert parse_args(["--dataset.repo_id=local/x", "--refiner_down_dims=none"])[0].refiner_down_dims is None
    named = parse_args(["--dataset.repo_id=local/x", "--refiner_down_dims=[24, 48]"])[0].refiner_down_dims
    assert named == "[24,48]" and refiner_widths(named, tmp_path) == "[24,48]"
    (tmp_path / "config.json").write_text(json.dumps({"down_dims": [64, 128, 256], "n_groups": 8}))
    assert refiner_widths("half", tmp_path) == "[32,64,128]"
    (tmp_path / "config.json").write_text(json.dumps({"down_dims": [24, 48, 96], "n_groups": 8}))
    with pytest.raises(ValueError, match=r"half of the ANN's down_dims \[24, 48, 96\] is \[12, 24, 48\]"):
        refiner_widths("half", tmp_path)
