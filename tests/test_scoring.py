"""Success scoring against references that do not come from the code under test.

- GT replay: the predicted series are computed from the **recorded positions** of the FALCON files (roll, pinch,
  scoop, thumb are recorded-unit pose coordinates; the hand reference point by C MuJoCo forward kinematics;
  the item by the paper's attach rule re-implemented here), the GT series are the store's; SR = 1.00.
- The baselines' open-loop replay (``baselines_stage.replay_and_score``, what gives Wiener/LSTM/POYO their SR): GT
  velocities give SR = 1.00 on D1 and D2, zero velocities the SR computed by hand from the initial state.
"""

import mujoco
import numpy as np
import pytest

from brainvla_jax import evaluate, metrics
from brainvla_jax.stages import baselines as baselines_stage
from brainvla_jax.stages import build
from brainvla_jax.data import instructions as instr
from brainvla_jax.data.episodes import EpisodeStore
from brainvla_jax.envs import d1_hand

# the paper's D1 scene constants (specs/envs.md): attach within 6.5 cm while closure >= 0.6, detach below 0.6
GRASP_DIST, CLOSURE = 0.065, 0.6


@pytest.fixture(scope="module")
def recordings(debug_stores):
    recs = build.load_split_recordings(debug_stores["data"], "h1", progress=False)
    return {r.session_id: r for rs in recs.values() for r in rs}


def _episodes(path):
    with EpisodeStore(path) as s:
        return [s.episode(k) for k in range(len(s))], s.pose_map


class _Hand:
    """C MuJoCo forward kinematics of the D1 hand reference point for a recorded-unit pose."""

    def __init__(self, pose_map):
        self.m = d1_hand.mj_model()
        self.d = mujoco.MjData(self.m)
        self.scale, self.offset = (np.asarray(a, np.float64) for a in pose_map)
        self.lo, self.hi = self.m.jnt_range[:7, 0], self.m.jnt_range[:7, 1]
        self.site = mujoco.mj_name2id(self.m, mujoco.mjtObj.mjOBJ_SITE, "hand_ref")

    def ref(self, pose):
        self.d.qpos[:7] = np.clip(self.scale * pose + self.offset, self.lo, self.hi)
        mujoco.mj_kinematics(self.m, self.d)
        return self.d.site_xpos[self.site].copy()


def _d1_meas_from_positions(hand: _Hand, ep: dict, position: np.ndarray) -> dict:
    """Per-bin measurements after each bin's action, from the recorded positions of the episode's bins."""
    s, n = int(ep["start_bin"]), int(ep["length"])
    # the pose after bin t's action is the recorded position at bin t + 1 (the last one: + its velocity)
    after = np.concatenate([position[s + 1:s + n], (position[s + n - 1] + ep["action"][n - 1])[None]])
    item, target = np.asarray(ep["item_pos"], np.float64), np.asarray(ep["target_pos"], np.float64)
    attached, off = False, np.zeros(3)

    def update(pose, item, attached, off):
        r = hand.ref(pose)
        closure = max(pose[4], pose[5])
        if not attached and closure >= CLOSURE and np.linalg.norm(r - item) <= GRASP_DIST:
            attached, off = True, item - r
        elif attached and closure < CLOSURE:
            attached = False
        return r, (r + off if attached else item), attached, off

    _, item, attached, off = update(position[s].astype(np.float64), item, attached, off)  # reset
    out = {k: np.zeros(n) for k in evaluate.D1_MEAS}
    for t in range(n):
        p = after[t].astype(np.float64)
        r, item, attached, off = update(p, item, attached, off)
        out["d_item"][t], out["d_target"][t] = np.linalg.norm(r - item), np.linalg.norm(item - target)
        out["roll"][t], out["pinch"][t], out["scoop"][t], out["thumb"][t] = p[3], p[4], p[5], p[6]
    return out


