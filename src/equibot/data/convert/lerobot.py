"""LeRobotDataset (format v3.0) <-> this project's episode store, with pyarrow and pandas.

Written layout (what LeRobot 0.4's ``LeRobotDataset`` reads from a local ``root``)::

    meta/info.json                        codebase_version "v3.0", fps, totals, paths, features (+ "equibot")
    meta/stats.json                       per feature: min, max, mean, std, count, q01, q10, q50, q90, q99
    meta/tasks.parquet                    one task string (the index) -> task_index
    meta/episodes/chunk-000/file-000.parquet   one row per episode: episode_index, tasks, length,
                                          data/chunk_index, data/file_index, dataset_from_index,
                                          dataset_to_index, meta/episodes/*, stats/<feature>/<stat>
    data/chunk-000/file-000.parquet       one row per frame

Features (one row per frame)::

    observation.pointcloud  float32 [N, 3]   the store's pc (LeRobot has no point-cloud type: an Array2D)
    observation.state       float32 [S]      the store's state; names "<field>.x|y|z" from the layout
    action                  float32 [A]      the store's action
    timestamp               float32          frame_index / fps
    frame_index, episode_index, index, task_index   int64
    <extra>                 the store's extra keys (e.g. episode_seed), same dtype and shape

``info.json`` also carries an ``"equibot"`` entry (the layouts, the number of points, the extras and
the store's generator settings), so that importing the dataset back restores the store exactly.
A LeRobot dataset made elsewhere imports when it has ``observation.pointcloud`` [N, 3],
``observation.state`` and ``action`` of the sizes of ``task``'s layouts; its other features
(images, videos) are not converted.

LeRobot itself is not used (LeRobot 0.4.4 requires torch < 2.11 and huggingface-hub < 0.36); the
files follow its v3.0 writer (``lerobot/datasets/lerobot_dataset.py``, ``utils.py``), and the tests
load the data files with Hugging Face ``datasets`` and LeRobot's feature mapping where ``datasets``
is installed. All data go into one data file (LeRobot starts a new file every 100 MB by default;
its reader follows the episodes table either way).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from equibot.data.convert._common import ConversionError, require, staged_dir, staged_store
from equibot.data.store import EpisodeStore
from equibot.geometry import Layout

__all__ = ["export_lerobot", "import_lerobot", "CODEBASE_VERSION", "TASK_FPS", "layout_names"]

CODEBASE_VERSION = "v3.0"
#: control rate (frames per second) of the built-in tasks
TASK_FPS = {"pusht": 10, "can": 20, "square": 20, "fold": 10, "cover": 10, "close": 10}
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
DATA_FILE = "data/chunk-000/file-000.parquet"
EPISODES_FILE = "meta/episodes/chunk-000/file-000.parquet"
INDEX_KEYS = ("timestamp", "frame_index", "episode_index", "index", "task_index")


def layout_names(layout: Layout) -> list[str]:
    """One name per component: ``field.x|y|z`` for 3-d fields, ``field`` or ``field.<i>`` otherwise."""
    names = []
    for f in layout.to_dict():
        if f["size"] == 3 and f["kind"] != "scalar":
            names += [f"{f['name']}.{c}" for c in "xyz"]
        elif f["size"] == 1:
            names.append(f["name"])
        else:
            names += [f"{f['name']}.{i}" for i in range(f["size"])]
    return names


def _libs():
    pa = require("pyarrow", "lerobot", "the LeRobotDataset converter")
    pq = require("pyarrow.parquet", "lerobot", "the LeRobotDataset converter")
    pd = require("pandas", "lerobot", "the LeRobotDataset converter")
    return pa, pq, pd


# ---------------------------------------------------------------------------------------------- writing
def _column(pa, arr: np.ndarray):
    """An Arrow column for [T, *shape] values: a scalar, a fixed-size list, or a list of lists (Array2D storage)."""
    arr = np.ascontiguousarray(arr)
    t = len(arr)
    if arr.ndim == 1:
        return pa.array(arr)
    if arr.ndim == 2:
        return pa.FixedSizeListArray.from_arrays(pa.array(arr.reshape(-1)), arr.shape[1])
    if arr.ndim == 3:
        n, c = arr.shape[1:]
        inner = pa.ListArray.from_arrays(pa.array(np.arange(t * n + 1, dtype=np.int32) * c), pa.array(arr.reshape(-1)))
        return pa.ListArray.from_arrays(pa.array(np.arange(t + 1, dtype=np.int32) * n), inner)
    raise ConversionError(f"a feature of shape {list(arr.shape[1:])} per frame cannot be written (at most 2 dimensions)")


def _hf_feature(dtype: str, shape: tuple[int, ...]) -> dict:
    """The Hugging Face ``datasets`` feature of a LeRobot feature (LeRobot's get_hf_features_from_features)."""
    if shape == (1,):
        return {"dtype": dtype, "_type": "Value"}
    if len(shape) == 1:
        return {"feature": {"dtype": dtype, "_type": "Value"}, "length": shape[0], "_type": "List"}
    return {"shape": list(shape), "dtype": dtype, "_type": "Array2D"}


def _with_array2d_fields(pa, table, features: dict[str, dict]):
    """Tag [N, M] columns as Hugging Face datasets' ``Array2D`` extension type, as LeRobot's files have them.

    The tag is Arrow's extension field metadata (name and serialised ``(shape, dtype)``), so that
    ``datasets`` reads the column back as ``Array2D`` and a reader without ``datasets`` sees its
    storage type, a list of lists.
    """
    fields = []
    for field in table.schema:
        ft = features[field.name]
        if len(ft["shape"]) == 2:
            field = field.with_metadata({
                b"ARROW:extension:name": b"datasets.features.features.Array2DExtensionType",
                b"ARROW:extension:metadata": json.dumps([list(ft["shape"]), ft["dtype"]]).encode(),
            })
        fields.append(field)
    return table.cast(pa.schema(fields))


def _stats(arr: np.ndarray) -> dict[str, np.ndarray]:
    """LeRobot's per-feature statistics over frames (axis 0; 1-d features keep a trailing 1)."""
    x = np.asarray(arr, dtype=np.float64)
    if x.ndim == 1:
        x = x[:, None]
    out = {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0), "count": np.array([len(x)])}
    for q in QUANTILES:
        out[f"q{round(q * 100):02d}"] = np.quantile(x, q, axis=0)
    return out


