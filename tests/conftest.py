import os
from pathlib import Path

import numpy as np
import pytest
import torch
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_sdp import SpikingDiffusionConfig

PUSHT_FEATURES = {
    "observation.state": PolicyFeature(FeatureType.STATE, (2,)),
    "observation.environment_state": PolicyFeature(FeatureType.ENV, (16,)),
}
ACTION_FEATURES = {"action": PolicyFeature(FeatureType.ACTION, (2,))}

SHARED_DATA = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data")
PUSHT_ZARR = os.path.abspath(os.path.join(SHARED_DATA, "pusht", "pusht_cchi_v7_replay.zarr"))


def small_network(**overrides) -> dict:
    """Config kwargs for Push-T low-dim features and a small U-Net, SDP's or LeRobot's Diffusion's."""
    kwargs = dict(
        input_features=dict(PUSHT_FEATURES),
        output_features=dict(ACTION_FEATURES),
        device="cpu",
        down_dims=(32, 64, 128),
        diffusion_step_embed_dim=32,
    )
    kwargs.update(overrides)
    return kwargs


def small_config(**overrides) -> SpikingDiffusionConfig:
    """SDP on :func:`small_network`, for fast CPU tests."""
    return SpikingDiffusionConfig(**small_network(**{"num_inference_steps": 3, **overrides}))


def save_ann(folder, seed: int = 1, **overrides) -> str:
    """A LeRobot ``diffusion`` checkpoint on :func:`small_network` at Chi's horizon 16 / 8, from scratch."""
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    kwargs = small_network(horizon=16, n_action_steps=8, pretrained_backbone_weights=None)
    kwargs.update(overrides)
    torch.manual_seed(seed)
    DiffusionPolicy(DiffusionConfig(**kwargs)).save_pretrained(folder)
    return str(folder)


def fits_sdp() -> dict:
    """What an ANN needs to be SDP's teacher, warm start or refiner: its prediction type and normalization."""
    return dict(
        prediction_type="sample", normalization_mapping=dict(SpikingDiffusionConfig().normalization_mapping)
    )


def pusht_batch(batch_size: int = 4, horizon: int = 16, n_obs_steps: int = 2, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {
        "observation.state": torch.rand(batch_size, n_obs_steps, 2, generator=g) * 2 - 1,
        "observation.environment_state": torch.rand(batch_size, n_obs_steps, 16, generator=g) * 2 - 1,
        "action": torch.rand(batch_size, horizon, 2, generator=g) * 2 - 1,
        "action_is_pad": torch.zeros(batch_size, horizon, dtype=torch.bool),
    }


@pytest.fixture
def require_shared_data():
    """Skip (outside this project) or fail (under CI) when ../shared/data is absent."""
    if not os.path.isdir(PUSHT_ZARR):
        if os.environ.get("CI") == "true":
            pytest.fail(f"CI=true but the Push-T data is missing at {PUSHT_ZARR}")
        pytest.skip(f"Push-T demonstrations not found at {PUSHT_ZARR} (../shared/data is project-only)")
    return PUSHT_ZARR


def make_tiny_pusht_dataset(
    root: Path,
    n_episodes: int = 2,
    length: int = 40,
    images: bool = False,
    still_state_dim: int | None = None,
):
    """A Push-T-shaped LeRobotDataset (keypoints in pixels, random) written with LeRobotDataset.create.

    ``images``: as LeRobot's ``lerobot/pusht``, camera frames and the agent position, no keypoints.
    ``still_state_dim``: that ``observation.state`` dimension stays within 0.002 of 100 px in every
    frame, as a robot joint held still in every demonstration does.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_sdp.datasets.pusht import PUSHT_TASK, pusht_features

    rng = np.random.default_rng(0)
    features = pusht_features(images)
    dataset = LeRobotDataset.create(
        f"local/{root.name}", fps=10, features=features, root=root, use_videos=False
    )
    for _ in range(n_episodes):
        for i in range(length):
            state = rng.uniform(0, 512, 2).astype(np.float32)
            if still_state_dim is not None:
                state[still_state_dim] = 100.0 + rng.uniform(0, 0.002)
            frame = {
                "observation.state": state,
                "observation.environment_state": rng.uniform(0, 512, 16).astype(np.float32),
                "action": rng.uniform(0, 512, 2).astype(np.float32),
                "next.reward": np.array([rng.uniform()], np.float32),
                "next.success": np.array([False]),
                "next.done": np.array([i == length - 1]),
                "task": PUSHT_TASK,
            }
            if images:
                frame["observation.image"] = rng.integers(0, 256, (96, 96, 3), dtype=np.uint8)
                del frame["observation.environment_state"]
            dataset.add_frame(frame)
        dataset.save_episode()
    dataset.finalize()
    return root
