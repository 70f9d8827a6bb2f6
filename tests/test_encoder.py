"""Spike encoder: config, rotary math, invariances, a float64 explicit-loop reference, compile counts,
and the POYO readout's forward."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from brainvla_jax.baselines.poyo import POYOReadout, poyo_config, poyo_query_times
from brainvla_jax.encoder import (
    END, SPIKE, START, EncoderConfig, SpikeEncoder, check_tokens, encoder_config, rotary_attention,
    rotary_cos_sin, rotary_omega, rotate,
)

DEBUG = encoder_config("debug")


def make_tokens(rng, b, n_units, n_spikes, pad=0, window=1.0):
    """START (t=0) and END (t=window) per unit, then spikes, then ``pad`` masked garbage tokens
    (drawn from a separate generator, so the real tokens do not depend on ``pad``)."""
    se_u = np.repeat(np.arange(n_units), 2)
    se_c = np.tile([START, END], n_units)
    se_t = np.tile([0.0, window], n_units)
    su = rng.integers(0, n_units, (b, n_spikes))
    st = np.sort(rng.random((b, n_spikes)) * window, 1)
    prng = np.random.default_rng(999)
    unit = np.concatenate([np.broadcast_to(se_u, (b, 2 * n_units)), su, prng.integers(0, n_units, (b, pad))], 1)
    typ = np.concatenate([np.broadcast_to(se_c, (b, 2 * n_units)), np.full((b, n_spikes), SPIKE),
                          prng.integers(0, 3, (b, pad))], 1)
    time = np.concatenate([np.broadcast_to(se_t, (b, 2 * n_units)), st, prng.random((b, pad)) * window], 1)
    mask = np.concatenate([np.ones((b, 2 * n_units + n_spikes), bool), np.zeros((b, pad), bool)], 1)
    return unit.astype(np.int32), time.astype(np.float32), typ.astype(np.int32), mask


def jitted(module):
    """``module(...)`` through one jit (eager op-by-op dispatch is slow on 2 shared cores)."""
    graphdef, state = nnx.split(module)

    @jax.jit
    def f(state, *args, **kwargs):
        return nnx.merge(graphdef, state)(*args, **kwargs)

    return lambda *args, **kwargs: f(state, *args, **kwargs)


@pytest.fixture(scope="module")
def raw_enc():
    return SpikeEncoder(DEBUG, nnx.Rngs(0))


@pytest.fixture(scope="module")
def enc(raw_enc):
    return jitted(raw_enc)


# ---------------------------------------------------------------------------------------------- config


def test_paper_preset_matches_the_paper_table():
    c = encoder_config("paper")
    assert (c.dim, c.n_latents, c.cross_heads, c.cross_head_dim, c.depth, c.self_heads, c.self_head_dim) == (
        256, 38, 1, 64, 4, 8, 64)
    assert (c.ffn_dropout, c.residual_dropout, c.t_min, c.t_max, c.rotate_dim, c.out_dim) == (
        0.1, 0.1, 1e-4, 4.0, 32, 4096)
    # (ours) latent times at the centres of 38 equal cells of the 1 s window
    np.testing.assert_allclose(c.latent_times(), (np.arange(38) + 0.5) / 38, rtol=1e-6)
    assert len(set(c.latent_index().tolist())) == 38  # 38 distinct learned queries


def test_poyo_peer_preset_latent_grid():
    c = encoder_config("poyo-1.3m")
    assert c.n_latents == 128 and c.latents_per_step == 16
    t = c.latent_times()
    np.testing.assert_allclose(np.unique(t), (np.arange(8) + 0.5) * 0.125, rtol=1e-6)
    assert c.latent_index().max() == 15  # 16 embeddings repeated in each of 8 cells (torch_brain)


@pytest.mark.parametrize("kw,msg", [
    (dict(rotate_dim=7), "even"),
    (dict(rotate_dim=128), "head dims"),
    (dict(n_latents=10, n_latent_steps=4), "multiple"),
    (dict(t_min=5.0), "t_min < t_max"),
    (dict(ffn_dropout=1.0), "ffn_dropout"),
    (dict(dim=0), "positive int"),
    (dict(matmul_dtype="float16"), "matmul_dtype"),
])
def test_config_validation(kw, msg):
    with pytest.raises(ValueError, match=msg):
        dataclasses.replace(EncoderConfig(), **kw)


def test_unknown_preset_says_did_you_mean():
    with pytest.raises(ValueError, match="Did you mean 'paper'"):
        encoder_config("papr")


def test_bad_tokens_are_refused(raw_enc):
    enc = raw_enc
    rng = np.random.default_rng(0)
    u, t, c, m = make_tokens(rng, 2, 16, 10)
    with pytest.raises(ValueError, match="unit ids"):
        enc(u + 16, t, c, m)
    with pytest.raises(ValueError, match="one shape"):
        enc(u[0], t[0], c[0], m[0])
    with pytest.raises(ValueError, match="no valid token"):
        enc(u, t, c, np.zeros_like(m))
    with pytest.raises(ValueError, match="token times"):
        enc(u, t + 2.0, c, m)  # absolute times instead of window-relative ones
    with pytest.raises(ValueError, match="token types"):
        check_tokens(u, t, c + 3, m, 16, 1.0)


# ---------------------------------------------------------------------------------------------- rotary


def test_rotary_periods_log_spaced_both_ends():
    w = rotary_omega(32, 1e-4, 4.0)
    periods = 2 * np.pi / w.astype(np.float64)
    np.testing.assert_allclose(periods[[0, -1]], [1e-4, 4.0], rtol=1e-5)
    ratios = periods[1:] / periods[:-1]
    np.testing.assert_allclose(ratios, ratios[0], rtol=1e-4)


def test_rotate_is_interleaved_pair_rotation_of_the_first_rotate_dim_channels():
    rng = np.random.default_rng(1)
    x = rng.standard_normal((1, 3, 2, 8)).astype(np.float32)  # [B, N, H, Dh]
    omega = rotary_omega(4, 0.1, 1.0)
    t = rng.random((1, 3)).astype(np.float32)
    out = np.asarray(rotate(x, *rotary_cos_sin(t, omega)))
    for n in range(3):
        for i in range(2):
            a = float(t[0, n]) * float(omega[i])
            r = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
            np.testing.assert_allclose(out[0, n, :, 2 * i:2 * i + 2], x[0, n, :, 2 * i:2 * i + 2] @ r.T, atol=1e-5)
    np.testing.assert_array_equal(out[..., 4:], x[..., 4:])  # channels beyond rotate_dim untouched


def test_rotary_attention_scores_depend_on_time_differences_only():
    rng = np.random.default_rng(2)
    q, k, v = (rng.standard_normal((2, n, 2, 8)).astype(np.float32) for n in (3, 5, 5))
    omega = rotary_omega(8, 0.05, 2.0)
    # dyadic times: t + 0.375 is exact in float32, so only the angle products round
    tq, tk = (np.round(rng.random(s) * 1024).astype(np.float32) / 1024 for s in ((2, 3), (2, 5)))
    for rv in (True, False):
        a = rotary_attention(q, k, v, rotary_cos_sin(tq, omega), rotary_cos_sin(tk, omega), rotate_value=rv)
        b = rotary_attention(q, k, v, rotary_cos_sin(tq + 0.375, omega), rotary_cos_sin(tk + 0.375, omega),
                             rotate_value=rv)
        np.testing.assert_allclose(a, b, atol=2e-5)


# ---------------------------------------------------------------------------------------------- invariances


@pytest.mark.parametrize("t_min,atol", [(5e-2, 3e-5), (1e-4, 2e-2)])
def test_time_shift_invariance(t_min, atol):
    """Shifting tokens and latents by one constant changes nothing. Times are dyadic so the shift is
    exact; what remains is float32 rounding of the angles omega * t, which with the paper's
    t_min = 1e-4 (2 pi per 0.1 ms) is ~4e-3 rad in the fastest pair and bounds the agreement."""
    cfg = dataclasses.replace(DEBUG, t_min=t_min, n_latents=16, n_latent_steps=16)
    enc = jitted(SpikeEncoder(cfg, nnx.Rngs(3)))
    u, t, c, m = make_tokens(np.random.default_rng(3), 2, 16, 30)
    t = np.round(t * 1024).astype(np.float32) / 1024
    z0 = enc(u, t, c, m)
    shift = np.float32(0.25)
    z1 = enc(u, t + shift, c, m, latent_time=cfg.latent_times() + shift)
    np.testing.assert_allclose(z1, z0, atol=atol)
    # and the shift does matter when only the tokens move
    z2 = enc(u, t + shift, c, m)
    assert float(jnp.max(jnp.abs(z2 - z0))) > 10 * atol


def test_masked_padding_changes_nothing(enc):
    rng = np.random.default_rng(4)
    u, t, c, m = make_tokens(rng, 3, 16, 20)
    z0 = enc(u, t, c, m)
    up, tp, cp, mp = make_tokens(np.random.default_rng(4), 3, 16, 20, pad=37)
    z1 = enc(up, tp, cp, mp)
    np.testing.assert_allclose(z1, z0, atol=1e-6)


def test_token_permutation_changes_nothing(enc):
    rng = np.random.default_rng(5)
    u, t, c, m = make_tokens(rng, 2, 16, 25, pad=5)
    perm = rng.permutation(u.shape[1])
    z0 = enc(u, t, c, m)
    z1 = enc(u[:, perm], t[:, perm], c[:, perm], m[:, perm])
    np.testing.assert_allclose(z1, z0, atol=1e-5)


def _duplicate_spikes(u, t, c, m, unit, times=2):
    """The token rows with every SPIKE token of ``unit`` repeated ``times`` times (same time)."""
    sel = (u == unit) & (c == SPIKE) & m
    extra = [np.where(sel, x, y) for x, y in ((u, 0), (t, 0.0), (c, SPIKE), (sel, False))]
    return [np.concatenate([a] + [e] * (times - 1), 1) for a, e in zip((u, t, c, m), extra)]


def test_unit_bias_weighs_a_spike_like_its_duplicates(enc):
    """The spike-rate normalisation's mechanism (``unit_bias``): a log-weight of log 2 on a unit's spike tokens
    is the same attention input as each of its spikes twice; zero bias is the paper's encoder; START/END
    tokens carry no bias (a bias on a unit without spikes changes nothing)."""
    u, t, c, m = make_tokens(np.random.default_rng(8), 3, 16, 30, pad=4)
    z0 = np.asarray(enc(u, t, c, m))
    np.testing.assert_array_equal(np.asarray(enc(u, t, c, m, unit_bias=np.zeros((3, 16), np.float32))), z0)
    unit = int(u[0][(c[0] == SPIKE) & m[0]][0])
    bias = np.zeros((3, 16), np.float32)
    bias[:, unit] = np.log(2.0)
    z_bias = np.asarray(enc(u, t, c, m, unit_bias=bias))
    z_dup = np.asarray(enc(*_duplicate_spikes(u, t, c, m, unit)))
    np.testing.assert_allclose(z_bias, z_dup, atol=2e-5)
    assert np.abs(z_bias - z0).max() > 1e-3  # the weight moved the output
    silent = [k for k in range(16) if not ((u == k) & (c == SPIKE) & m).any()]
    if silent:
        b2 = np.zeros((3, 16), np.float32)
        b2[:, silent] = 3.0
        np.testing.assert_array_equal(np.asarray(enc(u, t, c, m, unit_bias=b2)), z0)
    with pytest.raises(ValueError, match="unit_bias must be float"):
        enc(u, t, c, m, unit_bias=np.zeros((3, 17), np.float32))


def test_running_normalisation_makes_the_encoder_blind_to_a_units_gain(enc):
    """Every spike of unit 3 twice in a whole session (its rate x2, a gain change): with the normalisation the
    encoder's input and output are the same as before; without it they differ."""
    from brainvla_jax.data.windows import running_unit_bias, tokenize_windows

    rng = np.random.default_rng(9)
    st = np.sort(rng.uniform(0, 20, 3000))
    su = rng.integers(0, 16, st.size).astype(np.int32)
    d = su == 3
    st2 = np.sort(np.concatenate([st, st[d]]), kind="stable")
    su2 = np.concatenate([su, su[d]])[np.argsort(np.concatenate([st, st[d]]), kind="stable")]
    te = np.array([5.0, 12.5, 19.0])

    def run(times, units, norm):
        tb = tokenize_windows(times, units, 16, te, buckets=(1024,))
        ub = running_unit_bias(times, units, 16, te, 0.0, 30.0) if norm else None
        return np.asarray(enc(tb.unit, tb.time, tb.type, tb.mask, unit_bias=ub))

    np.testing.assert_allclose(run(st2, su2, True), run(st, su, True), atol=2e-5)
    assert np.abs(run(st2, su2, False) - run(st, su, False)).max() > 1e-3


