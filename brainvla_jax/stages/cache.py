"""The stages with a cache: each trained or scored stage kept in one output folder and reused when asked again.

Layout (the quickstart's, so a ``brainvla quickstart`` folder can be reused)::

    OUT/data/                     synthetic FALCON tree (written when no FALCON root is given; debug/tiny only)
    OUT/<ds>/episodes.h5          episode store                         (ensure_store)
    OUT/<ds>/policy/              stage B, LoRA + task heads             (ensure_policy(lora=True))
    OUT/<ds>/policy_heads/        stage B, frozen backbone + task heads  (ensure_policy(lora=False))
    OUT/<ds>/encoder/             stage C                                (ensure_encoder)
    OUT/<ds>/baselines/           baseline results (WF, LSTM, POYO, ...) (ensure_baselines)
    OUT/<ds>/rollouts/<tag>/      scored causal rollouts per modality    (ensure_rollouts)

Each stage folder gets an ``experiments_stamp.json`` (preset, steps, ...). A stage is reused when its stamp
matches the request; a different preset is an error (never silently mixed), a different explicit step count too
(delete the folder or use another output folder); without an explicit step count the cached model is reused
whatever its step count (ours: that is what lets the experiment scripts share one model). An interrupted stage
B/C run resumes from its last checkpoint. ``Context.stores/policies/encoders`` point at existing artefacts
instead; those are used as given.

The runners call the stage functions of :mod:`brainvla_jax.stages` (the same ones the CLI calls).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
import warnings
from pathlib import Path
from typing import Sequence

import numpy as np

from brainvla_jax.stages import baselines as baselines_stage
from brainvla_jax import datasets
from brainvla_jax.stages import build, encoder, policy, rollout

#: --preset family -> {dataset: pipeline preset}.
FAMILIES: dict[str, dict[str, str]] = {
    "debug": {"h1": "debug", "m2": "debug-d2"},
    "tiny": {"h1": "tiny-d1", "m2": "tiny-d2"},
    "small": {"h1": "small-d1", "m2": "small-d2"},
    "paper": {"h1": "paper-d1", "m2": "paper-d2"},
}
STAMP = "experiments_stamp.json"


@dataclasses.dataclass
class Context:
    """Everything a script needs to find or produce its stages (see the module docstring)."""

    family: str
    out: Path
    datasets: tuple[str, ...]
    data: Path | None = None
    base: Path | None = None
    stores: dict = dataclasses.field(default_factory=dict)
    policies: dict = dataclasses.field(default_factory=dict)
    encoders: dict = dataclasses.field(default_factory=dict)
    steps_b: int | None = None
    steps_c: int | None = None
    max_test_episodes: int | None = None
    seed: int = 0
    progress: bool = True

    def cfg(self, ds: str):
        """The dataset's PipelineConfig (with --max-test-episodes applied)."""
        from brainvla_jax.config import get_pipeline

        cfg = get_pipeline(FAMILIES[self.family][ds])
        if self.max_test_episodes is not None:
            cfg = dataclasses.replace(cfg, max_test_episodes=self.max_test_episodes)
        return cfg

    def dir(self, ds: str) -> Path:
        return self.out / ds


def log(ctx: Context | None, msg: str):
    """One line per stage (printed with --quiet too; --quiet only silences progress bars)."""
    print(f"[experiments] {msg}", flush=True)


# --------------------------------------------------------------------------------------------------------------
# Stamps (cache validity)

def _read_stamp(d: Path) -> dict | None:
    p = Path(d) / STAMP
    return json.loads(p.read_text()) if p.exists() else None


def write_stamp(d: Path, stamp: dict):
    """Write the cache stamp (the settings a cached stage was produced with) of the stage folder ``d``."""
    Path(d).mkdir(parents=True, exist_ok=True)
    (Path(d) / STAMP).write_text(json.dumps(stamp, indent=1, default=str))


