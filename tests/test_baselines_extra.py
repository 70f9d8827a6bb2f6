"""The binned neural baselines of Table 1 (CycleGAN+WF, NoMAD-inspired, SPINT, NDT2-style, NDT3-style):
each learns a synthetic linear-tuning problem on which the Wiener filter reaches a known R², and each decodes
causally (the prediction at bin k does not change when the bins after k change)."""

import dataclasses

import numpy as np
import pytest
from flax import nnx

from brainvla_jax.baselines import BASELINES, resolve_baselines
from brainvla_jax.baselines import cyclegan, ndt2, ndt3, nomad, spint
from brainvla_jax.baselines.binned import TrainBudget
from brainvla_jax.baselines.wiener import fit_wiener, predict_wiener, zscore_stats
from brainvla_jax.metrics import r2_variance_weighted

N, D = 24, 2
BUDGET = TrainBudget(max_epochs=4, patience=6, steps_per_epoch=20, batch_size=32, lr=3e-3, eval_rows=256)


def _drive_to_counts(v, rng, gain=1.0):
    C = np.random.default_rng(123).normal(0, 0.7, (D, N))  # the same tuning in every session
    drive = np.vstack([v[2:], np.zeros((2, D))])  # neurons lead movement by 2 bins
    return rng.poisson(gain * np.exp(-0.5 + drive @ C)).astype(np.int32)


def _ou(rng, T, tau=10.0):
    a = np.exp(-1 / tau)
    e = rng.normal(0, np.sqrt(1 - a * a), (T, D))
    v = np.zeros((T, D))
    for t in range(1, T):
        v[t] = a * v[t - 1] + e[t]
    return v


def _session(seed, T=800, gain=1.0):
    """Smooth (OU) velocity → log-linear rates → Poisson counts."""
    rng = np.random.default_rng(seed)
    v = _ou(rng, T)
    return _drive_to_counts(v, rng, gain), v.astype(np.float32), np.ones(T, bool)


def _trial_session(seed, n_trials=14, L=60, rest=24):
    """Stereotyped trials (rest for ``rest`` bins, then a shared velocity template; + OU noise): the
    trial-locked response of the whole trial reveals tuning, its first bins (rest) do not."""
    rng = np.random.default_rng(seed)
    t = np.arange(L - rest)
    tmpl = 1.2 * np.stack([np.sin(2 * np.pi * t / (L - rest)), np.sin(4 * np.pi * t / (L - rest) + 1)], 1)
    tmpl = np.vstack([np.zeros((rest, D)), tmpl])
    v = np.tile(tmpl, (n_trials, 1)) + 0.5 * _ou(rng, n_trials * L)
    starts = np.arange(0, n_trials * L, L)
    return (_drive_to_counts(v, rng), v.astype(np.float32), np.ones(n_trials * L, bool),
            np.stack([starts, starts + L], 1))


@pytest.fixture(scope="module")
def data():
    s = [_session(k, gain=g) for k, g in ((1, 1.0), (2, 1.2), (3, 0.9), (4, 1.1))]
    train, val, test = s[:2], s[2:3], s[3]
    wf_r2 = r2_variance_weighted(test[1], np.asarray(predict_wiener(fit_wiener(train, n_lags=5), test[0])), test[2])
    assert wf_r2 > 0.6, wf_r2  # the known value the learned decoders are compared with
    return dict(train=train, val=val, test=test, wf_r2=wf_r2)


def _r2(sess, pred):
    return r2_variance_weighted(sess[1], pred, sess[2])


def _check_causal(predict, counts, k=500, **kw):
    """predict(counts, stats=...) at bins <= k must not see a change of the bins after k."""
    stats = zscore_stats(counts.astype(np.float64))
    a = predict(counts, stats=stats, **kw)
    c2 = counts.copy()
    c2[k + 1:] = np.random.default_rng(0).poisson(4.0, c2[k + 1:].shape)
    b = predict(c2, stats=stats, **kw)
    np.testing.assert_allclose(a[:k + 1], b[:k + 1], atol=1e-5)
    assert np.abs(a[k + 1:] - b[k + 1:]).max() > 1e-3  # the future did change the later predictions


# --------------------------------------------------------------------------------------------------------------


