"""Policy inference latency ("Experiment setup": 0.064 s per query on D1, 0.045 s on D2, RTX PRO 6000).

One *query* = one ``TorchVLAPolicy.infer`` call on a batched :class:`brainvla_jax.policy.Observation` as the
rollout engine makes it (JAX arrays: uint8 image, raw proprio, neural latents [B, 38, D] from the encoder) ->
normalise proprio, fused ViTs, projector, 53-token fixed-slot prompt, bidirectional Llama, L1 head, un-normalise
-> JAX float32 [B, 8, A] (DLPack both ways). Timed at batch 1 (the paper's number) and batch 8, median over
``--iters`` calls after ``--warmup`` calls, each call fenced by ``torch.cuda.synchronize`` and
``block_until_ready`` on GPU. D1 (A = 7) and D2 (A = 2): the action chunk is 8 × A tokens of the sequence.

``--preset paper`` builds OpenVLA-7B-OFT with random bf16 weights on the GPU (``vla_bridge.oft.build_policy`` on
"meta" + ``materialize_``; speed does not depend on the values) or loads ``--base`` (a local OpenVLA-7B
directory; random task heads); it needs CUDA. ``tiny``/``debug`` run the tiny policy anywhere.

    python -m experiments.latency --preset paper --out runs/latency                  # GPU (JAX must see it too)
    python -m experiments.latency --preset tiny --out runs/latency                   # any machine

Writes ``latency.md/.csv/.json/.png``.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

import numpy as np

from brainvla_jax import report
from brainvla_jax.stages import cache
from experiments import _common as C

#: The paper's seconds per query (batch 1, chunk 8; NVIDIA RTX PRO 6000 Blackwell Server Edition).
PAPER_S = {"h1": 0.064, "m2": 0.045}


def parser():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--preset", default="tiny", help="debug | tiny | paper (paper: OpenVLA-7B bf16 on CUDA)")
    ap.add_argument("--out", required=True, type=Path, help="output folder")
    ap.add_argument("--datasets", default="h1,m2", help="comma-separated: h1 (D1, A=7), m2 (D2, A=2)")
    ap.add_argument("--base", type=Path, default=None, help="local OpenVLA-7B HF directory (real backbone weights)")
    ap.add_argument("--batches", default="1,8", help="comma-separated batch sizes")
    ap.add_argument("--iters", type=int, default=None, help="timed calls per setting (default 50 on GPU, 10 on CPU)")
    ap.add_argument("--warmup", type=int, default=5, help="untimed calls first")
    ap.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"), help="torch device")
    C.add_threads_arg(ap)
    ap.add_argument("--quiet", action="store_true")
    return ap


def _device(name: str, family: str):
    import torch

    has_cuda = torch.cuda.is_available()
    if name == "cuda" and not has_cuda:
        raise ValueError("--device cuda: torch sees no CUDA device; use --device cpu (with --preset tiny).")
    dev = torch.device("cuda" if (name == "cuda" or (name == "auto" and has_cuda)) else "cpu")
    if family == "paper" and dev.type != "cuda":
        raise ValueError("--preset paper builds OpenVLA-7B (≈7.5 B parameters, bf16) and times it on a CUDA GPU; "
                         "none is available here (torch.cuda.is_available() is False). Use --preset tiny on CPU.")
    if dev.type == "cuda":
        import jax

        if jax.default_backend() not in ("gpu", "cuda"):
            raise ValueError(f"the policy runs on CUDA but JAX's backend is {jax.default_backend()!r}: infer hands "
                             "its output to JAX through DLPack on the same device. Install JAX with CUDA support, "
                             "or pass --device cpu.")
    return dev


def build(family: str, ds: str, dev, base: Path | None = None):
    """The TorchVLAPolicy of the dataset's pipeline preset on ``dev`` (random weights or ``base``)."""
    import torch

    import vla_bridge  # noqa: F401  (timm stand-in where torchvision is unusable)
    from brainvla_jax.config import get_pipeline
    from vla_bridge import checkpoint as vck
    from vla_bridge.config import get_config
    from vla_bridge.oft import OFTPolicyModel, build_policy, materialize_
    from vla_bridge.policy import TorchVLAPolicy
    from vla_bridge.tokenizer import build_tiny_tokenizer

    pcfg = get_pipeline(cache.FAMILIES[family][ds])
    A = pcfg.action_dim
    vcfg = get_config(pcfg.vla, action_dim=A, proprio_dim=A, image_size=pcfg.obs_size)
    t0 = time.perf_counter()
    if base is not None:
        dtype = torch.bfloat16 if dev.type == "cuda" else None
        loaded = vck.load_openvla_dir(base, device=dev, dtype=dtype, action_dim=A, proprio_dim=A)
        model, tok = OFTPolicyModel(loaded.cfg, vla=loaded.vla).to(dev), loaded.tokenizer
        vcfg = loaded.cfg
    elif family == "paper":
        model = build_policy(vcfg, device="meta")
        materialize_(model, dev, dtype=torch.bfloat16)
        # the prompt layout (10 + 38 slots + 5 = 53 tokens) is the same with the tiny tokenizer; ids don't matter
        tok = build_tiny_tokenizer()
    else:
        model, tok = build_policy(vcfg, device=dev, seed=0), build_tiny_tokenizer()
    unit = {"q01": [-1.0] * A, "q99": [1.0] * A, "mask": [True] * A}
    policy = TorchVLAPolicy(model, tok, {"action": unit, "proprio": unit},
                            instructions="d1" if ds == "h1" else "d2", image_crop="none")
    n_params = sum(p.numel() for p in model.parameters())
    return policy, vcfg, dict(build_seconds=time.perf_counter() - t0, n_params=int(n_params))


