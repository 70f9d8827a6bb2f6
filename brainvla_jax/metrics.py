"""Decoding R² and task success (specs/envs.md "Success criteria"; the paper's appendix "Task-success
evaluation criteria").

R² is sklearn's ``r2_score(..., multioutput="variance_weighted")`` over the evaluated bins, in original
velocity units. Summaries: per test session (mean ± population std over sessions, as the paper's tables),
and FALCON's per-recording-day pooling (the runs of a day concatenated, then mean ± ``np.std`` over days).

Success: D1 per task segment (:func:`d1_segment_success`), D2 per trial (:func:`d2_trial_success`); SR is
pooled over all scored segments / trials (:func:`pooled_success_rate`). :func:`session_success` reports the
pooled SR and, as the paper's tables do for "SR mean ± std over test sessions", the per-session pooled SRs
with their mean and population std.
"""

from __future__ import annotations

import dataclasses
import math
import re
from typing import Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from brainvla_jax.data.instructions import TASKS

# --------------------------------------------------------------------------------------------- R²


def r2_variance_weighted(y_true, y_pred, mask=None) -> float:
    """Variance-weighted R² over the rows where ``mask`` is True (all rows if None).

    Equal to ``sklearn.metrics.r2_score(y_true[mask], y_pred[mask], multioutput="variance_weighted")``
    (force_finite=True): a constant target column has zero weight; if every column is constant, the plain
    mean of the per-column scores (1 where predicted exactly, else 0); fewer than 2 rows → nan.

    Args:
      y_true, y_pred: [n, D] (or [n]).
      mask: bool [n].

    (ours) Non-finite predictions give nan (a diverged decoder is reported, not crashed on); non-finite
    ground truth inside the mask is a ValueError.
    """
    yt = np.asarray(y_true, dtype=np.float64)
    yp = np.asarray(y_pred, dtype=np.float64)
    if yt.ndim == 1:
        yt = yt[:, None]
    if yp.ndim == 1:
        yp = yp[:, None]
    if yt.shape != yp.shape or yt.ndim != 2:
        raise ValueError(f"y_true and y_pred must both be [n, D]; got {np.shape(y_true)} and {np.shape(y_pred)}.")
    if mask is not None:
        m = np.asarray(mask, dtype=bool).reshape(-1)
        if m.shape[0] != yt.shape[0]:
            raise ValueError(f"mask must be bool [n={yt.shape[0]}]; got shape {np.shape(mask)}.")
        yt, yp = yt[m], yp[m]
    if not np.all(np.isfinite(yt)):
        raise ValueError("y_true holds non-finite values inside the mask: mask those bins out.")
    if yt.shape[0] < 2:
        return float("nan")
    if not np.all(np.isfinite(yp)):
        return float("nan")
    num = ((yt - yp) ** 2).sum(0)
    den = ((yt - yt.mean(0)) ** 2).sum(0)
    scores = np.ones(yt.shape[1])
    valid = (num != 0) & (den != 0)
    scores[valid] = 1 - num[valid] / den[valid]
    scores[(num != 0) & (den == 0)] = 0.0
    if np.any(den != 0):
        return float(np.average(scores, weights=den))
    return float(scores.mean())


def _natural_key(s: str):
    """Sort key comparing digit runs as numbers (so 'S6' < 'S10' and dates sort chronologically)."""
    return [(0, int(t), "") if t.isdigit() else (1, 0, t) for t in re.findall(r"\d+|\D+", str(s))]


def falcon_day(session_id: str) -> str:
    """The recording day of a FALCON session id (or file name).

    >>> falcon_day("19250108T111022"), falcon_day("2020-10-27-Run2")
    ('19250108', '2020-10-27')
    """
    s = str(session_id)
    m = re.search(r"(\d{8})T\d{6}", s)
    if m:
        return m.group(1)
    m = re.search(r"(\d{4}-\d{2}-\d{2})", s)
    if m:
        return m.group(1)
    raise ValueError(
        f"cannot derive a recording day from session id {session_id!r}: expected an H1 id like "
        "'19250108T111022' or an M2 id like '2020-10-27-Run2'; pass day_of=callable for other ids."
    )


