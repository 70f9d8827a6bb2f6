"""Wiener filter and LSTM baselines on a synthetic linear-Gaussian-Poisson decoding problem."""

import numpy as np
import pytest

from brainvla_jax.baselines.lstm import LSTMConfig, predict_lstm, train_lstm
from brainvla_jax.baselines.wiener import (
    fit_wiener, predict_wiener, smooth_causal, zscore_stats,
)
from brainvla_jax.data.windows import count_history
from brainvla_jax.metrics import r2_variance_weighted


def _session(seed, T=3000, N=40, D=2, C=None, tau=10.0, gain=1.0):
    """Smooth velocity (OU, timescale tau bins) → log-linear rates → Poisson counts; rates lead by 2 bins."""
    rng = np.random.default_rng(seed)
    if C is None:
        C = np.random.default_rng(123).normal(0, 0.6, (D, N))
    a = np.exp(-1 / tau)
    v = np.zeros((T, D))
    e = rng.normal(0, np.sqrt(1 - a * a), (T, D))
    for t in range(1, T):
        v[t] = a * v[t - 1] + e[t]
    drive = np.vstack([v[2:], np.zeros((2, D))])  # neurons lead movement by 2 bins: decoding needs lags
    rate = gain * np.exp(-0.7 + drive @ C)
    counts = rng.poisson(rate).astype(np.int32)
    mask = np.ones(T, bool)
    mask[rng.integers(0, T, 50)] = False
    return counts, v.astype(np.float32), mask


@pytest.fixture(scope="module")
def sessions():
    return [_session(s, gain=g) for s, g in ((1, 1.0), (2, 1.3), (3, 0.8), (4, 1.1))]


def test_wiener_decodes_and_picks_alpha(sessions):
    train, test = sessions[:3], sessions[3]
    model = fit_wiener(train, n_lags=5)
    assert model.W.shape == (5, 40, 2) and model.b.shape == (2,)
    # the chosen alpha maximises the (leave-one-session-out) CV score
    assert model.alpha == model.alphas[int(np.argmax(model.cv_scores))]
    assert np.all(model.cv_scores.max() >= model.cv_scores)
    pred = np.asarray(predict_wiener(model, test[0]))
    r2 = r2_variance_weighted(test[1], pred, test[2])
    assert r2 > 0.5, r2
    # lags matter (the neurons lead by 2 bins): 1 lag is clearly worse
    r2_1 = r2_variance_weighted(test[1], np.asarray(predict_wiener(fit_wiener(train, n_lags=1), test[0])), test[2])
    assert r2 > r2_1 + 0.05, (r2, r2_1)


def _design(sessions, n_lags, sigma=0.0):
    """Reference lagged design (lag 0 first), z-scored per session, masked rows."""
    X, Y = [], []
    for c, v, m in sessions:
        x = smooth_causal(c.astype(np.float64), sigma)
        mu, sd = zscore_stats(x)
        h = count_history((x - mu) / sd, np.arange(len(x)), n_lags)[:, ::-1]
        X.append(h.reshape(len(x), -1)[m])
        Y.append(v[m])
    return np.concatenate(X).astype(np.float64), np.concatenate(Y)


def test_wiener_cv_alpha_is_near_test_optimal(sessions):
    """The CV-chosen alpha gives nearly the best held-out R² of the grid, with plenty and with scarce data."""
    from sklearn.linear_model import Ridge

    alphas = np.logspace(-2, 6, 9)
    Xt, Yt = _design(sessions[3:], 5)
    tiny = [(c[:150], v[:150], m[:150]) for c, v, m in sessions[:3]]  # 150 bins vs 200 features per session
    for train in (sessions[:3], tiny):
        model = fit_wiener(train, n_lags=5, alphas=alphas)
        X, Y = _design(train, 5)
        test_r2 = [r2_variance_weighted(Yt, Ridge(alpha=a).fit(X, Y).predict(Xt)) for a in alphas]
        chosen = test_r2[list(alphas).index(model.alpha)]
        assert chosen >= max(test_r2) - 0.03, (model.alpha, chosen, max(test_r2))
    # scarce data: the penalty matters and CV does not pick the unregularised end
    assert alphas[0] < model.alpha
    assert model.cv_scores.max() > model.cv_scores[0] + 0.05


def test_wiener_closed_form_matches_sklearn_ridge(sessions):
    from sklearn.linear_model import Ridge

    train = sessions[:2]
    model = fit_wiener(train, n_lags=3, alphas=(37.0,), smooth_sigma=1.5)
    ref = Ridge(alpha=37.0).fit(*_design(train, 3, 1.5))
    np.testing.assert_allclose(model.W.reshape(-1, 2), ref.coef_.T, rtol=2e-3, atol=2e-5)
    np.testing.assert_allclose(model.b, ref.intercept_, atol=2e-5)


def test_wiener_single_session_cv_and_modes(sessions):
    m = fit_wiener(sessions[:1], n_lags=2, cv_folds=4)
    assert np.isfinite(m.cv_scores).all() and m.cv_scores.max() > 0.3
    for mode in ("train", "none"):
        mm = fit_wiener(sessions[:3], n_lags=3, zscore=mode)
        r2 = r2_variance_weighted(sessions[3][1], np.asarray(predict_wiener(mm, sessions[3][0])), sessions[3][2])
        assert r2 > 0.4, (mode, r2)
    with pytest.raises(ValueError, match="zscore"):
        fit_wiener(sessions[:1], zscore="global")
    with pytest.raises(ValueError, match=r"counts \[T, N\], velocity \[T, D\]"):
        fit_wiener([(np.zeros((10, 3)), np.zeros((9, 2)))])


