"""The spiking-population simulator: determinism, rates, drift, ground truth, behaviour the success criteria need."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

from brainvla_jax.data import splits
from brainvla_jax.data import synth_behaviour
from brainvla_jax.data import synthetic as syn
from brainvla_jax.data.falcon import BIN, TASKS, load_recording


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    root = tmp_path_factory.mktemp("debug")
    out = syn.write_synthetic(root, preset="debug", progress=False)
    return root, out


@pytest.fixture(scope="module")
def recs(tree):
    root, out = tree
    return {d: [load_recording(p) for p in out[d] if "calib" in p.name] for d in ("h1", "m2")}


def test_layout_matches_dandi(tree):
    root, out = tree
    cfg = syn.PRESETS["debug"]
    for d in ("h1", "m2"):
        want = [root / splits.DANDISET[d] / splits.dandi_filename(d, split, s) for split, s in cfg.sessions(d)]
        want += [root / splits.DANDISET[d] / splits.dandi_filename(d, "held-in-minival", s)
                 for split, s in cfg.sessions(d) if split == "held-in-calib"]
        assert out[d] == want and all(p.is_file() for p in want)
    manifest = json.loads((root / "brainvla_synthetic.json").read_text())
    assert manifest["preset"]["name"] == "debug" and manifest["seed"] == 0


def test_determinism_and_seed(tree, recs):
    cfg = syn.PRESETS["debug"]
    a = syn.simulate_session("m2", "2020-10-27-Run1", "held-in-calib", cfg, seed=0)
    b = syn.simulate_session("m2", "2020-10-27-Run1", "held-in-calib", cfg, seed=0)
    for x, y in zip(a.spike_times, b.spike_times):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(a.position, b.position)
    np.testing.assert_array_equal(a.rates, b.rates)
    # the written file holds exactly this simulation
    r = recs["m2"][0]
    assert r.session_id == "2020-10-27-Run1"
    np.testing.assert_array_equal(r.position, a.position)
    np.testing.assert_array_equal(r.velocity, a.velocity)
    np.testing.assert_array_equal(np.sort(r.spike_times), np.sort(np.concatenate(a.spike_times)))
    c = syn.simulate_session("m2", "2020-10-27-Run1", "held-in-calib", cfg, seed=1)
    assert not np.array_equal(c.position[:50], a.position[:50])
    # a session's population does not depend on the preset
    t = syn.simulate_session("m2", "2020-10-27-Run1", "held-in-calib", syn.PRESETS["tiny"], seed=0)
    np.testing.assert_array_equal(t.params["W"], a.params["W"])
    np.testing.assert_array_equal(t.params["baseline"], a.params["baseline"])


def test_groundtruth_files(tree, recs):
    root, out = tree
    for d in ("h1", "m2"):
        for p, r in zip([p for p in out[d] if "calib" in p.name], recs[d]):
            npz, js = syn.groundtruth_paths(p)
            assert npz.is_file() and js.is_file()
            gt = np.load(npz)
            n = r.n_units
            assert gt["W"].shape[0] == n and gt["baseline"].shape == (n,) and gt["rates_hz"].shape == (r.n_bins, n)
            info = json.loads(js.read_text())
            assert info["session_id"] == r.session_id and len(info["trials"]) == len(r.trial_start)
            # silent neurons record nothing on their channels
            silent_channels = np.flatnonzero(gt["silent"][gt["channel_unit"]])
            assert r.counts[:, silent_channels].sum() == 0
            assert info["n_silent"] == int(gt["silent"].sum())


def test_rates_realistic_and_refractory(tree, recs):
    root, out = tree
    for d in ("h1", "m2"):
        for p, r in zip([p for p in out[d] if "calib" in p.name], recs[d]):
            gt = np.load(syn.groundtruth_paths(p)[0])
            active = ~gt["silent"][gt["channel_unit"]]
            assert r.n_units == (176 if d == "h1" else 96)
            rate = r.counts[:, active].sum(0) / (r.n_bins * BIN)
            assert rate.min() >= 1.0 and rate.max() <= 50.0, (rate.min(), rate.max())
            assert gt["rates_hz"].max() <= 80.0
            # empirical counts follow the ground-truth rates (Poisson-like; refractoriness removes a few %)
            expect = gt["rates_hz"][:, active].sum(0) * BIN
            got = r.counts[:, active].sum(0)
            assert np.all(np.abs(got - expect) <= 5 * np.sqrt(expect) + 0.1 * expect)
            assert 0.9 < got.sum() / expect.sum() <= 1.01
            # 1 ms resolution and refractoriness within each unit
            for u in range(0, r.n_units, 7):
                st = np.sort(r.spike_times[r.spike_units == u])
                np.testing.assert_allclose(st * 1000, np.round(st * 1000), atol=1e-6)
                if st.size > 1:
                    assert np.diff(st).min() >= 0.002 - 1e-9


def _features(counts):
    c = counts.astype(float)
    out = [np.ones((len(c), 1))]
    for a, b in ((0, 3), (3, 8)):
        w = np.zeros_like(c)
        for k in range(a, b):
            w[k:] += c[: len(c) - k]
        out.append(w)
    return np.concatenate(out, 1)


def _r2(y, yh):
    return 1 - ((y - yh) ** 2).sum() / ((y - y.mean(0)) ** 2).sum()


def test_drift_makes_held_out_harder(recs):
    """A causal ridge decoder fit on the train session transfers worse to the held-out one than to val."""
    for d in ("h1", "m2"):
        train, val, test = recs[d]
        assert (train.split, val.split, test.split) == ("held-in-calib", "held-in-calib", "held-out-calib")
        x, y = _features(train.counts), train.velocity
        w = np.linalg.solve(x.T @ x + 10 * len(x) * np.eye(x.shape[1]), x.T @ y)
        r2 = {r.session_id: _r2(r.velocity[r.eval_mask], (_features(r.counts) @ w)[r.eval_mask]) for r in (val, test)}
        assert r2[val.session_id] > 0.2, r2
        assert r2[val.session_id] > r2[test.session_id] + 0.05, r2


def test_cumsum_velocity_reproduces_position_within_trials(recs):
    for d in ("h1", "m2"):
        for r in recs[d]:
            for a, b in zip(r.trial_start, r.trial_stop):
                rec = r.position[a] + np.cumsum(r.velocity[a:b - 1].astype(np.float64), axis=0)
                np.testing.assert_allclose(rec, r.position[a + 1:b], atol=2e-5)
            assert np.all(r.velocity[-1] == 0)


def test_h1_segments_and_instruction_behaviour(recs):
    seen = {"orient": set(), "thumb": set(), "grasp": set()}
    for r in recs["h1"]:
        assert r.unmapped_tags.keys() == {"Intertrial", "Presentation"}
        for k in range(len(r.trial_start)):
            segs = [s for s in r.segments if s.trial == k]
            assert [s.tag for s in segs[:2]] == ["Intertrial", "Presentation"]
            assert [s.task for s in segs if s.task] == list(TASKS)
            assert segs[0].start == r.trial_start[k] and segs[-1].stop == r.trial_stop[k]
            assert not r.eval_mask[segs[0].start] and r.eval_mask[segs[2].start:r.trial_stop[k]].all()
            seg = {s.task: r.position[s.start:s.stop] for s in segs if s.task}
            item = seg["Reach"][-1, :3]
            target = seg["Carry"][-1, :3]
            assert np.linalg.norm(item - target) >= 0.39
            assert np.min(np.linalg.norm(syn.H1_BOARD - item, axis=1)) < 0.02  # ends at a board location
            for t in ("Orient", "Shape", "Grasp"):
                assert np.abs(seg[t][:, :3] - item).max() < 0.02, t
            for t in ("Orient2", "Release"):
                assert np.abs(seg[t][:, :3] - target).max() < 0.02, t
            for t in ("Orient", "Orient2"):
                droll = seg[t][-1, 3] - seg[t][0, 3]
                assert abs(droll) >= 0.3
                seen["orient"].add(np.sign(droll))
            dthumb = seg["Shape"][-1, 6] - seg["Shape"][0, 6]
            assert abs(dthumb) >= 0.2
            seen["thumb"].add(np.sign(dthumb))
            g0, g1 = seg["Grasp"][0, 4:6], seg["Grasp"][-1, 4:6]
            assert np.all(g0 <= 0.2)
            closed = g1 >= 0.8
            assert closed.any() and np.all(g1[~closed] <= 0.2)
            seen["grasp"].add(tuple(closed))
            assert np.all(seg["Carry"][:, 4:6][:, closed] >= 0.8)
            assert np.all(seg["Orient2"][:, 4:6][:, closed] >= 0.8)
            assert np.all(seg["Release"][-1, 4:6] <= 0.1)
            assert (r.position[:, 3].min() >= 0.55) and (r.position[:, 3].max() <= 2.85)
            assert np.all((r.position[:, 4:] >= 0) & (r.position[:, 4:] <= 1))
            assert np.abs(r.position[:, :3]).max() <= 1.0
    assert seen["orient"] == {-1.0, 1.0} and seen["thumb"] == {-1.0, 1.0}
    assert len(seen["grasp"]) >= 2


def test_m2_trials_alternate_and_end_at_target(recs):
    patterns = set()
    for r in recs["m2"]:
        assert r.trial_index[0] == -1 and not r.eval_mask[0]
        centre = np.all(np.isclose(r.tgt_loc, 0.5), axis=1)
        assert centre[0::2].all() and not centre[1::2].any()  # init/return, outward, ...
        for k, (a, b) in enumerate(zip(r.trial_start, r.trial_stop)):
            g = r.tgt_loc[k]
            assert np.linalg.norm(r.position[b - 1] - g) < 0.05
            # D2 success criterion on ground truth: x̂ = clip(x0 + cumsum v[0..N-2])
            x = np.clip(r.position[a].astype(np.float64), 0, 1)
            for t in range(a, b - 1):
                x = np.clip(x + r.velocity[t], 0, 1)
            assert np.linalg.norm(x - g) < 0.15
            off = np.round(g - 0.5, 3)
            if not centre[k]:
                mags = sorted({abs(o) for o in off if o != 0})
                assert len(mags) == 1 and mags[0] in synth_behaviour.M2_OFFSETS
                patterns.add("index" if off[1] == 0 else "mrs" if off[0] == 0 else
                             "both-same" if off[0] == off[1] else "both-opposite")
        assert np.all((r.position >= 0) & (r.position <= 1))
        assert r.eval_mask[r.trial_index >= 0].all()
    assert len(patterns) >= 3


def test_presets_and_config_errors():
    assert syn.get_config("debug").name == "debug"
    with pytest.raises(ValueError, match="Did you mean 'tiny'"):
        syn.get_config("tinny")
    full = syn.PRESETS["full"]
    assert len(full.sessions("h1")) == 27 and len(full.sessions("m2")) == 13
    tiny = syn.PRESETS["tiny"]
    assert (len(tiny.h1_train), len(tiny.h1_val), len(tiny.h1_test)) == (3, 1, 2)
    assert (len(tiny.m2_train), len(tiny.m2_val), len(tiny.m2_test)) == (3, 1, 2)
    small = syn.PRESETS["small"]  # every paper training session, tiny's validation and test sessions
    assert (small.h1_train, small.m2_train) == (splits.PAPER_TRAIN["h1"], splits.PAPER_TRAIN["m2"])
    assert (len(small.h1_train), len(small.m2_train)) == (10, 6)
    assert all(getattr(small, f"{d}_{k}") == getattr(tiny, f"{d}_{k}") for d in ("h1", "m2") for k in ("val", "test"))
    assert (small.h1_duration_s, small.m2_duration_s) == (tiny.h1_duration_s, tiny.m2_duration_s)
    with pytest.raises(ValueError, match=r"SynthConfig.h1_val: expected sessions of .*found '19250101T111740'"):
        syn.SynthConfig(name="x", h1_train=(), h1_val=("19250101T111740",), h1_test=(), m2_train=(), m2_val=(),
                        m2_test=(), h1_duration_s=20, m2_duration_s=20)
    with pytest.raises(ValueError, match="DriftConfig.rotation: expected a number >= 0"):
        syn.DriftConfig(rotation=-1)


def test_minival_is_first_two_trials(tree, recs):
    root, out = tree
    for d in ("h1", "m2"):
        mini = [p for p in out[d] if "minival" in p.name]
        assert len(mini) == 2
        full = {r.session_id: r for r in recs[d]}
        for p in mini:
            m = load_recording(p)
            c = full[m.session_id]
            assert m.split == "held-in-minival" and len(m.trial_start) == 2
            n = m.n_bins
            assert n == c.trial_stop[1]
            np.testing.assert_array_equal(m.counts, c.counts[:n])
            np.testing.assert_array_equal(m.position, c.position[:n])
            np.testing.assert_array_equal(m.velocity, c.velocity[:n])
            np.testing.assert_array_equal(m.trial_change, c.trial_change[:n])


def test_discover_on_written_tree(tree):
    root, _ = tree
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        s = splits.discover(root, "h1")
    assert s.session_ids("train") == ["19250101T111740"]
    assert s.session_ids("val") == ["19250108T111022"]
    assert s.session_ids("test") == ["19250209T112327"]


def test_a_sessions_recordings_do_not_depend_on_the_other_sessions_written(tmp_path):
    """The presets share validation and test sessions (small = tiny + more training sessions), so that their rows
    compare on the same held-out data: a session's file is the same whichever other sessions the tree holds."""
    import dataclasses

    few = syn.SynthConfig(name="few", h1_train=("19250101T111740",), h1_val=("19250108T111022",),
                          h1_test=("19250209T112327",), m2_train=("2020-10-19-Run1",), m2_val=("2020-10-27-Run2",),
                          m2_test=("2020-11-24-Run2",), h1_duration_s=12.0, m2_duration_s=6.0, minival=False)
    more = dataclasses.replace(few, name="more", h1_train=few.h1_train + ("19250113T120811", "19250115T110633"),
                               m2_train=few.m2_train + ("2020-10-20-Run1",))
    a = syn.write_synthetic(tmp_path / "few", preset=few, progress=False)
    b = syn.write_synthetic(tmp_path / "more", preset=more, progress=False)
    for d in ("h1", "m2"):
        assert len(b[d]) == len(a[d]) + (2 if d == "h1" else 1)
        same = {p.name: p for p in b[d]}
        for p in a[d]:
            x, y = load_recording(p), load_recording(same[p.name])
            assert x.session_id == y.session_id
            np.testing.assert_array_equal(x.spike_times, y.spike_times)
            np.testing.assert_array_equal(x.spike_units, y.spike_units)
            np.testing.assert_array_equal(x.velocity, y.velocity)