def test_registry_names_groups_and_did_you_mean():
    assert resolve_baselines("all") == list(BASELINES) and len(BASELINES) == 8
    assert resolve_baselines("default,ndt2, wiener") == ["wiener", "lstm", "poyo", "ndt2"]
    assert resolve_baselines("none") == []
    for n in ("cyclegan", "nomad", "spint"):
        assert BASELINES[n].transductive and "transductive" in BASELINES[n].label
    assert "own predictions" in BASELINES["ndt3"].label
    assert "-style" in BASELINES["ndt2"].label and "inspired" in BASELINES["nomad"].label
    with pytest.raises(ValueError, match="Did you mean 'spint'"):
        resolve_baselines("wiener,spnit")


@pytest.fixture(scope="module")
def ndt2_trained(data, tmp_path_factory):
    log = tmp_path_factory.mktemp("ndt2") / "log.csv"
    cfg = ndt2.ndt2_config("tiny", dim=32, layers=1, window_bins=10)
    return ndt2.train_ndt2(data["train"], data["val"], cfg, dataclasses.replace(BUDGET, log_path=str(log))), log


def test_ndt2_learns_linear_tuning(data, ndt2_trained):
    (dec, hist), log = ndt2_trained
    assert len(hist.column("val_mse")) == 4 and log.exists()  # one evaluation per epoch, the fit() CSV log
    assert min(hist.column("val_mse")) < 0.6  # scaled units: the mean predictor gives ~1
    r2 = _r2(data["test"], ndt2.predict_ndt2(dec, data["test"][0]))
    assert r2 > 0.4 and r2 > data["wf_r2"] - 0.35, (r2, data["wf_r2"])


def test_ndt2_is_causal(data, ndt2_trained):
    dec = ndt2_trained[0][0]
    _check_causal(lambda c, stats: ndt2.predict_ndt2(dec, c, stats=stats), data["test"][0])


@pytest.fixture(scope="module")
def ndt3_trained(data):
    cfg = ndt3.ndt3_config("tiny", dim=32, layers=1, window_bins=8, val_segment=16, val_segments=16)
    return ndt3.train_ndt3(data["train"], data["val"], cfg, BUDGET)


def test_ndt3_learns_linear_tuning_with_own_predictions(data, ndt3_trained):
    dec, hist = ndt3_trained
    assert min(hist.column("val_mse")) < 0.6
    r2 = _r2(data["test"], ndt3.predict_ndt3(dec, data["test"][0]))
    assert r2 > 0.4 and r2 > data["wf_r2"] - 0.35, (r2, data["wf_r2"])


def test_ndt3_is_causal_and_feeds_back_its_predictions(data, ndt3_trained):
    dec = ndt3_trained[0]
    c = data["test"][0]
    _check_causal(lambda x, stats: ndt3.predict_ndt3(dec, x, stats=stats), c)
    # previous-behaviour inputs are its own predictions: restarting the stream at bin 300 (zero previous
    # behaviour there) leaves the bins before unchanged and changes the next ones
    stats = zscore_stats(c.astype(np.float64))
    whole = ndt3.predict_ndt3(dec, c, stats=stats)
    split = ndt3.predict_ndt3(dec, c, segments=[(0, 300), (300, 800)], stats=stats)
    np.testing.assert_allclose(whole[:300], split[:300], atol=1e-5)
    assert np.abs(whole[300:304] - split[300:304]).max() > 1e-4
    only = ndt3.predict_ndt3(dec, c, segments=[(100, 200)], stats=stats)
    assert np.isnan(only[:100]).all() and np.isnan(only[200:]).all() and np.isfinite(only[100:200]).all()


@pytest.fixture(scope="module")
def trial_data():
    s = [_trial_session(k) for k in (11, 12, 13, 14)]
    wf = fit_wiener([x[:3] for x in s[:2]], n_lags=5)
    wf_r2 = _r2(s[3], np.asarray(predict_wiener(wf, s[3][0])))
    assert wf_r2 > 0.7, wf_r2
    cfg = spint.spint_config("tiny", dim=32, window_bins=10, calib_bins=30, n_calib=8)
    dec, hist = spint.train_spint([x[:3] for x in s[:2]], [s[2][:3]], cfg, BUDGET,
                                  train_anchors=[s[0][3], s[1][3]], val_anchors=[s[2][3]])
    return dict(sessions=s, wf_r2=wf_r2, dec=dec, hist=hist)


