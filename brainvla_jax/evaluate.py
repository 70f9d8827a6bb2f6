"""Scoring rollouts and replays with the paper's metrics (R², task success), per episode, session and split.

Input: the episodes that were rolled out (dicts from ``EpisodeStore.episode``) and the rollout outputs
(``action`` [E, Q*8, A] predicted per-bin actions, ``bad`` [E, Q*8] non-finite flags, ``meas`` per-bin simulated
measurements). Output: an :class:`EvalResult` with per-episode success per segment/trial, per-dimension
errors, per-session R² and SR, the pooled SR, and the paper's mean ± std over test sessions.

- R²: variance-weighted, in original velocity units, over bins with eval_mask True; per session (all of its
  episodes concatenated), then mean ± std over sessions (the paper's tables) and FALCON's per-day pooling.
- D1 success: per task segment with :func:`brainvla_jax.metrics.d1_segment_success`, predicted series from the
  simulated rollout measurements, GT series from the stored ground-truth replay.
- D2 success: per trial with :func:`brainvla_jax.metrics.d2_trial_success` on the predicted velocities.
- A segment/trial containing a non-finite predicted action fails (the batch keeps running).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from brainvla_jax import datasets, metrics, outputs
from brainvla_jax.data import instructions as instr

D1_MEAS = datasets.H1.meas_names  # the simulated measurements D1 success reads
D1_GT = ("roll", "pinch", "scoop", "thumb")


@dataclass
class EvalResult:
    method: str
    dataset: str
    per_episode: list[dict] = field(default_factory=list)
    per_session: dict[str, dict] = field(default_factory=dict)
    r2_mean: float = float("nan")
    r2_std: float = float("nan")
    sr_mean: float = float("nan")
    sr_std: float = float("nan")
    sr_pooled: float = float("nan")
    n_scored: int = 0
    falcon: dict = field(default_factory=dict)
    per_dim_r2: list[float] = field(default_factory=list)
    per_task_sr: dict[str, dict] = field(default_factory=dict)
    n_bad_actions: int = 0

    def row(self) -> dict:
        return dict(method=self.method, dataset=self.dataset, r2_mean=self.r2_mean, r2_std=self.r2_std,
                    sr_mean=self.sr_mean, sr_std=self.sr_std, sr_pooled=self.sr_pooled, n_scored=self.n_scored,
                    n_sessions=len(self.per_session), n_bad_actions=self.n_bad_actions)

    def to_json(self) -> dict:
        d = self.row()
        d.update(per_session=self.per_session, falcon=self.falcon, per_dim_r2=self.per_dim_r2,
                 per_task_sr=self.per_task_sr, per_episode=self.per_episode)
        return d


def _r2_per_dim(y, p):
    out = []
    for d in range(y.shape[1]):
        out.append(float(metrics.r2_variance_weighted(y[:, d:d + 1], p[:, d:d + 1])))
    return out


def score(dataset: str, episodes: list[dict], pred_action: np.ndarray, meas: dict | None = None,
          bad: np.ndarray | None = None, method: str = "model") -> EvalResult:
    """Score predicted per-bin actions (and, for D1, simulated measurements) against the episodes' GT.

    pred_action: [E, >=n, A]; meas: {name: [E, >=n]} (D1 needs d_item, d_target, roll, pinch, scoop, thumb);
    bad: [E, >=n] bool non-finite flags (computed from pred_action when None).
    """
    spec = datasets.get_dataset(dataset)
    dataset = spec.key
    pred_action = np.asarray(pred_action, np.float64)
    if bad is None:
        bad = ~np.all(np.isfinite(pred_action), axis=-1)
    bad = np.asarray(bad, bool)
    if spec.scored_by_segment and meas is None:
        raise ValueError(f"score({dataset}): {spec.label} success needs the simulated measurements (meas=...) "
                         "of the rollout/replay")
    strings = instr.instructions(dataset)
    res = EvalResult(method=method, dataset=dataset, n_bad_actions=int(bad.sum()))
    by_session: dict[str, dict] = {}
    task_hits: dict[str, list] = {}
    for i, e in enumerate(episodes):
        n = int(e["length"])
        y = np.asarray(e["action"], np.float64)
        p = pred_action[i, :n]
        ev = np.asarray(e["eval_mask"], bool)
        s = by_session.setdefault(e["session"], dict(y=[], p=[], outcomes=[]))
        finite = np.all(np.isfinite(p), axis=-1)
        keep = ev & finite
        s["y"].append(y[keep]); s["p"].append(p[keep])
        # non-finite bins: counted as failures for success; excluded from R² (ours; reported as n_bad_actions)
        ep = dict(session=e["session"], trial=int(e["trial"]), length=n, n_bad=int(bad[i, :n].sum()))
        if spec.scored_by_segment:
            outs = _score_segments(spec, strings, e, meas, i, bad, task_hits)
            ep["segments"] = outs
            s["outcomes"].extend(o["success"] for o in outs)
        else:
            x0 = np.asarray(e["init_pose"], np.float64)
            goal = np.asarray(e["goal"], np.float64)
            ok = metrics.d2_trial_success(p, x0, goal)  # None: trial without pose data (skipped)
            if ok is not None:
                ok = bool(ok) and not bad[i, :n].any()
            ep["success"] = ok
            s["outcomes"].append(ok)
        res.per_episode.append(ep)
    _summarise(res, by_session, task_hits)
    return res


def _score_segments(spec, strings, e: dict, meas: dict, i: int, bad: np.ndarray, task_hits: dict) -> list[dict]:
    """D1 outcomes of episode ``i``'s task segments (a segment with a non-finite action fails); scored outcomes
    are added to ``task_hits`` {task: [(session, ok, checks)]}. Each scored segment also records ``checks``
    (:func:`brainvla_jax.metrics.d1_segment_checks`' named conditions, plus ``finite``: no non-finite action)
    and ``measures`` (the values they compared)."""
    outs = []
    for sg in e["segments"]:
        a, b = sg["start"], sg["stop"]
        task = sg["task"]
        text = strings[sg["instruction_id"]] if sg["instruction_id"] >= 0 else ""
        m = {k: np.asarray(meas[k][i, a:b], np.float64) for k in spec.meas_names}
        for k in D1_GT:
            m[f"{k}_gt"] = np.asarray(e[f"meas_{k}"][a:b], np.float64)
        out = dict(task=task, start=a, stop=b, success=None)  # None: not a scored task
        measures = metrics.d1_segment_measures(task, text, m)
        if measures is not None:
            # (ours) why: the criterion's named conditions and the values they compared (rollout_full.json)
            checks = metrics.d1_segment_checks(task, text, m, measures=measures)
            checks["finite"] = not bad[i, a:b].any()
            ok = all(checks.values())
            out.update(success=ok, checks=checks, measures=measures)
            task_hits.setdefault(task, []).append((e["session"], ok, checks))
        outs.append(out)
    return outs


def _summarise(res: EvalResult, by_session: dict, task_hits: dict) -> None:
    """Fill ``res``'s per-session, pooled, FALCON, per-dimension and per-task numbers from the episodes'
    kept bins and outcomes."""
    ys, ps, sids = [], [], []
    for sid, s in sorted(by_session.items()):
        y = np.concatenate(s["y"]); p = np.concatenate(s["p"])
        ys.append(y); ps.append(p); sids.append(sid)
        sr, n_sc = metrics.pooled_success_rate(s["outcomes"])
        res.per_session[sid] = dict(r2=float(metrics.r2_variance_weighted(y, p)) if len(y) > 1 else float("nan"),
                                    sr=float(sr), n_scored=int(n_sc), n_bins=int(len(y)))
    r2s = np.array([v["r2"] for v in res.per_session.values()])
    srs = np.array([v["sr"] for v in res.per_session.values()])
    res.r2_mean, res.r2_std = float(np.nanmean(r2s)), float(np.nanstd(r2s))
    res.sr_mean, res.sr_std = float(np.nanmean(srs)), float(np.nanstd(srs))
    all_out = [o for s in by_session.values() for o in s["outcomes"]]
    res.sr_pooled, res.n_scored = (float(v) for v in metrics.pooled_success_rate(all_out))
    res.n_scored = int(res.n_scored)
    try:
        res.falcon = _jsonable(metrics.falcon_r2(ys, ps, sids))
    except Exception as exc:  # reported, never fatal for the main table
        res.falcon = {"error": str(exc)}
    yc, pc = np.concatenate(ys), np.concatenate(ps)
    res.per_dim_r2 = _r2_per_dim(yc, pc)
    for task, hits in task_hits.items():
        per_s = {}
        for sid, ok, _ in hits:
            per_s.setdefault(sid, []).append(ok)
        rates = np.array([np.mean(v) for v in per_s.values()])
        failed = {c: sum(not ch[c] for _, _, ch in hits) for c in hits[0][2]}
        res.per_task_sr[task] = dict(pooled=float(np.mean([ok for _, ok, _ in hits])), mean=float(rates.mean()),
                                     std=float(rates.std()), n=len(hits), failed=failed)


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    return x


def fmt_pm(m: float, s: float) -> str:
    return f"{m:.2f}±{s:.2f}"


def write_table(rows: list[dict], out_dir: Path, name: str, title: str = "") -> tuple[Path, Path]:
    """Write rows as Markdown and CSV (R² and SR as mean±std over test sessions, plus pooled SR)."""
    out_dir = Path(out_dir)  # created by outputs (a clean error if it cannot be)
    cols = ["method", "dataset", "R2", "SR", "SR_pooled", "n_scored", "n_sessions"]
    lines = [f"# {title}" if title else "", "", "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    csv = [",".join(["method", "dataset", "r2_mean", "r2_std", "sr_mean", "sr_std", "sr_pooled", "n_scored",
                     "n_sessions"])]
    for r in rows:
        lines.append(f"| {r['method']} | {r['dataset']} | {fmt_pm(r['r2_mean'], r['r2_std'])} | "
                     f"{fmt_pm(r['sr_mean'], r['sr_std'])} | {r['sr_pooled']:.2f} | {r['n_scored']} | {r['n_sessions']} |")
        csv.append(",".join(str(r[k]) for k in ["method", "dataset", "r2_mean", "r2_std", "sr_mean", "sr_std",
                                                "sr_pooled", "n_scored", "n_sessions"]))
    md = out_dir / f"{name}.md"
    cs = out_dir / f"{name}.csv"
    outputs.write_text(md, "\n".join(lines).lstrip() + "\n", "report table")
    outputs.write_text(cs, "\n".join(csv) + "\n", "report table")
    return md, cs


def write_task_table(results: dict, out_dir: Path, name: str = "rollout_tasks") -> Path | None:
    """(ours) D1: per method and task, the scored segments, their SR and how many failed each condition of the
    task's success criterion (``EvalResult.per_task_sr[task]["failed"]``; a segment can fail several) as
    Markdown — where a rollout's SR is lost. None (nothing written) when no result has per-task conditions."""
    rows = [(r.method, t, v) for r in results.values() for t, v in r.per_task_sr.items() if "failed" in v]
    if not rows:
        return None
    lines = ["# Failed conditions of the D1 success criteria, per task", "",
             "A segment fails when any condition of its task fails (the paper's table \"D1 success criteria\"; "
             "`finite`: no non-finite action); it can fail several. Per segment: `checks` and `measures` in "
             "rollout_*.json.", "", "| method | task | n | SR | failed conditions |", "|---|---|---|---|---|"]
    for method, task, v in rows:
        why = ", ".join(f"{c} {k}" for c, k in v["failed"].items() if k) or "none"
        lines.append(f"| {method} | {task} | {v['n']} | {v['pooled']:.2f} | {why} |")
    path = Path(out_dir) / f"{name}.md"
    outputs.write_text(path, "\n".join(lines) + "\n", "report table")
    return path


def save_json(obj, path: Path):
    """Write ``obj`` as JSON through :mod:`brainvla_jax.outputs` (atomic, locked; a clean error on a full
    disk). Serialised before anything is written, so an unserialisable object leaves the old file."""
    text = json.dumps(_jsonable(obj), indent=1)
    outputs.write_text(path, text, "report")