def _check_stamp(d: Path, have: dict, want: dict, what: str):
    """Raise if a cached stage was produced with different settings than requested (None in want = any)."""
    bad = {k: (have.get(k), v) for k, v in want.items() if v is not None and have.get(k) != v}
    if bad:
        diff = ", ".join(f"{k}: cached {a!r}, requested {b!r}" for k, (a, b) in bad.items())
        raise ValueError(f"the cached {what} in {d} was made with other settings ({diff}); delete {d} to retrain, "
                         "or use another --out.")


def mtime(p: Path) -> float:
    """Modification time of ``p`` (symlinks resolved), 0.0 when it does not exist: part of cache keys."""
    p = Path(p)
    return p.resolve().stat().st_mtime if p.exists() else 0.0


# --------------------------------------------------------------------------------------------------------------
# The cached stages

def ensure_data(ctx: Context, ds: str) -> Path:
    """The FALCON root: --data, or a synthetic tree in OUT/data (written once per dataset)."""
    if ctx.data is not None:
        return Path(ctx.data)
    if ctx.family == "paper":
        raise ValueError("--preset paper needs --data: the FALCON H1/M2 download (DANDI 000954 / 000953); "
                         "synthetic data is for --preset debug|tiny|small.")
    from brainvla_jax.data import splits, synthetic

    root = ctx.out / "data"
    stamp = _read_stamp(root) or {}
    if stamp:
        _check_stamp(root, stamp, {"synth": ctx.family, "seed": ctx.seed}, "synthetic data")
    if ds not in stamp.get("datasets", []) or not (root / splits.DANDISET[ds]).is_dir():
        t0 = time.time()
        synth = ctx.cfg(ds).synth  # the family's simulator preset (debug, tiny, small)
        synthetic.write_synthetic(root, preset=synth, datasets=(ds,), seed=ctx.seed, progress=ctx.progress)
        stamp = dict(synth=ctx.family, seed=ctx.seed, datasets=sorted(set(stamp.get("datasets", [])) | {ds}))
        write_stamp(root, stamp)
        log(ctx, f"{ds}: synthetic data ({ctx.family}) in {time.time() - t0:.1f} s")
    return root


def _source(ctx: Context) -> str:
    return "synthetic" if ctx.data is None else str(Path(ctx.data).resolve())


def ensure_store(ctx: Context, ds: str) -> Path:
    """The episode store: --store, else OUT/<ds>/episodes.h5 (built once)."""
    from brainvla_jax.data.episodes import EpisodeStore

    if ds in ctx.stores:
        p = ctx.stores[ds]
        if not p.is_file():
            raise ValueError(f"--store {p}: no such file; expected an episode store from `brainvla build`.")
        with EpisodeStore(p) as st:
            if st.dataset != ds:
                raise ValueError(f"--store {p} holds dataset {st.dataset!r}, expected {ds!r}.")
        return p
    p = ctx.dir(ds) / "episodes.h5"
    stamp = _read_stamp(ctx.dir(ds)) or {}
    if p.is_file() and stamp.get("store"):
        _check_stamp(ctx.dir(ds), stamp, {"family": ctx.family, "source": _source(ctx)}, "episode store")
        return p
    if p.is_file() and not stamp:  # made outside these scripts (e.g. `brainvla quickstart`): adopt it if whole
        try:
            EpisodeStore(p).close()
            log(ctx, f"{ds}: reusing the episode store {p} (no stamp: made outside the experiment scripts)")
            return p
        except Exception as exc:  # noqa: BLE001 - an interrupted build: rebuild it
            log(ctx, f"{ds}: {p} is unreadable ({exc}); rebuilding it")
            p.unlink()
    data = ensure_data(ctx, ds)
    t0 = time.time()
    ctx.dir(ds).mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*sessions not found.*")  # small trees hold a subset
        build.build_store(data, ds, p, progress=ctx.progress)
    write_stamp(ctx.dir(ds), dict(family=ctx.family, store=True, source=_source(ctx)))
    log(ctx, f"{ds}: episode store in {time.time() - t0:.1f} s")
    return p


