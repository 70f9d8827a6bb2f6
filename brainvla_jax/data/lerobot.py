"""A LeRobotDataset on disk, codebase version v3.0 (what `brainvla export --format lerobot` writes; docs/export.md).

v3.0 is the layout LeRobot reads since 0.4 (the newest LeRobot that installs on Python 3.11 is 0.4.4; v2.1
datasets, with ``meta/episodes.jsonl`` and one parquet per episode, it only converts). The layout::

    meta/info.json                            codebase_version "v3.0", fps, features {name: dtype, shape,
                                              names}, totals, splits {name: "from:to" episodes}, path templates
    meta/tasks.parquet                        one row per task string (the index), column task_index
    meta/episodes/chunk-000/file-000.parquet  one row per episode: episode_index, tasks, length,
                                              dataset_from_index / dataset_to_index (global frame rows),
                                              data/chunk_index, data/file_index, meta/episodes/chunk_index, ...
    meta/stats.json                           per feature: min, max, mean, std, count (images per channel)
    data/chunk-000/file-000.parquet           one row per frame: the features plus timestamp, frame_index,
                                              episode_index, index, task_index

Images are stored in the data parquet (feature dtype ``image``: a struct of PNG ``bytes`` and ``path``, the
storage of ``datasets.Image``), not as mp4: no video encoder is needed and every frame is exact. pyarrow is
the one extra dependency (``pip install pyarrow``; the error says so when it is missing).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

CODEBASE_VERSION = "v3.0"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
CHUNKS_SIZE = 1000  # files per chunk folder (LeRobot's default)
FILE_MB = 100  # a new data file starts once one holds this much (LeRobot's default)
DEFAULT_FEATURES = {"timestamp": ("float32", [1]), "frame_index": ("int64", [1]), "episode_index": ("int64", [1]),
                    "index": ("int64", [1]), "task_index": ("int64", [1])}


def _pyarrow():
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError as e:
        raise ValueError("`--format lerobot` writes parquet through pyarrow, which is not installed: "
                         "`pip install pyarrow` (or `pip install 'brainvla[export]'`)") from e
    return pa, pq


def _column(pa, dtype: str, shape, values):
    """An arrow column of ``values`` [n, *shape] for a LeRobot feature (image: list of PNG bytes)."""
    if dtype == "image":
        return pa.array([{"bytes": b, "path": None} for b in values],
                        pa.struct([("bytes", pa.binary()), ("path", pa.string())]))
    a = np.asarray(values)
    arrow_t = pa.from_numpy_dtype(np.dtype(dtype))
    if list(shape) == [1]:
        return pa.array(a.reshape(-1).astype(dtype), arrow_t)
    if len(shape) == 1:
        return pa.FixedSizeListArray.from_arrays(pa.array(a.reshape(-1).astype(dtype), arrow_t), int(shape[0]))
    inner = pa.FixedSizeListArray.from_arrays(pa.array(a.reshape(-1).astype(dtype), arrow_t), int(shape[-1]))
    return pa.ListArray.from_arrays(np.arange(0, len(inner) + 1, shape[-2], dtype=np.int32), inner) \
        if len(shape) == 2 else _too_deep(shape)


def _too_deep(shape):
    raise ValueError(f"LeRobot export supports features of rank <= 2 per frame, got shape {shape}")


class LeRobotWriter:
    """Writes episodes (frames in order) into ``root``; :meth:`close` writes the metadata.

    features: {name: {"dtype", "shape", "names"}} of the non-default features (LeRobot's info.json schema).
    """

    def __init__(self, root, features: dict, fps: int, robot_type: str | None = None):
        self.pa, self.pq = _pyarrow()
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.features = {k: dict(v, shape=list(v["shape"])) for k, v in features.items()}
        self.fps, self.robot_type = int(fps), robot_type
        self.tasks: dict[str, int] = {}
        self.episodes: list[dict] = []
        self.frames = 0
        self._file = (0, 0)  # (chunk, file) of the data file being written
        self._writer, self._bytes = None, 0
        self._stats: dict[str, list] = {}
        self.splits: dict[str, list[int]] = {}

    def _task_index(self, task: str) -> int:
        return self.tasks.setdefault(task, len(self.tasks))

    def add(self, frames: dict[str, object], tasks: list[str], split: str, extra: dict | None = None) -> None:
        """One episode: ``frames`` {feature name: values of every frame}, ``tasks`` the task string per frame."""
        pa = self.pa
        n = len(tasks)
        ep = len(self.episodes)
        cols, names = [], []
        for k, ft in self.features.items():
            if k not in frames:
                raise ValueError(f"LeRobot episode lacks feature {k!r} (has {sorted(frames)})")
            v = frames[k]
            if len(v) != n:
                raise ValueError(f"LeRobot feature {k!r}: expected {n} frames, got {len(v)}")
            cols.append(_column(pa, ft["dtype"], ft["shape"], v))
            names.append(k)
            if ft["dtype"] != "image":
                self._accumulate(k, v)
        ti = np.array([self._task_index(t) for t in tasks], np.int64)
        defaults = dict(timestamp=np.arange(n, dtype=np.float32) / self.fps, frame_index=np.arange(n),
                        episode_index=np.full(n, ep), index=self.frames + np.arange(n), task_index=ti)
        for k, (dt, _) in DEFAULT_FEATURES.items():
            cols.append(pa.array(np.asarray(defaults[k]).astype(dt)))
            names.append(k)
        table = pa.Table.from_arrays(cols, names=names)
        if self._writer is None or self._bytes >= FILE_MB * 2**20:
            self._next_file(table.schema)
        self._writer.write_table(table)
        self._bytes += table.nbytes
        chunk, file = self._file
        self.episodes.append({"episode_index": ep, "tasks": sorted(set(tasks), key=tasks.index), "length": n,
                              "data/chunk_index": chunk, "data/file_index": file,
                              "dataset_from_index": self.frames, "dataset_to_index": self.frames + n,
                              "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0, **(extra or {})})
        self.splits.setdefault(split, []).append(ep)
        self.frames += n

    def _next_file(self, schema):
        if self._writer is not None:
            self._writer.close()
            chunk, file = self._file
            self._file = (chunk + 1, 0) if file + 1 >= CHUNKS_SIZE else (chunk, file + 1)
        path = self.root / DATA_PATH.format(chunk_index=self._file[0], file_index=self._file[1])
        path.parent.mkdir(parents=True, exist_ok=True)
        self._writer, self._bytes = self.pq.ParquetWriter(path, schema, compression="snappy"), 0

    def _accumulate(self, k: str, v) -> None:
        """Running min / max / sum / sum of squares / count of feature ``k`` (no frames kept in memory)."""
        a = np.asarray(v, np.float64).reshape(len(v), -1)
        st = self._stats.get(k)
        if st is None:
            st = self._stats[k] = [a.min(0), a.max(0), np.zeros(a.shape[1]), np.zeros(a.shape[1]), 0]
        st[0], st[1] = np.minimum(st[0], a.min(0)), np.maximum(st[1], a.max(0))
        st[2], st[3], st[4] = st[2] + a.sum(0), st[3] + (a * a).sum(0), st[4] + len(a)

    def _feature_stats(self) -> dict:
        out = {}
        for k, (lo, hi, s1, s2, n) in self._stats.items():
            shape = self.features[k]["shape"]
            mean = s1 / n
            std = np.sqrt(np.maximum(s2 / n - mean * mean, 0.0))
            out[k] = {nm: x.reshape(shape).tolist() for nm, x in (("min", lo), ("max", hi), ("mean", mean),
                                                                   ("std", std))}
            out[k]["count"] = [int(n)]
        return out

    def close(self, image_stats: dict | None = None) -> Path:
        pa, pq = self.pa, self.pq
        if self._writer is not None:
            self._writer.close()
        ep_path = self.root / EPISODES_PATH.format(chunk_index=0, file_index=0)
        ep_path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist(self.episodes), ep_path)
        tasks = sorted(self.tasks, key=self.tasks.get)
        import pandas as pd  # LeRobot reads the tasks table with pandas: the task strings are its index

        pd.DataFrame({"task_index": np.arange(len(tasks), dtype=np.int64)}, index=tasks).to_parquet(
            self.root / "meta" / "tasks.parquet")
        for s, e in self.splits.items():
            if max(e) - min(e) + 1 != len(e):
                raise ValueError(f"LeRobot splits are episode ranges: the episodes of split {s!r} must be "
                                 f"contiguous, got {e}")
        stats = {**self._feature_stats(), **(image_stats or {})}
        (self.root / "meta" / "stats.json").write_text(json.dumps(stats))
        feats = {**self.features, **{k: {"dtype": dt, "shape": sh, "names": None}
                                     for k, (dt, sh) in DEFAULT_FEATURES.items()}}
        info = {"codebase_version": CODEBASE_VERSION, "robot_type": self.robot_type,
                "total_episodes": len(self.episodes), "total_frames": self.frames, "total_tasks": len(tasks),
                "chunks_size": CHUNKS_SIZE, "data_files_size_in_mb": FILE_MB, "video_files_size_in_mb": 200,
                "fps": self.fps, "splits": {s: f"{min(e)}:{max(e) + 1}" for s, e in self.splits.items()},
                "data_path": DATA_PATH, "video_path": None, "features": feats}
        (self.root / "meta" / "info.json").write_text(json.dumps(info, indent=1))
        return self.root

