"""Sweeps (issue 14): the spec, K cells in one vmapped program = the same cells one by one through the
single-model trainers, caching, the tidy table, and two jax.distributed processes = one process."""

import json
import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from brainvla_jax.sweep import Sweep, lstm_cells, read_table, run_sweep, trainers
from brainvla_jax.sweep import engine

# debug budgets: every cell trains a few steps with two evaluations (early stopping and best-state logic run)
POYO_FIXED = {"poyo_steps": 4, "poyo_eval_every": 2}
LSTM_FIXED = {"baseline_epochs": 2, "baseline_steps_per_epoch": 2}


def _sweep(store, variant, **kw):
    fixed = POYO_FIXED if variant == "poyo" else LSTM_FIXED
    return Sweep(store=str(store), dataset="m2", preset="debug-d2",
                 axes={"variant": [variant], "fraction": [0.5, 1.0], "seed": [0, 1]}, fixed=fixed, **kw)


# ------------------------------------------------------------------------------------------------------------
# the spec


def test_spec_validates_with_did_you_mean(tmp_path):
    with pytest.raises(ValueError, match="Did you mean 'lstm_hidden'"):
        Sweep(store="x.h5", dataset="m2", preset="debug-d2", axes={"lstm_hiden": [8, 16]})
    with pytest.raises(ValueError, match="Did you mean 'poyo'"):
        Sweep(store="x.h5", dataset="m2", preset="debug-d2", axes={"variant": ["poyyo"]})
    with pytest.raises(ValueError, match=r"fraction must be a number in \(0, 1\]"):
        Sweep(store="x.h5", dataset="m2", preset="debug-d2", axes={"fraction": [0.0]})
    with pytest.raises(ValueError, match="preset 'debug' is for dataset 'h1'"):
        Sweep(store="x.h5", dataset="m2", preset="debug")
    with pytest.raises(ValueError, match="invalid PipelineConfig"):
        Sweep(store="x.h5", dataset="m2", preset="debug-d2", axes={"stage_c_batch": [0]})
    p = tmp_path / "s.toml"
    p.write_text('store = "m2.h5"\ndataset = "m2"\npreset = "debug-d2"\nmax_epochs = 3\n')
    with pytest.raises(ValueError, match="unknown sweep spec key 'max_epochs'"):
        Sweep.from_toml(p)