def test_batch_rows_are_independent(enc):
    u, t, c, m = make_tokens(np.random.default_rng(6), 4, 16, 12)
    z = enc(u, t, c, m)
    z1 = enc(u[1:2], t[1:2], c[1:2], m[1:2])
    np.testing.assert_allclose(z[1:2], z1, atol=1e-6)


def test_dropout_only_with_a_key(enc):
    u, t, c, m = make_tokens(np.random.default_rng(7), 2, 16, 12)
    z = enc(u, t, c, m)
    np.testing.assert_array_equal(z, enc(u, t, c, m))
    k = jax.random.PRNGKey(0)
    za, zb = enc(u, t, c, m, dropout_key=k), enc(u, t, c, m, dropout_key=k)
    np.testing.assert_array_equal(za, zb)
    assert float(jnp.max(jnp.abs(za - z))) > 1e-3


def test_bf16_matmuls_stay_close():
    cfg = dataclasses.replace(DEBUG, matmul_dtype="bfloat16")
    e32, e16 = jitted(SpikeEncoder(DEBUG, nnx.Rngs(8))), jitted(SpikeEncoder(cfg, nnx.Rngs(8)))
    u, t, c, m = make_tokens(np.random.default_rng(8), 2, 16, 30)
    z32, z16 = e32(u, t, c, m), e16(u, t, c, m)
    assert z16.dtype == jnp.float32
    rel = float(jnp.linalg.norm(z16 - z32) / jnp.linalg.norm(z32))
    assert rel < 3e-2, rel


