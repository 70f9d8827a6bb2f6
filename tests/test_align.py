"""Alignment loss against a direct float64 numpy implementation, plus the spec's invariants."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from brainvla_jax.align import (
    LOG_SCALE_INIT, MAX_SCALE, LogitScale, logit_scale, masked_mean_tokens, mean_over_latents,
    multi_positive_contrastive_loss,
)


def numpy_loss(zn, zl, ids, log_scale):
    """The paper's definition written out with loops, float64."""
    zn = np.asarray(zn, np.float64)
    zl = np.asarray(zl, np.float64)
    zn = zn / np.linalg.norm(zn, axis=1, keepdims=True)
    zl = zl / np.linalg.norm(zl, axis=1, keepdims=True)
    s = min(math.exp(log_scale), 100.0)
    S = zn @ zl.T
    b = len(ids)

    def direction(logits):
        total = 0.0
        for i in range(b):
            row = logits[i]
            lse = np.log(np.sum(np.exp(row - row.max()))) + row.max()
            pos = [j for j in range(b) if ids[i] == ids[j]]
            total += -np.mean([row[j] - lse for j in pos])
        return total / b

    return 0.5 * (direction(s * S) + direction((s * S).T))


@pytest.mark.parametrize("seed,b,d,n_ids,alpha", [
    (0, 8, 16, 8, LOG_SCALE_INIT),    # all distinct
    (1, 16, 32, 4, LOG_SCALE_INIT),   # many duplicates
    (2, 32, 64, 18, 2.0),             # batch 32 as in the paper
    (3, 6, 8, 1, 0.5),                # one instruction: every pair is positive
    (4, 8, 16, 3, math.log(500.0)),   # above the cap: s = 100
])
def test_matches_numpy_reference(seed, b, d, n_ids, alpha):
    rng = np.random.default_rng(seed)
    zn = rng.standard_normal((b, d)).astype(np.float32)
    zl = rng.standard_normal((b, d)).astype(np.float32)
    ids = rng.integers(0, n_ids, b).astype(np.int32)
    got = float(multi_positive_contrastive_loss(jnp.asarray(zn), jnp.asarray(zl), jnp.asarray(ids),
                                                jnp.float32(alpha)))
    want = numpy_loss(zn, zl, ids, alpha)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_duplicate_instructions_are_positives_not_negatives():
    """Samples 0 and 1 share instruction 0. Multi-positive: each is a positive of the other's language
    embedding, so swapping the two neural rows changes nothing; with the diagonal as the only positive
    (duplicates as negatives) the swap matters."""
    rng = np.random.default_rng(5)
    base = rng.standard_normal((3, 16)).astype(np.float32)
    ids = np.array([0, 0, 1, 2], np.int32)
    zl = base[ids] + 0.3 * rng.standard_normal((4, 16)).astype(np.float32)
    zn = zl + 0.5 * rng.standard_normal(zl.shape).astype(np.float32)
    alpha = jnp.float32(math.log(30.0))
    loss = float(multi_positive_contrastive_loss(zn, zl, ids, alpha))
    np.testing.assert_allclose(loss, numpy_loss(zn, zl, ids, math.log(30.0)), rtol=1e-5)
    swapped = zn[[1, 0, 2, 3]]
    np.testing.assert_allclose(float(multi_positive_contrastive_loss(swapped, zl, ids, alpha)), loss, rtol=1e-6)
    diag = np.arange(4, dtype=np.int32)  # every sample its own class: duplicates become negatives
    l_diag = float(multi_positive_contrastive_loss(zn, zl, diag, alpha))
    l_diag_swapped = float(multi_positive_contrastive_loss(swapped, zl, diag, alpha))
    assert abs(l_diag - l_diag_swapped) > 1e-3


def test_perfect_alignment_beats_shuffled():
    rng = np.random.default_rng(6)
    ids = np.arange(16, dtype=np.int32) % 8
    lang = rng.standard_normal((8, 64)).astype(np.float32)[ids]
    aligned = lang + 0.01 * rng.standard_normal(lang.shape).astype(np.float32)
    perm = rng.permutation(16)
    alpha = jnp.float32(LOG_SCALE_INIT)
    l_aligned = float(multi_positive_contrastive_loss(aligned, lang, ids, alpha))
    l_shuffled = float(multi_positive_contrastive_loss(aligned[perm], lang, ids, alpha))
    assert l_aligned < l_shuffled - 1.0


