"""The robosuite env type and the scripted demonstrations (needs the `robosuite` extra, CPU, EGL)."""

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from .test_lerobot_cli import TINY_POLICY, _run

if importlib.util.find_spec("robosuite") is None:
    if os.environ.get("CI") == "true":
        raise RuntimeError("CI=true but robosuite is not installed: the README's install command installs it")
    pytest.skip(
        "robosuite is not installed (pip install '.[robosuite]' && pip install --no-deps robosuite==1.5.2)",
        allow_module_level=True,
    )

from lerobot_sdp.envs.robosuite_demos import record_demos  # noqa: E402
from lerobot_sdp.envs.robosuite_env import TASKS, RobosuiteEnv, RobosuiteGymEnv  # noqa: E402

os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.mark.parametrize("task", sorted(TASKS))
def test_env_features_match_what_the_env_returns(task):
    """The config's features (what a policy is built for) are the shapes the env returns."""
    config = RobosuiteEnv(task=task)
    env = RobosuiteGymEnv(**config.gym_kwargs | {"render_mode": None})
    obs, info = env.reset(seed=0)
    assert info == {"is_success": False}
    for key in ("agent_pos", "environment_state"):
        assert obs[key].shape == config.features[key].shape, key
        assert obs[key].dtype == np.float32 and np.isfinite(obs[key]).all()
        assert env.observation_space[key].contains(obs[key])
    assert config.features["action"].shape == env.action_space.shape == (7,)
    obs2, reward, terminated, truncated, info = env.step(np.zeros(7, np.float32))
    assert isinstance(reward, float) and not terminated and not truncated and info == {"is_success": False}
    assert not np.array_equal(obs2["agent_pos"], obs["agent_pos"])  # the arm settles under gravity comp.
    assert config.episode_length == TASKS[task].horizon == env._max_episode_steps
    env.close()


def test_seeded_reset_repeats_the_object_placement():
    env = RobosuiteGymEnv("Lift", render_mode=None)
    cube = [env.reset(seed=s)[0]["environment_state"][:3].copy() for s in (7, 7, 8)]
    assert np.array_equal(cube[0], cube[1])
    assert np.linalg.norm(cube[0][:2] - cube[2][:2]) > 1e-3


def test_horizon_truncates_and_is_success_comes_from_the_task():
    env = RobosuiteGymEnv("Lift", episode_length=5, render_mode=None)
    env.reset(seed=0)
    flags = [env.step(np.zeros(7))[2:4] for _ in range(5)]
    assert flags == [(False, False)] * 4 + [(False, True)]
    # lift the cube by hand: the task's own success check must turn on and terminate
    sim_env = env.robosuite
    env.reset(seed=0)
    z_addr = sim_env.sim.model.get_joint_qpos_addr(sim_env.cube.joints[0])[0] + 2
    sim_env.sim.data.qpos[z_addr] += 0.1
    sim_env.sim.forward()
    _, _, terminated, truncated, info = env.step(np.zeros(7))
    assert info["is_success"] and terminated and not truncated


def test_pixels_and_render_come_from_the_agentview_camera():
    env = RobosuiteGymEnv("Lift", obs_type="pixels_agent_pos")
    obs, _ = env.reset(seed=0)
    assert obs["pixels"].shape == (84, 84, 3) and obs["pixels"].dtype == np.uint8
    assert obs["pixels"].std() > 10  # a scene, not a blank frame
    assert env.render().shape == (256, 256, 3)
    assert RobosuiteEnv(obs_type="pixels_agent_pos").features["pixels"].shape == obs["pixels"].shape


@pytest.mark.slow
def test_without_a_gl_backend_rendering_fails_clearly_and_low_dim_still_runs():
    code = (
        "from lerobot_sdp.envs.robosuite_env import RobosuiteGymEnv\n"
        "RobosuiteGymEnv('Lift', render_mode=None).reset(seed=0)\n"
        "print('low-dim ok', flush=True)\n"
        "RobosuiteGymEnv('Lift')\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "MUJOCO_GL": "osmesa", "PYOPENGL_PLATFORM": "osmesa"},
    )  # no libOSMesa here
    assert "low-dim ok" in proc.stdout, proc.stderr[-3000:]
    assert proc.returncode != 0
    assert (
        "RuntimeError: robosuite could not open an offscreen OpenGL context with MUJOCO_GL='osmesa'"
        in proc.stderr
    )
    assert "lerobot-eval always renders" in proc.stderr