def test_gradients_are_finite_and_reach_every_parameter(raw_enc):
    u, t, c, m = make_tokens(np.random.default_rng(9), 2, 16, 10, pad=4)
    graphdef, params = nnx.split(raw_enc, nnx.Param)

    def f(p):
        return jnp.sum(nnx.merge(graphdef, p)(u, t, c, m) ** 2)

    g = jax.jit(jax.grad(f))(params)
    leaves = jax.tree.leaves(g)
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in leaves)
    assert all(float(jnp.max(jnp.abs(x))) > 0 for x in leaves)


def test_paper_config_output_shape():
    enc = jitted(SpikeEncoder(encoder_config("paper", n_units=20), nnx.Rngs(0)))
    u, t, c, m = make_tokens(np.random.default_rng(10), 2, 20, 60, pad=8)
    z = enc(u, t, c, m)
    assert z.shape == (2, 38, 4096) and bool(jnp.all(jnp.isfinite(z)))


# ---------------------------------------------------------------------------------------------- compile count


def test_second_batch_in_the_same_bucket_compiles_nothing(raw_enc):
    graphdef, params = nnx.split(raw_enc, nnx.Param)

    @jax.jit
    def fwd(p, u, t, c, m):
        return nnx.merge(graphdef, p)(u, t, c, m)

    rng = np.random.default_rng(11)
    a = make_tokens(rng, 4, 16, 20, pad=12)  # L = 64
    b = make_tokens(rng, 4, 16, 28, pad=4)   # same bucket L = 64, other content
    fwd(params, *a).block_until_ready()
    fwd(params, *b).block_until_ready()
    assert fwd._cache_size() == 1
    fwd(params, *make_tokens(rng, 4, 16, 20, pad=76)).block_until_ready()  # next bucket: one more
    assert fwd._cache_size() == 2


