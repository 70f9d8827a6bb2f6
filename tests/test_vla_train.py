"""Stage B (LoRA training, checkpoints, exact resume, frozen-backbone variant) and stage C across the JAX ⇄ torch
boundary (combined gradient against finite differences in float64; the torch policy never changes)."""

from __future__ import annotations

import csv

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
import torch

import vla_bridge  # noqa: F401
from vla_bridge.checkpoint import load_policy
from vla_bridge.config import get_config
from vla_bridge.oft import build_policy, stage_b_batch, trainable_parameter_count
from vla_bridge.policy import TorchVLAPolicy
from vla_bridge.prismatic import preprocess_images
from vla_bridge.tokenizer import build_tiny_tokenizer
from vla_bridge.train import (StageBConfig, make_stage_c_step, policy_action_loss_and_grad, stage_c_step,
                              train_stage_b)

torch.set_num_threads(1)
STATS = {"toy": {"action": {"q01": [-1.0, -2.0], "q99": [1.0, 2.0], "mask": [True, True]},
                 "proprio": {"q01": [0.0, 0.0], "q99": [1.0, 1.0], "mask": [True, True]},
                 "num_transitions": 8, "num_trajectories": 1}}
INSTR = ["flex both finger groups toward their corresponding colored target markers",
         "hold both finger groups at their corresponding colored center target markers"]


@pytest.fixture(scope="module")
def tok():
    return build_tiny_tokenizer()


def fixed_batch(step: int, b: int = 2):
    """A deterministic stage-B batch (the same content every step: the loss must go down)."""
    g = np.random.default_rng(0)
    return {"images": g.integers(0, 256, (b, 224, 224, 3), dtype=np.uint8),
            "proprio": g.uniform(0, 1, (b, 2)).astype(np.float32),
            "actions": g.uniform(-0.8, 0.8, (b, 8, 2)).astype(np.float32) * np.array([1.0, 2.0], np.float32),
            "instructions": [INSTR[i % 2] for i in range(b)]}


def _trainables(m):
    return {n: p.detach().clone() for n, p in m.named_parameters() if p.requires_grad}


def test_stage_b_trains_checkpoints_and_resumes_exactly(tmp_path, tok):
    cfg = StageBConfig(steps=6, batch_size=2, save_every=3, log_every=1, lr=1e-3)
    m_a = build_policy(get_config("tiny-d2"), seed=5)
    frozen0 = {n: p.detach().clone() for n, p in m_a.named_parameters()}
    res = train_stage_b(m_a, tok, fixed_batch, STATS, tmp_path / "a", cfg, progress=False)
    losses = [l for _, l in res["history"]]
    assert res["step"] == 6 and len(losses) == 6
    assert losses[-1] < 0.9 * losses[0], losses
    # only LoRA + heads moved
    for n, p in m_a.named_parameters():
        base = n.replace("vla.base_model.model.", "vla.").replace(".base_layer.", ".")
        if p.requires_grad:
            continue
        assert torch.equal(p, frozen0[base]), n
    tr = _trainables(m_a)
    assert any("lora_B" in n and p.abs().max() > 0 for n, p in tr.items())
    assert trainable_parameter_count(m_a) == sum(p.numel() for p in tr.values())
    ck = tmp_path / "a" / "checkpoint-000006"
    for f in ("action_head--6_checkpoint.pt", "proprio_projector--6_checkpoint.pt", "dataset_statistics.json",
              "lora_adapter/adapter_model.safetensors", "trainer_state.pt", "config.json", "tokenizer.json"):
        assert (ck / f).is_file(), f
    rows = list(csv.DictReader(open(tmp_path / "a" / "log.csv")))
    assert [int(r["step"]) for r in rows] == [1, 2, 3, 4, 5, 6]
    # interrupted run: 3 steps, then resume to 6 -> identical to the straight run
    m_b = build_policy(get_config("tiny-d2"), seed=5)
    train_stage_b(m_b, tok, fixed_batch, STATS, tmp_path / "b", StageBConfig(**{**cfg.__dict__, "steps": 3}),
                  progress=False)
    m_c = build_policy(get_config("tiny-d2"), seed=5)
    res_c = train_stage_b(m_c, tok, fixed_batch, STATS, tmp_path / "b", cfg, resume=True, progress=False)
    assert res_c["step"] == 6 and [s for s, _ in res_c["history"]] == [4, 5, 6]
    tc = _trainables(m_c)
    assert set(tc) == set(tr)
    for n in tr:
        torch.testing.assert_close(tc[n], tr[n], rtol=0, atol=0, msg=n)
    rows = list(csv.DictReader(open(tmp_path / "b" / "log.csv")))
    assert [int(r["step"]) for r in rows] == [1, 2, 3, 4, 5, 6]
    # the saved checkpoint reproduces the trained policy
    lp = load_policy(ck)
    b = fixed_batch(0)
    px = preprocess_images(torch.as_tensor(b["images"]), 224)
    pb = stage_b_batch(tok, b["instructions"], m_a.cfg)
    pn = torch.rand(2, 2)
    with torch.no_grad():
        torch.testing.assert_close(lp.model.eval()(px, pb, pn), m_a.eval()(px, pb, pn), rtol=0, atol=0)


