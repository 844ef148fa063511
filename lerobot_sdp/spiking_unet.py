"""The spiking 1-D conditional U-Net of SDP (the paper's Fig. 2), Chi et al.'s U-Net made spiking.

    noisy action (B, H, A) ──► TemporalEncodingBlock ──► spikes (T_S, B, C0, H)
        ──► [ResBlock, ResBlock, Downsample] per level ──► mid ResBlocks
        ──► [cat skip, ResBlock, ResBlock, Upsample] per level ──► ConvNormLIF
            (ConvNormIntegrator with readout="membrane": a float membrane potential)
        ──► TemporalDecodingBlock (+ a linear map of the condition, with condition_skip)
        ──► noise estimate (B, H, A)

Every tensor passed between blocks, skip connections included, is binary {0, 1} of shape
(T_S, B, C, L), but for the membrane readout's output. Inside a block, T_S is folded into the
batch for the convs and FiLM, and for the GroupNorms unless ``norm_over_time``; only the LIF
membrane update walks over T_S. The
diffusion-step + observation condition is float and broadcast over T_S. Without autograd its
linear maps are not recomputed at every denoising step (:meth:`SpikingConditionalUnet1d.condition`).

Residuals follow the paper's Fig. 3(c): the sum is taken on float conv outputs before the
LIF node, never on two spike tensors (Fig. 3(b), which would give ternary values).
"""

import torch
import torch.nn.functional as F
from lerobot.policies.diffusion.modeling_diffusion import DiffusionSinusoidalPosEmb
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from lerobot_sdp.spiking import LIFNode, make_surrogate


def fold_time(x: Tensor) -> Tensor:
    """(T, B, ...) -> (T * B, ...)."""
    return x.flatten(0, 1)


def unfold_time(x: Tensor, t: int) -> Tensor:
    """(T * B, ...) -> (T, B, ...)."""
    return x.view(t, -1, *x.shape[1:])


def unfold_windows(x: Tensor, k: int, stride: int, pad: int) -> Tensor:
    """(N, C, L) -> (N * L_out, C * k): the input window of every output position, one row each."""
    windows = (F.pad(x, (pad, pad)) if pad else x).unfold(2, k, stride)  # (N, C, L_out, k)
    n, c, length, _ = windows.shape
    return windows.permute(0, 2, 1, 3).reshape(n * length, c * k)


class WeightGradGemmConv1d(torch.autograd.Function):
    """``F.conv1d`` whose backward computes the weight gradient as one matrix product over the
    unfolded input windows (grad_out^T @ windows) instead of oneDNN's; the input gradient and
    the forward stay the library's. Same values up to float rounding."""

    @staticmethod
    def forward(ctx, x: Tensor, weight: Tensor, bias: Tensor | None, stride: int, pad: int) -> Tensor:
        ctx.save_for_backward(x, weight)
        ctx.stride, ctx.pad, ctx.has_bias = stride, pad, bias is not None
        return F.conv1d(x, weight, bias, stride=stride, padding=pad)

    @staticmethod
    def backward(ctx, grad_out: Tensor):
        x, weight = ctx.saved_tensors
        out_channels, _, k = weight.shape
        grad_x = grad_weight = grad_bias = None
        if ctx.needs_input_grad[0]:
            grad_x = torch.ops.aten.convolution_backward(
                grad_out, x, weight, None, [ctx.stride], [ctx.pad], [1], False, [0], 1, [True, False, False]
            )[0]
        if ctx.needs_input_grad[1]:
            rows = grad_out.transpose(1, 2).reshape(-1, out_channels)  # (N * L_out, C_out)
            grad_weight = (rows.t() @ unfold_windows(x, k, ctx.stride, ctx.pad)).view_as(weight)
        if ctx.has_bias and ctx.needs_input_grad[2]:
            grad_bias = grad_out.sum((0, 2))
        return grad_x, grad_weight, grad_bias, None, None


