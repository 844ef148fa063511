"""Pre- and post-processors of SDP: LeRobot's default pipelines, as for Diffusion Policy.

Pre: rename, add batch dim, move to device, normalize (MIN_MAX for STATE, ENV and ACTION
by default, see ``SpikingDiffusionConfig.normalization_mapping``). Post: unnormalize
actions, move to CPU. The dataset statistics are checked first: a feature without them would
reach the network unnormalized, and a constant observation would be scaled by about 1e8.
"""

from typing import Any

import torch
from lerobot.configs.types import NormalizationMode
from lerobot.processor import PolicyAction, PolicyProcessorPipeline, make_default_pre_post_processors

from lerobot_sdp.configuration_sdp import SpikingDiffusionConfig

STATS_NEEDED = {NormalizationMode.MIN_MAX: ("min", "max"), NormalizationMode.MEAN_STD: ("mean", "std")}


def check_normalization_stats(
    config: SpikingDiffusionConfig, dataset_stats: dict[str, dict[str, Any]]
) -> None:
    """Every normalized feature has the statistics its mode needs, and every observation a spread above zero."""
    features = {**config.input_features, **config.output_features}
    for key, feature in features.items():
        mode = config.normalization_mapping.get(feature.type.value, NormalizationMode.IDENTITY)
        if mode not in STATS_NEEDED:
            continue
        stats = dataset_stats.get(key) or {}
        missing = [name for name in STATS_NEEDED[mode] if name not in stats]
        if missing:
            raise ValueError(
                f"the dataset statistics have no {missing} for `{key}`, which {mode.value} normalization "
                "needs: it would reach the network unnormalized. Recompute the dataset's statistics, or map "
                f"its type {feature.type.value!r} to IDENTITY in `normalization_mapping`."
            )
        if mode is NormalizationMode.MIN_MAX:
            spread = torch.as_tensor(stats["max"]) - torch.as_tensor(stats["min"])
        else:
            spread = torch.as_tensor(stats["std"])
        constant = (spread.double() <= 1e-6).nonzero()
        # a constant action dimension is harmless (generated and unnormalized as that constant);
        # a constant observation dimension that changes at run time is scaled by about 1e8
        if len(constant) and key in config.input_features:
            raise ValueError(
                f"`{key}` is constant in the dataset at index {constant[0].tolist()} ({mode.value} spread "
                f"{spread[tuple(constant[0])].item():.3g}): "
                "normalizing divides by it plus 1e-8, so any other value at run time would reach the "
                "network scaled by about 1e8. Drop that feature, or map its type "
                f"{feature.type.value!r} to IDENTITY in `normalization_mapping`."
            )


def make_sdp_pre_post_processors(
    config: SpikingDiffusionConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """Build SDP's processors; ``lerobot-train`` finds this by the ``make_<type>_pre_post_processors`` convention."""
    if dataset_stats is not None:
        check_normalization_stats(config, dataset_stats)
    return make_default_pre_post_processors(config, dataset_stats)