def test_frozen_backbone_variant_and_bad_batches(tmp_path, tok):
    m = build_policy(get_config("tiny-d2"), seed=6)
    vla0 = {n: p.detach().clone() for n, p in m.vla.named_parameters()}
    head0 = m.action_head.model.fc2.weight.detach().clone()
    cfg = StageBConfig(steps=1, batch_size=2, save_every=1, lora=False, augment=False)
    train_stage_b(m, tok, fixed_batch, STATS, tmp_path / "f", cfg, progress=False)
    assert not m.has_lora
    n_heads = sum(p.numel() for p in m.action_head.parameters()) + sum(p.numel() for p in m.proprio_projector.parameters())
    assert trainable_parameter_count(m) == n_heads
    assert all(torch.equal(p, vla0[n]) for n, p in m.vla.named_parameters())
    assert not torch.equal(m.action_head.model.fc2.weight, head0)
    lp = load_policy(tmp_path / "f" / "checkpoint-000001")
    assert not lp.model.has_lora
    with pytest.raises(ValueError, match="without"):
        train_stage_b(build_policy(get_config("tiny-d2")), tok, lambda s: {"images": None}, STATS, tmp_path / "g",
                      cfg, progress=False)
    with pytest.raises(ValueError, match="expected"):
        bad = lambda s: {**fixed_batch(s), "actions": np.zeros((2, 4, 2), np.float32)}  # noqa: E731
        train_stage_b(build_policy(get_config("tiny-d2")), tok, bad, STATS, tmp_path / "h", cfg, progress=False)


# ---------------------------------------------------------------------------------------------------------------
# stage C

def _rms_norm_same_dtype(self, h):
    # test-only: Llama's RMSNorm computes in float32 even for float64 inputs; keep float64 for the FD check
    return self.weight * (h * torch.rsqrt(h.pow(2).mean(-1, keepdim=True) + self.variance_epsilon))


