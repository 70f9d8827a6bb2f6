"""``PipelineConfig.stage_b_holds`` (issue 11, session 19; ours, the small-d1 preset): stage B also trains on the
holds that no task instruction covers (D1: each trial's leading Intertrial + Presentation bins) on the empty
instruction, and the oracle rollout of such a policy is given the empty instruction there instead of the trial's
first instruction. Measured in docs/method.md "Session 2026-12-24 (19)"."""

from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest

from brainvla_jax import datasets
from brainvla_jax.config import get_pipeline
from brainvla_jax.data import instructions as instr


def _hold_rows(store, split="train"):
    """Global rows of the split's scored bins that no instruction covers, and of the instructed ones."""
    eps = store.episode_ids(split)
    offs, lens = store.column("episodes", "offset")[eps], store.column("episodes", "length")[eps]
    rows = np.concatenate([np.arange(o, o + n) for o, n in zip(offs, lens)])
    ins, ev = store.column("bins", "instruction_id")[rows], store.column("bins", "eval_mask")[rows]
    return rows[(ins < 0) & ev], rows[(ins >= 0) & ev]


def test_stage_b_trains_on_the_holds_on_the_empty_instruction(debug_stores):
    """With ``stage_b_holds`` the D1 samples are every scored bin: the holds come with the empty instruction (not
    the table's last one, which a -1 index would give) and their own recorded actions, at about their share of
    the scored bins; without it no sample is a hold."""
    from brainvla_jax.data.episodes import EpisodeStore
    from brainvla_jax.stages.policy import stage_b_batches

    base = get_pipeline("debug")
    assert base.stage_b_holds is False and get_pipeline("tiny-d1").stage_b_holds is False
    assert get_pipeline("small-d1").stage_b_holds is True and get_pipeline("small-d2").stage_b_holds is False
    with EpisodeStore(debug_stores["h1"]) as store:
        holds, instructed = _hold_rows(store)
        assert len(holds) > 0
        share = len(holds) / (len(holds) + len(instructed))
        table = set(instr.instructions("h1"))
        got = {}
        for flag in (False, True):
            cfg = dataclasses.replace(base, stage_b_holds=flag, stage_b_pool=0)
            fn = stage_b_batches(store, 16, seed=4, cfg=cfg)
            got[flag] = [fn(step) for step in range(25)]
    for flag, batches in got.items():
        words = [w for b in batches for w in b["instructions"]]
        assert set(words) <= table | {""}
        empty = np.array([w == "" for w in words])
        if not flag:
            assert not empty.any()
            continue
        assert 0.4 * share < empty.mean() < 2.0 * share, (empty.mean(), share)
        acts = np.concatenate([b["actions"][:, 0] for b in batches])  # the chunk's first action: the hold's own
        assert np.abs(acts[empty]).max() < 0.01 < np.abs(acts[~empty]).max()


def test_a_non_boolean_holds_flag_is_refused():
    """``grid.py`` / ``--fixed`` strings must not reach the flag as a truthy "False"."""
    with pytest.raises(ValueError, match="stage_b_holds must be True or False"):
        dataclasses.replace(get_pipeline("debug"), stage_b_holds="False")


class _InstructionRecorder:
    """A host-called policy that records the instruction ids of every query and returns zeros (D1 actions)."""

    chunk, action_dim = 8, 7

    def __init__(self, empty_holds: bool):
        self.empty_holds, self.ids = empty_holds, []

    def infer(self, obs):
        self.ids.append(np.asarray(obs.instruction_ids))
        return np.zeros((obs.image.shape[0], self.chunk, self.action_dim), np.float32)


