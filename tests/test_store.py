"""Tests of the episode store (zarr) and the windowed dataset."""

from __future__ import annotations

import multiprocessing as mp
import os
import shutil
import signal
import time

import numpy as np
import pytest
import torch
import zarr

from equibot.data.store import EpisodeStore, StoreError
from equibot.data.windows import WindowDataset
from equibot.geometry import Layout

STATE = Layout([("pos", "point"), ("gripper", "scalar")])  # S = 4
ACTION = Layout([("vel", "vector"), ("grip", "scalar")])  # A = 4
N = 16


def make_episode(ep: int, T: int | None = None) -> dict[str, np.ndarray]:
    """Episode ``ep`` whose values encode (episode, frame): state[t, 0] = 100 ep + t, pc[t, j] = (100 ep + t, j, 0)."""
    T = 3 + ep % 4 if T is None else T
    code = 100.0 * ep + np.arange(T, dtype=np.float64)
    pc = np.zeros((T, N, 3))
    pc[:, :, 0] = code[:, None]
    pc[:, :, 1] = np.arange(N)[None, :]
    state = np.stack([code, -code, code * 0.5, np.full(T, 0.25)], axis=1)
    action = np.stack([code + 1, code + 2, code + 3, np.ones(T)], axis=1)  # never zero
    return {"pc": pc, "state": state, "action": action}


def make_store(path, n_episodes: int = 3, **kw) -> EpisodeStore:
    store = EpisodeStore.create(path, STATE, ACTION, N, generator={"name": "test", "seed": np.int64(7)}, **kw)
    for ep in range(n_episodes):
        store.append_episode(**make_episode(ep))
    return store


# --------------------------------------------------------------------------------------------
# store
# --------------------------------------------------------------------------------------------


def test_round_trip(tmp_path):
    path = tmp_path / "demos.zarr"
    with make_store(path, 4) as store:
        assert store.num_episodes == len(store) == 4
    store = EpisodeStore.open(path)
    assert store.mode == "r"
    assert store.state_layout == STATE and store.action_layout == ACTION
    assert store.num_points == N
    assert store.generator == {"name": "test", "seed": 7}
    lengths = [3 + ep % 4 for ep in range(4)]
    np.testing.assert_array_equal(store.episode_lengths, lengths)
    np.testing.assert_array_equal(store.episode_ends, np.cumsum(lengths))
    assert store.num_frames == sum(lengths)
    for ep in range(4):
        got, want = store.episode(ep), make_episode(ep)
        for k in ("pc", "state", "action"):
            assert got[k].dtype == np.float32
            np.testing.assert_array_equal(got[k], want[k].astype(np.float32))
    np.testing.assert_array_equal(store.episode(-1)["state"], store.episode(3)["state"])
    with pytest.raises(IndexError, match="4 episodes"):
        store.episode(4)
    assert store.load(["state"])["state"].shape == (sum(lengths), 4)
    root = zarr.open_group(str(path), mode="r")
    assert root["meta/episode_ends"].dtype == np.int64
    assert root.attrs["state_layout"] == STATE.to_dict() and root.attrs["format_version"] == 1


def test_extra_keys_and_validation(tmp_path):
    store = EpisodeStore.create(tmp_path / "s", STATE, ACTION, N, extra_keys={"reward": ((), "float32"), "step": ((), "int64")})
    ep = make_episode(0)
    T = len(ep["state"])
    store.append_episode(**ep, reward=np.ones(T), step=np.arange(T))
    np.testing.assert_array_equal(store.episode(0)["step"], np.arange(T))
    assert store.episode(0)["step"].dtype == np.int64

    def bad(match, **changes):
        kw = {**ep, "reward": np.ones(T), "step": np.arange(T), **changes}
        kw = {k: v for k, v in kw.items() if v is not None}
        with pytest.raises(ValueError, match=match):
            store.append_episode(**kw)

    bad(r"'state' has shape \(3, 5\), expected \[3, 4\]", state=np.zeros((T, 5)))
    bad(r"'action' has shape \(2, 4\), expected \[3, 4\]", action=np.zeros((T - 1, 4)))
    bad(r"'pc' has shape \(3, 8, 3\), expected \[T, 16, 3\]", pc=np.zeros((T, 8, 3)))
    nan_state = ep["state"].copy()
    nan_state[1, 2] = np.nan
    bad(r"'state' has NaN or inf values \(first at frame 1\)", state=nan_state)
    inf_pc = ep["pc"].copy()
    inf_pc[2, 0, 0] = np.inf
    bad(r"'pc' has NaN or inf", pc=inf_pc)
    bad(r"'action' has dtype <U1", action=np.full((T, 4), "a"))
    bad(r"'step' has dtype float64", step=np.zeros(T))
    bad(r"unknown keys \['extra'\]", extra=np.zeros(T))
    bad(r"missing the extra keys \['reward'\]", reward=None)
    with pytest.raises(ValueError, match="0 frames"):
        store.append_episode(np.zeros((0, N, 3)), np.zeros((0, 4)), np.zeros((0, 4)), reward=np.zeros(0), step=np.zeros(0, int))
    assert store.num_episodes == 1 and store.num_frames == T  # nothing was written by the failures
    store.close()
    with pytest.raises(StoreError, match="read-only"):
        EpisodeStore.open(tmp_path / "s").append_episode(**ep, reward=np.ones(T), step=np.arange(T))


