"""Convert Chi et al.'s Push-T replay zarr (``pusht_cchi_v7_replay.zarr``) into a LeRobotDataset v3.

    lerobot-sdp-convert-pusht ../shared/data/pusht/pusht_cchi_v7_replay.zarr \\
        --repo-id local/pusht_keypoints --root ~/data/pusht_keypoints [--images] [--overwrite]

Features are named and shaped as LeRobot's Push-T env feeds a policy. Every recorded state
is replayed into gym-pusht and the env's own observation is stored, so training inputs and
``lerobot-eval`` inputs come from one code path (see :func:`replay_recorded_state` for why
the block pose is set after ``reset(options={"reset_to_state": state})``):

    observation.state              (2,)  agent position (the env's ``agent_pos``)
    observation.environment_state  (16,) the 8 block keypoints gym-pusht computes at that state
                                         (without ``--images``)
    action                         (2,)  commanded agent target
    next.reward                    (1,)  clip(coverage / 0.95, 0, 1) after the frame's action, from
                                         gym-pusht's step from the replayed state, as lerobot-eval sees it
    next.success                   (1,)  coverage > 0.95 after the action
    next.done                      (1,)  True on each episode's last frame
    observation.image              (96, 96, 3) from ``data/img`` (``--images``; stored as PNG frames)

With ``--images`` the dataset is LeRobot's image Push-T (``lerobot/pusht``): the camera frame and
the agent position, what ``--env.obs_type=pixels_agent_pos`` gives a policy, and no keypoints,
which that env does not provide.

The dataset is written to a temporary folder beside ``root`` and moved into place only when
complete, so an error never leaves a half-written dataset.
"""

import argparse
import time
from pathlib import Path

import numpy as np

from lerobot_sdp.datasets.staging import (
    OutputFolderError,
    check_output_folder,
    outcome_and_image_features,
    staged_dataset,
)

PUSHT_FPS = 10
PUSHT_TASK = "Push the T-shaped block onto the T-shaped target."
REQUIRED_ARRAYS = ("data/state", "data/action", "meta/episode_ends")
IMAGE_ARRAY = "data/img"


class PushTConversionError(ValueError):
    """The zarr cannot be converted; the message names the array and the index."""


def pusht_features(with_images: bool) -> dict:
    """Keypoint Push-T's features, or with images image Push-T's (frame and agent position)."""
    features = {
        "observation.state": {"dtype": "float32", "shape": (2,), "names": {"axes": ["x", "y"]}},
        "action": {"dtype": "float32", "shape": (2,), "names": {"axes": ["x", "y"]}},
    }
    if not with_images:
        features["observation.environment_state"] = {
            "dtype": "float32",
            "shape": (16,),
            "names": {"keypoints": [f"{axis}{i}" for i in range(8) for axis in ("x", "y")]},
        }
    return {**features, **outcome_and_image_features((96, 96, 3) if with_images else None)}


def load_and_validate(zarr_path: Path, with_images: bool, max_episodes: int | None = None) -> dict:
    """Read the arrays and check them before anything is written."""
    import zarr

    zarr_path = Path(zarr_path)
    if not zarr_path.exists():
        raise PushTConversionError(f"{zarr_path}: no such zarr store")
    try:
        root = zarr.open_group(str(zarr_path), mode="r")
    except Exception as e:  # not a zarr group, or unreadable metadata
        raise PushTConversionError(f"{zarr_path}: not a readable zarr group ({type(e).__name__}: {e})") from e
    if max_episodes is not None and max_episodes < 1:
        raise PushTConversionError(f"--max-episodes must be >= 1, got {max_episodes}")
    names = REQUIRED_ARRAYS + ((IMAGE_ARRAY,) if with_images else ())
    for name in names:
        try:
            root[name]
        except KeyError:
            raise PushTConversionError(f"{zarr_path}: missing array `{name}`") from None

    ends = np.asarray(_read(root, "meta/episode_ends", slice(None)), dtype=np.int64)
    n_frames = root["data/state"].shape[0]
    if ends.ndim != 1 or len(ends) == 0:
        raise PushTConversionError(
            f"`meta/episode_ends` must be a non-empty 1-D array, got shape {ends.shape}"
        )
    for name in names[:2] + names[3:]:
        if root[name].shape[0] != n_frames:
            raise PushTConversionError(
                f"`{name}` has {root[name].shape[0]} frames but `data/state` has {n_frames}"
            )
    starts = np.concatenate([[0], ends[:-1]])
    for i, (start, end) in enumerate(zip(starts, ends, strict=True)):
        if not start < end <= n_frames:
            raise PushTConversionError(
                f"`meta/episode_ends`[{i}] = {end} is out of range: episodes must be non-empty, "
                f"increasing and end at most at {n_frames} (previous end {start})"
            )
    if max_episodes is not None:
        ends = ends[:max_episodes]
    n_used = int(ends[-1])
    arrays = {"episode_ends": ends}
    for key, name in (("state", "data/state"), ("action", "data/action")):
        values = np.asarray(_read(root, name, slice(0, n_used)), dtype=np.float64)
        bad = np.argwhere(~np.isfinite(values))
        if len(bad):
            raise PushTConversionError(
                f"`{name}` has a non-finite value (NaN or inf) at index {tuple(int(v) for v in bad[0])}"
            )
        arrays[key] = values
    if root["data/state"].shape[1:] != (5,) or root["data/action"].shape[1:] != (2,):
        raise PushTConversionError(
            f"expected `data/state` (N, 5) and `data/action` (N, 2), got {root['data/state'].shape} "
            f"and {root['data/action'].shape}"
        )
    if with_images:
        arrays["img"] = root  # images are read lazily, episode by episode
    return arrays


