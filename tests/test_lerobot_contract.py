"""LeRobot's contract for a policy, in-process: its generic policy test's flow, run for ``sdp``.

LeRobot's ``tests/policies/test_policies.py`` builds a policy from a dataset, calls ``forward`` on a
raw (unnormalized) dataloader batch and ``select_action`` on a raw env observation, steps the env,
and saves and loads it. The same flow here, on a local dataset shaped like ``lerobot/pusht``; and a
rollout through LeRobot's own ``rollout`` of a policy whose demonstrations held one state dimension
still, which that dimension then leaves at run time.
"""

import logging
from copy import deepcopy

import numpy as np
import torch
from lerobot.configs.default import DatasetConfig
from lerobot.configs.train import TrainPipelineConfig
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.datasets import make_dataset
from lerobot.envs.factory import make_env, make_env_config, make_env_pre_post_processors
from lerobot.envs.utils import close_envs, preprocess_observation
from lerobot.policies.factory import (
    get_policy_class,
    make_policy,
    make_policy_config,
    make_pre_post_processors,
)
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.scripts.lerobot_eval import rollout

from lerobot_sdp import SpikingDiffusionPolicy

from .conftest import make_tiny_pusht_dataset


def _single_env(envs):
    suite = next(iter(envs))
    return envs[suite][next(iter(envs[suite]))]


def test_lerobots_generic_policy_flow_runs_for_sdp(tmp_path):
    """LeRobot v0.6.1's ``test_policy`` with ``sdp`` and its defaults: image Push-T, raw tensors."""
    root = make_tiny_pusht_dataset(tmp_path / "pusht", images=True)
    cfg = TrainPipelineConfig(
        dataset=DatasetConfig(repo_id="local/pusht", root=str(root), episodes=[0]),
        policy=make_policy_config("sdp", push_to_hub=False, device="cpu"),
        env=make_env_config("pusht"),
    )
    cfg.validate()
    dataset = make_dataset(cfg)
    make_pre_post_processors(cfg.policy, None)  # without statistics, as LeRobot's test builds them
    policy = make_policy(cfg.policy, ds_meta=dataset.meta)
    assert isinstance(policy, PreTrainedPolicy) and isinstance(policy, SpikingDiffusionPolicy)

    loader = torch.utils.data.DataLoader(dataset, batch_size=2, shuffle=True, drop_last=True)
    batch = next(iter(loader))
    assert batch["observation.state"].abs().max() > 1.5  # raw pixels, not normalized
    batch_ = deepcopy(batch)
    loss, _ = policy.forward(batch)
    assert torch.isfinite(loss)
    assert set(batch) == set(batch_)
    assert all(
        torch.equal(batch[k], batch_[k]) if isinstance(batch[k], torch.Tensor) else batch[k] == batch_[k]
        for k in batch
    )

    policy.reset()
    envs = make_env(cfg.env, n_envs=2)
    try:
        env = _single_env(envs)
        observation, _ = env.reset(seed=cfg.seed)
        observation = preprocess_observation(observation)
        observation_ = deepcopy(observation)
        with torch.inference_mode():
            action = policy.select_action(observation).cpu().numpy()
        assert all(torch.equal(observation[k], observation_[k]) for k in observation)
        assert action.shape == (2, 2) and np.isfinite(action).all()
        env.step(action)
    finally:
        close_envs(envs)

    policy.save_pretrained(tmp_path / "saved")
    loaded = SpikingDiffusionPolicy.from_pretrained(tmp_path / "saved", config=cfg.policy)
    torch.testing.assert_close(list(policy.parameters()), list(loaded.parameters()), rtol=0, atol=0)


def test_sdp_builds_with_its_defaults_for_a_six_joint_arm_with_a_camera():
    """LeRobot's ``test_policy_defaults`` and ``test_get_policy_and_config_classes`` for ``sdp``."""
    policy_cls = get_policy_class("sdp")
    cfg = make_policy_config("sdp")
    assert policy_cls.name == "sdp" and isinstance(cfg, policy_cls.config_class)
    cfg.input_features = {
        "observation.images.laptop": PolicyFeature(FeatureType.VISUAL, (3, 84, 84)),
        "observation.state": PolicyFeature(FeatureType.STATE, (6,)),
    }
    cfg.output_features = {"action": PolicyFeature(FeatureType.ACTION, (6,))}
    policy = policy_cls(cfg)
    batch = {
        "observation.images.laptop": torch.rand(1, 3, 84, 84),
        "observation.state": torch.randn(1, 6) * 50,  # raw joint angles in degrees
    }
    policy.eval()
    assert policy.select_action(batch).shape == (1, 6)


def test_a_policy_whose_demos_held_a_state_dimension_still_rolls_out_to_the_end(tmp_path, caplog):
    """The demonstrations hold the agent's y within 0.002 px of 100; in gym-pusht it moves, so it
    normalizes to thousands. The rollout runs every step to the end, with one warning."""
    root = make_tiny_pusht_dataset(tmp_path / "still", still_state_dim=1)
    cfg = TrainPipelineConfig(
        dataset=DatasetConfig(repo_id="local/still", root=str(root)),
        policy=make_policy_config(
            "sdp",
            push_to_hub=False,
            device="cpu",
            down_dims=(16, 32, 64),
            diffusion_step_embed_dim=16,
            num_inference_steps=2,
        ),
        env=make_env_config("pusht", obs_type="environment_state_agent_pos", episode_length=24),
    )
    cfg.validate()
    dataset = make_dataset(cfg)
    policy = make_policy(cfg.policy, ds_meta=dataset.meta)
    preprocessor, postprocessor = make_pre_post_processors(cfg.policy, dataset_stats=dataset.meta.stats)
    optimizer = torch.optim.Adam(policy.get_optim_params(), lr=1e-3)
    policy.train()
    for batch in torch.utils.data.DataLoader(dataset, batch_size=8, shuffle=True, drop_last=True):
        loss, _ = policy.forward(preprocessor(batch))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    policy.eval()

    envs = make_env(cfg.env, n_envs=2)
    env_pre, env_post = make_env_pre_post_processors(cfg.env, cfg.policy)
    try:
        with caplog.at_level(logging.WARNING, logger="lerobot_sdp.processor_sdp"):
            result = rollout(
                _single_env(envs), policy, env_pre, env_post, preprocessor, postprocessor, seeds=[0, 1]
            )
    finally:
        close_envs(envs)
    assert result["action"].shape == (2, 24, 2) and torch.isfinite(result["action"]).all()
    assert result["done"][:, -1].all()  # both episodes ran to their end
    warnings = [r.getMessage() for r in caplog.records if "extrapolates" in r.getMessage()]
    assert len(warnings) == 1 and warnings[0].startswith("`observation.state` is ")
