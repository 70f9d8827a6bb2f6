"""The component ablation (the paper's "Component ablation" table): BrainVLA with one component removed,
each variant's models cached in ``OUT/<ds>/ablation/<variant>/`` beside :mod:`brainvla_jax.stages.cache`'s.

Variants (:data:`COMPONENTS`):

- ``full``: BrainVLA (``cache.ensure_rollouts``: the LoRA policy + the stage C encoder, objective "both");
- ``no_adaptation`` (w/o VLA adaptation): the un-adapted base policy — stage B without LoRA
  (``cache.ensure_policy(lora=False)``, task heads only) — and a stage C encoder trained against it;
- ``no_language`` (w/o language): stage C on the action loss only (objective "action": λ_align = 0) against the
  LoRA policy;
- ``no_vla`` (w/o VLA): the lightweight MLP decoder (:mod:`brainvla_jax.sweep.mlp`) on the same spike tokens,
  trained and scored through the sweep (D1 SR from the open-loop replay of its decoded velocities).

"w/o vision" (white images in stage C training and in rollouts) needs a white-frame option in stage C's
``FrameRenderer`` and in the rollout env, which do not exist yet; it is not offered here.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from brainvla_jax.stages import build, cache, encoder, rollout

COMPONENTS = ("full", "no_adaptation", "no_language", "no_vla")
LABELS = {"full": "BrainVLA", "no_adaptation": "w/o VLA adaptation", "no_language": "w/o language",
          "no_vla": "w/o VLA"}


def _variant_dir(ctx: cache.Context, ds: str, variant: str) -> Path:
    return ctx.dir(ds) / "ablation" / variant


def ensure_variant_encoder(ctx: cache.Context, ds: str, variant: str) -> tuple[Path, Path]:
    """(policy_dir, encoder_dir) of a BrainVLA variant (``full``, ``no_adaptation``, ``no_language``)."""
    if variant == "full":
        pol = cache.ensure_policy(ctx, ds, lora=True)
        return pol, cache.ensure_encoder(ctx, ds, pol)
    if variant not in ("no_adaptation", "no_language"):
        raise ValueError(f"ensure_variant_encoder: variant {variant!r} has no stage C encoder; expected full, "
                         "no_adaptation or no_language.")
    pol = cache.ensure_policy(ctx, ds, lora=variant != "no_adaptation")
    objective = "action" if variant == "no_language" else "both"
    d = _variant_dir(ctx, ds, variant) / "encoder"
    cfg = ctx.cfg(ds)
    want = dict(preset=cfg.name, steps=ctx.steps_c, policy=str(Path(pol).resolve()), objective=objective)
    if cache.cached(ctx, ds, d, d / "encoder.json", want, f"{variant} stage C encoder"):
        return pol, d
    store = cache.ensure_store(ctx, ds)
    t0 = time.time()
    steps = ctx.steps_c or cfg.stage_c_steps
    encoder.stage_c(cfg, store, d, pol, objective=objective, steps=steps, resume=(d / "ckpt").exists(),
                    progress=ctx.progress)
    cache.write_stamp(d, dict(want, steps=steps, done=True, seconds=round(time.time() - t0, 1)))
    cache.log(ctx, f"{ds}: {variant} stage C ({objective}, {steps} steps) in {time.time() - t0:.1f} s")
    return pol, d


def _summary(per_session: dict, dataset: str, method: str, n_episodes: int) -> dict:
    """A table row (``report.ROW_KEYS``) from the sweep's {session: {"r2", "sr"}}: mean ± std over sessions
    (``sr_pooled`` NaN: the sweep keeps per-session rates only)."""
    r2 = np.array([v["r2"] for v in per_session.values()], float)
    sr = np.array([v["sr"] for v in per_session.values()], float)
    return dict(method=method, dataset=dataset, r2_mean=float(np.nanmean(r2)), r2_std=float(np.nanstd(r2)),
                sr_mean=float(np.nanmean(sr)), sr_std=float(np.nanstd(sr)), sr_pooled=float("nan"), n_scored=int(n_episodes),
                n_sessions=len(per_session), per_session={s: dict(r2=float(v["r2"]), sr=float(v["sr"]))
                                                          for s, v in per_session.items()})


def _row(res: dict, dataset: str, method: str) -> dict:
    """A table row from an EvalResult JSON dict: its own ``report.ROW_KEYS`` and per-session R²/SR."""
    from brainvla_jax.report import ROW_KEYS

    return dict(method=method, dataset=dataset, **{k: res[k] for k in ROW_KEYS},
                per_session={s: dict(r2=float(v["r2"]), sr=float(v["sr"])) for s, v in res["per_session"].items()})


def variant_result(ctx: cache.Context, ds: str, variant: str) -> dict:
    """One scored ablation row: method label, dataset, ``report.ROW_KEYS``, per-session R²/SR, and
    ``policy_dir``/``encoder_dir`` (or ``sweep_dir`` for ``no_vla``). Cached in the variant's folder."""
    from brainvla_jax import evaluate
    from brainvla_jax.data.episodes import EpisodeStore

    if variant not in COMPONENTS:
        raise ValueError(f"unknown ablation variant {variant!r}. Available: {', '.join(COMPONENTS)}.")
    label = LABELS[variant]
    if variant == "no_vla":
        return _mlp_result(ctx, ds)
    pol, enc = ensure_variant_encoder(ctx, ds, variant)
    if variant == "full":
        d = cache.ensure_rollouts(ctx, ds, ["full"])["full"]
        return dict(_row(d, ds, label), policy_dir=str(pol), encoder_dir=str(enc))
    cfg = ctx.cfg(ds)
    store_path = cache.ensure_store(ctx, ds)
    f = _variant_dir(ctx, ds, variant) / "rollout.json"
    key = dict(preset=cfg.name, max_test_episodes=cfg.max_test_episodes, store_mtime=cache.mtime(store_path),
               encoder_mtime=cache.mtime(Path(enc) / "encoder.json"), policy=str(Path(pol).resolve()))
    if f.exists():
        d = json.loads(f.read_text())
        if d.get("key") == key:
            return d
    t0 = time.time()
    store = EpisodeStore(store_path)
    try:
        pol_m, encode, params = rollout.load_models(cfg, store, pol, enc)
        eps = build.limit_episodes(store, store.episode_ids("test"), cfg.max_test_episodes)
        from brainvla_jax import datasets

        raw = rollout.causal_rollout(store, eps, pol_m, encode, params, ["full"], cfg.rollout_batch, ctx.progress,
                                     env=datasets.store_env(store, cfg))
        res = rollout.score_rollouts(store.dataset, raw, label)["full"].to_json()
    finally:
        store.close()
    out = dict(_row(res, ds, label), policy_dir=str(pol), encoder_dir=str(enc), key=key)
    evaluate.save_json(out, f)
    cache.log(ctx, f"{ds}: {variant} rollouts in {time.time() - t0:.1f} s")
    return json.loads(f.read_text())


def _mlp_result(ctx: cache.Context, ds: str) -> dict:
    from brainvla_jax.data.episodes import EpisodeStore
    from brainvla_jax.sweep import Sweep, run_sweep
    from brainvla_jax.sweep.trainers import test_episodes

    cfg = ctx.cfg(ds)
    store = cache.ensure_store(ctx, ds)
    d = _variant_dir(ctx, ds, "no_vla")
    sw = Sweep(store=str(store), dataset=ds, preset=cfg.name, axes={"variant": ["mlp"]},
               fixed={"max_test_episodes": cfg.max_test_episodes}, name="no_vla", sr=True)
    rows = run_sweep(sw, d, quiet=not ctx.progress, plot=False)
    per = {r["session"]: r for r in rows}
    st = EpisodeStore(store)
    try:
        n = len(test_episodes(st, sw.cells({})[0].config))
    finally:
        st.close()
    return dict(_summary(per, ds, LABELS["no_vla"], n), sweep_dir=str(d))
