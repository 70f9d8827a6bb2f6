"""Causal spike windows (numpy and on-device versions) and binned history."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from brainvla_jax.data.windows import (
    DEFAULT_BUCKETS, END, SPIKE, START, TokenBatch, bucket_length, count_history, max_window_spikes,
    running_unit_bias, session_start, tokenize_windows, window_tokens_jax,
)


def _session(n_units=12, rate=15.0, dur=30.0, seed=0, ms=True):
    rng = np.random.default_rng(seed)
    n = rng.poisson(rate * dur * n_units)
    t = np.sort(rng.uniform(0, dur, n))
    if ms:
        t = np.round(t, 3)  # 1 ms resolution, as FALCON M2
    u = rng.integers(0, n_units, n).astype(np.int32)
    return t, u


def _reference(t, u, n_units, te, window):
    """Direct per-query loop: the definition."""
    rows = []
    for e in te:
        sel = (t >= e - window) & (t < e)
        toks = [(k, 0.0, START) for k in range(n_units)]
        toks += [(int(uu), float(tt - (e - window)), SPIKE) for tt, uu in zip(t[sel], u[sel])]
        toks += [(k, window, END) for k in range(n_units)]
        rows.append(toks)
    return rows


def _valid(batch_fields, q):
    unit, time, typ, mask = (np.asarray(f[q]) for f in batch_fields)
    return sorted(zip(typ[mask].tolist(), unit[mask].tolist(), np.round(time[mask], 4).tolist()))


def test_matches_definition_including_start_of_recording():
    t, u = _session()
    te = np.array([0.02, 0.5, 0.999, 1.0, 1.02, 7.34, 29.98, 30.0])
    tb = tokenize_windows(t, u, 12, te)
    ref = _reference(t, u, 12, te, 1.0)
    assert isinstance(tb, TokenBatch) and len(jax.tree.leaves(tb)) == 4  # a pytree
    L = tb.unit.shape[1]
    assert L in DEFAULT_BUCKETS and L == bucket_length(max(len(r) for r in ref))
    for q, r in enumerate(ref):
        m = tb.mask[q]
        assert m.sum() == len(r)
        assert not m[len(r):].any()  # valid tokens first, then padding
        got = list(zip(tb.unit[q][m].tolist(), tb.time[q][m].tolist(), tb.type[q][m].tolist()))
        assert [(a, c) for a, _, c in got] == [(a, c) for a, _, c in r]
        np.testing.assert_allclose([b for _, b, _ in got], [b for _, b, _ in r], atol=1e-6)
    assert tb.time[tb.mask].min() >= 0 and tb.time[tb.mask].max() <= 1.0
    # a window ending before 1 s starts at a negative time: START still at 0, spikes shifted by −(t_end − 1)
    q0 = tb.time[0][tb.mask[0] & (tb.type[0] == SPIKE)]
    assert np.all(q0 >= 1.0 - 0.02 - 1e-6)
    assert tb.unit.dtype == np.int32 and tb.time.dtype == np.float32 and tb.type.dtype == np.int32
    assert tb.mask.dtype == bool


def test_boundaries_half_open():
    t = np.array([0.5, 1.0, 1.5, 2.0])
    u = np.array([0, 1, 0, 1], np.int32)
    tb = tokenize_windows(t, u, 2, [2.0], window=1.0, buckets=(8,))
    spikes = tb.mask[0] & (tb.type[0] == SPIKE)
    # [1.0, 2.0): includes 1.0 (time 0) and 1.5, excludes 2.0
    assert tb.time[0][spikes].tolist() == [0.0, 0.5]
    assert tb.unit[0][spikes].tolist() == [1, 0]
    assert (tb.type[0][tb.mask[0]] == START).sum() == 2 and (tb.type[0][tb.mask[0]] == END).sum() == 2


def test_buckets_min_len_and_errors():
    t, u = _session(n_units=4, rate=50, dur=5)
    tb = tokenize_windows(t, u, 4, [3.0], buckets=(64, 256, 1024))
    assert tb.unit.shape == (1, 256)
    assert tokenize_windows(t, u, 4, [3.0], buckets=(64, 256, 1024), min_len=300).unit.shape == (1, 1024)
    with pytest.raises(ValueError, match=r"tokens, more than the largest bucket 64"):
        tokenize_windows(t, u, 4, [3.0], buckets=(32, 64))
    assert bucket_length(256) == 256 and bucket_length(257) == 512
    with pytest.raises(ValueError, match="largest bucket is 8192"):
        bucket_length(9000)
    with pytest.raises(ValueError, match="sorted"):
        tokenize_windows(t[::-1].copy(), u, 4, [3.0])
    with pytest.raises(ValueError, match="n_units=3"):
        tokenize_windows(t, u, 3, [3.0])
    # no spikes at all: only START/END
    tb = tokenize_windows(np.zeros(0), np.zeros(0, np.int32), 3, [1.0, 2.0], buckets=(8,))
    assert tb.mask.sum(1).tolist() == [6, 6]


def test_tokenize_windows_has_no_per_window_python_loop():
    """1000 windows of a 176-unit, ~20 Hz session are tokenized without a Python loop over the windows: the number
    of Python and C function calls does not grow with the number of windows (counted with ``sys.setprofile``;
    a per-window loop makes ≥ 1000 more). The speed itself is measured in benchmarks/windows_bench.py."""
    import sys

    t, u = _session(n_units=176, rate=20, dur=120, ms=True)

    def calls(n_windows: int) -> tuple[int, object]:
        te = np.linspace(1.0, 120.0, n_windows)
        count = [0]

        def prof(frame, event, arg):
            if event in ("call", "c_call"):
                count[0] += 1

        sys.setprofile(prof)
        try:
            tb = tokenize_windows(t, u, 176, te)
        finally:
            sys.setprofile(None)
        return count[0], tb

    few, _ = calls(10)
    many, tb = calls(1000)
    assert tb.unit.shape == (1000, 4096)
    assert many < few + 200, (few, many)


def _jax_tokens(t, u, n_units, te, max_spikes, n_spikes=None):
    f = jax.jit(window_tokens_jax, static_argnames=("n_units", "max_spikes", "window"))
    return f(jnp.asarray(t, jnp.float32), jnp.asarray(u), n_spikes, n_units=n_units, t_end=jnp.asarray(te, jnp.float32),
             max_spikes=max_spikes)


def test_jax_same_multiset_as_numpy():
    # continuous spike times, and the numpy side given the same float32-rounded inputs, so that no spike
    # sits on a window edge where the two precisions could decide differently (see the precision test)
    t, u = _session(n_units=10, rate=20, dur=20, seed=3, ms=False)
    t = t.astype(np.float32).astype(np.float64)
    te = (np.arange(1, 51) * 0.4).astype(np.float32).astype(np.float64)  # 0.4 .. 20.0, incl. windows before 1 s
    ms = max_window_spikes(t, te)
    tb = tokenize_windows(t, u, 10, te)
    out = _jax_tokens(t, u, 10, te, ms + 7)
    assert out[0].shape == (50, 20 + ms + 7)
    for q in range(len(te)):
        assert _valid(out, q) == _valid((tb.unit, tb.time, tb.type, tb.mask), q)


def test_jax_padded_spike_arrays_and_overflow_keeps_latest():
    t, u = _session(n_units=5, rate=20, dur=10, seed=4)
    pad_t = np.concatenate([t, np.full(100, 3.0)])  # garbage after n_spikes
    pad_u = np.concatenate([u, np.zeros(100, np.int32)])
    te = np.array([2.0, 5.0, 10.0])
    ms = max_window_spikes(t, te)
    a = _jax_tokens(pad_t, pad_u, 5, te, ms, n_spikes=jnp.int32(len(t)))
    tb = tokenize_windows(t, u, 5, te)
    for q in range(3):
        assert _valid(a, q) == _valid((tb.unit, tb.time, tb.type, tb.mask), q)
    # too few slots: the latest max_spikes spikes are kept
    k = 10
    b = _jax_tokens(t, u, 5, te, k)
    for q, e in enumerate(te):
        sel = np.flatnonzero((t >= e - 1) & (t < e))[-k:]
        got = np.asarray(b[1][q])[np.asarray(b[3][q]) & (np.asarray(b[2][q]) == SPIKE)]
        np.testing.assert_allclose(np.sort(got), np.sort(t[sel] - (e - 1)), atol=1e-4)


def test_jax_float32_precision_20_minute_session():
    """20 min in float32: token times within ~0.12 ms of float64; membership differs only at window edges."""
    t, u = _session(n_units=20, rate=5, dur=1200.0, seed=5, ms=True)
    te = np.sort(np.random.default_rng(6).uniform(1000, 1200, 40))
    te = np.round(te / 0.02) * 0.02  # bin grid
    ms = max_window_spikes(t, te) + 4
    un, tm, ty, mk = (np.asarray(x) for x in _jax_tokens(t, u, 20, te, ms))
    lo_edge = 2e-4
    for q, e in enumerate(te):
        ref = np.sort(t[(t >= e - 1) & (t < e)] - (e - 1))
        got = np.sort(tm[q][mk[q] & (ty[q] == SPIKE)])
        near_edge = np.abs(ref) < lo_edge
        near_edge |= np.abs(ref - 1) < lo_edge
        if len(got) == len(ref):
            np.testing.assert_allclose(got, ref, atol=1.5e-4)
        else:  # any difference must come from spikes within a float32 ulp of an edge
            assert abs(len(got) - len(ref)) <= near_edge.sum()
    assert np.all(tm[mk] >= -1e-4) and np.all(tm[mk] <= 1.0 + 1e-4)


def test_jax_batch_dims_and_no_recompile():
    t, u = _session(n_units=6, rate=10, dur=10, seed=7)
    f = jax.jit(window_tokens_jax, static_argnames=("n_units", "max_spikes", "window"))
    tt, uu = jnp.asarray(t, jnp.float32), jnp.asarray(u)
    a = f(tt, uu, None, n_units=6, t_end=jnp.float32(5.0), max_spikes=128)
    assert a[0].shape == (12 + 128,)
    b = f(tt, uu, None, n_units=6, t_end=jnp.full((2, 3), 5.0, jnp.float32), max_spikes=128)
    assert b[0].shape == (2, 3, 140)
    np.testing.assert_array_equal(np.asarray(b[1][1, 2]), np.asarray(a[1]))
    f(tt, uu, None, n_units=6, t_end=jnp.float32(7.0), max_spikes=128)
    n0 = f._cache_size()
    f(tt, uu, None, n_units=6, t_end=jnp.float32(8.0), max_spikes=128)
    assert f._cache_size() == n0


def test_count_history():
    counts = np.arange(12).reshape(6, 2)
    h = count_history(counts, [0, 2, 5], 3)
    assert h.shape == (3, 3, 2) and h.dtype == np.float32
    np.testing.assert_array_equal(h[0], [[0, 0], [0, 0], [0, 1]])
    np.testing.assert_array_equal(h[1], counts[0:3])
    np.testing.assert_array_equal(h[2], counts[3:6])
    with pytest.raises(ValueError, match=r"\[0, T=6\)"):
        count_history(counts, [6], 2)


def test_running_unit_bias_counts_the_sessions_own_past_only():
    """The definition, by a direct loop: unit u's rate over [max(t_start, t_end − H), t_end) (at least 1 s),
    floored at 1 Hz, bias log(10 Hz / rate); spikes at or after t_end and before t_start are not read."""
    t, u = _session(n_units=6, rate=4.0, dur=40.0, seed=3)
    u[u == 5] = 4  # unit 5 silent: the floor
    t_start, H = 2.0, 10.0
    te = np.array([2.5, 3.0, 7.77, 12.0, 30.0, 39.9])
    got = running_unit_bias(t, u, 6, te, t_start, H)
    for q, e in enumerate(te):
        lo = max(t_start, e - H)
        for k in range(6):
            n = np.sum((t >= lo) & (t < e) & (u == k))
            want = np.log(10.0) - np.log(max(n / max(e - lo, 1.0), 1.0))
            assert got[q, k] == pytest.approx(want, abs=1e-5), (q, k)
    # causal: spikes after the last query and before t_start change nothing
    t2 = np.concatenate([[0.5, 1.0], t, [39.95, 39.99]])
    u2 = np.concatenate([[0, 0], u, [1, 1]]).astype(np.int32)
    np.testing.assert_array_equal(running_unit_bias(t2, u2, 6, te, t_start, H), got)
    with pytest.raises(ValueError, match="history must be >= the window"):
        running_unit_bias(t, u, 6, te, t_start, 0.5)
    assert session_start(np.array([0.02, 0.04, 0.06])) == pytest.approx(0.0)


def test_default_buckets_pad_at_most_an_eighth_above_2048_tokens():
    """The padded token length is what the spike encoder pays for (session 17: the tiny D1 store's busiest window,
    2,211 tokens, padded to 4,096 under powers of two doubled stage C's encoder cost): every length from 2,049 to
    8,192 tokens is padded by at most 12.5 %, and every shorter one by less than 256 tokens."""
    n = np.arange(1, 8193)
    L = np.array([bucket_length(int(k)) for k in n])
    assert np.all(L >= n)
    assert np.all(L[n > 2048] <= 1.125 * n[n > 2048]), "more than 12.5 % padding above 2,048 tokens"
    assert np.all(L[n <= 2048] - n[n <= 2048] < 256)
    assert bucket_length(2211) == 2304 and bucket_length(1243) == 1280  # the tiny D1 / D2 stores' busiest windows
