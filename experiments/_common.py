"""Argument plumbing of the experiment scripts: preset families, ``--datasets``/``--store``-style arguments, the
:class:`~brainvla_jax.stages.cache.Context` built from them, and the table row / JSON glue of each script.

Every script takes ``--preset debug|tiny|small|paper``: a *family* that resolves per dataset to the pipeline presets
(``tiny`` -> ``tiny-d1`` for H1 / D1 and ``tiny-d2`` for M2 / D2, ``paper`` -> ``paper-d1``/``paper-d2``,
``debug`` -> ``debug``/``debug-d2``).

Stages are cached in one output folder by :mod:`brainvla_jax.stages.cache` (layout, stamps and reuse rules in its
docstring), so all scripts pointed at the same ``--out`` share one trained model; each script writes its table
and figure as ``OUT/<name>.md/.csv/.png/.json`` (:mod:`brainvla_jax.report`). ``--steps-b/--steps-c`` set the
cached stages' explicit step counts; ``--store/--policy/--encoder`` point at existing artefacts instead
(``PATH`` for one dataset, ``h1=PATH,m2=PATH`` for several); those are used as given.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Sequence

# JAX and torch share the GPU in stages B/C and rollouts (specs/platform.md): no 75 % preallocation.
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

from brainvla_jax.report import LABEL, ROW_KEYS  # noqa: E402,F401 (LABEL: the scripts' dataset labels)
from brainvla_jax.stages.cache import FAMILIES, Context  # noqa: E402

from brainvla_jax import datasets as _datasets  # noqa: E402

DATASETS = tuple(_datasets.DATASETS)
_ALIASES = {**{k: k for k in DATASETS}, **{s.label.lower(): k for k, s in _datasets.DATASETS.items()}}
#: Report labels of each dataset's action dimensions (``DatasetSpec.dim_labels``: the scene's joint names).
DIM_NAMES = {k: s.dim_labels for k, s in _datasets.DATASETS.items()}
#: D1 task types in the paper's order.
D1_TASKS = _datasets.D1_TASKS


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
    ap.add_argument("--preset", default="tiny", help="debug | tiny | small | paper (-> pipeline presets *-d1 / *-d2)")
    ap.add_argument("--out", required=True, type=Path,
                    help="output folder (shared by the scripts: trained stages are cached and reused there)")
    ap.add_argument("--data", type=Path, default=None,
                    help="FALCON root (DANDI download folder); absent: synthetic data (debug/tiny/small only)")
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


# --------------------------------------------------------------------------------------------------------------
# Tables

def row_of(result: dict, method: str, **extra) -> dict:
    """A table row from an EvalResult JSON dict, renamed ``method``."""
    r = {k: result[k] for k in ("dataset", *ROW_KEYS)}
    r.update(method=method, **extra)
    return r


def finish(ctx: Context, md: Path, payload: dict, name: str):
    """Save the JSON beside the table and print the Markdown."""
    from brainvla_jax import evaluate

    evaluate.save_json(dict(payload, preset=ctx.family, datasets=list(ctx.datasets)), ctx.out / f"{name}.json")
    print(Path(md).read_text(), flush=True)
