"""Pre- and post-processors of SDP: LeRobot's default pipelines, as for Diffusion Policy.

Pre: rename, add batch dim, move to device, normalize (MIN_MAX for STATE, ENV and ACTION
by default, see ``SpikingDiffusionConfig.normalization_mapping``). Post: unnormalize
actions, move to CPU.
"""

from typing import Any

import torch
from lerobot.processor import PolicyAction, PolicyProcessorPipeline, make_default_pre_post_processors

from lerobot_sdp.configuration_sdp import SpikingDiffusionConfig


def make_sdp_pre_post_processors(
    config: SpikingDiffusionConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """Build SDP's processors; ``lerobot-train`` finds this by the ``make_<type>_pre_post_processors`` convention."""
    return make_default_pre_post_processors(config, dataset_stats)