def test_unknown_task_and_obs_type_are_named():
    with pytest.raises(ValueError, match=r"`task` must be one of .*'Lift'.*got 'Stack'"):
        RobosuiteEnv(task="Stack")
    with pytest.raises(ValueError, match="`obs_type` must be one of"):
        RobosuiteEnv(obs_type="pixels")


@pytest.fixture(scope="module")
def lift_demos(tmp_path_factory):
    root = tmp_path_factory.mktemp("demos") / "lift"
    out = _run("lerobot-sdp-robosuite-demos", "--task", "Lift", "--n-episodes", "3", "--root", str(root))
    return root, out


@pytest.mark.slow
def test_demo_generation_writes_successful_episodes_with_the_env_features(lift_demos):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root, out = lift_demos
    assert "scripted Lift: success rate" in out and "wrote 3 episodes" in out
    assert not list(root.parent.glob(".lift.partial-*"))
    dataset = LeRobotDataset("local/robosuite_lift", root=root)
    assert dataset.num_episodes == 3 and dataset.fps == 20
    features = RobosuiteEnv(task="Lift").features
    assert dataset.features["observation.state"]["shape"] == features["agent_pos"].shape
    assert dataset.features["observation.environment_state"]["shape"] == features["environment_state"].shape
    assert dataset.features["action"]["shape"] == features["action"].shape
    ends = np.cumsum([dataset.meta.episodes[i]["length"] for i in range(3)]) - 1
    success = np.array([bool(dataset.hf_dataset[int(i)]["next.success"]) for i in range(len(dataset))])
    done = np.array([bool(dataset.hf_dataset[int(i)]["next.done"]) for i in range(len(dataset))])
    assert success[ends].all() and done[ends].all()  # every kept episode ends in the task's success
    assert success.sum() == 3 and done.sum() == 3  # and only there
    actions = np.stack([dataset.hf_dataset[int(i)]["action"] for i in range(len(dataset))])
    assert np.abs(actions).max() <= 1.0 and set(np.unique(actions[:, -1])) == {-1.0, 1.0}
    # the episodes differ (seeded placements, gains, noise)
    first = [
        np.asarray(dataset.hf_dataset[int(i)]["observation.environment_state"]) for i in (0, ends[0] + 1)
    ]
    assert not np.allclose(first[0], first[1])


