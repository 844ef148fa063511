"""RoboMimic's tasks through robosuite as a LeRobot env type (the paper's Table I manipulation tasks).

    lerobot-eval --policy.path=... --env.type=robosuite --env.task=Lift \\
        --eval.n_episodes=50 --eval.batch_size=10 --eval.use_async_envs=false

Observations are RoboMimic's low-dim ones, under the keys LeRobot's env utilities map to
policy features (``lerobot.envs.utils.preprocess_observation``):

    agent_pos          -> observation.state              (9,)  eef pos (3) + eef quat (4) + gripper qpos (2)
    environment_state  -> observation.environment_state  (D,)  the task's object state (robosuite's "object-state")
    pixels             -> observation.image              (H, W, 3) agentview, with obs_type="pixels_agent_pos"

Actions are robosuite's default Panda controller, OSC_POSE with delta input (RoboMimic's):
(dx, dy, dz, droll, dpitch, dyaw, gripper) in [-1, 1]. An episode terminates on the task's
success (``info["is_success"]``, so ``pc_success`` is RoboMimic's success rate) and is
truncated at RoboMimic's horizon. robosuite is an optional dependency (README "Install"); it
is imported when an env is made, not when the config is parsed.
"""

import os
from dataclasses import dataclass, field
from typing import NamedTuple

import gymnasium as gym
import numpy as np
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_IMAGE, OBS_STATE

ROBOSUITE_FPS = 20  # RoboMimic's control frequency
STATE_DIM = 9
ACTION_DIM = 7
OBS_TYPES = ("environment_state_agent_pos", "pixels_agent_pos")


class Task(NamedTuple):
    horizon: int  # RoboMimic's rollout horizon (Chi et al.'s max_steps)
    object_dim: int  # size of robosuite's "object-state" observation
    description: str


# Single-arm RoboMimic tasks on the Panda; TwoArmTransport needs two arms and is not offered.
TASKS = {
    "Lift": Task(400, 10, "Lift the cube."),
    "PickPlaceCan": Task(400, 14, "Put the can into its bin."),
    "NutAssemblySquare": Task(400, 14, "Put the square nut onto its peg."),
    "ToolHang": Task(700, 44, "Hang the tool on the stand."),
}


def check_task(task: str | None) -> Task:
    if task not in TASKS:
        raise ValueError(
            f"`task` must be one of {sorted(TASKS)} (robosuite names of RoboMimic's tasks), got {task!r}."
        )
    return TASKS[task]


def import_robosuite():
    """robosuite, with EGL as the default offscreen GL backend (osmesa is rarely installed)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        import robosuite
    except ModuleNotFoundError as e:  # robosuite or one of its requirements
        raise ModuleNotFoundError(
            f"the robosuite env needs `{e.name}`: pip install 'lerobot_policy_sdp[robosuite]' "
            "&& pip install --no-deps robosuite==1.5.2 (README, Install)"
        ) from e
    return robosuite


def make_robosuite(task: str, offscreen: bool):
    """A robosuite env for ``task`` with RoboMimic's settings (Panda, OSC_POSE delta, 20 Hz)."""
    suite = import_robosuite()
    try:
        return suite.make(
            task,
            robots="Panda",
            has_renderer=False,
            has_offscreen_renderer=offscreen,
            use_camera_obs=False,  # images are rendered on demand, once per step, in the size asked for
            use_object_obs=True,
            reward_shaping=False,  # sparse: 1 on success, so avg_max_reward is the success rate too
            control_freq=ROBOSUITE_FPS,
            ignore_done=True,  # the gym wrapper owns the horizon
            hard_reset=False,  # keep the compiled MuJoCo model between episodes instead of rebuilding it
        )
    except Exception as e:
        gl_error = type(e).__module__.startswith("OpenGL") or "GL" in str(e) or "GL" in type(e).__name__
        if offscreen and gl_error:
            raise RuntimeError(
                f"robosuite could not open an offscreen OpenGL context with MUJOCO_GL="
                f"{os.environ.get('MUJOCO_GL')!r} ({type(e).__name__}: {e}). Rendering needs EGL "
                "(MUJOCO_GL=egl, with libEGL from the GPU driver or Mesa). lerobot-eval always renders "
                "its first episodes into videos, so it needs one; without a GL backend, the demonstrations "
                "(lerobot-sdp-robosuite-demos), training, and RobosuiteGymEnv(render_mode=None) with low-dim "
                "observations still run."
            ) from e
        raise


def reseed(env, seed: int) -> None:
    """Reseed robosuite's object placement (its samplers keep the generator they were built with)."""
    rng = np.random.default_rng(seed)
    env.rng = rng
    samplers = [env.placement_initializer]
    while samplers:
        sampler = samplers.pop()
        if sampler is None:
            continue
        sampler.rng = rng
        samplers.extend(getattr(sampler, "samplers", {}).values())


def low_dim_observation(obs: dict) -> dict[str, np.ndarray]:
    """RoboMimic's low-dim observation from a robosuite observation dict."""
    agent_pos = np.concatenate([obs["robot0_eef_pos"], obs["robot0_eef_quat"], obs["robot0_gripper_qpos"]])
    return {
        "agent_pos": agent_pos.astype(np.float32),
        "environment_state": np.asarray(obs["object-state"], dtype=np.float32),
    }


