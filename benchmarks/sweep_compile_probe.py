"""Where the vmapped sweep step's first call goes: tracing + lowering vs XLA compilation, for K POYO cells.

On the H100 (2026-12-21) the K = 4 vmapped POYO step's first call took 96 s against 9 s at K = 1, while the
lowered program is the same size for every K (nothing is unrolled per cell; CPU: 12.6 s vs 14.3 s). This
probe lowers the step that ``sweep.trainers.poyo_fit_group`` builds, for each K, and times ``lower`` and
``compile`` apart (no training step runs). Pass XLA's own diagnostics through the environment, e.g.

    XLA_FLAGS=--xla_gpu_print_compilation_stats TF_CPP_MIN_LOG_LEVEL=0 \\
      python benchmarks/sweep_compile_probe.py --ks 1,4 --store STORE.h5
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import re
import time


class _Lowered(Exception):
    pass


def probe(store_path: str, ks, preset: str = "debug-d2") -> list[dict]:
    import jax

    from brainvla_jax.config import get_pipeline
    from brainvla_jax.data.episodes import EpisodeStore
    from brainvla_jax.sweep import Sweep, engine, trainers

    store = EpisodeStore(store_path)
    fixed = {"poyo_steps": 1, "poyo_eval_every": 1}
    cfg = dataclasses.replace(get_pipeline(preset), **fixed)
    L = trainers.poyo_token_len(store, cfg)
    rows, step0 = [], engine.CellProgram.step
    try:
        for K in ks:
            cells = Sweep(store=store_path, dataset=store.dataset, preset=preset,
                          axes={"variant": ["poyo"], "seed": list(range(K))}, fixed=fixed).cells({})

            def lower_only(self, state, shared, per_cell, active, K=K):
                t = time.perf_counter()
                low = self._step.lower(state, self.put_shared(shared), self.put_cells(per_cell),
                                       self.put_cells(active))
                t_lower = time.perf_counter() - t
                txt = low.as_text()
                t = time.perf_counter()
                low.compile()
                t_compile = time.perf_counter() - t
                ops = collections.Counter(re.findall(r"(stablehlo\.[a-z_]+)", txt))
                rows.append(dict(K=K, lower_s=round(t_lower, 2), compile_s=round(t_compile, 2),
                                 stablehlo_lines=len(txt.splitlines()),
                                 ops={k: ops[k] for k in ("stablehlo.dot_general", "stablehlo.gather",
                                                          "stablehlo.scatter", "stablehlo.while")}))
                print(f"K={K:3d}  lower {t_lower:6.1f} s  compile {t_compile:7.1f} s  "
                      f"({len(txt.splitlines())} StableHLO lines)", flush=True)
                raise _Lowered

            engine.CellProgram.step = lower_only
            try:
                trainers.poyo_fit_group(store, cfg, cells, token_len=L)
            except _Lowered:
                pass
    finally:
        engine.CellProgram.step = step0
        store.close()
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ks", default="1,4")
    ap.add_argument("--store", required=True)
    ap.add_argument("--preset", default="debug-d2")
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    import jax

    rows = probe(a.store, [int(k) for k in a.ks.split(",")], a.preset)
    res = {"device": str(jax.devices()[0].device_kind), "rows": rows,
           "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
    if a.json:
        open(a.json, "w").write(json.dumps(res, indent=1))
    print(json.dumps(res))


if __name__ == "__main__":
    main()
