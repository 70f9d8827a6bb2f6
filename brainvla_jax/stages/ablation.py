"""The component ablation (the paper's "Component ablation" table): BrainVLA with one component removed,
each variant's models cached in ``OUT/<ds>/ablation/<variant>/`` beside :mod:`brainvla_jax.stages.cache`'s.

Variants (:data:`COMPONENTS`):

- ``full``: BrainVLA (``cache.ensure_rollouts``: the LoRA policy + the stage C encoder, objective "both");
- ``no_adaptation`` (w/o VLA adaptation): the un-adapted base policy — stage B without LoRA
  (``cache.ensure_policy(lora=False)``, task heads only) — and a stage C encoder trained against it;
- ``no_language`` (w/o language): stage C on the action loss only (objective "action": λ_align = 0) against the
  LoRA policy;
- ``no_vision`` (w/o vision): white images in training and in rollouts — the preset with
  ``PipelineConfig.frames = "white"``: a LoRA stage B policy trained on white frames, a stage C encoder
  (objective "both") trained against it on white frames, causal rollouts whose every observation is white
  (all three through ``envs.sim.observe_qpos`` of ``datasets.store_env(store, cfg)``); its own folder, and
  ``frames`` is in the stage B / stage C run fingerprints, so nothing trained on rendered frames is reused;
- ``no_vla`` (w/o VLA): the lightweight MLP decoder (:mod:`brainvla_jax.sweep.mlp`) on the same spike tokens,
  trained and scored through the sweep (D1 SR from the open-loop replay of its decoded velocities).
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from brainvla_jax.stages import build, cache, encoder, policy, rollout

#: the paper's "Component ablation" rows, in its table order
COMPONENTS = ("full", "no_adaptation", "no_language", "no_vision", "no_vla")
LABELS = {"full": "BrainVLA", "no_adaptation": "w/o VLA adaptation", "no_language": "w/o language",
          "no_vision": "w/o vision", "no_vla": "w/o VLA"}


def _variant_dir(ctx: cache.Context, ds: str, variant: str) -> Path:
    return ctx.dir(ds) / "ablation" / variant


def variant_cfg(ctx: cache.Context, ds: str, variant: str):
    """The PipelineConfig a variant trains and rolls out with: the preset's, with white frames for
    ``no_vision``."""
    cfg = ctx.cfg(ds)
    return dataclasses.replace(cfg, frames="white") if variant == "no_vision" else cfg


def ensure_white_policy(ctx: cache.Context, ds: str) -> Path:
    """The ``no_vision`` stage B policy (LoRA, trained on white frames) in ``OUT/<ds>/ablation/no_vision/policy``
    (``cache.ensure_policy``'s rules: stamped, reused, an interrupted run resumed)."""
    cfg = variant_cfg(ctx, ds, "no_vision")
    d = _variant_dir(ctx, ds, "no_vision") / "policy"
    _need_base(ctx, cfg, d)
    want = dict(preset=cfg.name, lora=True, steps=ctx.steps_b, base=str(ctx.base) if ctx.base else None,
                frames=cfg.frames)
    if cache.cached(ctx, ds, d, d / "final", want, "no_vision stage B policy"):
        return d
    store = cache.ensure_store(ctx, ds)
    t0 = time.time()
    steps = ctx.steps_b or cfg.stage_b_steps
    policy.train_policy(cfg, store, d, base=ctx.base, steps=steps, lora=True, resume=any(d.glob("checkpoint-*")),
                        progress=ctx.progress)
    if not (d / "final").exists():
        raise RuntimeError(f"stage B wrote no final checkpoint into {d}")
    cache.write_stamp(d, dict(want, steps=steps, done=True, seconds=round(time.time() - t0, 1)))
    cache.log(ctx, f"{ds}: no_vision stage B (white frames, {steps} steps) in {time.time() - t0:.1f} s")
    return d


def _need_base(ctx: cache.Context, cfg, d: Path):
    """Paper presets train the white-frame stage B from a local OpenVLA-7B (--base) unless it is cached."""
    if cfg.vla == "paper" and ctx.base is None and not (d / "final").exists():
        raise ValueError(f"{cfg.name}: the w/o vision row trains its own stage B (on white frames) and needs --base "
                         "(a local OpenVLA-7B HF directory); a --policy given is trained on rendered frames.")


def preflight(ctx: cache.Context, variants) -> None:
    """Fail before anything trains when a requested variant's stage B cannot be trained (paper presets)."""
    cache.preflight(ctx, policies=(True, False) if "no_adaptation" in variants else (True,))
    if "no_vision" in variants:
        for ds in ctx.datasets:
            _need_base(ctx, variant_cfg(ctx, ds, "no_vision"), _variant_dir(ctx, ds, "no_vision") / "policy")


def ensure_variant_encoder(ctx: cache.Context, ds: str, variant: str) -> tuple[Path, Path]:
    """(policy_dir, encoder_dir) of a BrainVLA variant (``full``, ``no_adaptation``, ``no_language``,
    ``no_vision``)."""
    if variant == "full":
        pol = cache.ensure_policy(ctx, ds, lora=True)
        return pol, cache.ensure_encoder(ctx, ds, pol)
    if variant not in ("no_adaptation", "no_language", "no_vision"):
        raise ValueError(f"ensure_variant_encoder: variant {variant!r} has no stage C encoder; expected full, "
                         "no_adaptation, no_language or no_vision.")
    if variant == "no_vision":
        pol = ensure_white_policy(ctx, ds)
    else:
        pol = cache.ensure_policy(ctx, ds, lora=variant != "no_adaptation")
    objective = "action" if variant == "no_language" else "both"
    d = _variant_dir(ctx, ds, variant) / "encoder"
    cfg = variant_cfg(ctx, ds, variant)
    want = dict(preset=cfg.name, steps=ctx.steps_c, policy=str(Path(pol).resolve()), objective=objective,
                **({"frames": cfg.frames} if variant == "no_vision" else {}))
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
    if variant not in COMPONENTS:
        raise ValueError(f"unknown ablation variant {variant!r}. Available: {', '.join(COMPONENTS)}.")
    label = LABELS[variant]
    if variant == "no_vla":
        return _mlp_result(ctx, ds)
    pol, enc = ensure_variant_encoder(ctx, ds, variant)
    if variant == "full":
        d = cache.ensure_rollouts(ctx, ds, ["full"])["full"]
        return dict(_row(d, ds, label), policy_dir=str(pol), encoder_dir=str(enc))
    return scored_rollout(ctx, ds, variant_cfg(ctx, ds, variant), pol, enc, label,
                          _variant_dir(ctx, ds, variant) / "rollout.json")


def scored_rollout(ctx: cache.Context, ds: str, cfg, pol: Path, enc: Path, label: str, f: Path) -> dict:
    """The table row (:func:`_row`) of causal rollouts of (policy ``pol``, encoder ``enc``) on the test
    episodes, with ``cfg``'s env (its frames), cached in ``f`` keyed by the models and the settings."""
    from brainvla_jax import datasets, evaluate
    from brainvla_jax.data.episodes import EpisodeStore

    store_path = cache.ensure_store(ctx, ds)
    key = dict(preset=cfg.name, max_test_episodes=cfg.max_test_episodes, store_mtime=cache.mtime(store_path),
               encoder_mtime=cache.mtime(Path(enc) / "encoder.json"), policy=str(Path(pol).resolve()),
               frames=cfg.frames)
    if f.exists():
        d = json.loads(f.read_text())
        if d.get("key") == key:
            return d
    t0 = time.time()
    store = EpisodeStore(store_path)
    try:
        pol_m, encode, params = rollout.load_models(cfg, store, pol, enc)
        eps = build.limit_episodes(store, store.episode_ids("test"), cfg.max_test_episodes)
        raw = rollout.causal_rollout(store, eps, pol_m, encode, params, ["full"], cfg.rollout_batch, ctx.progress,
                                     env=datasets.store_env(store, cfg), spike_norm_s=cfg.spike_norm_s)
        res = rollout.score_rollouts(store.dataset, raw, label)["full"].to_json()
    finally:
        store.close()
    out = dict(_row(res, ds, label), policy_dir=str(pol), encoder_dir=str(enc), frames=cfg.frames, key=key)
    evaluate.save_json(out, f)
    cache.log(ctx, f"{ds}: {label} rollouts in {time.time() - t0:.1f} s")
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


# --------------------------------------------------------------------------------------------------------------
# Staged vs joint stage C (experiments/staged_vs_joint.py)

def stage_c_budget(enc_dir: Path) -> int:
    """The step budget a stage C run was given (its ``run.json`` budget; else its stamp's or its steps)."""
    enc_dir = Path(enc_dir)
    for f, get in ((enc_dir / "run.json", lambda d: d["budget"]["steps"]), (enc_dir / cache.STAMP, lambda d: d["steps"]),
                   (enc_dir / "encoder.json", lambda d: d["steps"])):
        try:
            return int(get(json.loads(f.read_text())))
        except (OSError, ValueError, KeyError, TypeError):
            continue
    raise ValueError(f"{enc_dir}: no stage C step budget found (run.json, {cache.STAMP} or encoder.json).")


def ensure_staged_encoder(ctx: cache.Context, ds: str, pol: Path, total: int, align_steps: int) -> dict:
    """Staged stage C against policy ``pol``: ``align_steps`` steps of the alignment objective alone
    (``OUT/<ds>/staged_vs_joint/align``), then ``total - align_steps`` steps of the joint objective ("both")
    warm-started from that encoder (``stage_c(init_from=...)``, ``OUT/<ds>/staged_vs_joint/joint``), so its
    budget equals a joint run of ``total`` steps. Returns {"align": dir, "joint": dir}; each phase is stamped
    and reused, an interrupted phase resumed."""
    if not 1 <= align_steps < total:
        raise ValueError(f"staged stage C: align steps must be in [1, {total - 1}] for a budget of {total} steps, "
                         f"got {align_steps}; pass a larger --steps-c or another --align-fraction.")
    cfg = ctx.cfg(ds)
    root = ctx.dir(ds) / "staged_vs_joint"
    phases = (("align", "align", align_steps, None), ("joint", "both", total - align_steps, root / "align"))
    out = {}
    for name, objective, steps, init in phases:
        d = root / name
        want = dict(preset=cfg.name, steps=steps, policy=str(Path(pol).resolve()), objective=objective,
                    total=total, init_from=None if init is None else str(init.resolve()))
        if not cache.cached(ctx, ds, d, d / "encoder.json", want, f"staged stage C ({name} phase)"):
            t0 = time.time()
            encoder.stage_c(cfg, cache.ensure_store(ctx, ds), d, pol, objective=objective, steps=steps,
                            resume=(d / "ckpt").exists(), progress=ctx.progress, init_from=init)
            cache.write_stamp(d, dict(want, done=True, seconds=round(time.time() - t0, 1)))
            cache.log(ctx, f"{ds}: staged stage C, {name} phase ({objective}, {steps} steps) in {time.time() - t0:.1f} s")
        out[name] = d
    return out
