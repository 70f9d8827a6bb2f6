#!/usr/bin/env python
"""Spike-encoder speed: our JAX POYO-style encoder against torch_brain's POYO on identical inputs.

Rows (each forward = inference without dropout; each train step = forward + MSE/alignment loss +
backward + AdamW update, with dropout):

- ``poyo-1.3m``: torch_brain's published "1.3M" POYO config (dim 64, depth 6, 16 latents per 0.125 s
  step = 128 latents, cross/self heads 2/8 of 64) — ours = ``POYOReadout(poyo_config("poyo-1.3m"))``,
  theirs = ``torch_brain.models.POYO`` with the same hyper-parameters.
- ``paper``: the paper's encoder (d 256, 38 latents, 1 x 64 cross, 4 x (8 x 64) self, rotary
  [1e-4, 4] s) with POYO's decoder, both sides (torch_brain fed our 38 distinct latents and times).
- ``paper-encoder``: our encoder with its 256 -> 4096 projector and the alignment loss (what stage C
  trains); no torch_brain peer.

Inputs (default, as specs/encoder.md): batch 32, 1 s windows, 100 units (START/END per unit), 2,000
spikes, 50 output queries at the bin centres, padded to a multiple of 8 (torch_brain's pad8).
JAX timings: jit, warm-up, ``block_until_ready``, median of N; torch: CUDA synchronise, median of N.

    python benchmarks/encoder_bench.py --out bench.json                 # GPU, fp32
    python benchmarks/encoder_bench.py --dtype bf16 --out bench_bf16.json
    python benchmarks/encoder_bench.py --quick                          # CPU smoke run (small sizes)

torch_brain 0.2.1 imports ``ray``; if ray is absent, ``benchmarks/_stubs`` (an import-only stub) is
put on ``sys.path``.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import statistics
import sys
import time

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")  # JAX and torch share the GPU

import numpy as np  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))  # the repository root (run from anywhere)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="small sizes and few iterations (CPU smoke run)")
    p.add_argument("--dtype", choices=["fp32", "bf16"], default="fp32",
                   help="fp32, or bf16 matmuls (JAX) / bf16 autocast (torch)")
    p.add_argument("--configs", default="poyo-1.3m,paper,paper-encoder")
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--units", type=int, default=100)
    p.add_argument("--spikes", type=int, default=2000)
    p.add_argument("--queries", type=int, default=50)
    p.add_argument("--iters", type=int, default=50)
    p.add_argument("--warmup", type=int, default=10)
    p.add_argument("--skip-torch", action="store_true", help="JAX rows only")
    p.add_argument("--parity", action="store_true",
                   help="copy torch_brain POYO weights into ours and compare outputs (then exit)")
    p.add_argument("--out", default=None, help="write the results as JSON here")
    a = p.parse_args(argv)
    if a.quick:
        a.batch, a.units, a.spikes, a.queries = min(a.batch, 4), min(a.units, 20), min(a.spikes, 200), min(a.queries, 10)
        a.iters, a.warmup = min(a.iters, 3), min(a.warmup, 1)
    return a


def make_inputs(batch, n_units, n_spikes, n_queries, seed=0):
    """Identical numpy inputs for both frameworks (token layout of docs/architecture.md)."""
    rng = np.random.default_rng(seed)
    se_u = np.repeat(np.arange(n_units), 2)
    se_c = np.tile([1, 2], n_units)  # START, END
    se_t = np.tile([0.0, 1.0], n_units)
    n = 2 * n_units + n_spikes
    L = -(-n // 8) * 8
    unit = np.zeros((batch, L), np.int32)
    typ = np.zeros((batch, L), np.int32)
    tim = np.zeros((batch, L), np.float32)
    mask = np.zeros((batch, L), bool)
    for b in range(batch):
        unit[b, :n] = np.concatenate([se_u, rng.integers(0, n_units, n_spikes)])
        typ[b, :n] = np.concatenate([se_c, np.zeros(n_spikes)])
        tim[b, :n] = np.concatenate([se_t, np.sort(rng.random(n_spikes))])
        mask[b, :n] = True
    qt = ((np.arange(n_queries) + 0.5) / n_queries).astype(np.float32)  # bin centres over the window
    target = rng.standard_normal((batch, n_queries, 2)).astype(np.float32)
    return dict(unit=unit, type=typ, time=tim, mask=mask, query_time=qt, target=target)


def median_ms(fn, warmup, iters):
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(iters):
        t0 = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(ts)


# ---------------------------------------------------------------------------------------------- JAX


def jax_rows(name, inp, args):
    import dataclasses

    import jax
    import jax.numpy as jnp
    import optax
    from flax import nnx

    from brainvla_jax.align import mean_over_latents, multi_positive_contrastive_loss
    from brainvla_jax.baselines.poyo import POYOReadout, poyo_config
    from brainvla_jax.encoder import SpikeEncoder, count_params, encoder_config
    from brainvla_jax.train import EncoderTrainModel, TrainState, make_train_step

    md = "bfloat16" if args.dtype == "bf16" else "float32"
    dev = jax.devices()[0]
    put = lambda x: jax.device_put(jnp.asarray(x), dev)  # noqa: E731  committed: no silent recompiles
    tok = {k: put(inp[k]) for k in ("unit", "time", "type", "mask")}
    qt = put(inp["query_time"])
    Q = inp["query_time"].shape[0]
    tx = optax.adamw(1e-4, weight_decay=1e-4)

    if name in ("poyo-1.3m", "paper"):
        base = poyo_config(name if name == "poyo-1.3m" else "paper")
        enc = dataclasses.replace(base.encoder, n_units=args.units, matmul_dtype=md)
        cfg = dataclasses.replace(base, encoder=enc, out_dim=2, n_queries=Q)
        model = POYOReadout(cfg, nnx.Rngs(0))
        batch = dict(tok, target=put(inp["target"]))

        def loss_fn(m, b, key):
            pred = m(b["unit"], b["time"], b["type"], b["mask"], query_time=qt, dropout_key=key)
            return jnp.mean((pred - b["target"]) ** 2), {}

        def forward(m, b):
            return m(b["unit"], b["time"], b["type"], b["mask"], query_time=qt)
    elif name == "paper-encoder":
        enc = encoder_config("paper", n_units=args.units, matmul_dtype=md)
        model = EncoderTrainModel(SpikeEncoder(enc, nnx.Rngs(0)))
        B = inp["unit"].shape[0]
        rng = np.random.default_rng(1)
        batch = dict(tok, z_lang=put(rng.standard_normal((B, enc.out_dim)).astype(np.float32)),
                     instruction_ids=put(rng.integers(0, 8, B).astype(np.int32)))

        def loss_fn(m, b, key):
            z = m.encoder(b["unit"], b["time"], b["type"], b["mask"], dropout_key=key)
            return multi_positive_contrastive_loss(mean_over_latents(z), b["z_lang"], b["instruction_ids"],
                                                   m.logit_scale()), {}

        def forward(m, b):
            return m.encoder(b["unit"], b["time"], b["type"], b["mask"])
    else:
        raise ValueError(f"unknown config {name!r}; choose from poyo-1.3m, paper, paper-encoder.")

    n_params = count_params(model)
    state = jax.device_put(TrainState.create(model, tx, 0), dev)
    step = jax.jit(make_train_step(loss_fn), donate_argnums=0)
    fwd = jax.jit(lambda s, b: forward(s.model(), b))

    holder = {"state": state}

    def train_once():
        s, m = step(holder["state"], batch)
        jax.block_until_ready((s.params, m["loss"]))
        holder["state"] = s

    fwd_ms = median_ms(lambda: jax.block_until_ready(fwd(holder["state"], batch)), args.warmup, args.iters)
    train_ms = median_ms(train_once, args.warmup, args.iters)
    return dict(config=name, impl="ours (JAX)", dtype=args.dtype, params=n_params, forward_ms=fwd_ms,
                train_ms=train_ms, device=f"{dev.platform}:{getattr(dev, 'device_kind', '')}")


# ---------------------------------------------------------------------------------------------- torch


def import_torch_brain():
    if importlib.util.find_spec("ray") is None:
        sys.path.insert(0, os.path.join(HERE, "_stubs"))
    from torch_brain.models import POYO

    return POYO


def torch_rows(name, inp, args):
    import torch

    POYO = import_torch_brain()
    dev = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    Q = inp["query_time"].shape[0]
    if name == "poyo-1.3m":
        model = POYO(sequence_length=1.0, latent_step=0.125, num_latents_per_step=16, dim=64, depth=6, dim_head=64,
                     cross_heads=2, self_heads=8, dim_out=2)
        lat_idx = np.tile(np.arange(16), 8)
        lat_t = np.repeat((np.arange(8) + 0.5) * 0.125, 16)
    elif name == "paper":
        model = POYO(sequence_length=1.0, latent_step=1.0, num_latents_per_step=38, dim=256, depth=4, dim_head=64,
                     cross_heads=1, self_heads=8, dim_out=2, ffn_dropout=0.1, lin_dropout=0.1, t_min=1e-4, t_max=4.0)
        lat_idx = np.arange(38)
        lat_t = (np.arange(38) + 0.5) / 38
    else:
        return None
    model.unit_emb.initialize_vocab([str(i) for i in range(args.units)])
    model.session_emb.initialize_vocab(["session"])
    model = model.to(dev)
    B = inp["unit"].shape[0]
    T = lambda x, dt=None: torch.as_tensor(x, dtype=dt).to(dev)  # noqa: E731
    kw = dict(
        input_unit_index=T(inp["unit"] + 1, torch.long),  # index 0 is torch_brain's "NA" padding word
        input_timestamps=T(inp["time"], torch.float32),
        input_token_type=T(inp["type"], torch.long),
        input_mask=T(inp["mask"], torch.bool),
        latent_index=T(np.broadcast_to(lat_idx, (B, len(lat_idx))).copy(), torch.long),
        latent_timestamps=T(np.broadcast_to(lat_t, (B, len(lat_t))).astype(np.float32).copy(), torch.float32),
        session_index=T(np.ones(B), torch.long),
        output_timestamps=T(np.broadcast_to(inp["query_time"], (B, Q)).copy(), torch.float32),
    )
    target = T(inp["target"], torch.float32)
    n_params = sum(p.numel() for p in model.parameters())
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4, weight_decay=1e-4)
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    amp = (torch.autocast(device_type=dev.type, dtype=torch.bfloat16) if args.dtype == "bf16"
           else torch.autocast(device_type=dev.type, enabled=False))
    if dev.type == "cpu":
        torch.set_num_threads(os.cpu_count() or 1)

    def forward():
        model.eval()
        with torch.no_grad(), amp:
            model(**kw)
        sync()

    def train_once():
        model.train()
        opt.zero_grad(set_to_none=True)
        with amp:
            out = model(**kw)
            loss = torch.nn.functional.mse_loss(out.float(), target)
        loss.backward()
        opt.step()
        sync()

    fwd_ms = median_ms(forward, args.warmup, args.iters)
    train_ms = median_ms(train_once, args.warmup, args.iters)
    name_dev = torch.cuda.get_device_name(dev) if dev.type == "cuda" else platform.processor() or "cpu"
    return dict(config=name, impl="torch_brain 0.2.1", dtype=args.dtype, params=n_params, forward_ms=fwd_ms,
                train_ms=train_ms, device=f"{dev.type}:{name_dev}")


# ---------------------------------------------------------------------------------------------- parity


def _torch_poyo(name, POYO, n_units):
    if name == "poyo-1.3m":
        model = POYO(sequence_length=1.0, latent_step=0.125, num_latents_per_step=16, dim=64, depth=6, dim_head=64,
                     cross_heads=2, self_heads=8, dim_out=2)
    else:
        model = POYO(sequence_length=1.0, latent_step=1.0, num_latents_per_step=38, dim=256, depth=4, dim_head=64,
                     cross_heads=1, self_heads=8, dim_out=2, ffn_dropout=0.1, lin_dropout=0.1, t_min=1e-4, t_max=4.0)
    model.unit_emb.initialize_vocab([str(i) for i in range(n_units)])
    model.session_emb.initialize_vocab(["session"])
    return model


def load_torch_brain_weights(ours, sd):
    """Copy a torch_brain POYO ``state_dict`` (numpy values) into our ``POYOReadout`` (same config)."""
    import jax.numpy as jnp

    def lin(dst, key):
        dst.kernel[...] = jnp.asarray(sd[key + ".weight"].T)
        if dst.bias is not None:
            dst.bias[...] = jnp.asarray(sd[key + ".bias"])

    def ln(dst, key):
        dst.scale[...] = jnp.asarray(sd[key + ".weight"])
        dst.bias[...] = jnp.asarray(sd[key + ".bias"])

    def attn(dst, key, cross):
        ln(dst.norm, key + ".norm")
        if cross:
            ln(dst.norm_context, key + ".norm_context")
            lin(dst.to_q, key + ".to_q")
            lin(dst.to_kv, key + ".to_kv")
        else:
            lin(dst.to_qkv, key + ".to_qkv")
        lin(dst.to_out, key + ".to_out")

    def ffn(dst, key):
        ln(dst.norm, key + ".0")
        lin(dst.w_in, key + ".1.net.0")
        lin(dst.w_out, key + ".1.net.3")

    e = ours.encoder
    e.unit_emb[...] = jnp.asarray(sd["unit_emb.weight"][1:])  # drop torch_brain's "NA" row 0
    e.type_emb[...] = jnp.asarray(sd["token_type_emb.weight"][:3])
    e.latent_emb[...] = jnp.asarray(sd["latent_emb.weight"])
    ours.query_emb[...] = jnp.asarray(sd["session_emb.weight"][1])
    attn(e.enc_atn, "enc_atn", True)
    ffn(e.enc_ffn, "enc_ffn")
    for i, layer in enumerate(e.layers):
        attn(layer.attn, f"proc_layers.{i}.0", False)
        ffn(layer.ffn, f"proc_layers.{i}.1")
    attn(ours.dec_atn, "dec_atn", True)
    ffn(ours.dec_ffn, "dec_ffn")
    lin(ours.readout, "readout")


def parity(args):
    """Max |ours - torch_brain| / max |torch_brain| of the POYO forward, identical weights and inputs (fp32,
    eval). Reported twice: with our rotary frequencies (periods computed in float64, then rounded) and
    with torch_brain's (computed in float32, ~6e-7 relative off, which at omega ~ 6e4 rad/s shifts the
    fastest pairs' angles by ~1e-2 rad); the second isolates the architecture."""
    import contextlib

    import brainvla_jax.baselines.poyo as poyo_mod
    import brainvla_jax.encoder.model as model_mod
    import dataclasses

    import jax
    import torch
    from flax import nnx

    from brainvla_jax.baselines.poyo import POYOReadout, poyo_config

    POYO = import_torch_brain()
    inp = make_inputs(min(args.batch, 4), args.units, min(args.spikes, 300), args.queries, seed=3)
    out = {}
    for name in ("poyo-1.3m", "paper"):
        torch.manual_seed(0)
        tm = _torch_poyo(name, POYO, args.units).eval()
        with torch.no_grad():  # non-trivial LayerNorm/bias values so the copy is checked
            for n_, p_ in tm.named_parameters():
                if p_.ndim == 1:
                    p_.add_(0.1 * torch.randn_like(p_))
        base = poyo_config(name)
        cfg = dataclasses.replace(base, encoder=dataclasses.replace(base.encoder, n_units=args.units), out_dim=2,
                                  n_queries=len(inp["query_time"]))
        ours = POYOReadout(cfg, nnx.Rngs(0))
        load_torch_brain_weights(ours, {k: v.detach().numpy() for k, v in tm.state_dict().items()
                                        if isinstance(v, torch.Tensor)})
        B, Q = inp["unit"].shape[0], len(inp["query_time"])
        li, lt = cfg.encoder.latent_index(), cfg.encoder.latent_times()
        f = cfg.encoder.rotate_dim // 2
        torch_omega = tm.rotary_emb.omega.numpy()[:f].astype(np.float32).copy()
        with torch.no_grad():
            ref = tm(input_unit_index=torch.as_tensor(inp["unit"] + 1).long(),
                     input_timestamps=torch.as_tensor(inp["time"]), input_token_type=torch.as_tensor(inp["type"]).long(),
                     input_mask=torch.as_tensor(inp["mask"]),
                     latent_index=torch.as_tensor(np.broadcast_to(li, (B, len(li))).copy()).long(),
                     latent_timestamps=torch.as_tensor(np.broadcast_to(lt, (B, len(lt))).copy()),
                     session_index=torch.ones(B, dtype=torch.long),
                     output_timestamps=torch.as_tensor(np.broadcast_to(inp["query_time"], (B, Q)).copy())).numpy()

        @contextlib.contextmanager
        def omega_of_torch():
            saved = model_mod.rotary_omega, poyo_mod.rotary_omega
            model_mod.rotary_omega = poyo_mod.rotary_omega = lambda *a: torch_omega
            try:
                yield
            finally:
                model_mod.rotary_omega, poyo_mod.rotary_omega = saved

        for label, ctx in (("", contextlib.nullcontext), (" (torch_brain's omega)", omega_of_torch)):
            with ctx():
                got = np.asarray(jax.jit(lambda m, *a: m(*a[:4], query_time=a[4]))(
                    ours, inp["unit"], inp["time"], inp["type"], inp["mask"], inp["query_time"]))
            key = name + label
            out[key] = float(np.max(np.abs(got - ref)) / (np.max(np.abs(ref)) + 1e-12))
            print(f"parity {key}: max |ours - torch_brain| / max |torch_brain| = {out[key]:.2e}")
    return out


