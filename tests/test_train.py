"""Training machinery: train steps, sharding parity, external gradients, checkpoints, SIGKILL + resume
bit-identity, early stopping, CSV logs, and the POYO baseline's training.

Run as a script (``python tests/test_train.py --dir D --total N``) it is the child trainer that the
kill/resume test starts in a subprocess.
"""

from __future__ import annotations

import argparse
import csv
import os
import signal
import subprocess
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # tests/host_trainer.py

if __name__ == "__main__":  # child trainer: same platform setup as tests/conftest.py
    os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from flax import nnx  # noqa: E402

from brainvla_jax.encoder import END, SPIKE, START, SpikeEncoder, encoder_config  # noqa: E402
from brainvla_jax.train import (  # noqa: E402
    Checkpointer, EncoderTrainModel, LoopConfig, TrainState, apply_external_grad, encoder_latents,
    external_action_loss, fit, make_encoder_step, make_optimizer,
)

CFG = encoder_config("debug")
N_UNITS = CFG.n_units


def token_batch(step: int, seed: int = 0, b: int = 16, n_spikes: int = 32, n_ids: int = 4):
    """A synthetic alignment batch, a pure function of (seed, step). Spikes of instruction k come
    mostly from units 4k..4k+3 so the alignment is learnable."""
    r = np.random.default_rng([seed, step])
    ids = r.integers(0, n_ids, b)
    su = np.where(r.random((b, n_spikes)) < 0.8, 4 * ids[:, None] + r.integers(0, 4, (b, n_spikes)),
                  r.integers(0, N_UNITS, (b, n_spikes)))
    unit = np.concatenate([np.broadcast_to(np.repeat(np.arange(N_UNITS), 2), (b, 2 * N_UNITS)), su], 1)
    typ = np.concatenate([np.broadcast_to(np.tile([START, END], N_UNITS), (b, 2 * N_UNITS)),
                          np.full((b, n_spikes), SPIKE)], 1)
    t = np.concatenate([np.broadcast_to(np.tile([0.0, 1.0], N_UNITS), (b, 2 * N_UNITS)),
                        r.random((b, n_spikes))], 1)
    mask = np.ones(unit.shape, bool)
    mask[:, -4:] = r.random((b, 4)) < 0.5  # some padding
    lang = np.random.default_rng(123).standard_normal((n_ids, CFG.out_dim)).astype(np.float32)
    return {"unit": unit.astype(np.int32), "time": t.astype(np.float32), "type": typ.astype(np.int32),
            "mask": mask, "instruction_ids": ids.astype(np.int32), "z_lang": lang[ids]}


def new_state(seed: int = 0, lr: float = 3e-3) -> TrainState:
    model = EncoderTrainModel(SpikeEncoder(CFG, nnx.Rngs(seed)))
    return TrainState.create(model, make_optimizer(lr, total_steps=1000), seed)


def leaves(tree):
    return [np.asarray(x) for x in jax.tree.leaves(tree)]


ALIGN_STEP = make_encoder_step("align")


# ---------------------------------------------------------------------------------------------- child


def _child(argv):
    p = argparse.ArgumentParser()
    p.add_argument("--dir", required=True)
    p.add_argument("--total", type=int, default=24)
    p.add_argument("--sleep", type=float, default=0.0)
    p.add_argument("--resume", action="store_true")
    a = p.parse_args(argv)
    cache = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".jax_cache")
    jax.config.update("jax_compilation_cache_dir", os.path.abspath(cache))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)

    def batch_fn(step):
        time.sleep(a.sleep)  # slows the run so the parent can kill it mid-way; does not change results
        return token_batch(step)

    val = token_batch(10_000)
    ev = jax.jit(lambda s, b: make_encoder_step("align")(s, b)[1]["align_loss"])

    def eval_fn(state):
        return {"align_loss": float(ev(state, val))}

    cfg = LoopConfig(total_steps=a.total, ckpt_every=4, eval_every=4, patience=100, monitor="align_loss",
                     log_path=os.path.join(a.dir, "log.csv"), ckpt_dir=os.path.join(a.dir, "ckpt"),
                     resume=a.resume, keep=2, progress=False)
    state, hist = fit(new_state(), ALIGN_STEP, batch_fn, cfg, eval_fn=eval_fn)
    np.savez(os.path.join(a.dir, "final.npz"), *leaves(state.params), *leaves(state.opt_state),
             step=np.asarray(state.step), best_step=np.asarray(hist.best_step))


