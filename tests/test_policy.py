"""SDP through LeRobot's policy API: config validation, queues, save/load, Hub, bad input."""

import json

import pytest
import torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.factory import get_policy_class, make_policy_config, make_pre_post_processors
from safetensors.torch import load_file, save_file

from lerobot_sdp import SpikingDiffusionConfig, SpikingDiffusionPolicy

from .conftest import ACTION_FEATURES, PUSHT_FEATURES, pusht_batch, small_config
from .hub_cache import publish_to_cache


def _policy(**overrides):
    torch.manual_seed(0)
    return SpikingDiffusionPolicy(small_config(**overrides))


def _obs(seed=0):
    g = torch.Generator().manual_seed(seed)
    return {
        "observation.state": torch.rand(1, 2, generator=g),
        "observation.environment_state": torch.rand(1, 16, generator=g),
    }


def _chunk(policy, seed=0):
    batch = {k: v.unsqueeze(1).expand(-1, policy.config.n_obs_steps, -1) for k, v in _obs(seed).items()}
    noise = torch.randn(1, policy.config.horizon, 2, generator=torch.Generator().manual_seed(seed))
    torch.manual_seed(seed)  # DDPM draws fresh noise at every denoising step
    return policy.predict_action_chunk(batch, noise=noise)


def test_defaults_are_the_pusht_lowdim_recipe():
    cfg = SpikingDiffusionConfig()
    assert cfg.type == "sdp"
    assert (cfg.n_obs_steps, cfg.horizon, cfg.n_action_steps) == (2, 16, 8)
    assert tuple(cfg.down_dims) == (256, 512, 1024)
    assert (cfg.kernel_size, cfg.n_groups, cfg.diffusion_step_embed_dim) == (5, 8, 256)
    assert (cfg.noise_scheduler_type, cfg.num_train_timesteps) == ("DDPM", 100)
    assert cfg.beta_schedule == "squaredcos_cap_v2" and cfg.prediction_type == "epsilon" and cfg.clip_sample
    assert cfg.snn_timesteps == 4 and cfg.lif_tau == 0.25 and cfg.threshold_mode == "lcmt"
    assert cfg.threshold_init == 0.5 and cfg.surrogate_window == 0.5
    assert cfg.normalization_mapping["ENV"].value == "MIN_MAX"
    assert cfg.pretrained_backbone_weights is None


@pytest.mark.parametrize(
    "field, value, match",
    [
        ("snn_timesteps", 0, "snn_timesteps"),
        ("lif_tau", 1.5, r"lif_tau.*\[0, 1\]"),
        ("threshold_mode", "adaptive", "threshold_mode"),
        ("threshold_init", 1.0, r"threshold_init.*\(-1, 1\)"),
        ("threshold_offset", 0.001, "threshold_offset"),
        ("surrogate_window", 0.0, "surrogate_window"),
        ("down_dims", (30, 64, 128), "n_groups"),
        ("n_action_steps", 16, "n_action_steps"),
    ],
)
def test_config_rejects_bad_values_naming_the_field(field, value, match):
    with pytest.raises(ValueError, match=match):
        small_config(**{field: value})


def test_fixed_threshold_config_is_valid_with_offset():
    cfg = small_config(threshold_mode="fixed", threshold_offset=-0.002)
    policy = SpikingDiffusionPolicy(cfg)
    assert not any(n.endswith(".m") for n, _ in policy.named_parameters())


def test_missing_features_are_named():
    with pytest.raises(ValueError, match="observation.state"):
        SpikingDiffusionPolicy(
            small_config(input_features={"observation.environment_state": PUSHT_FEATURES["observation.environment_state"]})
        )
    with pytest.raises(ValueError, match="observation.environment_state"):
        SpikingDiffusionPolicy(small_config(input_features={"observation.state": PUSHT_FEATURES["observation.state"]}))


def test_lerobot_factories_resolve_sdp():
    assert get_policy_class("sdp") is SpikingDiffusionPolicy
    assert isinstance(make_policy_config("sdp"), SpikingDiffusionConfig)
    cfg = small_config()
    stats = {
        k: {"min": torch.zeros(ft.shape), "max": torch.ones(ft.shape) * 512}
        for k, ft in {**PUSHT_FEATURES, **ACTION_FEATURES}.items()
    }
    pre, post = make_pre_post_processors(cfg, dataset_stats=stats)
    out = pre({"observation.environment_state": torch.full((16,), 512.0), "observation.state": torch.zeros(2)})
    # ENV is MIN_MAX-normalised: 512 -> +1 (LeRobot's DiffusionConfig would leave it at 512).
    assert torch.allclose(out["observation.environment_state"], torch.ones(1, 16))
    assert torch.allclose(post(torch.ones(1, 2)), torch.full((1, 2), 512.0))


def test_training_forward_logs_spiking_diagnostics():
    policy = _policy()
    policy.train()
    loss, info = policy.forward(pusht_batch())
    loss.backward()
    assert torch.isfinite(loss)
    assert set(info) == {"firing_rate", "threshold_min", "threshold_mean", "threshold_max"}
    assert 0.0 < info["firing_rate"] < 1.0
    assert info["threshold_min"] == pytest.approx(0.5) == info["threshold_max"]
    assert all(isinstance(v, float) for v in info.values())


