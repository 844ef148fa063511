"""Is SDP's gap to the ANN in the spikes or in the U-Net around them?

    python -m benchmarks.research.architecture_screen --dataset.root ~/data/pusht_keypoints --steps 400 --jobs 2

``benchmarks.ablation``'s harness (same data split, batches, optimizer, scoring), with two
kinds of variant that need no config field, made by patching SDP's modules in the variant's
own worker process:

* a *float twin*: every LIF node replaced by Mish, T_S = 1 (with no membrane state, more
  timesteps would repeat the same values). It is SDP's U-Net as an ANN, so its distance to
  LeRobot's ANN is what the architecture costs, and its distance to the spiking row is what
  the spikes cost;
* block forms, spiking or float: ``one_plus_scale`` computes FiLM as (1 + scale) * h + bias
  with conv2's GroupNorm started at gain 0.1; ``film`` takes Chi et al.'s scale * h + bias at
  gain 0.1; ``package`` also keeps PyTorch's GroupNorm init (gain 1), and is the package's block. The remaining float-only steps towards LeRobot's block (Mish before FiLM,
  the activation before the residual sum, linear down/upsampling, no GroupNorm on the encoder
  or on the channel-changing residual) are not spiking networks; they bound what is left.

Writes ``architecture_screen.json`` and ``.png`` to ``--output``.
"""

from torch import nn

from benchmarks import ablation
from lerobot_sdp import spiking_unet
from lerobot_sdp.spiking import lif

Mish = nn.functional.mish
# The screen ran on SDP without its three levers (they came later); the float twin has T_S = 1.
SPIKING = "sdp threshold_stagger=0 norm_over_time=false condition_skip=false"
FLOAT = SPIKING + " snn_timesteps=1"
ANN_STEPS = ["ann_block", "linear_resample", "no_encoder_norm", "no_residual_norm"]

# name -> (variant, conv2 GroupNorm gain or None for PyTorch's, patches)
SCREEN = {
    "spiking one_plus_scale": (SPIKING, 0.1, ["one_plus_scale"]),
    "spiking film": (SPIKING, 0.1, []),
    "spiking package": (SPIKING, None, []),
    "spiking package, no encoder/residual GN": (SPIKING, None, ["no_encoder_norm", "no_residual_norm"]),
    "float one_plus_scale": (FLOAT, 0.1, ["float", "one_plus_scale"]),
    "float one_plus_scale, gain 1": (FLOAT, None, ["float", "one_plus_scale"]),
    "float film": (FLOAT, 0.1, ["float"]),
    "float package": (FLOAT, None, ["float"]),
    "float package + LeRobot's block": (FLOAT, None, ["float", *ANN_STEPS]),
}


def block_forward(one_plus_scale: bool, ann_block: bool):
    """SpikingConditionalResidualBlock1d.forward with the FiLM form and activation placement chosen."""

    def forward(self, spikes, film):
        t = spikes.shape[0]
        x = spiking_unet.fold_time(spikes)
        h = self.norm1(self.conv1(x))
        h = spiking_unet.unfold_time(Mish(h) if ann_block else h, t)
        scale, bias = film.unsqueeze(-1).chunk(2, dim=1)
        h = (1 + scale) * h + bias if one_plus_scale else scale * h + bias
        h = self.norm2(self.conv2(spiking_unet.fold_time(h if ann_block else self.lif1(h))))
        if ann_block:  # LeRobot's order: activation, then the residual sum, no activation after it
            return spiking_unet.unfold_time(Mish(h) + self.residual_conv(x), t)
        return self.lif_out(spiking_unet.unfold_time(h + self.residual_conv(x), t))

    return forward


def apply(patches: list[str]):
    """Patch SDP's classes for one variant; with no patches, the code runs as the package's."""
    if "float" in patches:
        lif.LIFNode.forward = lambda self, x: Mish(x)
    if "one_plus_scale" in patches or "ann_block" in patches:
        spiking_unet.SpikingConditionalResidualBlock1d.forward = block_forward(
            "one_plus_scale" in patches, "ann_block" in patches
        )
    if "no_residual_norm" in patches:
        block_init = spiking_unet.SpikingConditionalResidualBlock1d.__init__

        def init_block(self, c_in, c_out, cond_dim, config):
            block_init(self, c_in, c_out, cond_dim, config)
            if c_in != c_out:
                self.residual_conv = self.residual_conv[0]  # the 1x1 conv without its GroupNorm

        spiking_unet.SpikingConditionalResidualBlock1d.__init__ = init_block
    if "no_encoder_norm" in patches:
        encoder_init = spiking_unet.TemporalEncodingBlock.__init__

        def init_encoder(self, action_dim, out_channels, config):
            encoder_init(self, action_dim, out_channels, config)
            self.norm = nn.Identity()

        spiking_unet.TemporalEncodingBlock.__init__ = init_encoder
    if "linear_resample" in patches:
        resample_forward = spiking_unet.ConvNormLIF.forward

        def resample(self, spikes):  # the stride-2 conv and the transposed conv without GN and activation
            if isinstance(self.conv, nn.ConvTranspose1d) or self.conv.stride[0] == 2:
                t = spikes.shape[0]
                return spiking_unet.unfold_time(self.conv(spiking_unet.fold_time(spikes)), t)
            return resample_forward(self, spikes)

        spiking_unet.ConvNormLIF.forward = resample


def set_conv2_gain(gain: float):
    def init(policy):
        for block in policy.modules():
            if isinstance(block, spiking_unet.SpikingConditionalResidualBlock1d):
                nn.init.constant_(block.norm2.weight, gain)

    return init


def run_variant(name: str) -> dict:
    if name not in SCREEN:  # a plain variant of benchmarks.ablation, e.g. "ann"
        return ablation.run_variant(name)
    spec, gain, patches = SCREEN[name]
    apply(patches)  # in this variant's own forked process only
    result = ablation.run_variant(name, spec, init=None if gain is None else set_conv2_gain(gain))
    result["patches"], result["conv2_norm_gain"] = patches, gain
    return result


def check(name: str) -> None:
    if name not in SCREEN:
        ablation.parse_variant(name)


if __name__ == "__main__":
    ablation.main(run=run_variant, variants=["ann", *SCREEN], tag="architecture_screen", check=check)
