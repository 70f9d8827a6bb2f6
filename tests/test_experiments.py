"""The experiment scripts (one per table/figure) end to end on the ``debug`` preset, sharing one trained model.

The module-scoped ``shared`` folder is the scripts' common ``--out``: table1 trains stages B/C once (D1 and D2),
the later scripts reuse the cached store/policy/encoder and rollouts. Tests check the written tables' rows and
numbers (finite R², SR in [0, 1]), that shared rows agree across scripts, that the cache is reused and guarded,
and the argument errors; helpers are checked against ``evaluate.score``.
"""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from brainvla_jax import report
from brainvla_jax.stages import cache
from experiments import _common as C

pytestmark = pytest.mark.slow  # ~4-5 min on 2 shared cores (stage B/C, baselines, rollouts for D1 and D2)

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = ("table1_decoding", "oracle_policy", "ablation_modality", "per_dimension", "task_level", "latency",
           "alignment_matrix", "component_ablation", "staged_vs_joint")
FAST = ["--preset", "debug", "--torch-threads", "1", "--quiet"]


def read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def md_rows(path: Path) -> list[list[str]]:
    """Body rows of the (first) Markdown table: cells stripped."""
    lines = [ln for ln in path.read_text().splitlines() if ln.startswith("|")]
    return [[c.strip() for c in ln.strip("|").split("|")] for ln in lines[2:]]


def check_png(path: Path):
    import matplotlib.image as mpimg

    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100, img.shape
    assert float(np.std(img[..., :3])) > 0.01  # something was drawn


def check_method_csv(rows: list[dict], methods, datasets):
    got = {(r["method"], r["dataset"]) for r in rows}
    assert got == {(m, d) for m in methods for d in datasets}, got
    for r in rows:
        for k in ("r2_mean", "r2_std", "sr_mean", "sr_std", "sr_pooled"):
            assert math.isfinite(float(r[k])), (r["method"], k, r[k])
        for k in ("sr_mean", "sr_pooled"):
            assert 0.0 <= float(r[k]) <= 1.0, (r["method"], k, r[k])
        assert float(r["r2_std"]) >= 0 and float(r["sr_std"]) >= 0
        assert int(r["n_scored"]) > 0 and int(r["n_sessions"]) >= 1


@pytest.fixture(scope="module")
def shared(tmp_path_factory):
    return tmp_path_factory.mktemp("experiments_shared")


# ------------------------------------------------------------------------------------------------------------
# Arguments and helpers (no training)