class RobosuiteGymEnv(gym.Env):
    """A robosuite task as a gymnasium env with LeRobot's observation keys."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": ROBOSUITE_FPS}

    def __init__(
        self,
        task: str = "Lift",
        obs_type: str = "environment_state_agent_pos",
        episode_length: int | None = None,
        render_mode: str | None = "rgb_array",
        observation_height: int = 84,
        observation_width: int = 84,
        visualization_height: int = 256,
        visualization_width: int = 256,
        camera: str = "agentview",
    ):
        spec = check_task(task)
        if obs_type not in OBS_TYPES:
            raise ValueError(f"`obs_type` must be one of {OBS_TYPES}, got {obs_type!r}.")
        self.task, self.obs_type, self.render_mode, self.camera = task, obs_type, render_mode, camera
        self.episode_length = episode_length or spec.horizon
        self._max_episode_steps = self.episode_length  # what lerobot-eval reads (gym's TimeLimit name)
        self.task_description = spec.description
        self.image_size = (observation_height, observation_width)
        self.visualization_size = (visualization_height, visualization_width)
        self.robosuite = make_robosuite(
            task, offscreen=render_mode is not None or obs_type == "pixels_agent_pos"
        )
        spaces = {
            "agent_pos": gym.spaces.Box(-np.inf, np.inf, (STATE_DIM,), np.float32),
            "environment_state": gym.spaces.Box(-np.inf, np.inf, (spec.object_dim,), np.float32),
        }
        if obs_type == "pixels_agent_pos":
            spaces["pixels"] = gym.spaces.Box(0, 255, (*self.image_size, 3), np.uint8)
        self.observation_space = gym.spaces.Dict(spaces)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)
        self._steps = 0

    def _render_camera(self, height: int, width: int) -> np.ndarray:
        frame = self.robosuite.sim.render(width=width, height=height, camera_name=self.camera)
        return np.ascontiguousarray(frame[::-1])  # OpenGL's rows run bottom-up

    def _observation(self, obs: dict) -> dict[str, np.ndarray]:
        out = low_dim_observation(obs)
        if self.obs_type == "pixels_agent_pos":
            out["pixels"] = self._render_camera(*self.image_size)
        return out

    def reset(self, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            reseed(self.robosuite, seed)
        self._steps = 0
        return self._observation(self.robosuite.reset()), {"is_success": False}

    def step(self, action: np.ndarray):
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (ACTION_DIM,) or not np.isfinite(action).all():
            raise ValueError(
                f"robosuite {self.task}: action must be {ACTION_DIM} finite values, got {action!r}"
            )
        obs, reward, _, _ = self.robosuite.step(np.clip(action, -1.0, 1.0))
        self._steps += 1
        success = bool(self.robosuite._check_success())
        truncated = self._steps >= self.episode_length and not success
        return self._observation(obs), float(reward), success, truncated, {"is_success": success}

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            return None
        return self._render_camera(*self.visualization_size)

    def close(self):
        self.robosuite.close()


@EnvConfig.register_subclass("robosuite")
@dataclass
class RobosuiteEnv(EnvConfig):
    """``--env.type=robosuite``: a RoboMimic task (``--env.task``, robosuite's name) on the Panda.

    ``episode_length`` None takes RoboMimic's horizon for the task (400 for Lift, PickPlaceCan
    and NutAssemblySquare, 700 for ToolHang). ``obs_type="pixels_agent_pos"`` adds the agentview
    image (``observation_height`` x ``observation_width``) to the low-dim state.
    """

    task: str | None = "Lift"
    fps: int = ROBOSUITE_FPS
    episode_length: int | None = None
    obs_type: str = "environment_state_agent_pos"
    render_mode: str | None = "rgb_array"
    observation_height: int = 84
    observation_width: int = 84
    visualization_height: int = 256
    visualization_width: int = 256
    features: dict[str, PolicyFeature] = field(
        default_factory=lambda: {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIM,)),
        }
    )
    features_map: dict[str, str] = field(
        default_factory=lambda: {
            ACTION: ACTION,
            "agent_pos": OBS_STATE,
            "environment_state": OBS_ENV_STATE,
            "pixels": OBS_IMAGE,
        }
    )

    def __post_init__(self):
        spec = check_task(self.task)
        if self.obs_type not in OBS_TYPES:
            raise ValueError(f"`obs_type` must be one of {OBS_TYPES}, got {self.obs_type!r}.")
        if self.episode_length is None:
            self.episode_length = spec.horizon
        self.features["environment_state"] = PolicyFeature(type=FeatureType.ENV, shape=(spec.object_dim,))
        if self.obs_type == "pixels_agent_pos":
            self.features["pixels"] = PolicyFeature(
                type=FeatureType.VISUAL, shape=(self.observation_height, self.observation_width, 3)
            )

    @property
    def package_name(self) -> str:
        return "lerobot_sdp.envs.robosuite_env"  # imported by LeRobot's create_envs if the gym id is missing

    @property
    def gym_id(self) -> str:
        return f"{GYM_NAMESPACE}/{self.task}"

    @property
    def gym_kwargs(self) -> dict:
        return {
            "task": self.task,
            "obs_type": self.obs_type,
            "episode_length": self.episode_length,
            "render_mode": self.render_mode,
            "observation_height": self.observation_height,
            "observation_width": self.observation_width,
            "visualization_height": self.visualization_height,
            "visualization_width": self.visualization_width,
        }


# Registered gym ids, so LeRobot's own EnvConfig.create_envs (gym.make, vector env, autoreset) builds them.
GYM_NAMESPACE = "lerobot_sdp_robosuite"
for _task in TASKS:
    if f"{GYM_NAMESPACE}/{_task}" not in gym.registry:
        gym.register(f"{GYM_NAMESPACE}/{_task}", entry_point=RobosuiteGymEnv, kwargs={"task": _task})
