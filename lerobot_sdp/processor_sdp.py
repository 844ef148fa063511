"""Pre- and post-processors of SDP: LeRobot's default pipelines, as for Diffusion Policy.

Pre: rename, add batch dim, check the observation (:class:`ObservationCheckStep`), move to
device, normalize (MIN_MAX for STATE, ENV and ACTION by default, see
``SpikingDiffusionConfig.normalization_mapping``), warn of observations far outside the training
data (:class:`OutOfRangeWarningStep`). Post: unnormalize actions, move to CPU.

A missing normalization is caught where it happens, in the normalizer's statistics: when the
processors are built from a dataset's statistics (:func:`check_normalization_stats`: a feature
without them would reach the network unnormalized, and a constant observation would be scaled
by about 1e8), and when a checkpoint's saved normalizer is loaded
(:func:`check_saved_normalizer`, which ``SpikingDiffusionPolicy.from_pretrained`` runs). An
observation is never judged by its size: a dimension that barely moved in the demonstrations
normalizes far outside [-1, 1] when it moves at run time, and the policy still acts on it.
"""

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from huggingface_hub import hf_hub_download
from huggingface_hub.errors import EntryNotFoundError, HFValidationError, LocalEntryNotFoundError
from lerobot.configs.types import FeatureType, NormalizationMode
from lerobot.processor import (
    ObservationProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    ProcessorStepRegistry,
    make_default_policy_processor_steps,
    make_policy_processor_pipelines,
)
from lerobot.utils.constants import POLICY_PREPROCESSOR_DEFAULT_NAME
from safetensors import SafetensorError
from safetensors.torch import load_file

from lerobot_sdp.configuration_sdp import SpikingDiffusionConfig

STATS_NEEDED = {NormalizationMode.MIN_MAX: ("min", "max"), NormalizationMode.MEAN_STD: ("mean", "std")}


def check_normalization_stats(
    config: SpikingDiffusionConfig,
    stats: dict[str, dict[str, Any]],
    source: str = "the dataset statistics",
    from_dataset: bool = True,
) -> None:
    """Every normalized feature has the statistics its mode needs, of a shape that fits the feature,
    and (``from_dataset``) every observation a spread above zero. ``source`` names the statistics in
    the error: the dataset's when the processors are built, a saved normalizer's when loaded."""
    features = {**config.input_features, **config.output_features}
    for key, feature in features.items():
        mode = config.normalization_mapping.get(feature.type.value, NormalizationMode.IDENTITY)
        if mode not in STATS_NEEDED:
            continue
        key_stats = stats.get(key) or {}
        missing = [name for name in STATS_NEEDED[mode] if name not in key_stats]
        if missing:
            raise ValueError(
                f"{source} have no {missing} for `{key}`, which {mode.value} normalization "
                "needs: it would reach the network unnormalized. Recompute the dataset's statistics, or map "
                f"its type {feature.type.value!r} to IDENTITY in `normalization_mapping`."
            )
        for name in STATS_NEEDED[mode]:
            shape = tuple(torch.as_tensor(key_stats[name]).shape)
            try:
                fits = torch.broadcast_shapes(shape, tuple(feature.shape)) == tuple(feature.shape)
            except RuntimeError:
                fits = False
            if not fits:
                raise ValueError(
                    f"{source}' `{name}` of `{key}` has shape {shape}, which does not fit the "
                    f"feature's shape {tuple(feature.shape)}: they were computed for other data."
                )
        if not from_dataset:
            continue
        if mode is NormalizationMode.MIN_MAX:
            spread = torch.as_tensor(key_stats["max"]) - torch.as_tensor(key_stats["min"])
        else:
            spread = torch.as_tensor(key_stats["std"])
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


def _checkpoint_file(path: str | Path, filename: str, **hub_kwargs) -> Path | None:
    """``filename`` of the checkpoint at ``path`` (a folder, or a Hub repo id resolved as
    ``from_pretrained`` resolves it, the local cache included), or None where it has none."""
    if Path(path).is_dir():
        file = Path(path) / filename
        return file if file.is_file() else None
    try:
        return Path(hf_hub_download(str(path), filename, **hub_kwargs))
    except (EntryNotFoundError, LocalEntryNotFoundError, HFValidationError, OSError):
        return None


