"""Causal normalisation of the baselines (issue 15 item 3): ``PipelineConfig.baseline_norm``.

The default ("train": pooled training statistics) decoder's prediction at bin k is a function of the test
session's bins up to k only; the old whole-test-session z-scoring ("session") is not, and is labelled
non-causal.
"""

import dataclasses

import numpy as np
import pytest

from brainvla_jax.config import get_pipeline
from brainvla_jax.stages import baselines as stage


def _session(seed, T=600, N=12, D=2):
    rng = np.random.default_rng(seed)
    C = np.random.default_rng(7).normal(0, 0.5, (D, N))
    v = np.cumsum(rng.normal(0, 0.1, (T, D)), 0)
    v = (v - v.mean(0)).astype(np.float32)
    counts = rng.poisson(np.exp(-0.5 + np.clip(v @ C, -3, 3))).astype(np.float32)
    return dict(counts=counts, velocity=v, mask=np.ones(T, bool))


@pytest.fixture(scope="module")
def data():
    train = [_session(s) for s in (1, 2)]
    val = [_session(3)]
    test = _session(4)["counts"]
    k = 300
    changed = test.copy()
    changed[k + 1:] = changed[k + 1:] * 3 + 2  # a later drift of the test session: rates up, offsets up
    return train, val, test, changed, k


def _cfg(norm):
    return dataclasses.replace(get_pipeline("debug"), baseline_norm=norm, baseline_calib_bins=100,
                               baseline_epochs=1, baseline_steps_per_epoch=3, lstm_hidden=8)


@pytest.mark.parametrize("norm", ["train", "calibration"])
def test_wiener_prediction_at_k_ignores_later_bins(data, norm):
    train, _, test, changed, k = data
    a = stage.wiener_decode(_cfg(norm), train, {"s": test})["s"]
    b = stage.wiener_decode(_cfg(norm), train, {"s": changed})["s"]
    np.testing.assert_allclose(a[:k + 1], b[:k + 1], rtol=1e-6, atol=1e-6)
    assert not np.allclose(a[k + 1:], b[k + 1:])  # the later bins themselves are decoded from the new counts


def test_session_norm_is_not_causal(data):
    """The control: whole-session z-scoring lets the later bins move the prediction at bin k."""
    train, _, test, changed, k = data
    a = stage.wiener_decode(_cfg("session"), train, {"s": test})["s"]
    b = stage.wiener_decode(_cfg("session"), train, {"s": changed})["s"]
    assert np.abs(a[:k + 1] - b[:k + 1]).max() > 1e-3


def test_presets_normalise_causally():
    """The paper presets and the D2 CPU presets: pooled training statistics and raw spike tokens (the paper); the
    D1 CPU presets: each test session's calibration block for the binned baselines, the counterpart of their spike
    encoders' spike-rate normalisation (config.py)."""
    for name in ("paper-d1", "paper-d2", "tiny-d2", "small-d2"):
        assert get_pipeline(name).baseline_norm == "train" and get_pipeline(name).spike_norm_s == 0
    for name in ("tiny-d1", "small-d1"):
        assert get_pipeline(name).baseline_norm == "calibration" and get_pipeline(name).spike_norm_s == 30.0
    with pytest.raises(ValueError, match="baseline_norm"):
        dataclasses.replace(get_pipeline("debug"), baseline_norm="test")


def test_lstm_prediction_at_k_ignores_later_bins(data):
    train, val, test, changed, k = data
    cfg = _cfg("train")
    preds = stage.lstm_decode(cfg, train, val, {"a": test, "b": changed}, progress=False)
    np.testing.assert_allclose(preds["a"][:k + 1], preds["b"][:k + 1], rtol=1e-5, atol=1e-5)
    old = stage.lstm_decode(_cfg("session"), train, val, {"a": test, "b": changed}, progress=False)
    assert np.abs(old["a"][:k + 1] - old["b"][:k + 1]).max() > 1e-4


def test_train_norm_uses_pooled_training_statistics(data):
    """"train" = the pooled statistics of the training sessions (those the FALCON streaming decoders save)."""
    from brainvla_jax.baselines.wiener import zscore_stats

    train, _, test, _, _ = data
    tr_st, te_st = stage.norm_stats(_cfg("train"), [a["counts"] for a in train], {"s": test})
    mu, sd = zscore_stats(np.concatenate([a["counts"] for a in train]))
    np.testing.assert_allclose(tr_st[0], mu) and np.testing.assert_allclose(te_st["s"][1], sd)
    _, cal = stage.norm_stats(_cfg("calibration"), [a["counts"] for a in train], {"s": test})
    np.testing.assert_allclose(cal["s"][0], test[:100].mean(0), rtol=1e-6)
