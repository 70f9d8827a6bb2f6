"""Writing the episode store; the layout and the reader are :mod:`brainvla_jax.data.episode_store`
(:class:`EpisodeStore` is re-exported here, where callers import it). *Building* a store from recordings replays
every trial in the scene, so it is a stage (:func:`brainvla_jax.stages.build.build_from_recordings`, `brainvla
build`): this data package imports no simulator (tests/test_import_rules.py).

One HDF5 file per dataset holds, per session, the spike data (for causal windows) and the 20 ms grid, and per
episode (D1: a trial with its task segments; D2: a trial) the ground-truth replay: env states (qpos, mocap),
proprio, actions, action chunks, instruction ids, segment bounds and tasks, eval mask, GT measurements for the
success criteria and the item/target placement. Frames are **rendered on demand** from the stored states
(batched on the accelerator); ``brainvla build --export-frames`` writes them out.

Writing (:func:`write_store`) is atomic and exclusive (:mod:`brainvla_jax.outputs`): the file is assembled in
memory, its size checked against the free space, written under a unique temporary name beside the target,
fsync-ed and renamed, under an advisory lock; a file at the target that is not an episode store is refused
unless ``force``. ``dataset_statistics.json`` beside the store is merged (other datasets' entries kept).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path
from typing import Sequence

import h5py
import numpy as np

from brainvla_jax.data.episode_store import (ACTION_DIM, CHUNK, SCHEMA_VERSION, EpisodeStore, attrs_digest,
                                             is_episode_store)


def action_chunks(actions: np.ndarray, chunk: int = CHUNK) -> tuple[np.ndarray, np.ndarray]:
    """Chunks of the next ``chunk`` actions for every bin of one episode.

    actions: [n, D] -> (chunks [n, chunk, D], mask [n, chunk]); steps past the episode end are zero and masked
    (ours: OFT pads the tail of an episode; masking keeps the L1 loss honest).

    >>> c, m = action_chunks(np.arange(3.0)[:, None], chunk=2)
    >>> c[:, :, 0].tolist(), m.tolist()
    ([[0.0, 1.0], [1.0, 2.0], [2.0, 0.0]], [[True, True], [True, True], [True, False]])
    """
    n, d = actions.shape
    idx = np.arange(n)[:, None] + np.arange(chunk)[None, :]
    mask = idx < n
    chunks = np.where(mask[..., None], actions[np.minimum(idx, n - 1)], 0.0).astype(np.float32)
    return chunks, mask


# ------------------------------------------------------------------------------------------------------------
# Writing

class _Writer:
    """Datasets with fletcher32 checksums (chunked; empty ones get a resizable 1-row chunk) and a running
    sha256 of everything written (the store's ``content_sha256``)."""

    COMP = dict(compression="gzip", compression_opts=4, shuffle=True)

    def __init__(self):
        self.h = hashlib.sha256()

    def __call__(self, group, name, data, compress=False):
        data = np.asarray(data)
        kw = dict(fletcher32=True, **(self.COMP if compress and data.size else {}))
        if data.size:
            kw["chunks"] = True
        elif 0 in data.shape[1:]:
            kw = {}  # nothing to checksum, and HDF5 cannot chunk a zero-width row
        else:
            kw.update(chunks=(1,) + data.shape[1:] if data.ndim else None, maxshape=(None,) + data.shape[1:])
        group.create_dataset(name, data=data, **kw)
        self.h.update(f"{group.name}/{name}:{data.dtype.str}:{data.shape}".encode())
        self.h.update(np.ascontiguousarray(data).tobytes())


def check_output_path(path: str | Path, force: bool = False) -> Path:
    """Refuse to replace something at ``path`` that is not an episode store (unless ``force``)."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"--out {path} is a directory; give the episode store file to write, e.g. {path}/episodes.h5")
    if path.exists() and not force and not is_episode_store(path):
        raise ValueError(f"--out {path} exists and is not an episode store; refusing to replace it. Pick another "
                         "path, or pass --force to replace it.")
    return path


def write_store(path: str | Path, *, dataset: str, n_units: int, stats: dict, pose_map: tuple[np.ndarray, np.ndarray],
                sessions: Sequence[dict], episodes: Sequence[dict], chunk: int = CHUNK, force: bool = False) -> Path:
    """Write a store atomically and exclusively (see the module docstring).

    sessions: dicts with session_id, path, split, day, spike_times, spike_units, bin_end.
    episodes: dicts with session, trial, start_bin, stop_bin, split, init_pose [D], item_pos [3], target_pos [3],
      goal [2], instruction_id, and per-bin arrays pose [n,D], action [n,D], instruction_id_bins [n],
      eval_mask [n], qpos [n,nq], mocap_pos [n,nm,3], meas {name: [n]}, segments list of dicts
      (start, stop, task or None, instruction_id).
    A file at ``path`` that is not an episode store is refused unless ``force``; the previous store stays intact
    on any failure (disk full, read-only, killed).
    """
    from brainvla_jax import outputs

    path = check_output_path(path, force)
    with outputs.exclusive(path, "episode store"):
        outputs.remove_temporaries(path.parent, path.name)
        image = _store_image(dataset=dataset, n_units=n_units, stats=stats, pose_map=pose_map, sessions=sessions,
                             episodes=episodes, chunk=chunk)
        try:
            free = shutil.disk_usage(path.parent).free
        except OSError:
            free = None
        if free is not None and free < len(image):
            raise ValueError(f"could not write {path}: the store needs {len(image) / 1e6:.1f} MB but only "
                             f"{free / 1e6:.1f} MB are free on that device; free some space or pick another --out. "
                             "Any earlier store there is left intact.")
        outputs.write_bytes(path, image, "episode store", lock=False)
    return path


def _store_image(*, dataset, n_units, stats, pose_map, sessions, episodes, chunk) -> bytes:
    """The HDF5 file image of a store, assembled in memory (so an I/O error of the real write is a Python
    OSError, never a crash inside HDF5)."""
    lengths = np.array([len(e["action"]) for e in episodes], np.int64)
    offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64) if len(episodes) else np.zeros(0, np.int64)
    w = _Writer()
    D = ACTION_DIM.get(dataset, 1)
    f = h5py.File(f"mem-{os.getpid()}-{id(w)}.h5", "w", driver="core", backing_store=False, libver="latest")
    try:
        attrs = dict(schema_version=SCHEMA_VERSION, dataset=dataset, chunk=chunk, n_units=n_units,
                     pose_map_scale=np.asarray(pose_map[0], np.float64),
                     pose_map_offset=np.asarray(pose_map[1], np.float64), stats_json=json.dumps(stats))
        f.attrs.update(attrs)
        gs = f.create_group("sessions")
        for s in sessions:
            g = gs.create_group(s["session_id"])
            g.attrs.update(path=str(s["path"]), split=s["split"], day=s["day"])
            w(g, "spike_times", np.asarray(s["spike_times"], np.float64), compress=True)
            w(g, "spike_units", np.asarray(s["spike_units"], np.int32), compress=True)
            w(g, "bin_end", np.asarray(s["bin_end"], np.float64), compress=True)
        ge = f.create_group("episodes")
        cols = {
            "session": np.array([e["session"].encode() for e in episodes], dtype="S64"),
            "trial": np.array([e["trial"] for e in episodes], np.int32),
            "start_bin": np.array([e["start_bin"] for e in episodes], np.int64),
            "stop_bin": np.array([e["stop_bin"] for e in episodes], np.int64),
            "offset": offsets, "length": lengths,
            "split": np.array([e["split"].encode() for e in episodes], dtype="S16"),
            "init_pose": np.array([e["init_pose"] for e in episodes], np.float32).reshape(-1, D),
            "item_pos": np.array([e["item_pos"] for e in episodes], np.float32).reshape(-1, 3),
            "target_pos": np.array([e["target_pos"] for e in episodes], np.float32).reshape(-1, 3),
            "goal": np.array([e["goal"] for e in episodes], np.float32).reshape(-1, 2),
            "instruction_id": np.array([e["instruction_id"] for e in episodes], np.int32),
        }
        for k, v in cols.items():
            w(ge, k, v)
        gb = f.create_group("bins")
        empty = {"pose": (0, D), "action": (0, D), "qpos": (0, 0), "mocap_pos": (0, 0, 3)}
        cat = lambda key, dt: (np.concatenate([np.asarray(e[key], dt) for e in episodes]) if episodes
                               else np.zeros(empty.get(key, (0,)), dt))
        ch = [action_chunks(np.asarray(e["action"], np.float32), chunk) for e in episodes]
        seg_rows, seg_of_bin, r = [], [], 0
        for k, e in enumerate(episodes):
            sb = np.full(len(e["action"]), -1, np.int32)
            for s in e["segments"]:
                seg_rows.append((k, s["start"], s["stop"], (s["task"] or "").encode(), s["instruction_id"]))
                sb[s["start"]:s["stop"]] = r
                r += 1
            seg_of_bin.append(sb)
        bins = {
            "pose": cat("pose", np.float32), "action": cat("action", np.float32),
            "chunk": np.concatenate([c for c, _ in ch]) if ch else np.zeros((0, chunk, D), np.float32),
            "chunk_mask": np.concatenate([m for _, m in ch]) if ch else np.zeros((0, chunk), bool),
            "instruction_id": cat("instruction_id_bins", np.int32), "eval_mask": cat("eval_mask", bool),
            "segment": np.concatenate(seg_of_bin) if seg_of_bin else np.zeros(0, np.int32),
            "qpos": cat("qpos", np.float32), "mocap_pos": cat("mocap_pos", np.float32),
        }
        for name in (episodes[0]["meas"] if episodes else {}):
            bins[f"meas_{name}"] = np.concatenate([np.asarray(e["meas"][name], np.float32) for e in episodes])
        for k, v in bins.items():
            w(gb, k, v, compress=True)
        gseg = f.create_group("segments")
        seg_arr = list(zip(*seg_rows)) if seg_rows else [[], [], [], [], []]
        w(gseg, "episode", np.array(seg_arr[0], np.int32))
        w(gseg, "start", np.array(seg_arr[1], np.int32))
        w(gseg, "stop", np.array(seg_arr[2], np.int32))
        w(gseg, "task", np.array(seg_arr[3], dtype="S16"))
        w(gseg, "instruction_id", np.array(seg_arr[4], np.int32))
        digest = attrs_digest(f.attrs)
        w.h.update(digest.encode())
        f.attrs["attrs_sha256"] = digest
        f.attrs["content_sha256"] = w.h.hexdigest()
        f.flush()
        return f.id.get_file_image()
    finally:
        f.close()


# ------------------------------------------------------------------------------------------------------------
# Building a store from recordings (ground-truth replay in the env)

__all__ = ["CHUNK", "SCHEMA_VERSION", "EpisodeStore", "action_chunks", "check_output_path", "is_episode_store",
           "write_store"]
