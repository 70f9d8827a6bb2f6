"""Behaviour lock (issue 10): the debug-preset stages give the numbers recorded before the pipeline was split.

``tests/data/behaviour_lock.json`` holds every number the stages wrote or returned on the debug stores
(baselines on D1 and D2; stage B, stage C, instruction retrieval and causal rollouts on D2, through both the
CLI's ``rollout_report`` and the experiments' cached ``ensure_rollouts``), recorded by
``scripts/record_behaviour_lock.py`` from the code as it was before the move. A refactor that changes any of
them (a scoring branch lost, a batch drawn differently, a different seed) fails here, naming the number.
Timings and paths are not numbers of the method and are left out.

Torch runs with one intra-op thread while the numbers are computed (recording and test alike): reductions
then happen in one order, so the numbers are reproducible across runs.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
from pathlib import Path

import pytest

# ~2-3 min on a free core (stage B 2 steps, stage C 2 steps, 3 baselines x 2); 8+ min on a loaded 2-core machine,
# hence a timeout above the suite's 600 s
pytestmark = [pytest.mark.slow, pytest.mark.timeout(1800)]

LOCK = Path(__file__).parent / "data" / "behaviour_lock.json"
#: the baseline numbers of the lock as recorded before ``baseline_norm`` (whole-test-session z-scoring, issue 15)
SESSION_LOCK = Path(__file__).parent / "data" / "behaviour_lock_session_norm.json"
#: float32 programs compiled by XLA:CPU for another CPU (the lock was recorded on one machine; CI on 2026-12-21
#: ran on an AMD EPYC with AVX-512) reassociate reductions differently: POYO's numbers moved by up to 1.6e-6
#: relative. A behaviour change (a branch lost, another batch or seed) moves them by 1e-3 or more.
RTOL, ATOL = 1e-4, 1e-7
#: columns / keys that are wall-clock measurements, not results of the method
_TIMING = ("seconds", "samples_per_s", "train_seconds", "time", "elapsed")


def _numbers(obj, prefix: str, out: dict):
    """Flatten every number of a JSON-like object into {"path/key/...": float}."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            if str(k) not in _TIMING:
                _numbers(v, f"{prefix}/{k}", out)
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            _numbers(v, f"{prefix}/{i}", out)
    elif isinstance(obj, bool):
        out[prefix] = float(obj)
    elif isinstance(obj, (int, float)):
        out[prefix] = float(obj)
    elif obj is None:
        out[prefix] = None


def _csv_numbers(path: Path, prefix: str, out: dict):
    with open(path, newline="") as f:
        for i, row in enumerate(csv.DictReader(f)):
            for k, v in row.items():
                if k in _TIMING:
                    continue
                try:
                    out[f"{prefix}/{i}/{k}"] = float(v)
                except (TypeError, ValueError):
                    pass  # a label (method, dataset) or an empty cell


def _folder_numbers(folder: Path, prefix: str, out: dict):
    """Every number of the tables and JSON results a stage wrote into ``folder`` (not its checkpoints, nor
    ``run.json`` and ``record.json``: the run directory's fingerprint of the config and its run record,
    bookkeeping of the training loop)."""
    for p in sorted(Path(folder).glob("*.json")):
        if p.name in ("run.json", "record.json"):
            continue
        _numbers(json.loads(p.read_text()), f"{prefix}/{p.name}", out)
    for p in sorted(Path(folder).glob("*.csv")):
        _csv_numbers(p, f"{prefix}/{p.name}", out)


def baseline_numbers(stores: dict, work: Path, out: dict, **overrides) -> dict:
    """The debug baselines stage on D1 and D2 (``overrides`` of the PipelineConfig, e.g. baseline_norm)."""
    from brainvla_jax.config import get_pipeline
    from brainvla_jax.stages import baselines as baselines_stage

    for ds, preset in (("h1", "debug"), ("m2", "debug-d2")):
        cfg = dataclasses.replace(get_pipeline(preset), max_test_episodes=2, **overrides)
        rows = baselines_stage.run_baselines(cfg, stores[ds], work / ds / "baselines", progress=False)
        _numbers(rows, f"{ds}/baselines/rows", out)
        _folder_numbers(work / ds / "baselines", f"{ds}/baselines", out)
        _folder_numbers(work / ds / "baselines" / "poyo", f"{ds}/baselines/poyo", out)
    return out


