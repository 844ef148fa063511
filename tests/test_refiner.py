"""The hybrid: a float LeRobot U-Net (``refiner_path``) denoises the last ``refiner_steps`` steps."""

from pathlib import Path

import pytest
import torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
from torch import nn

from lerobot_sdp import SpikingDiffusionPolicy
from lerobot_sdp.energy import OperationCounter, measure_energy
from lerobot_sdp.model_card import make_model_card

from .conftest import fits_sdp, pusht_batch, save_ann, small_config

REFINER_DIMS = (16, 32, 64)


def _save_refiner(folder, **overrides):
    """A narrower LeRobot ANN that fits ``small_config()`` as a refiner."""
    return save_ann(folder, **{**fits_sdp(), "down_dims": REFINER_DIMS, **overrides})


def _policy(**overrides):
    torch.manual_seed(0)
    return SpikingDiffusionPolicy(small_config(**overrides)).eval()


def _obs(seed=0):
    return {k: v for k, v in pusht_batch(3, seed=seed).items() if k.startswith("observation.")}


def _chunk(policy, seed=0):
    noise = torch.randn(3, 16, 2, generator=torch.Generator().manual_seed(seed))
    policy.reset()
    return policy.predict_action_chunk(_obs(seed), noise=noise)


def _record_timesteps(module, calls):
    return module.register_forward_pre_hook(lambda m, args: calls.append(int(args[1].flatten()[0])))


def test_the_refiner_takes_the_last_steps_and_sdp_the_others(tmp_path):
    path = _save_refiner(tmp_path / "ann")
    policy = _policy(refiner_path=path, refiner_steps=1)  # DDIM-3: t = 66, 33, 0
    ann_unet = DiffusionPolicy.from_pretrained(path).diffusion.unet
    assert policy.config.refiner_down_dims == REFINER_DIMS
    for key, value in ann_unet.state_dict().items():
        assert torch.equal(policy.refiner.state_dict()[key], value), key
    snn_calls, refiner_calls = [], []
    _record_timesteps(policy.spiking_unet, snn_calls)
    _record_timesteps(policy.refiner, refiner_calls)
    hybrid = _chunk(policy)
    assert (snn_calls, refiner_calls) == ([66, 33], [0])
    assert policy.diffusion.unet is policy.spiking_unet  # the switch is undone after the chunk
    policy.config.refiner_steps = 2
    snn_calls.clear(), refiner_calls.clear()
    _chunk(policy)
    assert (snn_calls, refiner_calls) == ([66], [33, 0])
    policy.config.refiner_steps = 0  # SDP alone, the refiner kept
    alone = _chunk(policy)
    assert refiner_calls == [33, 0] and len(snn_calls) == 4
    assert torch.equal(alone, _chunk(_policy()))  # the same SDP weights: the refiner changed nothing else
    assert not torch.allclose(hybrid, alone)


def test_a_hybrid_checkpoint_carries_its_refiner_and_loads_without_its_path(tmp_path):
    policy = _policy(refiner_path=_save_refiner(tmp_path / "ann"), refiner_steps=1)
    before = _chunk(policy)
    policy.save_pretrained(tmp_path / "hybrid")
    (tmp_path / "ann" / "model.safetensors").unlink()  # gone: loading must not read it
    loaded = SpikingDiffusionPolicy.from_pretrained(tmp_path / "hybrid")
    assert loaded.config.refiner_down_dims == REFINER_DIMS
    assert torch.equal(_chunk(loaded), before)
    card = str(make_model_card(loaded.config, "local/pusht", None, None))
    assert "| Float refiner (a hybrid) | LeRobot's U-Net `(16, 32, 64)` for the last 1 steps |" in card
    with pytest.raises(FileNotFoundError, match="`refiner_path`.*cannot read its weights"):  # a new one does
        _policy(refiner_path=str(tmp_path / "ann"))


def test_a_trained_sdp_takes_a_refiner_when_loaded(tmp_path):
    """As ``lerobot-eval --policy.path=<sdp> --policy.refiner_path=<ann>`` builds it."""
    path = _save_refiner(tmp_path / "ann")
    _policy().save_pretrained(tmp_path / "sdp")
    config = PreTrainedConfig.from_pretrained(tmp_path / "sdp")
    config.refiner_path, config.refiner_steps = path, 1
    loaded = SpikingDiffusionPolicy.from_pretrained(tmp_path / "sdp", config=config)
    assert torch.equal(_chunk(loaded), _chunk(_policy(refiner_path=path, refiner_steps=1)))
    with pytest.raises(
        ValueError, match="missing keys.*diffusion.refiner"
    ):  # a checkpoint's own refiner is kept
        config.refiner_path = None
        config.refiner_down_dims = REFINER_DIMS
        SpikingDiffusionPolicy.from_pretrained(tmp_path / "sdp", config=config)


def test_the_refiner_is_frozen_never_trained_and_not_optimized(tmp_path):
    policy = _policy(refiner_path=_save_refiner(tmp_path / "ann"))
    refiner_params = {id(p) for p in policy.refiner.parameters()}
    optimized = [p for group in policy.get_optim_params() for p in group["params"]]
    assert optimized and not refiner_params & {id(p) for p in optimized}
    assert len(optimized) + len(refiner_params) == len(list(policy.parameters()))
    calls = []
    _record_timesteps(policy.refiner, calls)
    policy.train()
    policy.forward(pusht_batch())[0].backward()
    assert calls == [] and all(p.grad is None for p in policy.refiner.parameters())