def test_wiener_is_causal(sessions):
    c = sessions[3][0]
    model = fit_wiener(sessions[:2], n_lags=5, smooth_sigma=2.0)
    stats = zscore_stats(smooth_causal(c.astype(np.float64), 2.0))
    a = np.asarray(predict_wiener(model, c, stats=stats))
    c2 = c.copy()
    c2[1500:] = np.random.default_rng(0).poisson(3.0, c2[1500:].shape)
    b = np.asarray(predict_wiener(model, c2, stats=stats))
    np.testing.assert_array_equal(a[:1500], b[:1500])
    assert np.abs(a[1500:] - b[1500:]).max() > 0.1  # the future did change
    # with n_lags=5 and smoothing 7 bins long, bin t depends on counts[t-10 .. t] only
    c3 = c.copy()
    c3[:1000] = 0
    np.testing.assert_allclose(np.asarray(predict_wiener(model, c3, stats=stats))[1011:], a[1011:], atol=1e-5)


def _small_cfg(**kw):
    base = dict(hidden=16, layers=2, window_bins=20, batch_size=64, lr=3e-3, max_epochs=6, patience=6,
                steps_per_epoch=25, eval_batch=512)
    base.update(kw)
    return LSTMConfig(**base)


@pytest.fixture(scope="module")
def small_sessions():
    return [_session(s, T=1200, N=16) for s in (11, 12, 13)]


def test_lstm_learns(small_sessions):
    train, val = small_sessions[:2], small_sessions[2:]
    state, hist = train_lstm(train, val, _small_cfg(), seed=0, progress=False)
    assert hist["epochs"] == 6 and len(hist["train_loss"]) == 6 == len(hist["val_loss"])
    assert hist["train_loss"][-1] < 0.5 * hist["train_loss"][0], hist["train_loss"]
    assert min(hist["val_loss"]) < 0.5  # scaled units: predicting the mean gives ~1
    pred = predict_lstm(state, val[0][0])
    assert pred.shape == (1200, 2) and pred.dtype == np.float32
    assert r2_variance_weighted(val[0][1], pred, val[0][2]) > 0.5


def test_lstm_early_stopping_on_flat_validation(small_sessions):
    train = small_sessions[:2]
    c, v, m = small_sessions[2]
    noise_val = [(c, np.random.default_rng(0).normal(0, 1, v.shape).astype(np.float32), m)]  # unpredictable
    cfg = _small_cfg(max_epochs=30, patience=2, steps_per_epoch=5)
    state, hist = train_lstm(train, noise_val, cfg, seed=1, progress=False)
    assert hist["stopped_early"] and hist["epochs"] < 30
    assert hist["epochs"] - 1 - hist["best_epoch"] == cfg.patience
    assert hist["val_loss"][hist["best_epoch"]] == min(hist["val_loss"])
    # the returned parameters are the best evaluation's
    pred = predict_lstm(state, c)
    y = (noise_val[0][1] - np.asarray(state.y_mean)) / float(state.y_scale)
    p = (pred - np.asarray(state.y_mean)) / float(state.y_scale)
    np.testing.assert_allclose(((p - y) ** 2).mean(-1)[m].mean(), min(hist["val_loss"]), rtol=1e-3)


def test_lstm_is_causal_and_sees_one_window(small_sessions):
    train, val = small_sessions[:2], small_sessions[2:]
    state, _ = train_lstm(train, val, _small_cfg(max_epochs=1, steps_per_epoch=3), seed=0, progress=False)
    c = val[0][0]
    stats = zscore_stats(c)
    a = predict_lstm(state, c, stats=stats)
    c2 = c.copy()
    c2[600:] = 7
    b = predict_lstm(state, c2, stats=stats)
    np.testing.assert_array_equal(a[:600], b[:600])
    assert np.abs(a[600:] - b[600:]).max() > 1e-3
    c3 = c.copy()
    c3[:300] = 5  # more than window_bins (20) before bin 320: no influence there
    np.testing.assert_allclose(predict_lstm(state, c3, stats=stats)[320:], a[320:], atol=1e-6)


def test_lstm_resumes_through_the_loop(small_sessions, tmp_path):
    """The LSTM trains through the one loop: 2 epochs, then resumed to 3, equals 3 epochs straight."""
    train, val = small_sessions[:2], small_sessions[2:]
    cfg = _small_cfg(max_epochs=3, steps_per_epoch=4)
    ref, h_ref = train_lstm(train, val, cfg, seed=0, progress=False)
    d = tmp_path / "lstm"
    kw = dict(log_path=str(d / "log.csv"), ckpt_dir=str(d / "ck"), progress=False)
    train_lstm(train, val, _small_cfg(max_epochs=2, steps_per_epoch=4), seed=0, **kw)
    got, h = train_lstm(train, val, cfg, seed=0, resume=True, **kw)
    assert h["loop"].start_step == 8 and h["epochs"] == 3
    assert h["val_loss"] == h_ref["val_loss"] and h["train_loss"] == h_ref["train_loss"]
    np.testing.assert_array_equal(predict_lstm(got, val[0][0]), predict_lstm(ref, val[0][0]))