def _stage_c_setup(tok):
    cfg = get_config("tiny-d2")
    model = build_policy(cfg, seed=8).double()
    policy = TorchVLAPolicy(model, tok, STATS, autocast=False)
    rng = np.random.default_rng(1)
    b, k, d = 2, 5, cfg.hidden_size
    params = {"w": jnp.asarray(rng.normal(size=(k, 38 * d)) * 0.3), "b": jnp.asarray(rng.normal(size=(38 * d,)) * 0.1),
              "log_scale": jnp.asarray(np.log(1 / 0.07))}
    batch = {"x": jnp.asarray(rng.normal(size=(b, k))), "lang": jnp.asarray(rng.normal(size=(b, d))),
             "labels": jnp.array([0, 1]), **{kk: v for kk, v in fixed_batch(0).items() if kk != "instructions"}}

    def encoder_apply(p, bt):  # tiny stand-in for brainvla_jax.encoder: a linear map of a dense input
        return jnp.tanh(bt["x"] @ p["w"] + p["b"]).reshape(bt["x"].shape[0], 38, d)

    def align_loss(p, z, bt):  # a contrastive-style loss with a learnable logit scale
        n = z.mean(1)
        n = n / jnp.linalg.norm(n, axis=-1, keepdims=True)
        t = bt["lang"] / jnp.linalg.norm(bt["lang"], axis=-1, keepdims=True)
        logits = jnp.exp(p["log_scale"]) * n @ t.T
        return optax.softmax_cross_entropy_with_integer_labels(logits, bt["labels"]).mean()

    return policy, params, batch, encoder_apply, align_loss


def test_stage_c_gradient_matches_finite_differences(tok, monkeypatch):
    from transformers.models.llama.modeling_llama import LlamaRMSNorm

    monkeypatch.setattr(LlamaRMSNorm, "forward", _rms_norm_same_dtype)
    with jax.enable_x64(True):
        policy, params, batch, enc, align = _stage_c_setup(tok)
        before = {k: v.clone() for k, v in policy.model.state_dict().items()}
        opt = optax.sgd(1.0)  # update = -grad, so the gradient is read off the parameter change
        new, _, metrics = stage_c_step(enc, params, opt.init(params), batch, policy, align, 0.01, opt)
        grads = jax.tree.map(lambda a, b: a - b, params, new)
        assert jax.tree.leaves(grads)[0].dtype == jnp.float64

        pn = policy.normalize_proprio(batch["proprio"])
        an = policy.normalize_actions(batch["actions"])

        def total(p, lam=0.01):
            z = enc(p, batch)
            la, _ = policy_action_loss_and_grad(policy, z, batch["images"], pn, an)
            return float(la) + lam * float(align(p, z, batch))

        assert abs(total(params) - metrics["loss"]) < 1e-12
        rng = np.random.default_rng(2)
        h = 1e-5
        for _ in range(3):
            v = jax.tree.map(lambda a: jnp.asarray(rng.normal(size=a.shape)), params)
            plus = jax.tree.map(lambda a, b: a + h * b, params, v)
            minus = jax.tree.map(lambda a, b: a - h * b, params, v)
            fd = (total(plus) - total(minus)) / (2 * h)
            an_dd = sum(float(jnp.vdot(g, vv)) for g, vv in zip(jax.tree.leaves(grads), jax.tree.leaves(v)))
            assert abs(fd - an_dd) <= 1e-9 + 1e-6 * abs(fd), (fd, an_dd)
            fd_action = (total(plus, 0.0) - total(minus, 0.0)) / (2 * h)
            assert abs(fd - fd_action) > 1e-6  # the 0.01 x alignment term is visible at this tolerance
        # the action term alone is non-trivial (the policy actually conditions on Z)
        _, dz = policy_action_loss_and_grad(policy, enc(params, batch), batch["images"], pn, an)
        assert float(dz.abs().max()) > 0
        # the frozen torch policy did not change and collected no gradients
        after = policy.model.state_dict()
        assert all(torch.equal(before[k], after[k]) for k in before)
        assert all(p.grad is None and not p.requires_grad for p in policy.model.parameters())
        assert not policy.model.training