def test_gt_replay_scores_sr_one_from_recorded_positions(debug_stores, recordings):
    eps, pose_map = _episodes(debug_stores["h1"])
    hand = _Hand(pose_map)
    L = max(int(e["length"]) for e in eps)
    meas = {k: np.full((len(eps), L), np.nan) for k in evaluate.D1_MEAS}
    for i, e in enumerate(eps):
        m = _d1_meas_from_positions(hand, e, recordings[e["session"]].position)
        for k in meas:
            meas[k][i, :int(e["length"])] = m[k]
            # the store's GT replay measured the same thing (float32 env vs float64 here)
            np.testing.assert_allclose(e[f"meas_{k}"], m[k], atol=2e-4, err_msg=k)
    res = evaluate.score("h1", eps, np.zeros((len(eps), L, 7)), meas)
    assert res.sr_pooled == 1.0, [ep["segments"] for ep in res.per_episode]
    assert set(res.per_task_sr) == {"Reach", "Orient", "Shape", "Grasp", "Carry", "Orient2", "Release"}
    # the Orient / Shape criteria compare against the GT: a wrong prediction must fail them
    bad = {k: v.copy() for k, v in meas.items()}
    bad["roll"] += 1.0
    bad["pinch"] += 0.5
    bad["scoop"] += 0.5
    bad["thumb"] += 0.5
    wrong = evaluate.score("h1", eps, np.zeros((len(eps), L, 7)), bad).per_task_sr
    assert wrong["Orient"]["pooled"] == wrong["Orient2"]["pooled"] == wrong["Shape"]["pooled"] == 0.0


def test_d2_gt_endpoints_from_recorded_positions(debug_stores):
    recs = build.load_split_recordings(debug_stores["data"], "m2", progress=False)
    recs = {r.session_id: r for rs in recs.values() for r in rs}
    eps, _ = _episodes(debug_stores["m2"])
    L = max(int(e["length"]) for e in eps)
    pred = np.zeros((len(eps), L, 2))
    for i, e in enumerate(eps):
        pred[i, :int(e["length"])] = e["action"]
    res = evaluate.score("m2", eps, pred)
    # reference: the recorded position at the trial's last bin is within 0.15 of the target
    hand = []
    for e in eps:
        pos = recs[e["session"]].position
        hand.append(bool(np.linalg.norm(np.clip(pos[int(e["stop_bin"]) - 1], 0, 1) - e["goal"]) < 0.15))
    assert all(hand) and [ep["success"] for ep in res.per_episode] == hand


def _gt(eps):
    return [np.asarray(e["action"], np.float32) for e in eps]


@pytest.mark.parametrize("ds", ["h1", "m2"])
def test_baseline_replay_of_gt_velocities_scores_sr_one(debug_stores, ds):
    with EpisodeStore(debug_stores[ds]) as store:
        ids = np.arange(len(store))
        eps = [store.episode(int(k)) for k in ids]
        res = baselines_stage.replay_and_score(store, ids, _gt(eps), method="gt")
    assert res.sr_pooled == 1.0 and res.n_scored >= len(eps)
    assert res.r2_mean == pytest.approx(1.0)
    if ds == "h1":
        assert set(res.per_task_sr) == {"Reach", "Orient", "Shape", "Grasp", "Carry", "Orient2", "Release"}


def _zero_policy_by_hand(ds, eps, pose_map):
    """Success of each segment/trial when nothing moves: every series stays at its initial value."""
    out = []
    if ds == "m2":
        return [bool(np.linalg.norm(np.clip(e["init_pose"], 0, 1) - e["goal"]) < 0.15) for e in eps]
    hand = _Hand(pose_map)
    strings = instr.instructions("h1")
    for e in eps:
        p = np.asarray(e["init_pose"], np.float64)
        r = hand.ref(p)
        item, target = np.asarray(e["item_pos"], np.float64), np.asarray(e["target_pos"], np.float64)
        c0 = {"d_item": np.linalg.norm(r - item), "d_target": np.linalg.norm(item - target),
              "roll": p[3], "pinch": p[4], "scoop": p[5], "thumb": p[6]}
        for sg in e["segments"]:
            a, b = sg["start"], sg["stop"]
            m = {k: np.full(b - a, v) for k, v in c0.items()}
            for k in evaluate.D1_GT:
                m[f"{k}_gt"] = np.asarray(e[f"meas_{k}"][a:b], np.float64)
            text = strings[sg["instruction_id"]] if sg["instruction_id"] >= 0 else ""
            out.append(metrics.d1_segment_success(sg["task"], text, m))
    return out