@pytest.mark.parametrize("empty_holds", [False, True])
def test_the_oracle_of_a_policy_trained_on_the_holds_is_given_the_empty_instruction_there(debug_stores, empty_holds):
    """The oracle rollout's instruction at each query (every 8th bin): the bin's own instruction inside the task
    segments; in the leading holds -1 (the empty instruction) for a policy with ``empty_holds``, else the trial's
    first instruction."""
    from brainvla_jax.data.episodes import EpisodeStore
    from brainvla_jax.stages import rollout as rollout_stage

    with EpisodeStore(debug_stores["h1"]) as store:
        k = int(store.episode_ids("test")[0])
        e = store.episode(k)
        rec = _InstructionRecorder(empty_holds)
        rollout_stage.causal_rollout(store, [k], rec, modalities=["full"], batch_size=1, progress=False,
                                     env=datasets.store_env(store, get_pipeline("debug")))
    ids = np.asarray(e["bin_instruction_id"])
    q = np.arange(0, int(e["length"]), 8)
    seen = np.concatenate([r.reshape(-1)[:1] for r in rec.ids])[:len(q)]
    lead = ids[q] < 0
    assert lead.sum() >= 2  # the debug trials open with holds spanning several queries
    np.testing.assert_array_equal(seen[~lead], ids[q][~lead])
    want = -1 if empty_holds else ids[ids >= 0][0]
    assert (seen[lead] == want).all(), seen[lead]


def test_the_loader_reads_whether_a_policy_trained_on_the_holds(debug_policy_m2, debug_stores, tmp_path):
    """``empty_holds`` of a loaded policy comes from its run record (absent field: False); the policy turns the
    id -1 into the empty instruction and still refuses ids outside its table."""
    from brainvla_jax.data.episodes import EpisodeStore
    from brainvla_jax.stages import policy as policy_stage

    d = tmp_path / "policy"
    shutil.copytree(debug_policy_m2, d, symlinks=True)
    assert policy_stage.trained_on_holds(d) is False
    rec = json.loads((d / "record.json").read_text())
    rec["config"]["inputs"]["preset"]["stage_b_holds"] = True
    (d / "record.json").write_text(json.dumps(rec))
    assert policy_stage.trained_on_holds(d) and policy_stage.trained_on_holds(d / "final")
    with EpisodeStore(debug_stores["m2"]) as store:
        old = policy_stage.load_trained_policy(debug_policy_m2, store)
        new = policy_stage.load_trained_policy(d, store)
    assert old.empty_holds is False and new.empty_holds is True
    table = instr.instructions("m2")
    assert new._instruction_strings(np.array([-1, 0, len(table) - 1])) == ["", table[0], table[-1]]
    for bad in (-2, len(table)):
        with pytest.raises(ValueError, match=rf"instruction ids \[{bad}\] outside the table"):
            new._instruction_strings(np.array([bad]))


def test_the_hold_report_splits_the_residual_between_the_holds_and_the_segments():
    """``benchmarks/method_stage_b/holds.py``'s arithmetic on two hand-made episodes: predictions exact on the
    instructed bins and off in the holds give R² 1 on the instructed bins, the whole residual to the holds, and R² 1
    again once the holds' predictions are zeroed (their recorded actions are 0); unscored bins count nowhere."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "method_stage_b" / "holds.py"
    spec = importlib.util.spec_from_file_location("holds_bench", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    rng = np.random.default_rng(0)
    eps, acts = [], np.zeros((2, 12, 2))
    for i in range(2):
        ids = np.array([-1] * 4 + [0] * 8)
        a = np.where(ids[:, None] >= 0, rng.normal(size=(12, 2)), 0.0)
        ev = np.ones(12, bool)
        ev[0] = False  # an unscored hold bin: its (wild) prediction must not count
        eps.append(dict(length=12, eval_mask=ev, action=a, bin_instruction_id=ids))
        acts[i] = a
        acts[i, :4] = 0.5
        acts[i, 0] = 99.0
    rep = mod.hold_report(eps, acts)
    assert rep["hold_share"] == pytest.approx(6 / 22)
    assert rep["r2_instructed"] == pytest.approx(1.0) and rep["r2_holds_zeroed"] == pytest.approx(1.0)
    assert rep["r2"] < 0.95 and rep["hold_residual_share"] == pytest.approx([1.0, 1.0])
