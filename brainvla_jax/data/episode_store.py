"""The VLA-compatible episode store: its layout and its lazy, validating reader :class:`EpisodeStore`.

One HDF5 file per dataset holds, per session, the spike data (for causal windows) and the 20 ms grid, and per
episode (D1: a trial with its task segments; D2: a trial) the ground-truth replay: env states (qpos, mocap),
proprio, actions, action chunks, instruction ids, segment bounds and tasks, eval mask, GT measurements for the
success criteria and the item/target placement. Frames are **rendered on demand** from the stored states
(batched on the accelerator); ``brainvla build --export-frames`` writes them out.

Layout (schema version :data:`SCHEMA_VERSION`)::

    /                attrs: schema_version, dataset, chunk, n_units, pose_map_scale, pose_map_offset, stats_json
    /sessions/<id>/  attrs: path, split, day;  spike_times f64 [S], spike_units i32 [S], bin_end f64 [T]
    /episodes/       table columns, one row per episode: session (bytes), trial, start_bin, stop_bin, offset,
                     length, split (bytes), init_pose [D], item_pos [3], target_pos [3], goal [2], instruction_id
    /bins/           concatenated per-bin arrays (sum of lengths rows): pose [D] (state before the bin's
                     action = proprio), action [D], chunk [8, D], chunk_mask [8], instruction_id, eval_mask,
                     segment (row into /segments or -1), qpos [nq], mocap_pos [nmocap, 3], meas_<name>
    /segments/       episode, start, stop (relative to the episode), task (bytes, "" = unsupported), instruction_id

Loading is lazy (h5py datasets are read on access). Opening validates (ValueErrors naming the store, the field,
expected, found and the fix): the schema version, every group/column, row counts, every dataset's shape against
the store's own attributes (action/pose dim vs ``dataset``, ``chunk``), finite actions/poses/qpos, segment bounds,
an ``attrs_sha256`` digest of the root attributes, and an HDF5 fletcher32 checksum on every non-empty dataset
(checked by HDF5 on every read; a failing read names the store and the dataset). The file is written with
``libver="latest"`` (checksummed metadata). ``content_sha256`` (a hash of every array and attribute written) is
the store's identity for run fingerprints.

Writing and building a store (`brainvla build`) is :mod:`brainvla_jax.data.episodes`.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import h5py
import numpy as np

from brainvla_jax import datasets

SCHEMA_VERSION = 2  # 2: fletcher32 on every dataset, attrs_sha256, content_sha256
CHUNK = 8

_EPISODE_COLS = ("session", "trial", "start_bin", "stop_bin", "offset", "length", "split", "init_pose",
                 "item_pos", "target_pos", "goal", "instruction_id")
_BIN_COLS = ("pose", "action", "chunk", "chunk_mask", "instruction_id", "eval_mask", "segment", "qpos", "mocap_pos")
_SEG_COLS = ("episode", "start", "stop", "task", "instruction_id")
_ROOT_ATTRS = ("schema_version", "dataset", "chunk", "n_units", "pose_map_scale", "pose_map_offset", "stats_json")
ACTION_DIM = {k: s.action_dim for k, s in datasets.DATASETS.items()}


def attrs_digest(attrs) -> str:
    """sha256 of the root attributes that define a store (canonical JSON; arrays as float lists)."""
    canon = {}
    for k in _ROOT_ATTRS:
        v = attrs.get(k)
        canon[k] = np.asarray(v).tolist() if isinstance(v, (np.ndarray, np.generic)) else v
    return hashlib.sha256(json.dumps(canon, sort_keys=True, default=str).encode()).hexdigest()


def is_episode_store(path: str | Path) -> bool:
    """True if ``path`` is an HDF5 file with an episode-store ``schema_version`` attribute (any version)."""
    try:
        with h5py.File(path, "r") as f:
            return "schema_version" in f.attrs and "episodes" in f
    except (OSError, ValueError):
        return False



@dataclass
class SessionSpikes:
    session_id: str
    spike_times: np.ndarray
    spike_units: np.ndarray
    bin_end: np.ndarray


#: (ours) per-bin columns up to this size are kept in memory after their first read (:meth:`EpisodeStore.bins`);
#: a tiny store's largest (``chunk``) is 6 MB; larger columns are read per call
MEM_COLUMN_BYTES = 64 << 20


class EpisodeStore:
    """Lazy reader of an episode store file. Use as a context manager or call :meth:`close`."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.exists():
            raise ValueError(f"episode store {self.path} does not exist; build it with `brainvla build`")
        if self.path.is_dir():
            raise ValueError(f"episode store {self.path} is a directory; give the store file (.h5) written by "
                             "`brainvla build --out`")
        try:
            self._f = h5py.File(self.path, "r")
        except OSError as e:
            why = " ".join(str(e).split())
            why = why if len(why) <= 120 else why[:117] + "..."
            raise ValueError(f"episode store {self.path} is not a readable HDF5 file ({why}); rebuild it with "
                             "`brainvla build`") from e
        self._mem: dict[str, np.ndarray] = {}  # per-bin columns read whole (see :meth:`bins`)
        self._validate()

    # -- validation ------------------------------------------------------------------------------------------
    def _fail(self, field, expected, found):
        raise ValueError(f"episode store {self.path}: field {field!r}: expected {expected}, found {found}. "
                         "Rebuild the store with `brainvla build`.")

    def _read(self, name: str, sel=()):
        """Read dataset ``name`` (optionally a selection); checksum / decompression failures name the store."""
        try:
            return self._f[name][sel]
        except OSError as e:
            why = " ".join(str(e).split())[:120]
            raise ValueError(f"episode store {self.path}: dataset {name!r} is corrupt ({why}); rebuild the store "
                             "with `brainvla build`.") from e

    def _validate(self):
        """Every check of the module docstring, in order; the first failure raises (see :meth:`_fail`)."""
        f = self._f
        self._validate_layout(f)
        n_ep, lens, n_bins = self._validate_rows(f)
        self._validate_shapes(f, n_ep, n_bins)
        self._validate_values(f, n_ep, lens, n_bins)

    def _validate_layout(self, f):
        """Schema version, root attributes, groups and their columns."""
        v = f.attrs.get("schema_version")
        if v is None:
            self._fail("schema_version", f"attribute = {SCHEMA_VERSION}", "no attribute (not an episode store?)")
        if int(v) != SCHEMA_VERSION:
            self._fail("schema_version", SCHEMA_VERSION, int(v))
        for a in _ROOT_ATTRS + ("attrs_sha256", "content_sha256"):
            if a not in f.attrs:
                self._fail(f"attribute {a}", "present", "nothing")
        for g, cols in (("episodes", _EPISODE_COLS), ("bins", _BIN_COLS), ("segments", _SEG_COLS)):
            if g not in f:
                self._fail(g, "a group", "nothing")
            missing = [c for c in cols if c not in f[g]]
            if missing:
                self._fail(f"{g}/{missing[0]}", "a dataset", "nothing")
        if "sessions" not in f:
            self._fail("sessions", "a group", "nothing")

    def _validate_rows(self, f):
        """Row counts of the episode and bin tables, episode offsets, the root-attribute digest.
        Returns (number of episodes, episode lengths, number of bins)."""
        n_ep = f["episodes/length"].shape[0]
        for c in _EPISODE_COLS:
            if f["episodes"][c].shape[0] != n_ep:
                self._fail(f"episodes/{c}", f"{n_ep} rows", f"{f['episodes'][c].shape[0]}")
        lens = self._read("episodes/length")
        n_bins = int(np.sum(lens))
        for c in list(f["bins"].keys()):
            if f["bins"][c].shape[0] != n_bins:
                self._fail(f"bins/{c}", f"{n_bins} rows (sum of episode lengths)", f"{f['bins'][c].shape[0]}")
        offs = self._read("episodes/offset")
        if n_ep and (np.any(lens < 1) or not np.array_equal(offs, np.concatenate([[0], np.cumsum(lens)[:-1]]))):
            self._fail("episodes/offset", "cumulative episode lengths (each >= 1)", "a different layout")
        if attrs_digest(f.attrs) != str(f.attrs["attrs_sha256"]):
            self._fail("root attributes", f"attrs_sha256 {str(f.attrs['attrs_sha256'])[:12]}...",
                       "attributes changed since the store was written (dataset/chunk/n_units/pose map/stats)")
        return n_ep, lens, n_bins

    def _validate_shapes(self, f, n_ep, n_bins):
        """The root attributes' values and every dataset's shape against them (action dim, chunk)."""
        ds = str(f.attrs["dataset"])
        if ds not in ACTION_DIM:
            self._fail("attribute dataset", "'h1' or 'm2'", repr(ds))
        d, ch = ACTION_DIM[ds], int(f.attrs["chunk"])
        if ch < 1:
            self._fail("attribute chunk", ">= 1", ch)
        if int(f.attrs["n_units"]) < 1:
            self._fail("attribute n_units", ">= 1", int(f.attrs["n_units"]))
        for a in ("pose_map_scale", "pose_map_offset"):
            if np.shape(f.attrs[a]) != (d,):
                self._fail(f"attribute {a}", f"shape ({d},) for dataset {ds}", np.shape(f.attrs[a]))
        shapes = {"bins/action": (n_bins, d), "bins/pose": (n_bins, d), "bins/chunk": (n_bins, ch, d),
                  "bins/chunk_mask": (n_bins, ch), "episodes/init_pose": (n_ep, d), "episodes/item_pos": (n_ep, 3),
                  "episodes/target_pos": (n_ep, 3), "episodes/goal": (n_ep, 2)}
        for name, shp in shapes.items():
            if f[name].shape != shp:
                self._fail(name, f"shape {shp} (dataset {ds}: {d}-dim actions, chunk {ch})", f[name].shape)
        for name in ("bins/mocap_pos",):
            if f[name].ndim != 3 or f[name].shape[2] != 3:
                self._fail(name, "shape (bins, n_mocap, 3)", f[name].shape)
        try:
            json.loads(str(f.attrs["stats_json"]))
        except ValueError as e:
            self._fail("attribute stats_json", "JSON normalisation statistics", f"unparsable ({e})")

    def _validate_values(self, f, n_ep, lens, n_bins):
        """Checksums on every dataset, finite actions/poses/qpos, segment bounds, the sessions' groups."""
        def unchecked(name, obj):
            if isinstance(obj, h5py.Dataset) and obj.size and not obj.fletcher32:
                self._fail(name, "a fletcher32 checksum (every dataset of a schema-2 store has one)", "none")

        f.visititems(unchecked)
        for name in ("bins/action", "bins/pose", "bins/qpos", "episodes/init_pose"):
            x = self._read(name)
            if not np.all(np.isfinite(x)):
                bad = np.argwhere(~np.isfinite(x))[0].tolist()
                self._fail(name, "finite values", f"{x[tuple(bad)]} at index {bad}")
        n_seg = f["segments/episode"].shape[0]
        for c in _SEG_COLS:
            if f["segments"][c].shape[0] != n_seg:
                self._fail(f"segments/{c}", f"{n_seg} rows", f["segments"][c].shape[0])
        if n_seg:
            se, ss, st = (self._read(f"segments/{c}") for c in ("episode", "start", "stop"))
            if np.any((se < 0) | (se >= n_ep)):
                self._fail("segments/episode", f"episode indices in [0, {n_ep})", f"{se.min()}..{se.max()}")
            if np.any((ss < 0) | (st <= ss) | (st > lens[se])):
                self._fail("segments/start, stop", "0 <= start < stop <= episode length", "a segment outside")
        seg = self._read("bins/segment") if n_bins else np.zeros(0)
        if n_bins and (seg.min() < -1 or seg.max() >= n_seg):
            self._fail("bins/segment", f"-1 or a row of /segments (< {n_seg})", f"{seg.min()}..{seg.max()}")
        self._validate_sessions(f)

    def _validate_sessions(self, f):
        for s in set(x.decode() for x in self._read("episodes/session")):
            if s not in f["sessions"]:
                self._fail(f"sessions/{s}", "a group for every session named in episodes/session", "nothing")
        for s in f["sessions"]:
            g = f["sessions"][s]
            for c in ("spike_times", "spike_units", "bin_end"):
                if c not in g:
                    self._fail(f"sessions/{s}/{c}", "a dataset", "nothing")
            if g["spike_times"].shape != g["spike_units"].shape:
                self._fail(f"sessions/{s}/spike_units", f"shape {g['spike_times'].shape} (as spike_times)",
                           g["spike_units"].shape)

    # -- metadata ----------------------------------------------------------------------------------------------
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self):
        if getattr(self, "_f", None) is not None:
            self._f.close()
            self._f = None

    @property
    def dataset(self) -> str:
        return str(self._f.attrs["dataset"])

    @property
    def n_units(self) -> int:
        return int(self._f.attrs["n_units"])

    @property
    def chunk(self) -> int:
        return int(self._f.attrs["chunk"])

    @property
    def stats(self) -> dict:
        """Normalisation statistics (OpenVLA-OFT's dataset_statistics.json entry for this dataset)."""
        return json.loads(self._f.attrs["stats_json"])

    @property
    def pose_map(self) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(self._f.attrs["pose_map_scale"]), np.asarray(self._f.attrs["pose_map_offset"])

    def __len__(self) -> int:
        return int(self._f["episodes/length"].shape[0])

    @property
    def content_id(self) -> str:
        """sha256 of everything written (arrays + attributes): the store's identity in run fingerprints."""
        return str(self._f.attrs["content_sha256"])

    def column(self, group: str, name: str) -> np.ndarray:
        return self._read(f"{group}/{name}")

    @property
    def sessions(self) -> list[str]:
        return sorted(self._f["sessions"].keys())

    def episode_ids(self, split: str | None = None, session: str | None = None) -> np.ndarray:
        """Episode indices, optionally restricted to a split ("train"/"val"/"test") or a session."""
        keep = np.ones(len(self), bool)
        if split is not None:
            keep &= np.array([s.decode() == split for s in self._read("episodes/split")], bool)
        if session is not None:
            keep &= np.array([s.decode() == session for s in self._read("episodes/session")], bool)
        return np.nonzero(keep)[0]

    def episode(self, k: int) -> dict:
        """All arrays of episode ``k`` (read on demand)."""
        if not 0 <= k < len(self):
            raise ValueError(f"episode index {k} out of range: the store {self.path} has {len(self)} episodes")
        e = {c: self._read(f"episodes/{c}", k) for c in _EPISODE_COLS}
        e["session"] = e["session"].decode()
        e["split"] = e["split"].decode()
        o, n = int(e["offset"]), int(e["length"])
        for c in self._f["bins"].keys():
            e[c if c not in e else f"bin_{c}"] = self._read(f"bins/{c}", slice(o, o + n))
        seg_ep = self._read("segments/episode")
        rows = np.nonzero(seg_ep == k)[0]
        e["segments"] = [dict(start=int(self._read("segments/start", r)), stop=int(self._read("segments/stop", r)),
                              task=self._read("segments/task", r).decode() or None,
                              instruction_id=int(self._read("segments/instruction_id", r))) for r in rows]
        return e

    def session_spikes(self, session: str) -> SessionSpikes:
        if session not in self._f["sessions"]:
            raise ValueError(f"episode store {self.path} has no session {session!r}; sessions: {', '.join(self.sessions)}")
        p = f"sessions/{session}"
        sp = SessionSpikes(session, self._read(f"{p}/spike_times"), self._read(f"{p}/spike_units"),
                           self._read(f"{p}/bin_end"))
        if len(sp.spike_units) and (sp.spike_units.min() < 0 or sp.spike_units.max() >= self.n_units):
            self._fail(f"{p}/spike_units", f"unit ids in [0, {self.n_units})",
                       f"{sp.spike_units.min()}..{sp.spike_units.max()}")
        return sp

    def session_attrs(self, session: str) -> dict:
        return dict(self._f["sessions"][session].attrs)

    def bins(self, rows: np.ndarray, names: Iterable[str]) -> dict[str, np.ndarray]:
        """Gather per-bin arrays at global bin ``rows`` (sorted access for h5py, then restored order).

        (ours) A column of at most :data:`MEM_COLUMN_BYTES` is read whole on its first use and gathered in memory
        afterwards (the same values): h5py's per-call fancy-index reads were 11 % of a tiny stage-C step and ~20 %
        of a POYO step's host samples (py-spy; POYO's overlap JAX's asynchronous compute, so it did not get faster:
        docs/benchmarks.md); larger columns are read per call as before."""
        rows = np.asarray(rows)
        order = np.argsort(rows, kind="stable")
        uniq, inv = np.unique(rows[order], return_inverse=True)
        out = {}
        for nm in names:
            col = self._column(nm)
            if col is not None:
                data = col[uniq]
            else:
                data = self._read(f"bins/{nm}", uniq if len(uniq) else slice(0, 0))
            tmp = data[inv]
            res = np.empty_like(tmp)
            res[order] = tmp
            out[nm] = res
        return out

    def _column(self, name: str) -> np.ndarray | None:
        """The whole per-bin column ``name`` in memory if it fits :data:`MEM_COLUMN_BYTES` (read on first use),
        else None."""
        col = self._mem.get(name)
        if col is None and self._f[f"bins/{name}"].nbytes <= MEM_COLUMN_BYTES:
            col = self._mem[name] = self._read(f"bins/{name}")
        return col

    def training_rows(self, split: str = "train") -> np.ndarray:
        """Global bin rows usable as training samples: inside an episode of ``split``, with an instruction
        (a supported task segment / a D2 trial) and eval_mask True."""
        eps = self.episode_ids(split)
        offs = self._read("episodes/offset")[eps]
        lens = self._read("episodes/length")[eps]
        rows = np.concatenate([np.arange(o, o + n) for o, n in zip(offs, lens)]) if len(eps) else np.zeros(0, int)
        ins = self._read("bins/instruction_id")
        ev = self._read("bins/eval_mask")
        return rows[(ins[rows] >= 0) & ev[rows]]

    def row_episode(self, rows: np.ndarray) -> np.ndarray:
        """Episode index of each global bin row."""
        offs = self._read("episodes/offset")
        return np.searchsorted(offs, np.asarray(rows), side="right") - 1
