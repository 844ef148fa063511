"""Energy accounting (Eq. 12-14): hand-computed counts, firing-rate bounds, silent networks."""

import json

import pytest
import torch
from lerobot.policies.diffusion.modeling_diffusion import DiffusionConditionalUnet1d
from torch import nn

from lerobot_sdp import SpikingDiffusionPolicy
from lerobot_sdp.energy import ENERGY_PRESETS_PJ, OperationCounter, count_ann_twin, measure_energy
from lerobot_sdp.energy.figures import save_figures
from lerobot_sdp.spiking import LIFNode

from .conftest import pusht_batch, small_config


class ToySNN(nn.Module):
    """LIF (fixed threshold 0.5, no leak) -> Conv1d(2->3, k=3) on spikes; Linear(4->5) on floats."""

    def __init__(self):
        super().__init__()
        self.lif = LIFNode(2, tau=0.0, threshold_mode="fixed", threshold_init=0.5)
        self.conv = nn.Conv1d(2, 3, 3, padding=1)
        self.fc = nn.Linear(4, 5)

    def forward(self, currents, features):
        spikes = self.lif(currents)  # (T, B, C, L)
        return self.conv(spikes.flatten(0, 1)), self.fc(features)


def test_toy_network_counts_match_hand_computation():
    # T=4, B=1, C=2, L=4: 8 neurons per timestep fire 2, 4, 0 and 8 times -> psi_t = 1/4, 1/2, 0, 1.
    currents = torch.zeros(4, 1, 2, 4)
    currents[0, 0, 0, :2] = 1.0
    currents[1, 0, 1, :] = 1.0
    currents[3] = 1.0
    toy = ToySNN()
    counter = OperationCounter(toy, snn_timesteps=4)
    toy(currents, torch.randn(1, 4))
    rows = {r.name: r for r in counter.results()}
    # dense MACs of one pass: C_out * L * C_in * K = 3 * 4 * 2 * 3 = 72
    assert rows["conv"].kind == "spike" and rows["conv"].macs == 72
    assert rows["conv"].firing_rate_per_timestep == [0.25, 0.5, 0.0, 1.0]
    assert rows["conv"].firing_rate == pytest.approx(0.4375)
    # SOPs, spike by spike: a spike at position 0 or 3 meets 2 of the 3 taps (the third is
    # padding), at 1 or 2 all 3; each tap is C_out = 3 accumulates. t=0: ch0 at 0, 1 -> (2 + 3) * 3
    # = 15; t=1: ch1 everywhere -> 10 * 3 = 30; t=2: 0; t=3: both channels -> 60. Total 105, where
    # Eq. 14's T_S * psi * MACs = 4 * 0.4375 * 72 = 126 also charges the padding.
    assert rows["conv"].sops == pytest.approx(105.0) and rows["conv"].float_macs == 0
    assert rows["fc"].kind == "float" and rows["fc"].float_macs == 20 and rows["fc"].sops == 0


def test_counts_are_per_sample():
    toy = ToySNN()
    counter = OperationCounter(toy, snn_timesteps=4)
    counter.batch_size = 3
    currents = torch.ones(4, 3, 2, 4)
    toy(currents, torch.randn(3, 4))
    rows = {r.name: r for r in counter.results()}
    assert rows["conv"].macs == 72 and rows["conv"].sops == pytest.approx(4 * 60)
    assert rows["fc"].float_macs == 20


def _brute_force_accumulates(layer, spikes):
    """Loop over every spike and every weight it meets; count the ones that land in the output."""
    (k,), (stride,), (pad,) = layer.kernel_size, layer.stride, layer.padding
    n, _, length = spikes.shape
    count = 0
    for _, _, i in spikes.nonzero().tolist():
        for tap in range(k):
            if isinstance(layer, nn.Conv1d):  # output o reads input o * stride + tap - pad
                o, rem = divmod(i - tap + pad, stride)
                l_out = (length + 2 * pad - k) // stride + 1
                lands = rem == 0 and 0 <= o < l_out
            else:  # ConvTranspose1d: input i writes output i * stride + tap - pad
                o = i * stride + tap - pad
                lands = 0 <= o < (length - 1) * stride - 2 * pad + k
            count += layer.out_channels * lands
    return count