def _tolist(v: np.ndarray) -> Any:
    return v.tolist()


def export_lerobot(store_path: str | os.PathLike, out: str | os.PathLike, fps: float | None = None,
                   task_text: str | None = None, robot_type: str | None = None, overwrite: bool = False,
                   progress: bool = True) -> dict[str, Any]:
    """Write the episode store at ``store_path`` as a LeRobotDataset v3.0 directory ``out``.

    Args:
        fps: frames per second (default: the store's task's control rate, :data:`TASK_FPS`).
        task_text: the natural-language task of every episode (default: the store's task name).
        robot_type: ``info.json``'s robot_type (default: None).

    Returns ``{"episodes", "frames", "out"}``. Nothing is left at ``out`` unless the export finishes.
    """
    pa, pq, pd = _libs()
    from tqdm.auto import tqdm

    store = EpisodeStore.open(store_path)
    if store.num_episodes == 0:
        raise ConversionError(f"{store_path} holds no episodes; nothing to export")
    task = store.generator.get("task")
    if fps is None:
        if task not in TASK_FPS:
            raise ConversionError(f"{store_path} does not name one of the built-in tasks ({task!r}); give --fps")
        fps = TASK_FPS[task]
    if not fps or fps <= 0:
        raise ConversionError(f"--fps must be positive, got {fps}")
    fps = int(fps) if float(fps).is_integer() else float(fps)  # LeRobot writes an integer fps
    text = task_text or str(task or "equibot episodes")
    extras = store.extra_keys
    for k, (shape, _) in extras.items():
        if len(shape) > 2 or k in INDEX_KEYS or k.startswith(("observation.", "action")):
            raise ConversionError(f"the store's extra key {k!r} (shape {list(shape)}) cannot become a LeRobot feature")
    features: dict[str, dict] = {
        "observation.pointcloud": {"dtype": "float32", "shape": [store.num_points, 3], "names": ["point", "xyz"]},
        "observation.state": {"dtype": "float32", "shape": [store.state_layout.size], "names": layout_names(store.state_layout)},
        "action": {"dtype": "float32", "shape": [store.action_layout.size], "names": layout_names(store.action_layout)},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    }
    source_key = {"observation.pointcloud": "pc", "observation.state": "state", "action": "action"}
    for k, (shape, dtype) in extras.items():
        features[k] = {"dtype": np.dtype(dtype).name, "shape": list(shape) or [1], "names": None}
        source_key[k] = k
    hf = {k: _hf_feature(v["dtype"], tuple(v["shape"])) for k, v in features.items()}
    schema_meta = {b"huggingface": json.dumps({"info": {"features": hf}}).encode()}

    episodes_rows: list[dict[str, Any]] = []
    all_values: dict[str, list[np.ndarray]] = {k: [] for k in features}
    with staged_dir(out, overwrite) as tmp:
        (tmp / DATA_FILE).parent.mkdir(parents=True)
        writer = None
        start = 0
        try:
            for e in tqdm(range(store.num_episodes), desc="store -> lerobot", unit="episode", disable=not progress,
                          dynamic_ncols=True):
                ep = store.episode(e)
                t = len(ep["pc"])
                frame = np.arange(t, dtype=np.int64)
                values = {source: ep[key] for source, key in source_key.items()}
                values.update({"timestamp": (frame / fps).astype(np.float32), "frame_index": frame,
                               "episode_index": np.full(t, e, dtype=np.int64), "index": start + frame,
                               "task_index": np.zeros(t, dtype=np.int64)})
                table = _with_array2d_fields(pa, pa.table({k: _column(pa, values[k]) for k in features}), features)
                if writer is None:
                    writer = pq.ParquetWriter(tmp / DATA_FILE, table.schema.with_metadata(schema_meta), compression="snappy")
                writer.write_table(table.replace_schema_metadata(schema_meta))
                row = {"episode_index": e, "tasks": [text], "length": t, "data/chunk_index": 0, "data/file_index": 0,
                       "dataset_from_index": start, "dataset_to_index": start + t,
                       "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}
                for k in features:
                    for stat, v in _stats(values[k]).items():
                        row[f"stats/{k}/{stat}"] = _tolist(v)
                    all_values[k].append(np.asarray(values[k]))
                episodes_rows.append(row)
                start += t
        finally:
            if writer is not None:
                writer.close()
        (tmp / EPISODES_FILE).parent.mkdir(parents=True)
        pd.DataFrame(episodes_rows).to_parquet(tmp / EPISODES_FILE)
        pd.DataFrame({"task_index": [0]}, index=[text]).to_parquet(tmp / "meta/tasks.parquet")
        stats = {k: {s: _tolist(v) for s, v in _stats(np.concatenate(vs)).items()} for k, vs in all_values.items()}
        (tmp / "meta/stats.json").write_text(json.dumps(stats, indent=4))
        info = {
            "codebase_version": CODEBASE_VERSION, "robot_type": robot_type, "total_episodes": store.num_episodes,
            "total_frames": start, "total_tasks": 1, "chunks_size": 1000, "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 200, "fps": fps, "splits": {"train": f"0:{store.num_episodes}"},
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet", "video_path": None,
            "features": features,
            "equibot": {"state_layout": store.state_layout.to_dict(), "action_layout": store.action_layout.to_dict(),
                        "num_points": store.num_points, "task": task, "generator": store.generator,
                        "extra_keys": {k: {"shape": list(s), "dtype": np.dtype(d).str} for k, (s, d) in extras.items()}},
        }
        (tmp / "meta/info.json").write_text(json.dumps(info, indent=4))
    return {"episodes": store.num_episodes, "frames": start, "out": str(out)}


# ---------------------------------------------------------------------------------------------- reading
def _to_numpy(pa, column, rows: int, shape: tuple[int, ...], name: str, src: Path) -> np.ndarray:
    col = column.combine_chunks() if hasattr(column, "combine_chunks") else column
    if isinstance(col.type, pa.ExtensionType):  # datasets' Array2D, when datasets registered it
        col = col.storage
    flat = col
    for _ in range(len(shape) - (1 if shape == (1,) else 0)):
        flat = flat.flatten()
    values = flat.to_numpy(zero_copy_only=False)
    size = int(np.prod(shape))
    if len(values) != rows * size:
        raise ConversionError(f"{src}: {name} does not have {list(shape)} values in every frame; "
                              "variable-size features (e.g. clouds of varying size) are not supported")
    return values.reshape((rows, *shape) if shape != (1,) else (rows,))


def import_lerobot(src: str | os.PathLike, out: str | os.PathLike, task: str | None = None, overwrite: bool = False,
                   progress: bool = True) -> dict[str, Any]:
    """Read a LeRobotDataset v3.0 directory ``src`` into a new episode store ``out``.

    The layouts come from the dataset's ``"equibot"`` entry (written by :func:`export_lerobot`) or,
    for other datasets, from ``task``. Returns ``{"episodes", "frames", "out", "task"}``.

    Raises:
        ConversionError: not a v3.0 dataset, a feature is missing or of the wrong size, or the task is unknown.
    """
    pa, pq, _ = _libs()
    from tqdm.auto import tqdm

    from equibot.tasks import get_task

    src = Path(src)
    info_path = src / "meta/info.json"
    if not info_path.is_file():
        raise ConversionError(f"{src} is not a LeRobotDataset: it has no meta/info.json (download the dataset to a local directory first)")
    try:
        info = json.loads(info_path.read_text())
    except ValueError as exc:
        raise ConversionError(f"{info_path} is not valid JSON ({exc})") from None
    version = info.get("codebase_version")
    if version != CODEBASE_VERSION:
        raise ConversionError(
            f"{src} is a LeRobotDataset {version}; only {CODEBASE_VERSION} converts. Convert it with LeRobot first "
            "(python -m lerobot.datasets.v30.convert_dataset_v21_to_v30 --repo-id=...)"
        )
    feats = info.get("features", {})
    need = {"observation.pointcloud": None, "observation.state": None, "action": None}
    missing = [k for k in need if k not in feats]
    if missing:
        raise ConversionError(
            f"{src} has no {missing} feature(s) (it has {sorted(feats)}); this project learns from point clouds "
            "[N, 3] with a state and an action vector, so datasets of images alone do not convert"
        )
    pc_shape = tuple(feats["observation.pointcloud"]["shape"])
    if len(pc_shape) != 2 or pc_shape[1] != 3:
        raise ConversionError(f"{src}: observation.pointcloud has shape {list(pc_shape)}, expected [N, 3]")
    meta = info.get("equibot")
    extras: dict[str, tuple] = {}
    if meta is not None:
        state_layout, action_layout = Layout(meta["state_layout"]), Layout(meta["action_layout"])
        task_name = task or meta.get("task")
        if task is not None:
            spec = get_task(task)
            if (spec.state_layout, spec.action_layout) != (state_layout, action_layout):
                raise ConversionError(f"{src} holds episodes of another task ({meta.get('task')!r}), not {task!r}; "
                                      "leave --task out to keep the dataset's own layouts")
        extras = {k: (tuple(v["shape"]), np.dtype(v["dtype"])) for k, v in meta.get("extra_keys", {}).items() if k in feats}
        generator = dict(meta.get("generator") or {})
    else:
        if task is None:
            raise ConversionError(f"{src} was not written by equibot, so its layouts are unknown; give --task NAME "
                                  "(the task whose state and action layouts its vectors follow)")
        spec = get_task(task)
        state_layout, action_layout, task_name, generator = spec.state_layout, spec.action_layout, task, {}
    for key, layout in (("observation.state", state_layout), ("action", action_layout)):
        shape = tuple(feats[key]["shape"])
        if shape != (layout.size,):
            raise ConversionError(f"{src}: {key} has shape {list(shape)}, but the layout {layout} needs [{layout.size}]")
    generator.update({"converted_from": f"lerobot.{version}", "source": str(src.resolve()), "task": task_name,
                      "fps": info.get("fps")})
    files = sorted((src / "data").glob("*/*.parquet"))
    if not files:
        raise ConversionError(f"{src} has no data files (data/chunk-*/file-*.parquet)")
    columns = {"observation.pointcloud": ("pc", pc_shape), "observation.state": ("state", (state_layout.size,)),
               "action": ("action", (action_layout.size,))}
    columns.update({k: (k, shape or (1,)) for k, (shape, _) in extras.items()})
    with staged_store(out, state_layout, action_layout, pc_shape[0], generator, extra_keys=extras,
                      overwrite=overwrite) as store:
        pending: dict[str, list[np.ndarray]] = {}
        current = None

        def flush():
            if current is not None:
                store.append_episode(**{k: np.concatenate(v) for k, v in pending.items()})

        for path in tqdm(files, desc="lerobot -> store", unit="file", disable=not progress, dynamic_ncols=True):
            try:
                table = pq.read_table(path, columns=[*columns, "episode_index", "frame_index"])
            except Exception as exc:  # noqa: BLE001  (pyarrow's errors for missing columns / damaged files)
                raise ConversionError(f"{path} cannot be read as a LeRobot data file ({exc})") from None
            table = table.sort_by([("episode_index", "ascending"), ("frame_index", "ascending")])
            rows = table.num_rows
            ep_index = table["episode_index"].to_numpy()
            arrays = {key: _to_numpy(pa, table[name], rows, shape, name, path) for name, (key, shape) in columns.items()}
            for e in np.unique(ep_index):  # sorted
                sel = ep_index == e
                if e != current:
                    flush()
                    current, pending = int(e), {k: [] for k in arrays}
                for k, v in arrays.items():
                    pending[k].append(v[sel])
        flush()
        episodes, frames = store.num_episodes, store.num_frames
    return {"episodes": episodes, "frames": frames, "out": str(out), "task": task_name}