class Conv1d(nn.Conv1d):
    """``nn.Conv1d`` with two CPU paths of its own, where the library's measured slow (docs/speed.md).

    * Without autograd, on a small input: one matrix product over unfolded windows (im2col).
      With T_S folded into the batch, a batch-1 action chunk reaches each conv as T_S short
      sequences (length 4 to 16 here). There the time goes to reading the weight, and one GEMM,
      which reads it once, is up to twice as fast as the library convolution. It runs where the
      weight outweighs the input windows at least twice (C_out * k >= 2 * rows).
    * In training, for a weight of 2^21 elements or more (the 1024-channel levels of the
      default U-Net): oneDNN's weight gradient there took 1.4-5x as long as the same product
      as one GEMM (:class:`WeightGradGemmConv1d`), and as long or less below that size;
      LeRobot's ANN U-Net has the same layers and the same cost.

    Same parameters, same state dict, same values up to float rounding.
    """

    def forward(self, x: Tensor) -> Tensor:
        if self.groups != 1 or isinstance(self.padding, str):
            return super().forward(x)
        (k,), (stride,), (pad,), (dilation,) = self.kernel_size, self.stride, self.padding, self.dilation
        n, c, length = x.shape
        length = (length + 2 * pad - k) // stride + 1
        if dilation != 1 or self.padding_mode != "zeros":
            return super().forward(x)
        if torch.is_grad_enabled():
            large = self.weight.numel() >= 2**21
            if large and x.device.type == "cpu" and not torch.is_autocast_enabled("cpu"):
                return WeightGradGemmConv1d.apply(x, self.weight, self.bias, stride, pad)
            return super().forward(x)
        if self.out_channels * k < 2 * n * length:
            return super().forward(x)
        windows = unfold_windows(x, k, stride, pad)
        weight = self.weight.view(self.out_channels, c * k)
        out = windows @ weight.t() if self.bias is None else torch.addmm(self.bias, windows, weight.t())
        return out.view(n, length, -1).transpose(1, 2)


def make_lif(channels: int, config) -> LIFNode:
    return LIFNode(
        channels,
        tau=config.lif_tau,
        threshold_mode=config.threshold_mode,
        threshold_init=config.threshold_init,
        threshold_offset=config.threshold_offset,
        surrogate=make_surrogate(config.surrogate, config.surrogate_window, config.surrogate_alpha),
        threshold_stagger=config.threshold_stagger,
        reset=config.lif_reset,
    )


class SpikeGroupNorm(nn.GroupNorm):
    """GroupNorm of a (T_S, B, C, L) current, statistics per sample and group.

    ``over_time=False`` normalizes every SNN timestep on its own (T_S folded into the batch);
    ``over_time=True`` takes the statistics over all T_S timesteps together, as tdBN does for
    batch norm (Zheng et al., 2021), so a timestep at which the layer below fired more keeps
    the larger current instead of being rescaled to the others' level. A time-folded
    (T_S * B, C, L) input is normalized per step, as by ``nn.GroupNorm``.
    """

    def __init__(self, num_groups: int, num_channels: int, over_time: bool):
        super().__init__(num_groups, num_channels)
        self.over_time = over_time

    def forward(self, x: Tensor) -> Tensor:
        if x.ndim == 3:  # T_S already folded into the batch
            if self.over_time:
                raise ValueError(
                    f"GroupNorm over time needs a (T_S, B, C, L) current, got shape {tuple(x.shape)}"
                )
            return super().forward(x)
        t, b, c, length = x.shape
        if not self.over_time:
            return unfold_time(super().forward(fold_time(x)), t)
        y = super().forward(x.permute(1, 2, 0, 3).reshape(b, c, t * length))
        return y.view(b, c, t, length).permute(2, 0, 1, 3)


class ConvNormLIF(nn.Module):
    """Spikes -> conv -> GroupNorm -> LIF -> spikes; the conv may down- or up-sample."""

    def __init__(self, conv: nn.Module, out_channels: int, config):
        super().__init__()
        self.conv = conv
        self.norm = SpikeGroupNorm(config.n_groups, out_channels, config.norm_over_time)
        self.lif = make_lif(out_channels, config)

    def forward(self, spikes: Tensor) -> Tensor:
        t = spikes.shape[0]
        return self.lif(self.norm(unfold_time(self.conv(fold_time(spikes)), t)))


