"""Run a :class:`~brainvla_jax.sweep.spec.Sweep`: cache check, groups of one program, training, evaluation,
the tidy table and the plot.

Output directory::

    DIR/sweep.json              the spec and the cells (id, axes) of the last run
    DIR/cells/<id>/result.json  one finished cell: {"key": <its full fingerprint>, "rows": [per test session]}
    DIR/table.csv (+ .parquet)  one row per cell x test session: cell_id, every axis, session, r2, sr, n_bins
    DIR/<metric>_vs_<axis>.png  the plot (:func:`brainvla_jax.report.plot_sweep`)

Caching: a cell whose ``result.json`` holds its exact key is reused; any other cell (new, changed, or its file
unreadable or of another key) is trained. The id is a hash of the key, so a changed config never overwrites or
reuses another config's result; the table holds only the current grid's cells.

Groups: the JAX cells whose configs are equal but for ``seed`` and ``fraction`` (and whose step budgets agree)
are one vmapped program (the binned baselines: :mod:`brainvla_jax.sweep.binned_cells`; ``cyclegan`` cells are
groups of one). Variants with a registered per-cell runner (:func:`register_runner`; e.g. the torch
stage B variants) run one cell at a time through it.

Several processes (``jax.distributed``): process 0 decides which cells are pending and broadcasts it; each
group's cells are dealt round-robin to the processes, each trains its share on its own devices; the rows are
gathered to process 0, which writes the cache, the table and the plot.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import os
import sys
import time
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np

from brainvla_jax import outputs
from brainvla_jax.sweep.spec import Cell, Sweep

#: variant -> runner(cell, store_path, cell_dir) -> [{"session", "r2", "sr", ...}] (one cell at a time).
RUNNERS: dict[str, Callable] = {}
#: Fields of a cell's config that vary inside one program (everything else splits groups).
IN_PROGRAM = ("seed", "fraction", "subset_seed")


def register_runner(variant: str, runner: Callable) -> None:
    """Plug a per-cell trainer in (e.g. torch stage B + stage C + rollout for a BrainVLA variant).

    ``runner(cell, store_path, cell_dir) -> list of per-test-session dicts`` with at least ``session`` and
    ``r2`` (``sr`` where it has one); the sweep caches, tabulates and plots them like the JAX cells. Add the
    variant's name to ``Sweep(variants=...)`` to let a spec use it."""
    RUNNERS[variant] = runner


def _log(msg: str, quiet: bool) -> None:
    if not quiet:
        print(f"[sweep] {msg}", file=sys.stderr, flush=True)


def _cell_file(out: Path, cell: Cell) -> Path:
    return out / "cells" / cell.id / "result.json"