if __name__ == "__main__":
    _child(sys.argv[1:])
    sys.exit(0)

import pytest  # noqa: E402

# ---------------------------------------------------------------------------------------------- steps


def test_train_state_split_merge_round_trip():
    st = new_state()
    model = st.model()
    assert isinstance(model, EncoderTrainModel)
    for a, b in zip(leaves(nnx.state(model, nnx.Param)), leaves(st.params), strict=True):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="uint32"):
        TrainState.create(model, make_optimizer(), jax.random.key(0))


def test_align_step_learns_and_compiles_once():
    traces = []

    def counted(state, batch):
        traces.append(1)  # runs at trace time only
        return ALIGN_STEP(state, batch)

    state, hist = fit(new_state(), counted, token_batch, LoopConfig(total_steps=30, progress=False))
    losses = hist.column("align_loss")
    assert len(traces) == 1
    assert int(state.step) == 30 and len(losses) == 30
    assert np.mean(losses[-5:]) < np.mean(losses[:5]) - 0.2
    assert all(np.isfinite(losses))


def test_sharded_step_equals_single_device_step():
    assert len(jax.devices()) == 8, "conftest sets 8 fake CPU devices"
    mesh = jax.sharding.Mesh(np.array(jax.devices()), ("data",))
    cfg = LoopConfig(total_steps=4, progress=False)
    s1, h1 = fit(new_state(), ALIGN_STEP, token_batch, cfg)
    s8, h8 = fit(new_state(), ALIGN_STEP, token_batch, cfg, mesh=mesh)
    for a, b in zip(leaves(s1.params), leaves(s8.params)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(h1.column("loss"), h8.column("loss"), rtol=1e-5)
    # the params really moved (the comparison is not between two untouched inits)
    assert max(float(np.abs(a - b).max()) for a, b in zip(leaves(s1.params), leaves(new_state().params))) > 1e-3
    with pytest.raises(ValueError, match="divisible"):
        fit(new_state(), ALIGN_STEP, lambda s: token_batch(s, b=12), cfg, mesh=mesh)


def _action_loss(z, batch, key):
    """A pure-JAX stand-in for the policy's action loss: regress the pooled latents onto targets."""
    return jnp.mean((z.mean(1)[:, :2] - batch["target"]) ** 2), {}


def test_external_gradient_equals_in_graph_loss():
    """Stage C path: Z -> (outside) dL/dZ -> external_action_loss, and the fully external
    apply_external_grad path, both equal the step with the JAX action loss in the graph."""
    batch = dict(token_batch(0))
    batch["target"] = np.random.default_rng(1).standard_normal((16, 2)).astype(np.float32)
    state = new_state()
    for objective in ("action", "both"):
        ref, m_ref = jax.jit(make_encoder_step(objective, action_loss_fn=_action_loss))(state, batch)
        z = jax.jit(encoder_latents)(state, batch)
        (l_act, _), dz = jax.value_and_grad(_action_loss, has_aux=True)(z, batch, None)
        ext_batch = dict(batch, dL_dZ=np.asarray(dz), action_loss=float(l_act))
        ext, m_ext = jax.jit(make_encoder_step(objective, action_loss_fn=external_action_loss))(state, ext_batch)
        for a, b in zip(leaves(ref.params), leaves(ext.params)):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(float(m_ext["loss"]), float(m_ref["loss"]), rtol=1e-5)

    # fully external (stage C): jax.vjp of the encoder forward returns Z and a pullback (a pytree, so it
    # crosses jit); the torch side turns Z into dL/dZ; the pullback gives param grads; optax updates.
    key = jax.random.fold_in(state.step_key(), 0)

    @jax.jit
    def forward_vjp(state, batch):
        from brainvla_jax.encoder import encode_tokens
        return jax.vjp(lambda p: encode_tokens(state.model(p).encoder, batch, dropout_key=key), state.params)

    z, pullback = forward_vjp(state, batch)
    dz = jax.grad(lambda z: _action_loss(z, batch, None)[0])(z)  # stands in for the torch backward
    (grads,) = jax.jit(lambda pb, g: pb(g))(pullback, dz)
    ext2 = jax.jit(apply_external_grad)(state, grads)
    ref, _ = jax.jit(make_encoder_step("action", action_loss_fn=_action_loss))(state, batch)
    for a, b in zip(leaves(ref.params), leaves(ext2.params)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
    assert int(ext2.step) == 1
    with pytest.raises(ValueError, match="structure"):
        apply_external_grad(state, {"x": jnp.zeros(3)})


def test_frozen_filter_keeps_the_rest_fixed():
    model = EncoderTrainModel(SpikeEncoder(CFG, nnx.Rngs(0)))
    only_proj = nnx.All(nnx.Param, nnx.PathContains("proj"))
    st = TrainState.create(model, make_optimizer(1e-2), 0, trainable=only_proj)
    st2, _ = jax.jit(ALIGN_STEP)(st, token_batch(0))
    assert len(leaves(st.params)) == 2 and len(leaves(st.frozen)) > 10  # only proj (kernel, bias) trains
    for a, b in zip(leaves(st2.frozen), leaves(st.frozen), strict=True):
        np.testing.assert_array_equal(a, b)
    assert any(float(np.abs(a - b).max()) > 0 for a, b in zip(leaves(st2.params), leaves(st.params)))


def test_weight_decay_skips_scalars_and_vectors():
    from brainvla_jax.train import decay_mask
    mask = decay_mask(new_state().params)
    flat = {jax.tree_util.keystr(k): v for k, v in jax.tree_util.tree_leaves_with_path(mask)}
    assert not flat[next(k for k in flat if "log_scale" in k)]
    assert flat[next(k for k in flat if "unit_emb" in k)]


# ---------------------------------------------------------------------------------------------- checkpoints


def test_checkpoint_round_trip_keep_and_errors(tmp_path):
    st, _ = jax.jit(ALIGN_STEP)(new_state(), token_batch(0))
    ck = Checkpointer(tmp_path / "ck", keep=2)
    for s in (1, 2, 3):
        ck.save(s, st, {"note": s})
    assert ck.all_steps() == [2, 3]
    restored, meta = ck.restore(like=new_state())
    assert meta == {"note": 3}
    for a, b in zip(leaves(restored), leaves(st)):
        np.testing.assert_array_equal(a, b)
    assert restored.graphdef == st.graphdef
    wider = TrainState.create(EncoderTrainModel(SpikeEncoder(encoder_config("debug", dim=48), nnx.Rngs(0))),
                              make_optimizer(), 0)
    with pytest.raises(ValueError, match="same config"):
        ck.restore(like=wider)
    ck.close()
    with pytest.raises(ValueError, match="no checkpoint"):
        Checkpointer(tmp_path / "empty").restore(like=st)


def test_best_checkpointer_keeps_the_best_value_not_the_newest(tmp_path):
    """fit's ``best/`` manager: orbax's best_fn decides what stays (a worse save is dropped, also on reopen)."""
    st = new_state()
    ck = Checkpointer(tmp_path / "best", keep=1, best_mode="min")
    ck.save(2, st, {"value": 3.0})
    ck.save(4, st, {"value": 2.0})
    ck.save(6, st, {"value": 2.5})
    assert ck.all_steps() == [4]
    ck.close()
    with Checkpointer(tmp_path / "best", keep=1, best_mode="max") as hi:
        hi.save(8, st, {"value": 2.1})
        assert hi.all_steps() == [8] and hi.restore(like=st)[1] == {"value": 2.1}
    with pytest.raises(ValueError, match="best_mode"):
        Checkpointer(tmp_path / "x", best_mode="lowest")


def _read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _run_child(d, *extra, sleep=0.0, wait=True):
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    cmd = [sys.executable, os.path.abspath(__file__), "--dir", str(d), "--sleep", str(sleep), *extra]
    p = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    if wait:
        out, _ = p.communicate(timeout=300)
        assert p.returncode == 0, out.decode()[-3000:]
    return p


@pytest.mark.slow
def test_sigkill_then_resume_is_bit_identical(tmp_path):
    full, killed = tmp_path / "full", tmp_path / "killed"
    full.mkdir(), killed.mkdir()
    _run_child(full)

    p = _run_child(killed, sleep=0.3, wait=False)
    ck_dir, log = killed / "ckpt", killed / "log.csv"
    deadline = time.time() + 240
    while time.time() < deadline:
        steps = [int(x) for x in os.listdir(ck_dir) if x.isdigit()] if ck_dir.exists() else []
        rows = _read_csv(log) if log.exists() else []
        # kill after a checkpoint exists and the log has run past it (rows to be dropped on resume)
        if steps and max(steps) >= 8 and rows and int(rows[-1]["step"]) >= max(steps) + 2:
            break
        if p.poll() is not None:
            break
        time.sleep(0.05)
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    assert p.returncode == -signal.SIGKILL, "the run finished before it could be killed"
    assert not (killed / "final.npz").exists()
    last_ckpt = max(int(x) for x in os.listdir(ck_dir) if x.isdigit())
    assert int(_read_csv(log)[-1]["step"]) > last_ckpt

    _run_child(killed, "--resume")
    a, b = np.load(full / "final.npz"), np.load(killed / "final.npz")
    assert sorted(a.files) == sorted(b.files)
    for k in a.files:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)  # bit-identical
    ra, rb = _read_csv(full / "log.csv"), _read_csv(log)
    assert [r["step"] for r in rb] == [str(s) for s in range(1, 25)]  # no duplicated or missing rows
    for x, y in zip(ra, rb):
        assert {k: v for k, v in x.items() if k != "time"} == {k: v for k, v in y.items() if k != "time"}
    assert "val_align_loss" in ra[0].keys()


def test_early_stopping_and_best_state(tmp_path):
    vals = iter([3.0, 2.0, 2.5, 2.6, 2.7, 1.0])
    seen = []

    def eval_fn(state):
        seen.append(int(state.step))
        return {"loss": next(vals)}

    cfg = LoopConfig(total_steps=60, eval_every=2, patience=3, log_path=str(tmp_path / "log.csv"),
                     ckpt_dir=str(tmp_path / "ck"), progress=False)
    state, hist = fit(new_state(), ALIGN_STEP, token_batch, cfg, eval_fn=eval_fn)
    assert seen == [2, 4, 6, 8, 10]  # 3 non-improving evaluations after the best (step 4) -> stop
    assert hist.stopped_early and int(state.step) == 10
    assert hist.best_step == 4 and hist.best_value == 2.0
    assert int(hist.best_state.step) == 4
    rows = _read_csv(tmp_path / "log.csv")
    assert [r["step"] for r in rows] == [str(s) for s in range(1, 11)]
    assert rows[3]["val_loss"] == "2.0" and rows[2]["val_loss"] == ""
    # resuming a stopped run does nothing more, and still knows its best
    state2, hist2 = fit(new_state(), ALIGN_STEP, token_batch,
                        LoopConfig(**{**cfg.__dict__, "resume": True}), eval_fn=eval_fn)
    assert int(state2.step) == 10 and hist2.best_step == 4 and int(hist2.best_state.step) == 4
    assert len(hist2.rows) == 10


def test_loop_config_validation():
    with pytest.raises(ValueError, match="ckpt_dir"):
        LoopConfig(total_steps=3, resume=True)
    with pytest.raises(ValueError, match="patience"):
        LoopConfig(total_steps=3, patience=0)
    with pytest.raises(ValueError, match="eval_fn"):
        fit(new_state(), ALIGN_STEP, token_batch, LoopConfig(total_steps=1, patience=2))


# ---------------------------------------------------------------------------------------------- POYO


def test_train_poyo_learns_velocity(tmp_path):
    from brainvla_jax.baselines.poyo import POYOTrainConfig, poyo_config, train_poyo

    def batch(step, seed=0):
        b = token_batch(step, seed=seed)
        ids = b["instruction_ids"]
        vel = np.stack([np.cos(ids * np.pi / 2), np.sin(ids * np.pi / 2)], -1).astype(np.float32)
        return {k: b[k] for k in ("unit", "time", "type", "mask")} | {"target": vel[:, None, :]}

    val = [batch(1000 + i) for i in range(2)]
    cfg = POYOTrainConfig(model=poyo_config("debug"), total_steps=60, eval_every=20, patience=6, lr=3e-3,
                          log_path=str(tmp_path / "poyo.csv"), progress=False)
    model, hist = train_poyo(batch, val, cfg)
    mse = hist.column("val_mse")
    assert len(mse) == 3 and mse[-1] < 0.5 * np.var(np.concatenate([v["target"] for v in val]))
    pred = model(val[0]["unit"], val[0]["time"], val[0]["type"], val[0]["mask"])
    assert pred.shape == (16, 1, 2)


# ---------------------------------------------------------------------------------------------- the one loop

ES_TABLE = {2: 2.0, 4: 3.0, 6: 2.5, 8: 2.6, 10: 1.0, 12: 0.5}  # best at 2; patience 3 -> stops at 8


def _no_time(rows):
    return [{k: v for k, v in r.items() if k != "time"} for r in rows]


def test_host_numpy_step_trains_through_the_loop_without_jax(tmp_path):
    """run.py loaded on its own (no brainvla_jax.train package, so no jax) trains a pure-numpy step."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    code = f"""
import importlib.util, sys
sys.path.insert(0, {os.path.join(root, "tests")!r})
spec = importlib.util.spec_from_file_location("standalone_run", {os.path.join(root, "brainvla_jax", "train", "run.py")!r})
run = importlib.util.module_from_spec(spec); sys.modules[spec.name] = run; spec.loader.exec_module(run)
import host_trainer as ht
state, hist = ht.train(run, {str(tmp_path)!r}, 40, keep=2)
losses = hist.column("loss")
assert len(losses) == 40 and losses[-1] < 0.02 * losses[0], losses
assert abs(state["w"] - ht.W_TRUE).max() < 0.05
import os
kept = sorted(int(f[:-4]) for f in os.listdir({str(tmp_path / "ckpt")!r}) if f.endswith(".npz"))
assert kept == sorted({{36, 40, hist.best_step}}) and hist.best_step % 2 == 0, (kept, hist.best_step)  # last 2 + best
assert "jax" not in sys.modules and "torch" not in sys.modules, [m for m in sys.modules if m.startswith(("jax", "torch"))]
print("ok")
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         env={"PATH": "/usr/bin:/bin", "PYTHONPATH": root})
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-3000:]


