"""OpenVLA-OFT's ``bounds_q99`` action/proprio normalisation and its ``dataset_statistics.json``.

``x_n = clip(2 (x − q01) / (q99 − q01 + 1e-8) − 1, −1, 1)`` per dimension, inverse
``x = 0.5 (x_n + 1)(q99 − q01 + 1e-8) + q01`` (specs/vla.md, "Normalisation"). Dimensions whose ``mask`` is
False pass through unchanged (OpenVLA's convention, used there for binary gripper dims); all our dims are
continuous, so :func:`compute_statistics` writes an all-True mask (ours).

Both functions dispatch on their input: numpy in → numpy out; a jax array (or tracer) in → jnp, so they
can be used inside jit.

>>> st = compute_statistics(np.linspace(0, 1, 101)[:, None], np.zeros((101, 1)), num_trajectories=1)
>>> normalize_bounds_q99(np.array([0.01, 0.5, 0.99, 2.0]), st["action"]).round(6).tolist()
[-1.0, -0.0, 1.0, 1.0]
"""

from __future__ import annotations

import json
import os
from typing import Any, Mapping

import numpy as np

from brainvla_jax.config import did_you_mean

EPS = 1e-8
_FIELDS = ("mean", "std", "max", "min", "q01", "q99", "mask")
_GROUPS = ("action", "proprio")


def _xp(*arrays):
    import jax

    if any(isinstance(a, jax.Array) for a in arrays):
        import jax.numpy as jnp

        return jnp
    return np


def _bounds(stats_or_q01, q99, mask):
    if isinstance(stats_or_q01, Mapping):
        if q99 is not None:
            raise ValueError("pass either a statistics entry (with q01/q99) or q01 and q99 arrays, not both.")
        s = stats_or_q01
        missing = [k for k in ("q01", "q99") if k not in s]
        if missing:
            raise ValueError(f"statistics entry lacks {missing}: expected keys q01, q99 (and optionally mask).")
        return s["q01"], s["q99"], s.get("mask") if mask is None else mask
    if q99 is None:
        raise ValueError("pass a statistics entry {q01, q99, mask} or both q01 and q99.")
    return stats_or_q01, q99, mask


def normalize_bounds_q99(x, stats_or_q01, q99=None, mask=None):
    """Normalise ``x`` [..., D] to [−1, 1] with the 1st/99th percentiles.

    Args:
      x: [..., D] raw values (numpy or jax).
      stats_or_q01: a statistics entry (``stats["action"]``) with q01/q99/mask, or the q01 array [D].
      q99: the q99 array [D] when ``stats_or_q01`` is q01.
      mask: bool [D]; False dims pass through. Defaults to the entry's mask, else all True.
    """
    lo, hi, m = _bounds(stats_or_q01, q99, mask)
    xp = _xp(x, lo, hi)
    x = xp.asarray(x)
    lo = xp.asarray(lo, dtype=x.dtype if xp.issubdtype(x.dtype, xp.floating) else None)
    hi = xp.asarray(hi, dtype=lo.dtype)
    y = xp.clip(2 * (x - lo) / (hi - lo + EPS) - 1, -1, 1)
    if m is not None:
        y = xp.where(xp.asarray(m, dtype=bool), y, x)
    return y


def unnormalize_bounds_q99(x_n, stats_or_q01, q99=None, mask=None):
    """Inverse of :func:`normalize_bounds_q99` (no clipping): ``0.5 (x_n + 1)(q99 − q01 + 1e-8) + q01``."""
    lo, hi, m = _bounds(stats_or_q01, q99, mask)
    xp = _xp(x_n, lo, hi)
    x_n = xp.asarray(x_n)
    lo = xp.asarray(lo, dtype=x_n.dtype if xp.issubdtype(x_n.dtype, xp.floating) else None)
    hi = xp.asarray(hi, dtype=lo.dtype)
    y = 0.5 * (x_n + 1) * (hi - lo + EPS) + lo
    if m is not None:
        y = xp.where(xp.asarray(m, dtype=bool), y, x_n)
    return y


