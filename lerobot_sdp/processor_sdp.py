"""Pre- and post-processors of SDP: LeRobot's default pipelines, as for Diffusion Policy.

Pre: rename, add batch dim, check the observation (:class:`ObservationCheckStep`), move to
device, normalize (MIN_MAX for STATE, ENV and ACTION by default, see
``SpikingDiffusionConfig.normalization_mapping``). Post: unnormalize actions, move to CPU. The dataset statistics are checked first: a feature without them would
reach the network unnormalized, and a constant observation would be scaled by about 1e8.
"""

from dataclasses import dataclass, field
from typing import Any

import torch
from lerobot.configs.types import NormalizationMode
from lerobot.processor import (
    ObservationProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    ProcessorStepRegistry,
    make_default_policy_processor_steps,
    make_policy_processor_pipelines,
)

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
        for name in STATS_NEEDED[mode]:
            shape = tuple(torch.as_tensor(stats[name]).shape)
            try:
                fits = torch.broadcast_shapes(shape, tuple(feature.shape)) == tuple(feature.shape)
            except RuntimeError:
                fits = False
            if not fits:
                raise ValueError(
                    f"the dataset statistics' `{name}` of `{key}` has shape {shape}, which does not fit the "
                    f"feature's shape {tuple(feature.shape)}: they were computed for other data."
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


@dataclass
@ProcessorStepRegistry.register(name="sdp_observation_check")
class ObservationCheckStep(ObservationProcessorStep):
    """Every input feature present as a tensor whose trailing shape is the feature's, before the
    normalizer: there a wrong width fails as a bare broadcasting error. ``features`` maps each
    key to its shape; the policy checks the rest (dtype, history axis, NaN)."""

    features: dict[str, list[int]] = field(default_factory=dict)

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        for key, shape in self.features.items():
            if key not in observation:
                raise KeyError(
                    f"observation `{key}` is missing; the policy's inputs are {sorted(self.features)}."
                )
            value = observation[key]
            if not isinstance(value, torch.Tensor):
                raise TypeError(
                    f"observation `{key}` is a {type(value).__name__}; the policy expects a torch.Tensor "
                    "(for numpy: torch.from_numpy(x).float())."
                )
            if value.ndim <= len(shape) or list(value.shape[value.ndim - len(shape) :]) != list(shape):
                raise ValueError(
                    f"observation `{key}` has shape {tuple(value.shape)}; the policy's input is (batch, ..., "
                    f"{', '.join(map(str, shape))}): check the robot's or the env's features."
                )
        return observation

    def get_config(self) -> dict[str, Any]:
        return {"features": self.features}

    def transform_features(self, features):
        return features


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
    steps = make_default_policy_processor_steps(config, dataset_stats)
    check = ObservationCheckStep({key: list(ft.shape) for key, ft in config.input_features.items()})
    return make_policy_processor_pipelines(
        input_steps=[steps.rename_observations, steps.add_batch_dim, check, steps.to_device, steps.normalize],
        output_steps=[steps.unnormalize, steps.to_cpu],
    )