def _grouped_r2(y_true_list, y_pred_list, keys, masks, sort: bool) -> dict:
    n = len(y_true_list)
    if len(y_pred_list) != n or len(keys) != n or (masks is not None and len(masks) != n):
        raise ValueError(
            f"y_true_list, y_pred_list, ids (and masks) must have equal lengths; got {n}, {len(y_pred_list)}, "
            f"{len(keys)}{'' if masks is None else f', {len(masks)}'}."
        )
    groups: dict = {}
    for i, k in enumerate(keys):
        yt = np.asarray(y_true_list[i], dtype=np.float64)
        m = np.ones(yt.shape[0], bool) if masks is None else np.asarray(masks[i], bool)
        g = groups.setdefault(k, ([], [], []))
        g[0].append(yt)
        g[1].append(np.asarray(y_pred_list[i], dtype=np.float64))
        g[2].append(m)
    order = sorted(groups, key=_natural_key) if sort else list(groups)
    per = {
        k: r2_variance_weighted(np.concatenate(groups[k][0]), np.concatenate(groups[k][1]),
                                np.concatenate(groups[k][2]))
        for k in order
    }
    vals = np.array(list(per.values()), dtype=np.float64)
    return {"mean": float(vals.mean()) if vals.size else float("nan"),
            "std": float(vals.std()) if vals.size else float("nan"), "per": per}


def session_r2(y_true_list, y_pred_list, session_ids, masks=None) -> dict:
    """R² per session and its mean ± population std (``np.std``) over sessions.

    Args:
      y_true_list, y_pred_list: per recording [T_i, D].
      session_ids: one id per recording (recordings with the same id are concatenated).
      masks: optional bool [T_i] per recording (e.g. ``eval_mask``).

    Returns: ``{"per_session": {id: r2}, "mean": float, "std": float}`` (input order of first appearance).
    """
    r = _grouped_r2(y_true_list, y_pred_list, list(session_ids), masks, sort=False)
    return {"per_session": r["per"], "mean": r["mean"], "std": r["std"]}


def falcon_r2(y_true_list, y_pred_list, session_ids, masks=None, day_of: Callable[[str], str] | None = None) -> dict:
    """FALCON's metric: one R² per recording day (a day's runs concatenated), then mean and ``np.std``.

    Days come from ``day_of(session_id)`` (default :func:`falcon_day`) and are sorted chronologically
    (digit runs compared as numbers); note the official code sorts ids as text.

    Returns: ``{"per_day": {day: r2}, "mean": float, "std": float}``.
    """
    day_of = falcon_day if day_of is None else day_of
    r = _grouped_r2(y_true_list, y_pred_list, [day_of(s) for s in session_ids], masks, sort=True)
    return {"per_day": r["per"], "mean": r["mean"], "std": r["std"]}


# --------------------------------------------------------------------------------------------- D2

D2_SUCCESS_RADIUS = 0.15


def d2_trial_success(pred_vel, x0, goal, radius: float = D2_SUCCESS_RADIUS) -> bool | None:
    """D2 endpoint success of one trial.

    ``x̂_0 = clip(x0, 0, 1)``, ``x̂_{t+1} = clip(x̂_t + v̂_t, 0, 1)`` for t = 0..N−2 (the last predicted
    displacement is not integrated); success iff ``‖x̂_{N−1} − goal‖₂ < radius``.

    Args:
      pred_vel: [N, 2] predicted per-bin displacements of the trial's N bins.
      x0: [2] recorded initial position. goal: [2] the trial's target.

    Returns: bool, or None (skipped) when the trial has no pose (non-finite x0/goal) or N = 0 (ours).
    (ours) Any non-finite prediction among the N bins is a failure, even in the last, unintegrated one.
    """
    v = np.asarray(pred_vel, dtype=np.float64)
    x0 = np.asarray(x0, dtype=np.float64).reshape(-1)
    g = np.asarray(goal, dtype=np.float64).reshape(-1)
    if v.ndim != 2 or v.shape[1] != 2 or x0.shape != (2,) or g.shape != (2,):
        raise ValueError(f"expected pred_vel [N, 2], x0 [2], goal [2]; got {v.shape}, {x0.shape}, {g.shape}.")
    if v.shape[0] == 0 or not (np.all(np.isfinite(x0)) and np.all(np.isfinite(g))):
        return None
    if not np.all(np.isfinite(v)):
        return False
    x = np.clip(x0, 0.0, 1.0)
    for t in range(v.shape[0] - 1):
        x = np.clip(x + v[t], 0.0, 1.0)
    return bool(np.linalg.norm(x - g) < radius)


