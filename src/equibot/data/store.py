"""The episode store: demonstrations in a zarr v3 directory, Diffusion-Policy style.

On-disk format (``format_version`` 1)::

    <path>/                        zarr group; attributes below
      data/pc                      float32 [F, N, 3]  object points (world frame), N fixed per store
      data/state                   float32 [F, S]     laid out by ``state_layout`` (S = its size)
      data/action                  float32 [F, A]     laid out by ``action_layout`` (A = its size)
      data/<extra>                 <dtype> [F, *shape] optional extra keys declared at creation
      meta/episode_ends            int64   [E]        cumulative episode ends (exclusive), the commit log

``F`` is the total number of frames over all ``E`` episodes; episode ``i`` covers frames
``episode_ends[i-1] : episode_ends[i]`` (with ``episode_ends[-1] := 0``). Every frame of a store has the
same number of points ``N`` (``num_points``): a generator whose clouds vary in size resamples each one
to ``N`` before appending (the window dataset subsamples further at training time).

Group attributes: ``format`` (``"equibot.episodes"``), ``format_version``, ``state_layout`` and
``action_layout`` (``Layout.to_dict()`` lists), ``num_points``, ``extra_keys``
(``{name: {"shape": [...], "dtype": "..."}}``) and ``generator`` (free-form, JSON-serialisable
settings: generator name, its settings, seed, ...).

Integrity
---------
Data chunks are zstd-compressed with zstd's content checksum (stores created before that read
without it), so a truncated or overwritten chunk fails to decode instead of reading as wrong
numbers. Every read goes through this class, which turns a chunk that cannot be decoded, or a
``zarr.json`` that is not valid JSON, into a :class:`StoreError` naming the file and how to
regenerate the store; a store is never repaired by guessing.

Atomic appends
--------------
One process writes a store at a time (``open(path, "a")`` takes an exclusive ``flock`` on
``<path>/.writer.lock``; the kernel releases it if the writer dies). Parallel demo generation should
have its worker processes *return* episodes to the parent, which is the single writer.

:meth:`EpisodeStore.append_episode` writes in two phases:

1. **Data.** Each ``data/<key>`` array is resized to ``F + T`` frames and the new frames are written.
   Nothing refers to these frames yet.
2. **Commit.** ``meta/episode_ends`` grows by one entry (a rewrite of its ``zarr.json``) and the new
   cumulative end is written into its last chunk (one chunk file). That chunk write is the commit point.

zarr's local store writes every file to a temporary ``*.partial`` file and renames it into place, so
each file is either old or new, never torn. Readers trust only the **committed prefix** of
``episode_ends``: the longest prefix that is strictly increasing from a positive first entry. If a
writer dies between the resize and the chunk write of phase 2, the new entry reads as the fill value
0, which is not a valid end, and the episode is ignored. Readers never look at data beyond the last
committed end, so a writer killed anywhere loses at most the episode in progress. When a store is
opened for appending, the uncommitted tail is repaired: ``episode_ends`` is cut back to its committed
prefix, every data array is truncated to the last committed end, and stray ``*.partial`` files are
removed.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Sequence

import numpy as np
import zarr
from zarr.codecs import ZstdCodec

from equibot.geometry import Layout

try:  # POSIX advisory locks; without them (Windows) the single-writer rule is not enforced.
    import fcntl
except ImportError:  # pragma: no cover
    fcntl = None  # type: ignore[assignment]

__all__ = ["EpisodeStore", "StoreError", "FORMAT_VERSION"]

FORMAT = "equibot.episodes"
FORMAT_VERSION = 1
CORE_KEYS = ("pc", "state", "action")
REGENERATE = "regenerate the demos with `equibot demos` (or re-create the store with EpisodeStore.create)"
_LOCK_NAME = ".writer.lock"
_PARTIAL = re.compile(r"\.[0-9a-f]{32}\.partial$")
_CHUNK_BYTES = 1 << 20  # target uncompressed bytes per data chunk
_MAX_CHUNK_FRAMES = 4096
_ENDS_CHUNK = 4096

# Test hook: called with a stage name at each step of an append ("resized:<key>", "written:<key>",
# "before_commit", "ends_resized", "committed"). Tests set it to kill the process mid-append.
_crash_hook: Callable[[str], None] | None = None


def _checkpoint(stage: str) -> None:
    if _crash_hook is not None:
        _crash_hook(stage)


class StoreError(ValueError):
    """A store is missing, incomplete, corrupt or does not match what the caller expects."""


# --------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------


def _jsonable(value: Any, where: str) -> Any:
    """A JSON-compatible copy of ``value`` (numpy scalars/arrays and tuples converted)."""
    if isinstance(value, Mapping):
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise ValueError(f"{where} has a non-string key {k!r}; attribute keys must be strings")
            out[k] = _jsonable(v, f"{where}[{k!r}]")
        return out
    if isinstance(value, (list, tuple)):
        return [_jsonable(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist(), where)
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    if value is None or isinstance(value, (bool, int, float, str)):
        if isinstance(value, float) and not np.isfinite(value):
            raise ValueError(f"{where} is {value}; store attributes must be finite numbers")
        return value
    raise ValueError(
        f"{where} has a value of type {type(value).__name__} that cannot be stored as JSON; "
        "use numbers, strings, lists and dicts"
    )


def _chunk_frames(frame_shape: Sequence[int], itemsize: int) -> int:
    per_frame = max(1, int(np.prod(frame_shape, dtype=np.int64)) * itemsize)
    return int(max(1, min(_MAX_CHUNK_FRAMES, _CHUNK_BYTES // per_frame)))


def _compressor() -> ZstdCodec:
    """zstd with its content checksum: a damaged chunk fails to decode rather than reading as garbage."""
    return ZstdCodec(level=0, checksum=True)


def _bad_metadata(path: Path, name: str = "") -> Path | None:
    """The first ``zarr.json`` from the group down to array ``name`` that is not valid JSON, if any."""
    node = path
    for part in ["", *[p for p in name.split("/") if p]]:
        node = node / part if part else node
        meta = node / "zarr.json"
        if meta.is_file():
            try:
                json.loads(meta.read_bytes())
            except (ValueError, UnicodeDecodeError):
                return meta
    return None


def _committed_prefix(ends: np.ndarray) -> int:
    """Length of the longest prefix of ``ends`` that is strictly increasing from a positive start."""
    if len(ends) == 0:
        return 0
    ok = np.empty(len(ends), dtype=bool)
    ok[0] = ends[0] > 0
    ok[1:] = ends[1:] > ends[:-1]
    bad = np.flatnonzero(~ok)
    return int(bad[0]) if len(bad) else len(ends)


def _corrupt_metadata_error(meta: Path, store: Path, exc: BaseException) -> "StoreError":
    return StoreError(
        f"the episode store at {store} is corrupt: its metadata file {meta} is not valid JSON ({exc}); "
        + _regenerate_corrupt(store)
    )


def _regenerate_corrupt(path: Path) -> str:
    return (f"move {path} aside and regenerate it with `equibot demos --task TASK --num N --out {path}` "
            "(or re-create it with EpisodeStore.create)")


def _open_group(path: Path, mode: str) -> zarr.Group:
    try:
        return zarr.open_group(str(path), mode="r" if mode == "r" else "r+")
    except (ValueError, UnicodeDecodeError) as exc:
        bad = _bad_metadata(path)
        if bad is None:
            raise
        raise _corrupt_metadata_error(bad, path, exc) from None


def _as_layout(layout: Layout | Sequence[Any], what: str) -> Layout:
    if isinstance(layout, Layout):
        return layout
    try:
        return Layout(layout)
    except Exception as exc:  # noqa: BLE001
        raise ValueError(f"{what} is not a valid layout: {exc}") from exc


# --------------------------------------------------------------------------------------------
# the store
# --------------------------------------------------------------------------------------------


class EpisodeStore:
    """Episodes of (``pc`` [T, N, 3], ``state`` [T, S], ``action`` [T, A], extras) in a zarr directory.

    Create with :meth:`create`, open with :meth:`open`. See the module docstring for the format and
    the atomic-append design. Use as a context manager (or call :meth:`close`) to release the writer
    lock of a store opened for appending.
    """

    def __init__(self, path: Path, group: zarr.Group, mode: str, lock_fd: int | None = None):
        # Use EpisodeStore.create / EpisodeStore.open rather than this constructor.
        self.path = path
        self.mode = mode
        self._group = group
        self._lock_fd = lock_fd
        try:
            self._validate()
            if mode == "a":
                self._repair()
            self._ends = self._read_committed_ends()
        except BaseException:
            self._lock_fd = None  # the caller (open) releases the lock; __del__ must not close it twice
            raise

    # ---- construction ----------------------------------------------------------------------
    @classmethod
    def create(
        cls,
        path: str | os.PathLike,
        state_layout: Layout | Sequence[Any],
        action_layout: Layout | Sequence[Any],
        num_points: int,
        generator: Mapping[str, Any] | None = None,
        extra_keys: Mapping[str, tuple[Sequence[int], Any]] | None = None,
        overwrite: bool = False,
    ) -> "EpisodeStore":
        """Create an empty store at ``path`` and return it open for appending (``mode="a"``).

        Args:
            path: a directory that does not exist yet (or is empty; with ``overwrite`` it is replaced).
            state_layout, action_layout: layouts of the per-frame ``state`` [S] and ``action`` [A].
            num_points: N, the number of points of every frame's cloud ``pc`` [N, 3].
            generator: free-form JSON-serialisable settings (e.g. ``{"name": ..., "settings": ..., "seed": ...}``).
            extra_keys: ``{name: (per_frame_shape, dtype)}`` for additional ``data/<name>`` arrays
                [F, *per_frame_shape]; every episode must then provide them.
            overwrite: delete an existing store (or any directory) at ``path`` first.
        """
        path = Path(path)
        state_layout = _as_layout(state_layout, "state_layout")
        action_layout = _as_layout(action_layout, "action_layout")
        if not isinstance(num_points, (int, np.integer)) or isinstance(num_points, bool) or num_points < 1:
            raise ValueError(f"num_points is {num_points!r}; it must be a positive integer (points per frame)")
        num_points = int(num_points)
        extras: dict[str, dict[str, Any]] = {}
        for name, spec in (extra_keys or {}).items():
            if not isinstance(name, str) or not name or "/" in name or name.startswith(".") or name in CORE_KEYS:
                raise ValueError(
                    f"extra key {name!r} is not allowed; use a non-empty name without '/' other than {CORE_KEYS}"
                )
            try:
                shape, dtype = spec
                shape = tuple(int(s) for s in shape)
                dtype = np.dtype(dtype)
            except Exception as exc:  # noqa: BLE001
                raise ValueError(
                    f"extra key {name!r} has spec {spec!r}; give (per_frame_shape, dtype), e.g. ((3,), 'float32')"
                ) from exc
            if any(s < 1 for s in shape) or dtype.kind not in "biuf":
                raise ValueError(
                    f"extra key {name!r} has shape {shape} and dtype {dtype}; sizes must be positive and "
                    "the dtype boolean, integer or float"
                )
            extras[name] = {"shape": list(shape), "dtype": dtype.str}
        attrs = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "state_layout": state_layout.to_dict(),
            "action_layout": action_layout.to_dict(),
            "num_points": num_points,
            "extra_keys": extras,
            "generator": _jsonable(dict(generator or {}), "generator"),
        }

        if path.exists():
            if overwrite:
                shutil.rmtree(path) if path.is_dir() else path.unlink()
            elif not path.is_dir() or any(path.iterdir()):
                raise StoreError(f"{path} already exists; pass overwrite=True to replace it, or choose a new path")
        group = zarr.open_group(str(path), mode="w")
        specs = {
            "pc": ((num_points, 3), np.dtype(np.float32)),
            "state": ((state_layout.size,), np.dtype(np.float32)),
            "action": ((action_layout.size,), np.dtype(np.float32)),
            **{k: (tuple(v["shape"]), np.dtype(v["dtype"])) for k, v in extras.items()},
        }
        for key, (shape, dtype) in specs.items():
            group.create_array(
                f"data/{key}",
                shape=(0, *shape),
                chunks=(_chunk_frames(shape, dtype.itemsize), *shape),
                dtype=dtype,
                fill_value=0,
                compressors=_compressor(),
            )
        group.create_array("meta/episode_ends", shape=(0,), chunks=(_ENDS_CHUNK,), dtype=np.int64, fill_value=0,
                           compressors=_compressor())
        group.attrs.update(attrs)  # written last: a store without attributes was never finished
        return cls.open(path, mode="a")

    @classmethod
    def open(cls, path: str | os.PathLike, mode: str = "r") -> "EpisodeStore":
        """Open an existing store: ``mode="r"`` to read, ``"a"`` to append (one writer at a time).

        Raises:
            StoreError: the path does not exist or is not a complete episode store (the message
                names the missing array or attribute), or another process holds it for writing.
        """
        if mode not in ("r", "a"):
            raise ValueError(f"mode is {mode!r}; use 'r' (read) or 'a' (append)")
        path = Path(path)
        if not path.exists():
            raise StoreError(f"no episode store at {path}: the path does not exist; {REGENERATE}")
        if not (path / "zarr.json").is_file():
            raise StoreError(f"{path} is not a zarr v3 group (no zarr.json); {REGENERATE}")
        lock_fd = cls._acquire_lock(path) if mode == "a" else None
        try:
            group = _open_group(path, mode)
            return cls(path, group, mode, lock_fd)
        except BaseException:
            cls._release_lock(lock_fd)
            raise

    @staticmethod
    def _acquire_lock(path: Path) -> int | None:
        if fcntl is None:  # pragma: no cover
            return None
        fd = os.open(path / _LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            os.close(fd)
            raise StoreError(
                f"{path} is already open for appending by another writer (a process or an open "
                "EpisodeStore); a store has one writer at a time (have parallel workers return episodes "
                "to a single writing process, and close() a store when done)"
            ) from exc
        return fd

    @staticmethod
    def _release_lock(fd: int | None) -> None:
        if fd is not None:
            try:
                if fcntl is not None:
                    fcntl.flock(fd, fcntl.LOCK_UN)
            finally:
                os.close(fd)

    def close(self) -> None:
        """Release the writer lock (a no-op for a read-only store). The object stays readable."""
        self._release_lock(self._lock_fd)
        self._lock_fd = None
        if self.mode == "a":
            self.mode = "r"

    def __enter__(self) -> "EpisodeStore":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # noqa: BLE001
            pass

    # ---- validation and repair -------------------------------------------------------------
    def _validate(self) -> None:
        attrs = dict(self._group.attrs)
        where = f"the episode store at {self.path}"
        for name in ("format_version", "state_layout", "action_layout", "num_points"):
            if name not in attrs:
                raise StoreError(
                    f"{where} has no {name!r} attribute (an unfinished or foreign store); {REGENERATE}"
                )
        if attrs.get("format", FORMAT) != FORMAT:
            raise StoreError(f"{where} has format {attrs['format']!r}, not {FORMAT!r}; {REGENERATE}")
        if int(attrs["format_version"]) > FORMAT_VERSION:
            raise StoreError(
                f"{where} has format version {attrs['format_version']}, newer than this equibot's "
                f"{FORMAT_VERSION}; upgrade equibot or {REGENERATE}"
            )
        try:
            self._state_layout = Layout.from_dict(attrs["state_layout"])
            self._action_layout = Layout.from_dict(attrs["action_layout"])
        except Exception as exc:  # noqa: BLE001
            raise StoreError(f"{where} has an unreadable layout attribute ({exc}); {REGENERATE}") from exc
        self._num_points = int(attrs["num_points"])
        self._extra = {k: (tuple(v["shape"]), np.dtype(v["dtype"])) for k, v in attrs.get("extra_keys", {}).items()}
        self._generator = attrs.get("generator", {}) or {}
        self._format_version = int(attrs["format_version"])

        expected = {
            "pc": ((self._num_points, 3), np.dtype(np.float32)),
            "state": ((self._state_layout.size,), np.dtype(np.float32)),
            "action": ((self._action_layout.size,), np.dtype(np.float32)),
            **self._extra,
        }
        # meta/episode_ends first: a writer grows the data arrays before it commits an episode in
        # episode_ends, so data arrays opened *after* it are at least as long as what it commits
        # (opened before it, they could be older than a commit made in between).
        self._ends_arr = self._get_array("meta/episode_ends")
        self._arrays: dict[str, zarr.Array] = {}
        for key, (shape, dtype) in expected.items():
            arr = self._get_array(f"data/{key}")
            if tuple(arr.shape[1:]) != shape or arr.dtype != dtype:
                raise StoreError(
                    f"{where}: array data/{key} has per-frame shape {tuple(arr.shape[1:])} and dtype "
                    f"{arr.dtype}, but the attributes imply {shape} and {dtype}; {REGENERATE}"
                )
            self._arrays[key] = arr
        if self._ends_arr.ndim != 1 or self._ends_arr.dtype != np.int64:
            raise StoreError(f"{where}: meta/episode_ends must be int64 [E], found {self._ends_arr.dtype} {self._ends_arr.shape}")

    def _get_array(self, name: str) -> zarr.Array:
        try:
            arr = self._group[name]
        except KeyError:
            raise StoreError(f"the episode store at {self.path} has no array {name!r}; {REGENERATE}") from None
        except (ValueError, UnicodeDecodeError) as exc:
            bad = _bad_metadata(self.path, name)
            if bad is None:
                raise
            raise _corrupt_metadata_error(bad, self.path, exc) from None
        if not isinstance(arr, zarr.Array):
            raise StoreError(f"the episode store at {self.path}: {name!r} is not an array; {REGENERATE}")
        return arr

    def _read(self, name: str, arr: zarr.Array, start: int = 0, stop: int | None = None) -> np.ndarray:
        """``arr[start:stop]`` (frames), or a :class:`StoreError` naming the chunk file that cannot be decoded."""
        stop = arr.shape[0] if stop is None else stop
        try:
            return np.asarray(arr[start:stop])
        except Exception as exc:  # noqa: BLE001  (codec errors have no common type)
            step = arr.chunks[0]
            for c in range(start // step, -(-stop // step)):
                try:
                    arr[c * step : min((c + 1) * step, arr.shape[0])]
                except Exception:  # noqa: BLE001
                    key = arr.metadata.chunk_key_encoding.encode_chunk_key((c, *[0] * (arr.ndim - 1)))
                    chunk = self.path / name / key
                    raise StoreError(
                        f"the episode store at {self.path} is corrupt: chunk file {chunk} of {name} cannot be "
                        f"read ({exc}); {_regenerate_corrupt(self.path)}"
                    ) from None
            raise

    def _read_committed_ends(self) -> np.ndarray:
        raw = np.asarray(self._read("meta/episode_ends", self._ends_arr), dtype=np.int64)
        ends = raw[: _committed_prefix(raw)]
        total = int(ends[-1]) if len(ends) else 0
        for key, arr in self._arrays.items():
            if arr.shape[0] < total:
                raise StoreError(
                    f"the episode store at {self.path} is corrupt: data/{key} has {arr.shape[0]} frames but "
                    f"meta/episode_ends commits {total}; {REGENERATE}"
                )
        return ends

    def _repair(self) -> None:
        """Drop whatever an interrupted writer left beyond the last commit (append mode only)."""
        for root, _dirs, files in os.walk(self.path):
            for f in files:
                if _PARTIAL.search(f):
                    Path(root, f).unlink(missing_ok=True)
        raw = np.asarray(self._read("meta/episode_ends", self._ends_arr), dtype=np.int64)
        n = _committed_prefix(raw)
        if n < len(raw):
            self._ends_arr.resize((n,))
        total = int(raw[n - 1]) if n else 0
        for key, arr in self._arrays.items():
            if arr.shape[0] > total:
                arr.resize((total, *arr.shape[1:]))

    # ---- properties -------------------------------------------------------------------------
    @property
    def state_layout(self) -> Layout:
        return self._state_layout

    @property
    def action_layout(self) -> Layout:
        return self._action_layout

    @property
    def num_points(self) -> int:
        """N, the number of points of every frame's ``pc`` [N, 3]."""
        return self._num_points

    @property
    def generator(self) -> dict[str, Any]:
        """The generator settings recorded at creation (a copy)."""
        return json.loads(json.dumps(self._generator))

    @property
    def format_version(self) -> int:
        return self._format_version

    @property
    def keys(self) -> tuple[str, ...]:
        """Data keys: ``("pc", "state", "action", *extras)``."""
        return tuple(self._arrays)

    @property
    def extra_keys(self) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
        """``{name: (per_frame_shape, dtype)}`` of the extra data keys."""
        return dict(self._extra)

    @property
    def episode_ends(self) -> np.ndarray:
        """Committed cumulative episode ends, int64 [E] (a copy)."""
        return self._ends.copy()

    @property
    def num_episodes(self) -> int:
        return len(self._ends)

    def __len__(self) -> int:
        return self.num_episodes

    @property
    def num_frames(self) -> int:
        """Total committed frames F."""
        return int(self._ends[-1]) if len(self._ends) else 0

    @property
    def episode_lengths(self) -> np.ndarray:
        """Frames per episode, int64 [E]."""
        return np.diff(self._ends, prepend=0)

    def episode_range(self, i: int) -> tuple[int, int]:
        """``(start, end)`` frame indices of episode ``i`` (negative indices count from the end)."""
        n = self.num_episodes
        if not isinstance(i, (int, np.integer)) or isinstance(i, bool):
            raise TypeError(f"episode index must be an integer, got {type(i).__name__}")
        if not -n <= i < n:
            raise IndexError(f"episode index {i} is out of range; the store has {n} episodes")
        i = int(i) % n
        return (int(self._ends[i - 1]) if i else 0), int(self._ends[i])

    def episode(self, i: int) -> dict[str, np.ndarray]:
        """Episode ``i`` as numpy arrays: ``pc`` [T, N, 3], ``state`` [T, S], ``action`` [T, A], extras [T, ...]."""
        start, end = self.episode_range(i)
        return {k: self._read(f"data/{k}", arr, start, end) for k, arr in self._arrays.items()}

    def __iter__(self) -> Iterator[dict[str, np.ndarray]]:
        for i in range(self.num_episodes):
            yield self.episode(i)

    def load(self, keys: Sequence[str] | None = None) -> dict[str, np.ndarray]:
        """All committed frames of ``keys`` (default: all) as numpy arrays [F, ...]."""
        keys = self.keys if keys is None else tuple(keys)
        missing = [k for k in keys if k not in self._arrays]
        if missing:
            raise KeyError(f"the store has no data keys {missing}; its keys are {list(self.keys)}")
        end = self.num_frames
        return {k: self._read(f"data/{k}", self._arrays[k], 0, end) for k in keys}

    @classmethod
    def open_to_continue(cls, path: str | os.PathLike, state_layout: Layout, action_layout: Layout, key: str,
                         writer: str) -> "EpisodeStore":
        """Open a store that ``writer`` (a command, e.g. ``equibot demos``) made earlier, to append to
        it: the layouts must be the task's and the store must have the writer's extra ``key``; every
        committed chunk is read once (:meth:`verify`), so damage is reported now, by file.

        Raises:
            ValueError: the store holds another task's episodes or was written by something else.
            StoreError: the store is missing, incomplete or damaged.
        """
        store = cls.open(path, "a")
        try:
            if store.state_layout != state_layout or store.action_layout != action_layout:
                raise ValueError(f"{path} holds episodes of another task (its layouts differ); choose another --out")
            if key not in store.extra_keys:
                raise ValueError(f"{path} was not written by `{writer}` (it records no {key!r}); choose another --out")
            store.verify()
        except BaseException:
            store.close()
            raise
        return store

    def verify(self) -> None:
        """Read every committed frame of every array once, chunk by chunk.

        Raises:
            StoreError: naming the first chunk file that cannot be decoded.
        """
        end = self.num_frames
        for key, arr in self._arrays.items():
            step = arr.chunks[0]
            for start in range(0, end, step):
                self._read(f"data/{key}", arr, start, min(start + step, end))

    def refresh(self) -> None:
        """Re-read ``episode_ends`` (a reader following a store that another process appends to)."""
        self._group = _open_group(self.path, self.mode)
        self._validate()
        self._ends = self._read_committed_ends()

    def __repr__(self) -> str:
        return (
            f"EpisodeStore({str(self.path)!r}, mode={self.mode!r}, episodes={self.num_episodes}, "
            f"frames={self.num_frames}, num_points={self.num_points}, state={self.state_layout}, "
            f"action={self.action_layout})"
        )

    # ---- writing ----------------------------------------------------------------------------
    def _check(self, key: str, x: Any, shape: tuple[int, ...], dtype: np.dtype, length: int | None) -> np.ndarray:
        arr = np.asarray(x.detach().cpu().numpy() if hasattr(x, "detach") else x)
        if arr.ndim != len(shape) + 1 or tuple(arr.shape[1:]) != shape or (length is not None and arr.shape[0] != length):
            expect = ", ".join(["T" if length is None else str(length), *map(str, shape)])
            why = "" if length is None else f" (T = {length} frames, from pc)"
            raise ValueError(f"episode key {key!r} has shape {tuple(arr.shape)}, expected [{expect}]{why}")
        if arr.shape[0] < 1:
            raise ValueError(f"episode key {key!r} has 0 frames; an episode needs at least 1 frame")
        if arr.dtype.kind not in "biuf" or (dtype.kind != "f" and not np.can_cast(arr.dtype, dtype, "same_kind")):
            raise ValueError(f"episode key {key!r} has dtype {arr.dtype}, expected {dtype} (or a type castable to it)")
        if arr.dtype.kind == "f" and not np.isfinite(arr).all():
            bad = int((~np.isfinite(arr)).reshape(arr.shape[0], -1).any(-1).argmax())
            raise ValueError(f"episode key {key!r} has NaN or inf values (first at frame {bad}); all values must be finite")
        out = arr.astype(dtype, copy=False)
        if dtype.kind == "f" and not np.isfinite(out).all():
            raise ValueError(f"episode key {key!r} overflows {dtype}; values must fit in {dtype}")
        return out

    def append_episode(self, pc: Any, state: Any, action: Any, **extra: Any) -> int:
        """Validate and atomically append one episode; returns its index.

        Args:
            pc: [T, N, 3] object points with N = :attr:`num_points` (any real dtype; stored float32).
            state: [T, S] laid out by :attr:`state_layout`.
            action: [T, A] laid out by :attr:`action_layout`.
            **extra: one [T, *shape] array for each extra key declared at creation.

        Raises:
            ValueError: a key is missing, unknown, mis-shaped, of a wrong dtype or not finite
                (nothing is written).
            StoreError: the store is not open for appending.
        """
        if self.mode != "a":
            raise StoreError(f"the store at {self.path} is open read-only; open it with EpisodeStore.open(path, mode='a')")
        unknown = sorted(set(extra) - set(self._extra))
        if unknown:
            raise ValueError(
                f"episode has unknown keys {unknown}; this store's extra keys are {sorted(self._extra)} "
                "(declare extras with EpisodeStore.create(..., extra_keys=...))"
            )
        missing = sorted(set(self._extra) - set(extra))
        if missing:
            raise ValueError(f"episode is missing the extra keys {missing} that this store declares")
        f32 = np.dtype(np.float32)
        values = {"pc": self._check("pc", pc, (self._num_points, 3), f32, None)}
        T = values["pc"].shape[0]
        values["state"] = self._check("state", state, (self._state_layout.size,), f32, T)
        values["action"] = self._check("action", action, (self._action_layout.size,), f32, T)
        for k, (shape, dtype) in self._extra.items():
            values[k] = self._check(k, extra[k], shape, dtype, T)

        start = self.num_frames
        end = start + T
        # Phase 1: data beyond the committed end (invisible to readers until phase 2).
        for k, v in values.items():
            arr = self._arrays[k]
            arr.resize((end, *arr.shape[1:]))
            _checkpoint(f"resized:{k}")
            arr[start:end] = v
            _checkpoint(f"written:{k}")
        _checkpoint("before_commit")
        # Phase 2: commit. Until the chunk write lands, the new entry reads as fill value 0 (invalid).
        n = self.num_episodes
        self._ends_arr.resize((n + 1,))
        _checkpoint("ends_resized")
        self._ends_arr[n] = end
        self._ends = np.append(self._ends, np.int64(end))
        _checkpoint("committed")
        return n

    def merge_from(self, other: "str | os.PathLike | EpisodeStore") -> int:
        """Append every episode of another store with the same layouts, N and extras; returns how many."""
        src = other if isinstance(other, EpisodeStore) else EpisodeStore.open(other, "r")
        if (src.state_layout, src.action_layout, src.num_points) != (self.state_layout, self.action_layout, self.num_points):
            raise StoreError(
                f"cannot merge {src.path} into {self.path}: layouts or num_points differ "
                f"(state {src.state_layout} vs {self.state_layout}, action {src.action_layout} vs "
                f"{self.action_layout}, N {src.num_points} vs {self.num_points})"
            )
        if src.extra_keys != self.extra_keys:
            raise StoreError(f"cannot merge {src.path} into {self.path}: extra keys {src.extra_keys} vs {self.extra_keys}")
        for ep in src:
            self.append_episode(**ep)
        return src.num_episodes