def check_saved_normalizer(config: SpikingDiffusionConfig, path: str | Path, **hub_kwargs) -> None:
    """The normalizer saved with the checkpoint at ``path`` holds the statistics of every normalized
    feature of ``config``, each of a shape that fits it (:func:`check_normalization_stats`).

    LeRobot's normalizer passes a feature it has no statistics for through raw, and fails on
    statistics of another shape with a bare broadcasting error at the first observation. A
    checkpoint saved without a preprocessor (``save_pretrained`` alone) has nothing to check.
    """
    pipeline_file = _checkpoint_file(path, f"{POLICY_PREPROCESSOR_DEFAULT_NAME}.json", **hub_kwargs)
    if pipeline_file is None:
        return
    try:
        steps = json.loads(pipeline_file.read_text()).get("steps", [])
    except (json.JSONDecodeError, AttributeError) as e:
        raise ValueError(f"{pipeline_file} is not a LeRobot processor pipeline ({e}).") from e
    for step in steps:
        if step.get("registry_name") != "normalizer_processor" or not step.get("state_file"):
            continue
        state_file = _checkpoint_file(path, step["state_file"], **hub_kwargs)
        if state_file is None:
            raise FileNotFoundError(
                f"the preprocessor of {path} names the normalizer state {step['state_file']}, which is not "
                "there: the checkpoint is incomplete; save or download it again."
            )
        try:
            flat = load_file(state_file)
        except (SafetensorError, OSError) as e:
            raise ValueError(f"cannot read the normalizer state {state_file}: {e}") from e
        stats: dict[str, dict[str, torch.Tensor]] = {}
        for flat_key, tensor in flat.items():
            key, name = flat_key.rsplit(".", 1)
            stats.setdefault(key, {})[name] = tensor
        check_normalization_stats(
            config, stats, source=f"the saved normalizer statistics ({state_file})", from_dataset=False
        )


# The training data normalize to [-1, 1] (MIN_MAX) or to a few standard deviations (MEAN_STD).
OUT_OF_RANGE = 10.0


@dataclass
@ProcessorStepRegistry.register(name="sdp_out_of_range_warning")
class OutOfRangeWarningStep(ObservationProcessorStep):
    """After the normalizer: a warning, once per feature, for a normalized observation beyond
    +/- :data:`OUT_OF_RANGE`, far outside the training data's range. Never an error: the value is
    valid and the policy acts on it, but it extrapolates there. A robot joint held still in every
    demonstration and then moved is the usual cause. ``features`` maps each non-image observation
    key to its normalization mode."""

    features: dict[str, str] = field(default_factory=dict)

    def __post_init__(self):
        self._warned: set[str] = set()

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        for key in self.features.keys() - self._warned:
            value = observation.get(key)
            if not isinstance(value, torch.Tensor) or value.numel() == 0:
                continue
            far = value.abs() > OUT_OF_RANGE
            if not far.any():
                continue
            index = far.nonzero()[0].tolist()
            self._warned.add(key)
            mode = self.features[key]
            usual = "[-1, 1]" if mode == NormalizationMode.MIN_MAX.value else "a few standard deviations"
            logging.getLogger(__name__).warning(
                f"`{key}` is {value[tuple(index)].item():.4g} at index {index} after {mode} normalization, "
                f"beyond +/-{OUT_OF_RANGE:g}, where the training data lie within {usual}: the policy "
                "extrapolates there. A dimension that barely moved in the demonstrations magnifies any "
                "change at run time. (Warned once per feature.)"
            )
        return observation

    def get_config(self) -> dict[str, Any]:
        return {"features": self.features}

    def transform_features(self, features):
        return features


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
    modes = {
        key: config.normalization_mapping.get(ft.type.value)
        for key, ft in config.input_features.items()
        if ft.type is not FeatureType.VISUAL
    }
    warn = OutOfRangeWarningStep({key: mode.value for key, mode in modes.items() if mode in STATS_NEEDED})
    return make_policy_processor_pipelines(
        input_steps=[
            steps.rename_observations,
            steps.add_batch_dim,
            check,
            steps.to_device,
            steps.normalize,
            warn,
        ],
        output_steps=[steps.unnormalize, steps.to_cpu],
    )
