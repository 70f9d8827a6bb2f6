"""Shared plumbing of the experiment scripts: preset families, the cached pipeline stages, tables and plots.

Every script takes ``--preset debug|tiny|paper``: a *family* that resolves per dataset to the pipeline presets
(``tiny`` -> ``tiny-d1`` for H1 / D1 and ``tiny-d2`` for M2 / D2, ``paper`` -> ``paper-d1``/``paper-d2``,
``debug`` -> ``debug``/``debug-d2``).

Stages are cached in one output folder, so all scripts pointed at the same ``--out`` share one trained model
(the layout is the quickstart's, so a ``brainvla quickstart`` folder can be reused)::

    OUT/data/                     synthetic FALCON tree (written when --data is absent; debug/tiny only)
    OUT/<ds>/episodes.h5          episode store                         (ensure_store)
    OUT/<ds>/policy/              stage B, LoRA + task heads             (ensure_policy(lora=True))
    OUT/<ds>/policy_heads/        stage B, frozen backbone + task heads  (ensure_policy(lora=False))
    OUT/<ds>/encoder/             stage C                                (ensure_encoder)
    OUT/<ds>/baselines/           baseline results (WF, LSTM, POYO, ...) (ensure_baselines)
    OUT/<ds>/rollouts/<tag>/      scored causal rollouts per modality    (ensure_rollouts)
    OUT/<name>.md/.csv/.png/.json the experiment's table and figure

Each stage folder gets an ``experiments_stamp.json`` (preset, steps, ...). A stage is reused when its stamp
matches the request; a different preset is an error (never silently mixed), a different explicit
``--steps-b/--steps-c`` too (delete the folder or use another ``--out``); without an explicit step count the
cached model is reused whatever its step count (ours: that is what lets the scripts share one model). An
interrupted stage B/C run resumes from its last checkpoint. ``--store/--policy/--encoder`` point at existing
artefacts instead (``PATH`` for one dataset, ``h1=PATH,m2=PATH`` for several); those are used as given.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import time
import warnings
from pathlib import Path
from typing import Sequence

import numpy as np

# JAX and torch share the GPU in stages B/C and rollouts (specs/platform.md): no 75 % preallocation.
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

#: --preset family -> {dataset: pipeline preset}.
FAMILIES: dict[str, dict[str, str]] = {
    "debug": {"h1": "debug", "m2": "debug-d2"},
    "tiny": {"h1": "tiny-d1", "m2": "tiny-d2"},
    "paper": {"h1": "paper-d1", "m2": "paper-d2"},
}
DATASETS = ("h1", "m2")
LABEL = {"h1": "D1", "m2": "D2"}
_ALIASES = {"d1": "h1", "d2": "m2", "h1": "h1", "m2": "m2"}
#: Paper labels of the D1 action dimensions (x, y, z, roll, then the three finger/grasp dims) and of D2's.
DIM_NAMES = {"h1": ("x", "y", "z", "roll", "pinch", "scoop", "thumb"), "m2": ("index", "mrs")}
#: D1 task types in the paper's order.
D1_TASKS = ("Reach", "Orient", "Shape", "Grasp", "Carry", "Orient2", "Release")
STAMP = "experiments_stamp.json"


# --------------------------------------------------------------------------------------------------------------
# Presets and arguments

def resolve_family(name: str) -> str:
    """``debug`` | ``tiny`` | ``paper`` (ValueError with a "did you mean" otherwise).

    >>> resolve_family("tiny")
    'tiny'
    """
    from brainvla_jax.config import PIPELINES, did_you_mean

    if name in FAMILIES:
        return name
    hint = did_you_mean(name, FAMILIES)
    if name in PIPELINES:  # a per-dataset pipeline preset: say which family and --datasets it belongs to
        fam = next(f for f, m in FAMILIES.items() if name in m.values())
        ds = next(d for d, p in FAMILIES[fam].items() if p == name)
        hint = f" {name!r} is a per-dataset pipeline preset; use --preset {fam} --datasets {ds}."
    raise ValueError(f"unknown --preset {name!r}: expected one of {', '.join(FAMILIES)}.{hint}")


def parse_datasets(text: str, allowed: Sequence[str] = DATASETS) -> tuple[str, ...]:
    """``"h1,m2"`` (``d1``/``d2`` accepted as aliases) -> ``("h1", "m2")``, in the given order, deduplicated.

    >>> parse_datasets("d2, h1")
    ('m2', 'h1')
    """
    from brainvla_jax.config import did_you_mean

    out: list[str] = []
    for part in (p.strip().lower() for p in str(text).split(",")):
        if not part:
            continue
        if part not in _ALIASES:
            raise ValueError(f"unknown dataset {part!r} in --datasets {text!r}: expected h1 (D1) and/or m2 (D2), "
                             f"comma-separated.{did_you_mean(part, list(_ALIASES))}")
        ds = _ALIASES[part]
        if ds not in allowed:
            raise ValueError(f"--datasets {text!r}: this experiment is defined on {', '.join(allowed)} only "
                             f"(got {ds}); drop it from --datasets.")
        if ds not in out:
            out.append(ds)
    if not out:
        raise ValueError(f"--datasets {text!r} names no dataset; expected e.g. 'h1,m2'.")
    return tuple(out)


def parse_paths(text: str | None, datasets: Sequence[str], flag: str) -> dict[str, Path]:
    """``PATH`` (one dataset) or ``h1=PATH,m2=PATH`` -> {dataset: Path}."""
    if text is None:
        return {}
    if "=" not in text:
        if len(datasets) != 1:
            raise ValueError(f"{flag} {text!r}: with several datasets ({', '.join(datasets)}) give "
                             f"{flag} h1=PATH,m2=PATH (one path per dataset).")
        return {datasets[0]: Path(text)}
    out = {}
    for part in text.split(","):
        k, sep, v = part.partition("=")
        k = _ALIASES.get(k.strip().lower())
        if not sep or k is None or not v.strip():
            raise ValueError(f"{flag} {text!r}: expected DATASET=PATH pairs like h1=runs/h1/policy, got {part!r}.")
        if k not in datasets:
            raise ValueError(f"{flag} names {k}, which is not in --datasets ({', '.join(datasets)}).")
        out[k] = Path(v.strip())
    return out


def make_parser(description: str, datasets: str = "h1,m2", stages: Sequence[str] = ("store", "policy", "encoder"),
                steps: bool = True) -> argparse.ArgumentParser:
    """The arguments every experiment script shares (each script adds its own)."""
    ap = argparse.ArgumentParser(description=description,
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--preset", default="tiny", help="debug | tiny | paper (-> pipeline presets *-d1 / *-d2)")
    ap.add_argument("--out", required=True, type=Path,
                    help="output folder (shared by the scripts: trained stages are cached and reused there)")
    ap.add_argument("--data", type=Path, default=None,
                    help="FALCON root (DANDI download folder); absent: synthetic data (debug/tiny only)")
    ap.add_argument("--base", type=Path, default=None, help="local OpenVLA-7B HF directory (paper preset)")
    ap.add_argument("--datasets", default=datasets, help="comma-separated: h1 (D1), m2 (D2)")
    for s in stages:
        ap.add_argument(f"--{s}", default=None,
                        help=f"existing {s} to use instead of the cached/trained one (PATH, or h1=PATH,m2=PATH)")
    if steps:
        ap.add_argument("--steps-b", type=int, default=None, help="override the preset's stage B steps")
        ap.add_argument("--steps-c", type=int, default=None, help="override the preset's stage C steps")
    ap.add_argument("--max-test-episodes", type=int, default=None,
                    help="evaluate at most this many test episodes (spread over sessions); default: the preset's")
    ap.add_argument("--seed", type=int, default=0, help="simulator seed (synthetic data)")
    add_threads_arg(ap)
    ap.add_argument("--jax-cache", default=None,
                    help="persistent JAX compilation cache folder (default: $BRAINVLA_JAX_CACHE, else OUT/.jax_cache; "
                         "'none' disables). The scripts sharing an --out then compile each rollout once")
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    return ap


def enable_jax_cache(args):
    """Point JAX's persistent compilation cache at --jax-cache (unless the process already set one, e.g. the
    test session's conftest). (ours) on by default: rollouts compile for 10-60 s on CPU and every script is its
    own process."""
    choice = getattr(args, "jax_cache", None)
    if choice is not None and str(choice).lower() == "none":
        return None
    import jax

    if jax.config.jax_compilation_cache_dir:
        return jax.config.jax_compilation_cache_dir
    d = Path(choice or os.environ.get("BRAINVLA_JAX_CACHE") or Path(args.out) / ".jax_cache").resolve()
    d.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(d))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    return str(d)


def add_threads_arg(ap: argparse.ArgumentParser):
    ap.add_argument("--torch-threads", type=int, default=None,
                    help="torch intra-op CPU threads (default: torch's). On a busy shared CPU, 1 avoids "
                         "thread oversubscription (the tiny policy ran ~100x slower with 2 threads on a 2-core "
                         "machine under load)")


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


def context_from_args(args, allowed: Sequence[str] = DATASETS) -> Context:
    """Validate the shared arguments (ValueError saying what is wrong and the fix) and build the Context."""
    family = resolve_family(args.preset)
    datasets = parse_datasets(args.datasets, allowed)
    for flag in ("steps_b", "steps_c", "max_test_episodes"):
        v = getattr(args, flag, None)
        if v is not None and v < 1:
            raise ValueError(f"--{flag.replace('_', '-')} must be ≥ 1, got {v}.")
    if args.data is not None and not Path(args.data).exists():
        raise ValueError(f"--data {args.data}: no such folder; expected a FALCON root (DANDI download folder or "
                         "`brainvla synth` output), or omit --data for synthetic data.")
    if args.base is not None and not Path(args.base).is_dir():
        raise ValueError(f"--base {args.base}: not a directory; expected a local OpenVLA-7B HF directory.")
    Path(args.out).mkdir(parents=True, exist_ok=True)
    return Context(family=family, out=Path(args.out), datasets=datasets, data=args.data, base=args.base,
                   stores=parse_paths(getattr(args, "store", None), datasets, "--store"),
                   policies=parse_paths(getattr(args, "policy", None), datasets, "--policy"),
                   encoders=parse_paths(getattr(args, "encoder", None), datasets, "--encoder"),
                   steps_b=getattr(args, "steps_b", None), steps_c=getattr(args, "steps_c", None),
                   max_test_episodes=args.max_test_episodes, seed=args.seed, progress=not args.quiet)


def run_main(fn, parser: argparse.ArgumentParser, argv=None):
    """Parse, run ``fn(args)``; user-input ValueErrors become a clean argparse error (exit code 2)."""
    args = parser.parse_args(argv)
    threads = getattr(args, "torch_threads", None)
    prev = None
    try:
        if threads is not None:
            if threads < 1:
                raise ValueError(f"--torch-threads must be ≥ 1, got {threads}.")
            import torch

            prev = torch.get_num_threads()
            torch.set_num_threads(threads)
        if hasattr(args, "jax_cache"):
            enable_jax_cache(args)
        return fn(args)
    except ValueError as e:
        if argv is not None:  # called from Python (tests): keep the exception
            raise
        parser.error(str(e))
    finally:
        if prev is not None:  # main() called in-process (tests) leaves the process as it was
            import torch

            torch.set_num_threads(prev)


def log(ctx: Context | None, msg: str):
    """One line per stage (printed with --quiet too; --quiet only silences progress bars)."""
    print(f"[experiments] {msg}", flush=True)


# --------------------------------------------------------------------------------------------------------------
# Stamps (cache validity)

def _read_stamp(d: Path) -> dict | None:
    p = Path(d) / STAMP
    return json.loads(p.read_text()) if p.exists() else None


def _write_stamp(d: Path, stamp: dict):
    Path(d).mkdir(parents=True, exist_ok=True)
    (Path(d) / STAMP).write_text(json.dumps(stamp, indent=1, default=str))


def _check_stamp(d: Path, have: dict, want: dict, what: str):
    """Raise if a cached stage was produced with different settings than requested (None in want = any)."""
    bad = {k: (have.get(k), v) for k, v in want.items() if v is not None and have.get(k) != v}
    if bad:
        diff = ", ".join(f"{k}: cached {a!r}, requested {b!r}" for k, (a, b) in bad.items())
        raise ValueError(f"the cached {what} in {d} was made with other settings ({diff}); delete {d} to retrain, "
                         "or use another --out.")


def _mtime(p: Path) -> float:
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
                         "synthetic data is for --preset debug|tiny.")
    from brainvla_jax.data import splits, synthetic

    root = ctx.out / "data"
    stamp = _read_stamp(root) or {}
    if stamp:
        _check_stamp(root, stamp, {"synth": ctx.family, "seed": ctx.seed}, "synthetic data")
    if ds not in stamp.get("datasets", []) or not (root / splits.DANDISET[ds]).is_dir():
        t0 = time.time()
        synthetic.write_synthetic(root, preset=ctx.family, datasets=(ds,), seed=ctx.seed, progress=ctx.progress)
        stamp = dict(synth=ctx.family, seed=ctx.seed, datasets=sorted(set(stamp.get("datasets", [])) | {ds}))
        _write_stamp(root, stamp)
        log(ctx, f"{ds}: synthetic data ({ctx.family}) in {time.time() - t0:.1f} s")
    return root


def _source(ctx: Context) -> str:
    return "synthetic" if ctx.data is None else str(Path(ctx.data).resolve())


def ensure_store(ctx: Context, ds: str) -> Path:
    """The episode store: --store, else OUT/<ds>/episodes.h5 (built once)."""
    from brainvla_jax import pipeline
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
        pipeline.build_store(data, ds, p, progress=ctx.progress)
    _write_stamp(ctx.dir(ds), dict(family=ctx.family, store=True, source=_source(ctx)))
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
                             "synthetic data is for --preset debug|tiny.")


def ensure_policy(ctx: Context, ds: str, lora: bool = True) -> Path:
    """The stage B policy: --policy (LoRA policy only), else OUT/<ds>/policy (LoRA) or policy_heads (no LoRA)."""
    from brainvla_jax import pipeline

    if lora and ds in ctx.policies:
        p = ctx.policies[ds]
        if not (p / "final").exists() and not (p / "config.json").exists():
            raise ValueError(f"--policy {p}: expected a stage B directory (with final/) or a checkpoint directory "
                             "(with config.json).")
        return p
    d = ctx.dir(ds) / ("policy" if lora else "policy_heads")
    cfg = ctx.cfg(ds)
    want = dict(preset=cfg.name, lora=lora, steps=ctx.steps_b, base=str(ctx.base) if ctx.base else None)
    stamp = _read_stamp(d)
    if stamp is not None and stamp.get("done") and (d / "final").exists():
        _check_stamp(d, stamp, want, "stage B policy")
        return d
    if stamp is None and (d / "final").exists():  # made outside these scripts: adopt it
        log(ctx, f"{ds}: reusing the stage B policy {d} (no stamp: made outside the experiment scripts)")
        return d
    if cfg.vla == "paper" and ctx.base is None:  # fail before building anything
        raise ValueError(f"stage B of {cfg.name} needs --base: a local OpenVLA-7B HF directory (config.json, "
                         "safetensors shards, tokenizer files), or pass --policy with a trained stage B policy.")
    store = ensure_store(ctx, ds)
    t0 = time.time()
    steps = ctx.steps_b or cfg.stage_b_steps
    resume = any(d.glob("checkpoint-*"))  # an interrupted run: continue it
    pipeline.train_policy(cfg, store, d, base=ctx.base, steps=steps, lora=lora, resume=resume,
                          progress=ctx.progress)
    if not (d / "final").exists():
        raise RuntimeError(f"stage B wrote no final checkpoint into {d}")
    _write_stamp(d, dict(want, steps=steps, done=True, seconds=round(time.time() - t0, 1)))
    log(ctx, f"{ds}: stage B ({'LoRA' if lora else 'task heads'}, {steps} steps) in {time.time() - t0:.1f} s")
    return d


def ensure_encoder(ctx: Context, ds: str, policy_dir: Path | None = None) -> Path:
    """The stage C encoder (objective "both") trained against the LoRA policy: --encoder, else OUT/<ds>/encoder."""
    from brainvla_jax import pipeline

    if ds in ctx.encoders:
        p = ctx.encoders[ds]
        if not (p / "encoder.json").exists():
            raise ValueError(f"--encoder {p}: expected a stage C directory (with encoder.json and ckpt/).")
        return p
    policy_dir = policy_dir or ensure_policy(ctx, ds, lora=True)
    d = ctx.dir(ds) / "encoder"
    cfg = ctx.cfg(ds)
    want = dict(preset=cfg.name, steps=ctx.steps_c, policy=str(Path(policy_dir).resolve()))
    stamp = _read_stamp(d)
    if stamp is not None and stamp.get("done") and (d / "encoder.json").exists():
        _check_stamp(d, stamp, want, "stage C encoder")
        return d
    if stamp is None and (d / "encoder.json").exists():  # made outside these scripts: adopt it
        log(ctx, f"{ds}: reusing the stage C encoder {d} (no stamp: made outside the experiment scripts)")
        return d
    store = ensure_store(ctx, ds)
    t0 = time.time()
    steps = ctx.steps_c or cfg.stage_c_steps
    pipeline.stage_c(cfg, store, d, policy_dir, objective="both", steps=steps, resume=(d / "ckpt").exists(),
                     progress=ctx.progress)
    _write_stamp(d, dict(want, steps=steps, done=True, seconds=round(time.time() - t0, 1)))
    log(ctx, f"{ds}: stage C ({steps} steps) in {time.time() - t0:.1f} s")
    return d


def _baseline_labels() -> dict[str, str]:
    from brainvla_jax.baselines import BASELINES

    return {k: v.label for k, v in BASELINES.items()}


#: name -> Table 1 label of every baseline (brainvla_jax.baselines.BASELINES).
BASELINE_LABELS = _baseline_labels()


def ensure_baselines(ctx: Context, ds: str, which: Sequence[str] = ("wiener", "lstm", "poyo")) -> list[dict]:
    """Scored baselines (pipeline.run_baselines) as EvalResult JSON dicts, cached per method."""
    from brainvla_jax import pipeline
    from brainvla_jax.baselines import resolve_baselines

    which = resolve_baselines(which)  # groups expand; unknown names: ValueError with "did you mean"
    store = ensure_store(ctx, ds)
    d = ctx.dir(ds) / "baselines"
    cfg = ctx.cfg(ds)
    key = dict(preset=cfg.name, store=str(Path(store).resolve()), store_mtime=_mtime(store),
               max_test_episodes=cfg.max_test_episodes)
    stamp = _read_stamp(d) or {}
    if stamp.get("key") != key:
        stamp = {"key": key, "done": []}
    missing = [w for w in which if w not in stamp["done"] or not (d / f"{w}.json").exists()]
    for w in missing:  # one at a time: run_baselines rewrites baselines.md with what it ran
        t0 = time.time()
        pipeline.run_baselines(cfg, store, d, which=[w], progress=ctx.progress)
        stamp["done"] = sorted(set(stamp["done"]) | {w})
        _write_stamp(d, stamp)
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


def _safe(name: str) -> str:
    return name.replace("+", "_")


def ensure_rollouts(ctx: Context, ds: str, variants: Sequence[str] = ("full",), oracle: str | None = None,
                    split: str = "test") -> dict[str, dict]:
    """Scored causal rollouts of the trained model, one EvalResult JSON dict per modality variant.

    oracle None: BrainVLA (stage B LoRA policy + stage C encoder, neural conditioning), ``variants`` any of
    :data:`brainvla_jax.policy.MODALITIES`; oracle "lora" / "heads": the language-conditioned policy of stage B
    with / without LoRA (no encoder, variant "full" only) — what ``pipeline.rollout_report(encoder_dir=None)``
    evaluates. Missing variants run together in one batched ``pipeline.causal_rollout`` pass (as
    ``rollout_report(modality="all")`` does, but for any subset, so scripts needing 3 variants reuse the 7 of the
    ablation and vice versa); results are cached in OUT/<ds>/rollouts/<tag>/ keyed by the models' identity.
    Each dict is ``EvalResult.to_json()`` plus ``per_session_dim_r2`` and ``variant``.
    """
    from brainvla_jax import evaluate, pipeline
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
               store=str(Path(store_path).resolve()), store_mtime=_mtime(store_path),
               policy=str(pol.resolve()), policy_mtime=_mtime(pol),
               encoder=None if encoder_dir is None else str(Path(encoder_dir).resolve()),
               encoder_mtime=None if encoder_dir is None else _mtime(Path(encoder_dir) / "encoder.json"))
    key_hash = hashlib.sha1(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]
    results: dict[str, dict] = {}
    for v in variants:
        f = rdir / f"{_safe(v)}.json"
        if f.exists():
            d = json.loads(f.read_text())
            if d.get("cache_key") == key_hash:
                results[v] = d
    missing = [v for v in variants if v not in results]
    if missing:
        t0 = time.time()
        store = EpisodeStore(store_path)
        try:
            policy = pipeline.load_trained_policy(policy_dir, store)
            encode = enc_params = None
            if encoder_dir is not None:
                encode, enc_params = pipeline.load_encoder(encoder_dir, cfg, store)
            eps = pipeline.limit_episodes(store, store.episode_ids(split), cfg.max_test_episodes)
            if len(eps) == 0:
                raise ValueError(f"the store {store_path} has no {split!r} episodes to roll out.")
            env = pipeline.StoreEnv.for_store(store, cfg)
            order = [m for m in MODALITIES if m in missing]
            raw = pipeline.causal_rollout(store, eps, policy, encode, enc_params, order, cfg.rollout_batch,
                                          ctx.progress, env=env)
            for name, (episodes, o) in raw.items():
                r = evaluate.score(store.dataset, episodes, o["action"], o["meas"], o["bad"],
                                   method=label if name == "full" else f"{label} [{name}]")
                d = r.to_json()
                d.update(variant=name, cache_key=key_hash, key=key,
                         per_session_dim_r2=per_session_dim_r2(episodes, o["action"]))
                evaluate.save_json(d, rdir / f"{_safe(name)}.json")
                results[name] = json.loads((rdir / f"{_safe(name)}.json").read_text())
        finally:
            store.close()
        log(ctx, f"{ds}: {tag} rollouts {', '.join(missing)} ({len(eps)} episodes each) in {time.time() - t0:.1f} s")
    return {v: results[v] for v in variants}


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


def row_of(result: dict, method: str, **extra) -> dict:
    """A table row from an EvalResult JSON dict, renamed ``method``."""
    r = {k: result[k] for k in ("dataset", *ROW_KEYS)}
    r.update(method=method, **extra)
    return r


# --------------------------------------------------------------------------------------------------------------
# Plots

def pyplot():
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


def finish(ctx: Context, md: Path, payload: dict, name: str):
    """Save the JSON beside the table and print the Markdown."""
    from brainvla_jax import evaluate

    evaluate.save_json(dict(payload, preset=ctx.family, datasets=list(ctx.datasets)), ctx.out / f"{name}.json")
    print(Path(md).read_text(), flush=True)
