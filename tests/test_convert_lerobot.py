"""Episode store <-> LeRobotDataset v3.0 (pyarrow + pandas; Hugging Face datasets where installed)."""

from __future__ import annotations

import json

import numpy as np
import pytest

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")
pd = pytest.importorskip("pandas")

from equibot.cli import main  # noqa: E402
from equibot.data.convert import ConversionError, export_lerobot, import_lerobot  # noqa: E402
from equibot.data.store import EpisodeStore  # noqa: E402
from equibot.envs.pusht import PUSHT_ACTION_LAYOUT, PUSHT_STATE_LAYOUT  # noqa: E402

LENGTHS = (5, 3, 4)


@pytest.fixture()
def store_path(tmp_path):
    path = tmp_path / "pusht.zarr"
    rng = np.random.default_rng(0)
    with EpisodeStore.create(path, PUSHT_STATE_LAYOUT, PUSHT_ACTION_LAYOUT, num_points=8,
                             generator={"task": "pusht", "seed": 3}, extra_keys={"episode_seed": ((), np.int64)}) as s:
        for i, t in enumerate(LENGTHS):
            s.append_episode(rng.normal(size=(t, 8, 3)) * 100, rng.normal(size=(t, 9)), rng.normal(size=(t, 3)),
                             episode_seed=np.full(t, 10 + i))
    return path


def test_round_trip_and_layout(tmp_path, store_path):
    out = tmp_path / "lerobot"
    info = export_lerobot(store_path, out, progress=False)
    assert info == {"episodes": 3, "frames": sum(LENGTHS), "out": str(out)}
    for f in ("meta/info.json", "meta/stats.json", "meta/tasks.parquet", "meta/episodes/chunk-000/file-000.parquet",
              "data/chunk-000/file-000.parquet"):
        assert (out / f).is_file(), f
    meta = json.loads((out / "meta/info.json").read_text())
    assert meta["codebase_version"] == "v3.0" and meta["fps"] == 10 and meta["total_frames"] == sum(LENGTHS)
    assert meta["splits"] == {"train": "0:3"} and meta["total_tasks"] == 1
    assert meta["features"]["observation.pointcloud"]["shape"] == [8, 3]
    assert meta["features"]["observation.state"]["names"][:3] == ["agent_pos.x", "agent_pos.y", "agent_pos.z"]
    # frames: LeRobot's index columns
    table = pq.read_table(out / "data/chunk-000/file-000.parquet")
    np.testing.assert_array_equal(table["index"].to_numpy(), np.arange(sum(LENGTHS)))
    np.testing.assert_array_equal(table["frame_index"].to_numpy()[:6], [0, 1, 2, 3, 4, 0])
    np.testing.assert_allclose(table["timestamp"].to_numpy()[:3], [0.0, 0.1, 0.2], rtol=1e-6)
    assert table.schema.field("observation.state").type == pa.list_(pa.float32(), 9)
    # episodes table and tasks as LeRobot reads them
    eps = pd.read_parquet(out / "meta/episodes/chunk-000/file-000.parquet")
    assert list(eps["length"]) == list(LENGTHS) and list(eps["dataset_to_index"]) == list(np.cumsum(LENGTHS))
    assert list(eps["tasks"].iloc[0]) == ["pusht"]
    assert np.allclose(np.asarray(eps["stats/action/mean"].iloc[0]), EpisodeStore.open(store_path).episode(0)["action"].mean(0))
    tasks = pd.read_parquet(out / "meta/tasks.parquet")
    assert int(tasks.loc["pusht"].task_index) == 0
    stats = json.loads((out / "meta/stats.json").read_text())
    assert stats["observation.state"]["count"] == [sum(LENGTHS)] and len(stats["action"]["q50"]) == 3
    # and back: the same store
    back = tmp_path / "back.zarr"
    assert import_lerobot(out, back, progress=False)["episodes"] == 3
    a, b = EpisodeStore.open(store_path), EpisodeStore.open(back)
    assert (b.state_layout, b.action_layout, b.num_points) == (a.state_layout, a.action_layout, a.num_points)
    assert b.extra_keys == a.extra_keys and b.generator["seed"] == 3
    np.testing.assert_array_equal(b.episode_ends, a.episode_ends)
    for k, v in a.load().items():
        np.testing.assert_array_equal(b.load([k])[k], v)


