"""Tables, figures and videos: everything the stages and experiment scripts draw or lay out for people.

This is the only module of ``brainvla_jax`` and ``experiments`` that imports matplotlib (:func:`pyplot`, on the
Agg backend). It reads stores and scored results; it trains nothing and scores nothing.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

import numpy as np

from brainvla_jax import outputs
from brainvla_jax.data.episodes import EpisodeStore
from brainvla_jax import datasets

#: Paper labels of the datasets.
LABEL = {k: s.label for k, s in datasets.DATASETS.items()}  # "h1" -> "D1", "m2" -> "D2"


# --------------------------------------------------------------------------------------------------------------
# Tables

def fmt(x, nd: int = 2) -> str:
    return "nan" if x is None or not np.isfinite(x) else f"{x:.{nd}f}"


def fmt_pm(m, s, nd: int = 2) -> str:
    return f"{fmt(m, nd)}±{fmt(s, nd)}"


def write_markdown_csv(out: Path, name: str, title: str, md_header: Sequence[str], md_rows: Sequence[Sequence],
                       csv_header: Sequence[str], csv_rows: Sequence[Sequence], notes: str = "") -> tuple[Path, Path]:
    """A Markdown table (human layout) and a CSV (one number per column) with the same rows."""
    import csv

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    lines = [f"# {title}", "", "| " + " | ".join(md_header) + " |", "|" + "---|" * len(md_header)]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in md_rows]
    if notes:
        lines += ["", notes]
    md = out / f"{name}.md"
    md.write_text("\n".join(lines) + "\n")
    cs = out / f"{name}.csv"
    with open(cs, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(csv_header)
        w.writerows(csv_rows)
    return md, cs


ROW_KEYS = ("r2_mean", "r2_std", "sr_mean", "sr_std", "sr_pooled", "n_scored", "n_sessions")


def write_method_table(rows: list[dict], out: Path, name: str, title: str, datasets: Sequence[str],
                       extra_cols: Sequence[str] = (), notes: str = "", first_col: str = "Method") -> tuple[Path, Path]:
    """The paper's layout: one row per method, R² and SR (mean ± std over test sessions) per dataset.

    rows: dicts with ``method``, ``dataset`` (h1/m2) and :data:`ROW_KEYS` (``EvalResult.row()``), plus any
    ``extra_cols`` (shown before the numbers, e.g. the modality check marks). The CSV is long-format: one line
    per (method, dataset).
    """
    methods = list(dict.fromkeys(r["method"] for r in rows))
    by = {(r["method"], r["dataset"]): r for r in rows}
    md_header = [first_col, *extra_cols]
    for ds in datasets:
        md_header += [f"{LABEL[ds]} R²", f"{LABEL[ds]} SR"]
    md_rows = []
    for m in methods:
        first = next(r for r in rows if r["method"] == m)
        line = [m, *[first.get(c, "") for c in extra_cols]]
        for ds in datasets:
            r = by.get((m, ds))
            line += ["–", "–"] if r is None else [fmt_pm(r["r2_mean"], r["r2_std"]), fmt_pm(r["sr_mean"], r["sr_std"])]
        md_rows.append(line)
    csv_header = ["method", "dataset", *extra_cols, *ROW_KEYS]
    csv_rows = [[r["method"], LABEL.get(r["dataset"], r["dataset"]), *[r.get(c, "") for c in extra_cols],
                 *[r[k] for k in ROW_KEYS]] for r in rows]
    return write_markdown_csv(out, name, title, md_header, md_rows, csv_header, csv_rows, notes)


# --------------------------------------------------------------------------------------------------------------
# Plots

def pyplot():
    """matplotlib's pyplot on the Agg backend (files only, no display); the one place it is imported."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def grouped_bars(ax, groups: Sequence[str], series: Sequence[str], values: np.ndarray, errors: np.ndarray | None = None,
                 ylabel: str = "", title: str = "", ylim=None):
    """Bars of ``values`` [len(series), len(groups)] grouped by ``groups`` (x axis), one colour per series."""
    values = np.asarray(values, np.float64)
    n = max(1, len(series))
    w = 0.8 / n
    x = np.arange(len(groups))
    for i, s in enumerate(series):
        err = None if errors is None else np.nan_to_num(np.asarray(errors, np.float64)[i])
        ax.bar(x - 0.4 + w * (i + 0.5), np.nan_to_num(values[i]), width=w, yerr=err, capsize=2, label=s)
    ax.set_xticks(x, list(groups), fontsize=8)
    ax.axhline(0, color="k", lw=0.5)
    if ylabel:
        ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title, fontsize=9)
    if ylim is not None:
        ax.set_ylim(*ylim)
    if len(series) > 1:
        ax.legend(fontsize=7)


