import os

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
