"""The Push-T zarr -> LeRobotDataset converter: real data (../shared) and broken zarrs written here."""

import numpy as np
import pytest
import zarr
from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

from lerobot_sdp.datasets.pusht import PushTConversionError, convert_pusht, main, replay_recorded_state


def _write_zarr(path, n_episodes=2, length=12, images=False, **overrides):
    """A small Push-T-shaped replay zarr; overrides replace (or with None, drop) arrays."""
    rng = np.random.default_rng(0)
    n = n_episodes * length
    state = np.column_stack([rng.uniform(100, 400, (n, 4)), rng.uniform(-np.pi, np.pi, n)])
    arrays = {
        "data/state": state.astype(np.float32),
        "data/action": rng.uniform(100, 400, (n, 2)).astype(np.float32),
        "meta/episode_ends": np.arange(1, n_episodes + 1, dtype=np.int64) * length,
    }
    if images:
        arrays["data/img"] = rng.uniform(0, 255, (n, 96, 96, 3)).astype(np.float32)
    arrays.update(overrides)
    root = zarr.open_group(str(path), mode="w", zarr_format=2)
    for name, value in arrays.items():
        if value is not None:
            root.create_array(name, data=value)
    return path


def test_converts_a_written_zarr_and_loads(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    src = _write_zarr(tmp_path / "src.zarr", images=True)
    dataset = convert_pusht(src, "local/tiny", tmp_path / "out", with_images=True, progress=False)
    assert (dataset.num_episodes, dataset.num_frames) == (2, 24)
    reloaded = LeRobotDataset("local/tiny", root=tmp_path / "out")
    item = reloaded[11]
    # image Push-T, as lerobot/pusht and gym-pusht's pixels_agent_pos: no keypoints
    assert "observation.environment_state" not in item
    assert item["observation.image"].shape == (3, 96, 96) and item["observation.state"].shape == (2,)
    assert bool(item["next.done"]) and not bool(reloaded[10]["next.done"])
    assert list(tmp_path.glob(".out.partial-*")) == []


@pytest.mark.parametrize(
    "overrides, match",
    [
        ({"data/action": None}, r"missing array `data/action`"),
        (
            {"data/action": np.zeros((23, 2), np.float32)},
            r"`data/action` has 23 frames but `data/state` has 24",
        ),
        ({"meta/episode_ends": np.array([12, 30])}, r"episode_ends`\[1\] = 30 is out of range"),
        ({"meta/episode_ends": np.array([12, 12, 24])}, r"episode_ends`\[1\] = 12 is out of range"),
    ],
)
def test_bad_zarr_is_refused_naming_array_and_index(tmp_path, overrides, match):
    src = _write_zarr(tmp_path / "bad.zarr", **overrides)
    with pytest.raises(PushTConversionError, match=match):
        convert_pusht(src, "local/bad", tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists()


def test_nan_is_refused_with_its_index(tmp_path):
    src = _write_zarr(tmp_path / "nan.zarr")
    root = zarr.open_group(str(src), mode="r+")
    state = root["data/state"][:]
    state[17, 3] = np.nan
    root["data/state"][:] = state
    with pytest.raises(PushTConversionError, match=r"`data/state` has a non-finite value .* index \(17, 3\)"):
        convert_pusht(src, "local/nan", tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists()


def test_missing_images_array_is_named(tmp_path):
    src = _write_zarr(tmp_path / "noimg.zarr")
    with pytest.raises(PushTConversionError, match="missing array `data/img`"):
        convert_pusht(src, "local/noimg", tmp_path / "out", with_images=True, progress=False)


def test_failure_while_writing_leaves_nothing_behind(tmp_path):
    # Images of the wrong shape pass validation (they are read lazily) and fail in add_frame,
    # after the first frames have been written to the staging folder.
    src = _write_zarr(tmp_path / "img.zarr", images=True)
    root = zarr.open_group(str(src), mode="r+")
    del root["data/img"]
    root.create_array("data/img", data=np.zeros((24, 96, 96, 4), np.float32))
    with pytest.raises(Exception, match="observation.image"):
        convert_pusht(src, "local/img", tmp_path / "out", with_images=True, progress=False)
    assert not (tmp_path / "out").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["img.zarr"]


def test_existing_dataset_is_not_overwritten_unless_asked(tmp_path, capsys):
    src = _write_zarr(tmp_path / "src.zarr")
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    with pytest.raises(SystemExit) as exit_info:
        main([str(src), "--root", str(out)])
    assert exit_info.value.code == 2
    assert "already exists" in capsys.readouterr().err
    assert (out / "keep.txt").read_text() == "mine"
    # --overwrite replaces a dataset, never a folder of something else
    with pytest.raises(SystemExit):
        main([str(src), "--root", str(out), "--overwrite"])
    assert "is not a LeRobotDataset" in capsys.readouterr().err
    assert (out / "keep.txt").read_text() == "mine"
    dataset = tmp_path / "dataset"
    main([str(src), "--root", str(dataset), "--repo-id", "local/x", "--max-episodes", "1"])
    main([str(src), "--root", str(dataset), "--overwrite", "--repo-id", "local/x"])
    assert LeRobotDatasetMetadata("local/x", root=dataset).total_episodes == 2


@pytest.mark.parametrize("where", ["the input", "inside the input", "around the input"])
def test_an_output_that_overlaps_the_input_is_refused_and_the_input_kept(tmp_path, capsys, where):
    src = _write_zarr(tmp_path / "data" / "src.zarr")
    before = sorted(p.relative_to(src) for p in src.rglob("*"))
    root = {"the input": src, "inside the input": src / "out", "around the input": tmp_path / "data"}[where]
    with pytest.raises(SystemExit) as exit_info:
        main([str(src), "--root", str(root), "--overwrite"])
    assert exit_info.value.code == 2
    assert f"overlaps the input {src}" in capsys.readouterr().err
    assert sorted(p.relative_to(src) for p in src.rglob("*")) == before
    assert list(tmp_path.rglob(".*partial*")) == []


def test_an_output_that_cannot_be_written_is_named(tmp_path, capsys):
    src = _write_zarr(tmp_path / "src.zarr")
    (tmp_path / "a_file").write_text("x")
    with pytest.raises(SystemExit):
        main([str(src), "--root", str(tmp_path / "a_file" / "out")])
    err = capsys.readouterr().err
    assert f"cannot write {tmp_path / 'a_file' / 'out'}" in err and "is a file" in err
    assert "partial" not in err


def test_real_pusht_episodes_match_gym_pusht_observations(tmp_path, require_shared_data):
    import gym_pusht  # noqa: F401
    import gymnasium as gym

    dataset = convert_pusht(
        require_shared_data, "local/pusht3", tmp_path / "pusht3", max_episodes=3, progress=False
    )
    source = zarr.open_group(require_shared_data, mode="r")
    ends = source["meta/episode_ends"][:3]
    state = source["data/state"][: ends[-1]]
    action = source["data/action"][: ends[-1]]
    assert dataset.num_episodes == 3 and dataset.num_frames == ends[-1] == 420
    assert dataset.fps == 10

    pusht = gym.make("gym_pusht/PushT-v0", obs_type="environment_state_agent_pos").unwrapped
    frames = dataset.hf_dataset.with_format("numpy")
    env_state = np.stack(frames["observation.environment_state"])
    agent = np.stack(frames["observation.state"])
    for i in range(len(state)):
        pusht.reset(options={"reset_to_state": state[i]})
        pusht.block.angle = state[i][4]  # the recorded pose, angle first (see replay_recorded_state)
        pusht.block.position = list(state[i][2:4])
        obs = pusht.get_obs()
        np.testing.assert_allclose(
            env_state[i], obs["environment_state"], rtol=0, atol=1e-4, err_msg=f"frame {i}"
        )
        np.testing.assert_allclose(agent[i], obs["agent_pos"], rtol=0, atol=1e-4, err_msg=f"frame {i}")
    np.testing.assert_allclose(np.stack(frames["action"]), action, atol=1e-6)
    done = np.stack(frames["next.done"]).ravel()
    assert done.sum() == 3 and done[ends - 1].all()
    reward = np.stack(frames["next.reward"]).ravel()
    success = np.stack(frames["next.success"]).ravel()
    assert ((reward >= 0) & (reward <= 1)).all()
    assert (success == (reward >= 1.0)).all()  # success is coverage > 0.95, i.e. reward clipped at 1
    assert reward[ends - 1].min() > 0.8  # the human demonstrations end with the T on the goal
    # next.reward is the reward after the frame's action (LeRobot's `next.`, what lerobot-eval's
    # env.step returns): where coverage changes between frames i and i+1, it is frame i+1's
    last = set(ends - 1)
    here = np.array([np.clip(replay_recorded_state(pusht, s)[1] / 0.95, 0, 1) for s in state])
    changing = [i for i in range(len(state) - 1) if i not in last and abs(here[i + 1] - here[i]) > 0.01]
    assert len(changing) > 30
    closer_to_next = [abs(reward[i] - here[i + 1]) < abs(reward[i] - here[i]) for i in changing]
    assert np.mean(closer_to_next) > 0.9


def test_replayed_states_follow_the_recorded_physics(require_shared_data):
    """Replaying frame i exactly and stepping its action reaches frame i+1; legacy order does not."""
    import gym_pusht  # noqa: F401
    import gymnasium as gym

    source = zarr.open_group(require_shared_data, mode="r")
    state, action = source["data/state"][:2000], source["data/action"][:2000]
    ends = set(source["meta/episode_ends"][:] - 1)
    moving = [
        i
        for i in range(len(state) - 1)
        if i not in ends and np.abs(state[i + 1, 2:4] - state[i, 2:4]).sum() > 0.5
    ]
    pusht = gym.make("gym_pusht/PushT-v0", obs_type="state").unwrapped
    exact, legacy = [], []
    for i in moving[:150]:
        replay_recorded_state(pusht, state[i])
        exact.append(np.linalg.norm(pusht.step(action[i])[0][2:4] - state[i + 1, 2:4]))
        pusht.reset(options={"reset_to_state": state[i]})
        legacy.append(np.linalg.norm(pusht.step(action[i])[0][2:4] - state[i + 1, 2:4]))
    assert len(exact) == 150
    assert np.median(exact) < 3.0 < 10.0 < np.median(legacy)


def test_not_a_zarr_is_refused(tmp_path):
    src = tmp_path / "notes.zarr"
    src.mkdir()
    (src / "README").write_text("not a zarr store")
    with pytest.raises(PushTConversionError, match="not a readable zarr group"):
        convert_pusht(src, "local/bad", tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists()


def test_corrupt_chunk_is_refused_naming_the_array(tmp_path):
    src = _write_zarr(tmp_path / "corrupt.zarr")
    chunks = [p for p in (src / "data" / "state").iterdir() if not p.name.startswith(".")]
    assert chunks
    for chunk in chunks:
        chunk.write_bytes(b"\x00garbage" * 8)
    with pytest.raises(PushTConversionError, match=r"cannot read array `data/state`"):
        convert_pusht(src, "local/corrupt", tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    "overrides, max_episodes, match",
    [
        ({"meta/episode_ends": np.array([], np.int64)}, None, "non-empty 1-D array"),
        ({}, 0, r"--max-episodes must be >= 1, got 0"),
    ],
)
def test_empty_dataset_is_refused(tmp_path, overrides, max_episodes, match):
    src = _write_zarr(tmp_path / "empty.zarr", **overrides)
    with pytest.raises(PushTConversionError, match=match):
        convert_pusht(src, "local/empty", tmp_path / "out", max_episodes=max_episodes, progress=False)
    assert not (tmp_path / "out").exists()


def test_interrupted_conversion_leaves_nothing_behind(tmp_path, monkeypatch):
    """Ctrl-C halfway (KeyboardInterrupt is not an Exception) still removes the staging folder."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    src = _write_zarr(tmp_path / "src.zarr")
    calls = []
    add_frame = LeRobotDataset.add_frame

    def interrupted(self, frame):
        calls.append(1)
        if len(calls) == 15:  # in the second episode, after the first was saved
            raise KeyboardInterrupt
        return add_frame(self, frame)

    monkeypatch.setattr(LeRobotDataset, "add_frame", interrupted)
    with pytest.raises(KeyboardInterrupt):
        convert_pusht(src, "local/int", tmp_path / "out", progress=False)
    assert len(calls) == 15
    assert sorted(p.name for p in tmp_path.iterdir()) == ["src.zarr"]
