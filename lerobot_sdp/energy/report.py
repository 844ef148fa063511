"""The energy model of the paper's Eq. 12-13 and the report of one measurement.

    E_SNN = E_AC x SOPs + E_MAC x float MACs,    E_ANN = E_MAC x AOPs,

where AOPs are the MACs of LeRobot's ``DiffusionConditionalUnet1d`` at the same dims, counted
by the same hooks (:mod:`lerobot_sdp.energy.counting`). The float MACs per step, which the
paper leaves out, are the encoding conv's. Per-operation energies are in picojoules, 45 nm
(Horowitz, ISSCC 2014): fp32 E_AC = 0.9 pJ (32-bit float add), E_MAC = 4.6 pJ (mult + add).
The paper prints them as "uJ"; they are picojoules per operation. The model counts arithmetic only, not memory traffic.

Counts are per sample and per denoising step; a chunk is ``num_inference_steps`` steps, plus
one pass of the condition's observation columns (the FiLM linears and the condition skip; the
ANN's FiLM encoders priced the same way), plus, for image policies, one pass of the observation
encoder (reported as its own share): LeRobot's float ResNet for both, or for SDP with
``vision_backbone="spiking_resnet18"`` its spikes counted as the U-Net's are, against the dense
MACs of the same convs for the ANN.
A hybrid policy's float refiner (``refiner_path``) takes the last ``refiner_steps`` steps of
SDP's chunk: those steps are charged its MACs (every layer of its U-Net, its FiLM maps included)
instead of SDP's operations.
"""

import math
from dataclasses import asdict, dataclass, field

import torch

from lerobot_sdp.energy.counting import LayerCount, OperationCounter, count_ann_twin, spike_input_layers
from lerobot_sdp.spiking_resnet import SpikingResNet18

# (E_AC, E_MAC) in picojoules per operation, 45 nm (Horowitz, ISSCC 2014).
ENERGY_PRESETS_PJ = {
    "fp32-45nm": (0.9, 4.6),  # 32-bit float: add 0.9, mult 3.7
    "fp16-45nm": (0.4, 1.5),  # 16-bit float: add 0.4, mult 1.1
    "int8-45nm": (0.03, 0.23),  # 8-bit int: add 0.03, mult 0.2
}