def test_jitted_stage_c_step_equals_eager(tok):
    policy, params, batch, enc, align = _stage_c_setup(tok)
    policy.model.float()
    params = jax.tree.map(lambda a: a.astype(jnp.float32), params)
    batch = {k: (v.astype(jnp.float32) if isinstance(v, jax.Array) and v.dtype == jnp.float64 else v)
             for k, v in batch.items()}
    dev = jax.devices()[0]  # committed inputs: the step's outputs are committed, so the 2nd call would recompile
    params, batch = jax.device_put(params, dev), {k: jax.device_put(v, dev) if isinstance(v, jax.Array) else v
                                                  for k, v in batch.items()}
    opt = optax.adam(1e-3)
    st = jax.device_put(opt.init(params), dev)
    p1, s1, m1 = stage_c_step(enc, params, st, batch, policy, align, 0.01, opt)
    step = make_stage_c_step(enc, align, opt, policy, 0.01)
    p2, s2, m2 = step(params, st, batch)
    for a, b in zip(jax.tree.leaves(p1), jax.tree.leaves(p2)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-7)
    assert abs(m1["loss"] - m2["loss"]) < 1e-5
    step(p2, s2, batch)
    assert step.fwd._cache_size() == 1 and step.bwd._cache_size() == 1  # no recompilation
    with pytest.raises(ValueError, match="optimizer"):
        stage_c_step(enc, params, st, batch, policy, align)
    unfrozen = TorchVLAPolicy(policy.model, tok, STATS, freeze=False)
    policy.model.train()
    with pytest.raises(ValueError, match="frozen policy"):
        policy_action_loss_and_grad(unfrozen, enc(params, batch), batch["images"], None, None)


def test_stage_b_interrupted_run_resumes_its_early_stopping_and_logs(tmp_path, tok):
    """Stopped during step 8 with checkpoint 6 unusable (its trainer state lost): the resume starts from 4, drops
    the stale eval row of step 6, restores the patience count and stops at step 8 like the straight run, with the
    same trainables and the same logs."""
    table = {2: 2.0, 4: 3.0, 6: 2.5, 8: 2.6, 10: 1.0}  # best at 2; patience 3 -> stop at 8
    cfg = StageBConfig(steps=10, batch_size=2, save_every=2, log_every=1, lr=1e-3, augment=False)

    class Stop(Exception):
        pass

    def run(d, resume=False, stop_at=None):
        seen = {}

        def batches(s):
            if stop_at is not None and s >= stop_at:
                raise Stop
            seen["step"] = s + 1  # the model's step after this batch
            return fixed_batch(s)

        m = build_policy(get_config("tiny-d2"), seed=5)
        res = train_stage_b(m, tok, batches, STATS, d, cfg, resume=resume, progress=False, patience=3,
                            eval_fn=lambda model: {"val_loss": table[seen["step"]]})
        return m, res

    m_a, res_a = run(tmp_path / "a")
    assert res_a["step"] == 8 and res_a["best_step"] == 2
    assert res_a["best_checkpoint"] == tmp_path / "a" / "checkpoint-000002"
    with pytest.raises(Stop):
        run(tmp_path / "b", stop_at=7)
    (tmp_path / "b" / "checkpoint-000006" / "trainer_state.pt").unlink()
    m_b, res_b = run(tmp_path / "b", resume=True)
    assert [s for s, _ in res_b["history"]] == [5, 6, 7, 8] and res_b["step"] == 8 and res_b["best_step"] == 2
    ta, tb = _trainables(m_a), _trainables(m_b)
    for n in ta:
        torch.testing.assert_close(tb[n], ta[n], rtol=0, atol=0, msg=n)
    for name in ("log.csv", "eval.csv"):
        ra = list(csv.DictReader(open(tmp_path / "a" / name)))
        rb = list(csv.DictReader(open(tmp_path / "b" / name)))
        assert [r["step"] for r in rb] == [r["step"] for r in ra], name  # no duplicated or stale rows
        keep = ("step", "loss") if name == "log.csv" else tuple(ra[0])
        assert [{k: r[k] for k in keep} for r in rb] == [{k: r[k] for k in keep} for r in ra], name
    assert [r["step"] for r in csv.DictReader(open(tmp_path / "b" / "eval.csv"))] == ["2", "4", "6", "8"]