def compute_numbers(stores: dict, work: Path) -> dict:
    """Run the debug stages on ``stores`` (dict(data=root, h1=store, m2=store), the conftest fixture) with
    outputs under ``work``; return {name: number}."""
    import torch

    from brainvla_jax.config import get_pipeline
    from brainvla_jax.stages import cache
    from brainvla_jax.stages import encoder as encoder_stage
    from brainvla_jax.stages import policy as policy_stage
    from brainvla_jax.stages import rollout as rollout_stage

    prev = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        out: dict = {}
        work = Path(work)
        baseline_numbers(stores, work, out)

        cfg = dataclasses.replace(get_pipeline("debug-d2"), max_test_episodes=2, rollout_batch=4)
        d = work / "m2"
        res_b = policy_stage.train_policy(cfg, stores["m2"], d / "policy", steps=2, progress=False)
        _numbers({k: res_b[k] for k in ("step", "loss")}, "m2/stage_b", out)
        _numbers([list(h) for h in res_b["history"]], "m2/stage_b/history", out)
        res_c = encoder_stage.stage_c(cfg, stores["m2"], d / "encoder", d / "policy", objective="both", progress=False)
        _numbers(res_c, "m2/stage_c", out)
        _folder_numbers(d / "encoder", "m2/stage_c", out)
        ret = encoder_stage.instruction_retrieval(cfg, stores["m2"], d / "encoder", d / "policy", n_batches=2,
                                             batch_size=8)
        _numbers(ret, "m2/retrieval", out)
        rows = rollout_stage.rollout_report(cfg, stores["m2"], d / "policy", d / "encoder", d / "rollout",
                                       modality="neural", videos=0, progress=False)
        _numbers(rows, "m2/rollout/rows", out)
        _folder_numbers(d / "rollout", "m2/rollout", out)
        rows = rollout_stage.rollout_report(cfg, stores["m2"], d / "policy", None, d / "oracle", videos=0,
                                       progress=False)
        _numbers(rows, "m2/oracle/rows", out)

        # the experiments' cached rollouts on the same models (stages.cache; adds per-session R²)
        ctx = cache.Context(family="debug", out=work / "exp", datasets=("m2",), stores={"m2": Path(stores["m2"])},
                        policies={"m2": d / "policy"}, encoders={"m2": d / "encoder"}, max_test_episodes=2,
                        progress=False)
        res = cache.ensure_rollouts(ctx, "m2", variants=("full", "vision"))
        for v, r in res.items():
            _numbers({k: x for k, x in r.items() if k not in ("key", "cache_key")}, f"m2/ensure_rollouts/{v}", out)
        return out
    finally:
        torch.set_num_threads(prev)


def _same(a, b) -> bool:
    if a is None or b is None:
        return a is None and b is None
    if math.isnan(a) or math.isnan(b):
        return math.isnan(a) and math.isnan(b)
    return math.isclose(a, b, rel_tol=RTOL, abs_tol=ATOL)


def test_debug_stages_give_the_recorded_numbers(debug_stores, tmp_path):
    want = json.loads(LOCK.read_text())["numbers"]
    got = compute_numbers(debug_stores, tmp_path)
    missing = sorted(set(want) - set(got))
    extra = sorted(set(got) - set(want))
    changed = [(k, want[k], got[k]) for k in sorted(set(want) & set(got)) if not _same(want[k], got[k])]
    assert not missing, f"{len(missing)} recorded numbers no longer produced, e.g. {missing[:5]}"
    assert not extra, f"{len(extra)} numbers not in the lock, e.g. {extra[:5]} (re-record only if intended)"
    assert not changed, f"{len(changed)} of {len(want)} numbers changed, e.g. " + "; ".join(
        f"{k}: recorded {a!r}, now {b!r}" for k, a, b in changed[:8])


def test_session_norm_reproduces_the_numbers_before_causal_normalisation(debug_stores, tmp_path):
    """baseline_norm="session" (the old whole-test-session z-scoring, labelled non-causal) gives the baseline
    numbers recorded before the causal default existed."""
    import torch

    want = json.loads(SESSION_LOCK.read_text())["numbers"]
    prev = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        got = baseline_numbers(debug_stores, tmp_path, {}, baseline_norm="session")
    finally:
        torch.set_num_threads(prev)
    assert set(got) == set(want), sorted(set(got) ^ set(want))[:5]
    with open(tmp_path / "h1" / "baselines" / "baselines.csv", newline="") as f:
        labels = [r["method"] for r in csv.DictReader(f)]
    assert labels[:2] == ["Wiener filter (non-causal: test-session z-score)",
                          "RNN (LSTM) (non-causal: test-session z-score)"] and labels[2] == "POYO", labels
    rec = json.loads((tmp_path / "h1" / "baselines" / "record.json").read_text())  # the run record (item 6)
    assert rec["config"]["config"]["baseline_norm"] == "session" and rec["command"]
    assert (tmp_path / "h1" / "baselines" / "loss_curves.png").stat().st_size > 0  # LSTM and POYO logs
    changed = [(k, want[k], got[k]) for k in sorted(want) if not _same(want[k], got[k])]
    assert not changed, f"{len(changed)} of {len(want)} numbers changed, e.g. " + "; ".join(
        f"{k}: recorded {a!r}, now {b!r}" for k, a, b in changed[:8])
