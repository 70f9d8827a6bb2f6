"""Readers for the FALCON H1 (human, 7-DoF) and M2 (monkey, 2-DoF fingers) NWB files as DANDI ships them.

What the files hold is in ``specs/falcon.md``; the official reader is
``falcon_challenge.dataloaders.load_nwb`` (PyPI ``falcon-challenge`` 1.0.2). :func:`load_recording` returns
the same binned counts, covariates (velocity), ``trial_change`` and ``eval_mask`` as the official reader
(``tests/test_official_reader.py`` checks it), plus everything downstream stages need: spike times, position,
trials, H1 task segments from ``intervals/epochs``, M2 targets, session id / day / split from the file name.

Files are read with h5py (the NWB HDF5 layout), which is fast and lets every malformed field get a
``ValueError`` naming the file, the field, what was expected and what was found (the field checks are
:mod:`brainvla_jax.data.nwb_fields`).

Bin conventions (20 ms bins):

- H1: bin timestamps are ``starting_time + arange(T) * rate`` (``rate`` holds the *period* 0.02); a
  timestamp is the bin's **end**: bin i counts spikes in ``[t_i - 0.02, t_i)``.
- M2: explicit timestamps; a timestamp is the bin's **start**: bin i counts ``[t_i, t_i + 0.02)``.
- As in the official reader (``numpy.histogram``), a spike exactly on the last bin's closing edge is counted
  in the last bin; spikes outside the bin range are dropped.
"""

from __future__ import annotations

import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Literal, Mapping, Sequence

import numpy as np

from brainvla_jax import datasets
from brainvla_jax.data.nwb_fields import (BIN, check_finite, check_intervals, check_rate, check_uniform,
                                          field_error, get_field, numeric, open_nwb, read_mask, read_units,
                                          scalar, series_times, strings)
from brainvla_jax.data.splits import Splits, check_dataset, discover, parse_name  # noqa: F401  (re-export)

H1_DIMS: tuple[str, ...] = datasets.H1.dim_names  # FALCON's covariate names (tx, ty, tz, rx, g1, g2, g3)
M2_DIMS: tuple[str, ...] = datasets.M2.dim_names
#: The paper's D1 task labels, in task order.
TASKS: tuple[str, ...] = datasets.D1_TASKS

#: Default H1 epoch-tag map: ``(regex, label)`` pairs, matched case-insensitively with ``re.search`` in order,
#: the first match wins; label None excludes the tag explicitly. (ours) The real FALCON H1 state vocabulary is
#: unverified, so the patterns cover plausible names: "Reach"/"ReachToObject", "Orient"/"OrientHand"/"Rotate",
#: "Orient2"/"OrientObject"/"Reorient", "Shape"/"Preshape", "Grasp"/"Pinch"/"Scoop", "Carry"/"Transport",
#: "Release"/"Place"/"Drop". "Intertrial", "Presentation" and anything else stay unmapped (excluded).
DEFAULT_TAG_MAP: tuple[tuple[str, str | None], ...] = (
    (r"intertrial|inter[-_ ]trial|presentation|\bcue\b|\brest\b|\bfail", None),
    (r"orient.*(2|two|object|item|target|goal)|re-?orient|second.?orient|rotat\w*.*(object|item|target)", "Orient2"),
    (r"orient|rotat|wrist|pronat|supinat", "Orient"),
    (r"reach|approach", "Reach"),
    (r"shape|thumb|spread", "Shape"),
    (r"carry|transport|move.?(object|item)|lift", "Carry"),
    (r"release|let.?go|drop|place|open", "Release"),
    (r"grasp|grip|pinch|scoop|acquir|close", "Grasp"),
)


@dataclass
class Segment:
    """One H1 task segment: an ``intervals/epochs`` row inside a trial, on the bin grid.

    A bin belongs to an epoch when its timestamp lies in ``[start_time, stop_time)`` (1 µs tolerance) (ours);
    a row that starts inside trial k is clipped to that trial's bins.
    """

    trial: int  # index into Recording.trial_start
    start: int  # first bin (inclusive)
    stop: int  # last bin (exclusive)
    tag: str  # raw epoch tag
    task: str | None  # paper label (TASKS); None = unmapped / excluded from scoring