def preflight(ctx: Context, policies: Sequence[bool] = (True,)):
    """Fail early (before hours of baselines or stores) when a stage B policy would be needed but cannot be
    trained: paper presets need --base unless the policy is given (--policy) or cached in --out."""
    for ds in ctx.datasets:
        cfg = ctx.cfg(ds)
        for lora in policies:
            d = ctx.dir(ds) / ("policy" if lora else "policy_heads")
            if cfg.vla == "paper" and ctx.base is None and not (lora and ds in ctx.policies) \
                    and not (d / "final").exists():
                raise ValueError(f"{cfg.name}: stage B ({'LoRA' if lora else 'task heads'}) must be trained and "
                                 "needs --base (a local OpenVLA-7B HF directory)"
                                 + (", or pass --policy with a trained stage B policy." if lora else "."))
        if ctx.family == "paper" and ctx.data is None and ds not in ctx.stores \
                and not (ctx.dir(ds) / "episodes.h5").is_file():
            raise ValueError("--preset paper needs --data: the FALCON H1/M2 download (DANDI 000954 / 000953); "
                             "synthetic data is for --preset debug|tiny|small.")


def cached(ctx: Context, ds: str, d: Path, marker: Path, want: dict, what: str) -> bool:
    """Whether the trained stage in ``d`` (complete when ``marker`` exists) can be reused: stamped by these
    runners with the requested settings (other settings: ValueError), or made outside them (adopted)."""
    stamp = _read_stamp(d)
    if stamp is not None and stamp.get("done") and marker.exists():
        _check_stamp(d, stamp, want, what)
        return True
    if stamp is None and marker.exists():  # made outside these scripts: adopt it
        log(ctx, f"{ds}: reusing the {what} {d} (no stamp: made outside the experiment scripts)")
        return True
    return False


def ensure_policy(ctx: Context, ds: str, lora: bool = True) -> Path:
    """The stage B policy: --policy (LoRA policy only), else OUT/<ds>/policy (LoRA) or policy_heads (no LoRA)."""
    if lora and ds in ctx.policies:
        p = ctx.policies[ds]
        if not (p / "final").exists() and not (p / "config.json").exists():
            raise ValueError(f"--policy {p}: expected a stage B directory (with final/) or a checkpoint directory "
                             "(with config.json).")
        return p
    d = ctx.dir(ds) / ("policy" if lora else "policy_heads")
    cfg = ctx.cfg(ds)
    want = dict(preset=cfg.name, lora=lora, steps=ctx.steps_b, base=str(ctx.base) if ctx.base else None)
    if cached(ctx, ds, d, d / "final", want, "stage B policy"):
        return d
    if cfg.vla == "paper" and ctx.base is None:  # fail before building anything
        raise ValueError(f"stage B of {cfg.name} needs --base: a local OpenVLA-7B HF directory (config.json, "
                         "safetensors shards, tokenizer files), or pass --policy with a trained stage B policy.")
    store = ensure_store(ctx, ds)
    t0 = time.time()
    steps = ctx.steps_b or cfg.stage_b_steps
    resume = any(d.glob("checkpoint-*"))  # an interrupted run: continue it
    policy.train_policy(cfg, store, d, base=ctx.base, steps=steps, lora=lora, resume=resume, progress=ctx.progress)
    if not (d / "final").exists():
        raise RuntimeError(f"stage B wrote no final checkpoint into {d}")
    write_stamp(d, dict(want, steps=steps, done=True, seconds=round(time.time() - t0, 1)))
    log(ctx, f"{ds}: stage B ({'LoRA' if lora else 'task heads'}, {steps} steps) in {time.time() - t0:.1f} s")
    return d


