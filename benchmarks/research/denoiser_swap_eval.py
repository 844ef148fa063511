"""Which denoising steps hold SDP's closed-loop Push-T score back: swap in the ANN's U-Net for some.

    python -m benchmarks.research.denoiser_swap_eval --ann ~/runs/ann/ann/checkpoints/003000/pretrained_model \\
        --ann-below 50 -- --policy.path=~/runs/sdp/sdp/checkpoints/003000/pretrained_model \\
        --env.type=pusht --env.obs_type=environment_state_agent_pos --eval.n_episodes=50 \\
        --eval.batch_size=50 --eval.use_async_envs=false --seed=1000 \\
        --policy.noise_scheduler_type=DDIM --policy.num_inference_steps=10 --output_dir=outputs/swap

Everything after ``--`` goes to ``lerobot-eval`` unchanged. The SDP policy it loads samples with
its own scheduler, but at every diffusion step t below ``--ann-below`` (or at and above
``--ann-from``) the denoiser call goes to the ANN checkpoint's U-Net instead, with the same noisy
chunk, step and observation condition. Both must be trained on the same data with the same
normalization (the recipes' ``diffusion_pusht_keypoints.json`` and ``sdp_pusht_keypoints.json``
are), so that they share the normalized action space and the condition vector.

``--smooth K`` instead (no ANN) filters every generated chunk along the horizon with
[1, 2, 1] / 4, K times, edges repeated: does the jerk of SDP's chunks cost coverage?
"""

import argparse
import sys

import torch
from lerobot.policies.diffusion import modeling_diffusion
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
from torch import Tensor, nn

import lerobot_sdp  # noqa: F401  (registers "sdp")
from lerobot_sdp.modeling_sdp import SpikingDiffusionPolicy


class SwappedDenoiser(nn.Module):
    """SDP's spiking U-Net, but the ANN's U-Net at the diffusion steps where ``use_ann(t)``."""

    def __init__(self, sdp_unet: nn.Module, ann_unet: nn.Module, use_ann):
        super().__init__()
        self.sdp_unet, self.ann_unet, self.use_ann = sdp_unet, ann_unet, use_ann
        self.decoder = sdp_unet.decoder  # SpikingDiffusionPolicy reads the weights' dtype from it

    def forward(self, x: Tensor, timestep, global_cond: Tensor | None = None) -> Tensor:
        steps = torch.as_tensor(timestep).flatten()
        if not (steps == steps[0]).all():
            raise ValueError("every chunk of a batch must be at the same diffusion step")
        unet = self.ann_unet if self.use_ann(int(steps[0])) else self.sdp_unet
        return unet(x, timestep, global_cond=global_cond)


def smooth_chunk(x: Tensor, passes: int) -> Tensor:
    """[1, 2, 1] / 4 along the horizon (dim 1), ``passes`` times, edge values repeated."""
    for _ in range(passes):
        padded = torch.cat([x[:, :1], x, x[:, -1:]], dim=1)
        x = (padded[:, :-2] + 2 * padded[:, 1:-1] + padded[:, 2:]) / 4
    return x


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--ann", help="matched ANN checkpoint (pretrained_model folder)")
    where = parser.add_mutually_exclusive_group(required=True)
    where.add_argument("--ann-below", type=int, metavar="T", help="the ANN denoises at diffusion steps t < T")
    where.add_argument("--ann-from", type=int, metavar="T", help="the ANN denoises at diffusion steps t >= T")
    where.add_argument("--smooth", type=int, metavar="K", help="no ANN: smooth every generated chunk K times")
    if "--" not in sys.argv:
        parser.error("put lerobot-eval's arguments after --")
    split = sys.argv.index("--")
    args = parser.parse_args(sys.argv[1:split])
    if (args.smooth is None) != bool(args.ann):
        parser.error("--ann goes with --ann-below or --ann-from, and not with --smooth")

    if args.smooth is not None:
        sample = modeling_diffusion.DiffusionModel.conditional_sample

        def smoothed_sample(self, *a, **kw):
            return smooth_chunk(sample(self, *a, **kw), args.smooth)

        modeling_diffusion.DiffusionModel.conditional_sample = smoothed_sample
    else:
        ann_unet = DiffusionPolicy.from_pretrained(args.ann).diffusion.unet.eval()
        if args.ann_below is not None:
            use_ann = lambda t: t < args.ann_below  # noqa: E731
        else:
            use_ann = lambda t: t >= args.ann_from  # noqa: E731
        load = SpikingDiffusionPolicy.from_pretrained.__func__

        def from_pretrained(cls, *a, **kw):
            policy = load(cls, *a, **kw)
            policy.diffusion.unet = SwappedDenoiser(policy.diffusion.unet, ann_unet, use_ann)
            return policy

        SpikingDiffusionPolicy.from_pretrained = classmethod(from_pretrained)

    from lerobot.scripts.lerobot_eval import main as lerobot_eval

    sys.argv = [sys.argv[0], *sys.argv[split + 1 :]]
    lerobot_eval()


if __name__ == "__main__":
    main()
