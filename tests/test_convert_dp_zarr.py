"""Diffusion Policy Push T replay buffers (zarr v2) -> episode store.

The reference data come from our own env and scripted expert: each step records the env's
observation (what our demos store) and Diffusion Policy's state row (agent x, y, block x, y, angle),
the rows are written in Diffusion Policy's layout, converted back, and compared with the env's.
"""

from __future__ import annotations

import shutil

import numcodecs
import numpy as np
import pytest
import zarr

from equibot.cli import main
from equibot.data.convert import ConversionError, convert_dp_zarr
from equibot.data.convert._common import require
from equibot.data.store import EpisodeStore
from equibot.envs.pusht import PUSHT_ACTION_LAYOUT, PUSHT_STATE_LAYOUT, PushTEnv
from equibot.experts.pusht import PushTExpert

STEPS = 12  # frames per episode: enough to move the block, fast


def _record(seed: int, push: bool) -> dict[str, np.ndarray]:
    """One episode: the agent pushing straight through the block (``push``) or the scripted expert."""
    env = PushTEnv(horizon=STEPS)
    if push:
        obs, _ = env.reset(seed=seed, options={"reset_to_state": [300, 230, 300, 300, 0.5]})
        expert = lambda obs: np.array([300.0, 330.0, 0.0])  # noqa: E731
    else:
        obs, _ = env.reset(seed=seed)
        expert = PushTExpert(env, seed=seed + 1).act
    rows, pcs, states, actions = [], [], [], []
    done = False
    while not done:
        agent, _, block = env.sim_state()
        a = expert(obs)
        rows.append([*agent, *block])
        pcs.append(obs["pc"])
        states.append(obs["state"])
        actions.append(a)
        obs, _, term, trunc, _ = env.step(a)
        done = term or trunc
    env.close()
    return {"dp_state": np.asarray(rows, np.float32), "dp_action": np.asarray(actions, np.float32)[:, :2],
            "pc": np.stack(pcs), "state": np.stack(states), "action": np.asarray(actions, np.float32)}


@pytest.fixture(scope="module")
def episodes():
    return [_record(0, push=True), _record(1, push=False)]


def write_dp_replay(path, episodes, keypoints: bool = True) -> None:
    """Diffusion Policy's ReplayBuffer layout, zarr format 2 (what its .zarr files are)."""
    root = zarr.open_group(str(path), mode="w", zarr_format=2)
    state = np.concatenate([e["dp_state"] for e in episodes])
    action = np.concatenate([e["dp_action"] for e in episodes])
    ends = np.cumsum([len(e["dp_state"]) for e in episodes]).astype(np.int64)
    # Blosc, as Diffusion Policy's files are compressed
    root.create_array("data/state", data=state, chunks=(7, 5), compressors=numcodecs.Blosc(cname="zstd", clevel=3))
    root.create_array("data/action", data=action, chunks=(7, 2))
    if keypoints:
        root.create_array("data/keypoint", data=np.zeros((len(state), 9, 2), np.float32))
    root.create_array("meta/episode_ends", data=ends)


def test_matches_env_observations(tmp_path, episodes):
    src, out = tmp_path / "pusht_replay.zarr", tmp_path / "pusht.zarr"
    write_dp_replay(src, episodes)
    assert (src / ".zgroup").is_file()  # really zarr v2
    info = convert_dp_zarr(src, out, progress=False)
    assert info == {"episodes": 2, "frames": 2 * STEPS, "out": str(out)}
    store = EpisodeStore.open(out)
    assert store.state_layout == PUSHT_STATE_LAYOUT and store.action_layout == PUSHT_ACTION_LAYOUT
    assert store.num_points == 8 and store.num_episodes == 2
    for i, ref in enumerate(episodes):
        ep = store.episode(i)
        # float32 DP rows -> float64 geometry -> float32: a few 1e-5 px from the env's own float32 values
        np.testing.assert_allclose(ep["pc"], ref["pc"], atol=2e-3, rtol=0)
        np.testing.assert_allclose(ep["state"], ref["state"], atol=2e-4, rtol=0)
        np.testing.assert_allclose(ep["action"], ref["action"], atol=1e-4, rtol=0)
        np.testing.assert_array_equal(ep["source_episode"], i)
        np.testing.assert_array_equal(ep["dp_state"], ref["dp_state"])
    # the block moved in the recording, so the comparison exercised the pose -> corners mapping
    assert np.abs(episodes[0]["pc"][-1] - episodes[0]["pc"][0]).max() > 1.0