def test_stage_b_keeps_the_newest_checkpoints_and_the_best(tmp_path, tok):
    """Stage B prunes to the newest ``keep_checkpoints`` (default 3) plus the best-evaluated checkpoint; the
    best one (what ``final`` points at) loads, a resume continues from the newest, and None keeps them all."""
    import os

    from brainvla_jax.stages.policy import _link_final

    table = {1: 3.0, 2: 1.0, 3: 2.0, 4: 2.5, 5: 2.2, 6: 2.1, 7: 2.4, 8: 2.3}  # best at step 2
    cfg = StageBConfig(steps=6, batch_size=2, save_every=1, log_every=1, lr=1e-3, augment=False)
    assert cfg.keep_checkpoints == 3

    def run(d, c, resume=False):
        seen = {}

        def batches(s):
            seen["step"] = s + 1
            return fixed_batch(s)

        m = build_policy(get_config("tiny-d2"), seed=5)
        return train_stage_b(m, tok, batches, STATS, d, c, resume=resume, progress=False,
                             eval_fn=lambda model: {"val_loss": table[seen["step"]]})

    steps = lambda d: sorted(int(p.name.split("-")[1]) for p in d.glob("checkpoint-*"))
    res = run(tmp_path / "a", cfg)
    assert steps(tmp_path / "a") == [2, 4, 5, 6] and res["best_checkpoint"] == tmp_path / "a" / "checkpoint-000002"
    final = tmp_path / "a" / "final"
    _link_final(res["best_checkpoint"], final)
    assert os.path.realpath(final) == str(res["best_checkpoint"].resolve())
    assert load_policy(final).step == 2
    res = run(tmp_path / "a", StageBConfig(**{**cfg.__dict__, "steps": 8}), resume=True)
    assert [s for s, _ in res["history"]] == [7, 8]  # continued from checkpoint 6
    assert steps(tmp_path / "a") == [2, 6, 7, 8] and final.resolve().is_dir() and load_policy(final).step == 2
    run(tmp_path / "all", StageBConfig(**{**cfg.__dict__, "keep_checkpoints": None}))
    assert steps(tmp_path / "all") == [1, 2, 3, 4, 5, 6]
    with pytest.raises(ValueError, match="keep_checkpoints"):
        StageBConfig(keep_checkpoints=0)


def test_stage_b_cosine_schedule_sets_the_lr_of_every_step_and_resumes_exactly(tmp_path, tok):
    """lr_schedule="cosine": step s trains at lr·(0.1 + 0.45 (1 + cos(π s / (steps − 1)))) — logged, used by
    the optimizer (the run differs from a constant-lr one) and continued exactly by a resume after a stop."""
    import math

    from vla_bridge.train import stage_b_lr

    cfg = StageBConfig(steps=6, batch_size=2, save_every=3, log_every=1, lr=1e-3, augment=False,
                       lr_schedule="cosine")
    want = [1e-3 * (0.1 + 0.45 * (1 + math.cos(math.pi * s / 5))) for s in range(6)]
    assert [stage_b_lr(cfg, s) for s in range(6)] == pytest.approx(want, rel=1e-12)
    assert want[0] == pytest.approx(1e-3) and want[-1] == pytest.approx(1e-4)

    class Stop(Exception):
        pass

    def run(d, c, resume=False, stop_at=None):
        def batches(s):
            if stop_at is not None and s >= stop_at:
                raise Stop
            return fixed_batch(s)

        m = build_policy(get_config("tiny-d2"), seed=5)
        train_stage_b(m, tok, batches, STATS, d, c, resume=resume, progress=False)
        return _trainables(m)

    cos = run(tmp_path / "cos", cfg)
    rows = list(csv.DictReader(open(tmp_path / "cos" / "log.csv")))
    assert [float(r["lr"]) for r in rows] == pytest.approx(want, rel=1e-5)
    const = run(tmp_path / "const", StageBConfig(**{**cfg.__dict__, "lr_schedule": "constant"}))
    assert any(not torch.equal(cos[n], const[n]) for n in cos)
    with pytest.raises(Stop):
        run(tmp_path / "b", cfg, stop_at=4)
    resumed = run(tmp_path / "b", cfg, resume=True)
    for n in cos:
        torch.testing.assert_close(resumed[n], cos[n], rtol=0, atol=0, msg=n)
    with pytest.raises(ValueError, match="lr_schedule"):
        StageBConfig(lr_schedule="linear")