@dataclass
class Recording:
    """One FALCON session on the 20 ms bin grid (``docs/architecture.md``).

    Shapes: T bins, N units, D dims (7 for H1, 2 for M2), K trials, S spikes.
    """

    path: str
    dataset: Literal["h1", "m2"]
    session_id: str
    day: str
    split: str  # "held-in-calib", "held-in-minival", "held-out-calib", ... or "unknown" (non-DANDI name)
    counts: np.ndarray  # int32 [T, N]
    velocity: np.ndarray  # float32 [T, D]  decoding target, per-bin units
    position: np.ndarray  # float32 [T, D]
    eval_mask: np.ndarray  # bool [T], True = use
    bin_times: np.ndarray  # float64 [T], the file's timestamps
    trial_change: np.ndarray  # bool [T], as the official reader defines it
    trial_index: np.ndarray  # int32 [T], 0-based trial per bin, -1 outside trials
    trial_start: np.ndarray  # int32 [K], first bin of each trial
    trial_stop: np.ndarray  # int32 [K], exclusive end bin
    tgt_loc: np.ndarray | None  # float32 [K, 2] (M2), None for H1
    segments: list[Segment]  # H1 only ([] for M2)
    spike_times: np.ndarray  # float64 [S], sorted
    spike_units: np.ndarray  # int32 [S]
    n_units: int
    dim_names: tuple[str, ...]
    unmapped_tags: dict[str, int] = field(default_factory=dict)  # tag -> number of epoch rows excluded
    n_spikes_outside: int = 0  # spikes outside the bin range (dropped from counts; warned about above 1%)

    @property
    def n_bins(self) -> int:
        return int(self.counts.shape[0])

    @property
    def bin_start(self) -> np.ndarray:
        """float64 [T]: start time of each bin (H1: timestamp - 0.02; M2: the timestamp)."""
        return self.bin_times - BIN if self._timestamp == "end" else self.bin_times

    @property
    def bin_end(self) -> np.ndarray:
        """float64 [T]: end time of each bin (H1: the timestamp; M2: timestamp + 0.02)."""
        return self.bin_times if self._timestamp == "end" else self.bin_times + BIN

    @property
    def _timestamp(self) -> str:
        """What the file's bin timestamps mark (``DatasetSpec.timestamp``: H1 bin ends, M2 bin starts)."""
        return datasets.get_dataset(self.dataset).timestamp


# ----------------------------------------------------------------------------------------------- binning, tags


def bin_edges(bin_end: np.ndarray, bin_size: float = BIN) -> np.ndarray:
    """float64 [T+1] histogram edges for bins ending at ``bin_end`` [T] (each ``bin_size`` long)."""
    bin_end = np.asarray(bin_end, dtype=np.float64)
    return np.concatenate([bin_end[:1] - bin_size, bin_end])


def bin_spikes(spike_times: np.ndarray, spike_units: np.ndarray, n_units: int, bin_end: np.ndarray,
               bin_size: float = BIN) -> np.ndarray:
    """Count spikes per bin and unit: int32 [T, N].

    Bin i counts ``[bin_end[i] - bin_size, bin_end[i])``; a spike exactly at ``bin_end[-1]`` goes in the last
    bin (``numpy.histogram``'s closed last bin, as in the official reader). Vectorised over all units.
    """
    edges = bin_edges(bin_end, bin_size)
    t = np.asarray(spike_times, dtype=np.float64)
    u = np.asarray(spike_units, dtype=np.int64)
    idx = np.searchsorted(edges, t, side="right") - 1
    n_bins = len(edges) - 1
    idx[t == edges[-1]] = n_bins - 1
    ok = (idx >= 0) & (idx < n_bins)
    flat = np.bincount(idx[ok] * n_units + u[ok], minlength=n_bins * n_units)
    return flat.reshape(n_bins, n_units).astype(np.int32)