def load_cached(out: Path, cell: Cell) -> list[dict] | None:
    """The cached rows of ``cell``, or None if absent or of another key (never another config's numbers)."""
    p = _cell_file(out, cell)
    try:
        rec = json.loads(p.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(rec, dict) or rec.get("key") != json.loads(json.dumps(cell.key)):
        return None
    return rec.get("rows")


def group_cells(cells: Sequence[Cell], plan: Callable[[Cell], tuple] | None = None) -> list[list[Cell]]:
    """Cells of one program: same variant and config (seed/fraction aside) and equal ``plan(cell)``."""
    groups: dict[str, list[Cell]] = {}
    from brainvla_jax.train import rundir

    for c in cells:
        key = {k: v for k, v in c.key.items() if k not in IN_PROGRAM}
        g = rundir.digest({"k": key, "plan": None if plan is None else plan(c)})
        groups.setdefault(g, []).append(c)
    return list(groups.values())


# ------------------------------------------------------------------------------------------------------------
# training + evaluation of one group (this process's share)


def run_group_jax(store, cells: Sequence[Cell], sr: bool, mesh=None, progress: bool = False) -> dict[str, list[dict]]:
    """Train and evaluate K cells of one group in one vmapped program: ``{cell.id: rows}`` (progress: a bar over
    the group's steps or epochs)."""
    from brainvla_jax.sweep import binned_cells, lstm_cells, mlp, trainers

    cfg = cells[0].config
    eps = trainers.test_episodes(store, cfg)
    variant = cells[0].variant
    mesh = mesh or _mesh()
    if variant == "poyo":
        L = trainers.poyo_token_len(store, cfg)
        states, data = trainers.poyo_fit_group(store, cfg, cells, mesh=mesh, token_len=L, progress=progress)
        scales = np.stack([d.scale for d in data] + [data[0].scale] * (_lead(states) - len(data)))
        preds = trainers.poyo_decode(store, eps, trainers.poyo_forward(states, mesh), scales,
                                     spike_norm_s=cfg.spike_norm_s)
    elif variant == "lstm":
        d = lstm_cells.lstm_data(store, cfg)
        params, graphdef, ym, ys = lstm_cells.lstm_fit_group(d, cfg, cells, mesh=mesh, progress=progress)
        preds = lstm_cells.lstm_decode(store, eps, cfg, d, graphdef, params, ym, ys, mesh)
    elif variant == "mlp":
        preds = mlp.fit_decode_group(store, cfg, cells, eps, mesh=mesh, progress=progress)
    elif variant in binned_cells.VARIANTS:
        preds = binned_cells.fit_decode_group(store, cfg, cells, mesh=mesh, progress=progress)
    else:
        raise ValueError(f"variant {variant!r} has no JAX trainer and no registered runner; register one with "
                         "brainvla_jax.sweep.run.register_runner.")
    return {c.id: trainers.score_cell(store, eps, preds[i], sr, method=c.id) for i, c in enumerate(cells)}


def _lead(tree) -> int:
    import jax

    return int(jax.tree.leaves(tree)[0].shape[0])


def _mesh():
    from brainvla_jax.sweep.engine import cell_mesh

    return cell_mesh()


def plan_of(store, cell: Cell, cache: dict) -> tuple:
    """The part of a cell's program shape that depends on its data (step budget, batch size)."""
    from brainvla_jax.sweep import binned_cells, lstm_cells, trainers

    if cell.variant in RUNNERS:
        return ("runner", cell.id)  # one cell at a time
    if cell.variant in ("poyo", "mlp"):
        return trainers.poyo_plan(store, cell.config, cell)
    if cell.variant == "lstm":
        key = lstm_cells.data_key(cell.config)
        if key not in cache:
            cache[key] = lstm_cells.lstm_data(store, cell.config)
        return lstm_cells.lstm_plan(cache[key], cell.config, cell)
    if cell.variant in binned_cells.VARIANTS:
        key = ("binned", cell.config.baseline_norm, cell.config.baseline_calib_bins)  # what binned_data reads
        if key not in cache:
            cache[key] = binned_cells.binned_data(store, cell.config)
        return binned_cells.plan(cell.variant, cache[key], cell.config, cell)
    return ()


# ------------------------------------------------------------------------------------------------------------
# multi-process helpers (no-ops with one process)


def _process() -> tuple[int, int]:
    import jax

    return jax.process_index(), jax.process_count()


def _broadcast_mask(mask: np.ndarray) -> np.ndarray:
    import jax

    if jax.process_count() == 1:
        return mask
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.broadcast_one_to_all(mask.astype(np.int32))).astype(bool)


def _gather_json(obj) -> list:
    """Every process's ``obj`` (JSON-able), in process order (one list on every process)."""
    import jax

    if jax.process_count() == 1:
        return [obj]
    from jax.experimental import multihost_utils

    raw = np.frombuffer(json.dumps(obj).encode(), np.uint8)
    n = np.asarray(multihost_utils.process_allgather(np.array([raw.size], np.int32)))
    buf = np.zeros(int(n.max()), np.uint8)
    buf[:raw.size] = raw
    allb = np.asarray(multihost_utils.process_allgather(buf))
    return [json.loads(bytes(allb[i, :int(n[i, 0] if n.ndim > 1 else n[i])]).decode()) for i in range(allb.shape[0])]


# ------------------------------------------------------------------------------------------------------------
# the table


def table_rows(cells: Sequence[Cell], results: Mapping[str, list[dict]], axes: Sequence[str]) -> list[dict]:
    """One dict per cell x test session: cell_id, every axis, variant/fraction/seed, then the metrics."""
    rows = []
    for c in cells:
        for r in results[c.id]:
            row = {"cell_id": c.id}
            row.update({a: c.axes[a] for a in axes})
            for k, v in (("variant", c.variant), ("fraction", c.fraction), ("seed", c.seed)):
                row.setdefault(k, v)
            row.update(r)
            rows.append(row)
    return rows