def d2_trial_success_jax(pred_vel, x0, goal, length=None, radius: float = D2_SUCCESS_RADIUS):
    """Batched, jittable :func:`d2_trial_success`.

    Args:
      pred_vel: [..., N, 2] predictions, padded along N.
      x0, goal: [..., 2].
      length: int [...] valid bins per trial (default N); bins ≥ length are ignored.

    Returns: bool [...]; False where length == 0, where a valid prediction is non-finite, or where x0/goal
    is non-finite (the host version returns None for the skipped cases; filter them before pooling).
    """
    v = jnp.asarray(pred_vel, jnp.float32)
    N = v.shape[-2]
    length = jnp.full(v.shape[:-2], N, jnp.int32) if length is None else jnp.asarray(length, jnp.int32)
    t = jnp.arange(N)
    valid = t < length[..., None]  # [..., N]
    finite = jnp.all(jnp.where(valid[..., None], jnp.isfinite(v), True), axis=(-2, -1))
    upd = (t < length[..., None] - 1)[..., None]  # integrate t = 0..length-2
    v_t = jnp.moveaxis(jnp.where(upd, jnp.nan_to_num(v), 0.0), -2, 0)
    u_t = jnp.moveaxis(jnp.broadcast_to(upd, v.shape), -2, 0)

    def body(x, vu):
        vt, ut = vu
        return jnp.where(ut, jnp.clip(x + vt, 0.0, 1.0), x), None

    x0 = jnp.asarray(x0, jnp.float32)
    xT, _ = jax.lax.scan(body, jnp.clip(x0, 0.0, 1.0), (v_t, u_t))
    dist = jnp.linalg.norm(xT - jnp.asarray(goal, jnp.float32), axis=-1)
    ok = jnp.all(jnp.isfinite(x0), -1) & jnp.all(jnp.isfinite(jnp.asarray(goal)), -1)
    return (dist < radius) & finite & (length > 0) & ok


# --------------------------------------------------------------------------------------------- D1


@dataclasses.dataclass(frozen=True)
class D1Thresholds:
    """The evaluator's default thresholds (the paper's table "D1 success criteria")."""

    reach_item: float = 0.055
    orient_item: float = 0.075
    grasp_item: float = 0.065
    carry_target: float = 0.070
    orient2_target: float = 0.070
    release_target: float = 0.075
    roll: float = 0.35
    closed: float = 0.60
    open: float = 0.35
    shape_error: float = 0.18
    shape_min_change: float = 0.05


def wrap_pi(x):
    """Wrap angles to [−π, π)."""
    return (np.asarray(x, dtype=np.float64) + np.pi) % (2 * np.pi) - np.pi


def _finite(m: Mapping, key: str) -> np.ndarray | None:
    """The finite values of series ``key`` (None if missing or none finite)."""
    if key not in m or m[key] is None:
        return None
    x = np.asarray(m[key], dtype=np.float64).reshape(-1)
    x = x[np.isfinite(x)]
    return x if x.size else None


def _last(m, key):
    x = _finite(m, key)
    return None if x is None else float(x[-1])


def _closure(instruction: str, m) -> float | None:
    if "scoop" in instruction:
        return _last(m, "scoop")
    if "pinch" in instruction:
        return _last(m, "pinch")
    p, s = _last(m, "pinch"), _last(m, "scoop")
    return None if p is None or s is None else max(p, s)


def shape_coordinate(instruction: str, m) -> str | None:
    """The Shape coordinate: pinch, scoop or thumb named by the instruction, in that priority; if none is
    named, the one with the largest |GT change| (last − first finite GT value; ties in that priority)."""
    for name in ("pinch", "scoop", "thumb"):
        if name in instruction:
            return name
    best, best_change = None, -1.0
    for name in ("pinch", "scoop", "thumb"):
        g = _finite(m, f"{name}_gt")
        if g is not None and abs(g[-1] - g[0]) > best_change:
            best, best_change = name, abs(g[-1] - g[0])
    return best


