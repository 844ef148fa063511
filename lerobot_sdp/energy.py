"""Energy accounting for SDP from measured firing rates (the paper's Eq. 12-14, Fig. 9).

For every ``Conv1d``, ``ConvTranspose1d`` and ``Linear`` of the spiking U-Net, forward hooks
record the dense multiply-accumulate count of one pass (MACs) and the input:

* input is binary spikes (every conv after the encoding block): the layer does an
  accumulate only where a spike meets a weight. SOPs are counted exactly, spike by spike:
  each spike meets C_out / groups weights per kernel tap that lands inside the output.
  Eq. 14's SOPs = T_S x psi x MACs, with psi the measured firing rate of that input
  (reported per SNN timestep too), is the same count except at the borders, where it
  charges zero padding at the rate psi; on Push-T's 16-step horizon, 4 steps deep in the
  U-Net, that is up to 30% of a kernel-5 layer's taps;
* input is float (the encoding conv, the diffusion-step MLP, the FiLM linears): MACs.

Then (Eq. 12-13, extended with the float MACs the paper leaves out)

    E_SNN = E_AC x SOPs + E_MAC x float MACs,    E_ANN = E_MAC x AOPs,

where AOPs are the MACs of LeRobot's ``DiffusionConditionalUnet1d`` at the same dims, counted
by the same hooks. Elementwise work (GroupNorm, FiLM, Mish, the LIF update) is not counted,
as in the paper. Per-operation energies are in picojoules: Horowitz (ISSCC 2014) 45 nm
figures, E_AC = 0.9 pJ (32-bit float add) and E_MAC = 4.6 pJ (32-bit float mult + add). The
paper prints them as "uJ"; the constants are per operation and picojoules.

Counts are per sample and per denoising step; a chunk is ``num_inference_steps`` steps plus,
for image policies, one pass of the observation encoder (the same float ANN for SDP and the
ANN baseline, so it is reported as its own share).

    lerobot-sdp-energy --policy.path=outputs/train/sdp/checkpoints/last/pretrained_model \\
        --dataset.repo_id=local/pusht_keypoints --dataset.root=~/data/pusht_keypoints --n-batches 2
"""

import argparse
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from torch import Tensor, nn

# (E_AC, E_MAC) in picojoules per operation, 45 nm (Horowitz, ISSCC 2014).
ENERGY_PRESETS_PJ = {
    "fp32-45nm": (0.9, 4.6),  # 32-bit float: add 0.9, mult 3.7
    "fp16-45nm": (0.4, 1.5),  # 16-bit float: add 0.4, mult 1.1
    "int8-45nm": (0.03, 0.23),  # 8-bit int: add 0.03, mult 0.2
}
COUNTED_LAYERS = (nn.Conv1d, nn.ConvTranspose1d, nn.Conv2d, nn.Linear)