@dataclass
class EnergyReport:
    """Operation counts and energy of the SDP denoiser against its ANN twin."""

    preset: str
    e_ac_pj: float
    e_mac_pj: float
    snn_timesteps: int
    num_inference_steps: int
    n_samples: int
    snn_layers: list[LayerCount]
    ann_layers: list[LayerCount]
    encoder_macs_per_chunk: float = 0.0  # dense: the float encoder's MACs, the ANN's
    encoder_sops_per_chunk: float = 0.0  # a spiking encoder's accumulates
    encoder_float_macs_per_chunk: float | None = None  # a spiking encoder's float MACs (None: all dense)
    condition_macs_per_chunk: float = 0.0  # SDP's observation terms of the condition maps
    ann_condition_macs_per_chunk: float = 0.0  # the same for the ANN twin
    thresholds: dict[str, list[float]] = field(default_factory=dict)
    refiner_steps: int = 0  # of the num_inference_steps, taken by a float refiner
    refiner_macs_per_chunk: float = 0.0

    @property
    def sops(self) -> float:
        return sum(r.sops for r in self.snn_layers)

    @property
    def snn_float_macs(self) -> float:
        return sum(r.float_macs for r in self.snn_layers)

    @property
    def ann_macs(self) -> float:
        return sum(r.macs for r in self.ann_layers)

    def chunk_parts(self, e_ac_pj: float | None = None, e_mac_pj: float | None = None) -> dict:
        """Where a chunk's energy goes (uJ), for SDP (``"SDP"``) and the ANN twin (``"ANN"``):
        observation encoder, denoiser steps, refiner steps and condition, priced at (E_AC, E_MAC)
        in pJ (default: the report's own)."""
        ac = self.e_ac_pj if e_ac_pj is None else e_ac_pj
        mac = self.e_mac_pj if e_mac_pj is None else e_mac_pj
        snn_step = (ac * self.sops + mac * self.snn_float_macs) * 1e-6
        encoder = mac * self.encoder_macs_per_chunk * 1e-6
        float_macs = self.encoder_float_macs_per_chunk
        float_macs = self.encoder_macs_per_chunk if float_macs is None else float_macs
        steps = self.num_inference_steps
        return {
            "SDP": {
                "observation encoder": (ac * self.encoder_sops_per_chunk + mac * float_macs) * 1e-6,
                "denoiser": (steps - self.refiner_steps) * snn_step,
                "refiner": mac * self.refiner_macs_per_chunk * 1e-6,
                "condition": mac * self.condition_macs_per_chunk * 1e-6,
            },
            "ANN": {
                "observation encoder": encoder,
                "denoiser": steps * mac * self.ann_macs * 1e-6,
                "refiner": 0.0,
                "condition": mac * self.ann_condition_macs_per_chunk * 1e-6,
            },
        }

    def whole_policy(self) -> dict[str, dict]:
        """:meth:`chunk_parts` at the report's pricing and at int8 45 nm, each with its total."""
        pricings = {self.preset: (self.e_ac_pj, self.e_mac_pj), "int8-45nm": ENERGY_PRESETS_PJ["int8-45nm"]}
        out = {}
        for preset, (ac, mac) in pricings.items():
            parts = self.chunk_parts(ac, mac)
            out[preset] = {policy: {**p, "total": sum(p.values())} for policy, p in parts.items()}
        return out

    def totals(self) -> dict:
        e_snn = (self.e_ac_pj * self.sops + self.e_mac_pj * self.snn_float_macs) * 1e-6  # uJ
        e_ann = self.e_mac_pj * self.ann_macs * 1e-6
        parts = self.chunk_parts()
        e_enc = parts["SDP"]["observation encoder"]
        e_cond_snn, e_cond_ann = parts["SDP"]["condition"], parts["ANN"]["condition"]
        e_refiner = parts["SDP"]["refiner"]
        steps = self.num_inference_steps
        chunk_snn, chunk_ann = sum(parts["SDP"].values()), sum(parts["ANN"].values())
        spike_rows = [r for r in self.snn_layers if r.kind == "spike"]
        dense_spike_macs = sum(r.macs for r in spike_rows)
        return {
            "per_denoising_step": {
                "sops": self.sops,
                "snn_float_macs": self.snn_float_macs,
                "ann_macs": self.ann_macs,
                "energy_snn_uJ": e_snn,
                "energy_ann_uJ": e_ann,
                "reduction_pct": 100.0 * (1 - e_snn / e_ann),
            },
            "per_action_chunk": {
                "num_inference_steps": steps,
                "refiner_steps": self.refiner_steps,
                "energy_snn_uJ": chunk_snn,
                "refiner_uJ": e_refiner,
                "energy_ann_uJ": chunk_ann,
                "observation_encoder_uJ": e_enc,
                "observation_encoder_share_of_snn_pct": 100.0 * e_enc / chunk_snn,
                "condition_snn_uJ": e_cond_snn,
                "condition_ann_uJ": e_cond_ann,
                "reduction_pct": 100.0 * (1 - chunk_snn / chunk_ann),
            },
            # MAC-weighted mean input firing rate over the spike-input layers
            "mean_firing_rate": (
                sum(r.firing_rate * r.macs for r in spike_rows) / dense_spike_macs if spike_rows else 0.0
            ),
        }

    def to_dict(self) -> dict:
        return {
            "preset": self.preset,
            "e_ac_pJ": self.e_ac_pj,
            "e_mac_pJ": self.e_mac_pj,
            "snn_timesteps": self.snn_timesteps,
            "n_samples": self.n_samples,
            "totals": self.totals(),
            "whole_policy_per_chunk_uJ": self.whole_policy(),
            "snn_layers": [
                {k: v for k, v in asdict(r).items() if not k.startswith("_")} for r in self.snn_layers
            ],
            "ann_layers": [
                {k: v for k, v in asdict(r).items() if not k.startswith("_")} for r in self.ann_layers
            ],
            "thresholds": self.thresholds,
        }

    def table(self) -> str:
        lines = [f"{'layer':<46} {'input':<6} {'MACs/pass':>12} {'psi':>7} {'SOPs':>12} {'float MACs':>12}"]
        for r in self.snn_layers:
            rate = f"{r.firing_rate:7.3f}" if r.firing_rate is not None else f"{'-':>7}"
            lines.append(
                f"{r.name:<46} {r.kind:<6} {r.macs:12.4g} {rate} {r.sops:12.4g} {r.float_macs:12.4g}"
            )
        t = self.totals()
        step, chunk = t["per_denoising_step"], t["per_action_chunk"]
        lines += [
            "",
            f"per denoising step: SOPs {step['sops']:.4g}, SNN float MACs {step['snn_float_macs']:.4g}, "
            f"ANN MACs {step['ann_macs']:.4g}",
            f"energy ({self.preset}: E_AC={self.e_ac_pj} pJ, E_MAC={self.e_mac_pj} pJ): "
            f"SNN {step['energy_snn_uJ']:.4g} uJ vs ANN {step['energy_ann_uJ']:.4g} uJ per step, "
            f"reduction {step['reduction_pct']:.1f}%",
            f"per action chunk ({chunk['num_inference_steps']} steps): SNN {chunk['energy_snn_uJ']:.4g} uJ vs "
            f"ANN {chunk['energy_ann_uJ']:.4g} uJ, reduction {chunk['reduction_pct']:.1f}% "
            f"(observation encoder {chunk['observation_encoder_share_of_snn_pct']:.1f}% of SNN chunk; "
            f"condition once per chunk: SNN {chunk['condition_snn_uJ']:.3g} uJ, ANN {chunk['condition_ann_uJ']:.3g} uJ)",
            f"MAC-weighted mean input firing rate {t['mean_firing_rate']:.3f} over {self.n_samples} samples",
        ]
        if self.refiner_steps:
            lines.insert(
                -1,
                f"hybrid: the float refiner takes the last {self.refiner_steps} of the {chunk['num_inference_steps']} "
                f"steps, {chunk['refiner_uJ']:.4g} uJ of the SNN chunk ({self.refiner_macs_per_chunk:.4g} MACs)",
            )
        whole = self.whole_policy()
        lines += ["", "whole policy per action chunk, uJ (arithmetic only, no memory traffic):"]
        lines.append(f"{'':<22}" + "".join(f"{f'{preset} SDP':>20}{'ANN':>10}" for preset in whole))
        for part in ("observation encoder", "denoiser", "refiner", "condition", "total"):
            cells = "".join(f"{w['SDP'][part]:20.4g}{w['ANN'][part]:10.4g}" for w in whole.values())
            lines.append(f"  {part:<20}{cells}")
        return "\n".join(lines)


