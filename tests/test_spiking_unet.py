"""Structure of the spiking U-Net: binary spikes between blocks, Fig. 3(c) residuals, state isolation."""

import pytest
import torch
from lerobot.policies.diffusion.modeling_diffusion import DiffusionConditionalUnet1d
from torch import nn

from lerobot_sdp import SpikingDiffusionPolicy
from lerobot_sdp.spiking import SURROGATES, LIFNode
from lerobot_sdp.spiking_unet import (
    Conv1d,
    ConvNormIntegrator,
    ConvNormLIF,
    SpikeGroupNorm,
    SpikingConditionalResidualBlock1d,
    SpikingConditionalUnet1d,
    TemporalDecodingBlock,
    fold_time,
    unfold_time,
)

from .conftest import pusht_batch, small_config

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


@pytest.mark.parametrize(
    "kwargs, length",
    [
        (dict(kernel_size=5, padding=2), 16),
        (dict(kernel_size=3, stride=2, padding=1), 7),  # the downsampling conv, odd length
        (dict(kernel_size=1), 4),
        (dict(kernel_size=5, padding=2, bias=False), 8),
    ],
)
def test_conv1d_without_autograd_matches_the_library_convolution(kwargs, length, monkeypatch):
    """A batch-1 chunk's T_S rows take the GEMM; a batch of envs and training the library conv."""
    torch.manual_seed(0)
    conv = Conv1d(6, 64, **kwargs)
    reference = nn.Conv1d(6, 64, **kwargs)
    reference.load_state_dict(conv.state_dict())
    library_calls = []
    library = nn.Conv1d.forward
    monkeypatch.setattr(
        nn.Conv1d, "forward", lambda self, x: library_calls.append(x.shape[0]) or library(self, x)
    )
    for batch in (4, 64):  # T_S = 4 x 1 env: the GEMM; 4 x 16 envs: the library convolution
        for x in (torch.randn(batch, 6, length), (torch.rand(batch, 6, length) > 0.7).float()):
            with torch.no_grad():
                fast = conv(x)
                expected = library(reference, x)
            assert fast.shape == expected.shape
            torch.testing.assert_close(fast, expected, rtol=1e-5, atol=1e-5)
            with_grad = conv(x.requires_grad_())  # the library path, differentiable
            assert with_grad.requires_grad
            torch.testing.assert_close(with_grad.detach(), expected)
    assert library_calls == [4, 4, 64, 64, 64, 64]  # with grad at batch 4; every call at batch 64