def test_host_loop_keeps_the_best_checkpoint_when_pruning(tmp_path):
    from brainvla_jax.train import run
    import host_trainer as ht

    _, hist = ht.train(run, tmp_path, 12, table=ES_TABLE | {4: 1.5}, keep=1, ckpt_every=2)
    assert hist.best_step == 12 and ht.NpzCheckpoints(tmp_path / "ckpt").steps() == [12]
    _, hist = ht.train(run, tmp_path / "b", 12, table={**ES_TABLE, 10: 2.9, 12: 2.9}, keep=1, ckpt_every=2)
    assert hist.best_step == 2 and ht.NpzCheckpoints(tmp_path / "b" / "ckpt").steps() == [2, 12]


def test_host_run_interrupted_then_resumed_equals_straight(tmp_path):
    """Stopped after 7 steps (checkpoint at 4, logs past it), resumed: the same final state, the same train and
    eval logs (no duplicated or stale rows), and the same early stop at step 8 (patience count restored)."""
    from brainvla_jax.train import run
    import host_trainer as ht

    kw = dict(table=ES_TABLE, patience=3)
    ref, href = ht.train(run, tmp_path / "a", 12, **kw)
    assert href.stopped_early and ref["step"] == 8 and href.best_step == 2
    with pytest.raises(ht.Interrupted):
        ht.train(run, tmp_path / "b", 12, stop_at=7, **kw)
    assert [r["step"] for r in _read_csv(tmp_path / "b" / "eval.csv")] == ["2", "4", "6"]  # 6: past the checkpoint
    assert ht.NpzCheckpoints(tmp_path / "b" / "ckpt").steps() == [2, 4]
    got, hist = ht.train(run, tmp_path / "b", 12, resume=True, **kw)
    assert hist.start_step == 4
    assert hist.stopped_early and got["step"] == 8 and hist.best_step == 2 and hist.best_value == 2.0
    np.testing.assert_array_equal(got["w"], ref["w"])
    for name in ("log.csv", "eval.csv"):
        assert _no_time(_read_csv(tmp_path / "b" / name)) == _no_time(_read_csv(tmp_path / "a" / name)), name
    assert [r["step"] for r in _read_csv(tmp_path / "b" / "eval.csv")] == ["2", "4", "6", "8"]
    # a stopped run stays stopped
    again, h3 = ht.train(run, tmp_path / "b", 12, resume=True, **kw)
    assert again["step"] == 8 and h3.stopped_early and len(h3.rows) == 8