def compile_tag_map(tag_map: Mapping[str, str | None] | Sequence[tuple[str, str | None]] | None = None):
    """Validate and compile a tag map (``{regex: label}`` or ``[(regex, label), ...]``; None = default)."""
    if tag_map is None:
        tag_map = DEFAULT_TAG_MAP
    items = list(tag_map.items()) if isinstance(tag_map, Mapping) else list(tag_map)
    out = []
    for i, item in enumerate(items):
        if not (isinstance(item, (tuple, list)) and len(item) == 2 and isinstance(item[0], str)):
            raise ValueError(f"tag_map entry {i}: expected a (regex, label) pair, found {item!r}.")
        pat, label = item
        if label is not None and label not in TASKS:
            raise ValueError(
                f"tag_map entry {pat!r}: expected a label in {TASKS} or None, found {label!r}."
            )
        try:
            out.append((re.compile(pat, re.IGNORECASE), label))
        except re.error as e:
            raise ValueError(f"tag_map entry {pat!r}: expected a valid regular expression, found error: {e}.") from e
    return out


def _is_compiled(tag_map) -> bool:
    return isinstance(tag_map, list) and bool(tag_map) and all(isinstance(p, re.Pattern) for p, _ in tag_map)


def map_tag(tag: str, tag_map=None) -> str | None:
    """Paper label of an epoch tag (case-insensitive regex search, first match wins), None if unmapped.

    >>> map_tag("ReachToObject"), map_tag("orientobject"), map_tag("Intertrial")
    ('Reach', 'Orient2', None)
    """
    compiled = tag_map if _is_compiled(tag_map) else compile_tag_map(tag_map)
    for pat, label in compiled:
        if pat.search(tag):
            return label
    return None


def _detect(path: Path, f, dataset: str | None, name_ds: str | None) -> str:
    acq = set(f["acquisition"].keys()) if "acquisition" in f else set()
    content = "h1" if "OpenLoopKinematicsVelocity" in acq else ("m2" if "finger_vel" in acq else None)
    if dataset is not None:
        return check_dataset(dataset)
    if content and name_ds and content != name_ds:
        raise field_error(path, "acquisition", f"{name_ds.upper()} fields (the file name says {name_ds.upper()})",
                   f"{content.upper()} fields", "Rename the file or pass dataset= explicitly.")
    d = content or name_ds
    if d is None:
        raise field_error(path, "acquisition", "'OpenLoopKinematicsVelocity' (H1) or 'finger_vel' (M2)",
                   f"{sorted(acq)}", "Is this a FALCON H1/M2 file?")
    return d


# ----------------------------------------------------------------------------------------------- H1