def observation(vcfg, batch: int, seed: int = 0):
    """A rollout-like Observation (JAX arrays on JAX's default device)."""
    import jax
    import jax.numpy as jnp

    from brainvla_jax.policy import Observation

    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(seed + batch), 3)
    S = vcfg.image_size
    img = jax.random.randint(k1, (batch, S, S, 3), 0, 256, jnp.int32).astype(jnp.uint8)
    prop = jax.random.uniform(k2, (batch, vcfg.proprio_dim), minval=-1.0, maxval=1.0)
    lat = 0.02 * jax.random.normal(k3, (batch, vcfg.n_neural_slots, vcfg.hidden_size), jnp.float32)
    return Observation(image=img, proprio=prop, latents=lat)


def time_infer(policy, obs, iters: int, warmup: int) -> np.ndarray:
    """Seconds per ``policy.infer(obs)`` call, [iters], each call fenced (CUDA sync + JAX block)."""
    import torch

    cuda = policy.device.type == "cuda"
    sync = (lambda: torch.cuda.synchronize(policy.device)) if cuda else (lambda: None)
    out = None
    for _ in range(warmup):
        out = policy.infer(obs)
        out.block_until_ready()
    sync()
    ts = []
    for _ in range(iters):
        t = time.perf_counter()
        out = policy.infer(obs)
        out.block_until_ready()
        sync()
        ts.append(time.perf_counter() - t)
    if out is not None and not bool(np.all(np.isfinite(np.asarray(out)))):
        raise RuntimeError("the policy returned non-finite actions")
    return np.asarray(ts)


