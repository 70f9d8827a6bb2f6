"""The binned Table 1 baselines as sweep cells (issue 13 on issue 14's machinery): K cells of NDT2-style, SPINT,
NDT3-style and NoMAD-inspired trained in one vmapped program give, cell by cell, the test-session predictions of
the same cells trained one by one through ``train_ndt2`` / ``train_spint`` / ``train_ndt3`` / ``train_nomad``;
the budget is ``baselines.train_and_decode``'s; ``run_sweep`` tabulates them."""

import jax
import numpy as np
import pytest

from brainvla_jax.sweep import Sweep, binned_cells, engine, read_table, run_sweep

# debug budgets: 3 epochs of 2 steps, patience 1, so early stopping can fire and the best state matters
FIXED = {"binned_baseline_epochs": 3, "baseline_steps_per_epoch": 2, "baseline_patience": 1}


@pytest.fixture(scope="module")
def m2_store(debug_stores):
    from brainvla_jax.data.episodes import EpisodeStore

    st = EpisodeStore(debug_stores["m2"])
    yield st
    st.close()


def _cells(store, name, **kw):
    sw = Sweep(store=str(store.path), dataset="m2", preset="debug-d2",
               axes={"variant": [name], "fraction": [0.5, 1.0], "seed": [0, 1]}, fixed=FIXED, **kw)
    c = sw.cells({})
    return [c[0], c[3]]  # (fraction 0.5, seed 0) and (1.0, seed 1): they differ in both


@pytest.mark.parametrize("name", ["ndt2", "spint", "ndt3", "nomad"])
def test_vmapped_binned_equals_sequential_trainer(m2_store, cell_programs, name):
    """Two cells (other fraction, other seed) in one program, sharded over 2 CPU devices, against the
    single-model trainer per cell, compared on the decoded test sessions (NoMAD: after the per-session
    alignment). Planted: one seed for every cell (init and step keys) or cell 0's batch rows for all each fail
    it (checked 2026-12-15 for NDT2-style; the shared rows also for SPINT). The vmapped step compiles once."""
    cells = _cells(m2_store, name)
    cfg = cells[0].config
    data = binned_cells.binned_data(m2_store, cfg)
    got = binned_cells.fit_decode_group(m2_store, cfg, cells, mesh=engine.cell_mesh(jax.local_devices()[:2]),
                                        data=data)
    assert len(cell_programs) == 1 and cell_programs[0]._step._cache_size() == 1
    outs = []
    for c, g in zip(cells, got):
        ref, _ = binned_cells.fit_sequential(name, data, cfg, c.fraction, c.seed)
        want = binned_cells.decode(name, ref, data, cfg, c.seed)
        assert set(g) == set(want) == set(data.test)
        for s in want:
            a, b = want[s], g[s]
            assert np.isfinite(a).any()
            np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-5 * np.nanmax(np.abs(a)))
        outs.append(np.concatenate([want[s] for s in sorted(want)]))
    # the cells really differ (sharing a seed or a batch across cells cannot pass by accident)
    assert np.nanmax(np.abs(outs[0] - outs[1])) > 1e-3 * np.nanmax(np.abs(outs[0]))


@pytest.mark.parametrize("preset", ["debug-d2", "tiny-d1", "paper-d2"])
def test_cell_budget_is_train_and_decodes(preset, monkeypatch):
    """The sweep cells train under the budget ``baselines.train_and_decode`` hands each model (seed 0 there)."""
    from brainvla_jax import baselines
    from brainvla_jax.baselines import ndt2, ndt3, nomad, spint
    from brainvla_jax.config import get_pipeline

    class Got(Exception):
        pass

    def capture(*a, **kw):
        raise Got(a[3] if len(a) > 3 else kw["budget"])

    assert set(binned_cells.VARIANTS) == set(baselines.BINNED_BASELINES)  # the `--which` names
    cfg = get_pipeline(preset)
    sess = [{"counts": np.zeros((40, 3)), "velocity": np.zeros((40, 2), np.float32), "mask": np.ones(40, bool)}]
    for name, mod in (("ndt2", ndt2), ("spint", spint), ("ndt3", ndt3), ("nomad", nomad)):
        monkeypatch.setattr(mod, f"train_{name}", capture)
        with pytest.raises(Got) as e:
            baselines.train_and_decode(name, cfg, sess, sess, {})
        assert e.value.args[0] == binned_cells.budget(name, cfg, seed=0), name


def test_run_sweep_binned_table(m2_store, tmp_path):
    """``run_sweep`` with the binned variants (one batched, CycleGAN+WF per cell): the tidy table, and its ndt2
    rows are the scores of the same cells trained one by one."""
    sw = Sweep(store=str(m2_store.path), dataset="m2", preset="debug-d2",
               axes={"variant": ["ndt2", "cyclegan"], "seed": [0, 1]}, fixed=FIXED)
    # 3 devices: the 2 ndt2 cells get an inactive padding cell
    rows = run_sweep(sw, tmp_path / "sw", quiet=True, plot=False, mesh=engine.cell_mesh(jax.local_devices()[:3]))
    from brainvla_jax.stages import build

    sessions = build.sessions_of(m2_store, "test")
    assert len(rows) == 4 * len(sessions)
    table = read_table(tmp_path / "sw" / "table.csv")
    assert [r["cell_id"] for r in table] == [r["cell_id"] for r in rows]
    assert {r["variant"] for r in table} == {"ndt2", "cyclegan"}
    assert all(np.isfinite(r["r2"]) and 0 <= r["sr"] <= 1 for r in table)
    ndt2 = [r["r2"] for r in table if r["variant"] == "ndt2"]
    assert ndt2[0] != ndt2[-1]  # the two seeds are two models
    # the seed-1 ndt2 cell's rows = that cell trained alone, decoded and scored (trainers.score_cell)
    from brainvla_jax.sweep import trainers

    c = [c for c in sw.cells({"dataset": "m2", "content_sha256": m2_store.content_id})
         if c.variant == "ndt2" and c.seed == 1][0]
    data = binned_cells.binned_data(m2_store, c.config)
    dec, _ = binned_cells.fit_sequential("ndt2", data, c.config, c.fraction, c.seed)
    want = trainers.score_cell(m2_store, trainers.test_episodes(m2_store, c.config),
                               binned_cells.decode("ndt2", dec, data, c.config, c.seed), True)
    got = [r for r in rows if r["cell_id"] == c.id]
    assert [r["session"] for r in got] == [w["session"] for w in want]
    np.testing.assert_allclose([r["r2"] for r in got], [w["r2"] for w in want], rtol=1e-4, atol=1e-6)