def _read_h1(path: Path, f, tag_map) -> dict:
    fix = "Is this a FALCON H1 file as DANDI 000954 ships it?"
    vel_g = get_field(path, f, "acquisition/OpenLoopKinematicsVelocity", "a (T, 7) TimeSeries", fix)
    pos_g = get_field(path, f, "acquisition/OpenLoopKinematics", "a (T, 7) TimeSeries", fix)
    vel = numeric(path, "acquisition/OpenLoopKinematicsVelocity/data",
                   get_field(path, f, "acquisition/OpenLoopKinematicsVelocity/data", "a (T, 7) array"), "a (T, 7) array")
    pos = numeric(path, "acquisition/OpenLoopKinematics/data",
                   get_field(path, f, "acquisition/OpenLoopKinematics/data", "a (T, 7) array"), "a (T, 7) array")
    if vel.ndim != 2 or vel.shape[1] != 7:
        raise field_error(path, "acquisition/OpenLoopKinematicsVelocity", "shape (T, 7) (tx,ty,tz,rx,g1,g2,g3)",
                   f"shape {vel.shape}")
    n = vel.shape[0]
    if n == 0:
        raise field_error(path, "acquisition/OpenLoopKinematicsVelocity", "at least one bin", "an empty (0, 7) array")
    if pos.shape != vel.shape:
        raise field_error(path, "acquisition/OpenLoopKinematics", f"shape {vel.shape} like OpenLoopKinematicsVelocity",
                   f"shape {pos.shape}")
    check_finite(path, "acquisition/OpenLoopKinematicsVelocity", vel)
    check_finite(path, "acquisition/OpenLoopKinematics", pos)
    if "starting_time" in vel_g and "rate" in vel_g["starting_time"].attrs:
        check_rate(path, "acquisition/OpenLoopKinematicsVelocity/starting_time.rate",
                    scalar(path, "acquisition/OpenLoopKinematicsVelocity/starting_time.rate",
                            vel_g["starting_time"].attrs["rate"]))
    ts, kind = series_times(path, f, "acquisition/OpenLoopKinematics", n)
    if kind == "timestamps":
        check_uniform(path, "acquisition/OpenLoopKinematics/timestamps", ts)
    elif "starting_time" in pos_g and float(pos_g["starting_time"][()]) != float(
        pos_g["data"].attrs.get("offset", 0.0)
    ):
        # The official reader puts H1 bins at data.offset + k*rate; NWB's own start is starting_time.
        warnings.warn(
            f"{path.name}: OpenLoopKinematics starting_time={float(pos_g['starting_time'][()])} differs from "
            f"data offset={float(pos_g['data'].attrs.get('offset', 0.0))}; bins follow starting_time (NWB), "
            f"the official FALCON reader would use the offset.",
            stacklevel=3,
        )
    get_field(path, f, "acquisition/TrialNum", "a (T,) TimeSeries of 1-indexed trial numbers", fix)
    trial_num = numeric(path, "acquisition/TrialNum/data", get_field(path, f, "acquisition/TrialNum/data", "a (T,) array"),
                         "1-indexed trial numbers").astype(np.float64)
    if trial_num.shape != (n,):
        raise field_error(path, "acquisition/TrialNum", f"shape ({n},) like the kinematics", f"shape {trial_num.shape}")
    mask = read_mask(path, f, n)

    # Official definition: a trial change where TrialNum increases.
    with np.errstate(invalid="ignore"):
        trial_change = np.concatenate([[False], np.diff(trial_num) > 0])
    # Trials: runs of constant finite TrialNum (ours: non-finite / <= 0 TrialNum = outside trials).
    valid = np.isfinite(trial_num) & (trial_num > 0)
    brk = np.ones(n, dtype=bool)
    brk[1:] = (trial_num[1:] != trial_num[:-1]) | (valid[1:] != valid[:-1])
    run_starts = np.flatnonzero(brk)
    run_stops = np.concatenate([run_starts[1:], [n]])
    keep = valid[run_starts] if n else np.zeros(0, bool)
    t_start, t_stop = run_starts[keep].astype(np.int32), run_stops[keep].astype(np.int32)
    if t_start.size == 0:
        vals = np.unique(trial_num[np.isfinite(trial_num)])[:5].tolist()
        raise field_error(path, "acquisition/TrialNum", "at least one trial (a bin with a finite TrialNum > 0)",
                   f"none (values {vals or 'all non-finite'})", "TrialNum is 1-indexed; 0/NaN mark bins outside trials.")
    trial_index = np.full(n, -1, dtype=np.int32)
    for k, (a, b) in enumerate(zip(t_start, t_stop)):
        trial_index[a:b] = k

    segments, unmapped = _read_epochs(path, f, ts, trial_index, t_stop, tag_map)
    desc = vel_g.attrs.get("description", "")
    desc = desc.decode() if isinstance(desc, bytes) else str(desc)
    names = tuple(s.strip() for s in desc.split(","))
    dims = names if len(names) == 7 and all(names) else H1_DIMS
    return dict(velocity=vel, position=pos, bin_times=ts, bin_end=ts, eval_mask=mask, trial_change=trial_change,
                trial_index=trial_index, trial_start=t_start, trial_stop=t_stop, tgt_loc=None, segments=segments,
                unmapped=unmapped, dims=dims)