def d1_segment_success(task: str | None, instruction: str | None, m: Mapping[str, Sequence[float]],
                       thresholds: D1Thresholds = D1Thresholds()) -> bool | None:
    """Success of one D1 task segment (the paper's table "D1 success criteria"): every condition of
    :func:`d1_segment_checks` holds.

    Args:
      task: one of :data:`TASKS`; anything else (None, an unmapped tag) → None (excluded from scoring).
      instruction: the segment's instruction (selects the closure and Shape coordinates; None = "").
      m: per-step series over the segment, each [n]: predicted ``d_item``, ``d_target``, ``roll``, ``pinch``,
        ``scoop``, ``thumb`` and ground truth ``roll_gt``, ``pinch_gt``, ``scoop_gt``, ``thumb_gt``. Only the
        series the task needs must be present.

    Rules: the final value (T) of a series is its last finite value, minima are over finite values; a
    required series that is missing or has no finite value makes the segment a failure. e_roll =
    |wrap_[−π,π)(r_T − r_T^GT)|. Closure c_T: scoop if the instruction contains "scoop", else pinch if it
    contains "pinch", else max(pinch_T, scoop_T). Shape: Δq = q_T − q_0 and Δq^GT = q_T^GT − q_0 with
    q_0 the **first finite GT value** of the coordinate (ours: the paper writes one q_0 for both; using the
    recorded start makes both changes relative to the same, true initial configuration); success iff
    |q_T − q_T^GT| ≤ 0.18 and (|Δq^GT| < 0.05 or sign Δq = sign Δq^GT).
    """
    checks = d1_segment_checks(task, instruction, m, thresholds)
    return None if checks is None else all(checks.values())


def d1_segment_measures(task: str | None, instruction: str | None, m: Mapping[str, Sequence[float]]
                        ) -> dict | None:
    """(ours) The quantities ``task``'s success criterion compares with its thresholds, for reports of *why* a
    segment failed: ``d_item_min`` (Reach, Grasp), ``d_item_T`` (Orient), ``d_target_T`` (Carry, Orient2,
    Release), ``e_roll`` (Orient, Orient2), ``c_T`` (Grasp, Carry, Release); Shape: ``shape_coordinate``,
    ``shape_error`` = |q_T − q_T^GT|, ``shape_change`` = Δq and ``shape_change_gt`` = Δq^GT. A value that
    cannot be measured (its series missing or never finite) is None. None for an unscored task."""
    if task not in TASKS:
        return None
    ins = (instruction or "").lower()
    out: dict = {}
    if task in ("Reach", "Grasp"):
        d = _finite(m, "d_item")
        out["d_item_min"] = None if d is None else float(d.min())
    if task == "Orient":
        out["d_item_T"] = _last(m, "d_item")
    if task in ("Carry", "Orient2", "Release"):
        out["d_target_T"] = _last(m, "d_target")
    if task in ("Orient", "Orient2"):
        r, r_gt = _last(m, "roll"), _last(m, "roll_gt")
        out["e_roll"] = None if r is None or r_gt is None else abs(float(wrap_pi(r - r_gt)))
    if task in ("Grasp", "Carry", "Release"):
        out["c_T"] = _closure(ins, m)
    if task == "Shape":
        name = shape_coordinate(ins, m)
        q = None if name is None else _finite(m, name)
        g = None if name is None else _finite(m, f"{name}_gt")
        ok = q is not None and g is not None
        out["shape_coordinate"] = name
        out["shape_error"] = float(abs(q[-1] - g[-1])) if ok else None
        out["shape_change"] = float(q[-1] - g[0]) if ok else None
        out["shape_change_gt"] = float(g[-1] - g[0]) if ok else None
    return out