def test_toml_cells_and_ids(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text(textwrap.dedent("""
        store = "m2.h5"
        dataset = "m2"
        preset = "debug-d2"
        [axes]
        variant = ["poyo", "lstm"]
        lstm_hidden = [8, 16]
        seed = [0, 1]
        [fixed]
        poyo_steps = 3
    """))
    s = Sweep.from_toml(p)
    assert s.store == str(tmp_path / "m2.h5")  # relative to the spec's folder
    cells = s.cells({"content_sha256": "abc"})
    assert len(cells) == 8 and cells[0].axes == {"variant": "poyo", "lstm_hidden": 8, "seed": 0}
    assert all(c.config.poyo_steps == 3 for c in cells)
    assert [c.config.lstm_hidden for c in cells[:4]] == [8, 8, 16, 16]
    assert len({c.id for c in cells}) == 8
    # the id is the resolved config's hash: same cell -> same id; another value, data or fixed field -> another
    again = Sweep.from_toml(p).cells({"content_sha256": "abc"})
    assert [c.id for c in again] == [c.id for c in cells]
    other_data = s.cells({"content_sha256": "xyz"})
    assert not {c.id for c in other_data} & {c.id for c in cells}
    changed = Sweep.from_dict({**_toml(p), "fixed": {"poyo_steps": 4}}, base_dir=tmp_path).cells({"content_sha256": "abc"})
    assert not {c.id for c in changed} & {c.id for c in cells}


def _toml(p):
    import tomllib

    return tomllib.loads(p.read_text())


# ------------------------------------------------------------------------------------------------------------
# THE KEY TEST: vmapped K cells == the same cells one by one through the existing single-model trainer


@pytest.fixture(scope="module")
def m2_store(debug_stores):
    from brainvla_jax.data.episodes import EpisodeStore

    st = EpisodeStore(debug_stores["m2"])
    yield st
    st.close()


def test_vmapped_poyo_equals_sequential_train_poyo(m2_store, cell_programs):
    """2 cells (other fraction, other seed) sharded over the test session's 8 CPU devices (padded) against
    baselines.poyo.train_poyo per cell. Sharing one PRNG key/initialisation across cells, applying one cell's
    samples or target scale to all makes it fail (losing a cell's early-stopping best state does not: on the
    debug store every evaluation improves, so the best state is the last — planted and measured 2026-12-22).
    The vmapped step compiles once: a shared batch whose length follows the step's union of rows recompiles
    (the GPU regression of docs/benchmarks.md)."""
    cells = _sweep(m2_store.path, "poyo").cells({})
    # (fraction 0.5, seed 0), (0.5, seed 1), (1.0, seed 1): the first two share a row at step 0 only (their
    # union has 11 rows, then 12), so a union-length batch would compile the step twice
    cells = [cells[0], cells[1], cells[3]]
    cfg = cells[0].config
    L = trainers.poyo_token_len(m2_store, cfg)
    states, data = trainers.poyo_fit_group(m2_store, cfg, cells, token_len=L)
    assert len(cell_programs) == 1 and cell_programs[0]._step._cache_size() == 1
    vb = data[0].val_batches[0]
    tok = [vb[k] for k in trainers.TOKEN_KEYS]
    outs = []
    for i, c in enumerate(cells):
        ref, ref_data = trainers.poyo_fit_sequential(m2_store, cfg, c.fraction, c.seed, token_len=L)
        np.testing.assert_array_equal(ref_data.scale, data[i].scale)
        a = np.asarray(ref(*tok))
        b = np.asarray(engine.unstack(states, i).model()(*tok))
        # rtol 1e-3: on a CPU without AVX-512 one cell ends 2.1e-4 (relative) from its sequential run after
        # training; distinct cells are 0.35-0.48 apart (absolute, outputs of size 0.1-0.35)
        np.testing.assert_allclose(b, a, rtol=1e-3, atol=1e-4 * np.abs(a).max())
        outs.append(a)
    # the cells really differ (so sharing a key or a batch across cells could not pass by accident)
    assert min(np.abs(outs[i] - outs[j]).max() for i, j in ((0, 1), (0, 2), (1, 2))) > 1e-3


def test_vmapped_lstm_equals_sequential_train_lstm(m2_store):
    from brainvla_jax.baselines import lstm

    cells = _sweep(m2_store.path, "lstm").cells({})
    cfg = cells[0].config
    d = lstm_cells.lstm_data(m2_store, cfg)
    params, graphdef, ym, ys = lstm_cells.lstm_fit_group(d, cfg, cells)
    counts = d.val[0][0]
    outs = []
    for i, c in enumerate(cells):
        ref = lstm_cells.lstm_fit_sequential(d, cfg, c.fraction, c.seed)
        got = lstm.LSTMState(params=engine.unstack(params, i), y_mean=ym[i], y_scale=ys[i], graphdef=graphdef,
                             cfg=ref.cfg)
        a, b = lstm.predict_lstm(ref, counts, d.norm), lstm.predict_lstm(got, counts, d.norm)
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-5 * np.abs(a).max())
        np.testing.assert_allclose(ys[i], np.asarray(ref.y_scale), rtol=1e-6)
        outs.append(a)
    assert min(np.abs(outs[i] - outs[j]).max() for i in range(4) for j in range(i)) > 1e-6


def test_vmapped_lstm_early_stopping_honours_min_delta_like_train_lstm(m2_store, monkeypatch):
    """With a min_delta no later epoch can beat, both the vmapped cells and ``train_lstm`` (the one training
    loop) keep the first epoch's parameters and stop after ``patience`` evaluations."""
    import dataclasses

    from brainvla_jax.baselines import lstm

    real = lstm_cells.lstm_config
    monkeypatch.setattr(lstm_cells, "lstm_config",
                        lambda cfg: dataclasses.replace(real(cfg), min_delta=1e6, patience=1, max_epochs=3))
    cells = _sweep(m2_store.path, "lstm").cells({})[:2]
    cfg = cells[0].config
    d = lstm_cells.lstm_data(m2_store, cfg)
    params, graphdef, ym, ys = lstm_cells.lstm_fit_group(d, cfg, cells)
    counts = d.val[0][0]
    for i, c in enumerate(cells):
        ref = lstm_cells.lstm_fit_sequential(d, cfg, c.fraction, c.seed)
        got = lstm.LSTMState(params=engine.unstack(params, i), y_mean=ym[i], y_scale=ys[i], graphdef=graphdef,
                             cfg=ref.cfg)
        np.testing.assert_allclose(lstm.predict_lstm(got, counts, d.norm), lstm.predict_lstm(ref, counts, d.norm),
                                   rtol=1e-4, atol=1e-6)
    # the control: with min_delta 0 the later epochs improve and are kept (so the check above can fail)
    monkeypatch.setattr(lstm_cells, "lstm_config", lambda cfg: dataclasses.replace(real(cfg), max_epochs=3))
    later, _, _, _ = lstm_cells.lstm_fit_group(d, cfg, cells)
    assert max(float(np.abs(a - b).max()) for a, b in zip(_leaves(params), _leaves(later))) > 1e-5


