"""Env steps/s and rendered observation frames/s against batch size, JAX (MJX + ray caster) vs the CPU
tools a user would pick instead (``mujoco.rollout`` multi-threaded + ``mujoco.Renderer``).

  GPU (full):  python benchmarks/env_bench.py --out bench_env.json
  CPU (quick): python benchmarks/env_bench.py --quick --out bench_env_cpu.json

What is timed (per scene D1/D2 and batch size B; best of --reps calls after a warm-up call that compiles;
inputs are committed device arrays so nothing recompiles):
  * JAX env: ``jit(vmap(step_chunk))`` over ``--queries`` chunks of 8 bins (one ``lax.scan``), in the
    ``kinematic`` mode (the paper's replay) and the ``actuated`` mode (``mjx.step`` with velocity
    servos); steps/s = B * 8 * queries / time.
  * JAX observations: ``observe`` (ray cast at 256x256, center crop 90 % area, resize to 224x224)
    vmapped over B worlds, ``--render-chunk`` worlds at a time (``lax.map``); frames/s = B / time.
  * CPU baseline, same scene and work: ``mujoco.rollout.rollout`` with all CPU threads stepping the
    same B worlds for the same number of bins with velocity controls (dynamics, like ``actuated``),
    and ``mujoco.Renderer`` (OpenGL via MUJOCO_GL, default egl) rendering the same number of frames
    directly at 224x224 (no crop/resize: a conservative baseline), capped at ``--baseline-max-frames``
    frames per point (the rate is what is reported).
  Ratios = JAX / CPU baseline. Prints a Markdown table; writes everything to ``--out`` (JSON).

On CPU keep B <= 128 (XLA:CPU deadlock of scan+vmap(mjx) at 256-512 on 2 cores, platform.md); the
script caps it unless ``--force-large-cpu``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from brainvla_jax.envs import d1_hand, d2_fingers, registry  # noqa: E402
from brainvla_jax.envs import render as R  # noqa: E402
from brainvla_jax.envs import render_params as RP  # noqa: E402
from brainvla_jax.envs import sim  # noqa: E402

CHUNK = 8


def _timeit(fn, reps):
    jax.block_until_ready(fn())  # compile + warm-up
    best = np.inf
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t0)
    return best


def _inits(scene, B, rng):
    if scene == "d1":
        src, tgt = d1_hand.board_locations()
        pose = rng.uniform(-0.2, 0.2, (B, 7)).astype(np.float32)
        item = src[rng.integers(0, 4, B)]
        target = tgt[rng.integers(0, 4, B)]
        return jax.vmap(d1_hand.make_init)(jnp.asarray(pose), jnp.asarray(item), jnp.asarray(target))
    x0 = rng.uniform(0, 1, (B, 2)).astype(np.float32)
    goal = rng.uniform(0, 1, (B, 2)).astype(np.float32)
    return jax.vmap(d2_fingers.make_init)(jnp.asarray(x0), jnp.asarray(goal))


def bench_jax(scene, B, queries, reps, render_chunk, dev, rng):
    out = {}
    D = 7 if scene == "d1" else 2
    actions = jax.device_put(jnp.asarray(rng.normal(0, 0.02, (B, queries, CHUNK, D)), jnp.float32), dev)
    for mode in ("kinematic", "actuated"):
        p = registry.make_params(scene, mode)
        states = jax.device_put(jax.jit(jax.vmap(registry.reset, in_axes=(None, 0)))(p, _inits(scene, B, rng)), dev)

        def run(p, s, a):
            def per_world(s, a):
                def q(s, ac):
                    s, _ = registry.step_chunk(p, s, ac)
                    return s, ()

                return jax.lax.scan(q, s, a)[0]

            return jax.vmap(per_world)(s, a)

        f = jax.jit(run)
        t = _timeit(lambda: f(p, states, actions), reps)
        out[f"steps_per_s_{mode}"] = B * CHUNK * queries / t
        if mode == "kinematic":
            rp = RP.scene_render_params(scene, "front")
            chunk = render_chunk if (render_chunk and B > render_chunk) else None

            def obs(p, rp, s):
                one = lambda x: sim.observe(sim.SimParams(env=p, render=rp), x)  # noqa: E731
                if chunk is None:
                    return jax.vmap(one)(s)
                return jax.lax.map(one, s, batch_size=chunk)

            g = jax.jit(obs)
            t = _timeit(lambda: g(p, rp, states), reps)
            out["obs_frames_per_s"] = B / t
    return out


def bench_cpu(scene, B, queries, max_frames, gl_ok):
    from mujoco import rollout

    m = d1_hand.mj_model() if scene == "d1" else d2_fingers.mj_model()
    nthread = os.cpu_count() or 1
    datas = [mujoco.MjData(m) for _ in range(nthread)]
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state0 = np.zeros((B, mujoco.mj_stateSize(m, spec)))
    for b in range(B):
        d.qpos[:] = rng.uniform(m.jnt_range[:, 0] * 0.5, m.jnt_range[:, 1] * 0.5)
        mujoco.mj_forward(m, d)
        mujoco.mj_getState(m, d, state0[b], spec)
    nstep = CHUNK * queries
    ctrl = rng.normal(0, 0.5, (B, nstep, m.nu))
    rollout.rollout(m, datas, state0[:1], ctrl[:1, :2])  # warm-up (thread pool)
    t0 = time.perf_counter()
    states, _ = rollout.rollout(m, datas, state0, ctrl)
    t_roll = time.perf_counter() - t0
    out = {"rollout_steps_per_s": B * nstep / t_roll, "rollout_threads": nthread}
    if gl_ok:
        n = min(B, max_frames)
        r = mujoco.Renderer(m, 224, 224)
        try:
            qadr = 1  # mjSTATE_FULLPHYSICS = (time, qpos, qvel, act, ...)
            frames = states[:n, -1, qadr : qadr + m.nq]
            r.update_scene(d, camera="front")
            r.render()
            t0 = time.perf_counter()
            for b in range(n):
                d.qpos[:] = frames[b]
                mujoco.mj_kinematics(m, d)
                mujoco.mj_camlight(m, d)
                r.update_scene(d, camera="front")
                r.render()
            out["renderer_frames_per_s"] = n / (time.perf_counter() - t0)
            out["renderer_frames_timed"] = n
        finally:
            r.close()
    return out


def _render_worker(args):
    """One process of the all-cores anchor: its own MjModel, MjData and mujoco.Renderer, n frames at 224²."""
    scene, qposes = args
    m = d1_hand.mj_model() if scene == "d1" else d2_fingers.mj_model()
    d = mujoco.MjData(m)
    r = mujoco.Renderer(m, 224, 224)
    try:
        r.update_scene(d, camera="front")
        r.render()  # context + first-frame costs stay out of the timing
        t0 = time.perf_counter()
        for q in qposes:
            d.qpos[:] = q
            mujoco.mj_kinematics(m, d)
            mujoco.mj_camlight(m, d)
            r.update_scene(d, camera="front")
            r.render()
        return len(qposes), time.perf_counter() - t0
    finally:
        r.close()


def bench_renderer_all_cores(scene, frames_per_proc, procs):
    """Aggregate 224² frames/s of ``procs`` processes, each with its own ``mujoco.Renderer`` (the anchor a user
    gets from every CPU core of the host). Aggregate = total frames / the slowest process's render time."""
    import multiprocessing as mp

    m = d1_hand.mj_model() if scene == "d1" else d2_fingers.mj_model()
    rng = np.random.default_rng(1)
    lo, hi = m.jnt_range[:, 0] * 0.5, m.jnt_range[:, 1] * 0.5
    work = []
    for _ in range(procs):
        q = np.zeros((frames_per_proc, m.nq))
        q[:, : len(lo)] = rng.uniform(lo, hi, (frames_per_proc, len(lo)))
        work.append((scene, q))
    with mp.get_context("spawn").Pool(procs) as pool:
        res = pool.map(_render_worker, work)
    n = sum(r[0] for r in res)
    return {"renderer_all_cores_frames_per_s": n / max(r[1] for r in res), "renderer_procs": procs}


