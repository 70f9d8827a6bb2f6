"""Pipeline stages on the debug preset: stage C resumes exactly, errors are clear."""

import dataclasses
import json

import jax
import numpy as np
import pytest

from brainvla_jax import pipeline
from brainvla_jax.stages import encoder as encoder_stage
from brainvla_jax.stages import policy as policy_stage
from brainvla_jax.stages import rollout as rollout_stage
from brainvla_jax.config import get_pipeline


@pytest.fixture(scope="module")
def policy_dir(debug_policy_m2):
    return debug_policy_m2  # conftest: trained once per session, shared with test_stage_c


def _params(run_dir, cfg, store_path):
    from brainvla_jax.data.episodes import EpisodeStore

    with EpisodeStore(store_path) as s:
        _, params = encoder_stage.load_encoder(run_dir, cfg, s)
    return jax.tree.leaves(params)


def test_stage_c_resume_is_identical(debug_stores, policy_dir, tmp_path):
    cfg = dataclasses.replace(get_pipeline("debug-d2"), ckpt_every=2)
    store = debug_stores["m2"]
    straight = encoder_stage.stage_c(cfg, store, tmp_path / "a", policy_dir, steps=4, progress=False)
    encoder_stage.stage_c(cfg, store, tmp_path / "b", policy_dir, steps=2, progress=False)
    resumed = encoder_stage.stage_c(cfg, store, tmp_path / "b", policy_dir, steps=4, resume=True, progress=False)
    assert straight["loss"] == pytest.approx(resumed["loss"], rel=1e-6)
    for a, b in zip(_params(tmp_path / "a", cfg, store), _params(tmp_path / "b", cfg, store)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-7)
    rows = (tmp_path / "b" / "log.csv").read_text().strip().splitlines()
    assert [r.split(",")[0] for r in rows[1:]] == ["1", "2", "3", "4"]  # no duplicated rows after resume


def test_stage_c_alignment_only_and_errors(debug_stores, policy_dir, tmp_path):
    cfg = get_pipeline("debug-d2")
    r = encoder_stage.stage_c(cfg, debug_stores["m2"], tmp_path / "al", policy_dir, objective="align", steps=2,
                         progress=False)
    assert np.isfinite(r["align_loss"]) and np.isnan(r["action_loss"])
    with pytest.raises(ValueError, match="needs --policy"):
        encoder_stage.train_encoder(cfg, store=debug_stores["m2"], out=tmp_path / "x", objective="both")
    with pytest.raises(ValueError, match="needs --store"):
        encoder_stage.train_encoder(cfg, store=None, out=tmp_path / "y", objective="align")


def test_paper_policy_needs_a_local_checkpoint(debug_stores, tmp_path):
    cfg = get_pipeline("paper-d2")
    with pytest.raises(ValueError, match="needs --base"):
        policy_stage.train_policy(cfg, debug_stores["m2"], tmp_path / "p", steps=1, progress=False)


def test_oracle_and_brain_rollout_reports(debug_stores, policy_dir, tmp_path):
    cfg = dataclasses.replace(get_pipeline("debug-d2"), max_test_episodes=2, rollout_batch=4)
    store = debug_stores["m2"]
    encoder_stage.stage_c(cfg, store, tmp_path / "enc", policy_dir, steps=1, progress=False)
    rows = rollout_stage.rollout_report(cfg, store, policy_dir, tmp_path / "enc", tmp_path / "roll",
                                   modality="all", videos=1, progress=False)
    assert [r["method"] for r in rows][0] == "BrainVLA" and len(rows) == 7
    for r in rows:
        assert 0.0 <= r["sr_pooled"] <= 1.0 and r["n_scored"] == 2
    for f in ("rollout.md", "rollout.csv", "per_dimension_r2.png", "trajectory_example.png", "rollout_full.json"):
        assert (tmp_path / "roll" / f).exists(), f
    assert list((tmp_path / "roll").glob("*.gif"))
    # the quickstart's oracle row + retrieval (issue 11), on the models above: the language-conditioned policy
    # on the same test episodes, and top-1/top-5 on held-out and train samples
    oracle, retrieval = pipeline.oracle_and_retrieval(cfg, store, policy_dir, tmp_path / "enc", tmp_path / "oracle")
    assert [r["method"] for r in oracle] == [pipeline.ORACLE] and oracle[0]["n_scored"] == rows[0]["n_scored"]
    brain = json.loads((tmp_path / "roll" / "rollout_full.json").read_text())
    orac = json.loads((tmp_path / "oracle" / "rollout_full.json").read_text())
    key = [(e["session"], e["trial"]) for e in orac["per_episode"]]
    assert key == [(e["session"], e["trial"]) for e in brain["per_episode"]]
    assert set(retrieval) == {"test", "train"}
    for r in retrieval.values():
        assert r["n"] == 512 and r["n_instructions"] == 17 and 0.0 <= r["top1"] <= r["top5"] <= 1.0
    md = pipeline.retrieval_markdown({"m2": retrieval})
    assert f"| D2 | {retrieval['test']['top1']:.2f} | {retrieval['test']['top5']:.2f} |" in md


