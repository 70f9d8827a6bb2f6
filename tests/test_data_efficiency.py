"""The data-efficiency experiment (issue 14 item 3.2): the seeded fraction rule shared by every trainer, and a
debug-preset smoke run of ``experiments/data_efficiency.py`` that checks the fraction really reaches each trainer
(POYO and LSTM cells, BrainVLA's stage B and stage C), that the run fingerprints record it, that seeds draw
different subsets and that every cell is scored on the same test sessions."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from brainvla_jax.config import get_pipeline
from brainvla_jax.data import samples
from brainvla_jax.data.episodes import EpisodeStore
from brainvla_jax.sweep import Sweep, lstm_cells, read_table


def _train_eps(store) -> dict:
    sess = store.column("episodes", "session")
    eps = store.episode_ids("train")
    return {s.decode(): eps[sess[eps] == s] for s in np.unique(sess[eps])}


def _expected(store, fraction, seed) -> set:
    return {int(k) for s, e in _train_eps(store).items() for k in samples.keep_episodes(e, fraction, s, seed)}


def _sampler_eps(sp) -> set:
    return {int(k) for k in np.unique(sp.store.row_episode(sp.data.rows))}


def test_seeded_fraction_is_one_subset_per_seed_for_every_trainer(debug_stores):
    store = EpisodeStore(debug_stores["h1"])
    try:
        all_eps = {int(k) for e in _train_eps(store).values() for k in e}
        subsets = {}
        for seed in (0, 1, 2):
            want = _expected(store, 0.5, seed)
            assert 0 < len(want) < len(all_eps)
            poyo = samples.StoreSampler(store, "train", 4, require_instruction=False, fraction=0.5, subset_seed=seed)
            stage_bc = samples.StoreSampler(store, "train", 4, fraction=0.5, subset_seed=seed)
            d = lstm_cells.lstm_data(store, get_pipeline("debug"))
            lstm = set()
            for s, (_, _, m) in zip(d.train, d.train_sessions(0.5, seed)):
                lstm |= {int(k) for k in d.train_eps[s] if m[d.starts[k]:d.stops[k]].any()}
            assert _sampler_eps(poyo) == _sampler_eps(stage_bc) == lstm == want, seed
            subsets[seed] = frozenset(want)
        assert len(set(subsets.values())) > 1  # seeds draw different subsets
        first = samples.StoreSampler(store, "train", 4, require_instruction=False, fraction=0.5)
        assert _sampler_eps(first) == _expected(store, 0.5, None)  # the original rule without a seed
        full = samples.StoreSampler(store, "train", 4, require_instruction=False, fraction=1.0, subset_seed=3)
        assert _sampler_eps(full) == all_eps
    finally:
        store.close()
    # the sweep: seeded cells carry (and are keyed by) their subset seed below fraction 1 only
    kw = dict(store="x.h5", dataset="h1", preset="debug", axes={"fraction": [0.5, 1.0], "seed": [0, 1]})
    seeded, first = Sweep(subset="seeded", **kw).cells({}), Sweep(**kw).cells({})
    assert [c.subset_seed for c in seeded] == [0, 1, None, None]
    assert [c.key.get("subset_seed") for c in seeded] == [0, 1, None, None]
    assert [c.id for c in seeded][2:] == [c.id for c in first][2:] and seeded[0].id != first[0].id
    with pytest.raises(ValueError, match="Did you mean 'seeded'"):
        Sweep(subset="seded", **kw)
    # BrainVLA models (stage B/C take no seed): one per (config, fraction, subset); fraction 1 shares one
    from brainvla_jax.sweep.brainvla import model_key
    from brainvla_jax.train import rundir

    keys = [rundir.digest(model_key(c)) for c in seeded]
    assert keys[0] != keys[1] and keys[2] == keys[3] and len(set(keys)) == 3


@pytest.fixture
def spies(monkeypatch):
    """Every training StoreSampler below fraction 1 (POYO, stage B, stage C) and every LSTM fraction mask."""
    rec = {"sampler": [], "lstm": []}
    init = samples.StoreSampler.__init__

    def sampler_init(self, store, split, batch_size, *a, **kw):
        init(self, store, split, batch_size, *a, **kw)
        if split == "train" and kw.get("fraction", 1.0) < 1:
            rec["sampler"].append(dict(instr=kw.get("require_instruction", True), seed=kw.get("subset_seed"),
                                       eps=_sampler_eps(self)))

    mask = lstm_cells.fraction_mask

    def fraction_mask(arrays, starts, stops, fraction, *a, **kw):
        m = mask(arrays, starts, stops, fraction, *a, **kw)
        if fraction < 1:
            rec["lstm"].append(dict(seed=(a[1] if len(a) > 1 else kw.get("seed")),
                                    eps={int(k) for k in arrays["episodes"] if m[starts[k]:stops[k]].any()}))
        return m

    monkeypatch.setattr(samples.StoreSampler, "__init__", sampler_init)
    monkeypatch.setattr(lstm_cells, "fraction_mask", fraction_mask)
    return rec


@pytest.mark.slow
@pytest.mark.timeout(2400)  # stage B + C + rollouts of one BrainVLA model, two vmapped programs, D1 replays
def test_data_efficiency_debug(debug_stores, tmp_path, spies):
    """Fewest cells that test the wiring: fraction 0.5, POYO/LSTM seeds 0 and 1 (one program per method),
    one BrainVLA cell (seed 1: stage B + stage C + rollouts); the baselines' steps cut to 2 per epoch."""
    from experiments import data_efficiency

    out = tmp_path / "exp"
    summary = data_efficiency.main(["--preset", "debug", "--torch-threads", "1", "--quiet", "--out", str(out),
                                    "--store", str(debug_stores["h1"]), "--fractions", "0.5", "--seeds", "0,1",
                                    "--brainvla-seeds", "1", "--fixed", "baseline_steps_per_epoch=2",
                                    "--jax-cache", "none"])
    assert [(s["method"], s["fraction"], s["seeds"]) for s in summary] == \
        [("BrainVLA", 0.5, 1), ("POYO", 0.5, 2), ("RNN (LSTM)", 0.5, 2)]
    for s in summary:
        assert s["sessions"] >= 1 and math.isfinite(s["r2_mean"]) and 0 <= s["sr_mean"] <= 1 and s["r2_std"] >= 0, s
    rows = read_table(out / "data_efficiency" / "table.csv")
    assert len({r["cell_id"] for r in rows}) == 5
    # every cell is scored on the same test sessions (same sessions, same scored bins)
    by_cell: dict = {}
    for r in rows:
        by_cell.setdefault(r["cell_id"], set()).add((r["session"], r["n_bins"]))
    assert len({frozenset(v) for v in by_cell.values()}) == 1, by_cell
    for name in ("r2_vs_fraction.png", "sr_vs_fraction.png"):
        assert (out / "data_efficiency" / name).stat().st_size > 1000
    # each trainer saw exactly its seed's subset (never the unseeded rule); seeds 0 and 1 differ
    store = EpisodeStore(debug_stores["h1"])
    want = {s: _expected(store, 0.5, s) for s in (0, 1)}
    store.close()
    assert want[0] != want[1]
    for kind, recs, seeds in (("poyo", [r for r in spies["sampler"] if not r["instr"]], [0, 1]),
                              ("stage B/C", [r for r in spies["sampler"] if r["instr"]], [1]),
                              ("lstm", spies["lstm"], [0, 1])):
        assert sorted({r["seed"] for r in recs}, key=repr) == seeds, (kind, recs)
        for r in recs:  # the LSTM mask: the subset's episodes that hold eval-mask bins
            ok = r["eps"] == want[r["seed"]] if kind != "lstm" else bool(r["eps"]) and r["eps"] <= want[r["seed"]]
            assert ok, (kind, r)
    assert sum(r["instr"] for r in spies["sampler"]) >= 2  # stage B and stage C
    # BrainVLA: the stage B and stage C fingerprints record the fraction and the subset seed
    (model,) = (out / "h1" / "data_efficiency" / "brainvla" / "models").iterdir()
    fb = json.loads((model / "policy" / "run.json").read_text())["fingerprint"]["inputs"]
    fc = json.loads((model / "encoder" / "run.json").read_text())["fingerprint"]
    assert (fb["fraction"], fb.get("fraction_seed")) == (fc["fraction"], fc.get("fraction_seed")) == (0.5, 1)


def test_argument_errors(tmp_path):
    from experiments import data_efficiency as de

    base = ["--preset", "debug", "--out", str(tmp_path), "--jax-cache", "none"]
    with pytest.raises(ValueError, match="Did you mean 'brainvla'"):
        de.main(base + ["--methods", "brainvlaa,poyo"])
    with pytest.raises(ValueError, match="comma-separated numbers"):
        de.main(base + ["--fractions", "half"])
    with pytest.raises(ValueError, match="FIELD=VALUE"):
        de.main(base + ["--fixed", "poyo_steps"])
    assert de.parse_fixed("poyo_steps=200, lstm_hidden=8,baseline_steps_per_epoch=none") == \
        {"poyo_steps": 200, "lstm_hidden": 8, "baseline_steps_per_epoch": None}