def test_a_refiner_is_swapped_into_a_trained_hybrid_without_touching_its_sdp(tmp_path):
    from benchmarks.research.swap_refiner import swap_refiner

    warm = save_ann(tmp_path / "warm", **fits_sdp())
    policy = _policy(refiner_path=_save_refiner(tmp_path / "ann"), refiner_steps=1, init_from=warm)
    policy.save_pretrained(tmp_path / "hybrid")
    (tmp_path / "warm" / "model.safetensors").unlink()  # the trained weights are kept, not warm-started again
    other = _save_refiner(tmp_path / "ann8", seed=2, down_dims=(8, 16, 32))
    swap_refiner(tmp_path / "hybrid", Path(other), tmp_path / "swapped", refiner_steps=1)
    (tmp_path / "ann8" / "model.safetensors").unlink()  # the new checkpoint carries its refiner
    swapped = SpikingDiffusionPolicy.from_pretrained(tmp_path / "swapped")
    assert swapped.config.refiner_down_dims == (8, 16, 32) and swapped.config.init_from == warm
    for key, value in policy.spiking_unet.state_dict().items():
        assert torch.equal(swapped.spiking_unet.state_dict()[key], value), key
    swapped.config.refiner_steps = policy.config.refiner_steps = 0  # SDP alone: the same chunk
    assert torch.equal(_chunk(swapped), _chunk(policy))
    swapped.config.refiner_steps = policy.config.refiner_steps = 1
    assert not torch.allclose(_chunk(swapped), _chunk(policy))  # another refiner at the last step
    with pytest.raises(FileExistsError, match="swapped exists"):
        swap_refiner(tmp_path / "hybrid", Path(other), tmp_path / "swapped")


@pytest.mark.parametrize(
    "overrides, match",
    [
        (dict(diffusion_step_embed_dim=64), "diffusion_step_embed_dim: refiner 64, SDP 32"),
        (dict(kernel_size=3), "kernel_size: refiner 3, SDP 5"),
        (dict(prediction_type="epsilon"), "prediction_type: teacher 'epsilon', SDP 'sample'"),
    ],
)
def test_a_refiner_that_does_not_fit_is_refused_naming_what_differs(tmp_path, overrides, match):
    path = _save_refiner(tmp_path, **overrides)
    with pytest.raises(ValueError, match=f"(?s)`refiner_path`.*{match}"):
        _policy(refiner_path=path)


def test_refiner_fields_are_checked(tmp_path):
    path = _save_refiner(tmp_path / "ann")
    with pytest.raises(
        ValueError, match=r"down_dims: refiner \(16, 32, 64\), SDP's refiner_down_dims \(8, 16, 32\)"
    ):
        _policy(refiner_path=path, refiner_down_dims=(8, 16, 32))
    with pytest.raises(ValueError, match="`refiner_steps`=3 leaves no denoising step to SDP"):
        small_config(refiner_path=path, refiner_steps=3)  # num_inference_steps=3
    with pytest.raises(ValueError, match="`refiner_steps` must be an integer >= 0"):
        small_config(refiner_steps=-1)
    with pytest.raises(ValueError, match="`refiner_down_dims` must be divisible by `n_groups`=8"):
        small_config(refiner_path=path, refiner_down_dims=(12, 24, 48))
    with pytest.raises(ValueError, match="`refiner_down_dims`=.*is set but `refiner_path` is not"):
        _policy(refiner_down_dims=REFINER_DIMS)
    policy = _policy(refiner_path=path, refiner_steps=2)
    policy.diffusion.num_inference_steps = 2  # as a sampler set after loading
    with pytest.raises(
        ValueError, match="`refiner_steps`=2 leaves no denoising step to SDP with num_inference_steps=2"
    ):
        _chunk(policy)


def test_a_refiner_is_refused_for_image_inputs(tmp_path):
    from lerobot.configs.types import FeatureType, PolicyFeature

    images = {
        "observation.state": PolicyFeature(FeatureType.STATE, (2,)),
        "observation.image": PolicyFeature(FeatureType.VISUAL, (3, 96, 96)),
    }
    config = small_config(input_features=images, refiner_path=str(tmp_path), crop_shape=(84, 84))
    with pytest.raises(ValueError, match="`refiner_path` takes state inputs only.*observation.image"):
        config.validate_features()


def test_energy_charges_the_refiner_its_macs_at_its_steps_only(tmp_path):
    policy = _policy(refiner_path=_save_refiner(tmp_path / "ann"), refiner_steps=1)
    torch.manual_seed(0)
    report = measure_energy(policy, [_obs(0), _obs(1)])  # with its progress bar, as the CLI runs it
    # one call of the refiner's U-Net, every layer (its step MLP and FiLM maps too), per sample
    counter = OperationCounter(policy.refiner, spike_layers=set())
    with torch.no_grad():
        policy.refiner(torch.randn(1, 16, 2), torch.zeros(1, dtype=torch.long), torch.zeros(1, 36))
    counter.remove()
    assert report.refiner_steps == 1
    assert report.refiner_macs_per_chunk == pytest.approx(sum(r.macs for r in counter.results()))
    assert not any(
        name.startswith(("down_modules", "mid_modules")) and "cond_encoder" in name
        for name in (r.name for r in report.snn_layers)
    )
    chunk, step = report.totals()["per_action_chunk"], report.totals()["per_denoising_step"]
    condition = report.e_mac_pj * report.condition_macs_per_chunk * 1e-6
    assert chunk["refiner_uJ"] == pytest.approx(report.e_mac_pj * report.refiner_macs_per_chunk * 1e-6)
    assert chunk["energy_snn_uJ"] == pytest.approx(
        2 * step["energy_snn_uJ"] + chunk["refiner_uJ"] + condition
    )
    assert "the float refiner takes the last 1 of the 3 steps" in report.table()
    assert isinstance(policy.refiner, nn.Module) and policy.diffusion.unet is policy.spiking_unet