def _group_stats(x: np.ndarray, name: str) -> dict:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or x.shape[0] < 1:
        raise ValueError(f"{name} must be [n, D] with n >= 1; got shape {x.shape}.")
    if not np.all(np.isfinite(x)):
        raise ValueError(
            f"{name} holds {int((~np.isfinite(x)).sum())} non-finite values: drop or fill them before "
            "computing statistics."
        )
    return {
        "mean": x.mean(0).tolist(),
        "std": x.std(0).tolist(),
        "max": x.max(0).tolist(),
        "min": x.min(0).tolist(),
        "q01": np.quantile(x, 0.01, axis=0).tolist(),
        "q99": np.quantile(x, 0.99, axis=0).tolist(),
        "mask": [True] * x.shape[1],
    }


def compute_statistics(actions, proprio, num_trajectories: int) -> dict:
    """Statistics in OpenVLA-OFT's schema over the training transitions.

    Args:
      actions: [n, D] every training action (one row per transition).
      proprio: [n, P] the matching proprio rows.
      num_trajectories: number of episodes they came from.

    Returns:
      ``{"action": {mean, std, max, min, q01, q99, mask}, "proprio": {...}, "num_transitions": n,
      "num_trajectories": num_trajectories}`` with plain-list values (JSON-ready). q01/q99 use
      ``np.quantile`` (linear interpolation), as OpenVLA does; std is the population std.
    """
    a, p = np.asarray(actions), np.asarray(proprio)
    if a.ndim == 2 and p.ndim == 2 and a.shape[0] != p.shape[0]:
        raise ValueError(f"actions and proprio must have the same rows; got {a.shape[0]} and {p.shape[0]}.")
    if int(num_trajectories) < 1:
        raise ValueError(f"num_trajectories must be >= 1; got {num_trajectories}.")
    return {
        "action": _group_stats(a, "actions"),
        "proprio": _group_stats(p, "proprio"),
        "num_transitions": int(a.shape[0]),
        "num_trajectories": int(num_trajectories),
    }


def clipped_movement(x, entry: Mapping) -> np.ndarray:
    """Per dimension, the fraction of ``Σ|x|`` that ``bounds_q99`` clips away: ``Σ|x − clip(x, q01, q99)| / Σ|x|``
    (0 where a dimension never moves). A velocity that moves in fewer than ~1 % of its transitions (a rare reach,
    then holds) gets q01/q99 bounds near 0, and its movement is clipped from every training target."""
    x = np.asarray(x, np.float64)
    lo, hi = np.asarray(entry["q01"], np.float64), np.asarray(entry["q99"], np.float64)
    lost = np.abs(x - np.clip(x, lo, hi)).sum(0)
    total = np.abs(x).sum(0)
    return np.where(total > 0, lost / np.where(total > 0, total, 1.0), 0.0)


#: :func:`clipped_movement` above which ``brainvla build`` warns (ours)
CLIP_WARN_FRACTION = 0.10


def warn_clipped_movement(actions, stats: Mapping, name: str, names=None, limit: float | None = None) -> np.ndarray:
    """Warn (UserWarning) naming every action dimension that loses more than ``limit`` (default
    :data:`CLIP_WARN_FRACTION`) of its summed |velocity| to the q01/q99 bounds; returns the per-dimension fractions."""
    import warnings

    limit = CLIP_WARN_FRACTION if limit is None else float(limit)
    frac = clipped_movement(actions, stats["action"])
    bad = np.nonzero(frac > limit)[0]
    if len(bad):
        label = [str(names[j]) if names is not None else f"dim {j}" for j in bad]
        lost = ", ".join(f"{n} {100 * frac[j]:.0f} %" for n, j in zip(label, bad))
        warnings.warn(f"{name}: the q01/q99 action bounds clip away {lost} of the summed |velocity| of the "
                      f"training transitions (limit {100 * limit:.0f} %): those dimensions move in too few "
                      "transitions for the 1st/99th percentiles to cover their movements, so stage B's normalised "
                      "targets lose them and no policy trained on them can reproduce them.", stacklevel=2)
    return frac