class _Tiny(nnx.Module):
    def __init__(self):
        self.w = nnx.Param(jnp.arange(6.0).reshape(3, 2) / 10)


def _tiny_loss(model, batch, key):
    return jnp.mean((batch["x"] @ model.w[...] - batch["y"]) ** 2), {}


def _tiny_batch(step):
    r = np.random.default_rng(step)
    return {"x": r.normal(size=(4, 3)).astype(np.float32), "y": r.normal(size=(4, 2)).astype(np.float32)}


def test_fit_interrupted_then_resumed_equals_straight(tmp_path):
    """The JAX front end: the same interruption as the host test, through fit and orbax checkpoints."""
    import optax

    class Stop(Exception):
        pass

    def run_fit(d, resume=False, stop_at=None):
        def batch_fn(s):
            if stop_at is not None and s >= stop_at:
                raise Stop
            return _tiny_batch(s)

        cfg = LoopConfig(total_steps=12, ckpt_every=4, eval_every=2, patience=3, log_path=str(d / "log.csv"),
                         ckpt_dir=str(d / "ck"), resume=resume, progress=False)
        state = TrainState.create(_Tiny(), optax.adam(0.05), seed=0)
        return fit(state, make_train_step(_tiny_loss), batch_fn, cfg,
                   eval_fn=lambda st: {"loss": ES_TABLE[int(st.step)]})

    from brainvla_jax.train import make_train_step

    ref, href = run_fit(tmp_path / "a")
    assert href.stopped_early and int(ref.step) == 8
    with pytest.raises(Stop):
        run_fit(tmp_path / "b", stop_at=7)
    assert int(_read_csv(tmp_path / "b" / "log.csv")[-1]["step"]) == 7
    got, hist = run_fit(tmp_path / "b", resume=True)
    assert hist.start_step == 4 and hist.stopped_early and int(got.step) == 8
    assert hist.best_step == 2 and int(hist.best_state.step) == 2
    np.testing.assert_array_equal(np.asarray(got.params["w"][...]), np.asarray(ref.params["w"][...]))
    assert _no_time(_read_csv(tmp_path / "b" / "log.csv")) == _no_time(_read_csv(tmp_path / "a" / "log.csv"))
    assert [r["step"] for r in hist.evals] == [2, 4, 6, 8]