def test_help_and_cli_errors(tmp_path):
    for s in SCRIPTS:
        r = subprocess.run([sys.executable, "-m", f"experiments.{s}", "--help"], cwd=ROOT, capture_output=True,
                           text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        assert "--preset" in r.stdout and "--out" in r.stdout
    # a typo through the real command line: argparse error (exit 2) with a did-you-mean
    r = subprocess.run([sys.executable, "-m", "experiments.table1_decoding", "--preset", "tinny", "--out",
                        str(tmp_path)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "Did you mean 'tiny'" in r.stderr, r.stderr


def test_preset_and_dataset_parsing():
    assert C.resolve_family("paper") == "paper"
    with pytest.raises(ValueError, match="Did you mean 'debug'"):
        C.resolve_family("debgu")
    with pytest.raises(ValueError, match="--preset tiny --datasets m2"):
        C.resolve_family("tiny-d2")
    assert C.parse_datasets("h1,m2") == ("h1", "m2")
    assert C.parse_datasets("D2,h1,d2") == ("m2", "h1")
    with pytest.raises(ValueError, match="Did you mean 'm2'"):
        C.parse_datasets("h1,m3")
    with pytest.raises(ValueError, match="defined on h1 only"):
        C.parse_datasets("m2", allowed=("h1",))
    assert C.parse_paths("a/b", ("h1",), "--store") == {"h1": Path("a/b")}
    assert C.parse_paths("h1=a,d2=b", ("h1", "m2"), "--store") == {"h1": Path("a"), "m2": Path("b")}
    with pytest.raises(ValueError, match="h1=PATH,m2=PATH"):
        C.parse_paths("a/b", ("h1", "m2"), "--store")
    with pytest.raises(ValueError, match="not in --datasets"):
        C.parse_paths("m2=x", ("h1",), "--policy")


def test_paper_preset_needs_data_and_cuda(tmp_path):
    from experiments import latency, table1_decoding

    args = ["--preset", "paper", "--out", str(tmp_path / "out"), "--datasets", "m2", "--baselines", "wiener"]
    with pytest.raises(ValueError, match="needs --base"):  # refused before any store or baseline is built
        table1_decoding.main(args)
    with pytest.raises(ValueError, match="--preset paper needs --data"):
        table1_decoding.main([*args, "--base", str(tmp_path)])
    assert not (tmp_path / "out" / "m2").exists()
    import torch

    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="needs a CUDA|on a CUDA GPU"):
            latency.main(["--preset", "paper", "--out", str(tmp_path)])


def _fake_episode(rng, session, n=40, D=2):
    y = rng.normal(size=(n, D)).astype(np.float32)
    return dict(session=session, trial=0, length=n, action=y, eval_mask=rng.random(n) > 0.2,
                init_pose=np.zeros(D, np.float32), goal=np.ones(D, np.float32))


def test_per_session_dim_r2_matches_score():
    """One session: per-session per-dim R² == EvalResult.per_dim_r2; each session alone reproduces its value."""
    from brainvla_jax import evaluate

    rng = np.random.default_rng(0)
    eps = [_fake_episode(rng, "s1"), _fake_episode(rng, "s1", n=30), _fake_episode(rng, "s2", n=50)]
    pred = np.full((3, 50, 2), np.nan)
    for i, e in enumerate(eps):
        pred[i, :e["length"]] = e["action"] + rng.normal(scale=[0.3, 1.0], size=e["action"].shape)
    pred[1, 5] = np.nan  # a non-finite bin is excluded, as in score()
    ps = cache.per_session_dim_r2(eps, pred)
    assert set(ps) == {"s1", "s2"}
    for s, idx in (("s1", [0, 1]), ("s2", [2])):
        ref = evaluate.score("m2", [eps[i] for i in idx], pred[idx], method="x")
        np.testing.assert_allclose(ps[s], ref.per_dim_r2, rtol=1e-12)
    assert ps["s1"][0] > ps["s1"][1]  # the noisier dimension scores lower
    exact = np.zeros_like(pred)
    for i, e in enumerate(eps):
        exact[i, :e["length"]] = e["action"]
    assert np.allclose([v for r in cache.per_session_dim_r2(eps, exact).values() for v in r], 1.0)


def test_method_table_layout(tmp_path):
    rows = [dict(method="A", dataset="h1", r2_mean=0.5, r2_std=0.1, sr_mean=0.25, sr_std=0.0, sr_pooled=0.3,
                 n_scored=4, n_sessions=2),
            dict(method="A", dataset="m2", r2_mean=float("nan"), r2_std=0.0, sr_mean=1.0, sr_std=0.0, sr_pooled=1.0,
                 n_scored=2, n_sessions=1),
            dict(method="B", dataset="m2", r2_mean=-0.123, r2_std=0.05, sr_mean=0.0, sr_std=0.0, sr_pooled=0.0,
                 n_scored=2, n_sessions=1)]
    md, cs = report.write_method_table(rows, tmp_path, "t", "title", ("h1", "m2"))
    assert md_rows(md) == [["A", "0.50±0.10", "0.25±0.00", "nan±0.00", "1.00±0.00"],
                           ["B", "–", "–", "-0.12±0.05", "0.00±0.00"]]
    back = read_csv(cs)
    assert [(r["method"], r["dataset"]) for r in back] == [("A", "D1"), ("A", "D2"), ("B", "D2")]
    assert float(back[0]["r2_mean"]) == 0.5 and math.isnan(float(back[1]["r2_mean"]))


# ------------------------------------------------------------------------------------------------------------
# The scripts end to end (debug preset), in the order that trains once and reuses afterwards

def test_table1_decoding(shared):
    from experiments import table1_decoding

    rows = table1_decoding.main([*FAST, "--out", str(shared), "--datasets", "h1,m2"])
    methods = ("Wiener filter", "RNN (LSTM)", "POYO", "BrainVLA")
    check_method_csv(read_csv(shared / "table1.csv"), methods, ("D1", "D2"))
    body = md_rows(shared / "table1.md")
    assert [r[0] for r in body] == list(methods) and all(len(r) == 5 for r in body)
    check_png(shared / "table1.png")
    assert len(rows) == 8
    for ds in ("h1", "m2"):  # the cached stages the other scripts reuse
        for d in ("policy", "encoder", "baselines"):
            assert json.loads((shared / ds / d / cache.STAMP).read_text())
        assert (shared / ds / "rollouts" / "brainvla" / "full.json").exists()


def test_ablation_modality_reuses_model(shared):
    from brainvla_jax.policy import MODALITIES
    from experiments import ablation_modality

    stamp = shared / "h1" / "policy" / cache.STAMP
    t_stamp = stamp.stat().st_mtime_ns
    ablation_modality.main([*FAST, "--out", str(shared), "--datasets", "h1"])
    assert stamp.stat().st_mtime_ns == t_stamp  # stage B not rerun
    labels = [ablation_modality.LABELS[m] for m in MODALITIES]
    rows = read_csv(shared / "ablation_modality.csv")
    check_method_csv(rows, labels, ("D1",))
    for r, (name, m) in zip(rows, MODALITIES.items()):  # check marks follow the paper's 7 rows
        assert (r["neural"], r["vision"], r["proprio"]) == tuple("✓" if on else "✗" for on in (m.neural, m.vision, m.proprio))
    body = md_rows(shared / "ablation_modality.md")
    assert [r[0] for r in body] == labels
    # the full row is the very rollout table1 scored (shared cache), and the variants differ from it
    t1 = {(r["method"], r["dataset"]): r for r in read_csv(shared / "table1.csv")}
    assert rows[0]["r2_mean"] == t1[("BrainVLA", "D1")]["r2_mean"]
    assert rows[0]["sr_mean"] == t1[("BrainVLA", "D1")]["sr_mean"]
    assert len({r["r2_mean"] for r in rows}) > 1
    check_png(shared / "ablation_modality.png")


def test_per_dimension(shared):
    from experiments import per_dimension

    rdir = shared / "h1" / "rollouts" / "brainvla"
    before = {p.name: p.stat().st_mtime_ns for p in rdir.glob("*.json")}
    out = per_dimension.main([*FAST, "--out", str(shared)])
    assert {p.name: p.stat().st_mtime_ns for p in rdir.glob("*.json")} == before  # ablation's rollouts reused
    rows = read_csv(shared / "per_dimension.csv")
    assert len(rows) == 3 * 7
    assert {r["variant"] for r in rows} == {"BrainVLA", "w/o vision", "w/o neural"}
    assert [r["dim"] for r in rows[:7]] == list(C.DIM_NAMES["h1"])
    for r in rows:
        assert math.isfinite(float(r["r2_pooled"])) and float(r["r2_pooled"]) <= 1.0
        assert float(r["r2_session_std"]) >= 0
    # bars are EvalResult.per_dim_r2 of those variants
    for label, mod in (("BrainVLA", "full"), ("w/o vision", "neural_proprio"), ("w/o neural", "vision_proprio")):
        ref = json.loads((rdir / f"{mod}.json").read_text())["per_dim_r2"]
        np.testing.assert_allclose(out["h1"][label]["per_dim_r2"], ref)
    body = md_rows(shared / "per_dimension.md")
    assert [r[0] for r in body] == ["BrainVLA", "w/o vision", "w/o neural"] and all(len(r) == 9 for r in body)
    check_png(shared / "per_dimension.png")


def test_task_level(shared):
    from experiments import task_level

    out = task_level.main([*FAST, "--out", str(shared)])
    rows = read_csv(shared / "task_level.csv")
    tasks = {r["task"] for r in rows}
    assert set(C.D1_TASKS) <= tasks
    scored = [r for r in rows if int(r["n_segments"]) > 0]
    assert scored, "no task segment was scored"
    for r in scored:
        for k in ("sr_mean", "sr_pooled"):
            assert 0.0 <= float(r[k]) <= 1.0
        assert float(r["sr_std"]) >= 0
    full = json.loads((shared / "h1" / "rollouts" / "brainvla" / "full.json").read_text())["per_task_sr"]
    for t, st in full.items():
        assert out["BrainVLA"][t]["mean"] == pytest.approx(st["mean"]) and out["BrainVLA"][t]["n"] == st["n"]
    check_png(shared / "task_level.png")
    with pytest.raises(ValueError, match="defined on h1 only"):
        task_level.main([*FAST, "--out", str(shared), "--datasets", "m2"])


def test_oracle_policy(shared):
    from experiments import oracle_policy

    oracle_policy.main([*FAST, "--out", str(shared), "--datasets", "m2"])
    rows = read_csv(shared / "oracle.csv")
    check_method_csv(rows, ("OpenVLA + task heads", "OpenVLA + LoRA + task heads"), ("D2",))
    assert [r["lora"] for r in rows] == ["no", "yes"]
    heads = json.loads((shared / "m2" / "policy_heads" / cache.STAMP).read_text())
    assert heads["lora"] is False and heads["done"]
    # the LoRA row is the policy BrainVLA uses (not retrained), the heads row a second stage B run
    assert json.loads((shared / "m2" / "policy" / cache.STAMP).read_text())["lora"] is True
    check_png(shared / "oracle.png")


def test_cache_guards(shared):
    from experiments import per_dimension

    # an explicit, different step count must not silently reuse (or overwrite) the cached model
    with pytest.raises(ValueError, match="delete .*policy"):
        per_dimension.main([*FAST, "--out", str(shared), "--steps-b", "7"])
    with pytest.raises(ValueError, match="preset"):  # another preset family on the same folder
        cache.ensure_policy(cache.Context(family="tiny", out=shared, datasets=("h1",), progress=False), "h1")


def test_latency_tiny(tmp_path):
    from experiments import latency

    rows = latency.main(["--preset", "debug", "--out", str(tmp_path), "--batches", "1,2", "--iters", "2",
                         "--warmup", "1", "--torch-threads", "1", "--device", "cpu", "--quiet"])
    back = read_csv(tmp_path / "latency.csv")
    assert [(r["dataset"], int(r["batch"]), int(r["action_dim"])) for r in back] == \
        [("D1", 1, 7), ("D1", 2, 7), ("D2", 1, 2), ("D2", 2, 2)]
    for r in rows:
        assert 0 < r["p10_ms"] <= r["median_ms"] <= r["p90_ms"] < 60_000
        assert r["ms_per_obs"] == pytest.approx(r["median_ms"] / r["batch"])
    assert len(md_rows(tmp_path / "latency.md")) == 4
    check_png(tmp_path / "latency.png")


# ------------------------------------------------------------------------------------------------------------
# Alignment matrix (issue 14 item 3.4)

def test_offdiag_correlation_and_cosine_matrix():
    from brainvla_jax.stages import alignment

    rng = np.random.default_rng(0)
    x = rng.normal(size=(6, 5))
    m = alignment.cosine_matrix(x)
    np.testing.assert_allclose(np.diag(m), 1.0, atol=1e-12)
    np.testing.assert_allclose(m, m.T)
    assert alignment.offdiag_correlation(m, m) == pytest.approx(1.0)
    assert alignment.offdiag_correlation(m, -m) == pytest.approx(-1.0)
    x[2] = np.nan  # an instruction with no held-out sample: its row and column are left out, not zero
    m2 = alignment.cosine_matrix(x)
    assert np.isnan(m2[2]).all() and np.isnan(m2[:, 2]).all() and np.isfinite(np.delete(m2, 2, 0)[:, [0, 1, 3]]).all()


def test_alignment_matrix_debug(shared):
    from brainvla_jax.config import get_pipeline
    from brainvla_jax.data.episodes import EpisodeStore
    from brainvla_jax.data import instructions as instr
    from brainvla_jax.stages import alignment
    from brainvla_jax.stages.policy import load_trained_policy
    from experiments import alignment_matrix

    rows = alignment_matrix.main(FAST + ["--out", str(shared), "--datasets", "m2", "--batches", "4"])
    assert [r["dataset"] for r in rows] == ["m2"]
    r = rows[0]
    assert 0 <= r["top1"] <= r["top5"] <= 1 and r["n"] == 4 * 32
    assert 1 <= r["instructions_seen"] <= r["n_instructions"] and math.isfinite(r["offdiag_corr"])
    csv_rows = read_csv(shared / "alignment_matrix.csv")
    assert [c["dataset"] for c in csv_rows] == ["m2"] and float(csv_rows[0]["top5"]) == pytest.approx(r["top5"])
    check_png(shared / "alignment_matrix_m2.png")
    mats = json.loads((shared / "alignment_matrix.json").read_text())["matrices"]["m2"]
    neural, lang, counts = (np.array(mats[k], float) for k in ("neural", "language", "counts"))
    assert counts.sum() == r["n"] and len(mats["instructions"]) == r["n_instructions"]
    seen = counts > 0
    # the neural matrix is over the held-out embeddings of the seen instructions only (NaN elsewhere) ...
    assert np.isnan(neural[~seen]).all() and np.allclose(np.diag(neural)[seen], 1.0, atol=1e-6)
    # ... and the language one is the frozen policy's instruction embeddings (not the neural ones, not another
    # instruction order)
    store = EpisodeStore(shared / "m2" / "episodes.h5")
    try:
        pol = load_trained_policy(shared / "m2" / "policy", store)
        want = alignment.cosine_matrix(np.array(pol.language_targets(list(instr.instructions("m2")))))
    finally:
        store.close()
    np.testing.assert_allclose(lang, want, atol=1e-5)
    assert get_pipeline("debug-d2").dataset == "m2"


# ------------------------------------------------------------------------------------------------------------
# Component ablation (issue 14 item 3.1)

@pytest.mark.timeout(2400)  # trains extra stage C runs / sweep cells; minutes on 2 shared cores
def test_component_ablation_debug(shared):
    from brainvla_jax.stages import ablation
    from brainvla_jax.sweep import read_table
    from experiments import component_ablation

    rows = component_ablation.main(FAST + ["--out", str(shared), "--datasets", "m2"])
    labels = [ablation.LABELS[v] for v in component_ablation.ROWS]
    assert [r["method"] for r in rows] == labels
    back = read_csv(shared / "component_ablation.csv")
    assert [(r["method"], r["dataset"]) for r in back] == [(m, "D2") for m in labels]
    for r in rows:
        assert math.isfinite(r["r2_mean"]) and math.isfinite(r["sr_mean"]) and 0 <= r["sr_mean"] <= 1
        assert r["r2_std"] >= 0 and r["n_sessions"] >= 1 and r["n_scored"] > 0
    check_png(shared / "component_ablation.png")
    by = {v: r for v, r in zip(component_ablation.ROWS, rows)}
    d2 = shared / "m2"
    # w/o VLA adaptation: stage C against the un-adapted (no-LoRA) policy, not the LoRA one
    assert Path(by["no_adaptation"]["policy_dir"]) == d2 / "policy_heads"
    assert json.loads((d2 / "policy_heads" / cache.STAMP).read_text())["lora"] is False
    meta = json.loads((Path(by["no_adaptation"]["encoder_dir"]) / "encoder.json").read_text())
    assert Path(meta["policy"]) == d2 / "policy_heads" and meta["objective"] == "both"
    # w/o language: the action loss only (zero alignment weight), against the LoRA policy
    meta = json.loads((Path(by["no_language"]["encoder_dir"]) / "encoder.json").read_text())
    assert meta["objective"] == "action" and Path(meta["policy"]) == d2 / "policy"
    fp = json.loads((Path(by["no_language"]["encoder_dir"]) / "run.json").read_text())["fingerprint"]
    assert fp["objective"] == "action"
    assert Path(by["full"]["encoder_dir"]) == d2 / "encoder"
    # w/o vision: its own stage B and stage C, both fingerprinted with white frames, and white-frame rollouts
    nv = by["no_vision"]
    assert nv["frames"] == "white" and Path(nv["policy_dir"]) == d2 / "ablation" / "no_vision" / "policy"
    fp = json.loads((Path(nv["policy_dir"]) / "run.json").read_text())["fingerprint"]
    assert fp["inputs"]["preset"]["frames"] == "white"
    meta = json.loads((Path(nv["encoder_dir"]) / "encoder.json").read_text())
    assert Path(meta["policy"]) == Path(nv["policy_dir"]) and meta["objective"] == "both"
    fp = json.loads((Path(nv["encoder_dir"]) / "run.json").read_text())["fingerprint"]
    assert fp["config"]["frames"] == "white"
    assert all(by[v].get("frames", "rendered") == "rendered" for v in ("no_adaptation", "no_language"))
    # w/o VLA: the MLP decoder of the sweep, one row per test session
    t = read_table(Path(by["no_vla"]["sweep_dir"]) / "table.csv")
    assert {r["variant"] for r in t} == {"mlp"} and len(t) == by["no_vla"]["n_sessions"]
    np.testing.assert_allclose(np.mean([r["r2"] for r in t]), by["no_vla"]["r2_mean"], rtol=1e-6)


# ------------------------------------------------------------------------------------------------------------
# Staged vs joint stage C (issue 14 item 3)

@pytest.mark.timeout(2400)  # two extra stage C phases and one more rollout on 2 shared cores
def test_staged_vs_joint_debug(shared):
    from experiments import staged_vs_joint

    rows = staged_vs_joint.main(FAST + ["--out", str(shared), "--datasets", "m2", "--batches", "2"])
    assert [(r["arm"], r["dataset"]) for r in rows] == [("staged", "m2"), ("joint", "m2")]
    by = {r["arm"]: r for r in rows}
    d2 = shared / "m2"
    # equal budgets: the joint arm is the cached BrainVLA encoder; the staged arm splits its budget in two phases
    total = json.loads((d2 / "encoder" / "run.json").read_text())["budget"]["steps"]
    assert by["joint"]["budget"] == by["staged"]["budget"] == total and Path(by["joint"]["encoder_dir"]) == d2 / "encoder"
    align, joint = d2 / "staged_vs_joint" / "align", d2 / "staged_vs_joint" / "joint"
    a_meta, j_meta = (json.loads((d / "encoder.json").read_text()) for d in (align, joint))
    assert a_meta["objective"] == "align" and j_meta["objective"] == "both"
    assert by["staged"]["steps_align"] == a_meta["steps"] >= 1 and by["staged"]["steps_joint"] == j_meta["steps"] >= 1
    budgets = [json.loads((d / "run.json").read_text())["budget"]["steps"] for d in (align, joint)]
    assert sum(budgets) == total
    # the joint phase starts from the align phase's encoder, and its fingerprint says so
    fp = json.loads((joint / "run.json").read_text())["fingerprint"]
    assert fp["init_from"]["run_id"] == json.loads((align / "run.json").read_text())["run_id"]
    assert Path(j_meta["init_from"]) == align
    for r in rows:
        assert math.isfinite(r["r2_mean"]) and 0 <= r["sr_mean"] <= 1 and r["n_scored"] > 0
        assert 0 <= r["top1"] <= r["top5"] <= 1 and r["n_retrieval"] == 2 * 32
    back = read_csv(shared / "staged_vs_joint.csv")
    assert [(c["arm"], c["dataset"]) for c in back] == [("staged", "m2"), ("joint", "m2")]
    assert float(back[0]["top5"]) == pytest.approx(by["staged"]["top5"])
    check_png(shared / "staged_vs_joint_m2.png")