def test_create_refuses_existing_and_single_writer(tmp_path):
    path = tmp_path / "s"
    store = make_store(path, 1)
    with pytest.raises(StoreError, match="already exists"):
        EpisodeStore.create(path, STATE, ACTION, N)
    with pytest.raises(StoreError, match="one writer at a time"):
        EpisodeStore.open(path, "a")
    EpisodeStore.open(path, "r")  # readers are fine
    store.close()
    EpisodeStore.open(path, "a").close()
    fresh = EpisodeStore.create(path, STATE, ACTION, 8, overwrite=True)
    assert fresh.num_episodes == 0 and fresh.num_points == 8
    with pytest.raises(ValueError, match="generator"):
        EpisodeStore.create(tmp_path / "t", STATE, ACTION, N, generator={"fn": object()})


def test_open_errors_name_the_missing_piece(tmp_path):
    with pytest.raises(StoreError, match=r"does not exist.*equibot demos"):
        EpisodeStore.open(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(StoreError, match="not a zarr v3 group"):
        EpisodeStore.open(tmp_path / "empty")

    path = tmp_path / "s"
    make_store(path, 2).close()
    shutil.rmtree(path / "data" / "state")
    with pytest.raises(StoreError, match=r"no array 'data/state'.*equibot demos"):
        EpisodeStore.open(path)

    path = tmp_path / "s2"
    make_store(path, 2).close()
    shutil.rmtree(path / "meta" / "episode_ends")
    with pytest.raises(StoreError, match="no array 'meta/episode_ends'"):
        EpisodeStore.open(path)

    path = tmp_path / "s3"
    make_store(path, 2).close()
    del zarr.open_group(str(path), mode="r+").attrs["action_layout"]
    with pytest.raises(StoreError, match=r"no 'action_layout' attribute.*equibot demos"):
        EpisodeStore.open(path)

    path = tmp_path / "s4"
    make_store(path, 2).close()
    zarr.open_group(str(path), mode="r+").attrs["state_layout"] = [{"name": "p", "kind": "point", "size": 6}]
    with pytest.raises(StoreError, match=r"data/state has per-frame shape \(4,\).*\(6,\)"):
        EpisodeStore.open(path)


# ---- atomic appends: a child process is killed in the middle of an append --------------------


def _killed_writer(path: str, stage: str, ep: int) -> None:
    from equibot.data import store as store_mod

    def hook(s: str) -> None:
        if s == stage:
            os.kill(os.getpid(), signal.SIGKILL)

    store = store_mod.EpisodeStore.open(path, "a")
    store_mod._crash_hook = hook
    store.append_episode(**make_episode(ep, T=40))
    os._exit(3)  # not reached


def _endless_writer(path: str) -> None:
    store = EpisodeStore.open(path, "a")
    ep = store.num_episodes
    while True:
        store.append_episode(**make_episode(ep))
        ep += 1


def _check_contents(store: EpisodeStore) -> None:
    for ep in range(store.num_episodes):
        got, want = store.episode(ep), make_episode(ep, T=int(store.episode_lengths[ep]))
        for k in ("pc", "state", "action"):
            np.testing.assert_array_equal(got[k], want[k].astype(np.float32), err_msg=f"episode {ep} {k}")


@pytest.mark.parametrize("stage", ["written:pc", "before_commit", "ends_resized"])
def test_append_survives_killed_writer(tmp_path, stage):
    path = tmp_path / "s"
    make_store(path, 2).close()
    frames = EpisodeStore.open(path).num_frames
    proc = mp.get_context("spawn").Process(target=_killed_writer, args=(str(path), stage, 2))
    proc.start()
    proc.join(60)
    assert proc.exitcode == -signal.SIGKILL
    assert zarr.open_array(str(path / "data" / "pc"), mode="r").shape[0] == frames + 40  # uncommitted tail on disk
    raw_ends = zarr.open_array(str(path / "meta" / "episode_ends"), mode="r")[:]
    if stage == "ends_resized":  # killed between growing episode_ends and writing its new entry
        assert raw_ends.tolist() == [3, 7, 0]
    else:
        assert raw_ends.tolist() == [3, 7]

    reader = EpisodeStore.open(path)  # a reader ignores the uncommitted episode
    assert reader.num_episodes == 2 and reader.num_frames == frames
    _check_contents(reader)

    with EpisodeStore.open(path, "a") as writer:  # the lock died with the child; the tail is repaired
        for key in ("pc", "state", "action"):
            assert zarr.open_array(str(path / "data" / key), mode="r").shape[0] == frames
        assert zarr.open_array(str(path / "meta" / "episode_ends"), mode="r").shape == (2,)
        assert writer.append_episode(**make_episode(2)) == 2
    assert not [f for _, _, fs in os.walk(path) for f in fs if f.endswith(".partial")]
    store = EpisodeStore.open(path)
    assert store.num_episodes == 3
    _check_contents(store)


def test_writer_killed_at_a_random_time(tmp_path):
    """SIGKILL an appending process at an arbitrary moment while a reader follows the store."""
    path = tmp_path / "s"
    make_store(path, 1).close()
    proc = mp.get_context("spawn").Process(target=_endless_writer, args=(str(path),))
    proc.start()
    reader = EpisodeStore.open(path)
    deadline = time.monotonic() + 30
    while reader.num_episodes < 6 and time.monotonic() < deadline:
        time.sleep(0.02)
        reader.refresh()  # concurrent reads see only committed episodes
        _check_contents(reader)
    time.sleep(np.random.default_rng().uniform(0, 0.05))
    os.kill(proc.pid, signal.SIGKILL)
    proc.join(10)
    assert reader.num_episodes >= 6
    with EpisodeStore.open(path, "a") as store:
        n = store.num_episodes
        _check_contents(store)
        store.append_episode(**make_episode(n))
    store = EpisodeStore.open(path)
    assert store.num_episodes == n + 1
    _check_contents(store)


def test_merge_from(tmp_path):
    make_store(tmp_path / "a", 2).close()
    with EpisodeStore.create(tmp_path / "b", STATE, ACTION, N) as dst:
        assert dst.merge_from(tmp_path / "a") == 2
        dst.merge_from(tmp_path / "a")
        assert dst.num_episodes == 4
        np.testing.assert_array_equal(dst.episode(3)["state"], dst.episode(1)["state"])
        EpisodeStore.create(tmp_path / "c", STATE, Layout([("v", "vector")]), N).close()
        with pytest.raises(StoreError, match="layouts or num_points differ"):
            dst.merge_from(tmp_path / "c")


# --------------------------------------------------------------------------------------------
# windows
# --------------------------------------------------------------------------------------------


def codes(x: torch.Tensor) -> list[int]:
    """Frame codes (100 ep + t) of a [H, S] state or [H, A] action window."""
    return [int(round(v)) for v in x[:, 0].tolist()]


def test_window_shapes_and_start_middle(tmp_path):
    make_store(tmp_path / "s", 3).close()  # lengths 3, 4, 5
    ds = WindowDataset(tmp_path / "s", obs_horizon=3, pred_horizon=4)
    assert len(ds) == 12
    s = ds[0]
    assert s["pc"].shape == (3, N, 3) and s["state"].shape == (3, 4) and s["action"].shape == (4, 4)
    assert all(v.dtype == torch.float32 for v in s.values())
    assert codes(s["state"]) == [0, 0, 0]  # obs padding duplicates frame 0
    assert codes(ds[1]["state"]) == [0, 0, 1]
    assert [int(v) for v in ds[1]["pc"][:, 0, 0]] == [0, 0, 1]
    # episode 2 starts at sample 7 (3 + 4): windows never reach into episode 1
    assert codes(ds[7]["state"]) == [200, 200, 200]
    m = ds[9]  # episode 2 (5 frames), frame 2: a middle frame
    assert codes(m["state"]) == [200, 201, 202]
    assert codes(m["action"]) == [203, 204, 205, 205]  # action = code + 1; frame 4 is the last
    assert codes(ds[8]["action"]) == [202, 203, 204, 205]  # a window that fits entirely
    assert ds[-1]["state"][-1, 0] == 204
    with pytest.raises(IndexError, match="12 samples"):
        ds[12]
    loader = torch.utils.data.DataLoader(ds, batch_size=5)
    b = next(iter(loader))
    assert b["pc"].shape == (5, 3, N, 3) and b["state"].shape == (5, 3, 4) and b["action"].shape == (5, 4, 4)


def test_window_end_padding_modes(tmp_path):
    make_store(tmp_path / "s", 2).close()  # lengths 3, 4
    rep = WindowDataset(tmp_path / "s", obs_horizon=2, pred_horizon=4, action_padding="repeat")
    zero = WindowDataset(tmp_path / "s", obs_horizon=2, pred_horizon=4, action_padding="zero")
    # last frame of episode 0 is sample 2; its action is code 2 + 1 = 3
    assert codes(rep[2]["action"]) == [3, 3, 3, 3]
    assert codes(zero[2]["action"]) == [3, 0, 0, 0]
    assert torch.all(zero[2]["action"][1:] == 0)
    assert codes(rep[1]["action"]) == [2, 3, 3, 3]
    assert codes(zero[1]["action"]) == [2, 3, 0, 0]
    assert codes(rep[5]["action"]) == [103, 104, 104, 104]  # episode 1, frame 2 of 4
    assert codes(zero[5]["action"]) == [103, 104, 0, 0]
    assert codes(rep[2]["state"]) == codes(zero[2]["state"]) == [1, 2]
    with pytest.raises(ValueError, match="action_padding"):
        WindowDataset(tmp_path / "s", action_padding="edge")


def test_subsampling_without_replacement(tmp_path):
    make_store(tmp_path / "s", 2).close()
    ds = WindowDataset(tmp_path / "s", obs_horizon=2, pred_horizon=2, num_points=10, seed=3)
    seen_different = False
    for i in range(len(ds)):
        for _ in range(3):
            pc = ds[i]["pc"]
            assert pc.shape == (2, 10, 3)
            for f in range(2):
                idx = pc[f, :, 1].long().tolist()
                assert len(set(idx)) == 10 and all(0 <= j < N for j in idx)  # no duplicates
            seen_different |= set(pc[0, :, 1].tolist()) != set(pc[1, :, 1].tolist())
    assert seen_different  # frames are subsampled independently
    assert WindowDataset(tmp_path / "s", num_points=None)[0]["pc"].shape == (2, N, 3)
    with pytest.warns(UserWarning, match="with replacement") as record:
        big = WindowDataset(tmp_path / "s", obs_horizon=2, num_points=N + 4)
    assert len(record) == 1
    pc = big[3]["pc"]
    assert pc.shape == (2, N + 4, 3)
    assert set(pc[0, :, 1].long().tolist()) == set(range(N))  # every point kept, the rest repeated


def test_reproducible_with_seed(tmp_path):
    make_store(tmp_path / "s", 3).close()

    def draws(seed):
        ds = WindowDataset(tmp_path / "s", num_points=6, seed=seed)
        return torch.stack([ds[i]["pc"] for i in (0, 5, 5, 9)])

    assert torch.equal(draws(0), draws(0))
    assert not torch.equal(draws(0), draws(1))

    def loader_draws():
        ds = WindowDataset(tmp_path / "s", num_points=6, seed=0)
        loader = torch.utils.data.DataLoader(ds, batch_size=4, num_workers=2, generator=torch.Generator().manual_seed(5))
        return [torch.cat([b["pc"] for b in loader]) for _ in range(2)]  # two epochs

    first, second = loader_draws(), loader_draws()
    assert all(torch.equal(a, b) for a, b in zip(first, second))  # same seeds: same samples
    assert not torch.equal(first[0], first[1])  # each epoch draws fresh subsamples


def test_episode_subset_and_all_frames(tmp_path):
    make_store(tmp_path / "s", 4).close()  # lengths 3, 4, 5, 6
    ds = WindowDataset(tmp_path / "s", obs_horizon=2, pred_horizon=3, episodes=[2, 0])
    assert len(ds) == 5 + 3 and ds.num_episodes == 2
    np.testing.assert_array_equal(ds.episode_lengths, [5, 3])
    assert codes(ds[0]["state"]) == [200, 200]
    assert codes(ds[5]["state"]) == [0, 0]  # episode 0 follows, with its own padding
    assert codes(ds[4]["action"]) == [205, 205, 205]
    frames = ds.all_frames()
    assert frames["pc"].shape == (8, N, 3) and frames["state"].shape == (8, 4) and frames["action"].shape == (8, 4)
    np.testing.assert_array_equal(frames["state"][:, 0], [200, 201, 202, 203, 204, 0, 1, 2])
    assert not frames["state"].flags.writeable
    first_two = WindowDataset(tmp_path / "s", episodes=range(2))
    assert len(first_two) == 7
    with pytest.raises(IndexError, match=r"\[4\] are out of range.*4 episodes"):
        WindowDataset(tmp_path / "s", episodes=[0, 4])
    with pytest.raises(ValueError, match="empty"):
        WindowDataset(tmp_path / "s", episodes=[])
    with pytest.raises(ValueError, match="repeated"):
        WindowDataset(tmp_path / "s", episodes=[1, 1])
    with pytest.raises(TypeError, match="range"):
        WindowDataset(tmp_path / "s", episodes=2)


def test_window_errors(tmp_path):
    EpisodeStore.create(tmp_path / "empty", STATE, ACTION, N).close()
    with pytest.raises(StoreError, match="no episodes"):
        WindowDataset(tmp_path / "empty")
    with pytest.raises(StoreError, match="does not exist"):
        WindowDataset(tmp_path / "missing")
    make_store(tmp_path / "s", 1).close()
    with pytest.raises(ValueError, match="obs_horizon"):
        WindowDataset(tmp_path / "s", obs_horizon=0)
    ds = WindowDataset(tmp_path / "s")
    assert ds.expect_layouts(STATE, ACTION) is ds
    other_state = Layout([("pos", "point")])
    other_action = Layout([("target", "point")])
    with pytest.raises(StoreError, match=r"state layout .*expected Layout\(pos:point\[3\]\).*action layout .*expected Layout\(target"):
        ds.expect_layouts(other_state, other_action)
    with pytest.raises(StoreError, match=r"action layout"):
        ds.expect_layouts(STATE, other_action)


# ---- integrity: damaged files are named, with the fix ------------------------------------------


def _damage(path, how):
    data = bytearray(path.read_bytes())
    if how == "truncate":
        data = data[: len(data) // 2]
    else:  # overwritten at the same size: one flipped byte, which zstd decodes silently without its checksum
        data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("how", ["truncate", "overwrite"])
@pytest.mark.parametrize("name", ["data/pc/c/0/0/0", "meta/episode_ends/c/0"])
def test_a_damaged_chunk_is_reported_by_file_with_the_fix(tmp_path, name, how):
    make_store(tmp_path / "s.zarr").close()
    _damage(tmp_path / "s.zarr" / name, how)
    with pytest.raises(StoreError, match=rf"corrupt: chunk file .*{name}.*regenerate it with `equibot demos"):
        WindowDataset(tmp_path / "s.zarr", 2, 4)
    with pytest.raises(StoreError, match=rf"chunk file .*{name}"):  # as `equibot demos` resuming would meet it
        store = EpisodeStore.open(tmp_path / "s.zarr", "a")
        store.verify()


@pytest.mark.parametrize("name", ["zarr.json", "data/pc/zarr.json", "meta/episode_ends/zarr.json"])
def test_a_truncated_metadata_file_is_reported_by_name(tmp_path, name):
    make_store(tmp_path / "s.zarr").close()
    _damage(tmp_path / "s.zarr" / name, "truncate")
    with pytest.raises(StoreError, match=rf"metadata file .*{name} is not valid JSON.*regenerate it"):
        EpisodeStore.open(tmp_path / "s.zarr")


def test_open_to_continue_checks_task_writer_and_chunks(tmp_path):
    path = tmp_path / "d.zarr"
    st = EpisodeStore.create(path, STATE, ACTION, num_points=5, extra_keys={"episode_seed": ((), np.int64)})
    st.append_episode(np.random.rand(3, 5, 3), np.random.rand(3, 4), np.random.rand(3, 4), episode_seed=np.zeros(3, np.int64))
    st.close()
    other = Layout([("pos", "point"), ("speed", "scalar")])
    with pytest.raises(ValueError, match="another task"):
        EpisodeStore.open_to_continue(path, other, ACTION, "episode_seed", "equibot demos")
    with pytest.raises(ValueError, match="not written by `equibot human-demos process`.*'recording_key'"):
        EpisodeStore.open_to_continue(path, STATE, ACTION, "recording_key", "equibot human-demos process")
    store = EpisodeStore.open_to_continue(path, STATE, ACTION, "episode_seed", "equibot demos")  # the lock was released above
    assert store.num_episodes == 1
    store.close()