# ---------------------------------------------------------------------------------------------- reference


def _np(x):
    return np.asarray(x, np.float64)


def _ln(x, p):
    mu = x.mean(-1, keepdims=True)
    var = ((x - mu) ** 2).mean(-1, keepdims=True)
    return (x - mu) / np.sqrt(var + 1e-5) * _np(p.scale[...]) + _np(p.bias[...])


def _lin(x, p):
    y = x @ _np(p.kernel[...])
    return y + _np(p.bias[...]) if p.bias is not None else y


def _rot(x, t, omega, sign=1.0):
    """Rotate one head vector; angles rounded as float32 (as the model computes them), the rest float64."""
    out = x.copy()
    for i, w in enumerate(omega):
        a = float(np.float32(t) * np.float32(w)) * sign
        c, s = math.cos(a), math.sin(a)
        x0, x1 = x[2 * i], x[2 * i + 1]
        out[2 * i], out[2 * i + 1] = x0 * c - x1 * s, x1 * c + x0 * s
    return out


def _attn(q, k, v, tq, tk, valid, omega, rotate_value):
    nq, h, d = q.shape
    out = np.zeros_like(q)
    for hh in range(h):
        for i in range(nq):
            qi = _rot(q[i, hh], tq[i], omega)
            js = [j for j in range(k.shape[0]) if valid[j]]
            s = np.array([qi @ _rot(k[j, hh], tk[j], omega) / math.sqrt(d) for j in js])
            a = np.exp(s - s.max())
            a /= a.sum()
            acc = np.zeros(d)
            for aj, j in zip(a, js):
                acc += aj * (_rot(v[j, hh], tk[j], omega) if rotate_value else v[j, hh])
            out[i, hh] = _rot(acc, tq[i], omega, -1.0) if rotate_value else acc
    return out


