"""R² (sklearn parity, FALCON day pooling) and the D1/D2 success criteria at their threshold boundaries."""

import math

import jax
import numpy as np
import pytest
from sklearn.metrics import r2_score

from brainvla_jax import metrics as M
from brainvla_jax.metrics import d1_segment_success as d1s

EPS = 1e-6

# ------------------------------------------------------------------------------------------------ R²


@pytest.mark.parametrize("seed", range(5))
def test_r2_sklearn_parity_random(seed):
    rng = np.random.default_rng(seed)
    n, D = rng.integers(5, 300), rng.integers(1, 8)
    y = rng.normal(0, rng.uniform(0.1, 3, D), (n, D))
    p = y + rng.normal(0, 1, (n, D)) * rng.uniform(0, 2)
    assert M.r2_variance_weighted(y, p) == pytest.approx(r2_score(y, p, multioutput="variance_weighted"), abs=1e-12)
    m = rng.uniform(size=n) < 0.7
    assert M.r2_variance_weighted(y, p, m) == pytest.approx(
        r2_score(y[m], p[m], multioutput="variance_weighted"), abs=1e-12)


def test_r2_constant_columns_like_sklearn():
    rng = np.random.default_rng(0)
    y = rng.normal(size=(50, 3))
    y[:, 1] = 2.0  # constant target column (zero weight)
    p = y + rng.normal(0, 0.5, y.shape)
    assert M.r2_variance_weighted(y, p) == pytest.approx(r2_score(y, p, multioutput="variance_weighted"))
    yc = np.full((20, 2), 3.0)
    for pc in (yc.copy(), yc + np.array([0.0, 1.0]), yc + 1.0):  # all constant: mean of {1, 0} scores
        assert M.r2_variance_weighted(yc, pc) == pytest.approx(r2_score(yc, pc, multioutput="variance_weighted"))
    perfect = y.copy()
    assert M.r2_variance_weighted(y, perfect) == 1.0
    assert math.isnan(M.r2_variance_weighted(y[:1], p[:1]))
    bad = p.copy()
    bad[3, 0] = np.nan
    assert math.isnan(M.r2_variance_weighted(y, bad))
    with pytest.raises(ValueError, match=r"\[n, D\]"):
        M.r2_variance_weighted(y, p[:, :2])


def test_session_and_falcon_r2():
    rng = np.random.default_rng(1)
    ids = ["19250108T111022", "19250108T110520", "19250101T111740", "19250113T120811"]
    ys = [rng.normal(size=(100 + 10 * i, 7)) for i in range(4)]
    ps = [y + rng.normal(0, 0.5 + 0.3 * i, y.shape) for i, y in enumerate(ys)]
    ms = [rng.uniform(size=len(y)) < 0.8 for y in ys]
    s = M.session_r2(ys, ps, ids, ms)
    assert list(s["per_session"]) == ids
    want = [r2_score(y[m], p[m], multioutput="variance_weighted") for y, p, m in zip(ys, ps, ms)]
    np.testing.assert_allclose(list(s["per_session"].values()), want)
    assert s["mean"] == pytest.approx(np.mean(want)) and s["std"] == pytest.approx(np.std(want))

    f = M.falcon_r2(ys, ps, ids, ms)
    assert list(f["per_day"]) == ["19250101", "19250108", "19250113"]
    day8 = r2_score(np.concatenate([ys[0][ms[0]], ys[1][ms[1]]]), np.concatenate([ps[0][ms[0]], ps[1][ms[1]]]),
                    multioutput="variance_weighted")
    assert f["per_day"]["19250108"] == pytest.approx(day8)
    vals = list(f["per_day"].values())
    assert f["mean"] == pytest.approx(np.mean(vals)) and f["std"] == pytest.approx(np.std(vals))


