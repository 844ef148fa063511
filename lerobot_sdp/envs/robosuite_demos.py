"""Scripted demonstrations of RoboMimic's tasks, written as a LeRobotDataset v3.

    lerobot-sdp-robosuite-demos --task Lift --n-episodes 200 --root ~/data/robosuite_lift

The RoboMimic HDF5 demonstrations (proficient human teleoperation) cannot be downloaded
here, so demonstrations come from a waypoint controller with privileged access to the object
poses: above the object, down, close the gripper, lift and, for PickPlaceCan, carry over the
can's target bin, lower, open and retreat. Each episode draws its own object placement (the
task's own randomisation, seeded per episode), controller gain, grasp offset and action noise,
so the demonstrations vary; only successful episodes are kept. Frames hold the features the
``robosuite`` env type gives a policy (:mod:`lerobot_sdp.envs.robosuite_env`):

    observation.state              (9,)  eef pos + quat + gripper qpos
    observation.environment_state  (D,)  object state
    action                         (7,)  OSC_POSE delta + gripper, in [-1, 1]
    next.reward, next.success, next.done  (1,)  after the frame's action
    observation.image              (84, 84, 3) agentview (``--images``; PNG frames)

How these differ from RoboMimic's "PH" demonstrations: they are smooth, fast and unimodal
(one strategy, straight-line moves at a P-controller's pace; 46 steps per Lift episode and 189
per PickPlaceCan episode here), with Gaussian noise instead of a human's hesitations and
corrections.
"""

import argparse
import time
from pathlib import Path

import numpy as np

from lerobot_sdp.datasets.staging import outcome_and_image_features, staged_dataset
from lerobot_sdp.envs.robosuite_env import ACTION_DIM, ROBOSUITE_FPS, STATE_DIM, RobosuiteGymEnv, check_task

SCRIPTED_TASKS = ("Lift", "PickPlaceCan")


class WaypointController:
    """Proportional moves of the end effector through a task's waypoints.

    A phase ends when the end effector is within 1 cm of its waypoint (or after 60 steps, so a
    bumped object does not stall it); a gripper phase holds for 10 steps. Waypoints are read
    from the simulator's object poses, so they follow the object while it moves.
    """

    def __init__(self, task: str, env, rng: np.random.Generator, action_noise: float = 0.05):
        self.task, self.sim_env, self.rng, self.action_noise = task, env, rng, action_noise
        self.gain = rng.uniform(8.0, 14.0)  # full speed beyond 7-12 cm
        self.grasp_offset = np.array([*rng.normal(0.0, 0.004, 2), rng.uniform(-0.01, 0.005)])
        if task == "Lift":
            self.phases = ["above", "grasp", "close", "lift"]
            self.body = env.cube_body_id
        else:
            self.phases = ["above", "grasp", "close", "lift", "carry", "lower", "open", "retreat"]
            self.body = env.obj_body_id["Can"]
            self.target = env.target_bin_placements[env.object_to_id["can"]].copy()
        self.start_z = env.sim.data.body_xpos[self.body][2]
        self.phase, self.steps_in_phase = 0, 0

    def waypoint(self, eef: np.ndarray) -> tuple[np.ndarray, float]:
        """(end-effector target, gripper command: -1 open, +1 close) of the current phase."""
        name = self.phases[self.phase]
        obj = self.sim_env.sim.data.body_xpos[self.body] + self.grasp_offset
        if name in ("above", "grasp", "close"):
            return obj + [0, 0, 0.10 if name == "above" else 0.0], (1.0 if name == "close" else -1.0)
        if name == "lift":
            return np.array([eef[0], eef[1], self.start_z + (0.20 if self.task == "Lift" else 0.25)]), 1.0
        if name == "carry":
            return np.array([self.target[0], self.target[1], self.start_z + 0.25]), 1.0
        if name == "lower":
            return self.target + [0, 0, 0.15], 1.0
        if name == "open":
            return eef, -1.0
        return self.target + [0, 0, 0.30], -1.0  # retreat: RoboMimic counts a can still held as not placed

    def __call__(self, eef: np.ndarray) -> np.ndarray:
        target, gripper = self.waypoint(eef)
        action = np.zeros(ACTION_DIM)
        action[:3] = (target - eef) * self.gain + self.rng.normal(0.0, self.action_noise, 3)
        action[-1] = gripper
        self.steps_in_phase += 1
        gripper_phase = self.phases[self.phase] in ("close", "open")
        reached = np.linalg.norm(target - eef) < 0.01 if not gripper_phase else self.steps_in_phase >= 10
        if (reached or self.steps_in_phase >= 60) and self.phase < len(self.phases) - 1:
            self.phase, self.steps_in_phase = self.phase + 1, 0
        return np.clip(action, -1.0, 1.0).astype(np.float32)