def _read_epochs(path: Path, f, ts, trial_index, trial_stop, tag_map):
    if "intervals/epochs" not in f:
        return [], {}
    g = f["intervals/epochs"]
    for col in ("start_time", "stop_time", "tags"):
        if col not in g:
            raise field_error(path, f"intervals/epochs/{col}", "an epochs table with start_time, stop_time and tags",
                       f"columns {sorted(g.keys())}")
    start = numeric(path, "intervals/epochs/start_time", g["start_time"], "times in seconds").astype(np.float64)
    stop = numeric(path, "intervals/epochs/stop_time", g["stop_time"], "times in seconds").astype(np.float64)
    tags_data = strings(g["tags"])
    if "tags_index" in g:
        ends = numeric(path, "intervals/epochs/tags_index", g["tags_index"], "integer end offsets",
                        ints=True).astype(np.int64)
        if ends.ndim != 1 or (ends.size and (ends[0] < 0 or np.any(np.diff(ends) < 0)
                                             or ends[-1] != len(tags_data))):
            raise field_error(path, "intervals/epochs/tags_index", f"non-decreasing end offsets ending at "
                       f"{len(tags_data)} (the number of tags)", f"{ends.tolist()[:6]}"
                       + (f" ending at {int(ends[-1])}" if ends.size else ""),
                       "The ragged tags column is inconsistent; re-export the epochs table.")
        starts = np.concatenate([[0], ends[:-1]])
        tags = [tags_data[a:b] for a, b in zip(starts, ends)]
    else:
        tags = [[t] for t in tags_data]
    if not (len(start) == len(stop) == len(tags)):
        raise field_error(path, "intervals/epochs", "start_time, stop_time and tags of equal length",
                   f"{len(start)}, {len(stop)} and {len(tags)}")
    check_intervals(path, "intervals/epochs", start, stop, "epoch")
    compiled = compile_tag_map(tag_map)
    eps = 1e-6
    a_bins = np.searchsorted(ts, start - eps, side="left")
    b_bins = np.searchsorted(ts, stop - eps, side="left")
    segments: list[Segment] = []
    unmapped: dict[str, int] = {}
    for i in np.argsort(start, kind="stable"):
        row_tags = list(tags[i]) or [""]
        task, tag = None, row_tags[0]
        for t in row_tags:
            lab = map_tag(t, compiled)
            if lab is not None:
                task, tag = lab, t
                break
        if task is None:
            unmapped[tag] = unmapped.get(tag, 0) + 1
        a = int(a_bins[i])
        if a >= len(ts) or trial_index[a] < 0:
            continue
        k = int(trial_index[a])
        b = min(int(b_bins[i]), int(trial_stop[k]))
        if b > a:
            segments.append(Segment(trial=k, start=a, stop=b, tag=tag, task=task))
    if len(start) and not segments and (stop > start).any():
        raise field_error(path, "intervals/epochs", "epochs inside the trials (on the bins' clock "
                   f"[{ts[0] - BIN:.3f}, {ts[-1]:.3f}] s)", f"{len(start)} epoch(s), none starting inside a trial "
                   f"(they span [{start.min():.3f}, {stop.max():.3f}] s)",
                   "Epochs and kinematics must share one clock; check the epochs' times.")
    return segments, unmapped


# ----------------------------------------------------------------------------------------------- M2


def _read_pair(path: Path, f, key: str) -> tuple[np.ndarray, np.ndarray]:
    fix = "Is this a FALCON M2 file as DANDI 000953 ships it?"
    get_field(path, f, f"acquisition/{key}", "a BehavioralTimeSeries with TimeSeries 'index' and 'mrs'", fix)
    cols, times = [], None
    for name in M2_DIMS:
        sk = f"acquisition/{key}/{name}"
        if sk not in f:
            raise field_error(path, sk, f"TimeSeries 'index' and 'mrs' inside '{key}'",
                       f"{sorted(f[f'acquisition/{key}'].keys())}", fix)
        d = numeric(path, f"{sk}/data", get_field(path, f, f"{sk}/data", "a (T,) array"), "a (T,) array").astype(np.float64)
        if d.ndim == 2 and d.shape[1] == 1:
            d = d[:, 0]
        if d.ndim != 1:
            raise field_error(path, f"{sk}/data", "a 1-D (T,) array", f"shape {d.shape}")
        if cols and d.shape != cols[0].shape:
            raise field_error(path, f"{sk}/data", f"shape {cols[0].shape} like '{key}/index'", f"shape {d.shape}")
        ts, _ = series_times(path, f, sk, d.shape[0])
        if times is not None and not np.allclose(ts, times, rtol=0, atol=1e-6):
            raise field_error(path, f"{sk}/timestamps", f"the timestamps of '{key}/index'", "different timestamps")
        times = ts if times is None else times
        cols.append(d)
    return np.stack(cols, axis=1), times


