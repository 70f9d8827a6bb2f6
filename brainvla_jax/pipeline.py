"""`brainvla quickstart`: the embedded default end to end, composed of the stages of :mod:`brainvla_jax.stages`.

synth → build (:mod:`~brainvla_jax.stages.build`) → baselines (:mod:`~brainvla_jax.stages.baselines`) → stage B
(:mod:`~brainvla_jax.stages.policy`) → stage C (:mod:`~brainvla_jax.stages.encoder`) → causal rollouts on the
held-out sessions (:mod:`~brainvla_jax.stages.rollout`) → Table 1 (:mod:`brainvla_jax.report`). The CLI's
per-stage commands and the experiment scripts call the same stage functions.
"""

from __future__ import annotations

import time
import warnings
from pathlib import Path

from brainvla_jax import report
from brainvla_jax.stages import baselines as baselines_stage
from brainvla_jax.stages import build, encoder, policy, rollout
from brainvla_jax.stages.cache import FAMILIES


def quickstart(out, preset: str = "tiny", datasets=("h1", "m2"), progress: bool = True, seed: int = 0,
               baselines=("wiener", "lstm", "poyo")) -> list[dict]:
    """synth → build → train-policy (stage B) → train-encoder (stage C) → rollout on held-out → report,
    plus the Table 1 baselines (default Wiener filter, LSTM, POYO; ``baselines="all"`` adds CycleGAN+WF,
    NDT2-style, NoMAD-inspired, SPINT, NDT3-style) on the same test sessions.

    preset "tiny" runs the pipeline presets tiny-d1 / tiny-d2 on the simulator's tiny tree; "debug" is the
    seconds-scale version the tests run. Writes ``table1.md/.csv``, ``report.json`` and per-stage folders.
    """
    from brainvla_jax import evaluate
    from brainvla_jax.config import get_pipeline
    from brainvla_jax.data import synthetic

    if preset not in ("tiny", "debug"):
        raise ValueError(f"quickstart preset must be 'tiny' or 'debug', got {preset!r} (paper-scale runs use "
                         "the individual commands with --preset paper-d1/paper-d2 and real data)")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t_all = time.time()
    timings: dict[str, float] = {}

    def tick(name, t0):
        timings[name] = round(time.time() - t0, 1)
        if progress:
            print(f"[quickstart] {name}: {timings[name]:.1f} s", flush=True)

    t0 = time.time()
    data = out / "data"
    if not (data / "brainvla_synthetic.json").exists():
        synthetic.write_synthetic(data, preset=preset, datasets=tuple(datasets), seed=seed, progress=progress)
    tick("synth", t0)
    rows = []
    for ds in datasets:
        rows += _dataset_rows(get_pipeline(FAMILIES[preset][ds]), data, ds, out / ds, baselines, progress, tick)
    timings["total"] = round(time.time() - t_all, 1)
    for r in rows:
        r["dataset"] = report.LABEL.get(r["dataset"], r["dataset"])
    md, csv = evaluate.write_table(rows, out, "table1", title="Table 1 on the embedded default (synthetic FALCON, tiny VLA)")
    evaluate.save_json(dict(rows=rows, timings=timings, preset=preset), out / "report.json")
    report.plot_table1(rows, out / "table1.png")
    report.loss_curves({ds: out / ds for ds in datasets}, out / "loss_curves.png",
                       title="training curves (baselines, stage B, stage C)")
    print(md.read_text())
    print(f"[quickstart] total {timings['total']:.0f} s; outputs in {out}")
    return rows


def _dataset_rows(cfg, data: Path, ds: str, d: Path, baselines, progress: bool, tick) -> list[dict]:
    """One dataset of the quickstart: its store, baselines, stage B, stage C and causal rollouts (rows)."""
    t0 = time.time()
    store = d / "episodes.h5"
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*sessions not found.*")  # tiny trees hold a subset
        build.build_store(data, ds, store, progress=progress)
    tick(f"{ds} build", t0)
    t0 = time.time()
    rows = baselines_stage.run_baselines(cfg, store, d / "baselines", which=baselines, progress=progress)
    tick(f"{ds} baselines", t0)
    t0 = time.time()
    policy.train_policy(cfg, store, d / "policy", progress=progress)
    tick(f"{ds} stage B", t0)
    t0 = time.time()
    encoder.stage_c(cfg, store, d / "encoder", d / "policy", objective="both", progress=progress)
    tick(f"{ds} stage C", t0)
    t0 = time.time()
    rows += rollout.rollout_report(cfg, store, d / "policy", d / "encoder", d / "rollout", split="test",
                                   modality="full", videos=1, progress=progress)
    tick(f"{ds} causal rollout", t0)
    return rows