def d1_segment_checks(task: str | None, instruction: str | None, m: Mapping[str, Sequence[float]],
                      thresholds: D1Thresholds = D1Thresholds(), measures: Mapping | None = None
                      ) -> dict[str, bool] | None:
    """The named conditions of ``task``'s row of the paper's table "D1 success criteria", each True when it
    holds; a condition whose measurement is unavailable fails. Reach ``near`` (min d_item ≤ 0.055); Orient
    ``near`` (d_item_T ≤ 0.075), ``roll`` (e_roll ≤ 0.35); Shape ``error`` (|q_T − q_T^GT| ≤ 0.18),
    ``direction`` (|Δq^GT| < 0.05 or the signs agree); Grasp ``near`` (min d_item ≤ 0.065), ``closed``
    (c_T ≥ 0.60); Carry ``on_target`` (d_target_T ≤ 0.070), ``closed``; Orient2 ``on_target`` (≤ 0.070),
    ``roll``; Release ``on_target`` (≤ 0.075), ``open`` (c_T ≤ 0.35). None for an unscored task.
    :func:`d1_segment_success` is their conjunction; the values compared are :func:`d1_segment_measures`'
    (``measures``: those values when the caller has them already, so they are not measured twice)."""
    v = d1_segment_measures(task, instruction, m) if measures is None else measures
    if v is None:
        return None
    th = thresholds

    def le(x, t):
        return x is not None and bool(x <= t)

    def ge(x, t):
        return x is not None and bool(x >= t)

    if task == "Reach":
        return {"near": le(v["d_item_min"], th.reach_item)}
    if task == "Grasp":
        return {"near": le(v["d_item_min"], th.grasp_item), "closed": ge(v["c_T"], th.closed)}
    if task == "Orient":
        return {"near": le(v["d_item_T"], th.orient_item), "roll": le(v["e_roll"], th.roll)}
    if task == "Orient2":
        return {"on_target": le(v["d_target_T"], th.orient2_target), "roll": le(v["e_roll"], th.roll)}
    if task == "Carry":
        return {"on_target": le(v["d_target_T"], th.carry_target), "closed": ge(v["c_T"], th.closed)}
    if task == "Release":
        return {"on_target": le(v["d_target_T"], th.release_target), "open": le(v["c_T"], th.open)}
    dq, dq_gt = v["shape_change"], v["shape_change_gt"]  # Shape
    agree = dq is not None and bool(abs(dq_gt) < th.shape_min_change or np.sign(dq) == np.sign(dq_gt))
    return {"error": le(v["shape_error"], th.shape_error), "direction": agree}


# --------------------------------------------------------------------------------------------- SR


def pooled_success_rate(results: Sequence[bool | None]) -> tuple[float, int]:
    """(SR, n_scored): the fraction of successes among the scored results (None = excluded).

    SR is nan when nothing was scored.
    """
    scored = [bool(r) for r in results if r is not None]
    return (float(np.mean(scored)) if scored else float("nan")), len(scored)


def session_success(results: Sequence[bool | None], session_ids: Sequence[str]) -> dict:
    """SR pooled over everything, and per session with its mean ± population std over sessions.

    The paper defines SR as pooled over all scored segments/trials (``pooled``); its tables report
    "mean ± std over test sessions", which we read as the per-session pooled SRs (``mean``, ``std``).
    (ours) Sessions with nothing scored get SR nan and are left out of mean/std.

    Returns: ``{"pooled", "n_scored", "per_session": {id: sr}, "n_per_session": {id: n}, "mean", "std"}``.
    """
    if len(results) != len(session_ids):
        raise ValueError(f"results and session_ids must have equal lengths; got {len(results)} and {len(session_ids)}.")
    by: dict = {}
    for r, s in zip(results, session_ids):
        by.setdefault(s, []).append(r)
    per, n_per = {}, {}
    for s, rs in by.items():
        per[s], n_per[s] = pooled_success_rate(rs)
    vals = np.array([v for v in per.values() if not math.isnan(v)])
    pooled, n = pooled_success_rate(results)
    return {
        "pooled": pooled,
        "n_scored": n,
        "per_session": per,
        "n_per_session": n_per,
        "mean": float(vals.mean()) if vals.size else float("nan"),
        "std": float(vals.std()) if vals.size else float("nan"),
    }
