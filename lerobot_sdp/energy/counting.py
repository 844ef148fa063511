"""Operation counts of a denoiser pass: dense MACs, and spike-driven accumulates counted spike by spike.

For every ``Conv1d``, ``ConvTranspose1d`` and ``Linear`` of the spiking U-Net, forward hooks
record the dense multiply-accumulate count of one pass (MACs) and the input:

* input is binary spikes (every conv after the encoding block): the layer does an
  accumulate only where a spike meets a weight. SOPs are counted exactly, spike by spike:
  each spike meets C_out / groups weights per kernel tap that lands inside the output.
  Eq. 14's SOPs = T_S x psi x MACs, with psi the measured firing rate of that input
  (reported per SNN timestep too), is the same count except at the borders, where it
  charges zero padding at the rate psi; on Push-T's 16-step horizon, 4 steps deep in the
  U-Net, that is up to 30% of a kernel-5 layer's taps;
* input is float (the encoding conv): MACs.

The condition's linear maps (the diffusion-step MLP, the FiLM linears, the condition skip) do
not run per denoising step: SDP reads their diffusion-step part from a table and computes their
observation part once per action chunk (``SpikingConditionalUnet1d.condition``), so they cost
``observation_condition_macs()`` MACs per chunk. The ANN twin is priced the same way
(:func:`count_ann_twin`): LeRobot's U-Net recomputes them at every step, which an ANN need not.

Elementwise work (GroupNorm, FiLM, Mish, the LIF update, threshold offsets) is not counted,
as in the paper.
"""

from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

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
    if isinstance(module, nn.Conv2d):  # the spiking image encoder
        g = module.groups
        per_group = spikes.reshape(spikes.shape[0], g, -1, *spikes.shape[-2:]).sum(2)
        ones = torch.ones(g, 1, *module.kernel_size, dtype=per_group.dtype, device=per_group.device)
        taps = nn.functional.conv2d(per_group, ones, None, module.stride, module.padding, module.dilation, g)
        return float(taps.sum()) * (module.out_channels // g)
    if not isinstance(module, (nn.Conv1d, nn.ConvTranspose1d)):
        raise TypeError(
            f"spike accumulates are counted for Conv1d / ConvTranspose1d / Conv2d, not {type(module).__name__}"
        )
    g = module.groups
    per_group = spikes.reshape(spikes.shape[0], g, -1, spikes.shape[-1]).sum(
        2
    )  # spikes per (group, position)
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
        snn_timesteps: T_S, the leading fold of spike inputs (T_S x B rows); set it before a
            call that runs at another T_S, as ``batch_size``.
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
        self._base_timesteps = snn_timesteps
        self._rate_sums: dict[str, dict[int, tuple[Tensor, int]]] = {}  # name -> T_S -> (sum, calls)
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
                sums = self._rate_sums.setdefault(name, {})  # by T_S: a call's own T_S
                total, calls = sums.get(t, (0, 0))
                sums[t] = (total + rates, calls + 1)
            else:
                row.macs += macs_call / self.batch_size
                row.float_macs += macs_call / self.batch_size
            row._calls += 1

        return hook

    def remove(self):
        for h in self._handles:
            h.remove()

    def results(self) -> list[LayerCount]:
        """Rows averaged over the calls made (one call per layer per denoising step). A layer's
        firing rate is the mean over its calls of each call's mean over its SNN timesteps; the
        per-timestep rates are those of the calls at the counter's own ``snn_timesteps`` (at the
        most used T_S if no call ran at it)."""
        out = []
        for name, row in self.rows.items():
            n = row._calls
            by_t = self._rate_sums.get(name)
            rate = per_timestep = None
            if by_t is not None:
                rate = float(sum(total.mean() for total, _ in by_t.values()) / n)
                total, calls = by_t.get(self._base_timesteps) or max(by_t.values(), key=lambda e: e[1])
                per_timestep = (total / calls).tolist()
            out.append(
                LayerCount(
                    name=name,
                    kind=row.kind,
                    macs=row.macs / n,
                    sops=row.sops / n,
                    float_macs=row.float_macs / n,
                    firing_rate=rate,
                    firing_rate_per_timestep=per_timestep,
                )
            )
        return out


def count_ann_twin(config, global_cond_dim: int) -> tuple[list[LayerCount], float]:
    """MACs of LeRobot's ``DiffusionConditionalUnet1d`` at the same dims, one sample: the rows of
    one denoising step, and the MACs per action chunk of its condition, priced as SDP computes
    its own (the FiLM encoders' observation columns once per chunk, the diffusion-step MLP and
    step columns from a table)."""
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionConditionalUnet1d

    ann = DiffusionConditionalUnet1d(config, global_cond_dim=global_cond_dim)
    counter = OperationCounter(ann, spike_layers=set())
    with torch.no_grad():
        ann(
            torch.randn(1, config.horizon, config.action_feature.shape[0]),
            torch.zeros(1, dtype=torch.long),
            torch.zeros(1, global_cond_dim),
        )
    counter.remove()
    encoders = [m[-1] for n, m in ann.named_modules() if n.endswith("cond_encoder")]
    per_chunk = global_cond_dim * sum(linear.out_features for linear in encoders)
    condition = ("diffusion_step_encoder.", "cond_encoder.")
    rows = [r for r in counter.results() if not any(c in r.name for c in condition)]
    return rows, float(per_chunk)


def spike_input_layers(unet) -> set[str]:
    """Every conv of the spiking U-Net takes spikes but the encoding conv, and the decoding conv
    under the membrane readout (it reads a float membrane potential); every Linear takes floats."""
    float_convs = [unet.encoder.conv]
    if unet.config.readout == "membrane":
        float_convs.append(unet.decoder.conv)
    return {
        name
        for name, m in unet.named_modules()
        if isinstance(m, (nn.Conv1d, nn.ConvTranspose1d)) and not any(m is c for c in float_convs)
    }