@pytest.mark.parametrize("ds", ["h1", "m2"])
def test_baseline_replay_of_zero_velocities_scores_the_hand_computed_sr(debug_stores, ds):
    with EpisodeStore(debug_stores[ds]) as store:
        ids = np.arange(len(store))
        eps = [store.episode(int(k)) for k in ids]
        res = baselines_stage.replay_and_score(store, ids, [np.zeros_like(a) for a in _gt(eps)], method="zero")
        hand = _zero_policy_by_hand(ds, eps, store.pose_map)
    if ds == "h1":
        got = [sg["success"] for ep in res.per_episode for sg in ep["segments"]]
    else:
        got = [ep["success"] for ep in res.per_episode]
    assert got == hand
    sr, n = metrics.pooled_success_rate(hand)
    assert res.sr_pooled == pytest.approx(sr) and res.n_scored == n
    assert n > 0 and sr < 1.0, (sr, n)  # staying still does not solve the tasks


def test_r2_and_success_read_only_the_eval_mask_bins():
    """R² is computed over the eval-mask bins: garbage outside the mask changes nothing."""
    rng = np.random.default_rng(0)
    eps, preds = [], []
    for k in range(4):
        n = 40
        y = rng.normal(size=(n, 2)).astype(np.float32) * 0.01
        mask = np.ones(n, bool)
        mask[:10] = False  # e.g. the first bins of a trial outside FALCON's eval mask
        eps.append(dict(session=f"s{k % 2}", trial=k, length=n, action=y, eval_mask=mask,
                        init_pose=np.array([0.5, 0.5], np.float32), goal=np.array([0.5, 0.5], np.float32)))
        p = y.astype(np.float64).copy()
        p[~mask] += 5.0
        preds.append(p)
    res = evaluate.score("m2", eps, np.stack(preds))
    assert res.r2_mean == pytest.approx(1.0) and res.r2_std == pytest.approx(0.0)
    assert all(v["n_bins"] == 60 for v in res.per_session.values())


def test_d1_report_counts_the_failed_conditions_of_each_task(debug_stores, tmp_path):
    """Standing still: every scored segment carries its named checks and measures, ``per_task_sr[task]["failed"]``
    counts each condition's failures as computed by hand, a non-finite action fails the segment as ``finite``,
    and the rollout's task table lists the counts."""
    with EpisodeStore(debug_stores["h1"]) as store:
        ids = np.arange(len(store))
        eps = [store.episode(int(k)) for k in ids]
        zeros = [np.zeros_like(a) for a in _gt(eps)]
        sg0 = next(sg for sg in eps[0]["segments"] if sg["task"] == "Shape")
        zeros[0][sg0["start"] + 1] = np.nan  # one non-finite action inside the first Shape segment
        res = baselines_stage.replay_and_score(store, ids, zeros, method="zero")
        hand = _zero_policy_by_hand("h1", eps, store.pose_map)
    want: dict = {}
    segs = [(e, sg, got) for e, ep in zip(eps, res.per_episode) for sg, got in zip(e["segments"], ep["segments"])]
    assert len(segs) == len(hand)
    for (e, sg, got), by_hand in zip(segs, hand):
        if got["success"] is None:
            assert "checks" not in got and by_hand is None
            continue
        assert got["success"] == all(got["checks"].values())
        for c, ok in got["checks"].items():
            want.setdefault(sg["task"], {}).setdefault(c, 0)
            want[sg["task"]][c] += not ok
        assert got["measures"] and all(v is None or isinstance(v, (float, str)) for v in got["measures"].values())
        if e is eps[0] and sg["start"] == sg0["start"]:
            assert got["checks"]["finite"] is False and got["success"] is False
        else:
            assert got["checks"]["finite"] is True and got["success"] == by_hand
    assert {t: v["failed"] for t, v in res.per_task_sr.items()} == want
    assert want["Shape"]["finite"] == 1 and sum(n for t in want.values() for n in t.values()) > 1
    path = evaluate.write_task_table({"full": res}, tmp_path)
    text = path.read_text()
    for task, failed in want.items():
        row = next(line for line in text.splitlines() if line.startswith(f"| zero | {task} |"))
        for c, n in failed.items():
            assert (f"{c} {n}" in row) == (n > 0), (row, c, n)
