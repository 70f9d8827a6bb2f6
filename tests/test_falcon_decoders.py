"""Our decoders behind FALCON's ``BCIDecoder``, driven by falcon-challenge 1.0.2's own ``FalconEvaluator``.

Properties: streaming decoding equals the batch decoders (and BrainVLA's streamed decoder equals our batched
causal rollout on an episode); FALCON's metric code and ours give the same R² on the same predictions; bundles
round-trip; normalisation statistics are the training sessions'.
"""

import re
import types
import warnings
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("falcon_challenge", reason="tests need falcon-challenge==1.0.2 (scripts/setup.sh --test)")

from brainvla_jax import bundles, streaming  # noqa: E402
from brainvla_jax.config import get_pipeline  # noqa: E402
from brainvla_jax.data import falcon as ffalcon  # noqa: E402
from brainvla_jax.data import splits  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def _sessions(n=2, T=260, N=10, D=2, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        c = rng.poisson(0.6 + 0.2 * i, (T, N)).astype(np.int32)
        v = (c[:, :D] - c[:, D:2 * D]).astype(np.float64) + 0.1 * rng.normal(size=(T, D))
        out.append(dict(counts=c, velocity=v, mask=rng.random(T) > 0.1))
    return out


def test_spread_spikes_rebin_to_the_counts_strictly_inside_their_bins():
    rng = np.random.default_rng(1)
    counts = rng.poisson(1.5, (40, 6))
    be = 3.0 + (np.arange(40) + 1) * 0.02
    t, u = streaming.spread_spikes(counts, be)
    assert t.size == counts.sum() and np.all(np.diff(t) >= 0)
    np.testing.assert_array_equal(ffalcon.bin_spikes(t, u, 6, be), counts)
    k = np.searchsorted(be, t, side="right")  # bin of each spike
    lo, hi = be[k] - 0.02, be[k]
    assert np.all(t > lo + 1e-9) and np.all(t < hi - 1e-9)  # never on an edge: windows hold whole bins


def test_wiener_stream_equals_batch_prediction_with_training_statistics():
    from brainvla_jax.baselines import wiener

    tr = _sessions()
    model = wiener.fit_wiener([(s["counts"], s["velocity"], s["mask"]) for s in tr], n_lags=4, smooth_sigma=1.5,
                              zscore="train")
    test = _sessions(1, seed=5)[0]["counts"]
    ws = streaming.WienerStream(model)
    ref = np.asarray(wiener.predict_wiener(model, test, stats=(model.train_mean, model.train_std)))
    np.testing.assert_allclose(ws.decode(test), ref, atol=1e-5)
    # the stream's statistics are the training sessions', not the decoded session's own
    own = np.asarray(wiener.predict_wiener(model, test, stats=wiener.zscore_stats(wiener.smooth_causal(
        np.asarray(test, np.float64), 1.5))))
    assert np.abs(ws.decode(test) - own).max() > 1e-3


def test_lstm_stream_equals_windowed_batch_prediction():
    from brainvla_jax.baselines import lstm

    tr = _sessions()
    cfg = lstm.LSTMConfig(hidden=8, layers=1, max_epochs=1, steps_per_epoch=2, batch_size=16)
    st, _ = lstm.train_lstm([(s["counts"], s["velocity"], s["mask"]) for s in tr],
                            [(s["counts"], s["velocity"], s["mask"]) for s in tr], cfg, progress=False)
    from brainvla_jax.baselines.wiener import zscore_stats

    mu, sd = zscore_stats(np.concatenate([s["counts"] for s in tr]).astype(np.float64))
    test = _sessions(1, T=120, seed=7)[0]["counts"]
    ls = streaming.LSTMStream(st, mu, sd)
    np.testing.assert_allclose(ls.decode(test), lstm.predict_lstm(st, test, stats=(mu, sd)), atol=1e-5)


def test_poyo_stream_equals_batched_windows_of_the_rebuilt_spikes():
    from flax import nnx

    from brainvla_jax.baselines import poyo
    from brainvla_jax.data import windows

    N = 10
    pcfg = poyo.poyo_config("debug", out_dim=2)
    model = poyo.POYOReadout(pcfg, nnx.Rngs(3))
    scale = np.array([2.0, 0.5])
    ps = streaming.POYOStream(model, scale, N)
    c = _sessions(1, T=70, N=N, seed=2)[0]["counts"]
    be = 10.0 + (np.arange(len(c)) + 1) * 0.02
    t, u = streaming.spread_spikes(c, be)
    tb = windows.tokenize_windows(t, u, N, be, min_len=512, buckets=(512,))
    ref = np.asarray(model(tb.unit, tb.time, tb.type, tb.mask))[:, -1] * scale
    np.testing.assert_allclose(ps.decode(c), ref, atol=2e-4)


# ----------------------------------------------------------------------------------------------- metrics


def _fake_predictions(keys, rng, D=2):
    preds, tgts, masks = {}, {}, {}
    for i, k in enumerate(keys):
        T = 50 + 13 * i
        y = rng.normal(size=(T, D))
        preds[k] = y + rng.normal(scale=0.3 + 0.2 * i, size=(T, D))
        tgts[k] = y
        m = rng.random(T) > 0.2
        masks[k] = m
    return preds, tgts, masks


def test_streaming_poyo_trains_at_the_configs_poyo_batch(monkeypatch):
    """fit_stream("poyo") draws its minibatches at ``cfg.poyo_batch_size`` — the field the pipeline's POYO reads —
    not at a rule of its own (it used to apply the old preset-name rule: 32 for paper presets, else
    min(32, stage_c_batch), which gave the tiny presets 32 once their stage C moved to batch 32)."""
    import dataclasses

    seen = []
    real = streaming._poyo_batches
    monkeypatch.setattr(streaming, "_poyo_batches", lambda s, n, sc, bs, *a: seen.append(bs) or real(s, n, sc, bs, *a))
    cfg = dataclasses.replace(get_pipeline("debug"), stage_c_batch=32, poyo_batch=3, poyo_steps=1, poyo_eval_every=1)
    assert cfg.poyo_batch_size == 3 and get_pipeline("tiny-d1").poyo_batch_size == 8
    tr = _sessions()
    stream = streaming.fit_stream("poyo", tr, tr[:1], cfg)
    assert seen == [3, 3] and stream.decode(tr[0]["counts"][:40]).shape == (40, 2)


def test_falcon_and_our_r2_agree_on_the_same_predictions():
    from vla_bridge import falcon

    rng = np.random.default_rng(0)
    keys = ["S0_set_1", "S0_set_2", "S1_set_1"]
    preds, tgts, masks = _fake_predictions(keys, rng)
    f = falcon.falcon_metrics(preds, tgts, masks, "h1")
    o = falcon.our_metrics(preds, tgts, masks, {"S0_set_1": "19250101T111740", "S0_set_2": "19250101T112404",
                                                "S1_set_1": "19250108T110520"})
    assert f["order_consistent"]
    np.testing.assert_allclose(list(f["per_day"].values()), list(o["per_day"].values()), atol=1e-10)
    np.testing.assert_allclose([f["R2 Mean"], f["R2 Std."]], [o["R2 Mean"], o["R2 Std."]], atol=1e-10)
    assert len(f["per_day"]) == 2  # sets of one day are pooled (FALCON's reduce_key), as falcon_r2's days


def test_falcon_pooled_r2_flags_its_text_sorted_day_bounds():
    """falcon-challenge 1.0.2 bounds days by text-sorted keys ('S12' < 'S6') but concatenates in date order."""
    from vla_bridge import falcon

    rng = np.random.default_rng(1)
    preds, tgts, masks = _fake_predictions(["S6_set_1", "S12_set_2"], rng)
    f = falcon.falcon_metrics(preds, tgts, masks, "h1")
    o = falcon.our_metrics(preds, tgts, masks, {"S6_set_1": "19250126T113454", "S12_set_2": "19250209T112327"})
    assert not f["order_consistent"]
    np.testing.assert_allclose(f["per_day"]["S6"], o["per_day"]["19250126"], atol=1e-10)
    np.testing.assert_allclose(f["per_day"]["S12"], o["per_day"]["19250209"], atol=1e-10)


# ----------------------------------------------------------------------------------------------- evaluator


@pytest.fixture(scope="module")
def h1_data(debug_stores):
    return debug_stores["data"]


@pytest.mark.parametrize("kind", ["wiener", "lstm", "poyo"])
def test_falcon_evaluator_scores_our_baselines(h1_data, kind, tmp_path):
    from falcon_challenge.config import FalconTask
    from falcon_challenge.dataloaders import load_nwb

    from vla_bridge import falcon

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sp = splits.discover(h1_data, "h1")
    stream = streaming.fit_stream(kind, falcon.session_dicts(sp.train), falcon.session_dicts(sp.val),
                                  get_pipeline("debug"))
    dec = falcon.DECODERS[kind](stream, "h1", batch_size=2)
    files = falcon.eval_files(h1_data, "h1", "held_in")  # FALCON's own minival discovery
    assert sorted(p.name for p in files) == sorted(p.name for p in sp.minival) and len(files) == 2
    res = falcon.evaluate(dec, files, "h1")
    f, o = res["falcon"], res["ours"]
    # FALCON's sklearn R² runs in the predictions' float32, ours in float64: equal to float32 rounding
    np.testing.assert_allclose(list(f["per_day"].values()), list(o["per_day"].values()), atol=1e-5)
    np.testing.assert_allclose(f["R2 Mean"], o["R2 Mean"], atol=1e-5)
    assert np.isfinite(f["R2 Mean"]) and res["normalized_latency"] > 0
    # what FALCON collected is our decoder streamed over its own loader's counts (batching padded two files)
    preds, _, masks, _ = falcon.falcon_predict(dec, files, "h1")
    counts = load_nwb(files[0], FalconTask.h1)[0]
    k = falcon.FalconConfig(task=FalconTask.h1).hash_dataset(files[0].stem)
    np.testing.assert_allclose(preds[k][: len(counts)], stream.decode(counts), atol=1e-5)
    # the bundle decodes the same, with no store or preset
    again = falcon.load_decoder(dec.save(tmp_path / kind), batch_size=1)
    assert type(again) is type(dec) and again.dataset == "h1"
    np.testing.assert_allclose(again.stream.decode(counts), stream.decode(counts), atol=1e-6)
    meta = bundles.read_meta(tmp_path / kind)
    assert meta["kind"] == kind and "training" in meta["normalisation"]


def test_streaming_modules_never_import_torch():
    import subprocess
    import sys

    code = ("import sys; import brainvla_jax.streaming, brainvla_jax.falcon_cli, brainvla_jax.cli; "
            "print('torch' in sys.modules, 'falcon_challenge' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                         env={"JAX_PLATFORMS": "cpu", "PATH": "/usr/bin:/bin", "PYTHONPATH": str(ROOT)})
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().endswith("False False")


def test_bundles_refuse_the_wrong_kind(tmp_path):
    from brainvla_jax.baselines import wiener
    from vla_bridge import falcon

    tr = _sessions()
    ws = streaming.WienerStream(wiener.fit_wiener([(s["counts"], s["velocity"], s["mask"]) for s in tr]))
    falcon.WienerDecoder(ws, "m2").save(tmp_path / "w")
    with pytest.raises(ValueError, match="not 'lstm'"):
        falcon.LSTMDecoder.from_pretrained(tmp_path / "w")
    with pytest.raises(ValueError, match="not a decoder bundle"):
        falcon.load_decoder(tmp_path)


def test_falcon_eval_cli_prints_falcon_and_our_metrics(h1_data, tmp_path):
    from typer.testing import CliRunner

    from brainvla_jax.cli import app

    r = CliRunner().invoke(app, ["falcon-eval", "--decoder", "wiener", "--data", str(h1_data), "--split",
                                 "held_out", "--save", str(tmp_path / "wb"), "--json", str(tmp_path / "r.json")])
    assert r.exit_code == 0, r.output
    m = re.search(r"FALCON evaluator\s+R2 Mean (\S+).*\n\s+ours \(per day\)\s+R2 Mean (\S+)", r.output)
    assert m and float(m.group(1)) == pytest.approx(float(m.group(2)), abs=1e-4)
    r2 = CliRunner().invoke(app, ["falcon-eval", "--decoder", "wiener", "--data", str(h1_data), "--split",
                                  "held_out", "--bundle", str(tmp_path / "wb")])
    assert r2.exit_code == 0, r2.output
    assert re.search(r"FALCON evaluator\s+R2 Mean (\S+)", r2.output).group(1) == m.group(1)


# ----------------------------------------------------------------------------------------------- BrainVLA


@pytest.fixture(scope="module")
def brainvla_m2(debug_stores, debug_policy_m2, tmp_path_factory):
    from vla_bridge.falcon_brainvla import BrainVLADecoder

    dec = BrainVLADecoder.from_runs(debug_stores["m2"], debug_policy_m2)
    d = dec.save(tmp_path_factory.mktemp("brainvla") / "bundle")
    return dec, d


def test_brainvla_streaming_equals_the_batched_causal_rollout(debug_stores, brainvla_m2):
    from brainvla_jax import rollout
    from brainvla_jax.data.episodes import EpisodeStore
    from vla_bridge.falcon_brainvla import BrainVLADecoder

    dec, bundle = brainvla_m2
    with EpisodeStore(debug_stores["m2"]) as store:
        ep = store.episode(int(store.episode_ids("test")[0]))
        sp = store.session_spikes(ep["session"])
        counts = ffalcon.bin_spikes(sp.spike_times, sp.spike_units, store.n_units, sp.bin_end)
    a, b = int(ep["start_bin"]), int(ep["stop_bin"])
    assert b - a > 8  # more than one query
    # the batched rollout on the same recording as streamed: spikes rebuilt from counts, nothing before `a`
    cz = counts.copy()
    cz[:a] = 0
    t, u = streaming.spread_spikes(cz, sp.bin_end)
    spikes = {ep["session"]: types.SimpleNamespace(spike_times=t, spike_units=u, bin_end=sp.bin_end)}
    batch, max_spikes = rollout.pack_episodes([ep], spikes, dec.env.make_init)
    run = rollout.make_policy_rollout(rollout.RolloutSpec(env=dec.env, n_units=dec.n_units, max_spikes=max_spikes),
                                      dec._encode_fn())
    ref = np.asarray(run(dec.policy, (dec.enc_params, dec.enc_rest), dec.env.params,
                         rollout.shard_batch(batch, None))["action"])[0, : b - a]
    loaded = BrainVLADecoder.from_pretrained(bundle)  # the bundle: no store, no preset name
    loaded.reset([""], init=loaded.env.make_init(ep))
    got = np.stack([loaded.predict(counts[k][None])[0] for k in range(a, b)])
    assert np.abs(ref).max() > 1e-4
    np.testing.assert_allclose(got, ref, atol=2e-5)


def test_falcon_evaluator_scores_brainvla(debug_stores, brainvla_m2):
    from vla_bridge import falcon

    dec, bundle = brainvla_m2
    files = falcon.eval_files(debug_stores["data"], "m2", "held_in")[:1]
    res = falcon.evaluate(falcon.load_decoder(bundle), files, "m2")
    f, o = res["falcon"], res["ours"]
    assert np.isfinite(f["R2 Mean"])
    np.testing.assert_allclose(list(f["per_day"].values()), list(o["per_day"].values()), atol=1e-5)


def test_readme_decoder_example_runs(brainvla_m2):
    """The README's five-line example, run on a bundle of the embedded default (debug) pipeline."""
    dec, bundle = brainvla_m2
    text = (ROOT / "README.md").read_text()
    m = re.search(r"<!-- decoder-example -->\s*```python\n(.*?)```", text, re.S)
    assert m, "README lost its decoder example (marked <!-- decoder-example -->)"
    code = m.group(1)
    assert len([ln for ln in code.splitlines() if ln.strip()]) <= 5
    path = re.search(r'from_pretrained\("([^"]+)"\)', code).group(1)
    ns: dict = {}
    exec(compile(code.replace(path, str(bundle)), "README.md", "exec"), ns)
    assert ns["a"].shape == (1, 2) and np.all(np.isfinite(ns["a"]))


def test_missing_falcon_package_fails_with_the_fix(tmp_path):
    """Without falcon-challenge (a setup that skipped it): importing the decoders names the pinned package, and
    `brainvla falcon-eval` prints that as its one-line error (exit 2) instead of a ModuleNotFoundError traceback."""
    import subprocess
    import sys

    code = f"""
import sys
sys.modules["falcon_challenge"] = None  # as if not installed
try:
    import vla_bridge.falcon_brainvla
except ModuleNotFoundError as e:
    assert e.name == "falcon_challenge" and "pip install 'falcon-challenge==1.0.2'" in str(e), str(e)
    print("import: clear")
from brainvla_jax.cli import main
sys.argv = ["brainvla", "falcon-eval", "--decoder", "wiener", "--data", {str(tmp_path)!r}]
main()
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=ROOT,
                       env={**__import__("os").environ, "PYTHONPATH": str(ROOT)})
    assert "import: clear" in r.stdout, r.stdout + r.stderr[-3000:]
    assert r.returncode == 2, r.stderr[-3000:]
    assert "Error: the FALCON decoders and `brainvla falcon-eval` need the official FALCON package" in r.stderr
    assert "pip install 'falcon-challenge==1.0.2'" in r.stderr and "Traceback" not in r.stderr