def _read_m2(path: Path, f) -> dict:
    vel, ts = _read_pair(path, f, "finger_vel")
    pos, pts = _read_pair(path, f, "finger_pos")
    n = vel.shape[0]
    if n == 0:
        raise field_error(path, "acquisition/finger_vel", "at least one bin", "empty series")
    if pos.shape != vel.shape or not np.allclose(pts, ts, rtol=0, atol=1e-6):
        raise field_error(path, "acquisition/finger_pos", f"{n} samples on the timestamps of finger_vel",
                   f"{pos.shape[0]} samples" + ("" if pos.shape != vel.shape else " on other timestamps"))
    check_uniform(path, "acquisition/finger_vel/index/timestamps", ts)
    check_finite(path, "acquisition/finger_vel", vel)
    check_finite(path, "acquisition/finger_pos", pos)
    if "acquisition/eval_mask" in f:
        g = f["acquisition/eval_mask"]
        if "timestamps" in g and g["timestamps"].shape == (n,):
            if not np.allclose(g["timestamps"][()], ts, rtol=0, atol=1e-6):
                raise field_error(path, "acquisition/eval_mask/timestamps", "the timestamps of finger_vel",
                           "different timestamps")
    mask = read_mask(path, f, n)

    fix = "M2 files carry a trials table with start_time, stop_time and tgt_loc."
    g = get_field(path, f, "intervals/trials", "a trials table", fix)
    for col in ("start_time", "stop_time", "tgt_loc"):
        if col not in g:
            raise field_error(path, f"intervals/trials/{col}", "a trials column " + col, f"columns {sorted(g.keys())}",
                       fix)
    start = numeric(path, "intervals/trials/start_time", g["start_time"], "times in seconds").astype(np.float64)
    stop = numeric(path, "intervals/trials/stop_time", g["stop_time"], "times in seconds").astype(np.float64)
    tgt = numeric(path, "intervals/trials/tgt_loc", g["tgt_loc"], "targets [index, mrs]").astype(np.float32)
    k = start.shape[0]
    if k == 0:
        raise field_error(path, "intervals/trials", "at least one trial", "an empty trials table", fix)
    if tgt.shape != (k, 2):
        raise field_error(path, "intervals/trials/tgt_loc", f"shape ({k}, 2) ([index, mrs] per trial)", f"shape {tgt.shape}")
    if stop.shape != (k,):
        raise field_error(path, "intervals/trials/stop_time", f"shape ({k},) like start_time", f"shape {stop.shape}")
    check_intervals(path, "intervals/trials", start, stop, "trial")
    check_finite(path, "intervals/trials/tgt_loc", tgt)

    # Official definition: True at the first bin whose timestamp >= the trial's start_time.
    t_start = np.searchsorted(ts, start, side="left").astype(np.int32)
    trial_change = np.zeros(n, dtype=bool)
    trial_change[t_start[t_start < n]] = True
    # Bins whose start (the timestamp) lies in [start_time, stop_time), 1 µs tolerance on the stop (ours).
    t_stop = np.maximum(np.searchsorted(ts, stop - 1e-6, side="left"), t_start).astype(np.int32)
    trial_index = np.full(n, -1, dtype=np.int32)
    for j, (a, b) in enumerate(zip(t_start, t_stop)):
        trial_index[a:b] = j
    return dict(velocity=vel, position=pos, bin_times=ts, bin_end=ts + BIN, eval_mask=mask,
                trial_change=trial_change, trial_index=trial_index, trial_start=t_start, trial_stop=t_stop,
                tgt_loc=tgt, segments=[], unmapped={}, dims=M2_DIMS)