def write_table(rows: list[dict], out: Path) -> list[Path]:
    """``table.csv`` (always; floats written with repr) and ``table.parquet`` when pyarrow imports."""
    cols: list[str] = []
    for r in rows:
        cols += [k for k in r if k not in cols]
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(cols)
    for r in rows:
        w.writerow(["" if r.get(k) is None else (repr(r[k]) if isinstance(r[k], float) else r[k]) for k in cols])
    paths = [outputs.write_text(out / "table.csv", buf.getvalue(), "sweep table")]
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return paths
    with outputs.atomic_write(out / "table.parquet", "sweep table") as tmp:
        pq.write_table(pa.Table.from_pylist(rows), tmp)
    return paths + [out / "table.parquet"]


def read_table(path: str | os.PathLike) -> list[dict]:
    """``table.csv`` back as dicts (numbers parsed)."""
    def parse(v):
        for t in (int, float):
            try:
                return t(v)
            except ValueError:
                pass
        return v

    with open(path, newline="") as f:
        return [{k: parse(v) for k, v in r.items()} for r in csv.DictReader(f)]


# ------------------------------------------------------------------------------------------------------------
# the entry point


def run_sweep(sweep: Sweep, out: str | os.PathLike, *, quiet: bool = False, plot: bool = True,
              mesh=None) -> list[dict]:
    """Expand, train what is not cached, evaluate, write the table (+ plot); returns the table's rows
    (on every process; only process 0 writes)."""
    from brainvla_jax.data.episodes import EpisodeStore
    from brainvla_jax.train import rundir

    out = Path(out)
    pid, nproc = _process()
    store = EpisodeStore(sweep.store)
    if store.dataset != sweep.dataset:
        raise ValueError(f"the sweep is for dataset {sweep.dataset!r} but {sweep.store} holds {store.dataset!r}; "
                         "point store at an episode store of that dataset or change dataset.")
    cells = sweep.cells(rundir.store_identity(store))
    results: dict[str, list[dict]] = {}
    if pid == 0:
        for c in cells:
            rows = load_cached(out, c)
            if rows is not None:
                results[c.id] = rows
    pending_mask = _broadcast_mask(np.array([c.id not in results for c in cells]))
    pending = [c for c, p in zip(cells, pending_mask) if p]
    _log(f"{len(cells)} cells, {len(cells) - len(pending)} cached, {len(pending)} to train "
         f"({nproc} process{'es' if nproc > 1 else ''})", quiet or pid != 0)
    cache: dict = {}
    groups = group_cells(pending, lambda c: plan_of(store, c, cache))
    for g in groups:
        share = g[pid::nproc]
        mine: dict[str, list[dict]] = {}
        if share:
            t0 = time.perf_counter()
            if g[0].variant in RUNNERS:
                for c in share:
                    d = out / "cells" / c.id
                    d.mkdir(parents=True, exist_ok=True)
                    mine[c.id] = [dict(r) for r in RUNNERS[c.variant](c, sweep.store, d)]
            else:
                mine.update(run_group_jax(store, share, sweep.sr, mesh=mesh, progress=not quiet and pid == 0))
            _log(f"process {pid}: {g[0].variant} x {len(share)} cells in one program: "
                 f"{time.perf_counter() - t0:.1f} s", quiet)
        for part in _gather_json(mine):  # every process, every group (a collective with several processes)
            results.update(part)
        if pid == 0:  # cached as soon as its group is done: a later group's failure loses nothing finished
            for c in g:
                outputs.write_json(_cell_file(out, c), {"key": c.key, "axes": c.axes, "rows": results[c.id]},
                                   "sweep cell result")
    store.close()
    rows = table_rows(cells, results, list(sweep.axes))
    if pid == 0:
        outputs.write_json(out / "sweep.json", {"spec": dataclasses.asdict(sweep), "cells": [{"id": c.id, "axes": c.axes} for c in cells]},
                           "sweep record")
        write_table(rows, out)
        if plot:
            from brainvla_jax import report

            try:
                report.plot_sweep(rows, list(sweep.axes), out)
            except Exception as exc:  # plots never lose the numbers
                print(f"warning: sweep plot failed: {exc}", file=sys.stderr)
    return rows


def cli_main(spec: str | os.PathLike, out: str | os.PathLike) -> None:
    """``brainvla sweep --spec S --out DIR``: run the spec, print where the table is."""
    sw = Sweep.from_toml(spec)
    rows = run_sweep(sw, out)
    print(f"{len(rows)} rows -> {Path(out) / 'table.csv'}")
