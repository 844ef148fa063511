"""Why SDP initialises FiLM as (1 + scale) and conv2's GroupNorm at zero gain: a short fitting test.

    python benchmarks/trainability.py [--steps 60]

Fits a small U-Net (32, 64, 128) to one fixed batch of 32 Push-T-shaped samples, cycling 4 fixed
noise/timestep draws, with Adam at lr 1e-3, and prints the mean loss of each 10 steps for the
ANN (LeRobot's Diffusion), SDP as shipped, and SDP with the paper-only initialisation (FiLM
scale * h + bias, GroupNorm gain 1). One torch thread.
"""

import argparse
import sys
from pathlib import Path

import torch
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from tests.conftest import ACTION_FEATURES, PUSHT_FEATURES, pusht_batch, small_config  # noqa: E402

from lerobot_sdp import SpikingDiffusionPolicy  # noqa: E402
from lerobot_sdp.spiking_unet import SpikingConditionalResidualBlock1d  # noqa: E402


def paper_only_init(policy):
    """Undo SDP's two init choices: GN gain back to 1, FiLM as scale * h + bias."""
    for block in policy.modules():
        if isinstance(block, SpikingConditionalResidualBlock1d):
            nn.init.ones_(block.norm2.weight)
            linear = block.cond_encoder[1]
            with torch.no_grad():  # (1 + s) h + b with s := s' - 1 is s' h + b
                linear.bias[: block.out_channels] -= 1.0
    return policy


def fit(name, policy, steps):
    policy.train()
    opt = torch.optim.Adam(policy.parameters(), lr=1e-3)
    batch, losses = pusht_batch(32), []
    for i in range(steps):
        torch.manual_seed(i % 4)
        loss, _ = policy.forward(batch)
        loss.backward()
        opt.step()
        opt.zero_grad()
        losses.append(loss.item())
    print(f"{name:<28}", " ".join(f"{sum(losses[j:j + 10]) / 10:.3f}" for j in range(0, steps, 10)), flush=True)


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, default=60)
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(f"mean loss per 10 steps over {args.steps} steps")
    torch.manual_seed(0)
    ann_cfg = DiffusionConfig(
        input_features=dict(PUSHT_FEATURES), output_features=dict(ACTION_FEATURES), device="cpu",
        down_dims=(32, 64, 128), diffusion_step_embed_dim=32, horizon=16, n_action_steps=8,
        pretrained_backbone_weights=None,
    )
    fit("ANN (LeRobot diffusion)", DiffusionPolicy(ann_cfg), args.steps)
    torch.manual_seed(0)
    fit("SDP as shipped", SpikingDiffusionPolicy(small_config()), args.steps)
    torch.manual_seed(0)
    fit("SDP, paper-only init", paper_only_init(SpikingDiffusionPolicy(small_config())), args.steps)


if __name__ == "__main__":
    main()