@pytest.mark.parametrize(
    "in_channels, kernel_size, stride, length", [(1024, 5, 1, 4), (2048, 3, 2, 8), (8192, 1, 1, 4)]
)
def test_the_weight_gradient_gemm_of_large_convs_matches_the_library(
    in_channels, kernel_size, stride, length
):
    """A weight of 2^21 elements or more trains through WeightGradGemmConv1d: the same output and
    the same gradients of input, weight and bias as nn.Conv1d; one channel fewer, the library."""
    torch.manual_seed(0)
    out_channels = -(-(2**21) // (in_channels * kernel_size))  # the fewest that take the GEMM
    pad = kernel_size // 2
    conv = Conv1d(in_channels, out_channels, kernel_size, stride=stride, padding=pad)
    reference = nn.Conv1d(in_channels, out_channels, kernel_size, stride=stride, padding=pad)
    reference.load_state_dict(conv.state_dict())
    x = (torch.rand(6, in_channels, length) > 0.7).float()
    grad = torch.randn(6, out_channels, (length + 2 * pad - kernel_size) // stride + 1)
    ours, theirs = x.clone().requires_grad_(), x.clone().requires_grad_()
    out = conv(ours)
    assert out.grad_fn.name() == "WeightGradGemmConv1dBackward"
    out.backward(grad)
    expected = reference(theirs)
    expected.backward(grad)
    torch.testing.assert_close(out, expected, rtol=1e-5, atol=1e-5)
    for a, b in (
        (ours.grad, theirs.grad),
        (conv.weight.grad, reference.weight.grad),
        (conv.bias.grad, reference.bias.grad),
    ):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)
    smaller = Conv1d(in_channels, out_channels - 1, kernel_size, stride=stride, padding=pad)
    assert smaller(x.requires_grad_()).grad_fn.name() != "WeightGradGemmConv1dBackward"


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


def test_film_is_chi_et_al_scale_times_h_plus_bias():
    """The condition scales conv1's normalized output and shifts it: scale * h + bias, as in
    Chi et al.'s block, not (1 + scale) * h + bias, which measured about twice the held-out
    action MSE (docs/research/residual_block.md). With scale 0 the LIF sees only the bias, and
    with scale 1 and bias 0 it sees GN(conv1(x)) unchanged."""
    torch.manual_seed(0)
    config = small_config()
    block = SpikingConditionalResidualBlock1d(16, 32, cond_dim=8, config=config)
    assert torch.equal(block.norm2.weight, torch.ones(32))  # PyTorch's init, not a small gain
    spikes = (torch.rand(4, 3, 16, 12) < 0.3).float()
    seen = []
    block.lif1.register_forward_pre_hook(lambda m, a: seen.append(a[0]))
    linear = block.film[-1]
    bias = torch.linspace(-1.0, 1.0, 32)
    with torch.no_grad():
        linear.weight.zero_()
        linear.bias.copy_(torch.cat([torch.zeros(32), bias]))
        block(spikes, block.film(torch.randn(3, 8)))
        assert torch.allclose(seen[-1], bias.view(1, 1, 32, 1).expand_as(seen[-1]))
        linear.bias.copy_(torch.cat([torch.ones(32), torch.zeros(32)]))
        block(spikes, block.film(torch.randn(3, 8)))
        h = block.norm1(block.conv1(spikes.flatten(0, 1)).view(4, 3, 32, 12))
        assert torch.allclose(seen[-1], h, atol=1e-6)


def test_all_lif_layers_run_for_snn_timesteps():
    for ts in (1, 2, 8):
        unet, _ = _unet(snn_timesteps=ts)
        shapes = []
        for _, lif in unet.lif_nodes():
            lif.register_forward_pre_hook(lambda m, a: shapes.append(a[0].shape[0]))
        out = unet(*_inputs())
        assert set(shapes) == {ts}
        assert torch.isfinite(out).all()


def test_low_noise_timesteps_run_every_lif_layer_at_their_own_snn_timesteps():
    unet, _ = _unet(low_noise_snn_timesteps=8, low_noise_below=40)
    shapes = []
    for _, lif in unet.lif_nodes():
        lif.register_forward_pre_hook(lambda m, a: shapes.append(a[0].shape[0]))
    x, _, cond = _inputs(batch=2)
    for t, expected in ((39, 8), (0, 8), (40, 4), (99, 4)):
        shapes.clear()
        unet(x, torch.full((2,), t), cond)
        assert set(shapes) == {expected}, t


def test_a_batch_on_both_sides_of_low_noise_below_equals_its_samples_one_by_one():
    """A training batch runs as two sub-batches, one per T_S; each sample's output lands back in place."""
    unet, _ = _unet(low_noise_snn_timesteps=8, low_noise_below=40)
    x, _, cond = _inputs(batch=5)
    t = torch.tensor([10, 70, 39, 40, 5])
    full = unet(x, t, cond)
    for i in range(5):
        assert torch.allclose(
            full[i : i + 1], unet(x[i : i + 1], t[i : i + 1], cond[i : i + 1]), atol=1e-5
        ), i
    # the two T_S give different outputs: without the split every sample would run at one of them
    same_t = unet(x, torch.full((5,), 10), cond)
    assert not torch.allclose(full[1], same_t[1], atol=1e-3)
    assert torch.allclose(full[0], same_t[0], atol=1e-5)


def test_low_noise_calls_train_their_own_decoding_sum_and_the_others_do_not_touch_it():
    unet, _ = _unet(low_noise_snn_timesteps=6, low_noise_below=40)
    assert unet.decoder.low_noise_timestep_weights.shape == (6,)
    x, _, cond = _inputs(batch=4)
    unet(x, torch.tensor([80, 90, 50, 60]), cond).square().mean().backward()
    assert unet.decoder.low_noise_timestep_weights.grad is None
    assert unet.decoder.timestep_weights.grad.abs().sum() > 0
    unet.zero_grad(set_to_none=True)
    unet(x, torch.tensor([80, 10, 50, 0]), cond).square().mean().backward()
    assert unet.decoder.low_noise_timestep_weights.grad.abs().sum() > 0
    assert unet.decoder.timestep_weights.grad.abs().sum() > 0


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


def test_decoding_block_starts_as_mean_over_timesteps():
    dec = TemporalDecodingBlock(8, 2, snn_timesteps=4)
    spikes = (torch.rand(4, 3, 8, 16) > 0.5).float()
    expected = dec.conv(spikes.flatten(0, 1)).view(4, 3, 2, 16).mean(0)
    assert torch.allclose(dec(spikes), expected, atol=1e-6)


def _frozen_tensors(policy, steps=3):
    """Names of U-Net parameters whose gradient is exactly zero after ``steps`` Adam steps."""
    policy.train()
    optimizer = torch.optim.Adam(policy.get_optim_params(), lr=1e-3)
    for step in range(steps + 1):
        optimizer.zero_grad()
        loss, _ = policy.forward(pusht_batch(16, seed=step))
        loss.backward()
        if step < steps:
            optimizer.step()
    return [n for n, p in policy.spiking_unet.named_parameters() if p.grad is None or not p.grad.any()]


THRESHOLDS = [  # (mode, init, offset): LCMT inits across (0, 1) and Table II's fixed offsets
    ("lcmt", 0.05, 0.0),
    ("lcmt", 0.3, 0.0),
    ("lcmt", 0.7, 0.0),
    ("lcmt", 0.95, 0.0),
    ("fixed", 0.5, -0.003),
    ("fixed", 0.3, 0.003),
]


@pytest.mark.parametrize("surrogate", list(SURROGATES))
@pytest.mark.parametrize("mode, init, offset", THRESHOLDS, ids=[f"{m}-{i}{o:+}" for m, i, o in THRESHOLDS])
def test_no_block_is_frozen(surrogate, mode, init, offset):
    """Every conv, GroupNorm, FiLM and threshold tensor of every block keeps a non-zero gradient.

    With Eq. 7's one-sided window, a zero-gain conv2 GroupNorm and an identity residual, a block's
    output LIF sees u in {0, 1} only: for theta < 0.5 both u - theta = -theta and 1 - theta lie
    outside [0, 0.5], and the whole block gets exactly zero gradient for good.
    """
    torch.manual_seed(0)
    policy = SpikingDiffusionPolicy(
        small_config(surrogate=surrogate, threshold_mode=mode, threshold_init=init, threshold_offset=offset)
    )
    assert _frozen_tensors(policy) == []


def test_no_block_is_frozen_with_staggered_thresholds_and_norm_over_time():
    torch.manual_seed(0)
    policy = SpikingDiffusionPolicy(small_config(threshold_stagger=0.5, norm_over_time=True))
    assert _frozen_tensors(policy) == []


def test_soft_reset_reaches_every_lif_layer_and_trains_every_block():
    torch.manual_seed(0)
    policy = SpikingDiffusionPolicy(small_config(lif_reset="soft"))
    nodes = policy.diffusion.unet.lif_nodes()
    assert nodes and {node.reset for _, node in nodes} == {"soft"}
    assert _frozen_tensors(policy) == []


def test_norm_over_time_keeps_what_differs_between_timesteps():
    torch.manual_seed(0)
    per_step, over_time = SpikeGroupNorm(2, 4, over_time=False), SpikeGroupNorm(2, 4, over_time=True)
    z = torch.randn(1, 3, 4, 3)
    x = torch.cat([z, -z], dim=-1)  # zero mean per channel
    x = torch.cat([x, 3 * x])  # timestep 1: three times the current of timestep 0
    y = per_step(x)
    assert torch.allclose(y[0], y[1], atol=1e-5)  # per step: the difference is normalized away
    assert torch.allclose(y[0], nn.GroupNorm(2, 4)(x[0]), atol=1e-6)
    y = over_time(x)
    assert torch.allclose(3 * y[0], y[1], atol=1e-5)  # over time: the ratio survives
    # statistics of the two timesteps together: GroupNorm of the timesteps laid side by side
    side_by_side = nn.GroupNorm(2, 4)(torch.cat([x[0], x[1]], dim=-1))
    assert torch.allclose(y, torch.stack([side_by_side[..., :6], side_by_side[..., 6:]]), atol=1e-5)
    assert torch.equal(per_step(x.flatten(0, 1)), per_step(x).flatten(0, 1))
    with pytest.raises(ValueError, match=r"\(T_S, B, C, L\)"):
        over_time(x.flatten(0, 1))


def test_a_spiking_unet_uses_its_timesteps_only_with_staggered_thresholds():
    x, t, cond = _inputs()
    for stagger, expect_equal in ((0.0, True), (0.5, False)):
        unet, _ = _unet(lif_tau=0.0, threshold_stagger=stagger)
        steps = []
        unet.final_conv.lif.register_forward_hook(lambda m, a, out: steps.append(out))
        with torch.no_grad():
            unet(x, t, cond)
        # tau 0: with one threshold every layer gets the same current at every step
        assert all(torch.equal(steps[0][0], s) for s in steps[0]) == expect_equal


def test_gradients_reach_every_parameter_including_thresholds():
    unet, _ = _unet()
    unet(*_inputs()).pow(2).mean().backward()
    dead = [
        n
        for n, p in unet.named_parameters()
        if p.grad is None or not torch.isfinite(p.grad).all() or not p.grad.any()
    ]
    assert dead == []
    assert all(lif.m.grad.abs().min() > 0 for _, lif in unet.lif_nodes())  # every channel's threshold


def _saved_bytes(fn):
    """Run fn(); return its result and the bytes autograd saved for backward meanwhile."""
    total = 0

    def pack(t):
        nonlocal total
        total += t.numel() * t.element_size()
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        out = fn()
    return out, total


def test_gradient_checkpointing_gives_the_same_gradients_with_less_saved():
    x, t, cond = _inputs()
    grads, saved = {}, {}
    for gc in (False, True):
        unet, _ = _unet(gradient_checkpointing=gc)
        unet.train()
        out, saved[gc] = _saved_bytes(lambda: unet(x, t, cond))
        (out * torch.linspace(-1, 1, out.numel()).view_as(out)).sum().backward()
        grads[gc] = {n: p.grad.clone() for n, p in unet.named_parameters()}
        firing = [lif.firing_rate for _, lif in unet.lif_nodes()]
        assert all(r is not None for r in firing)
    assert grads[True].keys() == grads[False].keys()
    for name, g in grads[False].items():
        torch.testing.assert_close(grads[True][name], g, rtol=1e-5, atol=1e-6, msg=name)
    assert saved[True] < 0.5 * saved[False], (saved[True], saved[False])
    # only in training: eval and no-grad calls never checkpoint
    unet.eval()
    with torch.no_grad():
        torch.testing.assert_close(unet(x, t, cond), out.detach())


def test_the_condition_without_autograd_is_a_timestep_table_plus_one_term_per_observation():
    """Without autograd each FiLM input and the condition skip are read from a table over the
    diffusion timesteps plus an observation term computed once per observation tensor: the same
    values as the Linears of the step embedding and observation give, before and after the
    weights change, for each new observation, and no condition Linear runs per denoising step."""
    unet, _ = _unet(condition_skip=True)
    with torch.no_grad():
        unet.decoder.condition_skip.weight.normal_()  # zero-initialised: give it values to check
    x, t, cond = _inputs(batch=3)
    linear_calls = []
    for m in unet.modules():
        if isinstance(m, nn.Linear):
            m.register_forward_hook(lambda *_: linear_calls.append(1))

    def assert_cache_matches(timestep, obs):
        direct = unet.condition(timestep, obs)  # autograd on: the Linears of [e(k), o]
        with torch.no_grad():
            cached = unet.condition(timestep, obs)
            out = unet(x, timestep, obs)
        assert set(cached) == set(direct) and len(cached) == 13  # 12 residual blocks and the skip
        for user in direct:
            torch.testing.assert_close(cached[user], direct[user].detach())
        torch.testing.assert_close(out, unet(x, timestep, obs).detach())

    assert_cache_matches(t, cond)
    with torch.no_grad():  # the next denoising steps of the same chunk: no Linear runs
        linear_calls.clear()
        for k in (99, 50, 0):
            unet(x, torch.full((3,), k), cond)
        assert linear_calls == []
    assert_cache_matches(torch.full((3,), 7), cond + 1.0)  # another observation
    with torch.no_grad():  # weights changed in place (an optimizer step, a loaded state dict)
        for p in unet.parameters():
            p.add_(0.01 * torch.randn_like(p))
    assert_cache_matches(t, cond)


def test_condition_skip_starts_at_zero_then_adds_a_linear_map_of_the_condition_per_step_and_action():
    unet, _ = _unet(condition_skip=True)
    x, t, cond = _inputs()
    skip = unet.decoder.condition_skip
    before = unet(x, t, cond)
    unet.decoder.condition_skip = None  # the same weights without the skip
    assert torch.equal(unet(x, t, cond), before)  # zero-initialised: the plain SDP at the start
    unet.decoder.condition_skip = skip
    full_cond = torch.cat([unet.diffusion_step_encoder(t), cond], dim=-1)
    horizon = x.shape[1]
    # one row of the map is one (action dimension, horizon step): only that output moves, by that row's value
    a, h = 1, 5
    with torch.no_grad():
        skip.weight[a * horizon + h] = torch.linspace(-1, 1, skip.in_features)
        skip.bias[a * horizon + h] = 0.25
    moved = unet(x, t, cond) - before
    expected = torch.zeros_like(moved)
    expected[:, h, a] = full_cond @ skip.weight[a * horizon + h].detach() + 0.25
    torch.testing.assert_close(moved, expected, rtol=1e-5, atol=1e-5)


def test_no_block_is_frozen_with_the_condition_skip():
    torch.manual_seed(0)
    policy = SpikingDiffusionPolicy(small_config(condition_skip=True))
    assert _frozen_tensors(policy) == []
    assert policy.spiking_unet.decoder.condition_skip.weight.grad.abs().sum() > 0


def test_the_membrane_readout_is_the_lif_charge_without_fire_or_reset():
    """u[t] = tau * u[t-1] + x[t] on the conv's normalized current, passed on as floats."""
    config = small_config(readout="membrane", lif_tau=0.25)
    torch.manual_seed(0)
    layer = ConvNormIntegrator(Conv1d(8, 16, 3, padding=1), 16, config)
    spikes = (torch.rand(4, 2, 8, 6) < 0.4).float()
    current = layer.norm(unfold_time(layer.conv(fold_time(spikes)), 4))
    expected = [current[0]]
    for x in current[1:]:
        expected.append(0.25 * expected[-1] + x)
    membrane = layer(spikes)
    assert torch.allclose(membrane, torch.stack(expected), atol=1e-6)
    assert not _is_binary(membrane) and (membrane < 0).any()  # neither spikes nor rectified
    assert not any(isinstance(m, LIFNode) for m in layer.modules())


def test_the_membrane_readout_feeds_the_decoder_floats_and_every_other_conv_spikes():
    unet, _ = _unet(readout="membrane")
    assert isinstance(unet.final_conv, ConvNormIntegrator)
    binary = {}

    def record(name):
        def hook(module, args):
            binary[name] = _is_binary(args[0])

        return hook

    for name, m in unet.named_modules():
        if isinstance(m, (nn.Conv1d, nn.ConvTranspose1d)):
            m.register_forward_pre_hook(record(name))
    out = unet(*_inputs())
    floats = {name for name, b in binary.items() if not b}
    assert floats == {"encoder.conv", "decoder.conv"}
    out.square().mean().backward()  # the readout's gradient is exact: no surrogate in the way
    assert unet.final_conv.conv.weight.grad.abs().sum() > 0


def test_a_spike_readout_checkpoint_does_not_load_as_a_membrane_readout(tmp_path):
    from lerobot.configs.policies import PreTrainedConfig

    torch.manual_seed(0)
    SpikingDiffusionPolicy(small_config()).save_pretrained(tmp_path)
    config = PreTrainedConfig.from_pretrained(tmp_path)
    config.readout = "membrane"  # the weights hold the last layer's thresholds, which it has none of
    with pytest.raises(ValueError, match="unexpected keys.*final_conv.lif"):
        SpikingDiffusionPolicy.from_pretrained(tmp_path, config=config)