def test_falcon_days_m2_and_chronological_sort():
    assert M.falcon_day("2020-10-27-Run2") == "2020-10-27"
    assert M.falcon_day("sub-MonkeyN-held-in-calib_ses-2020-10-27-Run2_behavior+ecephys") == "2020-10-27"
    assert M.falcon_day("sub-HumanPitt-held-in-calib_ses-19250108T111022") == "19250108"
    with pytest.raises(ValueError, match="day_of"):
        M.falcon_day("S6")
    y = [np.arange(10.0)[:, None] * (i + 1) for i in range(3)]
    p = [v + 0.1 for v in y]
    f = M.falcon_r2(y, p, ["S10", "S6", "S9"], day_of=lambda s: s)
    assert list(f["per_day"]) == ["S6", "S9", "S10"]  # not text order (S10 < S6)
    f = M.falcon_r2(y, p, ["2020-11-18-Run1", "2020-10-30-Run2", "2020-10-30-Run1"])
    assert list(f["per_day"]) == ["2020-10-30", "2020-11-18"]


# ------------------------------------------------------------------------------------------------ D2


def test_d2_basic_and_boundary():
    x0, g = np.array([0.5, 0.5]), np.array([0.8, 0.5])
    v = np.zeros((11, 2))
    v[:10, 0] = 0.03  # 10 integrated steps reach exactly 0.8
    assert M.d2_trial_success(v, x0, g) is True
    for r, want in ((0.15 - EPS, True), (0.15 + EPS, False)):
        vv = v.copy()
        vv[:10, 0] = (0.3 - r) / 10  # final distance r
        assert M.d2_trial_success(vv, x0, g) is want
    # the comparison is strict: a distance exactly equal to the radius fails (0.125 is exact in binary)
    assert M.d2_trial_success(np.zeros((3, 2)), [0.375, 0.5], [0.5, 0.5], radius=0.125) is False
    assert M.d2_trial_success(np.zeros((3, 2)), [0.375, 0.5], [0.5, 0.5], radius=0.125 + EPS) is True


def test_d2_last_displacement_not_integrated():
    x0, g = [0.5, 0.5], [0.8, 0.5]
    v = np.zeros((5, 2))
    v[-1, 0] = 0.3  # would land exactly on the goal if integrated
    assert M.d2_trial_success(v, x0, g) is False
    v2 = np.zeros((5, 2))
    v2[-2, 0] = 0.3
    v2[-1, 0] = -0.3  # the last (unintegrated) step would undo success
    assert M.d2_trial_success(v2, x0, g) is True


def test_d2_clipping_nan_and_skips():
    # clip x0 and each step: a huge push then a pullback ends at 1 − 0.2 = 0.8
    v = np.array([[5.0, 0.0], [-0.2, 0.0], [0.0, 0.0]])
    assert M.d2_trial_success(v, [1.3, 0.5], [0.8, 0.5]) is True
    nan = np.zeros((4, 2))
    nan[3, 1] = np.nan  # even in the last, unintegrated bin
    assert M.d2_trial_success(nan, [0.8, 0.5], [0.8, 0.5]) is False
    assert M.d2_trial_success(np.zeros((0, 2)), [0.5, 0.5], [0.8, 0.5]) is None
    assert M.d2_trial_success(np.zeros((3, 2)), [np.nan, 0.5], [0.8, 0.5]) is None


def test_d2_jax_matches_host_batched():
    rng = np.random.default_rng(0)
    B, N = 48, 30
    v = rng.normal(0, 0.05, (B, N, 2))
    x0 = rng.uniform(-0.1, 1.1, (B, 2))
    g = rng.uniform(0, 1, (B, 2))
    lengths = rng.integers(0, N + 1, B)
    v[5, 3, 0] = np.nan
    v[6, N - 1, 0] = np.nan  # beyond its length: ignored
    lengths[6] = N - 1
    # push some trials to the boundary of success so both outcomes occur
    for b in range(0, B, 3):
        L = max(lengths[b], 1)
        x = np.clip(x0[b], 0, 1)
        for t in range(L - 1):
            x = np.clip(x + v[b, t], 0, 1)
        g[b] = np.clip(x + rng.uniform(-0.1, 0.1, 2), 0, 1)
    f = jax.jit(M.d2_trial_success_jax)
    out = np.asarray(f(v, x0, g, lengths))
    host = [M.d2_trial_success(v[b, :lengths[b]], x0[b], g[b]) for b in range(B)]
    for b in range(B):
        assert out[b] == bool(host[b]), (b, out[b], host[b])
    assert 5 < out.sum() < B - 5
    assert np.asarray(M.d2_trial_success_jax(v[:2], x0[:2], g[:2])).shape == (2,)


