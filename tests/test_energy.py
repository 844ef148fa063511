"""Energy accounting (Eq. 12-14): hand-computed counts, firing-rate bounds, silent networks."""

import json

import pytest
import torch
from lerobot.policies.diffusion.modeling_diffusion import DiffusionConditionalUnet1d
from torch import nn

from lerobot_sdp import SpikingDiffusionPolicy
from lerobot_sdp.energy import ENERGY_PRESETS_PJ, OperationCounter, count_ann_twin, measure_energy, save_figures
from lerobot_sdp.neuron import LIFNode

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
    # SOPs = sum_t psi_t * MACs = T_S * psi * MACs (Eq. 14) = 4 * 0.4375 * 72 = 126
    assert rows["conv"].sops == pytest.approx(126.0) and rows["conv"].float_macs == 0
    assert rows["fc"].kind == "float" and rows["fc"].float_macs == 20 and rows["fc"].sops == 0


def test_counts_are_per_sample():
    toy = ToySNN()
    counter = OperationCounter(toy, snn_timesteps=4)
    counter.batch_size = 3
    currents = torch.ones(4, 3, 2, 4)
    toy(currents, torch.randn(3, 4))
    rows = {r.name: r for r in counter.results()}
    assert rows["conv"].macs == 72 and rows["conv"].sops == pytest.approx(4 * 72)
    assert rows["fc"].float_macs == 20


def test_ann_twin_macs_are_counted_from_lerobot_unet():
    cfg = small_config()
    rows = {r.name: r for r in count_ann_twin(cfg, global_cond_dim=36)}
    assert all(r.kind == "float" and r.sops == 0 for r in rows.values())
    # final 1x1 conv: action_dim * horizon * C0 = 2 * 16 * 32
    assert rows["final_conv.1"].macs == 2 * 16 * 32
    ann = DiffusionConditionalUnet1d(cfg, global_cond_dim=36)
    n_counted = sum(isinstance(m, (nn.Conv1d, nn.ConvTranspose1d, nn.Linear)) for m in ann.modules())
    assert len(rows) == n_counted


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
    assert "encoder.conv" in float_rows and any("cond_encoder" in n for n in float_rows)
    e_ac, e_mac = ENERGY_PRESETS_PJ["fp32-45nm"]
    step = report.totals()["per_denoising_step"]
    assert step["energy_snn_uJ"] == pytest.approx((e_ac * report.sops + e_mac * report.snn_float_macs) * 1e-6)
    assert step["energy_ann_uJ"] == pytest.approx(e_mac * report.ann_macs * 1e-6)
    chunk = report.totals()["per_action_chunk"]
    assert chunk["energy_snn_uJ"] == pytest.approx(3 * step["energy_snn_uJ"])  # num_inference_steps=3
    assert report.n_samples == 6
    assert set(report.thresholds) == {n for n, _ in policy.spiking_unet.lif_nodes()}


def test_silent_network_has_no_sops_downstream():
    policy = _policy(threshold_mode="fixed", threshold_init=1e9)
    report = measure_energy(policy, _obs_batches(1), progress=False)
    spike_rows = [r for r in report.snn_layers if r.kind == "spike"]
    assert spike_rows and all(r.sops == 0 and r.firing_rate == 0 for r in spike_rows)
    assert report.sops == 0
    e_mac = ENERGY_PRESETS_PJ["fp32-45nm"][1]
    assert report.totals()["per_denoising_step"]["energy_snn_uJ"] == pytest.approx(e_mac * report.snn_float_macs * 1e-6)


def test_presets_and_override():
    policy = _policy()
    report = measure_energy(policy, _obs_batches(1), preset="int8-45nm", e_mac_pj=1.0, progress=False)
    assert (report.e_ac_pj, report.e_mac_pj) == (0.03, 1.0)
    with pytest.raises(ValueError, match="unknown energy preset"):
        measure_energy(policy, _obs_batches(1), preset="7nm", progress=False)


def test_figures_and_json(tmp_path):
    report = measure_energy(_policy(), _obs_batches(1), progress=False)
    paths = save_figures(report, tmp_path)
    assert [p.name for p in paths] == ["firing_rates.png", "thresholds.png", "energy.png"]
    assert all(p.stat().st_size > 5000 for p in paths)
    data = json.loads(json.dumps(report.to_dict()))
    assert data["totals"]["per_denoising_step"]["reduction_pct"] < 100
    assert len(data["snn_layers"]) == len(report.snn_layers)