def test_gradients_finite_and_stop_at_the_cap():
    rng = np.random.default_rng(7)
    zn, zl = (jnp.asarray(rng.standard_normal((8, 16)), jnp.float32) for _ in range(2))
    ids = jnp.asarray(rng.integers(0, 3, 8), jnp.int32)
    f = jax.grad(multi_positive_contrastive_loss, argnums=(0, 1, 3))
    gn, gl, ga = f(zn, zl, ids, jnp.float32(LOG_SCALE_INIT))
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in (gn, gl, ga))
    assert float(jnp.abs(ga)) > 0
    _, _, ga_cap = f(zn, zl, ids, jnp.float32(math.log(200.0)))
    assert float(ga_cap) == 0.0  # capped: s = 100 is a constant, like CLIP's clamp
    assert float(logit_scale(jnp.float32(math.log(200.0)))) == MAX_SCALE
    # a zero vector stays finite (eps in the normalisation)
    g0 = jax.grad(multi_positive_contrastive_loss)(zn.at[0].set(0.0), zl, ids, jnp.float32(1.0))
    assert bool(jnp.all(jnp.isfinite(g0)))


def test_logit_scale_initialisation():
    ls = LogitScale()
    np.testing.assert_allclose(float(jnp.exp(ls())), 1 / 0.07, rtol=1e-6)


def test_pooling_helpers():
    rng = np.random.default_rng(8)
    z = rng.standard_normal((3, 38, 8)).astype(np.float32)
    np.testing.assert_allclose(mean_over_latents(jnp.asarray(z)), z.mean(1), rtol=1e-6, atol=1e-6)
    t = rng.standard_normal((3, 5, 8)).astype(np.float32)
    m = np.array([[1, 1, 0, 0, 0], [1, 1, 1, 1, 1], [0, 0, 0, 1, 0]], bool)
    got = np.asarray(masked_mean_tokens(jnp.asarray(t), jnp.asarray(m)))
    for i in range(3):
        np.testing.assert_allclose(got[i], t[i][m[i]].mean(0), rtol=1e-6, atol=1e-6)
    # padding content is ignored
    t2 = np.where(m[..., None], t, 1e6).astype(np.float32)
    np.testing.assert_allclose(masked_mean_tokens(jnp.asarray(t2), jnp.asarray(m)), got, rtol=1e-6)


def test_shape_errors():
    z = jnp.zeros((4, 8))
    with pytest.raises(ValueError, match="one shape"):
        multi_positive_contrastive_loss(z, jnp.zeros((4, 9)), jnp.zeros(4, jnp.int32), 1.0)
    with pytest.raises(ValueError, match="instruction_ids"):
        multi_positive_contrastive_loss(z, z, jnp.zeros(3, jnp.int32), 1.0)
    with pytest.raises(ValueError, match=r"\[B, M, D\]"):
        mean_over_latents(z)


# ---------------------------------------------------------------------------------------------------------------
# the alignment objective learns: align-only training of the debug spike encoder reaches high retrieval when the
# neural activity determines the instruction (issue 11)

def _spike_batch(rng, ids, n_units, n_spikes=32):
    """Token arrays of 1-s windows whose spikes come mostly (80 %) from units 4k..4k+3 for instruction k."""
    from brainvla_jax.encoder import END, SPIKE, START

    b = len(ids)
    su = np.where(rng.random((b, n_spikes)) < 0.8, 4 * ids[:, None] + rng.integers(0, 4, (b, n_spikes)),
                  rng.integers(0, n_units, (b, n_spikes)))
    unit = np.concatenate([np.broadcast_to(np.repeat(np.arange(n_units), 2), (b, 2 * n_units)), su], 1)
    typ = np.concatenate([np.broadcast_to(np.tile([START, END], n_units), (b, 2 * n_units)),
                          np.full((b, n_spikes), SPIKE)], 1)
    t = np.concatenate([np.broadcast_to(np.tile([0.0, 1.0], n_units), (b, 2 * n_units)),
                        np.sort(rng.random((b, n_spikes)), 1)], 1)
    return dict(unit=jnp.asarray(unit, jnp.int32), time=jnp.asarray(t, jnp.float32),
                type=jnp.asarray(typ, jnp.int32), mask=jnp.ones(unit.shape, bool))


