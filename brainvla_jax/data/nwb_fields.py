"""Validated reads of NWB (HDF5) fields for the FALCON readers (:mod:`brainvla_jax.data.falcon`).

Every malformed field is a ``ValueError`` naming the file, the field, what was expected and what was found
(``field_error``), with a fix where one is known: numeric dtypes (no complex values, strings, objects or compound
types), finite values, time series timestamps (explicit ``timestamps`` or ``starting_time`` + k·period, FALCON
storing the bin *period* in ``rate``), uniform 20 ms grids, non-overlapping interval tables, the ragged units
table (unique ids) and boolean evaluation masks (``eval_mask`` or the legacy ``Blacklist``). Files are read with
h5py, never pynwb, so reading is fast and every failure points at one field.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

#: FALCON's bin period in seconds (20 ms bins); timestamps and ``rate`` are checked against it.
BIN = 0.02


def field_error(path: Path, fld: str, expected: str, found: str, fix: str = "") -> ValueError:
    msg = f"{path.name}: field '{fld}': expected {expected}, found {found}."
    return ValueError(msg + (f" {fix}" if fix else ""))



def strings(ds) -> list[str]:
    vals = ds[()]
    vals = np.atleast_1d(vals)
    return [v.decode() if isinstance(v, bytes) else str(v) for v in vals]


_KIND_NAMES = {"c": "complex numbers", "S": "byte strings", "U": "strings", "O": "objects (e.g. strings)",
               "V": "a compound/opaque type", "M": "datetimes", "m": "timedeltas"}


def numeric(path: Path, fld: str, ds, what: str = "real numbers", ints: bool = False,
             allow_bool: bool = False) -> np.ndarray:
    """``ds[()]`` as an array, after checking that its dtype holds numbers: complex values (the imaginary part
    would be dropped), strings, objects and compound types are a ValueError naming the field (``ints``:
    integers only, e.g. ragged indices; a float index would be truncated)."""
    try:
        arr = np.asarray(ds[()])
    except (OSError, TypeError, ValueError) as e:
        raise field_error(path, fld, what, f"data h5py cannot read ({e})", "Re-export or re-download the file.") from None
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
        raise field_error(path, fld, f"{what} of a numeric dtype ({kinds})", f"{found} (dtype {arr.dtype})", fix)
    return arr


def check_finite(path: Path, fld: str, arr: np.ndarray) -> None:
    bad = ~np.isfinite(arr)
    if bad.any():
        first = np.argwhere(bad)[0]
        kinds = []
        if np.isnan(arr).any():
            kinds.append("NaN")
        if np.isinf(arr).any():
            kinds.append("inf")
        raise field_error(path, fld, "finite values", f"{int(bad.sum())} {'/'.join(kinds)} value(s), first at index "
                   f"{tuple(int(i) for i in first)}", "Interpolate or mask the bad bins before loading.")


def open_nwb(path: Path):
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


def get_field(path: Path, f, key: str, what: str, fix: str = ""):
    if key not in f:
        parent = key.rsplit("/", 1)[0] if "/" in key else ""
        have = sorted(f[parent].keys()) if (parent == "" or parent in f) else []
        where = f"'{parent or '/'}' holds {have}" if (parent in f or parent == "") else f"no '{parent}' group"
        raise field_error(path, key, what, f"nothing: the field is missing ({where})", fix)
    return f[key]


def series_times(path: Path, f, key: str, n: int) -> tuple[np.ndarray, str]:
    """Timestamps of a TimeSeries group: explicit ``timestamps`` or ``starting_time`` + k·rate (period)."""
    g = f[key]
    if "timestamps" in g:
        ts = numeric(path, f"{key}/timestamps", g["timestamps"], "timestamps in seconds").astype(np.float64)
        if ts.shape != (n,):
            raise field_error(path, f"{key}/timestamps", f"shape ({n},) matching its data", f"shape {ts.shape}")
        return ts, "timestamps"
    if "starting_time" not in g or "rate" not in g["starting_time"].attrs:
        raise field_error(path, f"{key}/starting_time", "a 'starting_time' with a 'rate' attribute or 'timestamps'",
                   "neither")
    rate = scalar(path, f"{key}/starting_time.rate", g["starting_time"].attrs["rate"])
    start = scalar(path, f"{key}/starting_time", numeric(path, f"{key}/starting_time", g["starting_time"],
                                                           "a start time in seconds"))
    check_rate(path, f"{key}/starting_time.rate", rate)
    if not np.isfinite(start):
        raise field_error(path, f"{key}/starting_time", "a finite start time in seconds", f"{start}")
    return start + np.arange(n) * rate, "rate"


def scalar(path: Path, fld: str, v) -> float:
    a = np.asarray(v)
    if a.dtype.kind not in "iuf" or a.size != 1:
        raise field_error(path, fld, "one real number", f"{a.dtype} of shape {a.shape}" if a.size != 1 else
                   f"{_KIND_NAMES.get(a.dtype.kind, a.dtype)} ({a.reshape(-1)[0]!r})",
                   "Store a plain float (seconds).")
    return float(a.reshape(-1)[0])


def check_rate(path: Path, fld: str, rate: float) -> None:
    if np.isclose(rate, BIN, rtol=1e-6, atol=0):
        return
    if np.isclose(rate, 1.0 / BIN, rtol=1e-3):
        raise field_error(path, fld, f"the bin period {BIN} s (FALCON stores the period in 'rate', not the frequency)",
                   f"{rate:g}, i.e. the rate stored as Hz", f"Write rate={BIN} (seconds per bin).")
    raise field_error(path, fld, f"the bin period {BIN} s", f"{rate:g}", "FALCON files are binned at 20 ms.")


def check_uniform(path: Path, fld: str, ts: np.ndarray) -> None:
    if not np.all(np.isfinite(ts)):
        raise field_error(path, fld, "finite timestamps", f"{int((~np.isfinite(ts)).sum())} non-finite value(s)")
    if ts.size < 2:
        return
    gaps = np.diff(ts)
    if (gaps <= 0).any():
        i = int(np.argmax(gaps <= 0))
        raise field_error(path, fld, "strictly increasing timestamps",
                   f"t[{i + 1}]={ts[i + 1]:.6f} <= t[{i}]={ts[i]:.6f}")
    bad = ~np.isclose(gaps, BIN)
    if bad.any():
        i = int(np.argmax(bad))
        raise field_error(path, fld, f"uniform timestamps {BIN} s apart",
                   f"{int(bad.sum())} non-uniform step(s), the first {gaps[i]:.6f} s between t[{i}] and t[{i + 1}]",
                   "Gaps in the bin grid are not supported; split the file at the gap.")


def read_units(path: Path, f) -> tuple[np.ndarray, np.ndarray, int]:
    if "units" not in f or "spike_times" not in f["units"]:
        raise field_error(path, "units/spike_times", "a units table with a spike_times column (one row per unit)",
                   "no units table" if "units" not in f else f"columns {sorted(f['units'].keys())}")
    g = f["units"]
    n = int(g["id"].shape[0]) if "id" in g else int(g["spike_times_index"].shape[0])
    if n == 0:
        raise field_error(path, "units", "at least one unit", "zero units (an empty units table)")
    if "spike_times_index" not in g:
        raise field_error(path, "units/spike_times_index", "the ragged index of spike_times", "nothing (missing)")
    times = numeric(path, "units/spike_times", g["spike_times"], "spike times in seconds").astype(np.float64)
    ends = numeric(path, "units/spike_times_index", g["spike_times_index"], "integer end offsets",
                    ints=True).astype(np.int64)
    if ends.shape != (n,) or (ends.size and (np.any(np.diff(ends) < 0) or ends[-1] != times.size)):
        raise field_error(path, "units/spike_times_index", f"{n} non-decreasing end offsets ending at {times.size}",
                   f"shape {ends.shape}" + (f", last {ends[-1]}" if ends.size else ""))
    check_finite(path, "units/spike_times", times)
    if "id" in g:
        ids = numeric(path, "units/id", g["id"], "unique integer unit ids", ints=True)
        uniq, cnt = np.unique(ids, return_counts=True)
        if (cnt > 1).any():
            dup = uniq[cnt > 1]
            raise field_error(path, "units/id", "unique unit ids (one row per unit)",
                       f"{int((cnt[cnt > 1] - 1).sum())} duplicate(s): id {', '.join(str(int(x)) for x in dup[:5])}"
                       f"{' ...' if dup.size > 5 else ''} appear(s) more than once",
                       "A unit exported twice would be counted as two channels; remove the duplicate rows.")
    units = np.repeat(np.arange(n, dtype=np.int32), np.diff(np.concatenate([[0], ends])))
    order = np.argsort(times, kind="stable")
    return times[order], units[order], n


def _mask_values(path: Path, fld: str, ds) -> np.ndarray:
    """A boolean mask series (bool, or numbers that are all 0/1: NaN would silently read as True)."""
    m = numeric(path, fld, ds, "a boolean mask (bool or 0/1)", allow_bool=True)
    if m.dtype.kind in "iuf":
        bad = ~np.isin(m, (0, 1))
        if bad.any():
            i = int(np.argmax(bad))
            raise field_error(path, fld, "a boolean mask (bool or 0/1)", f"{int(bad.sum())} other value(s), the first "
                       f"{m[i]!r} at bin {i}", "Store the mask as bool (True = evaluate).")
    return m


def read_mask(path: Path, f, n: int) -> np.ndarray:
    if "acquisition/eval_mask" in f:
        m = _mask_values(path, "acquisition/eval_mask/data", f["acquisition/eval_mask/data"])
        if m.shape != (n,):
            raise field_error(path, "acquisition/eval_mask", f"shape ({n},) like the kinematics", f"shape {m.shape}")
        return m.astype(bool)
    if "acquisition/Blacklist" in f:  # older files: Blacklist = True means ignore
        m = _mask_values(path, "acquisition/Blacklist/data", f["acquisition/Blacklist/data"])
        if m.shape != (n,):
            raise field_error(path, "acquisition/Blacklist", f"shape ({n},) like the kinematics", f"shape {m.shape}")
        return ~m.astype(bool)
    have = sorted(f["acquisition"].keys())
    raise field_error(path, "acquisition/eval_mask", "an eval_mask (or legacy Blacklist) TimeSeries",
               f"neither: both are missing (acquisition holds {have})")


def check_intervals(path: Path, fld: str, start: np.ndarray, stop: np.ndarray, what: str) -> None:
    """Interval rows: finite, stop >= start, and no two rows overlapping (1 µs tolerance): an inverted row
    would silently give no bins, overlapping rows would give bins to two trials/segments."""
    check_finite(path, f"{fld}/start_time", start)
    check_finite(path, f"{fld}/stop_time", stop)
    if np.any(stop < start):
        i = int(np.argmax(stop < start))
        raise field_error(path, f"{fld}/stop_time", "stop_time >= start_time in every row",
                   f"{what} {i}: start {start[i]:.4f} > stop {stop[i]:.4f} ({int((stop < start).sum())} such row(s))",
                   "Swap the columns of the inverted rows or drop them.")
    order = np.argsort(start, kind="stable")
    s_, e_ = start[order], stop[order]
    over = s_[1:] < e_[:-1] - 1e-6
    if over.any():
        j = int(np.argmax(over))
        a, b = int(order[j]), int(order[j + 1])
        raise field_error(path, f"{fld}", f"non-overlapping {what}s", f"{what} {a} [{start[a]:.4f}, {stop[a]:.4f}) overlaps "
                   f"{what} {b} [{start[b]:.4f}, {stop[b]:.4f}) ({int(over.sum())} overlap(s))",
                   f"Each bin belongs to one {what}; fix the {what} boundaries.")
