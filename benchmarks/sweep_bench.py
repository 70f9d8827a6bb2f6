"""Vmapped vs sequential training of K POYO cells (the spike encoder, velocity objective), same steps.

For each K: the K cells (seeds 0..K-1, same config) trained once as one vmapped, sharded program
(``sweep.trainers.poyo_fit_group``) and once one after another through the single-model trainer
(``baselines.poyo.train_poyo``, what running K separate jobs does). Wall times include each arm's
compilation and host-side batching (the real data path: ``StoreSampler`` token windows of a debug store).
Device-agnostic (the default JAX backend; several local devices shard the cell axis); JSON out.

``--variant ndt2|spint|ndt3|nomad``: the same for a binned Table 1 baseline's source training
(``sweep.binned_cells.fit_group`` vs ``fit_sequential`` = ``train_ndt2`` etc.; one epoch of ``--steps``
steps (at most 50) and one validation evaluation; the sessions are prepared once, outside both timings).

    python benchmarks/sweep_bench.py --ks 1,4,8 --steps 30 --json /tmp/sweep_bench.json
    python benchmarks/sweep_bench.py --variant ndt2 --ks 4 --steps 20
    python benchmarks/sweep_bench.py --ks 16,64 --steps 10 --seq-cells 4   # sequential arm timed on 4 cells, scaled
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import tempfile
import time
import warnings
from pathlib import Path


def _store(path: str | None) -> str:
    if path:
        return path
    from brainvla_jax.stages import build
    from brainvla_jax.data import synthetic

    root = Path(tempfile.mkdtemp(prefix="sweep_bench_"))
    synthetic.write_synthetic(root / "data", preset="debug", datasets=("m2",), progress=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return str(build.build_store(root / "data", "m2", root / "m2.h5", progress=False))


def _arms(variant: str, store, base, steps: int):
    """(fixed fields, warm-up fixed fields, vmapped arm fn(cells), sequential arm fn(cells)) of one variant."""
    import jax
    from flax import nnx

    from brainvla_jax.sweep import binned_cells, trainers

    if variant == "poyo":
        fixed = {"poyo_steps": steps, "poyo_eval_every": steps}
        L = trainers.poyo_token_len(store, dataclasses.replace(base, **fixed))

        def vm(cells):
            st, _ = trainers.poyo_fit_group(store, cells[0].config, cells, token_len=L)
            jax.block_until_ready(st)

        def seq(cells):
            for c in cells:
                m, _ = trainers.poyo_fit_sequential(store, c.config, c.fraction, c.seed, token_len=L)
                jax.block_until_ready(jax.tree.leaves(m))

        return fixed, {"poyo_steps": 1, "poyo_eval_every": 1}, vm, seq
    if steps > 50:
        raise ValueError(f"--steps for a binned variant is one epoch, at most 50 steps; got {steps}.")
    fixed = {"binned_baseline_epochs": 1, "baseline_steps_per_epoch": steps}
    data = binned_cells.binned_data(store, dataclasses.replace(base, **fixed))

    def vm(cells):
        st, _, _ = binned_cells.fit_group(variant, data, cells[0].config, cells)
        jax.block_until_ready(st)

    def seq(cells):
        for c in cells:
            dec, _ = binned_cells.fit_sequential(variant, data, c.config, c.fraction, c.seed)
            jax.block_until_ready(jax.tree.leaves(nnx.state(dec.model)))

    return fixed, {"binned_baseline_epochs": 1, "baseline_steps_per_epoch": 1}, vm, seq


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ks", default="1,4,8", help="comma-separated numbers of cells")
    ap.add_argument("--steps", type=int, default=30, help="training steps per cell (one evaluation at the end)")
    ap.add_argument("--preset", default="debug-d2", help="pipeline preset (its encoder preset sizes the model)")
    ap.add_argument("--store", default=None, help="episode store (default: a fresh synthetic debug M2 store)")
    ap.add_argument("--json", default=None, help="write the results here")
    ap.add_argument("--variant", default="poyo", choices=("poyo", "ndt2", "spint", "ndt3", "nomad"),
                    help="which trainer's cells (default: POYO)")
    ap.add_argument("--seq-cells", type=int, default=None,
                    help="time the sequential arm on at most this many of the K cells and scale its time to K "
                         "(each sequential cell is the same program on other seeds; the row records both the "
                         "measured cells and the scaled time). Default: all K")
    a = ap.parse_args(argv)
    if a.seq_cells is not None and a.seq_cells < 1:
        ap.error(f"--seq-cells must be >= 1, got {a.seq_cells}")
    import jax

    from brainvla_jax.config import get_pipeline
    from brainvla_jax.data.episodes import EpisodeStore
    from brainvla_jax.sweep import Sweep, engine

    store_path = _store(a.store)
    store = EpisodeStore(store_path)
    base = get_pipeline(a.preset)
    fixed, warm_fixed, vm_fn, seq_fn = _arms(a.variant, store, base, a.steps)
    res = {"device": str(jax.devices()[0].device_kind), "backend": jax.default_backend(), "variant": a.variant,
           "n_devices": len(jax.local_devices()), "steps": a.steps, "preset": a.preset,
           "load_average": os.getloadavg(), "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "runs": []}
    # untimed warm-up of both arms (one cell, one step): imports, samplers and first-use costs are not
    # billed to whichever arm happens to run first
    wc = Sweep(store=store_path, dataset=store.dataset, preset=a.preset, axes={"variant": [a.variant], "seed": [0]},
               fixed=warm_fixed).cells({})
    vm_fn(wc)
    seq_fn(wc)
    # the vmapped arm's step calls, timed one by one (blocking): the first holds the compilation, the rest
    # are the steady state; the program's compile count says whether a shape changed between steps
    calls, progs = [], []
    step0 = engine.CellProgram.step

    def timed_step(self, *args):
        t = time.perf_counter()
        out = step0(self, *args)
        jax.block_until_ready(out)
        calls.append(time.perf_counter() - t)
        if self not in progs:
            progs.append(self)
        return out

    for K in [int(k) for k in a.ks.split(",")]:
        sw = Sweep(store=store_path, dataset=store.dataset, preset=a.preset,
                   axes={"variant": [a.variant], "seed": list(range(K))}, fixed=fixed)
        cells = sw.cells({})
        calls.clear(), progs.clear()
        engine.CellProgram.step = timed_step
        t0 = time.perf_counter()
        try:
            vm_fn(cells)
        finally:
            engine.CellProgram.step = step0
        t_vm = time.perf_counter() - t0
        steady = sorted(calls[1:]) or [float("nan")]
        split = dict(vmapped_first_step_s=round(calls[0], 3), vmapped_step_ms_median=round(1e3 * steady[len(steady) // 2], 2),
                     vmapped_steps_s=round(sum(calls[1:]), 3), vmapped_compiles=progs[0]._step._cache_size())
        n_seq = K if a.seq_cells is None else min(K, a.seq_cells)
        t0 = time.perf_counter()
        seq_fn(cells[:n_seq])
        t_seq_measured = time.perf_counter() - t0
        t_seq = t_seq_measured * K / n_seq
        if n_seq < K:
            split.update(sequential_cells_measured=n_seq, sequential_measured_s=round(t_seq_measured, 2),
                         sequential_scaled=True)
        row = dict(K=K, vmapped_s=round(t_vm, 2), sequential_s=round(t_seq, 2), speedup=round(t_seq / t_vm, 2),
                   vmapped_cell_steps_per_s=round(K * a.steps / t_vm, 2),
                   sequential_cell_steps_per_s=round(K * a.steps / t_seq, 2), **split)
        res["runs"].append(row)
        print(f"K={K:3d}  vmapped {t_vm:7.1f} s (first step {split['vmapped_first_step_s']:.1f} s, then "
              f"{split['vmapped_step_ms_median']:.1f} ms/step, {split['vmapped_compiles']} compile(s))  "
              f"sequential {t_seq:7.1f} s{'' if n_seq == K else f' (scaled from {n_seq} cells)'}  "
              f"speed-up x{t_seq / t_vm:.2f}", flush=True)
    res["load_average_end"] = os.getloadavg()
    store.close()
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1))
    print(json.dumps(res))
    return res


if __name__ == "__main__":
    main()