def test_same_noise_same_actions_twice():
    policy = _policy()
    policy.eval()
    first = _chunk(policy)
    _chunk(policy, seed=3)
    assert torch.equal(first, _chunk(policy))


def test_select_action_uses_queue_and_reset_clears_it():
    policy = _policy()
    policy.eval()
    policy.reset()
    calls = []
    original = policy.diffusion.generate_actions
    policy.diffusion.generate_actions = lambda *a, **k: calls.append(1) or original(*a, **k)
    actions = [policy.select_action(_obs(i)) for i in range(policy.config.n_action_steps + 1)]
    assert len(calls) == 2  # one chunk of n_action_steps, then a new one
    assert all(a.shape == (1, 2) for a in actions)
    policy.select_action(_obs())
    policy.reset()
    assert all(len(q) == 0 for q in policy._queues.values())
    policy.select_action(_obs())
    assert len(calls) == 3  # reset dropped the queued actions


def test_nan_observation_raises_naming_the_key():
    policy = _policy()
    policy.eval()
    obs = _obs()
    obs["observation.environment_state"][0, 5] = float("nan")
    with pytest.raises(ValueError, match=r"observation.environment_state.*NaN"):
        policy.select_action(obs)
    obs = _obs()
    obs["observation.state"][0, 1] = float("inf")
    with pytest.raises(ValueError, match="observation.state"):
        policy.select_action(obs)


def test_nan_weights_raise_instead_of_nan_action():
    policy = _policy()
    policy.eval()
    with torch.no_grad():
        policy.spiking_unet.decoder.conv.bias.fill_(float("nan"))
    with pytest.raises(FloatingPointError, match="non-finite"):
        policy.select_action(_obs())


def test_save_load_round_trip_gives_identical_actions(tmp_path):
    policy = _policy()
    with torch.no_grad():  # move thresholds away from their init so that loading them matters
        for _, lif in policy.spiking_unet.lif_nodes():
            lif.m.add_(torch.randn_like(lif.m) * 0.3)
    policy.eval()
    expected = _chunk(policy)
    policy.save_pretrained(tmp_path)
    config = json.loads((tmp_path / "config.json").read_text())
    assert config["type"] == "sdp" and config["snn_timesteps"] == 4
    loaded = SpikingDiffusionPolicy.from_pretrained(tmp_path)
    assert torch.equal(_chunk(loaded), expected)
    for (_, a), (_, b) in zip(policy.spiking_unet.lif_nodes(), loaded.spiking_unet.lif_nodes(), strict=True):
        assert torch.equal(a.threshold, b.threshold)


def test_from_hub_repo_id_through_offline_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    policy = _policy()
    policy.eval()
    expected = _chunk(policy)
    policy.save_pretrained(tmp_path / "saved")
    cache = tmp_path / "hub"
    publish_to_cache(tmp_path / "saved", "someuser/sdp-pusht", cache)
    loaded = SpikingDiffusionPolicy.from_pretrained("someuser/sdp-pusht", cache_dir=cache)
    assert torch.equal(_chunk(loaded), expected)
    cfg = PreTrainedConfig.from_pretrained("someuser/sdp-pusht", cache_dir=cache)
    assert cfg.type == "sdp"


def test_checkpoint_of_other_type_is_refused(tmp_path):
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    ann = DiffusionPolicy(
        DiffusionConfig(
            input_features=dict(PUSHT_FEATURES), output_features=dict(ACTION_FEATURES), device="cpu",
            down_dims=(32, 64, 128), horizon=16, n_action_steps=8, pretrained_backbone_weights=None,
        )
    )
    ann.save_pretrained(tmp_path)
    with pytest.raises(ValueError, match="type 'sdp'.*'diffusion'"):
        SpikingDiffusionPolicy.from_pretrained(tmp_path)


def test_weights_that_do_not_fit_are_refused_naming_keys(tmp_path):
    policy = _policy()
    policy.save_pretrained(tmp_path)
    weights = load_file(tmp_path / "model.safetensors")
    dropped = "diffusion.unet.decoder.timestep_weights"
    weights.pop(dropped)
    weights["diffusion.unet.extra.weight"] = torch.zeros(1)
    save_file(weights, tmp_path / "model.safetensors")
    with pytest.raises(ValueError, match=r"missing keys \(1\).*timestep_weights(.|\n)*unexpected keys \(1\).*extra"):
        SpikingDiffusionPolicy.from_pretrained(tmp_path)


def test_weights_of_another_size_are_refused(tmp_path):
    _policy().save_pretrained(tmp_path)
    cfg = json.loads((tmp_path / "config.json").read_text())
    cfg["down_dims"] = [16, 32, 64]
    (tmp_path / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match="do not fit"):
        SpikingDiffusionPolicy.from_pretrained(tmp_path)