# ---------------------------------------------------------------------------------------------- main


def markdown(rows, args):
    lines = [f"Encoder benchmark: batch {args.batch}, {args.units} units, {args.spikes} spikes, "
             f"{args.queries} output queries, 1 s windows, median of {args.iters} ({args.dtype}).", "",
             "| config | impl | device | params | forward ms | train step ms | train windows/s | "
             "forward speed-up | train speed-up |",
             "|---|---|---|---:|---:|---:|---:|---:|---:|"]
    peer = {r["config"]: r for r in rows if r["impl"].startswith("torch_brain")}
    for r in rows:
        p = peer.get(r["config"])
        mine = p is not None and r is not p
        fs = f"{p['forward_ms'] / r['forward_ms']:.2f}x" if mine else ""
        ts = f"{p['train_ms'] / r['train_ms']:.2f}x" if mine else ""
        lines.append(f"| {r['config']} | {r['impl']} | {r['device']} | {r['params']:,} | {r['forward_ms']:.2f} | "
                     f"{r['train_ms']:.2f} | {args.batch / r['train_ms'] * 1e3:,.0f} | {fs} | {ts} |")
    return "\n".join(lines)


def main(argv=None):
    args = parse_args(argv)
    if args.parity:
        res = parity(args)
        if args.out:
            with open(args.out, "w") as f:
                json.dump({"parity": res}, f, indent=2)
        return res
    inp = make_inputs(args.batch, args.units, args.spikes, args.queries)
    rows = []
    for name in [c.strip() for c in args.configs.split(",") if c.strip()]:
        rows.append(jax_rows(name, inp, args))
        print(json.dumps(rows[-1], default=str), file=sys.stderr, flush=True)  # a time-out keeps the rows so far
        if not args.skip_torch and name != "paper-encoder":
            r = torch_rows(name, inp, args)
            if r is not None:
                rows.append(r)
                print(json.dumps(r, default=str), file=sys.stderr, flush=True)
    print(markdown(rows, args))
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"args": vars(args), "rows": rows}, f, indent=2)
    return rows


if __name__ == "__main__":
    main()