def test_cli_and_refusals(tmp_path, episodes, capsys):
    src, out = tmp_path / "replay.zarr", tmp_path / "out.zarr"
    write_dp_replay(src, episodes[:1], keypoints=False)
    main(["data", "convert", str(src), str(out), "--from", "dp-zarr", "--task", "pusht", "--quiet"])
    assert EpisodeStore.open(out).num_episodes == 1
    assert "1 episodes" in capsys.readouterr().out
    # the target exists: refused, untouched
    with pytest.raises(SystemExit) as e:
        main(["data", "convert", str(src), str(out), "--from", "dp-zarr", "--task", "pusht", "--quiet"])
    assert e.value.code == 2 and "--overwrite" in capsys.readouterr().err
    # another task: refused by name
    with pytest.raises(SystemExit):
        main(["data", "convert", str(src), str(tmp_path / "x.zarr"), "--from", "dp-zarr", "--task", "can", "--quiet"])
    assert "pusht" in capsys.readouterr().err and not (tmp_path / "x.zarr").exists()


def test_bad_sources(tmp_path, episodes):
    good = [episodes[0]]
    with pytest.raises(ConversionError, match="does not exist"):
        convert_dp_zarr(tmp_path / "nope.zarr", tmp_path / "o1", progress=False)
    # normalised data (DP's normaliser applied) are not pixels
    norm = [{**good[0], "dp_state": good[0]["dp_state"] / 512, "dp_action": good[0]["dp_action"] / 512}]
    write_dp_replay(tmp_path / "norm.zarr", norm)
    with pytest.raises(ConversionError, match="not pixels"):
        convert_dp_zarr(tmp_path / "norm.zarr", tmp_path / "o2", progress=False)
    # episode ends that do not cover the data
    write_dp_replay(tmp_path / "cut.zarr", good)
    zarr.open_group(str(tmp_path / "cut.zarr"), mode="a")["meta/episode_ends"][0] = STEPS - 2
    with pytest.raises(ConversionError, match="incomplete or damaged"):
        convert_dp_zarr(tmp_path / "cut.zarr", tmp_path / "o3", progress=False)
    # a replay buffer of another task
    root = zarr.open_group(str(tmp_path / "other.zarr"), mode="w", zarr_format=2)
    root.create_array("data/state", data=np.zeros((4, 7), np.float32))
    root.create_array("data/action", data=np.zeros((4, 2), np.float32))
    root.create_array("meta/episode_ends", data=np.array([4]))
    with pytest.raises(ConversionError, match=r"expected \[F, 5\]"):
        convert_dp_zarr(tmp_path / "other.zarr", tmp_path / "o4", progress=False)
    assert not any((tmp_path / f"o{i}").exists() for i in range(1, 5))


def test_interrupted_conversion_leaves_nothing(tmp_path, episodes):
    src, out = tmp_path / "replay.zarr", tmp_path / "out.zarr"
    write_dp_replay(src, episodes)

    def boom(i):
        if i == 1:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        convert_dp_zarr(src, out, progress=False, _after_episode=boom)
    assert list(tmp_path.iterdir()) == [src]  # no output, no staging directory


def test_zip_store(tmp_path, episodes):
    """Diffusion Policy also ships replay buffers as .zarr.zip."""
    write_dp_replay(tmp_path / "replay.zarr", episodes[:1])
    zipped = shutil.make_archive(str(tmp_path / "replay"), "zip", root_dir=tmp_path / "replay.zarr")
    zipped = shutil.move(zipped, tmp_path / "replay.zarr.zip")
    assert convert_dp_zarr(zipped, tmp_path / "out.zarr", progress=False)["frames"] == STEPS
    np.testing.assert_array_equal(EpisodeStore.open(tmp_path / "out.zarr").episode(0)["dp_state"], episodes[0]["dp_state"])


def test_missing_optional_package_names_the_extra():
    with pytest.raises(ConversionError, match=r"pip install 'equibot\[lerobot\]'"):
        require("equibot_no_such_module", "lerobot", "the LeRobotDataset converter")


def test_stale_staging_of_a_dead_process_is_removed(tmp_path, episodes):
    src, out = tmp_path / "replay.zarr", tmp_path / "out.zarr"
    write_dp_replay(src, episodes[:1])
    dead = tmp_path / ".out.zarr.converting-999999999"  # no such process
    dead.mkdir()
    convert_dp_zarr(src, out, progress=False)
    assert not dead.exists() and EpisodeStore.open(out).num_episodes == 1