# ------------------------------------------------------------------------------------------------ D1


def _m(**kw):
    return {k: np.asarray(v, dtype=float) for k, v in kw.items()}


def test_d1_reach_and_grasp_use_minimum():
    for d, want in ((0.055 - EPS, True), (0.055, True), (0.055 + EPS, False)):
        assert d1s("Reach", "reach toward the red item", _m(d_item=[0.2, d, 0.3])) is want
    for d, want in ((0.065 - EPS, True), (0.065 + EPS, False)):
        assert d1s("Grasp", "grasp the red item", _m(d_item=[0.2, d, 0.3], pinch=[0, 0.7], scoop=[0, 0.1])) is want
    for c, want in ((0.60 + EPS, True), (0.60, True), (0.60 - EPS, False)):
        assert d1s("Grasp", "grasp the red item", _m(d_item=[0.01], pinch=[0, c], scoop=[0, 0.1])) is want


def test_d1_closure_rule_from_instruction():
    m = _m(d_item=[0.01], pinch=[0.1, 0.9], scoop=[0.1, 0.2])
    assert d1s("Grasp", "pinch the red item", m) is True
    assert d1s("Grasp", "scoop the red item", m) is False  # scoop coordinate low
    assert d1s("Grasp", "grasp the red item", m) is True  # max(pinch, scoop)
    m2 = _m(d_item=[0.01], pinch=[0.9], scoop=[0.2])
    assert d1s("Grasp", "pinch and scoop", m2) is False  # scoop wins when both appear
    assert d1s("Carry", "carry the red item toward the green target while scooping it",
               _m(d_target=[0.05], pinch=[0.9], scoop=[0.3])) is False
    assert d1s("Carry", "carry the red item toward the green target while pinching it",
               _m(d_target=[0.05], pinch=[0.9], scoop=[0.3])) is True
    # Release: c_T <= 0.35 with the instruction's coordinate (none named → max)
    rel = "release the red item on the green target"
    for c, want in ((0.35 - EPS, True), (0.35, True), (0.35 + EPS, False)):
        assert d1s("Release", rel, _m(d_target=[0.05], pinch=[c], scoop=[0.0])) is want
        assert d1s("Release", rel, _m(d_target=[0.05], pinch=[0.0], scoop=[c])) is want


def test_d1_final_distance_tasks_boundaries():
    ok_roll = dict(roll=[1.0], roll_gt=[1.0])
    cases = [("Orient", "d_item", 0.075, ok_roll), ("Orient2", "d_target", 0.070, ok_roll),
             ("Carry", "d_target", 0.070, dict(pinch=[0.9], scoop=[0.9])),
             ("Release", "d_target", 0.075, dict(pinch=[0.1], scoop=[0.1]))]
    for task, key, th, extra in cases:
        for d, want in ((th - EPS, True), (th + EPS, False)):
            m = _m(**{key: [0.0, 0.0, d]}, **extra)  # the final value counts, not the minimum
            assert d1s(task, "x", m) is want, (task, d)
    for c, want in ((0.60 + EPS, True), (0.60 - EPS, False)):
        assert d1s("Carry", "x", _m(d_target=[0.01], pinch=[c], scoop=[0.1])) is want


def test_d1_roll_error_wraps():
    base = dict(d_item=[0.01])
    for r, r_gt, want in ((1.0, 1.0 + 0.35 - EPS, True), (1.0, 1.0 + 0.35 + EPS, False),
                          (1.0, 1.0 - 0.35 - EPS, False),
                          (np.pi - 0.1, -np.pi + 0.2, True),  # difference 2π − 0.3 wraps to 0.3
                          (np.pi - 0.1, -np.pi + 0.3, False),  # wraps to 0.4
                          (0.0, 4 * np.pi + 0.3, True)):
        assert d1s("Orient", "rotate the wrist clockwise to align the hand with the red item",
                   _m(roll=[0.5, r], roll_gt=[0.5, r_gt], **base)) is want, (r, r_gt)
        assert d1s("Orient2", "x", _m(roll=[r], roll_gt=[r_gt], d_target=[0.01])) is want
    np.testing.assert_allclose(M.wrap_pi([np.pi, -np.pi, 3 * np.pi]), [-np.pi] * 3)