def method_figure(rows: list[dict], datasets: Sequence[str], path: Path, title: str = ""):
    """R² and SR (mean ± std over sessions) bars: one panel per metric, datasets on the x axis, methods as bars."""
    plt = pyplot()
    methods = list(dict.fromkeys(r["method"] for r in rows))
    by = {(r["method"], r["dataset"]): r for r in rows}
    fig, axs = plt.subplots(1, 2, figsize=(4 + 1.2 * len(methods) * len(datasets), 3.2))
    for ax, key, lab in ((axs[0], "r2", "R²"), (axs[1], "sr", "SR")):
        get = lambda m, ds, k: by[(m, ds)][k] if (m, ds) in by else np.nan
        vals = np.array([[get(m, ds, f"{key}_mean") for ds in datasets] for m in methods])
        errs = np.array([[get(m, ds, f"{key}_std") for ds in datasets] for m in methods])
        grouped_bars(ax, [LABEL[d] for d in datasets], methods, vals, errs, ylabel=lab,
                     ylim=(0, 1.05) if key == "sr" else None)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


# --------------------------------------------------------------------------------------------------------------
# Rollout reports, videos and frames

def plot_report(store: EpisodeStore, scored: dict, results: dict, out: Path):
    """Per-dimension R² bars (per variant), per-task SR (D1), and a GT-vs-predicted trajectory plot."""
    plt = pyplot()

    spec = datasets.get_dataset(store.dataset)
    names = spec.dim_labels
    fig, ax = plt.subplots(figsize=(7, 3))
    w = 0.8 / max(1, len(scored))
    for i, (v, r) in enumerate(scored.items()):
        ax.bar(np.arange(len(names)) + i * w, r.per_dim_r2, width=w, label=v)
    ax.set_xticks(np.arange(len(names)) + 0.4 - w / 2, names)
    ax.set_ylabel("R²")
    ax.axhline(0, color="k", lw=0.5)
    ax.legend(fontsize=7)
    ax.set_title("per-dimension R² (test sessions)")
    fig.tight_layout()
    outputs.save_figure(fig, out / "per_dimension_r2.png", dpi=120)
    plt.close(fig)
    if spec.tasks:  # per-task SR (D1)
        fig, ax = plt.subplots(figsize=(7, 3))
        tasks = spec.tasks
        for i, (v, r) in enumerate(scored.items()):
            ax.bar(np.arange(len(tasks)) + i * w, [r.per_task_sr.get(t, {}).get("pooled", np.nan) for t in tasks],
                   width=w, label=v)
        ax.set_xticks(np.arange(len(tasks)) + 0.4 - w / 2, tasks)
        ax.set_ylabel("SR")
        ax.set_ylim(0, 1)
        ax.legend(fontsize=7)
        ax.set_title("per-task success rate")
        fig.tight_layout()
        outputs.save_figure(fig, out / "task_level_sr.png", dpi=120)
        plt.close(fig)
    episodes, o = results.get("full", next(iter(results.values())))
    e = episodes[0]
    n = int(e["length"])
    gt = np.concatenate([e["pose"][:1], e["pose"][:1] + np.cumsum(e["action"], 0)])[1:]
    pr = e["pose"][:1] + np.cumsum(np.nan_to_num(o["action"][0, :n]), 0)
    fig, axs = plt.subplots(1, len(names), figsize=(2.2 * len(names), 2.2))
    for d, a in enumerate(np.atleast_1d(axs)):
        a.plot(gt[:, d], "k", lw=1, label="GT")
        a.plot(pr[:, d], "C1", lw=1, label="rollout")
        a.set_title(names[d], fontsize=8)
    np.atleast_1d(axs)[0].legend(fontsize=6)
    fig.tight_layout()
    outputs.save_figure(fig, out / "trajectory_example.png", dpi=110)
    plt.close(fig)