def resolve_energy(preset: str, e_ac_pj: float | None, e_mac_pj: float | None) -> tuple[float, float]:
    """(E_AC, E_MAC) in pJ: the preset's, each overridden where given; both must be finite and > 0."""
    if preset not in ENERGY_PRESETS_PJ:
        raise ValueError(f"unknown energy preset {preset!r}; choose from {sorted(ENERGY_PRESETS_PJ)}")
    ac, mac = ENERGY_PRESETS_PJ[preset]
    ac, mac = (ac if e_ac_pj is None else e_ac_pj), (mac if e_mac_pj is None else e_mac_pj)
    for name, value in (("e_ac_pj", ac), ("e_mac_pj", mac)):
        if not math.isfinite(value) or value <= 0:
            raise ValueError(f"`{name}` (pJ per operation) must be a finite number > 0, got {value}.")
    return ac, mac


@torch.no_grad()
def measure_energy(
    policy,
    batches,
    preset: str = "fp32-45nm",
    e_ac_pj: float | None = None,
    e_mac_pj: float | None = None,
    progress: bool = True,
) -> EnergyReport:
    """Generate action chunks for ``batches`` (normalized, as the preprocessor gives them) and count.

    Args:
        policy: a :class:`~lerobot_sdp.modeling_sdp.SpikingDiffusionPolicy`.
        batches: iterable of batches with ``observation.*`` of shape (B, n_obs_steps, ...).
        preset: a key of :data:`ENERGY_PRESETS_PJ`; ``e_ac_pj`` / ``e_mac_pj`` override it.
    """
    from tqdm import tqdm

    e_ac, e_mac = resolve_energy(preset, e_ac_pj, e_mac_pj)
    policy.eval()
    unet = policy.spiking_unet
    config = policy.config
    # the condition's timestep table is built once per set of weights, not per chunk: not counted
    unet.condition(torch.zeros(1, dtype=torch.long, device=next(unet.parameters()).device), None)
    counter = OperationCounter(
        unet, snn_timesteps=config.snn_timesteps, spike_layers=spike_input_layers(unet)
    )
    encoder = getattr(policy.diffusion, "rgb_encoder", None)
    encoder_counter = None
    if encoder is not None:
        spiking = {
            f"{name}.{conv}" if name else conv
            for name, m in encoder.named_modules()
            if isinstance(m, SpikingResNet18)
            for conv in m.spike_input_convs()
        }
        encoder_counter = OperationCounter(encoder, snn_timesteps=config.snn_timesteps, spike_layers=spiking)
    refined = policy.refined_timesteps()
    refiner_counter = OperationCounter(policy.refiner, spike_layers=set()) if refined else None
    batches = list(batches)
    if not batches:
        raise ValueError("measure_energy needs at least one batch of observations; got none.")
    steps = policy.diffusion.num_inference_steps
    bar = tqdm(total=len(batches) * steps, unit="step", desc="Measuring firing rates", disable=not progress)

    def track(module, args):  # args: the U-Net's (x, timestep, global_cond); a chunk's steps run one T_S each
        counter.batch_size = args[0].shape[0]
        low_noise = bool(unet.low_noise(torch.as_tensor(args[1]).reshape(-1)[:1]).item())
        counter.snn_timesteps = config.low_noise_snn_timesteps if low_noise else config.snn_timesteps
        bar.update(1)

    def step(module, args):  # a pre-hook's return value would replace the call's arguments
        bar.update(1)

    handles = [unet.register_forward_pre_hook(track)]
    if refined:
        handles.append(policy.refiner.register_forward_pre_hook(step))
    n_samples = 0
    try:
        for batch in batches:
            policy.reset()
            policy.predict_action_chunk(batch)
            n_samples += next(v for k, v in batch.items() if k.startswith("observation.")).shape[0]
    finally:
        for handle in handles:
            handle.remove()
        counter.remove()
        bar.close()
    # batch_size stays 1 in these counters, so their rows hold sums over every call and sample
    encoder_macs = encoder_sops = encoder_float_macs = refiner_macs = 0.0
    if encoder_counter is not None:  # spike rows hold dense MACs per SNN timestep: the ANN's
        encoder_counter.remove()
        rows = encoder_counter.rows.values()
        encoder_macs = sum(r.macs for r in rows) / n_samples
        encoder_sops = sum(r.sops for r in rows) / n_samples
        encoder_float_macs = sum(r.float_macs for r in rows) / n_samples
    if refiner_counter is not None:
        refiner_counter.remove()
        refiner_macs = sum(r.macs for r in refiner_counter.rows.values()) / n_samples
    ann_layers, ann_condition_macs = count_ann_twin(config, unet.global_cond_dim)
    return EnergyReport(
        preset=preset if (e_ac_pj, e_mac_pj) == (None, None) else f"{preset} (overridden)",
        e_ac_pj=e_ac,
        e_mac_pj=e_mac,
        snn_timesteps=config.snn_timesteps,
        num_inference_steps=steps,
        n_samples=n_samples,
        snn_layers=counter.results(),
        ann_layers=ann_layers,
        encoder_macs_per_chunk=encoder_macs,
        encoder_sops_per_chunk=encoder_sops,
        encoder_float_macs_per_chunk=encoder_float_macs,
        condition_macs_per_chunk=float(unet.observation_condition_macs()),
        ann_condition_macs_per_chunk=ann_condition_macs,
        thresholds={name: lif.threshold.detach().cpu().tolist() for name, lif in unet.lif_nodes()},
        refiner_steps=len(refined),
        refiner_macs_per_chunk=refiner_macs,
    )
