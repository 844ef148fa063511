"""Structure of the spiking U-Net: binary spikes between blocks, Fig. 3(c) residuals, state isolation."""

import torch
from lerobot.policies.diffusion.modeling_diffusion import DiffusionConditionalUnet1d
from torch import nn

from lerobot_sdp.neuron import LIFNode
from lerobot_sdp.spiking_unet import (
    ConvNormLIF,
    SpikingConditionalResidualBlock1d,
    SpikingConditionalUnet1d,
    TemporalDecodingBlock,
)

from .conftest import small_config

GLOBAL_COND = 2 * (2 + 16)


def _unet(**overrides):
    torch.manual_seed(0)
    config = small_config(**overrides)
    return SpikingConditionalUnet1d(config, GLOBAL_COND), config


def _inputs(batch=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (
        torch.randn(batch, 16, 2, generator=g),
        torch.randint(0, 100, (batch,), generator=g),
        torch.randn(batch, GLOBAL_COND, generator=g),
    )


def _is_binary(t):
    return bool(((t == 0) | (t == 1)).all())


def test_output_shape_matches_ann_unet():
    unet, config = _unet()
    ann = DiffusionConditionalUnet1d(config, GLOBAL_COND)
    x, t, cond = _inputs()
    assert unet(x, t, cond).shape == ann(x, t, cond).shape == x.shape


def test_every_conv_but_the_encoding_conv_sees_only_spikes():
    unet, config = _unet()
    seen, failures = [], []

    def check(name):
        def hook(module, args):
            seen.append(name)
            if not _is_binary(args[0]):
                failures.append(name)

        return hook

    for name, module in unet.named_modules():
        if isinstance(module, (nn.Conv1d, nn.ConvTranspose1d)) and name != "encoder.conv":
            module.register_forward_pre_hook(check(name))
    unet(*_inputs())
    n_convs = sum(isinstance(m, (nn.Conv1d, nn.ConvTranspose1d)) for m in unet.modules())
    assert len(set(seen)) == n_convs - 1 > 20
    assert failures == []


def test_blocks_pass_binary_spikes_and_residual_sum_is_float_before_lif():
    unet, config = _unet()
    for module in unet.modules():  # conv2's GN starts at zero gain; give it a trained-like one
        if isinstance(module, SpikingConditionalResidualBlock1d):
            nn.init.normal_(module.norm2.weight)
    block_outputs, lif_inputs = [], []
    for module in unet.modules():
        if isinstance(module, (SpikingConditionalResidualBlock1d, ConvNormLIF)):
            module.register_forward_hook(lambda m, a, out: block_outputs.append(out))
        if isinstance(module, SpikingConditionalResidualBlock1d):
            module.lif_out.register_forward_pre_hook(lambda m, a: lif_inputs.append(a[0]))
    x, t, cond = _inputs()
    unet(x, t, cond)
    assert block_outputs and all(_is_binary(o) for o in block_outputs)
    # (T_S, B, C, L) with T_S = 4 everywhere
    assert all(o.shape[0] == config.snn_timesteps and o.shape[1] == x.shape[0] for o in block_outputs)
    # The residual sum (Fig. 3(c)) is taken on float conv outputs, so what reaches the LIF
    # is real-valued, not the {0, 1, 2} of a spike + spike sum (Fig. 3(b)).
    assert lif_inputs and all(not _is_binary(i) for i in lif_inputs)
    assert all(i.unique().numel() > 3 for i in lif_inputs)


def test_all_lif_layers_run_for_snn_timesteps():
    for ts in (1, 2, 8):
        unet, _ = _unet(snn_timesteps=ts)
        shapes = []
        for _, lif in unet.lif_nodes():
            lif.register_forward_pre_hook(lambda m, a: shapes.append(a[0].shape[0]))
        out = unet(*_inputs())
        assert set(shapes) == {ts}
        assert torch.isfinite(out).all()


def test_same_input_same_output_no_state_between_calls():
    unet, _ = _unet()
    unet.eval()
    x, t, cond = _inputs()
    first = unet(x, t, cond)
    unet(*_inputs(seed=5))  # a different call in between
    second = unet(x, t, cond)
    assert torch.equal(first, second)


def test_batch_items_do_not_interact():
    unet, _ = _unet()
    x, t, cond = _inputs(batch=4)
    full = unet(x, t, cond)
    alone = unet(x[2:3], t[2:3], cond[2:3])
    assert torch.allclose(full[2:3], alone, atol=1e-5)


def test_identity_residual_blocks_start_as_spike_pass_through():
    unet, config = _unet()
    block = unet.down_modules[0][1]  # C0 -> C0: identity residual
    spikes = (torch.rand(config.snn_timesteps, 3, 32, 16) > 0.6).float()
    assert torch.equal(block(spikes, torch.randn(3, block.cond_encoder[1].in_features)), spikes)


def test_decoding_block_starts_as_mean_over_timesteps():
    dec = TemporalDecodingBlock(8, 2, snn_timesteps=4)
    spikes = (torch.rand(4, 3, 8, 16) > 0.5).float()
    expected = dec.conv(spikes.flatten(0, 1)).view(4, 3, 2, 16).mean(0)
    assert torch.allclose(dec(spikes), expected, atol=1e-6)


def test_gradients_reach_every_parameter_including_thresholds():
    unet, _ = _unet()
    unet(*_inputs()).pow(2).mean().backward()
    missing = [n for n, p in unet.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    assert missing == []
    lifs = [lif for _, lif in unet.lif_nodes()]
    assert all(isinstance(lif, LIFNode) for lif in lifs)
    assert sum(bool(lif.m.grad.abs().sum() > 0) for lif in lifs) > len(lifs) // 2
