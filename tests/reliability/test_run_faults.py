"""Runs that know who they are: fingerprints, refused foreign/stale run directories, verified resume."""

import json
import os
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx

from brainvla_jax.train import rundir
from brainvla_jax.train.checkpoint import Checkpointer
from brainvla_jax.train.loop import CsvLog, LoopConfig, fit, make_train_step
from brainvla_jax.train.state import TrainState

from .conftest import assert_user_error, invoke, popen_py, snapshot


class _Lin(nnx.Module):
    def __init__(self):
        self.w = nnx.Param(jnp.arange(6.0).reshape(3, 2) / 10)


def _state():
    return TrainState.create(_Lin(), optax.sgd(0.1), seed=0)


def _loss(model, batch, key):
    return jnp.mean((batch["x"] @ model.w.value - batch["y"]) ** 2), {}


def _batch(step):
    r = np.random.default_rng(step)
    return {"x": r.normal(size=(4, 3)).astype(np.float32), "y": r.normal(size=(4, 2)).astype(np.float32)}


def _biggest_file(d: Path) -> Path:
    return max((p for p in d.rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)


def _flip(p: Path):
    b = bytearray(p.read_bytes())
    b[len(b) // 2] ^= 0x01
    p.write_bytes(bytes(b))


def _fit(d, steps, resume):
    cfg = LoopConfig(total_steps=steps, ckpt_dir=str(d), ckpt_every=1, keep=5, resume=resume, progress=False,
                     log_path=str(d) + ".csv")
    return fit(_state(), make_train_step(_loss), _batch, cfg)


@pytest.mark.parametrize("damage", ["bitflip", "truncate", "delete"])
def test_resume_skips_a_damaged_latest_checkpoint(tmp_path, damage, capsys):
    ref, _ = _fit(tmp_path / "ref", 4, False)
    d = tmp_path / "run"
    _fit(d, 3, False)
    f = _biggest_file(d / "3")
    if damage == "bitflip":
        _flip(f)
    elif damage == "truncate":
        f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    else:
        f.unlink()
    state, hist = _fit(d, 4, True)
    assert "skipping checkpoint 3" in capsys.readouterr().err
    # resumed from step 2 and replayed steps 3-4: bit-identical to the uninterrupted run
    np.testing.assert_array_equal(np.asarray(state.params["w"].value), np.asarray(ref.params["w"].value))


def test_checkpoint_with_nan_is_not_restored(tmp_path):
    s = _state()
    bad = s.replace(params=jax.tree.map(lambda x: x * jnp.nan, s.params))
    with Checkpointer(tmp_path / "c") as ck:
        ck.save(1, s)
        ck.save(2, bad)
        with pytest.raises(ValueError, match="NaN"):
            ck.restore(s, 2)
        _, _, step = ck.restore_valid(s)
    assert step == 1


def test_checkpoint_of_another_run_is_skipped(tmp_path, capsys):
    s = _state()
    with Checkpointer(tmp_path / "c") as ck:
        ck.save(1, s, {"run_id": "mine"})
        ck.save(2, s, {"run_id": "theirs"})
        _, _, step = ck.restore_valid(s, run_id="mine")
    assert step == 1 and "another run" in capsys.readouterr().err


def test_csv_log_row_cut_by_a_kill_is_dropped(tmp_path):
    p = tmp_path / "log.csv"
    p.write_text("step,loss,time\n1,0.5,0.1\n2,0.4,0.2\n3,0.")
    log = CsvLog(str(p), resume_step=2)
    assert [r["step"] for r in log.rows] == [1, 2]
    assert p.read_text().strip().splitlines()[-1].startswith("2,")


# ---- run directories ------------------------------------------------------------------------------------------

FP = rundir.fingerprint("stage_x", config={"lr": 1e-3, "preset": "debug"}, data={"content_sha256": "abc"}, seed=0)


def test_fresh_run_records_its_fingerprint(tmp_path):
    rd = rundir.prepare_run_dir(tmp_path / "r", FP, resume=False, budget={"steps": 3})
    rec = json.loads((tmp_path / "r" / "run.json").read_text())
    assert rec["run_id"] == rd.run_id == rundir.digest(FP) and rec["budget"] == {"steps": 3}


def test_resume_into_another_run_is_refused_and_says_why(tmp_path):
    d = tmp_path / "r"
    rundir.prepare_run_dir(d, FP, resume=False)
    (d / "log.csv").write_text("step\n1\n")
    other = rundir.fingerprint("stage_x", config={"lr": 1e-3, "preset": "tiny-d1"}, data={"content_sha256": "abc"}, seed=0)
    before = snapshot(d)
    with pytest.raises(ValueError, match=r"another run.*config\.preset: 'debug' \(that run\) vs 'tiny-d1'.*--force"):
        rundir.prepare_run_dir(d, other, resume=True)
    assert snapshot(d) == before


def test_fresh_run_into_a_directory_of_this_run_needs_resume_or_force(tmp_path):
    d = tmp_path / "r"
    rundir.prepare_run_dir(d, FP, resume=False)
    (d / "ckpt").mkdir()
    with pytest.raises(ValueError, match="already holds this run.*--resume"):
        rundir.prepare_run_dir(d, FP, resume=False)
    assert (d / "ckpt").exists()


def test_unidentified_outputs_are_refused_then_forced_away(tmp_path):
    d = tmp_path / "r"
    (d / "checkpoint-000005").mkdir(parents=True)
    (d / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="unidentified run.*checkpoint-000005"):
        rundir.prepare_run_dir(d, FP, resume=True)
    rundir.prepare_run_dir(d, FP, resume=False, force=True)
    assert not (d / "checkpoint-000005").exists() and (d / "notes.txt").read_text() == "mine"


def test_unreadable_run_json_is_refused(tmp_path):
    d = tmp_path / "r"
    d.mkdir()
    (d / "run.json").write_text('{"run_id": "ab')
    with pytest.raises(ValueError, match="run.json is unreadable"):
        rundir.prepare_run_dir(d, FP, resume=True)


def test_resume_into_an_empty_directory_says_so(tmp_path, capsys):
    rd = rundir.prepare_run_dir(tmp_path / "new", FP, resume=True)
    assert not rd.resume and "no earlier run here; starting from step 0" in capsys.readouterr().err


@pytest.mark.parametrize("value", [0, -3])
def test_count_rejects_non_positive(value):
    with pytest.raises(ValueError, match="--steps must be >= 1"):
        rundir.count(value, 10)
    assert rundir.count(None, 10) == 10


def test_fit_in_a_run_directory_refuses_another_run_and_skips_its_checkpoints(tmp_path, capsys):
    d = tmp_path / "r"
    rd = rundir.prepare_run_dir(d, FP, resume=False, artifacts=("ckpt", "log.csv"))
    cfg = LoopConfig(total_steps=3, ckpt_dir=str(d / "ckpt"), ckpt_every=1, log_path=str(d / "log.csv"),
                     progress=False)
    fit(_state(), make_train_step(_loss), _batch, cfg, run_id=rd.run_id)
    other = rundir.fingerprint("stage_x", config={"lr": 1e-2, "preset": "debug"}, data={"content_sha256": "abc"}, seed=0)
    before = snapshot(d)
    with pytest.raises(ValueError, match=r"another run.*config\.lr: 0\.001 \(that run\) vs 0\.01"):
        rundir.prepare_run_dir(d, other, resume=True, artifacts=("ckpt", "log.csv"))
    assert snapshot(d) == before
    # checkpoints that carry another run's id are never resumed from: that run starts from step 0
    resumed = LoopConfig(**{**cfg.__dict__, "resume": True, "total_steps": 4})
    state, hist = fit(_state(), make_train_step(_loss), _batch, resumed, run_id=rundir.digest(other))
    assert hist.start_step == 0 and int(state.step) == 4
    assert capsys.readouterr().err.count("belongs to another run") == 3
    state, hist = fit(_state(), make_train_step(_loss), _batch, resumed, run_id=rundir.digest(other))
    assert hist.start_step == 4  # its own checkpoint now


# ---- stage B and C through the CLI ------------------------------------------------------------------------------

def _copy_run(policy_run, tmp_path):
    d = tmp_path / "policy"
    shutil.copytree(policy_run["dir"], d, symlinks=True)
    (d / "run.json").exists()
    return d


def test_policy_final_is_a_relative_link_that_survives_a_move(policy_run, tmp_path):
    d = _copy_run(policy_run, tmp_path)
    assert not os.path.isabs(os.readlink(d / "final"))
    moved = tmp_path / "moved"
    d.rename(moved)
    assert (moved / "final" / "checksums.json").is_file()


def test_rerun_without_resume_is_refused_and_nothing_changes(policy_run, tmp_path):
    d = _copy_run(policy_run, tmp_path)
    before = snapshot(d)
    r = invoke("train-policy", "--store", policy_run["store"], "--out", d, "--preset", "debug-d2", "--steps", 2)
    assert_user_error(r, "already holds this run", "--resume")
    assert snapshot(d) == before


def test_resume_with_another_config_is_refused(policy_run, tmp_path):
    d = _copy_run(policy_run, tmp_path)
    before = snapshot(d)
    r = invoke("train-policy", "--store", policy_run["store"], "--out", d, "--preset", "debug-d2", "--no-lora",
               "--resume")
    assert_user_error(r, "another run", "lora")
    assert snapshot(d) == before


def test_resume_skips_a_corrupt_latest_policy_checkpoint(policy_run, tmp_path):
    d = _copy_run(policy_run, tmp_path)
    _flip(_biggest_file(d / "checkpoint-000002"))
    r = invoke("train-policy", "--store", policy_run["store"], "--out", d, "--preset", "debug-d2", "--steps", 2,
               "--resume")
    assert r.exit_code == 0, r.output
    assert "skipping checkpoint-000002: checksum mismatch" in r.output
    assert os.readlink(d / "final") == "checkpoint-000002"
    assert (d / "checkpoint-000001").is_dir()  # the earlier checkpoint is kept


@pytest.mark.parametrize("cmd", ["train-policy", "train-encoder"])
@pytest.mark.parametrize("steps", ["0", "-3"])
def test_non_positive_steps_are_refused(debug_stores, tmp_path, cmd, steps):
    r = invoke(cmd, "--store", debug_stores["m2"], "--out", tmp_path / "o", "--preset", "debug-d2", "--steps", steps)
    assert r.exit_code == 2 and "--steps" in r.output and not (tmp_path / "o").exists()


@pytest.mark.parametrize("cmd", ["train-policy", "train-encoder", "baselines"])
def test_preset_dataset_must_match_the_store(debug_stores, tmp_path, cmd):
    r = invoke(cmd, "--store", debug_stores["m2"], "--out", tmp_path / "o", "--preset", "debug")
    assert_user_error(r, "is for dataset h1", "holds m2")


def test_a_run_directory_in_use_is_refused(policy_run, tmp_path):
    d = _copy_run(policy_run, tmp_path)
    holder = popen_py(f"from brainvla_jax import outputs; import time\n"
                      f"outputs.hold_dir({str(d)!r}, 'run directory'); print('held', flush=True); time.sleep(60)")
    try:
        assert holder.stdout.readline().strip() == "held"
        r = invoke("train-policy", "--store", policy_run["store"], "--out", d, "--preset", "debug-d2", "--resume")
        assert_user_error(r, "another process is writing the run directory")
    finally:
        holder.kill()
        holder.wait()


@pytest.fixture(scope="module")
def encoder_run(policy_run, tmp_path_factory):
    d = tmp_path_factory.mktemp("rel_enc") / "enc"
    r = invoke("train-encoder", "--store", policy_run["store"], "--out", d, "--preset", "debug-d2",
               "--policy", policy_run["dir"], "--objective", "align")
    assert r.exit_code == 0, r.output
    return d


def test_stage_c_rerun_and_other_objective_are_refused(encoder_run, policy_run):
    before = snapshot(encoder_run)
    r = invoke("train-encoder", "--store", policy_run["store"], "--out", encoder_run, "--preset", "debug-d2",
               "--policy", policy_run["dir"], "--objective", "align")
    assert_user_error(r, "already holds this run")
    r = invoke("train-encoder", "--store", policy_run["store"], "--out", encoder_run, "--preset", "debug-d2",
               "--policy", policy_run["dir"], "--objective", "both", "--resume")
    assert_user_error(r, "another run", "objective")
    assert snapshot(encoder_run) == before


def test_stage_c_resume_survives_a_damaged_checkpoint_and_a_truncated_sidecar(encoder_run, policy_run, tmp_path):
    d = tmp_path / "enc"
    shutil.copytree(encoder_run, d, symlinks=True)
    (d / "early_stopping.json").write_text('{"best": 0.')
    _flip(_biggest_file(d / "ckpt" / "2"))
    r = invoke("train-encoder", "--store", policy_run["store"], "--out", d, "--preset", "debug-d2",
               "--policy", policy_run["dir"], "--objective", "align", "--resume")
    assert r.exit_code == 0, r.output
    assert "skipping checkpoint 2" in r.output and "'step': 2" in r.output
    assert json.loads((d / "early_stopping.json").read_text())["best_step"] is not None
