"""SDP through LeRobot's policy API: config validation, queues, save/load, Hub, bad input."""

import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.factory import get_policy_class, make_policy_config, make_pre_post_processors
from safetensors.torch import load_file, save_file

from lerobot_sdp import SpikingDiffusionConfig, SpikingDiffusionPolicy
from lerobot_sdp.spiking_unet import SpikeGroupNorm

from .conftest import (
    ACTION_FEATURES,
    PUSHT_FEATURES,
    fits_sdp,
    pusht_batch,
    save_ann,
    small_config,
)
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
    # 100 diffusion steps in training, 10 DDIM steps at inference (docs/results.md: the better sampler)
    assert (cfg.noise_scheduler_type, cfg.num_train_timesteps, cfg.num_inference_steps) == ("DDIM", 100, 10)
    assert cfg.beta_schedule == "squaredcos_cap_v2" and cfg.clip_sample
    # SDP's own training defaults (docs/research/training_choices.md)
    assert (cfg.prediction_type, cfg.optimizer_lr, cfg.threshold_lr) == ("sample", 1e-3, None)
    assert cfg.snn_timesteps == 4 and cfg.lif_tau == 0.25 and cfg.threshold_mode == "lcmt"
    assert cfg.threshold_init == 0.5 and cfg.surrogate == "atan" and cfg.surrogate_alpha is None
    assert cfg.normalization_mapping["ENV"].value == "MIN_MAX"
    assert cfg.pretrained_backbone_weights is None