@pytest.mark.parametrize(
    "layer",
    [
        nn.Conv1d(3, 4, 5, padding=2),
        nn.Conv1d(3, 4, 3, stride=2, padding=1),
        nn.ConvTranspose1d(3, 4, 4, 2, 1),
    ],
    ids=["conv_k5", "conv_stride2", "conv_transpose"],
)
def test_spike_accumulates_match_a_spike_by_spike_count(layer):
    spikes = (torch.rand(2, 3, 7, generator=torch.Generator().manual_seed(0)) < 0.4).float()
    counter = OperationCounter(layer, snn_timesteps=1)
    out = layer(spikes)
    row = counter.results()[0]
    assert row.kind == "spike" and row.sops == _brute_force_accumulates(layer, spikes)
    assert row.sops < row.firing_rate * row.macs  # Eq. 14's rate x MACs also charges the padding
    # dense MACs: Conv1d computes C_in * K products per output, ConvTranspose1d C_out * K per input
    if isinstance(layer, nn.Conv1d):
        assert row.macs == out.numel() * 3 * layer.kernel_size[0]
    else:
        assert row.macs == spikes.numel() * 4 * 4


@pytest.mark.parametrize("stride, padding", [(1, 1), (2, 1), (2, 0)])
def test_conv2d_spike_accumulates_match_a_spike_by_spike_count(stride, padding):
    """The spiking image encoder's convs: each spike meets C_out weights per tap inside the output."""
    layer = nn.Conv2d(3, 4, 3, stride, padding)
    spikes = (torch.rand(2, 3, 6, 7, generator=torch.Generator().manual_seed(0)) < 0.4).float()
    counter = OperationCounter(layer, snn_timesteps=1)
    out = layer(spikes)
    h_out, w_out = out.shape[-2:]
    count = 0
    for _, _, i, j in spikes.nonzero().tolist():
        for di in range(3):
            for dj in range(3):  # output (o, p) reads input (o * stride + di - pad, p * stride + dj - pad)
                o, ro = divmod(i - di + padding, stride)
                q, rq = divmod(j - dj + padding, stride)
                count += 4 * (ro == rq == 0 and 0 <= o < h_out and 0 <= q < w_out)
    row = counter.results()[0]
    assert row.kind == "spike" and row.sops == count
    assert row.macs == out.numel() * 3 * 9


def test_ann_twin_macs_are_counted_from_lerobot_unet():
    """Every conv of LeRobot's U-Net per step; its condition priced as SDP's: the FiLM encoders'
    observation columns once per chunk, the step MLP and step columns not at all."""
    cfg = small_config()
    rows, condition_per_chunk = count_ann_twin(cfg, global_cond_dim=36)
    rows = {r.name: r for r in rows}
    assert all(r.kind == "float" and r.sops == 0 for r in rows.values())
    # final 1x1 conv: action_dim * horizon * C0 = 2 * 16 * 32
    assert rows["final_conv.1"].macs == 2 * 16 * 32
    ann = DiffusionConditionalUnet1d(cfg, global_cond_dim=36)
    convs = [m for m in ann.modules() if isinstance(m, (nn.Conv1d, nn.ConvTranspose1d))]
    assert len(rows) == len(convs) and not any("encoder" in name for name in rows)
    film_outputs = [m.out_features for n, m in ann.named_modules() if n.endswith("cond_encoder.1")]
    assert len(film_outputs) == 12 and condition_per_chunk == 36 * sum(film_outputs)


def _policy(**overrides):
    torch.manual_seed(0)
    return SpikingDiffusionPolicy(small_config(**overrides))


def _obs_batches(n=2, batch_size=3):
    out = []
    for seed in range(n):
        b = pusht_batch(batch_size, seed=seed)
        out.append({k: v for k, v in b.items() if k.startswith("observation.")})
    return out


def test_measured_firing_rates_lie_in_unit_interval_and_energy_follows_eq12_13():
    policy = _policy()
    report = measure_energy(policy, _obs_batches(), progress=False)
    spike_rows = [r for r in report.snn_layers if r.kind == "spike"]
    assert len(spike_rows) > 20
    for r in spike_rows:
        assert 0.0 <= r.firing_rate <= 1.0
        assert all(0.0 <= v <= 1.0 for v in r.firing_rate_per_timestep)
        assert len(r.firing_rate_per_timestep) == 4
    assert any(r.firing_rate > 0 for r in spike_rows)
    float_rows = {r.name for r in report.snn_layers if r.kind == "float"}
    assert float_rows == {"encoder.conv"}  # the condition's maps run once per chunk, not per step
    assert report.n_samples == 6
    assert set(report.thresholds) == {n for n, _ in policy.spiking_unet.lif_nodes()}


