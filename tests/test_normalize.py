"""bounds_q99 normalisation, statistics schema and dataset_statistics.json round trip."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from brainvla_jax.data.normalize import (
    compute_statistics, load_statistics, normalize_bounds_q99, save_statistics, unnormalize_bounds_q99,
)


def _data(n=2000, D=7, P=7, seed=0):
    rng = np.random.default_rng(seed)
    a = rng.standard_t(3, (n, D)) * rng.uniform(0.01, 2, D) + rng.normal(0, 1, D)
    p = rng.normal(0, 1, (n, P))
    return a, p


def test_formula_against_direct_numpy():
    a, p = _data()
    st = compute_statistics(a, p, num_trajectories=10)
    q01, q99 = np.quantile(a, 0.01, 0), np.quantile(a, 0.99, 0)
    want = np.clip(2 * (a - q01) / (q99 - q01 + 1e-8) - 1, -1, 1)
    np.testing.assert_allclose(normalize_bounds_q99(a, st["action"]), want, rtol=0, atol=1e-12)
    np.testing.assert_allclose(normalize_bounds_q99(a, q01, q99), want, atol=1e-12)
    # inverse exact inside the bounds, clipped outside
    inside = (a >= q01) & (a <= q99)
    back = unnormalize_bounds_q99(want, st["action"])
    np.testing.assert_allclose(back[inside], a[inside], atol=1e-9)
    np.testing.assert_allclose(back[~inside & (a > q99)], np.broadcast_to(q99, a.shape)[~inside & (a > q99)],
                               atol=1e-6)
    assert np.abs(want).max() <= 1 and (np.abs(want) == 1).mean() > 0.01  # ~2 % clipped


def test_mask_passes_through():
    a, p = _data(D=3)
    st = compute_statistics(a, p, 1)
    st["action"]["mask"] = [True, False, True]
    y = normalize_bounds_q99(a, st["action"])
    np.testing.assert_array_equal(y[:, 1], a[:, 1])
    np.testing.assert_array_equal(unnormalize_bounds_q99(y, st["action"])[:, 1], a[:, 1])


def test_jax_and_jit_match_numpy():
    a, p = _data()
    st = compute_statistics(a, p, 3)
    ref = normalize_bounds_q99(a.astype(np.float32), st["action"])
    f = jax.jit(lambda x: normalize_bounds_q99(x, st["action"]))
    out = f(jnp.asarray(a, jnp.float32))
    assert isinstance(out, jax.Array) and out.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(out), ref, atol=1e-5)
    g = jax.jit(lambda x, lo, hi: unnormalize_bounds_q99(x, lo, hi))
    back = g(out, jnp.asarray(st["action"]["q01"], jnp.float32), jnp.asarray(st["action"]["q99"], jnp.float32))
    np.testing.assert_allclose(np.asarray(back), unnormalize_bounds_q99(ref, st["action"]), rtol=1e-5, atol=1e-5)


def test_schema_of_compute_statistics():
    a, p = _data(D=2, P=3)
    st = compute_statistics(a, p, num_trajectories=4)
    assert set(st) == {"action", "proprio", "num_transitions", "num_trajectories"}
    for g, d in (("action", 2), ("proprio", 3)):
        assert set(st[g]) == {"mean", "std", "max", "min", "q01", "q99", "mask"}
        assert all(len(v) == d for v in st[g].values())
        assert st[g]["mask"] == [True] * d
    assert st["num_transitions"] == 2000 and st["num_trajectories"] == 4
    np.testing.assert_allclose(st["proprio"]["std"], p.std(0))
    np.testing.assert_allclose(st["action"]["max"], a.max(0))
    json.dumps(st)  # plain lists and ints
    bad = a.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        compute_statistics(bad, p, 1)
    with pytest.raises(ValueError, match="same rows"):
        compute_statistics(a, p[:5], 1)


def test_save_load_roundtrip_and_validation(tmp_path):
    a, p = _data()
    st = compute_statistics(a, p, 7)
    path = tmp_path / "sub" / "dataset_statistics.json"
    save_statistics(path, {"brainvla_h1": st})
    assert load_statistics(path, "brainvla_h1") == st
    assert load_statistics(path) == {"brainvla_h1": st}
    assert load_statistics(path, "brainvla_h1", action_dim=7, proprio_dim=7) == st
    with pytest.raises(ValueError, match="Did you mean 'brainvla_h1'"):
        load_statistics(path, "brainvla_h2")
    with pytest.raises(ValueError, match=r"length 2 \(the expected dimension\); found"):
        load_statistics(path, "brainvla_h1", action_dim=2)

    broken = json.loads(json.dumps(st))
    del broken["action"]["q99"]
    with pytest.raises(ValueError, match=r"missing fields \['q99'\]"):
        save_statistics(tmp_path / "x.json", {"d": broken})
    broken = json.loads(json.dumps(st))
    broken["proprio"]["mean"] = broken["proprio"]["mean"][:3]
    with pytest.raises(ValueError, match=r"found \{'mean': 3\}"):
        save_statistics(tmp_path / "x.json", {"d": broken})
    broken = json.loads(json.dumps(st))
    del broken["num_trajectories"]
    (tmp_path / "y.json").write_text(json.dumps({"d": broken}))
    with pytest.raises(ValueError, match=r"missing keys \['num_trajectories'\]"):
        load_statistics(tmp_path / "y.json")


def test_clipped_movement_is_the_share_of_summed_velocity_the_bounds_cut():
    from brainvla_jax.data.normalize import clipped_movement

    rare = np.r_[np.zeros(995), np.ones(5)]  # moves in 0.5 % of the transitions: q99 = 0 cuts all of it
    ramp = np.delete(np.linspace(-1, 1, 1001), 500)  # 1,000 symmetric rows: the bounds cut only the outer tails
    x = np.stack([rare, ramp, np.zeros(1000)], 1)
    st = compute_statistics(x, np.zeros((1000, 1)), num_trajectories=1)["action"]
    lo, hi = np.asarray(st["q01"]), np.asarray(st["q99"])
    want_ramp = (np.abs(x[:, 1] - np.clip(x[:, 1], lo[1], hi[1])).sum()) / np.abs(x[:, 1]).sum()
    got = clipped_movement(x, st)
    np.testing.assert_allclose(got, [1.0, want_ramp, 0.0], atol=1e-12)
    assert 1e-4 < got[1] < 2e-3  # a dense movement loses only its extreme tails


def test_warn_clipped_movement_names_the_dimensions_over_the_limit():
    from brainvla_jax.data.normalize import warn_clipped_movement

    rng = np.random.default_rng(0)
    x = np.stack([np.r_[np.zeros(990), np.full(10, 0.5)], rng.normal(0, 1, 1000)], 1)
    st = compute_statistics(x, np.zeros((1000, 1)), num_trajectories=1)
    with pytest.warns(UserWarning, match=r"build h1: .*clip away ty 99 % of") as rec:
        warn_clipped_movement(x, st, "build h1", names=("ty", "roll"))
    assert "roll" not in str(rec[0].message)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        frac = warn_clipped_movement(x[:, 1:], st | {"action": {k: v[1:] for k, v in st["action"].items()}}, "m")
    assert frac[0] < 0.05
