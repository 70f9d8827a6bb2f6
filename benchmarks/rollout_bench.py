"""Episodes/s of the full causal rollout (render + env + spike windows + encoder + pure-JAX policy).

Usage:
  python benchmarks/rollout_bench.py --store STORE.h5 [--batches 256,512,1024,2048,4096] [--queries 16]
         [--encoder tiny|paper] [--torch-policy tiny|paper --torch-batches 8,32,64] [--out results.json] [--quick]

The store's test episodes are replicated to each batch size and truncated/padded to ``--queries`` policy
queries (8 bins each), so every batch size does the same per-episode work. One jitted ``lax.scan`` per batch
size (compile time reported separately); the timed number is the median of ``--repeats`` runs.

Denominator: the CPU MuJoCo path a user would otherwise write, on the same machine and the same worlds:
``mujoco.rollout`` (multi-threaded C MuJoCo, kinematic replay of the same actions) + ``mujoco.Renderer``
(one frame per query and world, 256² then the same crop/resize) + the same policy calls (jitted JAX policy on
the default device), reported as physics+rendering time and as full-loop time.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--store", required=True)
    ap.add_argument("--batches", default="256,512,1024,2048,4096")
    ap.add_argument("--queries", type=int, default=16)
    ap.add_argument("--encoder", default="tiny")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--cpu-worlds", type=int, default=256, help="worlds for the CPU MuJoCo denominator")
    ap.add_argument("--torch-policy", default=None, choices=(None, "tiny", "paper"),
                    help="also time the rollout with the torch OpenVLA-OFT policy (random weights; paper = 7B bf16 on CUDA)")
    ap.add_argument("--torch-batches", default="8,32,64")
    ap.add_argument("--out", default=None)
    ap.add_argument("--quick", action="store_true", help="CPU smoke run: batches 8,16, 4 queries")
    a = ap.parse_args(argv)

    import jax
    import numpy as np
    from flax import nnx

    from brainvla_jax import rollout
    from brainvla_jax import datasets
    from brainvla_jax.data.episodes import EpisodeStore
    from brainvla_jax.encoder.model import SpikeEncoder, encoder_config
    from brainvla_jax.policy import JaxMLPPolicy

    if a.quick:
        a.batches, a.queries, a.repeats, a.cpu_worlds = "8,16", 4, 1, 8
    batches = [int(b) for b in a.batches.split(",")]
    store = EpisodeStore(a.store)
    env = datasets.store_env(store)
    eps = [store.episode(int(k)) for k in store.episode_ids("test")]
    spikes = {s: store.session_spikes(s) for s in {e["session"] for e in eps}}
    A = eps[0]["action"].shape[1]
    ecfg = encoder_config(a.encoder, out_dim=64 if a.encoder != "paper" else 4096)
    enc = SpikeEncoder(ecfg, nnx.Rngs(0))
    egraph, eparams = nnx.split(enc)

    def encode(p, unit, t, ty, m):
        return nnx.merge(egraph, p)(unit, t, ty, m)

    pol = JaxMLPPolicy.create(ecfg.out_dim, A, A, store.stats, hidden=256)

    def policy_apply(p, obs, q):
        return pol.apply(p, obs)

    dev = jax.devices()[0]
    print(f"device: {dev.device_kind} ({dev.platform}); jax {jax.__version__}; dataset {store.dataset}; "
          f"encoder {a.encoder}; {a.queries} queries x 8 bins per episode", flush=True)
    rows = []
    fn = None
    for B in batches:
        sel = [eps[i % len(eps)] for i in range(B)]
        batch, maxsp = rollout.pack_episodes(sel, spikes, env.make_init)
        # fixed number of queries for comparable per-episode work
        Q = a.queries
        t_end = np.asarray(batch.t_end)
        if t_end.shape[1] < Q:
            extra = t_end[:, -1:] + 0.16 * np.arange(1, Q - t_end.shape[1] + 1)[None]
            t_end = np.concatenate([t_end, extra], 1)
        batch = batch.replace(t_end=t_end[:, :Q].astype(np.float32), length=np.full(B, Q * 8, np.int32))
        spec = rollout.RolloutSpec(env=env, n_units=store.n_units, max_spikes=maxsp)
        fn = rollout.make_jax_rollout(spec, encode, policy_apply)
        db = rollout.shard_batch(batch, None)
        t0 = time.perf_counter()
        out = fn(eparams, pol.params, env.params, db)
        jax.block_until_ready(out)
        compile_s = time.perf_counter() - t0
        ts = []
        for _ in range(a.repeats):
            t0 = time.perf_counter()
            out = fn(eparams, pol.params, env.params, db)
            jax.block_until_ready(out)
            ts.append(time.perf_counter() - t0)
        med = statistics.median(ts)
        finite = bool(np.isfinite(np.asarray(out["action"])).all())
        row = dict(batch=B, queries=Q, seconds=med, compile_s=compile_s, episodes_per_s=B / med,
                   env_steps_per_s=B * Q * 8 / med, frames_per_s=B * Q / med, finite=finite, max_spikes=maxsp)
        rows.append(row)
        print(f"B={B:5d}  {med*1e3:9.1f} ms  {B/med:9.1f} episodes/s  {B*Q*8/med:11.0f} env steps/s  "
              f"{B*Q/med:9.0f} frames/s  (compile {compile_s:.1f} s)", flush=True)

    torch_rows = []
    if a.torch_policy:
        torch_rows = torch_policy_rollouts(a, store, env, eps, spikes, encode, eparams, ecfg)

    # ---- CPU MuJoCo denominator: mujoco.rollout + mujoco.Renderer + the same policy calls -----------------
    try:
        cpu = cpu_denominator(store, env, eps, a.cpu_worlds, a.queries, pol, encode, eparams, spikes)
    except Exception as exc:  # no OpenGL context: report ours alone
        print(f"CPU MuJoCo denominator not measured: {exc} (set MUJOCO_GL=egl or osmesa)")
        if a.out:
            Path(a.out).write_text(json.dumps(dict(device=dev.device_kind, rows=rows, cpu=None, torch_policy=torch_rows),
                                              indent=1))
        return
    print(f"CPU MuJoCo ({cpu['threads']} threads rollout + Renderer[{cpu['gl']}]): physics+render "
          f"{cpu['episodes_per_s_physics_render']:.1f} episodes/s, full loop {cpu['episodes_per_s_full']:.1f} "
          f"episodes/s at {a.cpu_worlds} worlds", flush=True)
    best = max(rows, key=lambda r: r["episodes_per_s"])
    print(f"ratio (ours full rollout at B={best['batch']} / CPU physics+render): "
          f"{best['episodes_per_s'] / cpu['episodes_per_s_physics_render']:.1f}x; "
          f"vs CPU full loop: {best['episodes_per_s'] / cpu['episodes_per_s_full']:.1f}x")
    print("\n| batch | ms / rollout | episodes/s | env steps/s | frames/s | compile s |\n|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['batch']} | {r['seconds']*1e3:.1f} | {r['episodes_per_s']:.1f} | {r['env_steps_per_s']:.0f} | "
              f"{r['frames_per_s']:.0f} | {r['compile_s']:.1f} |")
    if a.out:
        Path(a.out).write_text(json.dumps(dict(device=dev.device_kind, rows=rows, cpu=cpu, torch_policy=torch_rows),
                                          indent=1))


def torch_policy_rollouts(a, store, env, eps, spikes, encode, eparams, ecfg):
    """Episodes/s of the causal rollout with the torch VLA called between chunks (DLPack), per batch size.

    The encoder's out_dim must match the policy width: a fresh encoder of the requested preset is built with
    out_dim = the VLA hidden size. Speed does not depend on the (random) weight values.
    """
    import time as _t

    import jax
    import numpy as np
    import torch
    from flax import nnx

    import vla_bridge  # noqa: F401
    from brainvla_jax import rollout
    from brainvla_jax.encoder.model import SpikeEncoder, encoder_config
    from vla_bridge.config import get_config
    from vla_bridge.oft import build_policy, materialize_
    from vla_bridge.policy import TorchVLAPolicy
    from vla_bridge.tokenizer import build_tiny_tokenizer

    A = eps[0]["action"].shape[1]
    dev = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    vcfg = get_config(a.torch_policy, action_dim=A, proprio_dim=A)
    if a.torch_policy == "paper":
        if dev.type != "cuda":
            raise SystemExit("--torch-policy paper needs CUDA")
        model = materialize_(build_policy(vcfg, device="meta"), dev, dtype=torch.bfloat16)
    else:
        model = build_policy(vcfg, device=dev)
    pol = TorchVLAPolicy(model, build_tiny_tokenizer(), store.stats, instructions=None, image_crop="none")
    enc = SpikeEncoder(encoder_config(a.encoder, out_dim=vcfg.hidden_size), nnx.Rngs(0))
    g, p = nnx.split(enc)
    enc_fn = lambda pp, u, t, ty, m: nnx.merge(g, pp)(u, t, ty, m)  # noqa: E731
    rows = []
    for B in [int(b) for b in a.torch_batches.split(",")]:
        sel = [eps[i % len(eps)] for i in range(B)]
        batch, maxsp = rollout.pack_episodes(sel, spikes, env.make_init)
        Q = min(a.queries, batch.n_queries)
        batch = batch.replace(t_end=np.asarray(batch.t_end)[:, :Q], instruction_ids=np.asarray(batch.instruction_ids)[:, :Q])
        spec = rollout.RolloutSpec(env=env, n_units=store.n_units, max_spikes=maxsp)
        db = rollout.shard_batch(batch, None)
        run = rollout.make_policy_rollout(spec, enc_fn)  # jitted once; the timed call reuses the compiles
        run(pol, p, env.params, db)  # warm-up (compiles, cuDNN autotune)
        if dev.type == "cuda":
            torch.cuda.synchronize()
        t0 = _t.perf_counter()
        out = run(pol, p, env.params, db)
        jax.block_until_ready(out)
        if dev.type == "cuda":
            torch.cuda.synchronize()
        dt = _t.perf_counter() - t0
        rows.append(dict(batch=B, queries=Q, seconds=dt, episodes_per_s=B / dt, ms_per_query=dt / Q * 1e3))
        print(f"torch {a.torch_policy} policy B={B:4d}: {dt*1e3:8.1f} ms for {Q} queries  "
              f"({B/dt:.1f} episodes/s, {dt/Q*1e3:.1f} ms per batched query)", flush=True)
        del out
    return rows


def cpu_denominator(store, env, eps, worlds, Q, pol, encode, eparams, spikes):
    import jax
    import jax.numpy as jnp
    import mujoco
    import numpy as np
    from mujoco import rollout as mjr

    from brainvla_jax import rollout
    from brainvla_jax.envs import render

    m = env.scene.mj_model()
    d = mujoco.MjData(m)
    sel = [eps[i % len(eps)] for i in range(worlds)]
    nthread = os.cpu_count() or 1
    # physics: C MuJoCo rollout of Q*8 steps for every world (kinematic replay: qpos set per step, so
    # rollout with zero ctrl stands in for the integrator cost; we also time the mj_kinematics per state)
    init = np.zeros((worlds, mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_FULLPHYSICS)))
    for i in range(worlds):
        mujoco.mj_resetData(m, d)
        mujoco.mj_getState(m, d, init[i], mujoco.mjtState.mjSTATE_FULLPHYSICS)
    ctrl = np.zeros((worlds, Q * 8, m.nu))
    datas = [mujoco.MjData(m) for _ in range(nthread)]
    t0 = time.perf_counter()
    with mjr.Rollout(nthread=nthread) as r:
        r.rollout([m] * worlds, datas, init, ctrl)
    phys = time.perf_counter() - t0
    # rendering: one 256² frame per query and world + the crop/resize, with MuJoCo's renderer
    rend = mujoco.Renderer(m, 256, 256)
    qpos = np.stack([e["qpos"][0] for e in sel])
    mocap = np.stack([e["mocap_pos"][0] for e in sel])
    n_frames = worlds * Q
    t0 = time.perf_counter()
    frames = []
    for q in range(Q):
        for i in range(worlds):
            d.qpos[:] = qpos[i]
            d.mocap_pos[:] = mocap[i]
            mujoco.mj_kinematics(m, d)
            rend.update_scene(d, camera="front")
            frames.append(rend.render())
    rend_s = time.perf_counter() - t0
    rend.close()
    img = np.stack(frames[-worlds:])
    t0 = time.perf_counter()
    obs_img = np.asarray(render.observation_transform(img))
    transform_s = (time.perf_counter() - t0) * Q
    # policy calls (same jitted encoder + MLP on the default device), once per query
    batch, maxsp = rollout.pack_episodes(sel, spikes, env.make_init)
    from brainvla_jax.policy import Observation
    from brainvla_jax.data import windows

    @jax.jit
    def pol_call(p, ep, image, prop, st, su, ns, te):
        unit, t, ty, mk = jax.vmap(windows.window_tokens_jax, in_axes=(0, 0, 0, None, 0, None))(st, su, ns, store.n_units, te, maxsp)
        lat = encode(ep, unit, t, ty, mk)
        return pol.apply(p, Observation(image=image, proprio=prop, latents=lat))

    prop = jnp.asarray(np.stack([e["pose"][0] for e in sel]))
    args = (jnp.asarray(obs_img), prop, jnp.asarray(batch.spike_times), jnp.asarray(batch.spike_units),
            jnp.asarray(batch.n_spikes))
    jax.block_until_ready(pol_call(pol.params, eparams, *args, jnp.asarray(batch.t_end[:, 0])))
    t0 = time.perf_counter()
    for q in range(Q):
        out = pol_call(pol.params, eparams, *args, jnp.asarray(batch.t_end[:, min(q, batch.t_end.shape[1] - 1)]))
        np.asarray(out)  # host round trip, as the CPU loop needs the actions on the host
    pol_s = time.perf_counter() - t0
    pr = phys + rend_s + transform_s
    return dict(threads=nthread, gl=os.environ.get("MUJOCO_GL", "default"), worlds=worlds, queries=Q,
                physics_s=phys, render_s=rend_s, transform_s=transform_s, policy_s=pol_s,
                episodes_per_s_physics_render=worlds / pr, episodes_per_s_full=worlds / (pr + pol_s),
                frames_per_s=n_frames / rend_s)


if __name__ == "__main__":
    main()