def ensure_encoder(ctx: Context, ds: str, policy_dir: Path | None = None) -> Path:
    """The stage C encoder (objective "both") trained against the LoRA policy: --encoder, else OUT/<ds>/encoder."""
    if ds in ctx.encoders:
        p = ctx.encoders[ds]
        if not (p / "encoder.json").exists():
            raise ValueError(f"--encoder {p}: expected a stage C directory (with encoder.json and ckpt/).")
        return p
    policy_dir = policy_dir or ensure_policy(ctx, ds, lora=True)
    d = ctx.dir(ds) / "encoder"
    cfg = ctx.cfg(ds)
    want = dict(preset=cfg.name, steps=ctx.steps_c, policy=str(Path(policy_dir).resolve()))
    if cached(ctx, ds, d, d / "encoder.json", want, "stage C encoder"):
        return d
    store = ensure_store(ctx, ds)
    t0 = time.time()
    steps = ctx.steps_c or cfg.stage_c_steps
    encoder.stage_c(cfg, store, d, policy_dir, objective="both", steps=steps, resume=(d / "ckpt").exists(),
                    progress=ctx.progress)
    write_stamp(d, dict(want, steps=steps, done=True, seconds=round(time.time() - t0, 1)))
    log(ctx, f"{ds}: stage C ({steps} steps) in {time.time() - t0:.1f} s")
    return d


def _baseline_labels() -> dict[str, str]:
    from brainvla_jax.baselines import BASELINES

    return {k: v.label for k, v in BASELINES.items()}


#: name -> Table 1 label of every baseline (brainvla_jax.baselines.BASELINES).
BASELINE_LABELS = _baseline_labels()


def ensure_baselines(ctx: Context, ds: str, which: Sequence[str] = ("wiener", "lstm", "poyo")) -> list[dict]:
    """Scored baselines (baselines_stage.run_baselines) as EvalResult JSON dicts, cached per method."""
    from brainvla_jax.baselines import resolve_baselines

    which = resolve_baselines(which)  # groups expand; unknown names: ValueError with "did you mean"
    store = ensure_store(ctx, ds)
    d = ctx.dir(ds) / "baselines"
    cfg = ctx.cfg(ds)
    key = dict(preset=cfg.name, store=str(Path(store).resolve()), store_mtime=mtime(store),
               max_test_episodes=cfg.max_test_episodes)
    stamp = _read_stamp(d) or {}
    if stamp.get("key") != key:
        stamp = {"key": key, "done": []}
    missing = [w for w in which if w not in stamp["done"] or not (d / f"{w}.json").exists()]
    for w in missing:  # one at a time: run_baselines rewrites baselines.md with what it ran
        t0 = time.time()
        baselines_stage.run_baselines(cfg, store, d, which=[w], progress=ctx.progress)
        stamp["done"] = sorted(set(stamp["done"]) | {w})
        write_stamp(d, stamp)
        log(ctx, f"{ds}: baseline {w} in {time.time() - t0:.1f} s")
    return [json.loads((d / f"{w}.json").read_text()) for w in which]


def per_session_dim_r2(episodes: list[dict], pred_action: np.ndarray) -> dict[str, list[float]]:
    """Per-session, per-dimension variance-weighted R² over the eval-mask bins with finite predictions (the
    same bins :func:`brainvla_jax.evaluate.score` uses for R²). {session: [D]}. (ours: gives the spread across
    test sessions that EvalResult.per_dim_r2, pooled over sessions, does not carry)."""
    from brainvla_jax import metrics

    by: dict[str, tuple[list, list]] = {}
    for i, e in enumerate(episodes):
        n = int(e["length"])
        y = np.asarray(e["action"], np.float64)
        p = np.asarray(pred_action[i, :n], np.float64)
        keep = np.asarray(e["eval_mask"], bool) & np.all(np.isfinite(p), axis=-1)
        ys, ps = by.setdefault(e["session"], ([], []))
        ys.append(y[keep])
        ps.append(p[keep])
    out = {}
    for s, (ys, ps) in sorted(by.items()):
        y, p = np.concatenate(ys), np.concatenate(ps)
        out[s] = [float(metrics.r2_variance_weighted(y[:, d:d + 1], p[:, d:d + 1])) if len(y) > 1 else float("nan")
                  for d in range(y.shape[1])]
    return out