def test_energy_matches_counts_made_another_way():
    """Eq. 12-13 from counts the report does not make: accumulates as a conv of the spikes with
    all-ones weights, float MACs and the ANN's MACs from PyTorch's FlopCounterMode (2 FLOPs per MAC)."""
    from torch.utils.flop_counter import FlopCounterMode

    policy = _policy()
    unet = policy.spiking_unet
    sops, float_macs = [0.0], [0.0]

    def spike_conv_hook(layer, args, out):
        ones = torch.ones_like(layer.weight)
        if isinstance(layer, nn.ConvTranspose1d):
            sops[0] += (
                nn.functional.conv_transpose1d(args[0], ones, None, layer.stride, layer.padding).sum().item()
            )
        else:
            sops[0] += nn.functional.conv1d(args[0], ones, None, layer.stride, layer.padding).sum().item()

    def float_hook(layer, args, out):
        with FlopCounterMode(display=False) as flops:
            layer.forward(args[0])  # forward, not __call__: no hooks, no recursion
        float_macs[0] += flops.get_total_flops() / 2

    with torch.no_grad():  # the condition's timestep table, built once per set of weights
        unet.condition(torch.zeros(1, dtype=torch.long), None)
    handles = []
    for m in unet.modules():
        if isinstance(m, (nn.Conv1d, nn.ConvTranspose1d)) and m is not unet.encoder.conv:
            handles.append(m.register_forward_hook(spike_conv_hook))
        elif isinstance(m, nn.Linear) or m is unet.encoder.conv:
            handles.append(m.register_forward_hook(float_hook))
    report = measure_energy(policy, _obs_batches(), progress=False)
    for h in handles:
        h.remove()
    calls = report.n_samples * policy.config.num_inference_steps  # per sample, per denoising step
    assert report.sops == pytest.approx(sops[0] / calls)
    assert report.snn_float_macs == pytest.approx(float_macs[0] / calls)

    # the ANN per step: every FLOP of LeRobot's U-Net but its Linears (step MLP, FiLM encoders)
    ann = DiffusionConditionalUnet1d(policy.config, global_cond_dim=36)
    with FlopCounterMode(display=False) as flops:
        ann(torch.randn(1, 16, 2), torch.zeros(1, dtype=torch.long), torch.zeros(1, 36))
    linears = [m for m in ann.modules() if isinstance(m, nn.Linear)]
    ann_step_macs = flops.get_total_flops() / 2 - sum(m.in_features * m.out_features for m in linears)
    assert report.ann_macs == pytest.approx(ann_step_macs)

    e_ac, e_mac = ENERGY_PRESETS_PJ["fp32-45nm"]
    e_snn = (e_ac * sops[0] + e_mac * float_macs[0]) / calls * 1e-6
    e_ann = e_mac * ann_step_macs * 1e-6
    step = report.totals()["per_denoising_step"]
    assert step["energy_snn_uJ"] == pytest.approx(e_snn) and step["energy_ann_uJ"] == pytest.approx(e_ann)
    assert step["reduction_pct"] == pytest.approx(100 * (1 - e_snn / e_ann))
    # once per chunk, the observation's 36 columns of every Linear that reads the condition
    snn_condition = 36 * sum(
        m.out_features
        for n, m in unet.named_modules()
        if isinstance(m, nn.Linear) and not n.startswith("diffusion_step_encoder")
    )
    ann_condition = 36 * sum(m.out_features for m in linears[2:])  # all but the step MLP's two
    chunk = report.totals()["per_action_chunk"]
    # num_inference_steps = 3, no image encoder
    assert chunk["energy_snn_uJ"] == pytest.approx(3 * e_snn + e_mac * snn_condition * 1e-6)
    assert chunk["energy_ann_uJ"] == pytest.approx(3 * e_ann + e_mac * ann_condition * 1e-6)


def test_silent_network_has_no_sops_downstream():
    policy = _policy(threshold_mode="fixed", threshold_init=1e9)
    report = measure_energy(policy, _obs_batches(1), progress=False)
    spike_rows = [r for r in report.snn_layers if r.kind == "spike"]
    assert spike_rows and all(r.sops == 0 and r.firing_rate == 0 for r in spike_rows)
    assert report.sops == 0
    e_mac = ENERGY_PRESETS_PJ["fp32-45nm"][1]
    assert report.totals()["per_denoising_step"]["energy_snn_uJ"] == pytest.approx(
        e_mac * report.snn_float_macs * 1e-6
    )