def _gl_available():
    from brainvla_jax.envs import gl_backend

    return gl_backend.gl_status()  # the same probe as the library's GL backend (in its GL process)


def _fmt(x):
    if x is None or (isinstance(x, float) and not np.isfinite(x)):
        return "–"
    return f"{x:,.0f}" if x >= 100 else f"{x:.2f}"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small CPU run: batches 1, 16, 64; 2 queries; 2 reps")
    ap.add_argument("--batches", type=str, default=None, help="comma-separated batch sizes (default 1,8,64,512,4096)")
    ap.add_argument("--scenes", type=str, default="d1,d2")
    ap.add_argument("--queries", type=int, default=None, help="policy queries (chunks of 8 bins) per timed env call")
    ap.add_argument("--reps", type=int, default=None)
    ap.add_argument("--render-chunk", type=int, default=512, help="worlds per lax.map step when rendering")
    ap.add_argument("--baseline-max-frames", type=int, default=2048)
    ap.add_argument("--no-baseline", action="store_true")
    ap.add_argument("--renderer-procs", type=int, default=None,
                    help="processes for the all-cores mujoco.Renderer anchor (default: os.cpu_count(); 0 = skip)")
    ap.add_argument("--renderer-frames", type=int, default=400, help="frames per process for that anchor")
    ap.add_argument("--force-large-cpu", action="store_true", help="allow B > 128 on CPU (may deadlock)")
    ap.add_argument("--cache-dir", type=str, default=None, help="JAX persistent compilation cache")
    ap.add_argument("--out", type=str, default=None, help="JSON output path")
    args = ap.parse_args(argv)

    if args.cache_dir:
        jax.config.update("jax_compilation_cache_dir", args.cache_dir)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    dev = jax.devices()[0]
    on_cpu = dev.platform == "cpu"
    batches = [int(b) for b in (args.batches or ("1,16,64" if args.quick else "1,8,64,512,4096")).split(",")]
    if on_cpu and not args.force_large_cpu and max(batches) > 128:
        print("note: capping batch sizes at 128 on CPU (XLA:CPU scan+vmap deadlock, platform.md)", file=sys.stderr)
        batches = sorted({min(b, 128) for b in batches})
    queries = args.queries or (2 if args.quick else 8)
    reps = args.reps or (2 if args.quick else 5)
    gl_ok, gl_err = _gl_available()
    rng = np.random.default_rng(0)
    rows = []
    for scene in args.scenes.split(","):
        for B in batches:
            row = {"scene": scene, "batch": B}
            row.update(bench_jax(scene, B, queries, reps, args.render_chunk, dev, rng))
            if not args.no_baseline:
                row.update(bench_cpu(scene, B, queries, args.baseline_max_frames, gl_ok))
                row["ratio_steps_actuated"] = row["steps_per_s_actuated"] / row["rollout_steps_per_s"]
                row["ratio_steps_kinematic"] = row["steps_per_s_kinematic"] / row["rollout_steps_per_s"]
                if "renderer_frames_per_s" in row:
                    row["ratio_frames"] = row["obs_frames_per_s"] / row["renderer_frames_per_s"]
            rows.append(row)
            print(json.dumps(row), file=sys.stderr, flush=True)

    procs = os.cpu_count() if args.renderer_procs is None else args.renderer_procs
    allcores = {}
    if gl_ok and procs and not args.no_baseline:
        for scene in args.scenes.split(","):
            allcores[scene] = bench_renderer_all_cores(scene, args.renderer_frames, procs)
            best = max(r["obs_frames_per_s"] for r in rows if r["scene"] == scene)
            allcores[scene]["best_jax_obs_frames_per_s"] = best
            allcores[scene]["ratio"] = best / allcores[scene]["renderer_all_cores_frames_per_s"]
            print(json.dumps({"scene": scene, **allcores[scene]}), file=sys.stderr, flush=True)

    print(f"\nDevice: {dev.device_kind} ({dev.platform}); CPU threads for the baseline: {os.cpu_count()}; "
          f"{queries} queries x 8 bins per env call; obs = 256^2 ray cast -> crop 243 -> 224^2"
          + ("" if gl_ok else f"; mujoco.Renderer unavailable ({gl_err})"))
    print("\n| scene | B | JAX kinematic steps/s | JAX actuated steps/s | CPU rollout steps/s | ratio (actuated) "
          "| JAX obs frames/s (224²) | CPU Renderer frames/s (224²) | ratio |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['scene']} | {r['batch']} | {_fmt(r['steps_per_s_kinematic'])} | {_fmt(r['steps_per_s_actuated'])} "
              f"| {_fmt(r.get('rollout_steps_per_s'))} | {_fmt(r.get('ratio_steps_actuated'))} "
              f"| {_fmt(r['obs_frames_per_s'])} | {_fmt(r.get('renderer_frames_per_s'))} | {_fmt(r.get('ratio_frames'))} |")
    for scene, r in allcores.items():
        print(f"\n{scene}: mujoco.Renderer on {r['renderer_procs']} processes: "
              f"{r['renderer_all_cores_frames_per_s']:,.0f} frames/s (224²); best JAX obs "
              f"{r['best_jax_obs_frames_per_s']:,.0f} frames/s; ratio {r['ratio']:.2f}x")
    if args.out:
        meta = {
            "device": str(dev.device_kind),
            "platform": dev.platform,
            "cpu_count": os.cpu_count(),
            "python": platform.python_version(),
            "jax": jax.__version__,
            "mujoco": mujoco.__version__,
            "queries": queries,
            "reps": reps,
            "render_chunk": args.render_chunk,
            "gl": gl_ok or gl_err,
        }
        with open(args.out, "w") as f:
            json.dump({"meta": meta, "rows": rows, "renderer_all_cores": allcores}, f, indent=2)


if __name__ == "__main__":
    main()