def _ffn(x, p):
    h = _lin(_ln(x, p.norm), p.w_in)
    a, g = np.split(h, 2, axis=-1)
    gelu = 0.5 * g * (1 + np.vectorize(math.erf)(g / math.sqrt(2)))
    return _lin(a * gelu, p.w_out)


def reference_encoder(enc, u, t, c, m):
    """Slow explicit-loop float64 forward of SpikeEncoder (evaluation mode)."""
    cfg = enc.cfg
    omega = rotary_omega(cfg.rotate_dim, cfg.t_min, cfg.t_max)
    lt = cfg.latent_times()
    outs = []
    for b in range(u.shape[0]):
        x = np.stack([_np(enc.unit_emb[...])[u[b, j]] + _np(enc.type_emb[...])[c[b, j]] for j in range(u.shape[1])])
        ca = enc.enc_atn
        kv = _lin(_ln(x, ca.norm_context), ca.to_kv)
        k, v = np.split(kv, 2, axis=-1)
        lat = _np(enc.latent_emb[...])[cfg.latent_index()]
        q = _lin(_ln(lat, ca.norm), ca.to_q)
        hd = (cfg.cross_heads, cfg.cross_head_dim)
        o = _attn(q.reshape(-1, *hd), k.reshape(-1, *hd), v.reshape(-1, *hd), lt, t[b], m[b], omega, True)
        lat = lat + _lin(o.reshape(len(lat), -1), ca.to_out)
        lat = lat + _ffn(lat, enc.enc_ffn)
        for layer in enc.layers:
            sa = layer.attn
            qkv = _lin(_ln(lat, sa.norm), sa.to_qkv)
            qq, kk, vv = (a.reshape(len(lat), cfg.self_heads, cfg.self_head_dim) for a in np.split(qkv, 3, -1))
            o = _attn(qq, kk, vv, lt, lt, np.ones(len(lat), bool), omega, True)
            lat = lat + _lin(o.reshape(len(lat), -1), sa.to_out)
            lat = lat + _ffn(lat, layer.ffn)
        outs.append(_lin(_ln(lat, enc.proj_norm), enc.proj))
    return np.stack(outs)


def test_agrees_with_explicit_loop_float64_reference():
    cfg = dataclasses.replace(DEBUG, n_units=6, n_latents=4, n_latent_steps=4, depth=2)
    enc = SpikeEncoder(cfg, nnx.Rngs(12))
    # non-trivial LayerNorm affine parameters so the reference checks them too
    rng = np.random.default_rng(12)
    for _, var in nnx.iter_graph(enc):
        if isinstance(var, nnx.Param) and var[...].ndim == 1:
            var[...] = var[...] + 0.1 * jnp.asarray(rng.standard_normal(var[...].shape), jnp.float32)
    u, t, c, m = make_tokens(rng, 2, 6, 9, pad=3)
    got = np.asarray(jitted(enc)(u, t, c, m), np.float64)
    want = reference_encoder(enc, u, t, c, m)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)


# ---------------------------------------------------------------------------------------------- POYO readout


def test_poyo_readout_shape_and_query_times():
    cfg = poyo_config("debug", n_queries=8)
    np.testing.assert_allclose(cfg.query_times(), 1.0 - (7.5 - np.arange(8)) * 0.02, rtol=1e-6)
    np.testing.assert_allclose(poyo_query_times(1), [0.99], rtol=1e-6)  # current bin's centre
    model = jitted(POYOReadout(cfg, nnx.Rngs(0)))
    u, t, c, m = make_tokens(np.random.default_rng(13), 3, 16, 20, pad=4)
    y = model(u, t, c, m)
    assert y.shape == (3, 8, 2)
    # padding invariance holds for the readout too
    y2 = model(*make_tokens(np.random.default_rng(13), 3, 16, 20, pad=20))
    np.testing.assert_allclose(y, y2, atol=1e-6)
    # different query times give different outputs (the time enters through rotary)
    y3 = model(u, t, c, m, query_time=cfg.query_times() - 0.3)
    assert float(jnp.max(jnp.abs(y3 - y))) > 1e-4