def _leaves(tree):
    import jax

    return [np.asarray(x) for x in jax.tree.leaves(tree)]


def test_unstack_reads_one_shard_without_a_cross_device_program():
    """``engine.unstack`` of a cell-sharded tree gives cell k's values on one device, copied from the shard that
    holds it (indexing the whole sharded array instead compiles a multi-device program with collectives, which
    aborted a 2-core suite run)."""
    import jax
    import jax.numpy as jnp

    mesh = engine.cell_mesh()
    assert mesh.devices.size == 8  # conftest's 8 virtual CPU devices
    prog_cells = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("cells"))
    tree = {"w": jax.device_put(jnp.arange(8 * 3.0).reshape(8, 3), prog_cells),
            "b": jax.device_put(jnp.arange(16.0).reshape(16, 1), prog_cells), "n": np.arange(8)}
    for k in (0, 5, 7):
        cell = engine.unstack(tree, k)
        np.testing.assert_array_equal(np.asarray(cell["w"]), np.arange(8 * 3.0).reshape(8, 3)[k])
        np.testing.assert_array_equal(np.asarray(cell["b"]), np.arange(16.0).reshape(16, 1)[k])
        assert cell["n"] == k
        assert len(cell["w"].sharding.device_set) == 1 and len(cell["b"].sharding.device_set) == 1


def test_early_stopping_rule_is_the_loops():
    """``engine.EarlyStopping`` = ``train.run.improves``: NaN never improves, min_delta is a margin, patience
    counts consecutive non-improving evaluations of active cells only."""
    stop = engine.EarlyStopping(2, patience=2, min_delta=0.1)
    active = np.array([True, True])
    assert stop.update([1.0, 1.0], 0, active).tolist() == [True, True]
    assert stop.update([0.95, float("nan")], 1, active).tolist() == [False, False]  # within min_delta; NaN
    assert stop.update([0.85, 0.5], 2, np.array([True, False])).tolist() == [True, False]  # cell 1 inactive
    assert stop.bad == [0, 1] and stop.best == [0.85, 1.0] and stop.best_step == [2, 0]
    stop.update([0.8, 0.95], 3, active)
    assert stop.stopped.tolist() == [False, True]
    stop.update([0.8, 0.9], 4, active)
    assert stop.stopped.tolist() == [True, True]


