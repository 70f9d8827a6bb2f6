"""Where one causal-rollout batch spends its time: rendering, physics, spike windows, encoder, policy.

Usage:
  python benchmarks/rollout_profile.py --store STORE.h5 [--batch 16] [--queries 8] [--encoder tiny]
         [--renderers jax,mujoco] [--reps 3] [--out profile.json]

Each stage of one query (the work the rollout's ``lax.scan`` body does) is jitted alone on the same batch and
timed (median of --reps after a compile call): ``render`` = the observation (kinematics + camlight + render +
crop/resize) of every world, ``physics`` = one 8-bin chunk of env steps, ``windows`` = on-device tokenisation of
the causal 1 s spike windows, ``encoder`` = the spike encoder on those tokens, ``policy`` = the pure-JAX MLP
policy. Per-query stage times × queries are compared with the whole jitted rollout (``make_jax_rollout``), so the
table also shows what fusing the stages into one scan saves or costs. ``--renderers`` profiles each observation
backend (``jax`` = the ray caster, ``mujoco`` = MuJoCo's OpenGL renderer through a host callback; envs/gl_backend.py),
and ``mujoco.Renderer`` alone on the same states gives the per-frame anchor.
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


def _time(fn, reps):
    import jax

    jax.block_until_ready(fn())  # compile
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def profile(store_path, batch, queries, encoder, renderer, reps):
    os.environ["BRAINVLA_RENDERER"] = renderer
    import jax
    import jax.numpy as jnp
    import numpy as np
    from flax import nnx

    from brainvla_jax import rollout
    from brainvla_jax import datasets
    from brainvla_jax.data.episodes import EpisodeStore
    from brainvla_jax.encoder.model import SpikeEncoder, encoder_config
    from brainvla_jax.policy import JaxMLPPolicy, Observation

    store = EpisodeStore(store_path)
    env = datasets.store_env(store)
    eps = [store.episode(int(k)) for k in store.episode_ids("test")]
    spikes = {s: store.session_spikes(s) for s in {e["session"] for e in eps}}
    sel = [eps[i % len(eps)] for i in range(batch)]
    b, maxsp = rollout.pack_episodes(sel, spikes, env.make_init)
    t_end = np.asarray(b.t_end)
    if t_end.shape[1] < queries:
        t_end = np.concatenate([t_end, t_end[:, -1:] + 0.16 * np.arange(1, queries - t_end.shape[1] + 1)[None]], 1)
    b = b.replace(t_end=t_end[:, :queries].astype(np.float32), length=np.full(batch, queries * 8, np.int32),
                  instruction_ids=np.zeros((batch, queries), np.int32))
    db = rollout.shard_batch(b, None)
    A = eps[0]["action"].shape[1]
    ecfg = encoder_config(encoder, out_dim=64 if encoder != "paper" else 4096)
    g, ep = nnx.split(SpikeEncoder(ecfg, nnx.Rngs(0)))
    encode = lambda p, u, t, ty, m: nnx.merge(g, p)(u, t, ty, m)  # noqa: E731
    pol = JaxMLPPolicy.create(ecfg.out_dim, A, A, store.stats, hidden=256)
    spec = rollout.RolloutSpec(env=env, n_units=store.n_units, max_spikes=maxsp)
    P = env.params
    state = jax.jit(lambda p, i: jax.vmap(lambda x: env.reset(p, x))(i))(P, db.init)
    q0 = jnp.int32(0)
    actions = jnp.zeros((batch, 8, A), jnp.float32)

    f_render = jax.jit(lambda p, s: jax.vmap(lambda x: env.observe(p, x))(s))
    f_physics = jax.jit(lambda p, s, a: jax.vmap(lambda x, y: env.step_chunk(p, x, y))(s, a))
    f_windows = jax.jit(lambda bb, q: rollout._tokens(spec, bb, q))
    tok = f_windows(db, q0)
    f_encoder = jax.jit(lambda p, t: encode(p, *t))
    lat = f_encoder(ep, tok)
    img = f_render(P, state)
    prop = jax.vmap(lambda x: env.proprio(P, x))(state)
    f_policy = jax.jit(lambda pp, o: pol.apply(pp, o))
    obs = Observation(image=img, proprio=prop, latents=lat, instruction_ids=db.instruction_ids[:, 0])

    stages = {
        "render": _time(lambda: f_render(P, state), reps),
        "physics": _time(lambda: f_physics(P, state, actions), reps),
        "windows": _time(lambda: f_windows(db, q0), reps),
        "encoder": _time(lambda: f_encoder(ep, tok), reps),
        "policy": _time(lambda: f_policy(pol.params, obs), reps),
    }
    full_fn = rollout.make_jax_rollout(spec, encode, lambda p, o, q: pol.apply(p, o))
    full = _time(lambda: full_fn(ep, pol.params, P, db), reps)
    return dict(renderer=renderer, batch=batch, queries=queries, encoder=encoder,
                per_query_s=stages, stages_total_s=sum(stages.values()) * queries, full_rollout_s=full,
                ms_per_frame_render=stages["render"] / batch * 1e3)


def renderer_anchor(store_path, batch, reps):
    """mujoco.Renderer alone: 256² frames of the same scene (one process), ms per frame."""
    import mujoco
    import numpy as np

    from brainvla_jax.data.episodes import EpisodeStore
    from brainvla_jax.envs import d1_hand, d2_fingers

    ds = EpisodeStore(store_path).dataset
    m = (d1_hand if ds == "h1" else d2_fingers).mj_model(0)
    d = mujoco.MjData(m)
    r = mujoco.Renderer(m, 256, 256)
    rng = np.random.default_rng(0)
    lo, hi = m.jnt_range[:, 0] * 0.5, m.jnt_range[:, 1] * 0.5
    ts = []
    for _ in range(reps + 1):
        t0 = time.perf_counter()
        for _ in range(batch):
            d.qpos[: len(lo)] = rng.uniform(lo, hi)
            mujoco.mj_kinematics(m, d)
            mujoco.mj_camlight(m, d)
            r.update_scene(d, camera="front")
            r.render()
        ts.append(time.perf_counter() - t0)
    r.close()
    return statistics.median(ts[1:]) / batch * 1e3


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--store", required=True)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--queries", type=int, default=8)
    ap.add_argument("--encoder", default="tiny")
    ap.add_argument("--renderers", default="jax,mujoco")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    import jax

    rows = [profile(a.store, a.batch, a.queries, a.encoder, r, a.reps) for r in a.renderers.split(",")]
    anchor = renderer_anchor(a.store, a.batch, a.reps)
    dev = jax.devices()[0]
    print(f"\ndevice {dev.device_kind} ({dev.platform}), {os.cpu_count()} CPU threads; batch {a.batch}, "
          f"{a.queries} queries x 8 bins, encoder {a.encoder}")
    print("\n| renderer | render | physics | windows | encoder | policy | sum × queries | whole rollout | "
          "render ms/frame | mujoco.Renderer ms/frame | ratio |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        s = r["per_query_s"]
        tot = sum(s.values())
        cells = " | ".join(f"{s[k]*1e3:.1f} ms ({100*s[k]/tot:.0f}%)" for k in
                           ("render", "physics", "windows", "encoder", "policy"))
        print(f"| {r['renderer']} | {cells} | {r['stages_total_s']:.2f} s | {r['full_rollout_s']:.2f} s | "
              f"{r['ms_per_frame_render']:.2f} | {anchor:.2f} | {anchor / r['ms_per_frame_render']:.2f} |")
    if a.out:
        Path(a.out).write_text(json.dumps(dict(device=dev.device_kind, rows=rows,
                                               mujoco_renderer_ms_per_frame=anchor), indent=1))


if __name__ == "__main__":
    main()