def ensure_rollouts(ctx: Context, ds: str, variants: Sequence[str] = ("full",), oracle: str | None = None,
                    split: str = "test") -> dict[str, dict]:
    """Scored causal rollouts of the trained model, one EvalResult JSON dict per modality variant.

    oracle None: BrainVLA (stage B LoRA policy + stage C encoder, neural conditioning), ``variants`` any of
    :data:`brainvla_jax.policy.MODALITIES`; oracle "lora" / "heads": the language-conditioned policy of stage B
    with / without LoRA (no encoder, variant "full" only) — what ``rollout.rollout_report(encoder_dir=None)``
    evaluates. Missing variants run together in one batched ``rollout.causal_rollout`` pass (as
    ``rollout_report(modality="all")`` does, but for any subset, so scripts needing 3 variants reuse the 7 of the
    ablation and vice versa); results are cached in OUT/<ds>/rollouts/<tag>/ keyed by the models' identity.
    Each dict is ``EvalResult.to_json()`` plus ``per_session_dim_r2`` and ``variant``.
    """
    from brainvla_jax import evaluate
    from brainvla_jax.data.episodes import EpisodeStore
    from brainvla_jax.policy import MODALITIES, get_modality

    variants = [get_modality(v).name for v in variants]
    if oracle is not None:
        if oracle not in ("lora", "heads"):
            raise ValueError(f"oracle must be None, 'lora' or 'heads', got {oracle!r}.")
        if variants != ["full"]:
            raise ValueError(f"the oracle (language-conditioned) policy has no neural input to ablate; variants must "
                             f"be ['full'], got {variants}.")
    cfg = ctx.cfg(ds)
    store_path = ensure_store(ctx, ds)
    policy_dir = ensure_policy(ctx, ds, lora=oracle != "heads")
    encoder_dir = ensure_encoder(ctx, ds, policy_dir) if oracle is None else None
    tag = "brainvla" if oracle is None else f"oracle_{oracle}"
    label = {"brainvla": "BrainVLA", "oracle_lora": "OpenVLA + LoRA + task heads",
             "oracle_heads": "OpenVLA + task heads"}[tag]
    rdir = ctx.dir(ds) / "rollouts" / tag
    pol = Path(policy_dir) / "final" if (Path(policy_dir) / "final").exists() else Path(policy_dir)
    key = dict(preset=cfg.name, split=split, max_test_episodes=cfg.max_test_episodes,
               store=str(Path(store_path).resolve()), store_mtime=mtime(store_path),
               policy=str(pol.resolve()), policy_mtime=mtime(pol),
               encoder=None if encoder_dir is None else str(Path(encoder_dir).resolve()),
               encoder_mtime=None if encoder_dir is None else mtime(Path(encoder_dir) / "encoder.json"))
    key_hash = hashlib.sha1(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]
    results: dict[str, dict] = {}
    for v in variants:
        f = rdir / f"{rollout.safe_name(v)}.json"
        if f.exists():
            d = json.loads(f.read_text())
            if d.get("cache_key") == key_hash:
                results[v] = d
    missing = [v for v in variants if v not in results]
    if missing:
        t0 = time.time()
        store = EpisodeStore(store_path)
        try:
            frozen_policy, encode, enc_params = rollout.load_models(cfg, store, policy_dir, encoder_dir)
            eps = build.limit_episodes(store, store.episode_ids(split), cfg.max_test_episodes)
            if len(eps) == 0:
                raise ValueError(f"the store {store_path} has no {split!r} episodes to roll out.")
            env = datasets.store_env(store, cfg)
            order = [m for m in MODALITIES if m in missing]
            raw = rollout.causal_rollout(store, eps, frozen_policy, encode, enc_params, order, cfg.rollout_batch,
                                         ctx.progress, env=env, spike_norm_s=cfg.spike_norm_s)
            for name, r in rollout.score_rollouts(store.dataset, raw, label).items():
                episodes, o = raw[name]
                d = r.to_json()
                d.update(variant=name, cache_key=key_hash, key=key,
                         per_session_dim_r2=per_session_dim_r2(episodes, o["action"]))
                evaluate.save_json(d, rdir / f"{rollout.safe_name(name)}.json")
                results[name] = json.loads((rdir / f"{rollout.safe_name(name)}.json").read_text())
        finally:
            store.close()
        log(ctx, f"{ds}: {tag} rollouts {', '.join(missing)} ({len(eps)} episodes each) in {time.time() - t0:.1f} s")
    return {v: results[v] for v in variants}