def test_d1_shape_rules():
    ins = "move the thumb inward"
    gt = [0.6, 0.5, 0.3]  # Δq_GT = −0.3 (from the GT initial value 0.6)
    for qT, want in ((0.3 + 0.18 - EPS, True), (0.3 + 0.18 + EPS, False), (0.3 - 0.18 + EPS, True),
                     (0.3 - 0.18 - EPS, False)):
        assert d1s("Shape", ins, _m(thumb=[0.6, qT], thumb_gt=gt)) is want, qT
    # direction agreement: q_T close to GT end but on the other side of q_0 fails
    assert d1s("Shape", ins, _m(thumb=[0.6, 0.62], thumb_gt=[0.6, 0.5])) is False  # |err| 0.12, wrong sign
    assert d1s("Shape", ins, _m(thumb=[0.6, 0.58], thumb_gt=[0.6, 0.5])) is True
    # |Δq_GT| < 0.05: any direction is fine
    assert d1s("Shape", ins, _m(thumb=[0.6, 0.7], thumb_gt=[0.6, 0.6 - 0.05 + EPS])) is True
    assert d1s("Shape", ins, _m(thumb=[0.6, 0.7], thumb_gt=[0.6, 0.6 - 0.05 - EPS])) is False
    # q_0 is the GT initial value (0.6) for both changes: with the predicted start 0.4 as q_0, Δq = +0.05 and
    # Δq_GT = −0.07 would disagree; with q_0 = 0.6 both are negative
    assert d1s("Shape", ins, _m(thumb=[0.4, 0.45], thumb_gt=[0.6, 0.33])) is True
    # coordinate priority pinch > scoop > thumb; "thumb" is in both Shape instructions
    m = _m(pinch=[0.5, 0.9], pinch_gt=[0.5, 0.9], thumb=[0.5, 0.9], thumb_gt=[0.5, 0.1])
    assert d1s("Shape", "spread the thumb", m) is False
    assert d1s("Shape", "pinch with the thumb", m) is True
    # none named: the coordinate with the largest |GT change| (here scoop)
    m = _m(pinch=[0.5, 0.5], pinch_gt=[0.5, 0.55], scoop=[0.1, 0.8], scoop_gt=[0.1, 0.7],
           thumb=[0.5, 0.1], thumb_gt=[0.5, 0.6])
    assert M.shape_coordinate("", m) == "scoop"
    assert d1s("Shape", None, m) is True
    m["scoop"] = np.array([0.1, 0.4])
    assert d1s("Shape", None, m) is False


def test_d1_last_finite_and_missing():
    nan = np.nan
    # last finite d_target is 0.05 (the trailing NaNs are skipped)
    assert d1s("Carry", "x", _m(d_target=[0.5, 0.05, nan, nan], pinch=[0.9, nan], scoop=[0.0])) is True
    assert d1s("Carry", "x", _m(d_target=[0.05, 0.5, nan], pinch=[0.9], scoop=[0.0])) is False
    # min over finite values
    assert d1s("Reach", "x", _m(d_item=[nan, 0.05, nan])) is True
    # no finite value / missing series → failure
    assert d1s("Reach", "x", _m(d_item=[nan, nan])) is False
    assert d1s("Reach", "x", {}) is False
    assert d1s("Orient", "x", _m(d_item=[0.01], roll=[1.0])) is False  # roll_gt missing
    assert d1s("Grasp", "grasp the red item", _m(d_item=[0.01], pinch=[0.9])) is False  # max needs scoop
    assert d1s("Grasp", "pinch the red item", _m(d_item=[0.01], pinch=[0.9])) is True
    assert d1s("Shape", "move the thumb inward", _m(thumb=[nan], thumb_gt=[0.5, 0.4])) is False