def dense_macs(module: nn.Module, inp: Tensor, out: Tensor) -> int:
    """Multiply-accumulates of one dense forward of ``module`` over the whole (batched) input."""
    if isinstance(module, nn.Linear):
        return out.numel() * module.in_features
    if isinstance(module, nn.ConvTranspose1d):  # every input element scatters into C_out / groups x K outputs
        return inp.numel() * (module.out_channels // module.groups) * module.kernel_size[0]
    if isinstance(module, (nn.Conv1d, nn.Conv2d)):
        k = 1
        for s in module.kernel_size:
            k *= s
        return out.numel() * (module.in_channels // module.groups) * k
    raise TypeError(f"not a counted layer: {type(module).__name__}")


def spike_accumulates(module: nn.Module, spikes: Tensor) -> float:
    """Accumulates a conv really does on binary input: per spike, C_out / groups weights for
    every kernel tap that lands inside the output (zero padding carries no spike)."""
    if not isinstance(module, (nn.Conv1d, nn.ConvTranspose1d)):
        raise TypeError(f"spike accumulates are counted for Conv1d / ConvTranspose1d, not {type(module).__name__}")
    g = module.groups
    per_group = spikes.reshape(spikes.shape[0], g, -1, spikes.shape[-1]).sum(2)  # spikes per (group, position)
    ones = torch.ones(g, 1, module.kernel_size[0], dtype=per_group.dtype, device=per_group.device)
    if isinstance(module, nn.Conv1d):  # taps[o] = spikes in output o's receptive field
        taps = nn.functional.conv1d(per_group, ones, None, module.stride, module.padding, module.dilation, g)
    else:  # each input spike scatters to K outputs, minus those the padding crops
        taps = nn.functional.conv_transpose1d(
            per_group, ones, None, module.stride, module.padding, module.output_padding, g, module.dilation
        )
    return float(taps.sum()) * (module.out_channels // g)


def is_spike_tensor(x: Tensor) -> bool:
    return bool(((x == 0) | (x == 1)).all())


@dataclass
class LayerCount:
    """Counts of one layer, per sample and per denoising step (means over the measured calls)."""

    name: str
    kind: str  # "spike" or "float"
    macs: float  # dense MACs of one pass over one sample (one SNN timestep for spike layers)
    sops: float = 0.0  # spike-driven accumulates (Eq. 14, counted spike by spike)
    float_macs: float = 0.0  # MACs that stay multiply-accumulates
    firing_rate: float | None = None  # mean input firing rate psi
    firing_rate_per_timestep: list[float] | None = None
    _calls: int = field(default=0, repr=False)


class OperationCounter:
    """Forward hooks on every counted layer of ``module``; accumulates per-sample counts.

    Set ``batch_size`` to the number of samples B of the coming call before each forward.

    Args:
        module: the network to count (e.g. ``policy.diffusion.unet``).
        snn_timesteps: T_S, the leading fold of spike inputs (T_S x B rows).
        spike_layers: names of the layers whose input is spikes (checked to be binary at run
            time); an empty set counts every layer as float (the ANN twin). ``None`` detects
            spikes by value, for toy networks only: a float input can be all 0/1 by chance
            (the sinusoidal step embedding at t = 0 is).
    """

    def __init__(self, module: nn.Module, snn_timesteps: int = 1, spike_layers: set[str] | None = None):
        self.snn_timesteps = snn_timesteps
        self.spike_layers = spike_layers
        self.batch_size = 1
        self.rows: dict[str, LayerCount] = {}
        self._rate_sums: dict[str, Tensor] = {}
        self._handles = []
        for name, layer in module.named_modules():
            if isinstance(layer, COUNTED_LAYERS):
                self._handles.append(layer.register_forward_hook(self._hook(name)))

    def _hook(self, name):
        def hook(layer, args, out):
            x = args[0]
            macs_call = dense_macs(layer, x, out)
            if self.spike_layers is None:
                spike = is_spike_tensor(x)
            else:
                spike = name in self.spike_layers
                if spike and not is_spike_tensor(x):
                    raise RuntimeError(f"layer {name} should receive spikes but got non-binary input")
            row = self.rows.get(name)
            if row is None:
                row = self.rows[name] = LayerCount(name, "spike" if spike else "float", 0.0)
            elif (row.kind == "spike") != spike:
                raise RuntimeError(f"layer {name} got both spike and float inputs")
            if spike:
                t = self.snn_timesteps
                rates = x.detach().reshape(t, -1).float().mean(dim=1)  # psi per SNN timestep
                row.macs += macs_call / (t * self.batch_size)
                row.sops += spike_accumulates(layer, x.detach()) / self.batch_size
                self._rate_sums[name] = self._rate_sums.get(name, 0) + rates
            else:
                row.macs += macs_call / self.batch_size
                row.float_macs += macs_call / self.batch_size
            row._calls += 1

        return hook

    def remove(self):
        for h in self._handles:
            h.remove()

    def results(self) -> list[LayerCount]:
        """Rows averaged over the calls made (one call per layer per denoising step)."""
        out = []
        for name, row in self.rows.items():
            n = row._calls
            rates = self._rate_sums.get(name)
            out.append(
                LayerCount(
                    name=name,
                    kind=row.kind,
                    macs=row.macs / n,
                    sops=row.sops / n,
                    float_macs=row.float_macs / n,
                    firing_rate=None if rates is None else float(rates.mean() / n),
                    firing_rate_per_timestep=None if rates is None else (rates / n).tolist(),
                )
            )
        return out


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
    encoder_macs_per_chunk: float = 0.0
    thresholds: dict[str, list[float]] = field(default_factory=dict)

    @property
    def sops(self) -> float:
        return sum(r.sops for r in self.snn_layers)

    @property
    def snn_float_macs(self) -> float:
        return sum(r.float_macs for r in self.snn_layers)

    @property
    def ann_macs(self) -> float:
        return sum(r.macs for r in self.ann_layers)

    def totals(self) -> dict:
        e_snn = (self.e_ac_pj * self.sops + self.e_mac_pj * self.snn_float_macs) * 1e-6  # uJ
        e_ann = self.e_mac_pj * self.ann_macs * 1e-6
        e_enc = self.e_mac_pj * self.encoder_macs_per_chunk * 1e-6
        steps = self.num_inference_steps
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
                "energy_snn_uJ": steps * e_snn + e_enc,
                "energy_ann_uJ": steps * e_ann + e_enc,
                "observation_encoder_uJ": e_enc,
                "observation_encoder_share_of_snn_pct": 100.0 * e_enc / (steps * e_snn + e_enc),
                "reduction_pct": 100.0 * (1 - (steps * e_snn + e_enc) / (steps * e_ann + e_enc)),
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
            "snn_layers": [{k: v for k, v in asdict(r).items() if not k.startswith("_")} for r in self.snn_layers],
            "ann_layers": [{k: v for k, v in asdict(r).items() if not k.startswith("_")} for r in self.ann_layers],
            "thresholds": self.thresholds,
        }

    def table(self) -> str:
        lines = [f"{'layer':<46} {'input':<6} {'MACs/pass':>12} {'psi':>7} {'SOPs':>12} {'float MACs':>12}"]
        for r in self.snn_layers:
            rate = f"{r.firing_rate:7.3f}" if r.firing_rate is not None else f"{'-':>7}"
            lines.append(f"{r.name:<46} {r.kind:<6} {r.macs:12.4g} {rate} {r.sops:12.4g} {r.float_macs:12.4g}")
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
            f"(observation encoder {chunk['observation_encoder_share_of_snn_pct']:.1f}% of SNN chunk)",
            f"MAC-weighted mean input firing rate {t['mean_firing_rate']:.3f} over {self.n_samples} samples",
        ]
        return "\n".join(lines)


def count_ann_twin(config, global_cond_dim: int) -> list[LayerCount]:
    """MACs of LeRobot's ``DiffusionConditionalUnet1d`` at the same dims, one sample, one step."""
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionConditionalUnet1d

    ann = DiffusionConditionalUnet1d(config, global_cond_dim=global_cond_dim)
    counter = OperationCounter(ann, spike_layers=set())
    with torch.no_grad():
        ann(torch.randn(1, config.horizon, config.action_feature.shape[0]), torch.zeros(1, dtype=torch.long),
            torch.zeros(1, global_cond_dim))
    counter.remove()
    return counter.results()


def spike_input_layers(unet) -> set[str]:
    """Every conv of the spiking U-Net but the encoding conv takes spikes; every Linear takes floats."""
    return {
        name
        for name, m in unet.named_modules()
        if isinstance(m, (nn.Conv1d, nn.ConvTranspose1d)) and m is not unet.encoder.conv
    }


def resolve_energy(preset: str, e_ac_pj: float | None, e_mac_pj: float | None) -> tuple[float, float]:
    if preset not in ENERGY_PRESETS_PJ:
        raise ValueError(f"unknown energy preset {preset!r}; choose from {sorted(ENERGY_PRESETS_PJ)}")
    ac, mac = ENERGY_PRESETS_PJ[preset]
    return (ac if e_ac_pj is None else e_ac_pj), (mac if e_mac_pj is None else e_mac_pj)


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
    counter = OperationCounter(unet, snn_timesteps=config.snn_timesteps, spike_layers=spike_input_layers(unet))
    encoder = getattr(policy.diffusion, "rgb_encoder", None)
    encoder_counter = OperationCounter(encoder, spike_layers=set()) if encoder is not None else None
    batches = list(batches)
    steps = policy.diffusion.num_inference_steps
    bar = tqdm(total=len(batches) * steps, unit="step", desc="Measuring firing rates", disable=not progress)

    def track(module, args):
        counter.batch_size = args[0].shape[0]
        bar.update(1)

    handle = unet.register_forward_pre_hook(track)
    n_samples = 0
    try:
        for batch in batches:
            policy.reset()
            policy.predict_action_chunk(batch)
            n_samples += next(v for k, v in batch.items() if k.startswith("observation.")).shape[0]
    finally:
        handle.remove()
        counter.remove()
        bar.close()
    encoder_macs = 0.0
    if encoder_counter is not None:  # batch_size stays 1, so rows hold whole-call sums
        encoder_counter.remove()
        encoder_macs = sum(r.macs for r in encoder_counter.rows.values()) / n_samples
    return EnergyReport(
        preset=preset if (e_ac_pj, e_mac_pj) == (None, None) else f"{preset} (overridden)",
        e_ac_pj=e_ac,
        e_mac_pj=e_mac,
        snn_timesteps=config.snn_timesteps,
        num_inference_steps=steps,
        n_samples=n_samples,
        snn_layers=counter.results(),
        ann_layers=count_ann_twin(config, unet.global_cond_dim),
        encoder_macs_per_chunk=encoder_macs,
        thresholds={name: lif.threshold.detach().cpu().tolist() for name, lif in unet.lif_nodes()},
    )


def _short(name: str) -> str:
    return name.replace("down_modules", "down").replace("up_modules", "up").replace("mid_modules", "mid")


def save_figures(report: EnergyReport, out_dir: Path) -> list[Path]:
    """Firing rate per layer, threshold distribution per layer (Fig. 5-6), ANN vs SNN (Fig. 9)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    spike_rows = [r for r in report.snn_layers if r.kind == "spike"]

    fig, ax = plt.subplots(figsize=(12, 4.5))
    width = 0.8 / report.snn_timesteps
    for t in range(report.snn_timesteps):
        ax.bar([i + t * width for i in range(len(spike_rows))], [r.firing_rate_per_timestep[t] for r in spike_rows],
               width=width, label=f"t = {t + 1}")
    ax.set_xticks([i + 0.4 - width / 2 for i in range(len(spike_rows))])
    ax.set_xticklabels([_short(r.name) for r in spike_rows], rotation=75, fontsize=7)
    ax.set_ylabel("input firing rate psi")
    ax.set_title("Firing rate of the spikes entering each layer, per SNN timestep")
    ax.legend(fontsize=8)
    fig.tight_layout()
    paths.append(out_dir / "firing_rates.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(12, 4.5))
    names = list(report.thresholds)
    ax.boxplot([report.thresholds[n] for n in names], showfliers=True)
    ax.set_xticks(range(1, len(names) + 1))
    ax.set_xticklabels([_short(n) for n in names], rotation=75, fontsize=7)
    ax.set_ylabel("membrane threshold theta_c")
    ax.set_title("Per-channel LIF thresholds of each layer (LCMT)")
    fig.tight_layout()
    paths.append(out_dir / "thresholds.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)

    step = report.totals()["per_denoising_step"]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(9, 4))
    ax1.bar(["ANN MACs", "SNN SOPs", "SNN float MACs"], [step["ann_macs"], step["sops"], step["snn_float_macs"]],
            color=["tab:gray", "tab:orange", "tab:blue"])
    ax1.set_ylabel("operations per denoising step")
    ax1.set_title("(a) Number of operations")
    ax2.bar(["ANN", "SNN"], [step["energy_ann_uJ"], step["energy_snn_uJ"]], color=["tab:gray", "tab:orange"])
    ax2.set_ylabel("energy per denoising step (uJ)")
    ax2.set_title(f"(b) Energy, {report.preset}: -{step['reduction_pct']:.1f}%")
    fig.tight_layout()
    paths.append(out_dir / "energy.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)
    return paths


def load_batches(policy, preprocessor, repo_id: str, root: str | None, n_batches: int, batch_size: int, seed: int = 0):
    """``n_batches`` of normalized dataset observations, in LeRobot's layout for the policy."""
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata(repo_id, root=root)
    delta = resolve_delta_timestamps(policy.config, meta)
    dataset = LeRobotDataset(repo_id, root=root, delta_timestamps=delta)
    loader = torch.utils.data.DataLoader(
        dataset, batch_size=batch_size, shuffle=True, generator=torch.Generator().manual_seed(seed)
    )
    batches = []
    for batch in loader:
        batch = preprocessor(batch)
        batches.append({k: v for k, v in batch.items() if k.startswith("observation.") and isinstance(v, Tensor)})
        if len(batches) == n_batches:
            break
    return batches


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="lerobot-sdp-energy", description=__doc__.split("\n\n")[0])
    parser.add_argument("--policy.path", dest="policy_path", required=True, help="SDP checkpoint dir or Hub repo id")
    parser.add_argument("--dataset.repo_id", dest="repo_id", required=True)
    parser.add_argument("--dataset.root", dest="root", default=None)
    parser.add_argument("--n-batches", type=int, default=2)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--num-inference-steps", type=int, default=None,
                        help="denoising steps per chunk (default: the checkpoint's)")
    parser.add_argument("--preset", default="fp32-45nm", choices=sorted(ENERGY_PRESETS_PJ))
    parser.add_argument("--e-ac-pj", type=float, default=None, help="override E_AC (pJ per accumulate)")
    parser.add_argument("--e-mac-pj", type=float, default=None, help="override E_MAC (pJ per multiply-accumulate)")
    parser.add_argument("--output-dir", type=Path, default=Path("outputs/energy"))
    parser.add_argument("--seed", type=int, default=0, help="seeds the frames drawn and the diffusion noise")
    args = parser.parse_args(argv)

    import lerobot_sdp  # noqa: F401  (registers "sdp")
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_sdp.modeling_sdp import SpikingDiffusionPolicy

    policy = SpikingDiffusionPolicy.from_pretrained(args.policy_path)
    if args.num_inference_steps is not None:
        policy.diffusion.num_inference_steps = args.num_inference_steps
    preprocessor, _ = make_pre_post_processors(policy.config, pretrained_path=args.policy_path)
    batches = load_batches(policy, preprocessor, args.repo_id, args.root, args.n_batches, args.batch_size, args.seed)
    torch.manual_seed(args.seed)  # the sampling noise sets the firing rates: same seed, same report
    report = measure_energy(policy, batches, args.preset, args.e_ac_pj, args.e_mac_pj)
    print(report.table())
    args.output_dir.mkdir(parents=True, exist_ok=True)
    result = {"policy_path": str(args.policy_path), "dataset": args.repo_id, **report.to_dict()}
    (args.output_dir / "energy.json").write_text(json.dumps(result, indent=2))
    figures = save_figures(report, args.output_dir)
    print(f"wrote {args.output_dir / 'energy.json'} and {', '.join(str(p) for p in figures)}")


if __name__ == "__main__":
    main()