def demo_features(task: str, with_images: bool) -> dict:
    spec = check_task(task)
    features = {
        "observation.state": {
            "dtype": "float32",
            "shape": (STATE_DIM,),
            "names": {
                "state": [
                    "eef_x",
                    "eef_y",
                    "eef_z",
                    "eef_qx",
                    "eef_qy",
                    "eef_qz",
                    "eef_qw",
                    "grip_l",
                    "grip_r",
                ]
            },
        },
        "observation.environment_state": {"dtype": "float32", "shape": (spec.object_dim,), "names": None},
        "action": {
            "dtype": "float32",
            "shape": (ACTION_DIM,),
            "names": {"action": ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"]},
        },
    }
    return {**features, **outcome_and_image_features((84, 84, 3) if with_images else None)}


def run_scripted_episode(env: RobosuiteGymEnv, seed: int, with_images: bool) -> tuple[list[dict], bool]:
    """One scripted episode from ``reset(seed=seed)``; returns its frames and whether it succeeded."""
    obs, _ = env.reset(seed=seed)
    controller = WaypointController(env.task, env.robosuite, np.random.default_rng(seed))
    frames = []
    for _ in range(env.episode_length):
        action = controller(obs["agent_pos"][:3].astype(np.float64))
        next_obs, reward, success, truncated, _ = env.step(action)
        frame = {
            "observation.state": obs["agent_pos"],
            "observation.environment_state": obs["environment_state"],
            "action": action,
            "next.reward": np.array([reward], np.float32),
            "next.success": np.array([success]),
            "next.done": np.array([success or truncated]),
            "task": env.task_description,
        }
        if with_images:
            frame["observation.image"] = obs["pixels"]
        frames.append(frame)
        obs = next_obs
        if success or truncated:
            return frames, success
    return frames, False


def record_demos(
    task: str,
    n_episodes: int,
    root: str | Path,
    repo_id: str | None = None,
    seed: int = 0,
    with_images: bool = False,
    overwrite: bool = False,
    max_attempts: int | None = None,
    progress: bool = True,
):
    """Write ``n_episodes`` successful scripted episodes of ``task`` to ``root``.

    Episode seeds are ``seed, seed + 1, ...``; failed ones are dropped. Stops with an error,
    leaving nothing, after ``max_attempts`` (default 3 x ``n_episodes``) without enough successes.
    Returns the dataset and the success rate of the attempts.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from tqdm import tqdm

    if task not in SCRIPTED_TASKS:
        raise ValueError(f"scripted demonstrations exist for {SCRIPTED_TASKS}, not {task!r}")
    if n_episodes < 1:
        raise ValueError(f"--n-episodes must be >= 1, got {n_episodes}")
    max_attempts = max_attempts or 3 * n_episodes
    repo_id = repo_id or f"local/robosuite_{task.lower()}"
    env = RobosuiteGymEnv(
        task, "pixels_agent_pos" if with_images else "environment_state_agent_pos", render_mode=None
    )
    kept = attempts = 0
    try:
        with staged_dataset(
            root,
            overwrite,
            repo_id=repo_id,
            fps=ROBOSUITE_FPS,
            features=demo_features(task, with_images),
            robot_type="panda",
        ) as dataset:
            bar = tqdm(total=n_episodes, unit="episode", desc=f"Scripted {task} demos", disable=not progress)
            t0 = time.perf_counter()
            while kept < n_episodes:
                if attempts >= max_attempts:
                    raise RuntimeError(
                        f"only {kept} of {attempts} scripted {task} episodes succeeded; "
                        f"{n_episodes} were asked for (max_attempts={max_attempts}). Nothing was written."
                    )
                frames, success = run_scripted_episode(env, seed + attempts, with_images)
                attempts += 1
                if success:
                    for frame in frames:
                        dataset.add_frame(frame)
                    dataset.save_episode()
                    kept += 1
                    bar.update(1)
                bar.set_postfix(
                    success_rate=f"{kept / attempts:.2f}",
                    s_per_attempt=f"{(time.perf_counter() - t0) / attempts:.1f}",
                )
            bar.close()
    finally:
        env.close()
    return LeRobotDataset(repo_id, root=Path(root).expanduser()), kept / attempts


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="lerobot-sdp-robosuite-demos",
        description="Scripted demonstrations of a RoboMimic task (robosuite) as a LeRobotDataset v3 (20 fps).",
    )
    parser.add_argument("--task", required=True, choices=SCRIPTED_TASKS)
    parser.add_argument("--n-episodes", type=int, default=200, help="successful episodes to keep")
    parser.add_argument("--root", type=Path, required=True, help="output folder of the dataset")
    parser.add_argument(
        "--repo-id", default=None, help="dataset repo id to record (default local/robosuite_<task>)"
    )
    parser.add_argument(
        "--seed", type=int, default=0, help="seed of the first episode; episode i uses seed + i"
    )
    parser.add_argument(
        "--images", action="store_true", help="also store observation.image (agentview, 84x84)"
    )
    parser.add_argument("--overwrite", action="store_true", help="replace an existing dataset at --root")
    parser.add_argument(
        "--max-attempts", type=int, default=None, help="give up after this many episodes (default 3 x n)"
    )
    args = parser.parse_args(argv)
    try:
        dataset, rate = record_demos(
            args.task,
            args.n_episodes,
            args.root,
            args.repo_id,
            args.seed,
            args.images,
            args.overwrite,
            args.max_attempts,
        )
    except (FileExistsError, ValueError, RuntimeError) as e:
        parser.exit(2, f"error: {e}\n")
    print(
        f"scripted {args.task}: success rate {rate:.2f}; wrote {dataset.num_episodes} episodes, "
        f"{dataset.num_frames} frames to {args.root}"
    )


if __name__ == "__main__":
    main()