def test_vmapped_decode_equals_predict_lstm(m2_store):
    """The sweep's K-at-once test decoding equals baselines.lstm.predict_lstm per cell."""
    from brainvla_jax.baselines import lstm

    cells = _sweep(m2_store.path, "lstm").cells({})[:2]
    cfg = cells[0].config
    d = lstm_cells.lstm_data(m2_store, cfg)
    params, graphdef, ym, ys = lstm_cells.lstm_fit_group(d, cfg, cells)
    eps = trainers.test_episodes(m2_store, cfg)
    lc = lstm_cells.lstm_config(cfg)
    preds = lstm_cells.lstm_decode(m2_store, eps, cfg, d, graphdef, params, ym, ys, engine.cell_mesh())
    from brainvla_jax.stages import build

    assert cfg.baseline_norm == "train" and d.norm is not None
    for i in range(2):
        st = lstm.LSTMState(params=engine.unstack(params, i), y_mean=ym[i], y_scale=ys[i], graphdef=graphdef, cfg=lc)
        for s, p in preds[i].items():
            ref = lstm.predict_lstm(st, build.session_arrays(m2_store, s)["counts"], stats=d.norm)
            np.testing.assert_allclose(p, ref, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("norm", ["train", "calibration"])
def test_sweep_lstm_cell_equals_the_baselines_stage_lstm_row(m2_store, norm, monkeypatch):
    """A fraction-1 LSTM cell of a sweep predicts the test sessions exactly as the LSTM row of
    ``stages.baselines`` does with the same config: trained and decoded with the normalisation of
    ``baseline_norm`` (the causal pooled training statistics by default), never with each test session's own
    whole-session statistics."""
    import dataclasses

    from brainvla_jax.stages import baselines as stage
    from brainvla_jax.stages import build

    # two training sessions (the debug store has one, whose own statistics are the pooled ones): the
    # validation session trains too, so z-scoring each training session with its own statistics shows
    real = build.sessions_of
    monkeypatch.setattr(build, "sessions_of",
                        lambda st, split: real(st, "train") + real(st, "val") if split == "train" else real(st, split))
    assert len(build.sessions_of(m2_store, "train")) == 2

    sw = Sweep(store=str(m2_store.path), dataset="m2", preset="debug-d2", axes={"variant": ["lstm"], "seed": [0]},
               fixed={"baseline_epochs": 2, "baseline_steps_per_epoch": 40, "baseline_norm": norm})
    cell = sw.cells({})[0]
    cfg = cell.config
    assert cfg.baseline_norm == norm and cell.fraction == 1.0 and cell.seed == 0
    eps = trainers.test_episodes(m2_store, cfg)
    d = lstm_cells.lstm_data(m2_store, cfg)
    params, graphdef, ym, ys = lstm_cells.lstm_fit_group(d, cfg, [cell])
    got = lstm_cells.lstm_decode(m2_store, eps, cfg, d, graphdef, params, ym, ys, engine.cell_mesh())[0]
    arrays = {s: build.session_arrays(m2_store, s) for s in m2_store.sessions}
    tr = [arrays[s] for s in build.sessions_of(m2_store, "train")]
    va = [arrays[s] for s in build.sessions_of(m2_store, "val")]
    want = stage.lstm_decode(cfg, tr, va, {s: arrays[s]["counts"] for s in got}, progress=False)
    assert set(got) == set(want) and got
    for s in got:
        np.testing.assert_allclose(got[s], want[s], rtol=1e-4, atol=1e-5 * np.abs(want[s]).max())
    if norm != "train":
        return  # calibration statistics are close to whole-session ones on the stationary synthetic sessions
    # the control: the same cell z-scored with each test session's own statistics decodes differently
    own = lstm_cells.lstm_decode(m2_store, eps, dataclasses.replace(cfg, baseline_norm="session"), d, graphdef,
                                 params, ym, ys, engine.cell_mesh())[0]
    assert max(np.abs(own[s] - got[s]).max() for s in got) > 1e-3


# ------------------------------------------------------------------------------------------------------------
# run_sweep: the table, caching, recomputation of changed cells


def test_run_sweep_table_cache_and_changed_cell(m2_store, tmp_path, monkeypatch):
    from brainvla_jax.sweep import run as run_mod

    sw = Sweep(store=str(m2_store.path), dataset="m2", preset="debug-d2",
               axes={"variant": ["lstm"], "lstm_hidden": [8, 16], "seed": [0, 1]}, fixed=LSTM_FIXED)
    out = tmp_path / "sw"
    rows = run_sweep(sw, out, quiet=True)
    cells = sw.cells({"dataset": "m2", "content_sha256": m2_store.content_id})
    from brainvla_jax.stages import build

    sessions = build.sessions_of(m2_store, "test")
    assert len(rows) == len(cells) * len(sessions)
    table = read_table(out / "table.csv")
    assert [r["cell_id"] for r in table] == [r["cell_id"] for r in rows]
    assert set(table[0]) >= {"cell_id", "variant", "lstm_hidden", "seed", "fraction", "session", "r2", "sr"}
    assert all(np.isfinite(r["r2"]) and 0 <= r["sr"] <= 1 for r in table)
    assert {r["session"] for r in table} == set(sessions)
    assert (out / "r2_vs_lstm_hidden.png").exists()
    # re-run: every cell cached, nothing trains, same table
    trained = []
    real = run_mod.run_group_jax
    monkeypatch.setattr(run_mod, "run_group_jax", lambda store, cells, *a, **k: trained.append(
        [c.id for c in cells]) or real(store, cells, *a, **k))
    assert run_sweep(sw, out, quiet=True) == rows and trained == []
    # one changed axis value: exactly the two new cells train; the others are reused
    sw2 = Sweep(store=str(m2_store.path), dataset="m2", preset="debug-d2",
                axes={"variant": ["lstm"], "lstm_hidden": [8, 12], "seed": [0, 1]}, fixed=LSTM_FIXED)
    rows2 = run_sweep(sw2, out, quiet=True)
    assert len(trained) == 1 and len(trained[0]) == 2
    assert [r for r in rows2 if r["lstm_hidden"] == 8] == [r for r in rows if r["lstm_hidden"] == 8]
    # a cache file of another config under a cell's id is never used (recomputed instead)
    c0 = sw2.cells({"dataset": "m2", "content_sha256": m2_store.content_id})[0]
    f = out / "cells" / c0.id / "result.json"
    rec = json.loads(f.read_text())
    rec["key"]["seed"] = 99
    rec["rows"][0]["r2"] = 123.0
    f.write_text(json.dumps(rec))
    rows3 = run_sweep(sw2, out, quiet=True)
    assert len(trained) == 2 and trained[1] == [c0.id]
    assert all(r["r2"] != 123.0 for r in rows3)


def test_cells_cached_by_an_older_trainer_revision_are_recomputed(tmp_path, monkeypatch):
    """The LSTM cells cached before the causal-normalisation fix (their key without ``revision``) are not
    reused; cells of variants without a revision keep their ids."""
    from brainvla_jax.sweep import run as run_mod
    from brainvla_jax.sweep import spec

    kw = dict(store="x.h5", dataset="m2", preset="debug-d2", axes={"variant": ["lstm", "poyo"]})
    new = Sweep(**kw).cells({})
    assert new[0].key["revision"] == spec.TRAINER_REVISIONS["lstm"] >= 2 and "revision" not in new[1].key
    monkeypatch.setattr(spec, "TRAINER_REVISIONS", {})
    old = Sweep(**kw).cells({})
    assert old[0].id != new[0].id and old[1].id == new[1].id
    # an old-revision result written under the new cell's id (a hand-copied cache) is still not used
    p = run_mod._cell_file(tmp_path, new[0])
    p.parent.mkdir(parents=True)
    p.write_text(json.dumps({"key": old[0].key, "rows": [{"r2": 0.5}]}))
    assert run_mod.load_cached(tmp_path, new[0]) is None
    p.write_text(json.dumps({"key": json.loads(json.dumps(new[0].key)), "rows": [{"r2": 0.5}]}))
    assert run_mod.load_cached(tmp_path, new[0]) == [{"r2": 0.5}]


def test_finished_groups_stay_cached_when_a_later_group_fails(m2_store, tmp_path, monkeypatch):
    """Each group's cells are written as soon as the group is done: a crash in the second group (out of memory,
    a bug, Ctrl-C) loses nothing the first one trained, and the re-run trains only what is missing."""
    from brainvla_jax.sweep import run as run_mod

    sw = Sweep(store=str(m2_store.path), dataset="m2", preset="debug-d2",
               axes={"variant": ["lstm"], "lstm_hidden": [8, 16], "seed": [0, 1]}, fixed=LSTM_FIXED)
    calls = []

    def fake(store, cells, sr, mesh=None, progress=False):  # no training: rows that name their cell
        calls.append([c.id for c in cells])
        if len(calls) == 2:
            raise RuntimeError("the second group crashed")
        return {c.id: [dict(session="s", r2=0.25, sr=0.5, n_bins=3)] for c in cells}

    monkeypatch.setattr(run_mod, "run_group_jax", fake)
    out = tmp_path / "sw"
    with pytest.raises(RuntimeError, match="second group"):
        run_sweep(sw, out, quiet=True, plot=False)
    first, second = calls
    assert len(first) == len(second) == 2 and not set(first) & set(second)
    assert all((out / "cells" / i / "result.json").is_file() for i in first)
    assert not any((out / "cells" / i / "result.json").exists() for i in second)
    calls.append(None)  # the re-run's calls are 4th onward: none raises
    rows = run_sweep(sw, out, quiet=True, plot=False)
    assert calls[3:] == [second]  # only the crashed group trains again
    assert len(rows) == 4 and {r["r2"] for r in rows} == {0.25}


# ------------------------------------------------------------------------------------------------------------
# two jax.distributed CPU processes = one process


_WORKER = textwrap.dedent("""
    import os, sys, json
    import jax
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=sys.argv[1], num_processes=2, process_id=int(sys.argv[2]))
    from brainvla_jax.sweep import Sweep, run_sweep
    spec = json.loads(sys.argv[3])
    rows = run_sweep(Sweep(**spec), sys.argv[4], quiet=True, plot=False)
    print("ROWS", len(rows), jax.process_index(), len(jax.local_devices()), flush=True)
    jax.distributed.shutdown()
""")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_processes_give_the_single_process_table(m2_store, tmp_path):
    spec = dict(store=str(m2_store.path), dataset="m2", preset="debug-d2",
                axes={"variant": ["lstm"], "seed": [0, 1, 2]}, fixed=dict(LSTM_FIXED, lstm_hidden=8))
    single = run_sweep(Sweep(**spec), tmp_path / "one", quiet=True, plot=False)
    addr = f"127.0.0.1:{_free_port()}"
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]), JAX_PLATFORMS="cpu",
               XLA_FLAGS="--xla_force_host_platform_device_count=2")
    procs = [subprocess.Popen([sys.executable, "-c", _WORKER, addr, str(i), json.dumps(spec), str(tmp_path / "two")],
                              env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for i in range(2)]
    logs = [p.communicate(timeout=240)[0] for p in procs]
    assert all(p.returncode == 0 for p in procs), logs
    assert all(f"ROWS {len(single)} {i} 2" in log for i, log in enumerate(logs)), logs
    two = read_table(tmp_path / "two" / "table.csv")
    one = read_table(tmp_path / "one" / "table.csv")
    assert [r["cell_id"] for r in two] == [r["cell_id"] for r in one]
    for a, b in zip(one, two):
        assert a.keys() == b.keys()
        np.testing.assert_allclose(b["r2"], a["r2"], rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(b["sr"], a["sr"], atol=1e-9)


def test_cli_sweep_reports_spec_errors(tmp_path):
    from typer.testing import CliRunner

    from brainvla_jax.cli import app

    p = tmp_path / "s.toml"
    p.write_text('store = "m2.h5"\ndataset = "m2"\npreset = "debug-d2"\n[axes]\nvarient = ["lstm"]\n')
    r = CliRunner().invoke(app, ["sweep", "--spec", str(p), "--out", str(tmp_path / "o")])
    assert r.exit_code != 0 and "Did you mean 'variant'" in r.output, r.output


def test_poyo_cells_train_and_decode_with_the_spike_rate_normalisation(m2_store):
    """``spike_norm_s`` > 0 (the CPU presets): POYO's training and validation batches carry each window's
    ``unit_bias`` (the sampler's), and the sweep's decoder hands every test window its own
    ``windows.running_unit_bias`` — training and test see the same normalisation."""
    import dataclasses

    from brainvla_jax.config import get_pipeline
    from brainvla_jax.data import windows
    from brainvla_jax.stages.baselines import poyo_data

    cfg = dataclasses.replace(get_pipeline("debug-d2"), spike_norm_s=30.0)
    store = m2_store
    data = poyo_data(store, cfg)
    b = data.batch(0)
    assert b["unit_bias"].shape == (cfg.poyo_batch_size, store.n_units)
    assert all("unit_bias" in vb for vb in data.val_batches)
    assert "unit_bias" not in poyo_data(store, get_pipeline("debug-d2")).batch(0)
    eps = trainers.test_episodes(store, cfg)[:1]
    seen = []

    def forward(tok):
        seen.append(tok)
        return np.zeros((1, len(tok["unit"]), 1, 2), np.float32)

    trainers.poyo_decode(store, eps, forward, np.ones((1, 2), np.float32), chunk=16, spike_norm_s=30.0)
    e = store.episode(int(eps[0]))
    sp = store.session_spikes(e["session"])
    te = sp.bin_end[int(e["start_bin"]):int(e["start_bin"]) + 16]
    want = windows.running_unit_bias(sp.spike_times, sp.spike_units, store.n_units, te,
                                     windows.session_start(sp.bin_end), 30.0)
    np.testing.assert_array_equal(seen[0]["unit_bias"], want)