def test_datasets_reads_the_frames(tmp_path, store_path):
    """The data file through Hugging Face datasets with LeRobot's feature mapping (its loader's path)."""
    datasets = pytest.importorskip("datasets")
    out = tmp_path / "lerobot"
    export_lerobot(store_path, out, progress=False)
    feats = {}
    for key, ft in json.loads((out / "meta/info.json").read_text())["features"].items():
        shape = tuple(ft["shape"])  # lerobot.datasets.utils.get_hf_features_from_features
        if shape == (1,):
            feats[key] = datasets.Value(dtype=ft["dtype"])
        elif len(shape) == 1:
            feats[key] = datasets.Sequence(length=shape[0], feature=datasets.Value(dtype=ft["dtype"]))
        else:
            feats[key] = datasets.Array2D(shape=shape, dtype=ft["dtype"])
    ds = datasets.Dataset.from_parquet(str(out / "data/chunk-000/file-000.parquet"), features=datasets.Features(feats),
                                       cache_dir=str(tmp_path / "cache"))
    assert len(ds) == sum(LENGTHS)
    ds = ds.with_format("numpy")
    src = EpisodeStore.open(store_path).load()
    np.testing.assert_array_equal(ds["observation.pointcloud"][:], src["pc"])
    np.testing.assert_array_equal(ds["observation.state"][:], src["state"])
    np.testing.assert_array_equal(ds["episode_seed"][:], src["episode_seed"])
    # without features given, datasets takes them from the file's own "huggingface" schema metadata
    plain = datasets.Dataset.from_parquet(str(out / "data/chunk-000/file-000.parquet"), cache_dir=str(tmp_path / "c2"))
    assert plain.features == datasets.Features(feats)
    np.testing.assert_array_equal(plain.with_format("numpy")["observation.pointcloud"][:], src["pc"])


def test_foreign_datasets(tmp_path, store_path):
    out = tmp_path / "lerobot"
    export_lerobot(store_path, out, progress=False, task_text="push the T onto its target")
    info_path = out / "meta/info.json"
    info = json.loads(info_path.read_text())
    del info["equibot"]  # as a dataset made by another tool
    info_path.write_text(json.dumps(info))
    with pytest.raises(ConversionError, match="give --task"):
        import_lerobot(out, tmp_path / "a.zarr", progress=False)
    with pytest.raises(ConversionError, match="needs \\[13\\]"):
        import_lerobot(out, tmp_path / "b.zarr", task="can", progress=False)
    assert import_lerobot(out, tmp_path / "c.zarr", task="pusht", progress=False)["frames"] == sum(LENGTHS)
    assert EpisodeStore.open(tmp_path / "c.zarr").extra_keys == {}  # extras are restored only from equibot's entry
    info["codebase_version"] = "v2.1"
    info_path.write_text(json.dumps(info))
    with pytest.raises(ConversionError, match="convert_dataset_v21_to_v30"):
        import_lerobot(out, tmp_path / "d.zarr", task="pusht", progress=False)
    info["codebase_version"] = "v3.0"
    del info["features"]["observation.pointcloud"]
    info_path.write_text(json.dumps(info))
    with pytest.raises(ConversionError, match="point clouds"):
        import_lerobot(out, tmp_path / "e.zarr", task="pusht", progress=False)
    with pytest.raises(ConversionError, match="no meta/info.json"):
        import_lerobot(tmp_path, tmp_path / "f.zarr", task="pusht", progress=False)
    assert not any((tmp_path / f"{c}.zarr").exists() for c in "abdef")


def test_cli(tmp_path, store_path, capsys):
    out, back = tmp_path / "lr", tmp_path / "back.zarr"
    main(["data", "convert", str(store_path), str(out), "--to", "lerobot", "--quiet"])
    main(["data", "convert", str(out), str(back), "--from", "lerobot", "--quiet"])
    assert EpisodeStore.open(back).num_frames == sum(LENGTHS)
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        main(["data", "convert", str(store_path), str(out), "--quiet"])  # neither --from nor --to
    assert e.value.code == 2 and "exactly one of --from" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["data", "convert", str(store_path), str(out), "--to", "lerobot", "--quiet"])  # exists
    assert "--overwrite" in capsys.readouterr().err
    main(["data", "convert", str(store_path), str(out), "--to", "lerobot", "--quiet", "--overwrite", "--fps", "5"])
    assert json.loads((out / "meta/info.json").read_text())["fps"] == 5
    assert sorted(p.name for p in tmp_path.iterdir()) == ["back.zarr", "lr", "pusht.zarr"]  # no staging left