@pytest.mark.slow
def test_failed_episodes_are_dropped_and_too_few_successes_leave_nothing(tmp_path, monkeypatch):
    from lerobot_sdp.envs import robosuite_demos

    real = robosuite_demos.run_scripted_episode

    def every_other_fails(env, seed, with_images):
        frames, success = real(env, seed, with_images)
        return frames, success and seed % 2 == 0

    monkeypatch.setattr(robosuite_demos, "run_scripted_episode", every_other_fails)
    dataset, rate = record_demos("Lift", 2, tmp_path / "kept", progress=False)
    assert dataset.num_episodes == 2 and rate == pytest.approx(2 / 3)
    with pytest.raises(RuntimeError, match=r"only 1 of 2 scripted Lift episodes succeeded; 2 were asked for"):
        record_demos("Lift", 2, tmp_path / "few", max_attempts=2, progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["kept"]


def test_interrupted_demo_generation_leaves_nothing(tmp_path, monkeypatch):
    from lerobot_sdp.envs import robosuite_demos

    real, calls = robosuite_demos.run_scripted_episode, []

    def interrupt_on_second(env, seed, with_images):
        calls.append(seed)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(env, seed, with_images)

    monkeypatch.setattr(robosuite_demos, "run_scripted_episode", interrupt_on_second)
    with pytest.raises(KeyboardInterrupt):
        record_demos("Lift", 3, tmp_path / "lift", progress=False)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_sdp_trains_on_demos_and_evaluates_in_robosuite(lift_demos, tmp_path):
    """lerobot-train --policy.type=sdp on the demos, then lerobot-eval --env.type=robosuite; two
    checkpoints give different arm motion (rendered videos differ), so the actions reach the env."""
    import hashlib

    root, _ = lift_demos
    out = tmp_path / "train"
    _run(
        "lerobot-train",
        "--policy.type=sdp",
        "--dataset.repo_id=local/robosuite_lift",
        f"--dataset.root={root}",
        *TINY_POLICY,
        "--steps=4",
        "--batch_size=8",
        "--num_workers=0",
        "--save_freq=2",
        "--log_freq=1",
        f"--output_dir={out}",
    )
    videos = {}
    for step in ("000002", "000004"):
        eval_dir = tmp_path / f"eval_{step}"
        _run(
            "lerobot-eval",
            f"--policy.path={out}/checkpoints/{step}/pretrained_model",
            "--env.type=robosuite",
            "--env.task=Lift",
            "--env.episode_length=16",
            "--eval.n_episodes=2",
            "--eval.batch_size=2",
            "--eval.use_async_envs=false",
            "--policy.device=cpu",
            f"--output_dir={eval_dir}",
        )
        overall = json.loads((eval_dir / "eval_info.json").read_text())["overall"]
        assert overall["n_episodes"] == 2 and overall["pc_success"] == 0.0  # 16 steps cannot lift the cube
        videos[step] = [hashlib.sha256(Path(p).read_bytes()).hexdigest() for p in overall["video_paths"]]
    assert all(a != b for a, b in zip(videos["000002"], videos["000004"], strict=True))


def test_bad_demo_arguments_are_refused_naming_them(tmp_path, capsys):
    from lerobot_sdp.envs.robosuite_demos import main

    with pytest.raises(SystemExit) as exit_info:
        main(["--task", "Lift", "--n-episodes", "0", "--root", str(tmp_path / "none")])
    assert exit_info.value.code == 2 and "--n-episodes must be >= 1, got 0" in capsys.readouterr().err
    existing = tmp_path / "existing"
    existing.mkdir()
    (existing / "keep.txt").write_text("mine")
    with pytest.raises(SystemExit) as exit_info:
        main(["--task", "Lift", "--n-episodes", "1", "--root", str(existing)])
    assert exit_info.value.code == 2 and "already exists; pass --overwrite" in capsys.readouterr().err
    assert (
        sorted(p.name for p in tmp_path.iterdir()) == ["existing"]
        and (existing / "keep.txt").read_text() == "mine"
    )
    with pytest.raises(SystemExit):
        main(["--task", "NutAssemblySquare", "--root", str(tmp_path / "nut")])
    assert "invalid choice: 'NutAssemblySquare'" in capsys.readouterr().err


@pytest.mark.parametrize(
    "recipe", sorted(Path(__file__).parent.parent.glob("configs/*_robosuite_*.json")), ids=lambda p: p.name
)
def test_robosuite_recipes_decode_to_the_env_type(recipe):
    import draccus
    from lerobot.envs.configs import EnvConfig

    section = json.loads(recipe.read_text())
    env = draccus.decode(EnvConfig, section["env"])
    task = {"lift": "Lift", "can": "PickPlaceCan"}[recipe.stem.rsplit("_", 1)[1]]
    assert isinstance(env, RobosuiteEnv) and env.task == task and env.episode_length == TASKS[task].horizon
    assert (
        section["dataset"]["repo_id"] == f"local/robosuite_{task.lower()}"
    )  # lerobot-sdp-robosuite-demos' default
    assert section["eval"]["use_async_envs"] is False
    # the SDP recipes train SDP's defaults, as docs/robosuite.md measured them
    if section["policy"]["type"] == "sdp":
        from lerobot_sdp.configuration_sdp import SpikingDiffusionConfig

        levers = ("threshold_stagger", "norm_over_time", "condition_skip")
        assert {k: section["policy"].get(k, getattr(SpikingDiffusionConfig, k)) for k in levers} == {
            k: getattr(SpikingDiffusionConfig, k) for k in levers
        }
