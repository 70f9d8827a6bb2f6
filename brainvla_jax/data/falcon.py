"""Readers for the FALCON H1 (human, 7-DoF) and M2 (monkey, 2-DoF fingers) NWB files as DANDI ships them.

What the files hold is in ``specs/falcon.md``; the official reader is
``falcon_challenge.dataloaders.load_nwb`` (PyPI ``falcon-challenge`` 1.0.2). :func:`load_recording` returns
the same binned counts, covariates (velocity), ``trial_change`` and ``eval_mask`` as the official reader
(``tests/test_official_reader.py`` checks it), plus everything downstream stages need: spike times, position,
trials, H1 task segments from ``intervals/epochs``, M2 targets, session id / day / split from the file name.

Files are read with h5py (the NWB HDF5 layout), which is fast and lets every malformed field get a
``ValueError`` naming the file, the field, what was expected and what was found.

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
from brainvla_jax.data.splits import Splits, check_dataset, discover, parse_name  # noqa: F401  (re-export)

BIN = 0.02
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


# ----------------------------------------------------------------------------------------------- helpers


def _err(path: Path, fld: str, expected: str, found: str, fix: str = "") -> ValueError:
    msg = f"{path.name}: field '{fld}': expected {expected}, found {found}."
    return ValueError(msg + (f" {fix}" if fix else ""))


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


def _strings(ds) -> list[str]:
    vals = ds[()]
    vals = np.atleast_1d(vals)
    return [v.decode() if isinstance(v, bytes) else str(v) for v in vals]


_KIND_NAMES = {"c": "complex numbers", "S": "byte strings", "U": "strings", "O": "objects (e.g. strings)",
               "V": "a compound/opaque type", "M": "datetimes", "m": "timedeltas"}


def _numeric(path: Path, fld: str, ds, what: str = "real numbers", ints: bool = False,
             allow_bool: bool = False) -> np.ndarray:
    """``ds[()]`` as an array, after checking that its dtype holds numbers: complex values (the imaginary part
    would be dropped), strings, objects and compound types are a ValueError naming the field (``ints``:
    integers only, e.g. ragged indices; a float index would be truncated)."""
    try:
        arr = np.asarray(ds[()])
    except (OSError, TypeError, ValueError) as e:
        raise _err(path, fld, what, f"data h5py cannot read ({e})", "Re-export or re-download the file.") from None
    k = arr.dtype.kind
    ok = "iu" if ints else "iuf"
    if allow_bool or (not ints and k == "b"):
        ok += "b"
    if k not in ok:
        found = _KIND_NAMES.get(k, f"dtype {arr.dtype}") if k not in "iufb" else f"dtype {arr.dtype}"
        fix = ("Store the real part only (or magnitudes) as float." if k == "c" else
               "Store the values as numbers (float64/int), not text." if k in "SUO" else
               "Store integer offsets." if ints else "Store plain float64/int values.")
        kinds = "integer" if ints else "int/float" + ("/bool" if "b" in ok else "")
        raise _err(path, fld, f"{what} of a numeric dtype ({kinds})", f"{found} (dtype {arr.dtype})", fix)
    return arr


def _check_finite(path: Path, fld: str, arr: np.ndarray) -> None:
    bad = ~np.isfinite(arr)
    if bad.any():
        first = np.argwhere(bad)[0]
        kinds = []
        if np.isnan(arr).any():
            kinds.append("NaN")
        if np.isinf(arr).any():
            kinds.append("inf")
        raise _err(path, fld, "finite values", f"{int(bad.sum())} {'/'.join(kinds)} value(s), first at index "
                   f"{tuple(int(i) for i in first)}", "Interpolate or mask the bad bins before loading.")


def _open(path: Path):
    import h5py

    if not path.exists():
        raise ValueError(f"{path.name}: expected an NWB file at {str(path)!r}, found nothing there.")
    if path.is_dir():
        raise ValueError(f"{path.name}: expected an NWB (HDF5) file, found a directory at {str(path)!r}.")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise ValueError(
            f"{path.name}: expected an NWB (HDF5) file, found a file HDF5 cannot open ({e}). "
            f"Is it a partial download?"
        ) from None
    nwb_version = f.attrs.get("nwb_version")
    if nwb_version is None or f.attrs.get("neurodata_type", b"NWBFile") not in ("NWBFile", b"NWBFile"):
        f.close()
        raise ValueError(
            f"{path.name}: field 'nwb_version': expected an NWB file (root attribute nwb_version, "
            f"neurodata_type NWBFile), found a plain HDF5 file without them."
        )
    return f


def _get(path: Path, f, key: str, what: str, fix: str = ""):
    if key not in f:
        parent = key.rsplit("/", 1)[0] if "/" in key else ""
        have = sorted(f[parent].keys()) if (parent == "" or parent in f) else []
        where = f"'{parent or '/'}' holds {have}" if (parent in f or parent == "") else f"no '{parent}' group"
        raise _err(path, key, what, f"nothing: the field is missing ({where})", fix)
    return f[key]


def _series_times(path: Path, f, key: str, n: int) -> tuple[np.ndarray, str]:
    """Timestamps of a TimeSeries group: explicit ``timestamps`` or ``starting_time`` + k·rate (period)."""
    g = f[key]
    if "timestamps" in g:
        ts = _numeric(path, f"{key}/timestamps", g["timestamps"], "timestamps in seconds").astype(np.float64)
        if ts.shape != (n,):
            raise _err(path, f"{key}/timestamps", f"shape ({n},) matching its data", f"shape {ts.shape}")
        return ts, "timestamps"
    if "starting_time" not in g or "rate" not in g["starting_time"].attrs:
        raise _err(path, f"{key}/starting_time", "a 'starting_time' with a 'rate' attribute or 'timestamps'",
                   "neither")
    rate = _scalar(path, f"{key}/starting_time.rate", g["starting_time"].attrs["rate"])
    start = _scalar(path, f"{key}/starting_time", _numeric(path, f"{key}/starting_time", g["starting_time"],
                                                           "a start time in seconds"))
    _check_rate(path, f"{key}/starting_time.rate", rate)
    if not np.isfinite(start):
        raise _err(path, f"{key}/starting_time", "a finite start time in seconds", f"{start}")
    return start + np.arange(n) * rate, "rate"


def _scalar(path: Path, fld: str, v) -> float:
    a = np.asarray(v)
    if a.dtype.kind not in "iuf" or a.size != 1:
        raise _err(path, fld, "one real number", f"{a.dtype} of shape {a.shape}" if a.size != 1 else
                   f"{_KIND_NAMES.get(a.dtype.kind, a.dtype)} ({a.reshape(-1)[0]!r})",
                   "Store a plain float (seconds).")
    return float(a.reshape(-1)[0])


def _check_rate(path: Path, fld: str, rate: float) -> None:
    if np.isclose(rate, BIN, rtol=1e-6, atol=0):
        return
    if np.isclose(rate, 1.0 / BIN, rtol=1e-3):
        raise _err(path, fld, f"the bin period {BIN} s (FALCON stores the period in 'rate', not the frequency)",
                   f"{rate:g}, i.e. the rate stored as Hz", f"Write rate={BIN} (seconds per bin).")
    raise _err(path, fld, f"the bin period {BIN} s", f"{rate:g}", "FALCON files are binned at 20 ms.")


def _check_uniform(path: Path, fld: str, ts: np.ndarray) -> None:
    if not np.all(np.isfinite(ts)):
        raise _err(path, fld, "finite timestamps", f"{int((~np.isfinite(ts)).sum())} non-finite value(s)")
    if ts.size < 2:
        return
    gaps = np.diff(ts)
    if (gaps <= 0).any():
        i = int(np.argmax(gaps <= 0))
        raise _err(path, fld, "strictly increasing timestamps",
                   f"t[{i + 1}]={ts[i + 1]:.6f} <= t[{i}]={ts[i]:.6f}")
    bad = ~np.isclose(gaps, BIN)
    if bad.any():
        i = int(np.argmax(bad))
        raise _err(path, fld, f"uniform timestamps {BIN} s apart",
                   f"{int(bad.sum())} non-uniform step(s), the first {gaps[i]:.6f} s between t[{i}] and t[{i + 1}]",
                   "Gaps in the bin grid are not supported; split the file at the gap.")


def _read_units(path: Path, f) -> tuple[np.ndarray, np.ndarray, int]:
    if "units" not in f or "spike_times" not in f["units"]:
        raise _err(path, "units/spike_times", "a units table with a spike_times column (one row per unit)",
                   "no units table" if "units" not in f else f"columns {sorted(f['units'].keys())}")
    g = f["units"]
    n = int(g["id"].shape[0]) if "id" in g else int(g["spike_times_index"].shape[0])
    if n == 0:
        raise _err(path, "units", "at least one unit", "zero units (an empty units table)")
    if "spike_times_index" not in g:
        raise _err(path, "units/spike_times_index", "the ragged index of spike_times", "nothing (missing)")
    times = _numeric(path, "units/spike_times", g["spike_times"], "spike times in seconds").astype(np.float64)
    ends = _numeric(path, "units/spike_times_index", g["spike_times_index"], "integer end offsets",
                    ints=True).astype(np.int64)
    if ends.shape != (n,) or (ends.size and (np.any(np.diff(ends) < 0) or ends[-1] != times.size)):
        raise _err(path, "units/spike_times_index", f"{n} non-decreasing end offsets ending at {times.size}",
                   f"shape {ends.shape}" + (f", last {ends[-1]}" if ends.size else ""))
    _check_finite(path, "units/spike_times", times)
    if "id" in g:
        ids = _numeric(path, "units/id", g["id"], "unique integer unit ids", ints=True)
        uniq, cnt = np.unique(ids, return_counts=True)
        if (cnt > 1).any():
            dup = uniq[cnt > 1]
            raise _err(path, "units/id", "unique unit ids (one row per unit)",
                       f"{int((cnt[cnt > 1] - 1).sum())} duplicate(s): id {', '.join(str(int(x)) for x in dup[:5])}"
                       f"{' ...' if dup.size > 5 else ''} appear(s) more than once",
                       "A unit exported twice would be counted as two channels; remove the duplicate rows.")
    units = np.repeat(np.arange(n, dtype=np.int32), np.diff(np.concatenate([[0], ends])))
    order = np.argsort(times, kind="stable")
    return times[order], units[order], n


def _mask_values(path: Path, fld: str, ds) -> np.ndarray:
    """A boolean mask series (bool, or numbers that are all 0/1: NaN would silently read as True)."""
    m = _numeric(path, fld, ds, "a boolean mask (bool or 0/1)", allow_bool=True)
    if m.dtype.kind in "iuf":
        bad = ~np.isin(m, (0, 1))
        if bad.any():
            i = int(np.argmax(bad))
            raise _err(path, fld, "a boolean mask (bool or 0/1)", f"{int(bad.sum())} other value(s), the first "
                       f"{m[i]!r} at bin {i}", "Store the mask as bool (True = evaluate).")
    return m


def _read_mask(path: Path, f, n: int) -> np.ndarray:
    if "acquisition/eval_mask" in f:
        m = _mask_values(path, "acquisition/eval_mask/data", f["acquisition/eval_mask/data"])
        if m.shape != (n,):
            raise _err(path, "acquisition/eval_mask", f"shape ({n},) like the kinematics", f"shape {m.shape}")
        return m.astype(bool)
    if "acquisition/Blacklist" in f:  # older files: Blacklist = True means ignore
        m = _mask_values(path, "acquisition/Blacklist/data", f["acquisition/Blacklist/data"])
        if m.shape != (n,):
            raise _err(path, "acquisition/Blacklist", f"shape ({n},) like the kinematics", f"shape {m.shape}")
        return ~m.astype(bool)
    have = sorted(f["acquisition"].keys())
    raise _err(path, "acquisition/eval_mask", "an eval_mask (or legacy Blacklist) TimeSeries",
               f"neither: both are missing (acquisition holds {have})")


def _detect(path: Path, f, dataset: str | None, name_ds: str | None) -> str:
    acq = set(f["acquisition"].keys()) if "acquisition" in f else set()
    content = "h1" if "OpenLoopKinematicsVelocity" in acq else ("m2" if "finger_vel" in acq else None)
    if dataset is not None:
        return check_dataset(dataset)
    if content and name_ds and content != name_ds:
        raise _err(path, "acquisition", f"{name_ds.upper()} fields (the file name says {name_ds.upper()})",
                   f"{content.upper()} fields", "Rename the file or pass dataset= explicitly.")
    d = content or name_ds
    if d is None:
        raise _err(path, "acquisition", "'OpenLoopKinematicsVelocity' (H1) or 'finger_vel' (M2)",
                   f"{sorted(acq)}", "Is this a FALCON H1/M2 file?")
    return d


# ----------------------------------------------------------------------------------------------- H1


def _read_h1(path: Path, f, tag_map) -> dict:
    fix = "Is this a FALCON H1 file as DANDI 000954 ships it?"
    vel_g = _get(path, f, "acquisition/OpenLoopKinematicsVelocity", "a (T, 7) TimeSeries", fix)
    pos_g = _get(path, f, "acquisition/OpenLoopKinematics", "a (T, 7) TimeSeries", fix)
    vel = _numeric(path, "acquisition/OpenLoopKinematicsVelocity/data",
                   _get(path, f, "acquisition/OpenLoopKinematicsVelocity/data", "a (T, 7) array"), "a (T, 7) array")
    pos = _numeric(path, "acquisition/OpenLoopKinematics/data",
                   _get(path, f, "acquisition/OpenLoopKinematics/data", "a (T, 7) array"), "a (T, 7) array")
    if vel.ndim != 2 or vel.shape[1] != 7:
        raise _err(path, "acquisition/OpenLoopKinematicsVelocity", "shape (T, 7) (tx,ty,tz,rx,g1,g2,g3)",
                   f"shape {vel.shape}")
    n = vel.shape[0]
    if n == 0:
        raise _err(path, "acquisition/OpenLoopKinematicsVelocity", "at least one bin", "an empty (0, 7) array")
    if pos.shape != vel.shape:
        raise _err(path, "acquisition/OpenLoopKinematics", f"shape {vel.shape} like OpenLoopKinematicsVelocity",
                   f"shape {pos.shape}")
    _check_finite(path, "acquisition/OpenLoopKinematicsVelocity", vel)
    _check_finite(path, "acquisition/OpenLoopKinematics", pos)
    if "starting_time" in vel_g and "rate" in vel_g["starting_time"].attrs:
        _check_rate(path, "acquisition/OpenLoopKinematicsVelocity/starting_time.rate",
                    _scalar(path, "acquisition/OpenLoopKinematicsVelocity/starting_time.rate",
                            vel_g["starting_time"].attrs["rate"]))
    ts, kind = _series_times(path, f, "acquisition/OpenLoopKinematics", n)
    if kind == "timestamps":
        _check_uniform(path, "acquisition/OpenLoopKinematics/timestamps", ts)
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
    _get(path, f, "acquisition/TrialNum", "a (T,) TimeSeries of 1-indexed trial numbers", fix)
    trial_num = _numeric(path, "acquisition/TrialNum/data", _get(path, f, "acquisition/TrialNum/data", "a (T,) array"),
                         "1-indexed trial numbers").astype(np.float64)
    if trial_num.shape != (n,):
        raise _err(path, "acquisition/TrialNum", f"shape ({n},) like the kinematics", f"shape {trial_num.shape}")
    mask = _read_mask(path, f, n)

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
        raise _err(path, "acquisition/TrialNum", "at least one trial (a bin with a finite TrialNum > 0)",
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
            raise _err(path, f"intervals/epochs/{col}", "an epochs table with start_time, stop_time and tags",
                       f"columns {sorted(g.keys())}")
    start = _numeric(path, "intervals/epochs/start_time", g["start_time"], "times in seconds").astype(np.float64)
    stop = _numeric(path, "intervals/epochs/stop_time", g["stop_time"], "times in seconds").astype(np.float64)
    tags_data = _strings(g["tags"])
    if "tags_index" in g:
        ends = _numeric(path, "intervals/epochs/tags_index", g["tags_index"], "integer end offsets",
                        ints=True).astype(np.int64)
        if ends.ndim != 1 or (ends.size and (ends[0] < 0 or np.any(np.diff(ends) < 0)
                                             or ends[-1] != len(tags_data))):
            raise _err(path, "intervals/epochs/tags_index", f"non-decreasing end offsets ending at "
                       f"{len(tags_data)} (the number of tags)", f"{ends.tolist()[:6]}"
                       + (f" ending at {int(ends[-1])}" if ends.size else ""),
                       "The ragged tags column is inconsistent; re-export the epochs table.")
        starts = np.concatenate([[0], ends[:-1]])
        tags = [tags_data[a:b] for a, b in zip(starts, ends)]
    else:
        tags = [[t] for t in tags_data]
    if not (len(start) == len(stop) == len(tags)):
        raise _err(path, "intervals/epochs", "start_time, stop_time and tags of equal length",
                   f"{len(start)}, {len(stop)} and {len(tags)}")
    _check_intervals(path, "intervals/epochs", start, stop, "epoch")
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
        raise _err(path, "intervals/epochs", "epochs inside the trials (on the bins' clock "
                   f"[{ts[0] - BIN:.3f}, {ts[-1]:.3f}] s)", f"{len(start)} epoch(s), none starting inside a trial "
                   f"(they span [{start.min():.3f}, {stop.max():.3f}] s)",
                   "Epochs and kinematics must share one clock; check the epochs' times.")
    return segments, unmapped


def _check_intervals(path: Path, fld: str, start: np.ndarray, stop: np.ndarray, what: str) -> None:
    """Interval rows: finite, stop >= start, and no two rows overlapping (1 µs tolerance): an inverted row
    would silently give no bins, overlapping rows would give bins to two trials/segments."""
    _check_finite(path, f"{fld}/start_time", start)
    _check_finite(path, f"{fld}/stop_time", stop)
    if np.any(stop < start):
        i = int(np.argmax(stop < start))
        raise _err(path, f"{fld}/stop_time", "stop_time >= start_time in every row",
                   f"{what} {i}: start {start[i]:.4f} > stop {stop[i]:.4f} ({int((stop < start).sum())} such row(s))",
                   "Swap the columns of the inverted rows or drop them.")
    order = np.argsort(start, kind="stable")
    s_, e_ = start[order], stop[order]
    over = s_[1:] < e_[:-1] - 1e-6
    if over.any():
        j = int(np.argmax(over))
        a, b = int(order[j]), int(order[j + 1])
        raise _err(path, f"{fld}", f"non-overlapping {what}s", f"{what} {a} [{start[a]:.4f}, {stop[a]:.4f}) overlaps "
                   f"{what} {b} [{start[b]:.4f}, {stop[b]:.4f}) ({int(over.sum())} overlap(s))",
                   f"Each bin belongs to one {what}; fix the {what} boundaries.")


# ----------------------------------------------------------------------------------------------- M2


def _read_pair(path: Path, f, key: str) -> tuple[np.ndarray, np.ndarray]:
    fix = "Is this a FALCON M2 file as DANDI 000953 ships it?"
    _get(path, f, f"acquisition/{key}", "a BehavioralTimeSeries with TimeSeries 'index' and 'mrs'", fix)
    cols, times = [], None
    for name in M2_DIMS:
        sk = f"acquisition/{key}/{name}"
        if sk not in f:
            raise _err(path, sk, f"TimeSeries 'index' and 'mrs' inside '{key}'",
                       f"{sorted(f[f'acquisition/{key}'].keys())}", fix)
        d = _numeric(path, f"{sk}/data", _get(path, f, f"{sk}/data", "a (T,) array"), "a (T,) array").astype(np.float64)
        if d.ndim == 2 and d.shape[1] == 1:
            d = d[:, 0]
        if d.ndim != 1:
            raise _err(path, f"{sk}/data", "a 1-D (T,) array", f"shape {d.shape}")
        if cols and d.shape != cols[0].shape:
            raise _err(path, f"{sk}/data", f"shape {cols[0].shape} like '{key}/index'", f"shape {d.shape}")
        ts, _ = _series_times(path, f, sk, d.shape[0])
        if times is not None and not np.allclose(ts, times, rtol=0, atol=1e-6):
            raise _err(path, f"{sk}/timestamps", f"the timestamps of '{key}/index'", "different timestamps")
        times = ts if times is None else times
        cols.append(d)
    return np.stack(cols, axis=1), times


def _read_m2(path: Path, f) -> dict:
    vel, ts = _read_pair(path, f, "finger_vel")
    pos, pts = _read_pair(path, f, "finger_pos")
    n = vel.shape[0]
    if n == 0:
        raise _err(path, "acquisition/finger_vel", "at least one bin", "empty series")
    if pos.shape != vel.shape or not np.allclose(pts, ts, rtol=0, atol=1e-6):
        raise _err(path, "acquisition/finger_pos", f"{n} samples on the timestamps of finger_vel",
                   f"{pos.shape[0]} samples" + ("" if pos.shape != vel.shape else " on other timestamps"))
    _check_uniform(path, "acquisition/finger_vel/index/timestamps", ts)
    _check_finite(path, "acquisition/finger_vel", vel)
    _check_finite(path, "acquisition/finger_pos", pos)
    if "acquisition/eval_mask" in f:
        g = f["acquisition/eval_mask"]
        if "timestamps" in g and g["timestamps"].shape == (n,):
            if not np.allclose(g["timestamps"][()], ts, rtol=0, atol=1e-6):
                raise _err(path, "acquisition/eval_mask/timestamps", "the timestamps of finger_vel",
                           "different timestamps")
    mask = _read_mask(path, f, n)

    fix = "M2 files carry a trials table with start_time, stop_time and tgt_loc."
    g = _get(path, f, "intervals/trials", "a trials table", fix)
    for col in ("start_time", "stop_time", "tgt_loc"):
        if col not in g:
            raise _err(path, f"intervals/trials/{col}", "a trials column " + col, f"columns {sorted(g.keys())}",
                       fix)
    start = _numeric(path, "intervals/trials/start_time", g["start_time"], "times in seconds").astype(np.float64)
    stop = _numeric(path, "intervals/trials/stop_time", g["stop_time"], "times in seconds").astype(np.float64)
    tgt = _numeric(path, "intervals/trials/tgt_loc", g["tgt_loc"], "targets [index, mrs]").astype(np.float32)
    k = start.shape[0]
    if k == 0:
        raise _err(path, "intervals/trials", "at least one trial", "an empty trials table", fix)
    if tgt.shape != (k, 2):
        raise _err(path, "intervals/trials/tgt_loc", f"shape ({k}, 2) ([index, mrs] per trial)", f"shape {tgt.shape}")
    if stop.shape != (k,):
        raise _err(path, "intervals/trials/stop_time", f"shape ({k},) like start_time", f"shape {stop.shape}")
    _check_intervals(path, "intervals/trials", start, stop, "trial")
    _check_finite(path, "intervals/trials/tgt_loc", tgt)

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
        raise _err(path, "units/spike_times", f"spike times inside the recording's bins [{lo:.3f}, {hi:.3f}] s",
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
    f = _open(path)
    try:
        d = _detect(path, f, dataset, info.dataset if info else None)
        raw = _read_h1(path, f, tag_map) if d == "h1" else _read_m2(path, f)
        spike_times, spike_units, n_units = _read_units(path, f)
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