def _align_only_retrieval(table, steps=80, n_ids=4, batch=16, seed=0):
    """Train the debug encoder on L_align alone against ``table`` [n_ids, out_dim]; returns (top-1 retrieval
    (cosine against the table, as ``pipeline.instruction_retrieval``) on 128 fresh samples, mean alignment loss
    of the last 10 steps)."""
    from flax import nnx

    from brainvla_jax.encoder import SpikeEncoder, encoder_config
    from brainvla_jax.train import EncoderTrainModel, TrainState, make_encoder_step, make_optimizer

    cfg = encoder_config("debug")
    state = TrainState.create(EncoderTrainModel(SpikeEncoder(cfg, nnx.Rngs(seed))), make_optimizer(3e-3), seed)
    step = jax.jit(make_encoder_step("align"))
    table = jnp.asarray(table, jnp.float32)
    rng = np.random.default_rng(seed)
    losses = []
    for _ in range(steps):
        ids = rng.integers(0, n_ids, batch)  # many duplicates per batch: the multi-positive case
        state, m = step(state, dict(_spike_batch(rng, ids, cfg.n_units), instruction_ids=jnp.asarray(ids, jnp.int32),
                                    z_lang=table[ids]))
        losses.append(float(m["align_loss"]))
    ids = rng.integers(0, n_ids, 128)
    tk = _spike_batch(rng, ids, cfg.n_units)
    z = np.asarray(mean_over_latents(state.model().encoder(tk["unit"], tk["time"], tk["type"], tk["mask"])))
    t = np.asarray(table)
    sim = (z / np.linalg.norm(z, axis=1, keepdims=True)) @ (t / np.linalg.norm(t, axis=1, keepdims=True)).T
    return float(np.mean(np.argmax(sim, 1) == ids)), float(np.mean(losses[-10:]))


def test_align_only_objective_reaches_high_retrieval():
    """Fails if the positives (same id) or the sign of the logits are broken (retrieval; chance 0.25, a correct
    loss gets ≥ 0.9 within 80 steps), or the logit scale (an inverted temperature, 0.07 instead of 1/0.07, still
    ranks correctly but leaves the loss at ≈ log B: the loss must approach its multi-positive floor)."""
    table = np.random.default_rng(123).standard_normal((4, 16))
    top1, loss = _align_only_retrieval(table)
    assert top1 >= 0.9
    # floor: mean log(#positives) ≈ log(16 / 4) = 1.39 for a perfect encoder; uniform logits give log 16 = 2.77
    assert loss < 2.0, loss


def test_whiten_targets_separates_a_narrow_cone_and_keeps_duplicates():
    """A table like the tiny VLA's (one shared direction + small per-instruction parts: pairwise cosine ≈ 0.98)
    becomes an equiangular simplex (cosine −1/(N−1)); identical rows stay identical."""
    from brainvla_jax.align import whiten_targets

    r = np.random.default_rng(0)
    n, d = 6, 16
    t = 5.0 * r.standard_normal(d) + 0.5 * r.standard_normal((n, d))
    tn = t / np.linalg.norm(t, axis=1, keepdims=True)
    assert (tn @ tn.T)[~np.eye(n, dtype=bool)].min() > 0.9
    w = np.asarray(whiten_targets(jnp.asarray(t)))
    wn = w / np.linalg.norm(w, axis=1, keepdims=True)
    np.testing.assert_allclose(wn @ wn.T, np.where(np.eye(n, dtype=bool), 1.0, -1.0 / (n - 1)), atol=1e-4)
    dup = np.concatenate([t, t[:1]])
    wd = np.asarray(whiten_targets(jnp.asarray(dup)))
    np.testing.assert_allclose(wd[0], wd[-1], atol=1e-4)
    with pytest.raises(ValueError, match="expected a table"):
        whiten_targets(jnp.ones((1, d)))
