"""How well recorded Push-T states replay into gym-pusht: legacy reset order vs the converter's.

    python -m benchmarks.research.pusht_replay_check [ZARR] [--frames 200]

For random frames i where the block moves, put the env at state i, step action i, and measure how
far the block lands from recorded state i+1 (pixels), once with ``reset(options={"reset_to_state"})``
alone (position set before angle) and once with ``lerobot_sdp.datasets.pusht.replay_recorded_state``.
"""

import argparse

import gym_pusht  # noqa: F401
import gymnasium as gym
import numpy as np
import zarr

from lerobot_sdp.datasets.pusht import replay_recorded_state


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("zarr", nargs="?", default="../shared/data/pusht/pusht_cchi_v7_replay.zarr")
    parser.add_argument("--frames", type=int, default=200)
    args = parser.parse_args()
    root = zarr.open_group(args.zarr, mode="r")
    state, action = root["data/state"][:], root["data/action"][:]
    last = set(root["meta/episode_ends"][:] - 1)
    rng = np.random.default_rng(0)
    candidates = [i for i in rng.permutation(len(state) - 1) if i not in last]
    moving = [i for i in candidates if np.abs(state[i + 1, 2:4] - state[i, 2:4]).sum() > 0.5][: args.frames]
    pusht = gym.make("gym_pusht/PushT-v0", obs_type="state").unwrapped
    errors = {"reset_to_state (legacy order)": [], "replay_recorded_state": []}
    for i in moving:
        pusht.reset(options={"reset_to_state": state[i]})
        errors["reset_to_state (legacy order)"].append(
            np.linalg.norm(pusht.step(action[i])[0][2:4] - state[i + 1, 2:4])
        )
        replay_recorded_state(pusht, state[i])
        errors["replay_recorded_state"].append(
            np.linalg.norm(pusht.step(action[i])[0][2:4] - state[i + 1, 2:4])
        )
    for name, e in errors.items():
        print(
            f"{name:<32} block position error after one step over {len(e)} frames: "
            f"median {np.median(e):.2f} px, 90th percentile {np.percentile(e, 90):.2f} px"
        )


if __name__ == "__main__":
    main()