def test_d1_unsupported_excluded_and_pooling():
    assert d1s(None, "x", _m(d_item=[0.0])) is None
    assert d1s("Intertrial", "x", _m(d_item=[0.0])) is None
    res = [True, False, None, True, None, True]
    assert M.pooled_success_rate(res) == (0.75, 4)
    sr, n = M.pooled_success_rate([None])
    assert math.isnan(sr) and n == 0
    s = M.session_success(res, ["a", "a", "a", "b", "c", "b"])
    assert s["pooled"] == 0.75 and s["n_scored"] == 4
    assert s["per_session"]["a"] == 0.5 and s["per_session"]["b"] == 1.0 and math.isnan(s["per_session"]["c"])
    assert s["n_per_session"] == {"a": 2, "b": 2, "c": 0}
    assert s["mean"] == pytest.approx(0.75) and s["std"] == pytest.approx(0.25)


def test_d1_checks_name_the_condition_that_failed_and_measure_it():
    """Each task's named conditions: exactly the planted one fails, its measured value is reported, and the
    success is their conjunction."""
    ok_roll, bad_roll = dict(roll=[1.0], roll_gt=[1.0]), dict(roll=[1.0], roll_gt=[1.5])
    cases = [  # task, instruction, series, the condition that fails (None: all hold), {measure: value}
        ("Reach", "reach", _m(d_item=[0.3, 0.05, 0.2]), None, {"d_item_min": 0.05}),
        ("Reach", "reach", _m(d_item=[0.3, 0.06]), "near", {"d_item_min": 0.06}),
        ("Grasp", "pinch the red item", _m(d_item=[0.2, 0.01], pinch=[0.5]), "closed", {"c_T": 0.5}),
        ("Grasp", "pinch the red item", _m(d_item=[0.2, 0.07], pinch=[0.9]), "near", {"d_item_min": 0.07}),
        ("Orient", "x", _m(d_item=[0.01, 0.08], **ok_roll), "near", {"d_item_T": 0.08}),
        ("Orient", "x", _m(d_item=[0.01], **bad_roll), "roll", {"e_roll": 0.5}),
        ("Orient2", "x", _m(d_target=[0.01], **bad_roll), "roll", {"e_roll": 0.5}),
        ("Orient2", "x", _m(d_target=[0.01, 0.09], **ok_roll), "on_target", {"d_target_T": 0.09}),
        ("Carry", "x", _m(d_target=[0.01], pinch=[0.3], scoop=[0.2]), "closed", {"c_T": 0.3}),
        ("Carry", "x", _m(d_target=[0.2], pinch=[0.9], scoop=[0.9]), "on_target", {"d_target_T": 0.2}),
        ("Release", "x", _m(d_target=[0.01], pinch=[0.5], scoop=[0.0]), "open", {"c_T": 0.5}),
        ("Release", "x", _m(d_target=[0.1], pinch=[0.0], scoop=[0.0]), "on_target", {"d_target_T": 0.1}),
        ("Shape", "move the thumb inward", _m(thumb=[0.6, 0.62], thumb_gt=[0.6, 0.5]), "direction",
         {"shape_coordinate": "thumb", "shape_change": 0.02, "shape_change_gt": -0.1}),
        ("Shape", "move the thumb inward", _m(thumb=[0.6, 0.1], thumb_gt=[0.6, 0.4]), "error",
         {"shape_error": 0.3}),
    ]
    for task, ins, m, fails, want in cases:
        checks = M.d1_segment_checks(task, ins, m)
        assert [c for c, ok in checks.items() if not ok] == ([] if fails is None else [fails]), (task, fails, checks)
        assert d1s(task, ins, m) is (fails is None)
        got = M.d1_segment_measures(task, ins, m)
        for k, v in want.items():
            assert got[k] == (v if isinstance(v, str) else pytest.approx(v)), (task, k, got)
    # a missing measurement is None and fails its condition; an unscored task has neither
    assert M.d1_segment_measures("Carry", "x", _m(d_target=[0.01])) == {"d_target_T": 0.01, "c_T": None}
    assert M.d1_segment_checks("Carry", "x", _m(d_target=[0.01])) == {"on_target": True, "closed": False}
    assert M.d1_segment_checks(None, "x", _m(d_item=[0.0])) is None
    assert M.d1_segment_measures("Intertrial", "x", _m(d_item=[0.0])) is None