def run(args) -> list[dict]:
    import torch

    family = C.resolve_family(args.preset)
    datasets = C.parse_datasets(args.datasets)
    try:
        batches = [int(b) for b in args.batches.split(",") if b.strip()]
    except ValueError:
        batches = []
    if not batches or min(batches) < 1:
        raise ValueError(f"--batches {args.batches!r}: expected comma-separated positive ints, e.g. 1,8.")
    if args.base is not None and not args.base.is_dir():
        raise ValueError(f"--base {args.base}: not a directory; expected a local OpenVLA-7B HF directory.")
    if args.warmup < 0 or (args.iters is not None and args.iters < 1):
        raise ValueError(f"--iters must be ≥ 1 and --warmup ≥ 0, got {args.iters} / {args.warmup}.")
    dev = _device(args.device, family)
    iters = args.iters or (50 if dev.type == "cuda" else 10)
    dev_name = torch.cuda.get_device_name(dev) if dev.type == "cuda" else f"CPU ({platform.processor() or 'cpu'}, " \
                                                                          f"{torch.get_num_threads()} threads)"
    rows = []
    for ds in datasets:
        policy, vcfg, info = build(family, ds, dev, args.base)
        for b in batches:
            ts = time_infer(policy, observation(vcfg, b), iters, args.warmup)
            med = float(np.median(ts))
            rows.append(dict(dataset=C.LABEL[ds], preset=cache.FAMILIES[family][ds], device=dev_name, batch=b,
                             action_dim=vcfg.action_dim, chunk=vcfg.chunk, median_ms=1e3 * med,
                             p10_ms=1e3 * float(np.percentile(ts, 10)), p90_ms=1e3 * float(np.percentile(ts, 90)),
                             ms_per_obs=1e3 * med / b, iters=iters, warmup=args.warmup,
                             paper_ms_per_query=1e3 * PAPER_S[ds], n_params=info["n_params"],
                             weights="base" if args.base else "random"))
            if not args.quiet:
                print(f"[latency] {C.LABEL[ds]} batch {b}: {1e3 * med:.2f} ms/call", flush=True)
        del policy
        if dev.type == "cuda":
            torch.cuda.empty_cache()
    out = Path(args.out)
    md_rows = [[r["dataset"], r["preset"], r["batch"], f"{r['median_ms']:.2f}", f"{r['p10_ms']:.2f}–{r['p90_ms']:.2f}",
                f"{r['ms_per_obs']:.2f}", f"{r['paper_ms_per_query']:.0f}" if r["batch"] == 1 else "–"] for r in rows]
    keys = list(rows[0])
    md, _ = report.write_markdown_csv(out, "latency", f"Policy inference latency per query on {dev_name}",
                                 ["Dataset", "Preset", "Batch", "median ms/call", "p10–p90 ms", "ms per observation",
                                  "paper ms/query (batch 1)"], md_rows, keys, [[r[k] for k in keys] for r in rows],
                                 notes=f"One call = TorchVLAPolicy.infer on a batched observation (chunk 8), median "
                                       f"of {iters} calls after {args.warmup} warm-up calls; weights: "
                                       f"{'--base' if args.base else 'random'}.")
    plt = report.pyplot()
    fig, ax = plt.subplots(figsize=(3 + 1.5 * len(datasets), 3))
    vals = np.array([[next(r["median_ms"] for r in rows if r["dataset"] == C.LABEL[d] and r["batch"] == b)
                      for d in datasets] for b in batches])
    errs = np.array([[next((r["p90_ms"] - r["p10_ms"]) / 2 for r in rows if r["dataset"] == C.LABEL[d] and r["batch"] == b)
                      for d in datasets] for b in batches])
    report.grouped_bars(ax, [C.LABEL[d] for d in datasets], [f"batch {b}" for b in batches], vals, errs,
                   ylabel="ms per call", title=f"policy latency ({family}, {dev.type})")
    fig.tight_layout()
    fig.savefig(out / "latency.png", dpi=120)
    plt.close(fig)
    from brainvla_jax import evaluate

    evaluate.save_json(dict(rows=rows, preset=family, device=dev_name, paper_s_per_query=PAPER_S,
                            env={k: os.environ.get(k) for k in ("XLA_PYTHON_CLIENT_PREALLOCATE",)}),
                       out / "latency.json")
    print(md.read_text(), flush=True)
    return rows


def main(argv=None):
    return C.run_main(run, parser(), argv)


if __name__ == "__main__":
    main()