def validate_statistics(stats: Mapping[str, Any], name: str = "statistics", action_dim=None, proprio_dim=None) -> None:
    """Raise a ValueError (expected / found) if ``stats`` does not follow the schema."""
    if not isinstance(stats, Mapping):
        raise ValueError(f"{name}: expected a dict with keys action, proprio, num_transitions, num_trajectories; "
                         f"found {type(stats).__name__}.")
    missing = [k for k in (*_GROUPS, "num_transitions", "num_trajectories") if k not in stats]
    if missing:
        raise ValueError(f"{name}: missing keys {missing}; expected action, proprio, num_transitions, "
                         f"num_trajectories; found {sorted(stats)}.")
    for g, want in (("action", action_dim), ("proprio", proprio_dim)):
        entry = stats[g]
        if not isinstance(entry, Mapping):
            raise ValueError(f"{name}.{g}: expected a dict of {list(_FIELDS)}; found {type(entry).__name__}.")
        miss = [f for f in _FIELDS if f not in entry]
        if miss:
            raise ValueError(f"{name}.{g}: missing fields {miss}; expected {list(_FIELDS)}; found {sorted(entry)}.")
        lens = {f: len(np.atleast_1d(np.asarray(entry[f]))) for f in _FIELDS}
        d = lens["q01"] if want is None else int(want)
        wrong = {f: n for f, n in lens.items() if n != d}
        if wrong:
            raise ValueError(f"{name}.{g}: every field must have length {d}"
                             f"{' (the expected dimension)' if want is not None else ' (as q01)'}; found {wrong}.")
        lo, hi = np.asarray(entry["q01"], float), np.asarray(entry["q99"], float)
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo <= hi)):
            raise ValueError(f"{name}.{g}: expected finite q01 <= q99; found q01={lo.tolist()}, q99={hi.tolist()}.")


def save_statistics(path, stats_by_dataset: Mapping[str, Mapping]) -> None:
    """Write ``{dataset_name: stats}`` to ``path`` (a ``dataset_statistics.json``), validating each entry."""
    if not isinstance(stats_by_dataset, Mapping) or not stats_by_dataset:
        raise ValueError("expected a non-empty {dataset_name: statistics} dict, e.g. {'h1': compute_statistics(...)}.")
    out = {}
    for ds, st in stats_by_dataset.items():
        validate_statistics(st, name=str(ds))
        out[str(ds)] = json.loads(json.dumps(st, default=lambda o: np.asarray(o).tolist()))
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as f:
        json.dump(out, f, indent=2)


def load_statistics(path, dataset_name: str | None = None, action_dim=None, proprio_dim=None):
    """Read a ``dataset_statistics.json``.

    Returns the whole ``{dataset_name: stats}`` dict, or one dataset's stats when ``dataset_name`` is given.
    Every returned entry is validated (optionally against expected action/proprio dimensions).
    """
    with open(path) as f:
        data = json.load(f)
    if not isinstance(data, dict) or not data:
        raise ValueError(
            f"{path}: expected a non-empty {{dataset_name: statistics}} object; found {type(data).__name__}."
        )
    if dataset_name is not None:
        if dataset_name not in data:
            raise ValueError(f"{path}: no dataset {dataset_name!r}; found {sorted(data)}."
                             + did_you_mean(dataset_name, data))
        validate_statistics(data[dataset_name], f"{path}[{dataset_name!r}]", action_dim, proprio_dim)
        return data[dataset_name]
    for ds, st in data.items():
        validate_statistics(st, f"{path}[{ds!r}]", action_dim, proprio_dim)
    return data