class ConvNormIntegrator(nn.Module):
    """Spikes -> conv -> GroupNorm -> leaky integrator -> membrane potential (float).

    The LIF's charge step (Eq. 4) without fire or reset: u[t] = tau * u[t-1] + x[t], u[-1] = 0.
    A non-spiking readout layer, so the decoding block reads a float membrane potential rather
    than the last layer's spikes (``readout="membrane"``); its 1x1 conv then does float MACs.
    """

    def __init__(self, conv: nn.Module, out_channels: int, config):
        super().__init__()
        self.conv = conv
        self.norm = SpikeGroupNorm(config.n_groups, out_channels, config.norm_over_time)
        self.tau = config.lif_tau

    def forward(self, spikes: Tensor) -> Tensor:
        current = self.norm(unfold_time(self.conv(fold_time(spikes)), spikes.shape[0]))
        u, membrane = torch.zeros_like(current[0]), []
        for x in current:
            u = self.tau * u + x  # charge
            membrane.append(u)
        return torch.stack(membrane)


class SpikingConditionalResidualBlock1d(nn.Module):
    """conv1 -> GN -> FiLM -> LIF -> conv2 -> GN, + residual(x), summed as floats, -> LIF.

    The residual is the block input through a 1x1 conv and GN (identity when the channel
    count does not change), added to conv2's float output before the final LIF (Fig. 3(c)).
    FiLM is Chi et al.'s, scale * h + bias, and every GroupNorm keeps PyTorch's init.
    """

    def __init__(self, in_channels: int, out_channels: int, cond_dim: int, config):
        super().__init__()
        k = config.kernel_size
        self.out_channels = out_channels
        self.use_film_scale_modulation = config.use_film_scale_modulation
        self.conv1 = Conv1d(in_channels, out_channels, k, padding=k // 2)
        self.norm1 = SpikeGroupNorm(config.n_groups, out_channels, config.norm_over_time)
        cond_channels = out_channels * 2 if self.use_film_scale_modulation else out_channels
        # Not LeRobot's name (cond_encoder): checkpoints of the (1 + scale) block fit these shapes
        # but compute another function; under a new name they fail to load instead of running.
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, cond_channels))
        self.lif1 = make_lif(out_channels, config)
        self.conv2 = Conv1d(out_channels, out_channels, k, padding=k // 2)
        self.norm2 = SpikeGroupNorm(config.n_groups, out_channels, config.norm_over_time)
        self.residual_conv = (
            nn.Sequential(
                Conv1d(in_channels, out_channels, 1),
                SpikeGroupNorm(config.n_groups, out_channels, config.norm_over_time),
            )
            if in_channels != out_channels
            else nn.Identity()
        )
        self.lif_out = make_lif(out_channels, config)

    def forward(self, spikes: Tensor, film: Tensor) -> Tensor:
        """spikes (T, B, C_in, L), film = ``self.film(cond)`` (B, 2C, or C without scale) -> spikes (T, B, C_out, L)."""
        t = spikes.shape[0]
        x = fold_time(spikes)
        h = self.norm1(unfold_time(self.conv1(x), t))
        film = film.unsqueeze(-1)  # (B, C or 2C, 1), shared by all T_S
        if self.use_film_scale_modulation:
            scale, bias = film.chunk(2, dim=1)
            h = torch.addcmul(bias, h, scale)  # scale * h + bias
        else:
            h = h + film
        h = self.lif1(h)
        h = self.norm2(unfold_time(self.conv2(fold_time(h)), t))
        if isinstance(self.residual_conv, nn.Identity):
            return self.lif_out(h + spikes)
        conv, norm = self.residual_conv
        return self.lif_out(h + norm(unfold_time(conv(x), t)))


class TemporalEncodingBlock(nn.Module):
    """Static noisy actions (B, A, H) -> spikes (T_S, B, C0, H) (the paper's Fig. 4(a)).

    The input is the same at every SNN timestep, so conv and GroupNorm are computed once
    and the float current is repeated over T_S; the LIF then turns it into a spike train.
    """

    def __init__(self, action_dim: int, out_channels: int, config):
        super().__init__()
        k = config.kernel_size
        self.conv = Conv1d(action_dim, out_channels, k, padding=k // 2)
        self.norm = nn.GroupNorm(config.n_groups, out_channels)
        self.lif = make_lif(out_channels, config)

    def forward(self, x: Tensor, snn_timesteps: int) -> Tensor:
        current = self.norm(self.conv(x))
        return self.lif(current.unsqueeze(0).expand(snn_timesteps, *current.shape))


class TemporalDecodingBlock(nn.Module):
    """Spikes (T_S, B, C0, H) -> static noise estimate (B, A, H) (the paper's Fig. 4(b)); or the
    membrane potential of a non-spiking last layer, of the same shape (``readout="membrane"``).

    A 1x1 conv per timestep (shared weights, T_S folded into the batch), then a learnable
    weighted sum over T_S, initialised to the mean; calls at the low-noise T_S
    (``low_noise_snn_timesteps``) have a weighted sum of their own. With ``cond_dim``
    (``condition_skip``) a linear map of the float condition, one value per action dimension
    and horizon step, started at zero, is added: the actions nearest in time are close to a
    linear function of the observed state, which spikes carry to the output only coarsely.
    """

    def __init__(
        self,
        in_channels: int,
        action_dim: int,
        snn_timesteps: int,
        cond_dim: int = 0,
        horizon: int = 0,
        low_noise_snn_timesteps: int | None = None,
    ):
        super().__init__()
        self.conv = Conv1d(in_channels, action_dim, 1)
        self.timestep_weights = nn.Parameter(torch.full((snn_timesteps,), 1.0 / snn_timesteps))
        self.low_noise_timestep_weights = None
        if low_noise_snn_timesteps is not None:
            t = low_noise_snn_timesteps
            self.low_noise_timestep_weights = nn.Parameter(torch.full((t,), 1.0 / t))
        self.condition_skip = None
        if cond_dim:
            self.condition_skip = nn.Linear(cond_dim, action_dim * horizon)
            nn.init.zeros_(self.condition_skip.weight)
            nn.init.zeros_(self.condition_skip.bias)

    def forward(self, spikes: Tensor, skip: Tensor | None = None, low_noise: bool = False) -> Tensor:
        """spikes (T, B, C0, H), skip = ``self.condition_skip(cond)`` (B, A * H) or None -> (B, A, H);
        ``low_noise``: the call runs at the low-noise T_S, and takes its weighted sum."""
        t = spikes.shape[0]
        per_step = unfold_time(self.conv(fold_time(spikes)), t)
        weights = self.low_noise_timestep_weights if low_noise else self.timestep_weights
        out = torch.einsum("t,tbal->bal", weights, per_step)
        if self.condition_skip is None:
            return out
        return out + skip.view(out.shape[0], out.shape[1], -1)


class SpikingConditionalUnet1d(nn.Module):
    """Spiking twin of LeRobot's ``DiffusionConditionalUnet1d``, same call signature.

    Args:
        config: a :class:`~lerobot_sdp.configuration_sdp.SpikingDiffusionConfig` (uses
            ``down_dims``, ``kernel_size``, ``n_groups``, ``diffusion_step_embed_dim``,
            ``use_film_scale_modulation``, ``snn_timesteps``, ``gradient_checkpointing``,
            ``condition_skip`` with ``horizon``, ``readout`` and the LIF fields).
        global_cond_dim: size of the flattened observation feature.
    """

    def __init__(self, config, global_cond_dim: int):
        super().__init__()
        self.config = config
        self.global_cond_dim = global_cond_dim
        action_dim = config.action_feature.shape[0]
        dims = list(config.down_dims)
        embed_dim = config.diffusion_step_embed_dim
        self.diffusion_step_encoder = nn.Sequential(
            DiffusionSinusoidalPosEmb(embed_dim),
            nn.Linear(embed_dim, embed_dim * 4),
            nn.Mish(),
            nn.Linear(embed_dim * 4, embed_dim),
        )
        cond_dim = embed_dim + global_cond_dim

        def res_block(c_in, c_out):
            return SpikingConditionalResidualBlock1d(c_in, c_out, cond_dim, config)

        self.encoder = TemporalEncodingBlock(action_dim, dims[0], config)
        in_out = list(zip([dims[0], *dims[:-1]], dims, strict=True))
        self.down_modules = nn.ModuleList()
        for i, (c_in, c_out) in enumerate(in_out):
            is_last = i == len(in_out) - 1
            downsample = (
                nn.Identity() if is_last else ConvNormLIF(Conv1d(c_out, c_out, 3, 2, 1), c_out, config)
            )
            self.down_modules.append(
                nn.ModuleList([res_block(c_in, c_out), res_block(c_out, c_out), downsample])
            )

        self.mid_modules = nn.ModuleList([res_block(dims[-1], dims[-1]), res_block(dims[-1], dims[-1])])

        self.up_modules = nn.ModuleList()
        for c_out, c_in in reversed(in_out[1:]):
            upsample = ConvNormLIF(nn.ConvTranspose1d(c_out, c_out, 4, 2, 1), c_out, config)
            self.up_modules.append(
                nn.ModuleList([res_block(c_in * 2, c_out), res_block(c_out, c_out), upsample])
            )

        k = config.kernel_size
        final = ConvNormLIF if config.readout == "spikes" else ConvNormIntegrator
        self.final_conv = final(Conv1d(dims[0], dims[0], k, padding=k // 2), dims[0], config)
        self.decoder = TemporalDecodingBlock(
            dims[0],
            action_dim,
            config.snn_timesteps,
            cond_dim if config.condition_skip else 0,
            config.horizon,
            config.low_noise_snn_timesteps,
        )

        # every Linear that reads the condition, with its consumer and whether Mish comes first
        self._condition_maps = [
            (m, m.film[1], True) for m in self.modules() if isinstance(m, SpikingConditionalResidualBlock1d)
        ]
        if self.decoder.condition_skip is not None:
            self._condition_maps.append((self.decoder, self.decoder.condition_skip, False))
        self._step_table = None  # (weights key, per-map table over diffusion timesteps)
        self._observation_terms = None  # (global_cond, its version, weights key, per-map terms)

    def condition(self, timestep: Tensor, global_cond: Tensor | None) -> dict[nn.Module, Tensor]:
        """Each residual block's FiLM input and the condition skip, (B, out) each, by consumer.

        Each is a Linear of c = [e(k), o] (Mish(c) for FiLM), e(k) the diffusion-step embedding
        and o the observation feature. With autograd on, it is computed so. Without, it is
        split by the Linear's columns (Mish acts elementwise): W_e e(k) + b is read from a table
        over all diffusion timesteps k, built once per set of weights, and W_o o is computed
        once per observation, so once per action chunk rather than at each of its denoising
        steps. Same values up to float rounding; the step MLP and W_e cost nothing per chunk.
        """
        if torch.is_grad_enabled():
            cond = self.diffusion_step_encoder(timestep)
            if global_cond is not None:
                cond = torch.cat([cond, global_cond], dim=-1)
            return {
                user: linear(F.mish(cond) if mish else cond) for user, linear, mish in self._condition_maps
            }
        embed_dim = self.config.diffusion_step_embed_dim
        key = tuple((p.data_ptr(), p._version) for p in self._condition_parameters())
        if self._step_table is None or self._step_table[0] != key:
            k = torch.arange(self.config.num_train_timesteps, device=timestep.device)
            e = self.diffusion_step_encoder(k)
            table = [
                F.linear(F.mish(e) if mish else e, linear.weight[:, :embed_dim], linear.bias)
                for _, linear, mish in self._condition_maps
            ]
            self._step_table = (key, table)
        terms = [row[timestep] for row in self._step_table[1]]
        if global_cond is None:
            return {user: term for (user, _, _), term in zip(self._condition_maps, terms, strict=True)}
        # an observation is known by identity: LeRobot's sampler passes the same tensor at every step
        version = None if global_cond.is_inference() else global_cond._version
        cached = self._observation_terms
        if cached is None or cached[0] is not global_cond or cached[1:3] != (version, key):
            observation = [
                F.linear(F.mish(global_cond) if mish else global_cond, linear.weight[:, embed_dim:])
                for _, linear, mish in self._condition_maps
            ]
            self._observation_terms = cached = (global_cond, version, key, observation)
        return {
            user: term + obs
            for (user, _, _), term, obs in zip(self._condition_maps, terms, cached[3], strict=True)
        }

    def _condition_parameters(self) -> list[Tensor]:
        return [*self.diffusion_step_encoder.parameters()] + [
            p for _, linear, _ in self._condition_maps for p in linear.parameters()
        ]

    def observation_condition_macs(self) -> int:
        """MACs per sample of the condition's observation columns W_o o: one pass per action chunk."""
        return self.global_cond_dim * sum(linear.out_features for _, linear, _ in self._condition_maps)

    def low_noise(self, timestep: Tensor) -> Tensor:
        """Which of the (B,) diffusion timesteps run at ``low_noise_snn_timesteps`` (all False without it)."""
        if self.config.low_noise_snn_timesteps is None:
            return torch.zeros_like(timestep, dtype=torch.bool)
        return timestep < self.config.low_noise_below

    def forward(self, x: Tensor, timestep: Tensor | int, global_cond: Tensor | None = None) -> Tensor:
        """x (B, horizon, action_dim), timestep (B,), global_cond (B, global_cond_dim) -> (B, horizon, action_dim).

        With ``low_noise_snn_timesteps``, a batch whose timesteps lie on both sides of
        ``low_noise_below`` (a training batch) runs as two sub-batches, one per T_S.
        """
        timestep = torch.as_tensor(timestep, device=x.device).expand(x.shape[0])
        if self.config.low_noise_snn_timesteps is None:
            return self._denoise(x, timestep, global_cond, low_noise=False)
        low = self.low_noise(timestep)
        n_low = int(low.sum())
        if n_low in (0, len(low)):
            return self._denoise(x, timestep, global_cond, low_noise=n_low > 0)
        order = torch.cat([low.nonzero()[:, 0], (~low).nonzero()[:, 0]])

        def part(index: Tensor, low_noise: bool) -> Tensor:
            cond = None if global_cond is None else global_cond[index]
            return self._denoise(x[index], timestep[index], cond, low_noise)

        out = torch.cat([part(order[:n_low], True), part(order[n_low:], False)])
        return out[torch.argsort(order)]

    def _denoise(self, x: Tensor, timestep: Tensor, global_cond: Tensor | None, low_noise: bool) -> Tensor:
        """One pass at one T_S: the low-noise one if ``low_noise``, else ``snn_timesteps``."""
        condition = self.condition(timestep, global_cond)
        snn_timesteps = self.config.low_noise_snn_timesteps if low_noise else self.config.snn_timesteps

        # gradient_checkpointing, as LeRobot's U-Net: each residual block keeps only its input
        # spikes and recomputes its currents, spikes and membrane potentials in backward.
        use_gc = self.config.gradient_checkpointing and self.training and torch.is_grad_enabled()

        def block(resnet, spikes):
            film = condition[resnet]
            return checkpoint(resnet, spikes, film, use_reentrant=False) if use_gc else resnet(spikes, film)

        spikes = self.encoder(x.transpose(1, 2), snn_timesteps)
        skips = []
        for resnet, resnet2, downsample in self.down_modules:
            spikes = block(resnet2, block(resnet, spikes))
            skips.append(spikes)
            spikes = downsample(spikes)
        for resnet in self.mid_modules:
            spikes = block(resnet, spikes)
        for resnet, resnet2, upsample in self.up_modules:
            spikes = torch.cat([spikes, skips.pop()], dim=2)
            spikes = upsample(block(resnet2, block(resnet, spikes)))
        return self.decoder(self.final_conv(spikes), condition.get(self.decoder), low_noise).transpose(1, 2)

    def lif_nodes(self) -> list[tuple[str, LIFNode]]:
        """Every LIF layer with its qualified name, in forward order."""
        return [(n, m) for n, m in self.named_modules() if isinstance(m, LIFNode)]