def test_stage_b_instruction_dropout_trains_on_the_empty_prompt_and_keeps_old_fingerprints(tmp_path, tok,
                                                                                          monkeypatch):
    """instruction_dropout=p: each sample's instruction becomes "" with probability p, drawn from (seed, step) —
    the prompts the model is trained on carry exactly those drops; at p = 0 nothing changes and the field stays out
    of the run fingerprint (runs of earlier recipes stay resumable), while p > 0 is another run."""
    import dataclasses

    import vla_bridge.train as vt
    from brainvla_jax.config import get_pipeline
    from vla_bridge.oft import drop_instructions
    from brainvla_jax.train import rundir

    instr = [f"i{k}" for k in range(64)]
    off, on = StageBConfig(), StageBConfig(instruction_dropout=0.5)
    assert drop_instructions(instr, 0.0, 7, 3) is instr
    a = drop_instructions(instr, 0.5, 7, 3)
    assert a == drop_instructions(instr, 0.5, 7, 3)  # a function of (seed, step): a resume drops the same
    assert a != drop_instructions(instr, 0.5, 7, 4) and a != drop_instructions(instr, 0.5, 8, 3)
    assert all(x in ("", y) for x, y in zip(a, instr))
    share = np.mean([x == "" for s in range(40) for x in drop_instructions(instr, 0.5, 7, s)])
    assert 0.45 < share < 0.55
    for bad in (1.0, -0.1):
        with pytest.raises(ValueError, match="instruction_dropout"):
            StageBConfig(instruction_dropout=bad)
    with pytest.raises(ValueError, match="instruction_dropout"):
        dataclasses.replace(get_pipeline("tiny-d2"), stage_b_instruction_dropout=1.0)
    assert "instruction_dropout" not in rundir.config_without(off)
    assert rundir.config_without(on)["instruction_dropout"] == 0.5
    assert "stage_b_instruction_dropout" not in rundir.config_without(get_pipeline("tiny-d1"))
    assert rundir.config_without(get_pipeline("tiny-d2"))["stage_b_instruction_dropout"] == 0.5

    seen = []
    real = vt.stage_b_batch

    def spy(tokenizer, instructions, cfg):
        seen.append(list(instructions))
        return real(tokenizer, instructions, cfg)

    monkeypatch.setattr(vt, "stage_b_batch", spy)

    def batches(s):
        b = fixed_batch(s, b=8)
        b["instructions"] = [INSTR[0]] * 8
        return b

    cfg = StageBConfig(steps=3, batch_size=8, save_every=3, log_every=1, augment=False, instruction_dropout=0.5)
    m = build_policy(get_config("tiny-d2"), seed=5)
    train_stage_b(m, tok, batches, STATS, tmp_path / "p", cfg, progress=False)
    assert seen == [drop_instructions([INSTR[0]] * 8, 0.5, cfg.seed, s) for s in range(3)]
    assert 0 < sum(x == "" for row in seen for x in row) < 24
    seen.clear()
    m0 = build_policy(get_config("tiny-d2"), seed=5)
    train_stage_b(m0, tok, batches, STATS, tmp_path / "q", dataclasses.replace(cfg, instruction_dropout=0.0),
                  progress=False)
    assert seen == [[INSTR[0]] * 8] * 3
    t1, t0 = _trainables(m), _trainables(m0)
    assert any(not torch.equal(t1[n], t0[n]) for n in t1)
    with pytest.raises(ValueError, match="[Ff]ingerprint|another run|different"):
        train_stage_b(build_policy(get_config("tiny-d2"), seed=5), tok, batches, STATS, tmp_path / "q",
                      dataclasses.replace(cfg, steps=4), resume=True, progress=False)
