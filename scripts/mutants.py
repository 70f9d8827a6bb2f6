#!/usr/bin/env python
"""A mutation check you can rerun: plant one bug at a time in a temporary copy of the repository, run only
the tests named for it, and report whether they catch it.

Each mutant is a textual patch (file, old snippet -> new snippet; the old snippet must occur exactly once) plus
the tests that must fail and the property they assert. A mutant is **killed** when its tests fail and
**survived** when they pass; a test run that errors before running anything (collection error, timeout) is
reported as such, never counted as a kill.

    python scripts/mutants.py --list
    python scripts/mutants.py                     # all mutants, table to stdout
    python scripts/mutants.py --only lambda_align_zero --only r2_unweighted
    python scripts/mutants.py --markdown docs/mutants.md

The copy is ``git ls-files`` + untracked files of the working tree (no .venv, no caches) in a temporary
directory; tests run with this interpreter, ``PYTHONPATH`` set to the copy, and a shared JAX compile cache.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


@dataclass(frozen=True)
class Mutant:
    name: str
    edits: tuple[tuple[str, str, str], ...]  # (file, old, new)
    tests: tuple[str, ...]                   # pytest node ids / files that must fail
    why: str                                 # the property the tests assert
    planted: bool = False                    # one of issue 17's planted bugs
    fast: bool = False                       # cheap enough for CI (no debug stores, no torch)


MUTANTS: list[Mutant] = [
    # ---- the four bugs planted in issue 17 ----------------------------------------------------------------
    Mutant("modality_flags_permuted",
           (("brainvla_jax/rollout.py", "apply_modality_flags(obs, f[:, 0], f[:, 1], f[:, 2])",
             "apply_modality_flags(obs, f[:, 1], f[:, 2], f[:, 0])"),),
           ("tests/test_production_rollout.py::test_each_modality_row_reaches_the_policy_input",),
           "each of the 7 rows gives the policy a white image / zero proprio / zero latents exactly where it says",
           planted=True),
    Mutant("rollout_observes_initial_state",
           (("brainvla_jax/rollout.py", "            obs = observe(enc_params, env_params, batch, state, qa)\n",
             "            obs = obs if q else observe(enc_params, env_params, batch, state, qa)\n"),),
           ("tests/test_production_rollout.py::test_production_rollout_equals_independent_reference_and_is_closed_loop",),
           "the production rollout equals an independent per-episode reference; proprio/frames follow the state",
           planted=True),
    Mutant("lambda_align_zero",
           (("brainvla_jax/stages/encoder.py", 'lam = cfg.lambda_align if objective == "both" else 0.0', "lam = 0.0"),),
           ("tests/test_stage_c.py::test_stage_c_step_as_run_matches_finite_differences",),
           "the pipeline's stage C step has the gradient of L_action + λ·L_align (finite differences)",
           planted=True),
    Mutant("baseline_replay_zero_velocities",
           (("brainvla_jax/stages/baselines.py",
             "out = fn(env.params, jnp.asarray(acts), rollout.shard_batch(batch, None))",
             "out = fn(env.params, jnp.zeros_like(jnp.asarray(acts)), rollout.shard_batch(batch, None))"),),
           ("tests/test_scoring.py::test_baseline_replay_of_gt_velocities_scores_sr_one",),
           "GT velocities through the baselines' open-loop replay give SR = 1.00 on D1 and D2",
           planted=True),
    # ---- rollouts and windows -------------------------------------------------------------------------------
    Mutant("window_sees_next_bin",
           (("brainvla_jax/data/windows.py", 'hi = jnp.searchsorted(times, te, side="left")',
             'hi = jnp.searchsorted(times, te + 0.02, side="left")'),),
           ("tests/test_production_rollout.py::test_spikes_after_query_k_do_not_change_chunks_up_to_k",),
           "spikes after query k's window end change nothing up to query k (causality)"),
    Mutant("query_window_one_chunk_late",
           (("brainvla_jax/rollout.py", "qbins = start + np.arange(Q) * chunk",
             "qbins = start + (np.arange(Q) + 1) * chunk"),),
           ("tests/test_production_rollout.py::test_production_rollout_equals_independent_reference_and_is_closed_loop",),
           "query q's window ends at the bin the query is made (reference tokenises [bin_end − 1 s, bin_end))"),
    Mutant("host_rollout_recompiles_per_batch",
           (("brainvla_jax/stages/rollout.py",
             "o = run(policy, enc_params, env.params, rollout.shard_batch(batch, None), progress=progress)",
             "o = rollout.make_policy_rollout(spec, encode)(policy, enc_params, env.params, "
             "rollout.shard_batch(batch, None), progress=progress)"),),
           ("tests/test_production_rollout.py::test_pipeline_rollout_compiles_once_for_batches_of_one_shape",),
           "batches of one shape trace observe / execute / reset once in stages.rollout.causal_rollout"),
    Mutant("nan_actions_not_flagged",
           (("brainvla_jax/rollout.py", "bad = ~jnp.all(jnp.isfinite(chunk), axis=-1)",
             "bad = jnp.zeros(chunk.shape[:-1], bool)"),),
           ("tests/test_rollout.py::test_nan_actions_are_flagged_and_fail_without_stopping_the_batch",),
           "a non-finite action is flagged in `bad` for exactly its bin"),
    Mutant("instruction_gaps_not_carried",
           (("brainvla_jax/rollout.py", "fill = np.where(last >= 0, ids[np.maximum(last, 0)], ids[valid[0]])",
             "fill = np.where(ids >= 0, ids, 0)"),),
           ("tests/test_production_rollout.py::test_query_instruction_ids_follow_the_bins",),
           "each query carries its bin's instruction id; gaps take the last one, else the next"),
    # ---- metrics / success criteria ----------------------------------------------------------------------
    Mutant("r2_unweighted",
           (("brainvla_jax/metrics.py", "return float(np.average(scores, weights=den))",
             "return float(np.mean(scores))"),),
           ("tests/test_metrics.py::test_r2_sklearn_parity_random",),
           "R² equals sklearn's variance-weighted r2_score", fast=True),
    Mutant("d2_integrates_last_displacement",
           (("brainvla_jax/metrics.py", "for t in range(v.shape[0] - 1):", "for t in range(v.shape[0]):"),),
           ("tests/test_metrics.py::test_d2_last_displacement_not_integrated",),
           "D2 success integrates t = 0..N−2 (the last displacement is not integrated)", fast=True),
    Mutant("d1_closure_ignores_scoop",
           (("brainvla_jax/metrics.py", '    if "scoop" in instruction:\n        return _last(m, "scoop")',
             '    if "scoop" in instruction:\n        return _last(m, "pinch")'),),
           ("tests/test_metrics.py::test_d1_closure_rule_from_instruction",),
           "the closure coordinate is the one the instruction names (scoop)", fast=True),
    Mutant("eval_mask_ignored",
           (("brainvla_jax/evaluate.py", "keep = ev & finite", "keep = finite"),),
           ("tests/test_scoring.py::test_r2_and_success_read_only_the_eval_mask_bins",),
           "R² is computed over the eval-mask bins only", fast=True),
    Mutant("policy_rollout_jits_per_batch",
           (("brainvla_jax/rollout.py", "        state = reset(env_params, batch.init)\n",
             "        state = jax.jit(lambda p, i0: jax.vmap(lambda i: spec.env.reset(p, i))(i0))"
             "(env_params, batch.init)\n"),),
           ("tests/test_rollout.py::test_second_policy_rollout_of_same_bucket_compiles_nothing",),
           "make_policy_rollout builds its jitted reset/observe/execute once; a second batch compiles nothing"),
    Mutant("gt_replay_measures_before_the_action",
           (("brainvla_jax/envs/sim.py", "return s2, (s.qpos, s.mocap_pos, scene.measurements(params, s2))",
             "return s2, (s.qpos, s.mocap_pos, scene.measurements(params, s))"),),
           ("tests/test_scoring.py::test_gt_replay_scores_sr_one_from_recorded_positions",),
           "the store's GT measurements at bin t are those after bin t's action (recorded positions at t + 1)"),
    # ---- alignment loss ------------------------------------------------------------------------------------
    Mutant("contrastive_positives_diagonal_only",
           (("brainvla_jax/align.py", "pos = instruction_ids[:, None] == instruction_ids[None, :]",
             "pos = jnp.eye(instruction_ids.shape[0], dtype=bool)"),),
           ("tests/test_align.py::test_duplicate_instructions_are_positives_not_negatives",),
           "samples with the same instruction are positives, never negatives", fast=True),
    # ---- normalisation -------------------------------------------------------------------------------------
    Mutant("policy_bounds_unclipped",
           (("brainvla_jax/policy.py",
             "return jnp.clip(2.0 * (x - self.q01) / (self.q99 - self.q01 + 1e-8) - 1.0, -1.0, 1.0)",
             "return 2.0 * (x - self.q01) / (self.q99 - self.q01 + 1e-8) - 1.0"),),
           ("tests/test_policy_bounds.py",),
           "the JAX policies' bounds_q99 normalisation equals OpenVLA's (clipped to [−1, 1])", fast=True),
    Mutant("normalize_q01_q99_swapped",
           (("brainvla_jax/data/normalize.py", "y = xp.clip(2 * (x - lo) / (hi - lo + EPS) - 1, -1, 1)",
             "y = xp.clip(2 * (x - hi) / (lo - hi + EPS) - 1, -1, 1)"),),
           ("tests/test_normalize.py::test_formula_against_direct_numpy",),
           "bounds_q99: x_n = clip(2 (x − q01) / (q99 − q01) − 1)", fast=True),
    # ---- checkpoints ---------------------------------------------------------------------------------------
    Mutant("checkpoint_keys_not_renamed",
           (("vla_bridge/openvla_dir.py", 'return _LS.sub(r".\\1.scale_factor", key)', "return key"),
            ("vla_bridge/openvla_dir.py", 'return _LS_FILE.sub(r".\\1.gamma", key)', "return key")),
           ("tests/test_checkpoint_layout.py",),
           "a directory in the released layout (ls*.scale_factor), written without our writer, loads exactly"),
    Mutant("checkpoint_restores_oldest",
           (("brainvla_jax/train/checkpoint.py", "        return self._mgr.latest_step()",
             "        steps = self._mgr.all_steps()\n        return min(steps) if steps else None"),),
           ("tests/test_train.py::test_checkpoint_round_trip_keep_and_errors",),
           "resume restores the newest complete checkpoint"),
    # ---- the one training loop (brainvla_jax/train/run.py) -------------------------------------------------------
    Mutant("resume_forgets_patience",
           (("brainvla_jax/train/run.py", "meta.update({k: saved[k] for k in LOOP_STATE if k in saved})",
             "meta.update({k: saved[k] for k in LOOP_STATE if k in saved and k != 'bad_evals'})"),),
           ("tests/test_train.py::test_host_run_interrupted_then_resumed_equals_straight",
            "tests/test_train.py::test_fit_interrupted_then_resumed_equals_straight"),
           "a resumed run restores the patience count: it stops early where the uninterrupted run stops"),
    Mutant("resume_log_not_trimmed",
           (("brainvla_jax/train/run.py", "                    if row[\"step\"] <= resume_step:",
             "                    if True:"),),
           ("tests/test_train.py::test_host_run_interrupted_then_resumed_equals_straight",),
           "a resumed run's train and eval logs hold no rows past the checkpoint it resumed from (no duplicates)"),
    Mutant("resume_accepts_another_run",
           (("brainvla_jax/train/run.py", "if run_id is not None and meta.get(\"run_id\") not in (None, run_id):",
             "if False:"),),
           ("tests/reliability/test_run_faults.py::test_fit_in_a_run_directory_refuses_another_run_and_skips_its_checkpoints",),
           "a resume never continues from a checkpoint of another run"),
    Mutant("best_checkpoint_pruned",
           (("brainvla_jax/train/run.py", "        if s not in protect:", "        if True:"),),
           ("tests/test_train.py::test_host_loop_keeps_the_best_checkpoint_when_pruning",),
           "pruning to the last `keep` checkpoints never deletes the best one"),
    Mutant("best_checkpoint_by_recency",
           (("brainvla_jax/train/checkpoint.py",
             'best = dict(best_fn=lambda m: m["value"], best_mode=best_mode) if best_mode else {}', "best = {}"),),
           ("tests/test_train.py::test_best_checkpointer_keeps_the_best_value_not_the_newest",),
           "fit's best/ checkpoint manager keeps the best evaluation (orbax best_fn), not the newest save"),
    Mutant("stage_b_forgets_loop_state",
           (("vla_bridge/oft_checkpoints.py",
             "meta = json.loads((ck / LOOP_STATE).read_text()) if (ck / LOOP_STATE).is_file() else {}",
             "meta = {}"),),
           ("tests/test_vla_train.py::test_stage_b_interrupted_run_resumes_its_early_stopping_and_logs",),
           "stage B's checkpoints carry the loop's early-stopping state and a resume restores it"),
    Mutant("stage_c_forgets_loop_state",
           (("brainvla_jax/stages/encoder.py", "        return state, _loop_meta(meta)\n",
             "        return state, {\"run_id\": meta.get(\"run_id\")}\n"),),
           ("tests/test_stage_c.py::test_stage_c_interrupted_and_resumed_equals_an_uninterrupted_run",),
           "stage C's checkpoints carry the loop's early-stopping state and a resume restores it (same stop step, "
           "logs and params as an uninterrupted run)"),
]


# pytest plugin written into the copy: "<phase>:<final exception type>" of every failing test
_PLUGIN = '''import os


def pytest_runtest_logreport(report):
    if report.failed:
        crash = getattr(report.longrepr, "reprcrash", None)
        kind = crash.message.split(":")[0].split()[0] if crash is not None and crash.message else "?"
        with open(os.environ["MUTANT_FAILURES"], "a") as f:
            f.write(f"{report.when}:{kind}\\n")
'''


def _copy_tree(dst: Path) -> None:
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=ROOT, check=True,
                           capture_output=True).stdout.decode().split("\0")
    for f in filter(None, files):
        src = ROOT / f
        if src.is_file():
            (dst / f).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dst / f)


def _apply(dst: Path, m: Mutant) -> None:
    for f, old, new in m.edits:
        p = dst / f
        text = p.read_text()
        n = text.count(old)
        if n != 1:
            raise ValueError(f"mutant {m.name}: expected the snippet once in {f}, found it {n} times: {old!r} "
                             "(the code moved: update scripts/mutants.py)")
        p.write_text(text.replace(old, new))


def run_one(m: Mutant, timeout: int, python: str, cache: Path) -> dict:
    t0 = time.time()
    with tempfile.TemporaryDirectory(prefix=f"mutant_{m.name}_") as tmp:
        dst = Path(tmp)
        _copy_tree(dst)
        _apply(dst, m)
        (dst / "_mutant_plugin.py").write_text(_PLUGIN)
        record = dst / "_mutant_failures.txt"
        env = dict(os.environ, PYTHONPATH=str(dst), BRAINVLA_JAX_CACHE=str(cache), MUJOCO_GL="egl",
                   PYTHONDONTWRITEBYTECODE="1", MUTANT_FAILURES=str(record))
        cmd = [python, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", "-p", "_mutant_plugin", *m.tests]
        try:
            p = subprocess.run(cmd, cwd=dst, env=env, capture_output=True, text=True, timeout=timeout)
            out, rc = p.stdout + p.stderr, p.returncode
        except subprocess.TimeoutExpired as e:
            out, rc = (e.stdout or b"").decode(errors="replace") if isinstance(e.stdout, bytes) else (e.stdout or ""), None
        crashes = record.read_text().split() if record.exists() else []
    # pytest exit codes: 0 all passed, 1 some failed, 2 interrupted, 3 internal error, 4 usage, 5 none collected
    fate = {0: "survived", 1: "killed"}.get(rc, "timeout" if rc is None else f"error (rc {rc})")
    summary = [ln for ln in out.splitlines() if ln.startswith("FAILED ")]
    failed = [ln.split(" ")[1] for ln in summary]
    # a kill must come from an assertion on the property, not an incidental crash: the final exception of
    # every failing test (recorded by the plugin below) must be an assertion failure, raised in the test body
    kinds = set(crashes)
    if fate == "killed" and (not kinds or not kinds <= {"call:AssertionError", "call:assert", "call:Failed"}):
        fate = f"crashed ({', '.join(sorted(kinds)) or 'no failure recorded'})"
    return dict(name=m.name, fate=fate, seconds=round(time.time() - t0), failed=failed, tail=out[-1500:])


def _table(ms: list[Mutant], results: list[dict]) -> str:
    lines = ["| mutant | planted | where | killed by | property asserted | fate | s |", "|---|---|---|---|---|---|---|"]
    for m, r in zip(ms, results):
        where = ", ".join(sorted({f for f, _, _ in m.edits}))
        by = "<br>".join(r["failed"]) if r["failed"] else "<br>".join(m.tests)
        lines.append(f"| `{m.name}` | {'issue 17' if m.planted else ''} | `{where}` | {by} | {m.why} | "
                     f"**{r['fate']}** | {r['seconds']} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--list", action="store_true", help="list the mutants and their tests, run nothing")
    ap.add_argument("--only", action="append", default=[], metavar="NAME", help="run this mutant (repeatable)")
    ap.add_argument("--fast", action="store_true", help="only the mutants marked fast (the CI subset)")
    ap.add_argument("--timeout", type=int, default=900, help="seconds per mutant's test run (default 900)")
    ap.add_argument("--markdown", type=Path, help="also write the result table to this Markdown file")
    ap.add_argument("--python", default=sys.executable, help="interpreter that runs the tests")
    a = ap.parse_args(argv)
    names = {m.name for m in MUTANTS}
    unknown = [n for n in a.only if n not in names]
    if unknown:
        raise SystemExit(f"unknown mutant(s) {unknown}; available: {', '.join(sorted(names))}")
    ms = [m for m in MUTANTS if (not a.only or m.name in a.only) and (not a.fast or m.fast)]
    if a.list:
        for m in ms:
            print(f"{m.name:40s} {'planted ' if m.planted else ''}{'fast ' if m.fast else ''}-> {' '.join(m.tests)}")
        return 0
    cache = ROOT / ".jax_cache"
    results = []
    for m in ms:
        r = run_one(m, a.timeout, a.python, cache)
        results.append(r)
        print(f"{m.name:40s} {r['fate']:10s} {r['seconds']:5d} s  {' '.join(r['failed'])}", flush=True)
        if r["fate"] not in ("killed", "survived"):
            print(r["tail"], flush=True)
    table = _table(ms, results)
    print("\n" + table)
    if a.markdown:
        n_k = sum(r["fate"] == "killed" for r in results)
        a.markdown.parent.mkdir(parents=True, exist_ok=True)
        a.markdown.write_text(
            "# Mutation check (last result)\n\n"
            "Generated by `python scripts/mutants.py --markdown docs/mutants.md`: each mutant is one bug planted in "
            "a temporary copy of the repository; only the tests named for it run. **killed** = those tests failed "
            "(they assert the property in the table), **survived** = they passed.\n\n"
            f"{n_k} of {len(results)} killed ({time.strftime('%Y-%m-%d')}, {sum(r['seconds'] for r in results)} s "
            "on a shared 2-core CPU machine).\n\n" + table + "\n")
    return 0 if all(r["fate"] == "killed" for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