#: Share of spikes outside the bin range above which load_recording warns (with the count).
OUTSIDE_WARN = 0.01


def _spikes_outside(path: Path, spike_times: np.ndarray, n_in: int, bin_end: np.ndarray) -> int:
    """Spikes the bins do not cover: all of them is an error (a time-base mismatch would otherwise train on
    zero counts); more than :data:`OUTSIDE_WARN` of them a warning that says how many."""
    n_out = int(spike_times.size - n_in)
    if n_out == 0:
        return 0
    lo, hi = float(bin_end[0] - BIN), float(bin_end[-1])
    span = f"[{float(spike_times[0]):.3f}, {float(spike_times[-1]):.3f}] s"
    if n_in == 0:
        raise field_error(path, "units/spike_times", f"spike times inside the recording's bins [{lo:.3f}, {hi:.3f}] s",
                   f"all {n_out} spikes outside it (spikes span {span})",
                   "Spike times and kinematics must share one clock (seconds from session start); check the "
                   "starting_time/timestamps of the kinematics and the units' time base.")
    if n_out > OUTSIDE_WARN * spike_times.size:
        warnings.warn(f"{path.name}: {n_out} of {spike_times.size} spikes ({100 * n_out / spike_times.size:.1f}%) "
                      f"lie outside the recording's bins [{lo:.3f}, {hi:.3f}] s (spikes span {span}) and are dropped "
                      "from the counts.", stacklevel=3)
    return n_out


# ----------------------------------------------------------------------------------------------- API


def load_recording(path: str | Path, tag_map=None, dataset: str | None = None) -> Recording:
    """Read one FALCON H1 or M2 NWB file into a :class:`Recording` (20 ms bins).

    Args:
        path: an ``.nwb`` file; the DANDI file name gives session id, day and split (others: the stem,
            split ``"unknown"``).
        tag_map: H1 epoch-tag map, ``{regex: label}`` or ``[(regex, label), ...]`` (case-insensitive search,
            first match wins, label None = excluded); default :data:`DEFAULT_TAG_MAP`.
        dataset: ``"h1"``/``"m2"``; default: from the file's fields (checked against the file name).

    Raises ValueError naming the file, the field, what was expected and what was found on malformed input.
    """
    path = Path(path)
    info = parse_name(path)
    f = open_nwb(path)
    try:
        d = _detect(path, f, dataset, info.dataset if info else None)
        raw = _read_h1(path, f, tag_map) if d == "h1" else _read_m2(path, f)
        spike_times, spike_units, n_units = read_units(path, f)
    finally:
        f.close()
    counts = bin_spikes(spike_times, spike_units, n_units, raw["bin_end"])
    n_out = _spikes_outside(path, spike_times, int(counts.sum()), raw["bin_end"])
    sid = info.session_id if info else path.stem
    return Recording(
        path=str(path), dataset=d, session_id=sid, day=info.day if info else sid,
        split=info.split if info else "unknown", counts=counts,
        velocity=np.asarray(raw["velocity"], dtype=np.float32), position=np.asarray(raw["position"], np.float32),
        eval_mask=raw["eval_mask"], bin_times=np.asarray(raw["bin_times"], np.float64),
        trial_change=raw["trial_change"], trial_index=raw["trial_index"], trial_start=raw["trial_start"],
        trial_stop=raw["trial_stop"], tgt_loc=raw["tgt_loc"], segments=raw["segments"],
        spike_times=spike_times, spike_units=spike_units, n_units=n_units, dim_names=tuple(raw["dims"]),
        unmapped_tags=raw["unmapped"], n_spikes_outside=n_out,
    )


def load_split(paths: Iterable[str | Path], tag_map=None) -> list[Recording]:
    """Load several files (e.g. ``discover(root, "h1").train``)."""
    return [load_recording(p, tag_map=tag_map) for p in paths]


__all__ = [
    "BIN", "DEFAULT_TAG_MAP", "H1_DIMS", "M2_DIMS", "TASKS", "Recording", "Segment", "Splits", "bin_edges",
    "bin_spikes", "compile_tag_map", "discover", "load_recording", "load_split", "map_tag",
]