@pytest.mark.parametrize(
    "field, value, match",
    [
        ("snn_timesteps", 0, "snn_timesteps"),
        ("low_noise_snn_timesteps", 0, r"`low_noise_snn_timesteps` must be an integer >= 1 or None, got 0"),
        ("low_noise_snn_timesteps", True, r"`low_noise_snn_timesteps` must be an integer >= 1 or None"),
        ("low_noise_below", 0, r"`low_noise_below` must lie in \[1, num_train_timesteps=100\], got 0"),
        ("low_noise_below", 101, r"`low_noise_below` must lie in \[1, num_train_timesteps=100\], got 101"),
        ("lif_tau", 1.5, r"lif_tau.*\[0, 1\]"),
        ("lif_reset", "subtract", r"lif_reset.*hard"),
        ("threshold_mode", "adaptive", "threshold_mode"),
        ("threshold_init", 1.0, r"threshold_init.*\(-1, 1\)"),
        ("threshold_offset", 0.001, "threshold_offset"),
        ("surrogate", "erf", "surrogate"),
        ("surrogate_window", 0.0, "surrogate_window"),
        ("surrogate_alpha", -1.0, "surrogate_alpha"),
        ("threshold_lr", -1e-3, "threshold_lr"),
        ("threshold_stagger", -0.5, "threshold_stagger"),
        ("readout", "potential", r"`readout` must be one of \(.spikes., .membrane.\), got .potential."),
        ("down_dims", (30, 64, 128), "n_groups"),
        ("n_action_steps", 16, "n_action_steps"),
        # DiffusionConfig's own fields, which failed deep in LeRobot or the U-Net before
        ("n_obs_steps", 0, r"`n_obs_steps` must be an integer >= 1, got 0"),
        ("n_action_steps", 0, r"`n_action_steps` must be an integer >= 1, got 0"),
        ("kernel_size", 4, r"`kernel_size` must be an odd integer"),
        (
            "num_inference_steps",
            0,
            r"`num_inference_steps` must be None or an integer in \[1, num_train_timesteps=100\]",
        ),
        ("n_groups", 0, r"`n_groups` must be an integer >= 1, got 0"),
        ("down_dims", (), r"`down_dims` must be a non-empty sequence"),
        ("diffusion_step_embed_dim", 33, r"`diffusion_step_embed_dim` must be even"),
        ("optimizer_lr", 0.0, r"`optimizer_lr` must be > 0"),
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
            small_config(
                input_features={
                    "observation.environment_state": PUSHT_FEATURES["observation.environment_state"]
                }
            )
        )
    with pytest.raises(ValueError, match="observation.environment_state"):
        SpikingDiffusionPolicy(
            small_config(input_features={"observation.state": PUSHT_FEATURES["observation.state"]})
        )


def test_lerobot_factories_resolve_sdp():
    assert get_policy_class("sdp") is SpikingDiffusionPolicy
    assert isinstance(make_policy_config("sdp"), SpikingDiffusionConfig)
    cfg = small_config()
    stats = {
        k: {"min": torch.zeros(ft.shape), "max": torch.ones(ft.shape) * 512}
        for k, ft in {**PUSHT_FEATURES, **ACTION_FEATURES}.items()
    }
    pre, post = make_pre_post_processors(cfg, dataset_stats=stats)
    out = pre(
        {"observation.environment_state": torch.full((16,), 512.0), "observation.state": torch.zeros(2)}
    )
    # ENV is MIN_MAX-normalised: 512 -> +1 (LeRobot's DiffusionConfig would leave it at 512).
    assert torch.allclose(out["observation.environment_state"], torch.ones(1, 16))
    assert torch.allclose(post(torch.ones(1, 2)), torch.full((1, 2), 512.0))


def test_dataset_statistics_that_would_leave_a_feature_unscaled_are_refused():
    """Through LeRobot's factory, as lerobot-train builds the processors from the dataset's stats."""
    cfg = small_config()

    def stats():
        return {
            k: {"min": torch.zeros(ft.shape), "max": torch.ones(ft.shape) * 512}
            for k, ft in {**PUSHT_FEATURES, **ACTION_FEATURES}.items()
        }

    no_env = stats()
    del no_env["observation.environment_state"]
    with pytest.raises(
        ValueError, match=r"no \['min', 'max'\] for `observation.environment_state`.*unnormalized"
    ):
        make_pre_post_processors(cfg, dataset_stats=no_env)
    constant = stats()
    constant["observation.state"]["max"][1] = 0.0
    with pytest.raises(ValueError, match=r"`observation.state` is constant in the dataset at index \[1\]"):
        make_pre_post_processors(cfg, dataset_stats=constant)
    constant_action = stats()  # e.g. a rotation a scripted demonstrator never uses
    constant_action["action"]["max"][0] = 0.0
    pre, post = make_pre_post_processors(cfg, dataset_stats=constant_action)
    assert post(torch.zeros(1, 2))[0, 0].item() == pytest.approx(0.0, abs=1e-6)


def test_the_preprocessor_names_an_observation_of_the_wrong_width_also_after_loading(tmp_path):
    """LeRobot always runs the preprocessor first; its normalizer would fail on a bare broadcast."""
    cfg = small_config()
    stats = {
        k: {"min": torch.zeros(ft.shape), "max": torch.ones(ft.shape) * 512}
        for k, ft in {**PUSHT_FEATURES, **ACTION_FEATURES}.items()
    }
    wrong = {"observation.environment_state": torch.zeros(16), "observation.state": torch.zeros(3)}
    pre, post = make_pre_post_processors(cfg, dataset_stats=stats)
    with pytest.raises(
        ValueError,
        match=r"observation `observation.state` has shape \(1, 3\); the policy's input is \(batch, \.\.\., 2\)",
    ):
        pre(wrong)
    pre.save_pretrained(tmp_path)
    post.save_pretrained(tmp_path)
    loaded, _ = make_pre_post_processors(cfg, pretrained_path=str(tmp_path))
    with pytest.raises(ValueError, match=r"observation `observation.state` has shape \(1, 3\)"):
        loaded(wrong)
    with pytest.raises(KeyError, match=r"observation `observation.environment_state` is missing"):
        loaded({"observation.state": torch.zeros(2)})
    bad_shape = {**stats, "observation.state": {"min": torch.zeros(3), "max": torch.ones(3)}}
    with pytest.raises(ValueError, match=r"`min` of `observation.state` has shape \(3,\).*\(2,\)"):
        make_pre_post_processors(cfg, dataset_stats=bad_shape)


def _stats():
    return {
        k: {"min": torch.zeros(ft.shape), "max": torch.ones(ft.shape) * 512}
        for k, ft in {**PUSHT_FEATURES, **ACTION_FEATURES}.items()
    }


def _save_with_processors(policy, folder, stats=None):
    """A checkpoint folder as lerobot-train leaves it: weights, config and both processors."""
    policy.save_pretrained(folder)
    pre, post = make_pre_post_processors(policy.config, dataset_stats=stats or _stats())
    pre.save_pretrained(folder)
    post.save_pretrained(folder)
    (state_file,) = Path(folder).glob("policy_preprocessor_*normalizer*.safetensors")
    return state_file


def test_a_saved_normalizer_without_a_features_statistics_is_refused_at_load(tmp_path, monkeypatch):
    """LeRobot's normalizer passes a key it has no statistics for through raw; the checkpoint that
    holds such a normalizer is refused when the policy loads, naming the key and the file, also
    from a Hub repo id."""
    state_file = _save_with_processors(_policy(), tmp_path / "ckpt")
    state = load_file(state_file)
    save_file({k: v for k, v in state.items() if "environment_state" not in k}, state_file)
    match = r"saved normalizer statistics \(.*normalizer_processor\.safetensors\) have no \['min', 'max'\] for `observation.environment_state`"
    with pytest.raises(ValueError, match=match):
        SpikingDiffusionPolicy.from_pretrained(tmp_path / "ckpt")
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    publish_to_cache(tmp_path / "ckpt", "someuser/broken-sdp", tmp_path / "hub")
    with pytest.raises(ValueError, match="have no \\['min', 'max'\\] for `observation.environment_state`"):
        SpikingDiffusionPolicy.from_pretrained("someuser/broken-sdp", cache_dir=tmp_path / "hub")


def test_saved_normalizer_statistics_of_the_wrong_shape_are_named_at_load(tmp_path):
    """Not LeRobot's `The size of tensor a (2) must match the size of tensor b (3)` at the first observation."""
    state_file = _save_with_processors(_policy(), tmp_path)
    state = load_file(state_file)
    state["observation.state.min"] = torch.zeros(3)
    save_file(state, state_file)
    with pytest.raises(
        ValueError,
        match=r"statistics \(.*\)' `min` of `observation.state` has shape \(3,\), which does not fit the feature's shape \(2,\)",
    ):
        SpikingDiffusionPolicy.from_pretrained(tmp_path)


def test_a_checkpoint_with_its_processors_loads_and_acts_the_same(tmp_path):
    policy = _policy()
    policy.eval()
    expected = _chunk(policy)
    _save_with_processors(policy, tmp_path)
    assert torch.equal(_chunk(SpikingDiffusionPolicy.from_pretrained(tmp_path)), expected)


def test_the_policy_takes_raw_tensors_as_lerobots_diffusion_does():
    """LeRobot's generic policy test calls forward and select_action on raw dataset values."""
    policy = _policy()
    batch = pusht_batch()
    for key in ("observation.state", "observation.environment_state", "action"):
        batch[key] = (batch[key] + 1) * 256  # pixels, as the dataset stores them
    policy.train()
    loss, _ = policy.forward(batch)
    assert torch.isfinite(loss)
    policy.eval()
    raw = {
        "observation.state": torch.full((1, 2), 236.0),
        "observation.environment_state": torch.full((1, 16), 300.0),
    }
    assert torch.isfinite(policy.select_action(raw)).all()


def test_an_observation_far_outside_the_training_range_warns_once_and_is_acted_on(caplog):
    """A state dimension the demonstrations barely moved normalizes far outside [-1, 1] when it
    moves at run time (robosuite Lift: -101.6). That is valid: a warning, never an error."""
    stats = _stats()
    stats["observation.state"] = {"min": torch.tensor([0.0, 100.0]), "max": torch.tensor([512.0, 100.002])}
    pre, _ = make_pre_post_processors(small_config(), dataset_stats=stats)
    policy = _policy()
    policy.eval()
    moved = {
        "observation.state": torch.tensor([256.0, 99.9]),
        "observation.environment_state": torch.zeros(16),
    }
    with caplog.at_level("WARNING", logger="lerobot_sdp.processor_sdp"):
        for _ in range(3):
            normalized = pre(moved)
            assert normalized["observation.state"][0, 1].item() == pytest.approx(-101, rel=0.01)
            assert torch.isfinite(policy.select_action(normalized)).all()
    warnings = [r.getMessage() for r in caplog.records if "extrapolates" in r.getMessage()]
    assert len(warnings) == 1
    assert re.search(
        r"`observation.state` is -10\d\.?\d* at index \[0, 1\] after MIN_MAX normalization", warnings[0]
    )


def test_an_empty_batch_is_named():
    """Not `max(): Expected reduction dim to be specified`."""
    policy = _policy()
    policy.eval()
    empty = {k: v[:0] for k, v in _obs().items()}
    with pytest.raises(ValueError, match=r"`observation.state` holds an empty batch \(batch size 0\)"):
        policy.select_action(empty)
    batch = {k: v[:0] for k, v in pusht_batch().items()}
    policy.train()
    with pytest.raises(ValueError, match=r"empty batch \(batch size 0\): there is nothing to train on"):
        policy.forward(batch)


def test_a_training_batch_without_action_is_pad_is_named():
    """Not LeRobot's bare `AssertionError`."""
    policy = _policy()
    policy.train()
    batch = pusht_batch()
    del batch["action_is_pad"]
    with pytest.raises(KeyError, match=r"`action_is_pad` is missing from the training batch"):
        policy.forward(batch)


def test_training_forward_logs_spiking_diagnostics():
    policy = _policy()
    policy.train()
    loss, info = policy.forward(pusht_batch())
    loss.backward()
    assert torch.isfinite(loss)
    assert set(info) == {
        "firing_rate",
        "threshold_min",
        "threshold_mean",
        "threshold_max",
        "threshold_std",
        "threshold_std_max",
    }
    assert 0.0 < info["firing_rate"] < 1.0
    assert info["threshold_min"] == pytest.approx(0.5) == info["threshold_max"]
    assert info["threshold_std"] == 0.0 == info["threshold_std_max"]  # every channel starts at 0.5
    assert all(isinstance(v, float) for v in info.values())
    lif = policy.spiking_unet.down_modules[0][0].lif1
    with torch.no_grad():
        lif.m[:2] = torch.tensor([-1.0, 1.0])  # this layer's theta now spans -0.707 .. 0.707
    info = policy.spiking_diagnostics()
    assert info["threshold_min"] == pytest.approx(-(2**-0.5)) and info["threshold_max"] == pytest.approx(
        2**-0.5
    )
    assert info["threshold_std_max"] == pytest.approx(lif.threshold.std(unbiased=False).item())
    n_layers = len(policy.spiking_unet.lif_nodes())
    assert info["threshold_std"] == pytest.approx(info["threshold_std_max"] / n_layers)


def test_thresholds_get_their_own_optimizer_group_without_weight_decay():
    policy = _policy(optimizer_lr=1e-3, threshold_lr=5e-3, optimizer_weight_decay=1e-2)
    optimizer = policy.config.get_optimizer_preset().build(policy.get_optim_params())
    weights, thresholds = optimizer.param_groups
    n_lif = len(policy.spiking_unet.lif_nodes())
    assert len(thresholds["params"]) == n_lif
    assert all(
        p.shape == lif.m.shape
        for p, (_, lif) in zip(thresholds["params"], policy.spiking_unet.lif_nodes(), strict=True)
    )
    assert (thresholds["lr"], thresholds["weight_decay"]) == (5e-3, 0.0)
    assert (weights["lr"], weights["weight_decay"]) == (1e-3, 1e-2)
    every = {id(p) for p in policy.diffusion.parameters()}
    grouped = [id(p) for g in optimizer.param_groups for p in g["params"]]
    assert sorted(grouped) == sorted(every)  # each parameter exactly once
    # threshold_lr=None follows optimizer_lr; the fixed-threshold mode has nothing to learn
    assert _policy(optimizer_lr=2e-3).get_optim_params()[1]["lr"] == 2e-3
    assert len(_policy(threshold_mode="fixed").get_optim_params()) == 1


def test_lcmt_thresholds_spread_across_channels_when_trained():
    """LCMT must give channels different thresholds, not move them all by the same amount."""
    policy = _policy(optimizer_lr=1e-3, threshold_lr=1e-2)
    policy.train()
    optimizer = policy.config.get_optimizer_preset().build(policy.get_optim_params())
    for step in range(5):
        loss, _ = policy.forward(pusht_batch(16, seed=step))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    info = policy.spiking_diagnostics()
    spread = [lif.threshold.std().item() for _, lif in policy.spiking_unet.lif_nodes()]
    assert min(spread) > 1e-3, spread  # every layer, not only some
    assert info["threshold_std"] > 1e-3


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


def test_a_nan_in_a_training_batch_is_named_not_returned_as_a_nan_loss():
    policy = _policy()
    policy.train()
    for key, index in (("observation.environment_state", (1, 0, 3)), ("action", (0, 5, 1))):
        batch = pusht_batch()
        batch[key][index] = float("nan")
        with pytest.raises(
            ValueError,
            match=rf"`{key}` contains NaN or inf \(first at index \[{', '.join(map(str, index))}\]\); refusing to train",
        ):
            policy.forward(batch)


def test_a_batch_of_another_size_without_reset_is_refused():
    policy = _policy()
    policy.eval()
    policy.select_action(_obs())  # batch 1: history and 8 actions queued
    four = {k: v.repeat(4, 1) for k, v in _obs().items()}
    with pytest.raises(ValueError, match=r"batch of 4 observations.*batch of 1; call policy.reset\(\)"):
        policy.select_action(four)
    policy.reset()
    assert policy.select_action(four).shape == (4, 2)


def test_predict_action_chunk_on_a_batch_needs_its_history_axis():
    policy = _policy()
    policy.eval()
    batch = pusht_batch()
    batch["observation.state"] = batch["observation.state"][:, 0]  # no n_obs_steps axis
    with pytest.raises(
        ValueError, match=r"`observation.state` has shape \(\d+, 2\).*\(n_obs_steps=2 observations on dim 1\)"
    ):
        policy.predict_action_chunk(batch)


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


def _save_teacher(folder, **overrides):
    """An ANN that fits ``small_config()``: sample prediction and SDP's normalization (ENV too)."""
    save_ann(folder, **{**fits_sdp(), **overrides})


def test_checkpoint_of_other_type_is_refused(tmp_path):
    save_ann(tmp_path)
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
    with pytest.raises(
        ValueError, match=r"missing keys \(1\).*timestep_weights(.|\n)*unexpected keys \(1\).*extra"
    ):
        SpikingDiffusionPolicy.from_pretrained(tmp_path)


def test_weights_of_another_size_are_refused(tmp_path):
    _policy().save_pretrained(tmp_path)
    cfg = json.loads((tmp_path / "config.json").read_text())
    cfg["down_dims"] = [16, 32, 64]
    (tmp_path / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match="do not fit"):
        SpikingDiffusionPolicy.from_pretrained(tmp_path)


def test_policy_init_annotation_is_the_config_class():
    """LeRobot's generic policy tests call issubclass on this annotation (no postponed annotations)."""
    import inspect

    annotation = inspect.signature(SpikingDiffusionPolicy.__init__).parameters["config"].annotation
    assert annotation is SpikingDiffusionConfig and issubclass(annotation, PreTrainedConfig)


@pytest.mark.parametrize(
    "horizon, n_action_steps, n_obs_steps, expected", [(16, 8, 2, 7), (32, 8, 2, 23), (16, 4, 1, 12)]
)
def test_drop_n_last_frames_follows_the_horizon(horizon, n_action_steps, n_obs_steps, expected):
    cfg = small_config(horizon=horizon, n_action_steps=n_action_steps, n_obs_steps=n_obs_steps)
    assert cfg.drop_n_last_frames == expected
    assert small_config(drop_n_last_frames=3).drop_n_last_frames == 3  # an explicit value is kept


RECIPES = sorted((Path(__file__).parents[1] / "configs").glob("*.json"))


@pytest.mark.parametrize("recipe", RECIPES, ids=[r.name for r in RECIPES])
def test_recipes_decode_and_leave_the_device_to_lerobot(recipe, monkeypatch):
    """No recipe pins a device: LeRobot picks CUDA when there is one (here: patched in)."""
    import draccus
    from lerobot.configs import policies

    section = json.loads(recipe.read_text())["policy"]
    assert "device" not in section
    monkeypatch.setattr(policies, "auto_select_torch_device", lambda: torch.device("cuda"))
    monkeypatch.setattr(policies, "is_torch_device_available", lambda device: device == "cuda")
    config = draccus.decode(PreTrainedConfig, section)
    assert config.device == "cuda"
    assert config.type in ("sdp", "diffusion") and config.normalization_mapping["ENV"].value == "MIN_MAX"


def test_checkpoints_load_across_compile_settings(tmp_path):
    """compile_model must not rename weights (torch.compile's wrapper adds `_orig_mod.`)."""
    compiled = _policy(compile_model=True)
    assert not [k for k in compiled.state_dict() if "_orig_mod" in k]
    assert compiled.state_dict().keys() == _policy().state_dict().keys()
    compiled.save_pretrained(tmp_path / "compiled")
    plain = SpikingDiffusionPolicy.from_pretrained(tmp_path / "compiled", config=small_config())
    for key, value in compiled.state_dict().items():
        assert torch.equal(plain.state_dict()[key], value), key
    _policy().save_pretrained(tmp_path / "plain")
    SpikingDiffusionPolicy.from_pretrained(tmp_path / "plain", config=small_config(compile_model=True))


def test_a_checkpoint_saved_with_ddpm_100_keeps_its_sampler(tmp_path):
    """The inference default is DDIM-10; a config.json that says DDPM with all 100 steps, as every
    checkpoint before that default says, loads as it was saved."""
    _policy().save_pretrained(tmp_path)
    config = json.loads((tmp_path / "config.json").read_text())
    assert (config["noise_scheduler_type"], config["num_inference_steps"]) == ("DDIM", 3)
    config.update(noise_scheduler_type="DDPM", num_inference_steps=None)
    (tmp_path / "config.json").write_text(json.dumps(config))
    loaded = SpikingDiffusionPolicy.from_pretrained(tmp_path)
    assert type(loaded.diffusion.noise_scheduler).__name__ == "DDPMScheduler"
    assert loaded.diffusion.num_inference_steps == 100


def test_training_is_the_same_under_the_ddim_and_the_ddpm_scheduler():
    """Both schedulers add noise with the same 100-step schedule: the DDIM default changes sampling only."""
    losses = []
    for scheduler in ("DDIM", "DDPM"):
        policy = _policy(noise_scheduler_type=scheduler)
        policy.train()
        torch.manual_seed(7)
        losses.append(policy.forward(pusht_batch())[0])
    assert torch.equal(losses[0], losses[1])


def test_ddim_sampling_is_deterministic_given_the_initial_noise():
    """DDIM (eta = 0) runs num_inference_steps U-Net calls and draws no fresh noise, unlike DDPM."""
    policy = _policy(noise_scheduler_type="DDIM", num_inference_steps=4)
    assert type(policy.diffusion.noise_scheduler).__name__ == "DDIMScheduler"
    calls = []
    policy.spiking_unet.register_forward_hook(lambda *_: calls.append(1))
    batch = {k: v.unsqueeze(1).expand(-1, 2, -1) for k, v in _obs().items()}
    noise = torch.randn(1, 16, 2, generator=torch.Generator().manual_seed(1))
    torch.manual_seed(0)
    first = policy.predict_action_chunk(batch, noise=noise)
    torch.manual_seed(123)  # another global RNG state: DDPM would give other actions
    second = policy.predict_action_chunk(batch, noise=noise)
    assert len(calls) == 8 and torch.equal(first, second)
    assert first.shape == (1, 8, 2) and first.abs().max() <= 1.0  # clip_sample keeps [-1, 1]
    other = policy.predict_action_chunk(batch, noise=torch.randn(1, 16, 2))
    assert not torch.equal(first, other)


def test_training_and_inference_under_cpu_autocast():
    """--policy.use_amp on CPU is bf16 autocast: loss and actions stay finite, LCMT stays fp32."""
    policy = _policy()
    policy.train()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        loss, diagnostics = policy.forward(pusht_batch())
    assert torch.isfinite(loss) and 0 < diagnostics["firing_rate"] < 1
    loss.backward()
    for _, lif in policy.spiking_unet.lif_nodes():
        assert lif.m.dtype == torch.float32 and lif.m.grad is not None and lif.m.grad.any()
    policy.eval()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        chunk = _chunk(policy)
    assert torch.isfinite(chunk).all() and chunk.abs().max() <= 1.0


@pytest.mark.slow  # torch.compile on CPU
def test_compiled_unet_matches_eager_on_cpu():
    """The fused LIF (a custom autograd.Function) and the firing-rate side effect under
    torch.compile: dynamo and AOTAutograd trace forward and backward. The "aot_eager" backend
    skips inductor's C++ code generation, which takes over ten minutes on 2 CPU cores."""
    from torch._dynamo.utils import counters

    eager = _policy()
    compiled = _policy()
    compiled.load_state_dict(eager.state_dict())
    compiled.spiking_unet.compile(backend="aot_eager")
    counters.clear()
    batch = pusht_batch()
    results = []
    for policy in (eager, compiled):
        policy.train()
        torch.manual_seed(0)  # same noise and timesteps in compute_loss
        loss, diagnostics = policy.forward(batch)
        loss.backward()
        grads = {n: p.grad.clone() for n, p in policy.spiking_unet.named_parameters()}
        policy.eval()
        results.append((loss.detach(), diagnostics["firing_rate"], grads, _chunk(policy)))
    (loss_e, rate_e, grads_e, chunk_e), (loss_c, rate_c, grads_c, chunk_c) = results
    torch.testing.assert_close(loss_c, loss_e)
    assert rate_c == pytest.approx(rate_e) and 0 < rate_e < 1
    for name, grad in grads_e.items():
        torch.testing.assert_close(grads_c[name], grad, msg=name)
    torch.testing.assert_close(chunk_c, chunk_e)
    assert counters["stats"]["unique_graphs"] >= 2  # training and inference graphs were compiled


@pytest.mark.parametrize(
    "key, value, error, match",
    [
        (
            "observation.state",
            torch.rand(1, 3),
            ValueError,
            r"`observation.state` has shape \(1, 3\); the policy expects \(batch, 2\)",
        ),
        (  # a history axis: select_action keeps the history itself
            "observation.state",
            torch.rand(1, 2, 2),
            ValueError,
            r"`observation.state` has shape \(1, 2, 2\).*\(batch, 2\) \(one observation per env",
        ),
        (
            "observation.state",
            np.zeros((1, 2), np.float32),
            TypeError,
            r"`observation.state` is a ndarray; the policy expects a torch.Tensor.*torch.from_numpy",
        ),
        (
            "observation.environment_state",
            torch.rand(16),
            ValueError,
            r"`observation.environment_state` has shape \(16,\)",
        ),
        (
            "observation.state",
            torch.rand(1, 2, dtype=torch.float64),
            TypeError,
            r"`observation.state` has dtype torch.float64.*float32",
        ),
        (
            "observation.state",
            torch.randint(0, 512, (1, 2)),
            TypeError,
            r"`observation.state` has dtype torch.int64",
        ),
        ("observation.environment_state", None, KeyError, r"`observation.environment_state` is missing"),
    ],
)
def test_observation_of_wrong_shape_dtype_or_missing_is_named(key, value, error, match):
    policy = _policy()
    policy.eval()
    obs = _obs()
    if value is None:
        obs.pop(key)
    else:
        obs[key] = value
    with pytest.raises(error, match=match):
        policy.select_action(obs)
    assert len(policy._queues["action"]) == 0  # nothing was queued


def test_a_diffusion_checkpoint_relabelled_sdp_is_told_so(tmp_path):
    save_ann(tmp_path)
    config = json.loads((tmp_path / "config.json").read_text())
    (tmp_path / "config.json").write_text(json.dumps({**config, "type": "sdp"}))
    with pytest.raises(
        ValueError, match=r"do not fit(.|\n)*looks like a `diffusion` checkpoint whose config.json says `sdp`"
    ):
        SpikingDiffusionPolicy.from_pretrained(tmp_path)


def test_a_checkpoint_path_that_does_not_exist_is_named(tmp_path):
    missing = tmp_path / "nowhere" / "pretrained_model"
    with pytest.raises(FileNotFoundError, match=rf"no SDP checkpoint at {missing}: it is not a local folder"):
        SpikingDiffusionPolicy.from_pretrained(missing)


def test_a_truncated_config_json_is_named(tmp_path):
    _policy().save_pretrained(tmp_path)
    config = tmp_path / "config.json"
    config.write_text(config.read_text()[:40])
    with pytest.raises(ValueError, match=rf"the config.json of {tmp_path} is not valid JSON.*damaged"):
        SpikingDiffusionPolicy.from_pretrained(tmp_path)


def test_truncated_weights_file_is_refused_naming_it(tmp_path):
    _policy().save_pretrained(tmp_path)
    weights = tmp_path / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[: weights.stat().st_size // 2])
    with pytest.raises(ValueError, match=r"cannot read the weights file .*model.safetensors"):
        SpikingDiffusionPolicy.from_pretrained(tmp_path)


def test_dataset_with_another_action_dimension_is_refused(tmp_path):
    """Fine-tuning a 2-D Push-T checkpoint on a 3-D action dataset: LeRobot passes the dataset's features."""
    from lerobot.configs.types import FeatureType, PolicyFeature

    _policy().save_pretrained(tmp_path)
    config = PreTrainedConfig.from_pretrained(tmp_path)
    config.output_features = {"action": PolicyFeature(FeatureType.ACTION, (3,))}
    with pytest.raises(ValueError, match=r"do not fit(.|\n)*decoder\.conv\.weight"):
        SpikingDiffusionPolicy.from_pretrained(tmp_path, config=config)


def test_training_on_cpu_flushes_denormals():
    """Denormal gradients made a trained SDP's CPU training step several times slower."""
    torch.set_flush_denormal(False)  # other tests' training forwards turned it on
    denormal = torch.tensor([1e-39])  # made after: with flushing on it would already be 0
    try:
        assert (denormal * 1.0).item() != 0.0
        policy = _policy()
        policy.train()
        policy.forward(pusht_batch())
        assert (denormal * 1.0).item() == 0.0
    finally:
        torch.set_flush_denormal(False)


def test_a_condition_skip_checkpoint_round_trips_and_its_skip_is_not_dropped(tmp_path):
    policy = _policy(condition_skip=True)
    with torch.no_grad():  # away from its zero init, so that a skip lost on loading changes the actions
        skip = policy.spiking_unet.decoder.condition_skip
        skip.weight.copy_(torch.randn_like(skip.weight) * 0.1)
        skip.bias.fill_(0.2)
    policy.eval()
    expected = _chunk(policy)
    policy.save_pretrained(tmp_path)
    assert json.loads((tmp_path / "config.json").read_text())["condition_skip"] is True
    loaded = SpikingDiffusionPolicy.from_pretrained(tmp_path)
    assert torch.equal(_chunk(loaded), expected)
    config = PreTrainedConfig.from_pretrained(tmp_path)
    config.condition_skip = False  # the weights hold a skip that this architecture has no place for
    with pytest.raises(ValueError, match="unexpected keys.*condition_skip"):
        SpikingDiffusionPolicy.from_pretrained(tmp_path, config=config)


def test_the_default_sdp_staggers_its_thresholds_normalizes_over_time_and_skips_the_condition():
    unet = _policy().spiking_unet
    assert unet.decoder.condition_skip is not None
    assert {lif.threshold_stagger for _, lif in unet.lif_nodes()} == {0.5}
    norms = [m for m in unet.modules() if isinstance(m, SpikeGroupNorm)]
    assert norms and all(norm.over_time for norm in norms)
    paper = SpikingDiffusionPolicy(
        small_config(threshold_stagger=0.0, norm_over_time=False, condition_skip=False)
    ).spiking_unet
    assert paper.decoder.condition_skip is None
    assert {lif.threshold_stagger for _, lif in paper.lif_nodes()} == {0.0}


def test_the_spike_budget_adds_its_penalty_to_the_loss_and_lowers_the_firing_rate():
    def train(weight, target=0.0, steps=20):
        torch.manual_seed(0)
        policy = _policy(spike_rate_weight=weight, spike_rate_target=target)
        policy.train()
        optimizer = torch.optim.Adam(policy.get_optim_params(), lr=1e-3)
        info = {}
        for step in range(steps):
            torch.manual_seed(step)
            loss, info = policy.forward(pusht_batch(seed=step))
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
        return policy, info

    policy, _ = train(0.0, steps=0)
    torch.manual_seed(5)
    loss_plain, info_plain = policy.forward(pusht_batch())
    assert "spike_penalty" not in info_plain
    for weight, target in ((0.5, 0.0), (0.5, 0.1), (0.5, 0.99)):
        policy.config.spike_rate_weight, policy.config.spike_rate_target = weight, target
        torch.manual_seed(5)
        loss, info = policy.forward(pusht_batch())
        expected = weight * max(0.0, info["firing_rate"] - target)
        assert info["spike_penalty"] == pytest.approx(expected, rel=1e-5)
        assert loss.item() == pytest.approx(loss_plain.item() + expected, rel=1e-5)

    _, info_free = train(0.0)
    _, info_budget = train(2.0)
    assert info_budget["firing_rate"] < 0.8 * info_free["firing_rate"], (info_budget, info_free)


@pytest.mark.parametrize(
    "field, value",
    [("spike_rate_weight", -0.1), ("spike_rate_weight", float("inf")), ("spike_rate_target", 1.5)],
)
def test_spike_budget_fields_are_checked(field, value):
    with pytest.raises(ValueError, match=f"`{field}`"):
        small_config(**{field: value})


def test_the_teacher_term_is_added_to_the_loss_and_pulls_sdp_toward_the_teacher(tmp_path):
    _save_teacher(tmp_path / "teacher")
    policy = _policy(teacher_path=str(tmp_path / "teacher"), teacher_weight=0.5)
    policy.train()
    torch.manual_seed(5)
    loss, info = policy.forward(pusht_batch())
    policy.config.teacher_path = None
    torch.manual_seed(5)
    loss_plain, info_plain = policy.forward(pusht_batch())
    assert "teacher_loss" not in info_plain and info["teacher_loss"] > 0
    assert loss.item() == pytest.approx(loss_plain.item() + 0.5 * info["teacher_loss"], rel=1e-5)

    # trained on the teacher's term alone (a huge weight), SDP's output moves toward the teacher's
    policy.config.teacher_path, policy.config.teacher_weight = str(tmp_path / "teacher"), 100.0
    optimizer = torch.optim.Adam(policy.get_optim_params(), lr=1e-3)
    losses = []
    for step in range(30):
        torch.manual_seed(step % 3)
        loss, info = policy.forward(pusht_batch(seed=step % 3))
        losses.append(info["teacher_loss"])
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    assert losses[-1] < 0.5 * losses[0], losses


def test_the_teacher_is_not_saved_trained_or_needed_to_evaluate(tmp_path):
    _save_teacher(tmp_path / "teacher")
    plain_keys = set(_policy().state_dict())
    policy = _policy(teacher_path=str(tmp_path / "teacher"))
    policy.train()
    n_params = sum(p.numel() for g in policy.get_optim_params() for p in g["params"])
    policy.forward(pusht_batch())[0].backward()
    assert set(policy.state_dict()) == plain_keys
    assert sum(p.numel() for g in policy.get_optim_params() for p in g["params"]) == n_params
    teacher = policy.__dict__["_teacher"]
    assert not teacher.training and all(p.grad is None for p in teacher.parameters())
    policy.save_pretrained(tmp_path / "student")
    (tmp_path / "teacher" / "model.safetensors").unlink()  # gone: evaluation must not need it
    loaded = SpikingDiffusionPolicy.from_pretrained(tmp_path / "student")
    assert loaded.config.teacher_path == str(tmp_path / "teacher")
    assert torch.isfinite(_chunk(loaded)).all()


@pytest.mark.parametrize(
    "overrides, match",
    [
        (dict(prediction_type="epsilon"), "prediction_type: teacher 'epsilon', SDP 'sample'"),
        (dict(horizon=32, n_action_steps=8), "horizon: teacher 32, SDP 16"),
        (dict(beta_schedule="linear"), "beta_schedule"),
        (
            dict(
                input_features={**PUSHT_FEATURES, "observation.state": PolicyFeature(FeatureType.STATE, (3,))}
            ),
            "input_features",
        ),
        (dict(normalization_mapping={}), "normalization_mapping\\['ENV'\\]"),
    ],
)
def test_a_teacher_that_does_not_fit_is_refused_naming_what_differs(tmp_path, overrides, match):
    if "normalization_mapping" in overrides:
        save_ann(tmp_path, prediction_type="sample")  # LeRobot's mapping: no ENV
    else:
        _save_teacher(tmp_path, **overrides)
    policy = _policy(teacher_path=str(tmp_path))
    policy.train()
    with pytest.raises(ValueError, match=match):
        policy.forward(pusht_batch())


def test_a_teacher_that_is_not_an_ann_or_not_there_is_named(tmp_path):
    _policy().save_pretrained(tmp_path / "sdp")
    policy = _policy(teacher_path=str(tmp_path / "sdp"))
    policy.train()
    with pytest.raises(ValueError, match="`teacher_path`.*'sdp' policy.*LeRobot `diffusion`"):
        policy.forward(pusht_batch())
    policy.config.teacher_path = str(tmp_path / "nothing")
    with pytest.raises(FileNotFoundError, match="`teacher_path`.*nothing"):
        policy.forward(pusht_batch())


@pytest.mark.parametrize("value", [0.0, -1.0, float("nan")])
def test_teacher_weight_is_checked(value):
    with pytest.raises(ValueError, match="`teacher_weight`"):
        small_config(teacher_weight=value)


def test_init_from_starts_sdp_from_the_ann_weights_where_they_map(tmp_path):
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    from lerobot_sdp.teacher import sdp_key

    _save_teacher(tmp_path / "ann")
    ann = DiffusionPolicy.from_pretrained(tmp_path / "ann").diffusion.state_dict()
    warm = _policy(init_from=str(tmp_path / "ann")).diffusion.state_dict()
    plain = _policy().diffusion.state_dict()
    # every ANN tensor has its SDP counterpart, but the residual 1x1 conv that reads the action
    unmapped = sorted(k for k in ann if sdp_key(k) not in warm)
    assert unmapped == [
        "unet.down_modules.0.0.residual_conv.bias",
        "unet.down_modules.0.0.residual_conv.weight",
    ]
    copied = {sdp_key(k): v for k, v in ann.items() if k not in unmapped}
    for key, value in copied.items():
        assert torch.equal(warm[key], value), key
    assert torch.equal(warm["unet.encoder.conv.weight"], ann["unet.down_modules.0.0.conv1.block.0.weight"])
    assert torch.equal(warm["unet.decoder.conv.weight"], ann["unet.final_conv.1.weight"])
    assert torch.equal(warm["unet.up_modules.0.2.conv.weight"], ann["unet.up_modules.0.2.weight"])
    # the rest (LIF thresholds, the first block's conv1, ...) is SDP's own initialisation
    rest = set(warm) - set(copied)
    assert {
        "unet.down_modules.0.0.conv1.weight",
        "unet.encoder.lif.m",
        "unet.decoder.timestep_weights",
    } <= rest
    for key in rest:
        assert torch.equal(warm[key], plain[key]), key
    assert not torch.equal(warm["unet.mid_modules.0.conv1.weight"], plain["unet.mid_modules.0.conv1.weight"])


def test_init_from_and_teacher_path_take_a_hub_repo_id(tmp_path, monkeypatch):
    """The ANN as a Hub repo id, read offline from a cache laid out as a download leaves it."""
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setattr("huggingface_hub.constants.HF_HUB_OFFLINE", True)
    monkeypatch.setattr("huggingface_hub.constants.HF_HUB_CACHE", str(tmp_path / "hub"))
    _save_teacher(tmp_path / "ann")
    publish_to_cache(tmp_path / "ann", "someuser/ann-pusht", tmp_path / "hub")
    from_hub = _policy(init_from="someuser/ann-pusht", teacher_path="someuser/ann-pusht")
    from_folder = _policy(init_from=str(tmp_path / "ann"))
    for key, value in from_folder.state_dict().items():
        assert torch.equal(from_hub.state_dict()[key], value), key
    from_hub.train()
    _, diagnostics = from_hub.forward(pusht_batch())
    assert diagnostics["teacher_loss"] > 0  # the teacher came from the cache too
    with pytest.raises(
        FileNotFoundError, match=r"`teacher_path` 'someuser/not-cached': no LeRobot checkpoint"
    ):
        _policy(teacher_path="someuser/not-cached").forward(pusht_batch())


def test_init_from_is_not_needed_to_resume_or_evaluate(tmp_path):
    _save_teacher(tmp_path / "ann")
    policy = _policy(init_from=str(tmp_path / "ann"))
    policy.save_pretrained(tmp_path / "sdp")
    (tmp_path / "ann" / "model.safetensors").unlink()  # gone: loading must not read it
    loaded = SpikingDiffusionPolicy.from_pretrained(tmp_path / "sdp")
    assert loaded.config.init_from == str(tmp_path / "ann")
    for key, value in policy.state_dict().items():
        assert torch.equal(loaded.state_dict()[key], value), key
    assert torch.isfinite(_chunk(loaded)).all()
    with pytest.raises(FileNotFoundError, match="`init_from`.*cannot read its weights"):  # a new policy does
        _policy(init_from=str(tmp_path / "ann"))


def test_init_from_that_does_not_fit_is_refused_naming_what_differs(tmp_path):
    _save_teacher(tmp_path / "wide", down_dims=(32, 64, 256))
    with pytest.raises(ValueError, match=r"(?s)`init_from`.*differ in shape:\n  unet.down_modules.2.0.conv1"):
        _policy(init_from=str(tmp_path / "wide"))
    _save_teacher(tmp_path / "epsilon", prediction_type="epsilon")
    with pytest.raises(ValueError, match="(?s)`init_from`.*prediction_type: teacher 'epsilon'"):
        _policy(init_from=str(tmp_path / "epsilon"))
    _policy().save_pretrained(tmp_path / "sdp")
    with pytest.raises(ValueError, match="`init_from`.*'sdp' policy.*LeRobot `diffusion`"):
        _policy(init_from=str(tmp_path / "sdp"))