def save_videos(store: EpisodeStore, result, out: Path, n: int = 2, stride: int = 8, env=None):
    """GIF + frame strip of the first ``n`` rolled-out episodes, re-simulated from the predicted actions
    (the env is deterministic, so this reproduces the rollout's states exactly) and rendered."""
    from brainvla_jax.envs.sim import FrameRenderer, gt_replay

    env = env or datasets.store_env(store)
    frames = FrameRenderer(env, crop=True)
    episodes, o = result
    paths = []
    for i in range(min(n, len(episodes))):
        e = episodes[i]
        L = int(e["length"])
        acts = np.nan_to_num(o["action"][i, :L]).astype(np.float32)
        rep = gt_replay(env.params.env, env.make_init(e), acts)
        idx = np.arange(0, L, stride)
        imgs = np.asarray(frames(rep["qpos"][idx], rep["mocap_pos"][idx]))
        gif = out / f"rollout_{e['session']}_trial{int(e['trial'])}.gif"
        outputs.write_image(gif, list(imgs), "video", duration=0.16)
        strip = np.concatenate(list(imgs[:: max(1, len(imgs) // 8)][:8]), axis=1)
        outputs.write_image(gif.with_suffix(".png"), strip)
        paths += [gif, gif.with_suffix(".png")]
    return paths


def render_episode(store_path, session, episode, out, camera="front"):
    """`brainvla render`: GT replay of one episode as a GIF/MP4 plus a frame strip PNG."""
    from brainvla_jax.envs.sim import FrameRenderer

    store = EpisodeStore(store_path)
    eps = store.episode_ids(session=session) if session else np.arange(len(store))
    if len(eps) == 0:
        raise ValueError(f"no episodes for session {session!r}; sessions in the store: {', '.join(store.sessions)}")
    if not 0 <= episode < len(eps):
        raise ValueError(f"episode {episode} out of range: session has {len(eps)} episodes")
    e = store.episode(int(eps[episode]))
    env = datasets.store_env(store, render_size=256, obs_size=224, camera=camera)
    imgs = np.asarray(FrameRenderer(env, crop=True)(e["qpos"][::2], e["mocap_pos"][::2]))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.suffix == ".mp4":
        try:
            outputs.write_image(out, list(imgs), "video", fps=25)
        except ValueError:
            raise
        except Exception as exc:
            raise ValueError(f"could not write {out} ({exc}); install imageio-ffmpeg or use a .gif path") from exc
    else:
        outputs.write_image(out, list(imgs), "video", duration=0.08)
    strip = np.concatenate(list(imgs[:: max(1, len(imgs) // 8)][:8]), axis=1)
    png = out.with_suffix(".png")
    outputs.write_image(png, strip)
    store.close()
    return [out, png]


def export_frames(store_path, out_dir, max_frames=64):
    """`brainvla build --export-frames`: PNG frames per episode (for inspection or RLDS-style export).

    Each frame is written atomically (outputs.write_image) under one lock on ``out_dir``, so a second export
    into the same folder fails at once and a kill or full disk never leaves a half-written PNG."""
    from brainvla_jax.envs.sim import FrameRenderer

    out_dir = Path(out_dir)
    store = EpisodeStore(store_path)
    n = 0
    with outputs.exclusive(out_dir, "frame export"):
        fr = FrameRenderer(datasets.store_env(store), crop=True)
        for k in range(len(store)):
            e = store.episode(k)
            idx = np.linspace(0, int(e["length"]) - 1, min(max_frames, int(e["length"]))).astype(int)
            imgs = np.asarray(fr(e["qpos"][idx], e["mocap_pos"][idx]))
            d = out_dir / e["session"] / f"episode_{k:05d}"
            for j, im in zip(idx, imgs):
                outputs.write_image(d / f"bin_{j:05d}.png", im, "frame", lock=False)
                n += 1
    store.close()
    return n


def plot_table1(rows: list[dict], path: Path):
    plt = pyplot()

    dsets = sorted({r["dataset"] for r in rows})
    fig, axs = plt.subplots(1, 2 * len(dsets), figsize=(4.5 * len(dsets) * 2, 3))
    axs = np.atleast_1d(axs)
    for i, ds in enumerate(dsets):
        rr = [r for r in rows if r["dataset"] == ds]
        for j, (key, lab) in enumerate((("r2", "R²"), ("sr", "SR"))):
            ax = axs[2 * i + j]
            ax.bar(range(len(rr)), [r[f"{key}_mean"] for r in rr], yerr=[r[f"{key}_std"] for r in rr], capsize=3)
            ax.set_xticks(range(len(rr)), [r["method"].replace(" ", "\n") for r in rr], fontsize=7)
            ax.set_title(f"{ds} {lab}")
            ax.axhline(0, color="k", lw=0.5)
    fig.tight_layout()
    outputs.save_figure(fig, path, dpi=120)
    plt.close(fig)


def similarity_heatmaps(mats: Sequence[np.ndarray], titles: Sequence[str], path: Path, suptitle: str = ""):
    """Square ``[N, N]`` similarity matrices side by side as heatmaps on one colour scale [-1, 1] (the
    neural–language similarity figure); NaN entries (instructions with no held-out sample) are left blank."""
    plt = pyplot()

    fig, axs = plt.subplots(1, len(mats), figsize=(4.2 * len(mats) + 0.8, 4))
    axs = np.atleast_1d(axs)
    im = None
    for ax, m, t in zip(axs, mats, titles):
        im = ax.imshow(np.ma.masked_invalid(np.asarray(m, float)), cmap="RdBu_r", vmin=-1, vmax=1)
        ax.set_title(t, fontsize=9)
        ax.set_xlabel("instruction")
        ax.set_ylabel("instruction")
    fig.colorbar(im, ax=list(axs), shrink=0.8, label="cosine similarity")
    if suptitle:
        fig.suptitle(suptitle, fontsize=9)
    outputs.save_figure(fig, path, dpi=120)
    plt.close(fig)
def _read_log(path: Path) -> dict[str, np.ndarray]:
    """Numeric columns of a training CSV log ({column: float array}, empty cells NaN; 'time' dropped)."""
    import csv

    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    cols: dict[str, np.ndarray] = {}
    for k in (rows[0].keys() if rows else ()):
        if k in ("time", "seconds", "samples_per_s", "lr"):
            continue
        vals = []
        for r in rows:
            try:
                vals.append(float(r[k]) if r[k] not in ("", None) else np.nan)
            except ValueError:
                break  # a text column
        else:
            cols[k] = np.asarray(vals)
    return cols


def loss_curves(run_dirs, path: Path, title: str = "") -> Path | None:
    """Train / validation curves of the runs in ``run_dirs`` (a folder or {label: folder}) from their CSV logs.

    Every ``log.csv`` found in a folder or below it (stage B, stage C, POYO, the binned baselines, ...) is one
    panel: its ``loss`` (train) and ``val_*`` columns against ``step``, plus the columns of an ``eval.csv``
    beside it (stage B's evaluations). Writes ``path`` and returns it; None (nothing written) without logs.
    """
    if isinstance(run_dirs, (str, Path)):
        run_dirs = {"": Path(run_dirs)}
    logs = []
    for lab, d in run_dirs.items():
        d = Path(d)
        if d.is_dir():
            for p in sorted(d.rglob("log.csv")):
                rel = p.parent.relative_to(d).as_posix()
                logs.append(("/".join(x for x in (lab, "" if rel == "." else rel) if x) or p.parent.name, p))
    panels = []
    for name, p in logs:
        cols = _read_log(p)
        curves = {k: v for k, v in cols.items() if k != "step" and (k == "loss" or k.startswith("val_"))}
        ev = p.parent / "eval.csv"
        if ev.is_file():
            ecols = _read_log(ev)
            curves.update({f"eval {k}": (ecols["step"], v) for k, v in ecols.items() if k != "step"})
        if "step" in cols and curves:
            panels.append((name, cols["step"], curves))
    if not panels:
        return None
    plt = pyplot()
    n = len(panels)
    ncol = min(3, n)
    fig, axs = plt.subplots(-(-n // ncol), ncol, figsize=(4.2 * ncol, 2.8 * -(-n // ncol)), squeeze=False)
    for ax, (name, step, curves) in zip(axs.flat, panels):
        for k, v in curves.items():
            x, y = v if isinstance(v, tuple) else (step, v)
            ok = np.isfinite(y)
            if ok.any():
                ax.plot(x[ok], y[ok], marker="." if ok.sum() < 30 else None, label=k, lw=1)
        _step_axis(ax, name, 8)
    for ax in list(axs.flat)[n:]:
        ax.axis("off")
    return _save_panels(plt, fig, path, title)


def _step_axis(ax, name: str, size: int) -> None:
    """Title, "step" x label, small ticks and the legend of one curve panel."""
    ax.set_title(name, fontsize=size)
    ax.set_xlabel("step", fontsize=7)
    ax.tick_params(labelsize=7)
    ax.legend(fontsize=6)


def _save_panels(plt, fig, path: Path, title: str) -> Path:
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    outputs.save_figure(fig, path, dpi=110)
    plt.close(fig)
    return Path(path)


def training_curves(arms: dict, path: Path, columns: Sequence[str] = ("loss", "action_loss", "align_loss", "val_loss"),
                    title: str = "", marks: dict | None = None) -> Path:
    """Training curves of several arms on one set of panels (one panel per log column, one line per arm).

    arms: {label: [(log.csv path, step offset), ...]}: an arm trained in phases is its phases' logs, each
    shifted by the steps before it (staged vs joint stage C). marks: {label: step} drawn as a dashed vertical
    line in that arm's colour (where a phase ends). Missing columns / NaN cells are skipped."""
    plt = pyplot()
    fig, axs = plt.subplots(1, len(columns), figsize=(3.6 * len(columns), 2.9), squeeze=False)
    for i, (lab, parts) in enumerate(arms.items()):
        colour = f"C{i}"
        for ax, col in zip(axs[0], columns):
            xs, ys = [], []
            for p, off in parts:
                cols = _read_log(Path(p)) if Path(p).is_file() else {}
                if "step" in cols and col in cols:
                    xs.append(cols["step"] + off)
                    ys.append(cols[col])
            if xs:
                x, y = np.concatenate(xs), np.concatenate(ys)
                ok = np.isfinite(y)
                ax.plot(x[ok], y[ok], color=colour, marker="." if ok.sum() < 30 else None, lw=1, label=lab)
            if marks and lab in marks:
                ax.axvline(marks[lab], color=colour, ls="--", lw=0.8)
    for ax, col in zip(axs[0], columns):
        _step_axis(ax, col, 9)
    return _save_panels(plt, fig, path, title)


# --------------------------------------------------------------------------------------------------------------
# Sweeps (brainvla_jax.sweep): a metric against a numeric axis, one line per value of the other axes, the spread
# over test sessions and seeds shaded (mean ± std)

#: Axes never used as the x axis or to split lines (the spread is taken over them).
SWEEP_SPREAD = ("seed", "session")


def _sweep_numeric(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def plot_sweep(rows: Sequence[dict], axes: Sequence[str], out: str | Path, metrics=("r2", "sr"),
               x: str | None = None) -> list[Path]:
    """``<metric>_vs_<x>.png`` for each metric with a finite value: mean over the rows of each (line, x) with
    the std across test sessions and seeds shaded. ``x``: default the first numeric axis with ≥ 2 values
    other than ``seed`` (``fraction`` first); lines: the remaining axes' value combinations. Returns the paths
    (none when no axis is numeric with two values)."""
    plt = pyplot()

    out = Path(out)
    cand = ["fraction"] + [a for a in axes if a != "fraction"]
    if x is None:
        for a in cand:
            vals = {r.get(a) for r in rows}
            if a in axes and a not in SWEEP_SPREAD and len(vals) >= 2 and all(_sweep_numeric(v) for v in vals):
                x = a
                break
    if x is None:
        return []
    line_axes = [a for a in axes if a not in (x,) + SWEEP_SPREAD]
    paths = []
    for m in metrics:
        if not any(_sweep_numeric(r.get(m)) and math.isfinite(r[m]) for r in rows):
            continue
        fig, ax = plt.subplots(figsize=(5, 3.2))
        lines = sorted({tuple(r.get(a) for a in line_axes) for r in rows}, key=repr)
        for i, lk in enumerate(lines):
            sel = [r for r in rows if tuple(r.get(a) for a in line_axes) == lk]
            xs = sorted({r[x] for r in sel})
            vals = [np.array([r[m] for r in sel if r[x] == xv and _sweep_numeric(r.get(m))], float) for xv in xs]
            mu = np.array([np.nanmean(v) if v.size else np.nan for v in vals])
            sd = np.array([np.nanstd(v) if v.size else np.nan for v in vals])
            label = ", ".join(f"{a}={v}" for a, v in zip(line_axes, lk)) or m
            ax.plot(xs, mu, "o-", color=f"C{i}", label=label, lw=1.2, ms=3)
            ax.fill_between(xs, mu - sd, mu + sd, color=f"C{i}", alpha=0.2, lw=0)
        ax.set_xlabel(x)
        ax.set_ylabel(m.upper() if m == "sr" else "R²" if m == "r2" else m)
        if x == "fraction":
            ax.set_xscale("log")
        ax.legend(fontsize=7)
        ax.set_title(f"{m} vs {x} (mean ± std over test sessions and seeds)", fontsize=8)
        fig.tight_layout()
        paths.append(outputs.save_figure(fig, out / f"{m}_vs_{x}.png", dpi=120))
        plt.close(fig)
    return paths