def _read(root, name: str, rows: slice) -> np.ndarray:
    try:
        return root[name][rows]
    except Exception as e:  # a corrupt or missing chunk: say which array
        raise PushTConversionError(f"cannot read array `{name}` ({type(e).__name__}: {e})") from e


def replay_recorded_state(pusht, state: np.ndarray) -> tuple[dict, float]:
    """Put the gym-pusht env (unwrapped) at a recorded state; return its observation and coverage.

    ``reset(options={"reset_to_state": state})`` sets the block's position before its angle
    (gym-pusht's legacy order). pymunk rotates a body about its centre of gravity, which for the
    T is 45 px from the body origin, so that order leaves the block up to 90 px away from the
    recorded pose. Replaying frame i and stepping its action lands the block a median 34 px from
    frame i+1 in legacy order and 1.1 px with the angle set first (200 frames of the 206
    demonstrations, ``python -m benchmarks.research.pusht_replay_check``; ``tests/test_convert_pusht.py`` checks
    it). So after the reset (which also places the agent) the recorded block pose is set angle
    first, then position.
    """
    pusht.reset(options={"reset_to_state": state})
    pusht.block.angle = float(state[4])
    pusht.block.position = (float(state[2]), float(state[3]))
    return pusht.get_obs(), pusht._get_coverage()


def convert_pusht(
    zarr_path: str | Path,
    repo_id: str,
    root: str | Path,
    with_images: bool = False,
    overwrite: bool = False,
    max_episodes: int | None = None,
    progress: bool = True,
):
    """Write the Push-T demonstrations as a LeRobotDataset at ``root``; returns the loaded dataset."""
    import gym_pusht  # noqa: F401  (registers gym_pusht/PushT-v0)
    import gymnasium as gym
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from tqdm import tqdm

    root = check_output_folder(root, overwrite, inputs=[zarr_path])  # before the slow part
    arrays = load_and_validate(Path(zarr_path), with_images, max_episodes)

    env = gym.make("gym_pusht/PushT-v0", obs_type="environment_state_agent_pos")
    pusht = env.unwrapped
    try:
        with staged_dataset(
            root,
            overwrite,
            inputs=[zarr_path],
            repo_id=repo_id,
            fps=PUSHT_FPS,
            features=pusht_features(with_images),
            robot_type="2d pointer",
        ) as dataset:
            ends = arrays["episode_ends"]
            starts = np.concatenate([[0], ends[:-1]])
            t0, n_done = time.perf_counter(), 0
            bar = tqdm(total=len(ends), unit="episode", desc="Converting Push-T", disable=not progress)
            for start, end in zip(starts, ends, strict=True):
                images = (
                    np.asarray(_read(arrays["img"], IMAGE_ARRAY, slice(start, end))) if with_images else None
                )
                for i in range(start, end):
                    obs, _ = replay_recorded_state(pusht, arrays["state"][i])
                    # next.* are what env.step(action) returns, as LeRobot's `next.` prefix and
                    # lerobot-eval mean: the reward after frame i's action, not at frame i's state
                    _, reward, _, _, info = pusht.step(arrays["action"][i])
                    frame = {
                        "observation.state": obs["agent_pos"].astype(np.float32),
                        "action": arrays["action"][i].astype(np.float32),
                        "next.reward": np.array([reward], np.float32),
                        "next.success": np.array([info["is_success"]]),
                        "next.done": np.array([i == end - 1]),
                        "task": PUSHT_TASK,
                    }
                    if with_images:
                        frame["observation.image"] = np.clip(images[i - start], 0, 255).astype(np.uint8)
                    else:
                        frame["observation.environment_state"] = obs["environment_state"].astype(np.float32)
                    dataset.add_frame(frame)
                dataset.save_episode()
                n_done += end - start
                bar.update(1)
                bar.set_postfix(frames=n_done, fps=f"{n_done / (time.perf_counter() - t0):.0f}")
            bar.close()
    finally:
        env.close()
    return LeRobotDataset(repo_id, root=root)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="lerobot-sdp-convert-pusht",
        description="Convert Chi et al.'s Push-T replay zarr into a LeRobotDataset v3 (10 fps).",
    )
    parser.add_argument("zarr", type=Path, help="path to pusht_cchi_v7_replay.zarr")
    parser.add_argument("--repo-id", default="local/pusht_keypoints", help="dataset repo id to record")
    parser.add_argument("--root", type=Path, required=True, help="output folder of the dataset")
    parser.add_argument("--images", action="store_true", help="also store observation.image (96x96x3)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing dataset at --root")
    parser.add_argument("--max-episodes", type=int, default=None, help="convert only the first N episodes")
    args = parser.parse_args(argv)
    try:
        dataset = convert_pusht(
            args.zarr, args.repo_id, args.root, args.images, args.overwrite, args.max_episodes
        )
    except (PushTConversionError, FileExistsError, OutputFolderError) as e:
        parser.exit(2, f"error: {e}\n")
    print(f"wrote {dataset.num_episodes} episodes, {dataset.num_frames} frames to {args.root}")


if __name__ == "__main__":
    main()
