"""The Hub model card of an SDP checkpoint, written offline through LeRobot's push_model_to_hub."""

import json
import shutil
from types import SimpleNamespace

import torch
from huggingface_hub import ModelCard
from lerobot.configs.default import DatasetConfig
from lerobot.configs.train import TrainPipelineConfig
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_sdp import SpikingDiffusionPolicy
from lerobot_sdp.energy import measure_energy

from .conftest import pusht_batch, small_config


class OfflineHub:
    """Stands in for ``HfApi`` in ``lerobot.policies.pretrained``: keeps the uploaded folder."""

    uploaded = None

    def __init__(self, *args, **kwargs):
        pass

    def create_repo(self, repo_id, **kwargs):
        return SimpleNamespace(repo_id=repo_id)

    def upload_folder(self, repo_id, folder_path, **kwargs):
        OfflineHub.uploaded = shutil.copytree(folder_path, OfflineHub.destination)
        return SimpleNamespace(repo_url=SimpleNamespace(url=f"https://huggingface.co/{repo_id}"))


def test_push_to_hub_writes_an_sdp_card_offline(tmp_path, monkeypatch):
    monkeypatch.setattr("huggingface_hub.constants.HF_HUB_OFFLINE", True)
    monkeypatch.setattr("lerobot.policies.pretrained.HfApi", OfflineHub)
    OfflineHub.destination = tmp_path / "uploaded"
    config = small_config(repo_id="someuser/sdp-pusht", snn_timesteps=2, threshold_mode="fixed")
    policy = SpikingDiffusionPolicy(config)
    cfg = TrainPipelineConfig(dataset=DatasetConfig(repo_id="local/pusht_keypoints"), policy=config, steps=7)
    policy.push_model_to_hub(cfg)

    card = ModelCard.load(OfflineHub.uploaded / "README.md")
    assert card.data.library_name == "lerobot" and "sdp" in card.data.tags
    text = card.text
    assert "This is a **sdp** policy" not in text  # LeRobot's generic line is replaced
    assert "Spiking Diffusion Policy" in text and "arXiv:2409.11195" in text
    assert text.index("pip install lerobot_policy_sdp") < text.index("lerobot-eval")
    assert "Policy type 'sdp' (from config.json of ...) is not registered" in text
    assert "| SNN timesteps T_S | 2 |" in text and "fixed, 0.5" in text
    assert "`(32, 64, 128)`" in text and "--policy.path=someuser/sdp-pusht" in text
    # the sampler is the config's, and the eval command's obs_type gives the checkpoint's inputs
    assert "| Sampler at inference | DDIM, 3 denoising steps |" in text and "DDPM" not in text
    assert "--env.type=pusht --env.obs_type=environment_state_agent_pos" in text
    assert "--policy.noise_scheduler_type" not in text
    assert "| Training steps | 7 |" in text  # LeRobot's own sections are kept
    assert "@article{hou2024sdp" in text and "Energy per action chunk" not in text
    assert (OfflineHub.uploaded / "model.safetensors").is_file()


def test_the_card_gives_the_energy_report_of_the_checkpoint_folder(tmp_path):
    policy = SpikingDiffusionPolicy(small_config())
    policy.save_pretrained(tmp_path)
    obs = {k: v for k, v in pusht_batch().items() if k.startswith("observation.")}
    torch.manual_seed(0)
    report = measure_energy(policy, [obs], progress=False)
    (tmp_path / "energy.json").write_text(json.dumps(report.to_dict()))  # as lerobot-sdp-energy writes it
    loaded = SpikingDiffusionPolicy.from_pretrained(tmp_path)
    card = loaded.generate_model_card("local/pusht_keypoints", "sdp", None, None)
    chunk = report.totals()["per_action_chunk"]
    assert f"SDP {chunk['energy_snn_uJ']:.3g} uJ against {chunk['energy_ann_uJ']:.3g} uJ" in card.text
    assert f"({chunk['reduction_pct']:.1f}% less)" in card.text
    assert "fp32-45nm" in card.text and f"{loaded.diffusion.num_inference_steps} denoising steps" in card.text


def test_the_cards_eval_command_fits_the_checkpoints_env_and_features():
    """An image SDP is evaluated on pixels, a robosuite one on its task, a DDPM one with DDPM."""
    from lerobot_sdp import RobosuiteEnv

    image = {
        "observation.state": PolicyFeature(FeatureType.STATE, (2,)),
        "observation.image": PolicyFeature(FeatureType.VISUAL, (3, 96, 96)),
    }
    config = small_config(
        input_features=image, crop_shape=None, noise_scheduler_type="DDPM", num_inference_steps=None
    )
    text = SpikingDiffusionPolicy(config).generate_model_card("local/pusht", "sdp", None, None).text
    assert "--env.type=pusht --env.obs_type=pixels_agent_pos" in text
    assert "| Sampler at inference | DDPM, 100 denoising steps |" in text
    cfg = TrainPipelineConfig(
        dataset=DatasetConfig(repo_id="local/lift"),
        policy=small_config(),
        env=RobosuiteEnv(task="PickPlaceCan"),
    )
    text = (
        SpikingDiffusionPolicy(small_config())
        .generate_model_card("local/lift", "sdp", None, None, cfg=cfg)
        .text
    )
    assert "--env.type=robosuite --env.task=PickPlaceCan --env.obs_type=environment_state_agent_pos" in text


def test_the_card_gives_the_low_noise_snn_timesteps():
    config = small_config(low_noise_snn_timesteps=8, low_noise_below=40)
    text = SpikingDiffusionPolicy(config).generate_model_card("local/pusht", "sdp", None, None).text
    assert "| SNN timesteps T_S | 4 (8 at diffusion timesteps t < 40) |" in text