def test_presets_and_override():
    policy = _policy()
    report = measure_energy(policy, _obs_batches(1), preset="int8-45nm", e_mac_pj=1.0, progress=False)
    assert (report.e_ac_pj, report.e_mac_pj) == (0.03, 1.0)
    with pytest.raises(ValueError, match="unknown energy preset"):
        measure_energy(policy, _obs_batches(1), preset="7nm", progress=False)


def test_low_noise_steps_are_counted_at_their_own_snn_timesteps():
    """Every step at the low-noise T_S = 8 is priced as a T_S = 8 network with the same weights;
    dense MACs stay per SNN timestep; a chunk with both kinds of step lies between the two."""
    eight = _policy(snn_timesteps=8)
    low = _policy(low_noise_snn_timesteps=8, low_noise_below=100)
    weights = eight.state_dict()
    key = next(k for k in weights if k.endswith("decoder.timestep_weights"))
    weights[key.replace("timestep_weights", "low_noise_timestep_weights")] = weights.pop(key)
    missing, unexpected = low.load_state_dict(weights, strict=False)
    assert missing == [key] and not unexpected  # the T_S = 4 sum, which no step uses
    torch.manual_seed(0)
    want = measure_energy(eight, _obs_batches(1), progress=False)
    torch.manual_seed(0)
    got = measure_energy(low, _obs_batches(1), progress=False)
    assert got.sops == pytest.approx(want.sops)
    for g, w in zip(got.snn_layers, want.snn_layers, strict=True):
        assert (g.name, g.macs, g.firing_rate) == (
            w.name,
            pytest.approx(w.macs),
            pytest.approx(w.firing_rate),
        )
    four = measure_energy(_policy(), _obs_batches(1), progress=False)
    assert [r.macs for r in four.snn_layers] == pytest.approx([r.macs for r in got.snn_layers])
    mixed_policy = _policy(low_noise_snn_timesteps=8, low_noise_below=50)  # DDIM-3 over 100: t = 66, 33, 0
    mixed_policy.load_state_dict(low.state_dict())
    mixed = measure_energy(mixed_policy, _obs_batches(1), progress=False)
    assert four.sops < mixed.sops < got.sops
    assert len(mixed.snn_layers[1].firing_rate_per_timestep) == 4  # the calls at snn_timesteps


def test_figures_and_json(tmp_path):
    report = measure_energy(_policy(), _obs_batches(1), progress=False)
    paths = save_figures(report, tmp_path)
    assert [p.name for p in paths] == ["firing_rates.png", "thresholds.png", "energy.png", "whole_policy.png"]
    int8 = measure_energy(_policy(), _obs_batches(1), preset="int8-45nm", progress=False)
    assert list(int8.whole_policy()) == ["int8-45nm"]  # priced once, and drawn once
    assert save_figures(int8, tmp_path / "int8")[-1].stat().st_size > 5000
    assert all(p.stat().st_size > 5000 for p in paths)
    data = json.loads(json.dumps(report.to_dict()))
    for part in ("per_denoising_step", "per_action_chunk"):
        assert data["totals"][part] == pytest.approx(report.totals()[part])
    assert len(data["snn_layers"]) == len(report.snn_layers)