def test_spint_learns_linear_tuning_from_calibration(trial_data):
    test, dec = trial_data["sessions"][3], trial_data["dec"]
    r2 = _r2(test, spint.predict_spint(dec, test[0], anchors=test[3]))
    assert r2 > 0.4 and r2 > trial_data["wf_r2"] - 0.35, (r2, trial_data["wf_r2"])


def test_spint_is_permutation_invariant_and_causal(trial_data):
    test, dec = trial_data["sessions"][3], trial_data["dec"]
    c = test[0]
    a = spint.predict_spint(dec, c, anchors=test[3])
    perm = np.random.default_rng(5).permutation(N)  # reorder the units (data and calibration alike)
    np.testing.assert_allclose(spint.predict_spint(dec, c[:, perm], anchors=test[3]), a, atol=1e-4)
    _check_causal(lambda x, stats: spint.predict_spint(dec, x, calib_counts=c, anchors=test[3], stats=stats), c)


@pytest.fixture(scope="module")
def nomad_trained(data):
    cfg = nomad.nomad_config("tiny", hidden=32, window_bins=10, bank_size=256, mmd_samples=64)
    dec, _ = nomad.train_nomad(data["train"], data["val"], cfg, BUDGET)
    aligned, hist = nomad.align_nomad(dec, data["test"][0], dataclasses.replace(BUDGET, max_epochs=2))
    return dec, aligned, hist


def test_nomad_learns_and_aligns_with_frozen_dynamics(data, nomad_trained):
    dec, aligned, hist = nomad_trained
    test = data["test"]
    r2 = _r2(test, nomad.predict_nomad(aligned, test[0]))
    assert r2 > 0.4 and r2 > data["wf_r2"] - 0.35, (r2, data["wf_r2"])
    assert len(hist.column("val_mmd")) == 2
    g0, g1 = dec.model.gru.inp.kernel[...], aligned.model.gru.inp.kernel[...]
    np.testing.assert_array_equal(np.asarray(g0), np.asarray(g1))  # dynamics frozen
    np.testing.assert_array_equal(np.asarray(dec.model.readout.kernel[...]), np.asarray(aligned.model.readout.kernel[...]))
    assert np.abs(np.asarray(aligned.model.align.fc2.kernel[...])).max() > 0  # the alignment moved off identity
    assert np.abs(np.asarray(dec.model.align.fc2.kernel[...])).max() == 0  # identity on the source sessions


def test_nomad_is_causal(data, nomad_trained):
    aligned = nomad_trained[1]
    _check_causal(lambda c, stats: nomad.predict_nomad(aligned, c, stats=stats), data["test"][0])


@pytest.fixture(scope="module")
def cyclegan_trained(data):
    dec = cyclegan.fit_cyclegan_wf(data["train"], cyclegan.cyclegan_config("tiny", hidden=32))
    aligned, hist = cyclegan.align_cyclegan(dec, data["test"][0], dataclasses.replace(BUDGET, max_epochs=2))
    return dec, aligned, hist


def test_cyclegan_wf_starts_at_the_wiener_filter_and_learns(data, cyclegan_trained):
    dec, aligned, hist = cyclegan_trained
    test = data["test"]
    # before alignment (and at the generator's identity initialisation) it is the frozen Wiener filter
    wf_pred = np.asarray(predict_wiener(dec.wf, test[0]))
    np.testing.assert_allclose(cyclegan.predict_cyclegan_wf(dec, test[0]), wf_pred, atol=1e-4)
    g0 = cyclegan.CycleGAN(dec.cfg, N, nnx.Rngs(0)).G
    np.testing.assert_allclose(cyclegan.predict_cyclegan_wf(dataclasses.replace(dec, G=g0), test[0]), wf_pred,
                               atol=1e-4)
    pred = cyclegan.predict_cyclegan_wf(aligned, test[0])
    assert np.abs(pred - wf_pred).max() > 1e-3  # the trained generator changed the input
    r2 = _r2(test, pred)
    assert r2 > 0.4 and r2 > data["wf_r2"] - 0.35, (r2, data["wf_r2"])
    assert len(hist.column("val_g_loss")) == 2 and aligned.wf is dec.wf