def test_small_preset_is_tiny_with_every_training_sample_and_a_longer_stage_b(debug_stores, tmp_path, monkeypatch):
    """``small-d1/-d2`` differ from ``tiny-d1/-d2`` only in the synthetic tree (every paper training session;
    session 20), stage B's pool (every training sample: the small stores hold 36,848 / 26,714) and step budget, and
    small-d1 also in training on the holds (session 19); ``quickstart --preset small`` writes the *small* synthetic
    tree and trains the small presets on it."""
    from brainvla_jax.data import synthetic
    from brainvla_jax.data.episodes import EpisodeStore
    from brainvla_jax.data.samples import StoreSampler
    from brainvla_jax.stages import build

    for ds in ("d1", "d2"):
        tiny, small = get_pipeline(f"tiny-{ds}"), get_pipeline(f"small-{ds}")
        differ = {f.name for f in dataclasses.fields(tiny) if getattr(tiny, f.name) != getattr(small, f.name)}
        holds = {"stage_b_holds"} if ds == "d1" else set()
        assert differ == {"name", "synth", "stage_b_steps", "stage_b_pool"} | holds
        assert (tiny.synth, small.synth) == ("tiny", "small")
        assert small.stage_b_pool >= 36_848 and small.stage_b_steps > tiny.stage_b_steps
    with EpisodeStore(debug_stores["m2"]) as s:  # the pool is capped at the training set: every sample once
        n = len(StoreSampler(s, "train", 8, seed=0))
        batch = policy_stage.stage_b_batches(s, 4, cfg=dataclasses.replace(get_pipeline("small-d2"),
                                                                           render_size=32, obs_size=28))
    assert n < get_pipeline("small-d2").stage_b_pool and batch(0)["images"].shape == (4, 28, 28, 3)

    seen = {}

    class _Stop(Exception):
        pass

    def fake_synth(root, preset, **kw):
        seen["synth"] = preset
        root.mkdir(parents=True, exist_ok=True)
        (root / "brainvla_synthetic.json").write_text(json.dumps({"preset": {"name": preset}}))

    def fake_build(data, ds, store, **kw):
        raise _Stop

    monkeypatch.setattr(synthetic, "write_synthetic", fake_synth)
    monkeypatch.setattr(build, "build_store", fake_build)
    with pytest.raises(_Stop):
        pipeline.quickstart(tmp_path / "q", preset="small", datasets=["m2"], progress=False)
    assert seen["synth"] == "small"
    # a tree of another preset in OUT/data is refused, not silently trained on (small and tiny share test sessions)
    (tmp_path / "q3" / "data").mkdir(parents=True)
    (tmp_path / "q3" / "data" / "brainvla_synthetic.json").write_text(json.dumps({"preset": {"name": "tiny"}}))
    with pytest.raises(ValueError, match="holds the 'tiny' synthetic tree, but --preset small trains on the 'small'"):
        pipeline.quickstart(tmp_path / "q3", preset="small", datasets=["m2"], progress=False)
    with pytest.raises(_Stop):  # the same tree is reused
        pipeline.quickstart(tmp_path / "q", preset="small", datasets=["m2"], progress=False)
    with pytest.raises(ValueError, match="'tiny', 'small' or 'debug'"):
        pipeline.quickstart(tmp_path / "q2", preset="smal", progress=False)


def test_stage_b_instruction_dropout_reaches_the_trainer_and_is_the_d2_cpu_recipe(debug_stores, tmp_path,
                                                                               monkeypatch):
    """PipelineConfig.stage_b_instruction_dropout is the StageBConfig that train_policy hands to stage B; the tiny
    and small D2 presets train with 0.5 (docs/method.md "Instruction dropout"), D1 and the paper presets with 0."""
    import vla_bridge.train as vt

    class Stop(Exception):
        pass

    got = []

    def spy(model, tok, batch_fn, stats, out, scfg, **kw):
        got.append(scfg.instruction_dropout)
        raise Stop

    monkeypatch.setattr(vt, "train_stage_b", spy)
    for p in (0.0, 0.3):
        cfg = dataclasses.replace(get_pipeline("debug-d2"), stage_b_instruction_dropout=p)
        with pytest.raises(Stop):
            policy_stage.train_policy(cfg, debug_stores["m2"], tmp_path / f"p{p}", steps=1, progress=False)
    assert got == [0.0, 0.3]
    assert {n: get_pipeline(n).stage_b_instruction_dropout for n in ("tiny-d1", "tiny-d2", "small-d1", "small-d2",
                                                                    "paper-d1", "paper-d2")} == {
        "tiny-d1": 0.0, "tiny-d2": 0.5, "small-d1": 0.0, "small-d2": 0.5, "paper-d1": 0.0, "paper-d2": 0.0}