def test_image_encoder_share_is_resnet18s_macs():
    """An image policy's chunk adds one pass of LeRobot's ResNet-18 encoder per observation frame,
    the same float ANN for SDP and its twin: ~1.81 GMACs at 224 x 224 (torchvision's figure)."""
    from lerobot.configs.types import FeatureType, PolicyFeature

    features = {
        "observation.state": PolicyFeature(FeatureType.STATE, (2,)),
        "observation.image": PolicyFeature(FeatureType.VISUAL, (3, 224, 224)),
    }
    policy = _policy(input_features=features, crop_shape=None, num_inference_steps=2)
    batch = {
        "observation.state": torch.rand(1, 2, 2) * 2 - 1,
        "observation.image": torch.rand(1, 2, 3, 224, 224),
    }
    report = measure_energy(policy, [batch], progress=False)
    resnet18_without_fc = 1.814e9 - 512 * 1000
    per_frame = report.encoder_macs_per_chunk / policy.config.n_obs_steps
    assert per_frame == pytest.approx(resnet18_without_fc, rel=0.01)
    chunk = report.totals()["per_action_chunk"]
    e_enc = ENERGY_PRESETS_PJ["fp32-45nm"][1] * report.encoder_macs_per_chunk * 1e-6
    assert chunk["observation_encoder_uJ"] == pytest.approx(e_enc)
    assert chunk["energy_snn_uJ"] == pytest.approx(
        2 * report.totals()["per_denoising_step"]["energy_snn_uJ"] + e_enc + chunk["condition_snn_uJ"]
    )
    assert chunk["reduction_pct"] < report.totals()["per_denoising_step"]["reduction_pct"]
    # the whole policy at fp32 and int8: the parts add up to the chunk, each at its own pricing
    whole = report.whole_policy()
    assert list(whole) == ["fp32-45nm", "int8-45nm"]
    assert whole["fp32-45nm"]["SDP"]["total"] == pytest.approx(chunk["energy_snn_uJ"])
    assert whole["fp32-45nm"]["ANN"]["total"] == pytest.approx(chunk["energy_ann_uJ"])
    int8_ac, int8_mac = ENERGY_PRESETS_PJ["int8-45nm"]
    sdp8, ann8 = whole["int8-45nm"]["SDP"], whole["int8-45nm"]["ANN"]
    assert (
        sdp8["observation encoder"]
        == ann8["observation encoder"]
        == pytest.approx(int8_mac * report.encoder_macs_per_chunk * 1e-6)
    )
    step8 = (int8_ac * report.sops + int8_mac * report.snn_float_macs) * 1e-6
    assert sdp8["denoiser"] == pytest.approx(2 * step8)
    assert ann8["denoiser"] == pytest.approx(2 * int8_mac * report.ann_macs * 1e-6)
    assert sdp8["total"] == pytest.approx(sum(v for k, v in sdp8.items() if k != "total"))
    assert "observation encoder" in report.table() and "int8-45nm SDP" in report.table()
    assert report.to_dict()["whole_policy_per_chunk_uJ"] == whole


def test_the_condition_skip_is_counted_once_per_chunk():
    """Its observation columns (36 x 16 x 2 MACs) join the chunk's condition; its step columns are a table."""
    without = measure_energy(_policy(condition_skip=False), _obs_batches(), progress=False)
    policy = _policy(condition_skip=True)
    report = measure_energy(policy, _obs_batches(), progress=False)
    assert "decoder.condition_skip" not in {r.name for r in report.snn_layers}
    assert report.condition_macs_per_chunk - without.condition_macs_per_chunk == 36 * 16 * 2


def test_the_membrane_readouts_decoding_conv_is_priced_as_float_macs():
    """T_S x C0 x A x horizon = 4 x 32 x 2 x 16 MACs per step, where the spike readout accumulates."""
    spikes = measure_energy(_policy(), _obs_batches(), progress=False)
    membrane = measure_energy(_policy(readout="membrane"), _obs_batches(), progress=False)
    assert {r.name: r.kind for r in spikes.snn_layers}["decoder.conv"] == "spike"
    row = {r.name: r for r in membrane.snn_layers}["decoder.conv"]
    assert row.kind == "float" and row.sops == 0 and row.float_macs == 4 * 32 * 2 * 16
    assert membrane.snn_float_macs - spikes.snn_float_macs == 4 * 32 * 2 * 16
    assert "final_conv.lif" not in membrane.thresholds and "final_conv.lif" in spikes.thresholds


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(e_ac_pj=-1.0), r"`e_ac_pj` \(pJ per operation\) must be a finite number > 0, got -1.0"),
        (dict(e_mac_pj=0.0), r"`e_mac_pj` \(pJ per operation\) must be a finite number > 0, got 0.0"),
        (dict(e_mac_pj=float("nan")), r"`e_mac_pj`"),
    ],
)
def test_energy_inputs_are_checked(kwargs, match, capsys):
    from lerobot_sdp.energy.cli import main

    policy = _policy()
    with pytest.raises(ValueError, match=match):
        measure_energy(policy, _obs_batches(1), progress=False, **kwargs)
    with pytest.raises(ValueError, match="at least one batch"):
        measure_energy(policy, [], progress=False)
    # the CLI refuses before it loads anything: the checkpoint path need not exist
    for flag in ("--n-batches", "--batch-size", "--num-inference-steps", "--e-ac-pj"):
        with pytest.raises(SystemExit) as exit_info:
            main(["--policy.path=nowhere", "--dataset.repo_id=local/none", flag, "0"])
        assert exit_info.value.code == 2
        assert f"{flag} " in capsys.readouterr().err