def test_cyclegan_wf_is_causal(data, cyclegan_trained):
    aligned = cyclegan_trained[1]
    _check_causal(lambda c, stats: cyclegan.predict_cyclegan_wf(aligned, c, stats=stats), data["test"][0])


def test_bad_inputs_say_expected_and_got(data):
    with pytest.raises(ValueError, match=r"expected counts \[T, N\]"):
        ndt2.train_ndt2([(np.zeros((10, 3)), np.zeros((9, 2)))], data["val"], "tiny", BUDGET)
    with pytest.raises(ValueError, match="unknown NDT3-style preset 'tinny'.*Did you mean 'tiny'"):
        ndt3.ndt3_config("tinny")
    with pytest.raises(ValueError, match="segment"):
        ndt3.predict_ndt3(ndt3.NDT3Decoder(None, np.zeros(2), np.float32(1), ndt3.ndt3_config("tiny")),
                          np.zeros((20, N)), segments=[(5, 30)])
    with pytest.raises(ValueError, match="steps_per_epoch"):
        TrainBudget(steps_per_epoch=0)


def test_cli_which_and_quickstart_baselines_get_did_you_mean(tmp_path):
    from typer.testing import CliRunner

    from brainvla_jax.cli import app

    r = CliRunner().invoke(app, ["baselines", "--store", str(tmp_path / "x.h5"), "--which", "wiener,ndt33"])
    assert r.exit_code != 0 and "Did you mean 'ndt3'" in r.output, r.output
    r = CliRunner().invoke(app, ["quickstart", "--out", str(tmp_path / "q"), "--baselines", "al"])
    assert r.exit_code != 0 and "Did you mean 'all'" in r.output, r.output
    assert not (tmp_path / "q").exists()  # refused before anything ran


def test_spint_calibration_trials_are_time_normalised():
    z = np.arange(40, dtype=np.float32)[:, None] * np.ones((1, 3), np.float32)  # a ramp on 3 units
    w = spint.calibration_windows(z, np.array([[0, 8], [10, 30]]), 4)  # two trials -> 4 points each
    np.testing.assert_allclose(w[0, :, 0], [0.5, 2.5, 4.5, 6.5])  # means of the 4 equal parts of 0..7
    np.testing.assert_allclose(w[1, :, 1], [12, 17, 22, 27])
    np.testing.assert_allclose(spint.calibration_windows(z, np.array([5]), 4)[0, :, 2], [5, 6, 7, 8])  # start bins
    with pytest.raises(ValueError, match=r"\[C, 2\]"):
        spint.calibration_windows(z, np.zeros((2, 3), int), 4)


def test_binned_budget_lets_early_stopping_fire(monkeypatch, data):
    """Issue 13's protocol: at most 30 epochs, early stopping after 6 non-improving evaluations. The tiny
    presets once gave the binned rows 3 evaluations (patience 6 could never fire); train_and_decode must hand
    ``binned_baseline_epochs`` (not the LSTM's ``baseline_epochs``) to the trainers."""
    from brainvla_jax import baselines
    from brainvla_jax.config import get_pipeline

    for name in ("tiny-d1", "tiny-d2", "paper-d1", "paper-d2"):
        c = get_pipeline(name)
        epochs = c.baseline_epochs if c.binned_baseline_epochs is None else c.binned_baseline_epochs
        assert c.baseline_patience < epochs <= 30, (name, epochs, c.baseline_patience)
    seen = {}

    def fake_train(tr, va, size, budget, stats=None):
        seen["budget"] = budget
        raise StopIteration

    monkeypatch.setattr(ndt2, "train_ndt2", fake_train)
    cfg = dataclasses.replace(get_pipeline("debug"), binned_baseline_epochs=7, baseline_epochs=1)
    sess = lambda s: dict(counts=s[0], velocity=s[1], mask=s[2])  # noqa: E731
    with pytest.raises(StopIteration):
        baselines.train_and_decode("ndt2", cfg, [sess(s) for s in data["train"]], [sess(s) for s in data["val"]],
                                   {"t": {"counts": data["test"][0]}})
    b = seen["budget"]
    assert (b.max_epochs, b.patience, b.steps_per_epoch) == (7, cfg.baseline_patience, 20)
