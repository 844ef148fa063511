"""A spiking ResNet-18 observation encoder (``vision_backbone="spiking_resnet18"``).

ResNet-18's layout (He et al., 2016: a 7x7 stride-2 stem, a 3x3 stride-2 max pool, four stages of
two basic blocks at 64, 128, 256 and 512 channels, stride 2 from the second stage on) built on
the U-Net's LIF/LCMT neurons (:func:`lerobot_sdp.spiking_unet.make_lif`, the same config fields)
and run for T_S = ``snn_timesteps`` SNN timesteps, with the U-Net's conventions:

* the stem conv reads the float image once, and its normalized current drives the first LIF
  layer at every SNN timestep (direct input encoding): it is the encoder's only float-input conv;
* every other conv reads binary spikes; max pooling of spikes gives spikes;
* a residual sum is taken on float conv outputs before the LIF node: a block's second conv
  plus its shortcut (the block's input spikes, or a 1x1 conv of them where the shape changes);
* GroupNorm (C / 16 groups, as LeRobot puts in its ResNet) normalizes every timestep on its own.

The output is the last stage's firing rate over the T_S timesteps, (B, 512, H / 32, W / 32), the
shape of LeRobot's ResNet-18 feature map, which its spatial softmax then pools. Not in the paper,
which encodes low-dimensional states only.
"""

from torch import Tensor, nn

from lerobot_sdp.spiking_unet import fold_time, make_lif, unfold_time

SPIKING_BACKBONES = ("spiking_resnet18",)


def _norm(channels: int) -> nn.GroupNorm:
    return nn.GroupNorm(channels // 16, channels)


class SpikingBasicBlock(nn.Module):
    """Spikes -> conv3x3 -> GN -> LIF -> conv3x3 -> GN, + shortcut(spikes) -> LIF -> spikes."""

    def __init__(self, in_channels: int, out_channels: int, stride: int, config):
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, out_channels, 3, stride, 1, bias=False)
        self.norm1 = _norm(out_channels)
        self.lif1 = make_lif(out_channels, config)
        self.conv2 = nn.Conv2d(out_channels, out_channels, 3, 1, 1, bias=False)
        self.norm2 = _norm(out_channels)
        self.lif2 = make_lif(out_channels, config)
        self.shortcut = nn.Identity()
        if stride != 1 or in_channels != out_channels:
            self.shortcut = nn.Sequential(
                nn.Conv2d(in_channels, out_channels, 1, stride, bias=False), _norm(out_channels)
            )

    def forward(self, spikes: Tensor) -> Tensor:
        t, x = spikes.shape[0], fold_time(spikes)
        hidden = self.lif1(unfold_time(self.norm1(self.conv1(x)), t))
        current = self.norm2(self.conv2(fold_time(hidden))) + self.shortcut(x)
        return self.lif2(unfold_time(current, t))


class SpikingResNet18(nn.Module):
    """(B, 3, H, W) float images -> (B, 512, H / 32, W / 32) firing rates; see the module docstring."""

    def __init__(self, config):
        super().__init__()
        self.snn_timesteps = config.snn_timesteps
        self.conv1 = nn.Conv2d(3, 64, 7, 2, 3, bias=False)
        self.norm1 = _norm(64)
        self.lif1 = make_lif(64, config)
        self.pool = nn.MaxPool2d(3, 2, 1)
        blocks, channels = [], 64
        for out_channels, stride in ((64, 1), (128, 2), (256, 2), (512, 2)):
            blocks += [SpikingBasicBlock(channels, out_channels, stride, config)]
            blocks += [SpikingBasicBlock(out_channels, out_channels, 1, config)]
            channels = out_channels
        self.blocks = nn.Sequential(*blocks)

    def forward(self, images: Tensor) -> Tensor:
        t = self.snn_timesteps
        current = self.norm1(self.conv1(images))  # the same current at every SNN timestep
        spikes = self.lif1(current.unsqueeze(0).expand(t, *current.shape))
        spikes = unfold_time(self.pool(fold_time(spikes)), t)
        return self.blocks(spikes).mean(0)

    def spike_input_convs(self, prefix: str = "") -> set[str]:
        """Names (under ``prefix``) of the convs that read spikes: all but the stem."""
        return {
            f"{prefix}{name}"
            for name, m in self.named_modules()
            if isinstance(m, nn.Conv2d) and m is not self.conv1
        }
