"""Behaviour of the synthetic sessions (:mod:`brainvla_jax.data.synthetic`): H1 task trials and M2 finger trials.

Behaviour (ours where FALCON is silent; downstream success criteria rely on it):

H1 pose units: ``tx, ty, tz`` workspace units within [-1, 1]; ``rx`` (roll) radians within [0.6, 2.8];
``g1`` pinch, ``g2`` scoop, ``g3`` thumb in [0, 1]. Position = ``OpenLoopKinematics``; velocity =
``OpenLoopKinematicsVelocity`` = per-bin forward difference, ``velocity[i] = position[i+1] - position[i]``
(last bin 0), so ``position[a] + cumsum(velocity[a:k])`` reproduces ``position[k]`` (M2's ``finger_vel`` the
same). FALCON's own velocity is a smoothed gradient; ours is this exact difference so that replay is exact.
Each H1 trial: ``Intertrial`` and ``Presentation`` (unmapped, excluded) holds, then the paper's task segments in
order with their epoch tags: ``ReachToObject`` (min-jerk to one of four board locations, ends at it),
``OrientHand`` (roll ±[0.4, 0.8] rad at the item), ``ShapeHand`` (thumb g3 ±[0.25, 0.4]), ``GraspObject``
(pinch → g1, scoop → g2, grasp → both, from ≤ 0.1 to [0.85, 0.95]), ``CarryObject`` (item → a different target
location, closure held), ``OrientObject`` (roll ±[0.4, 0.8] at the target, closure held), ``ReleaseObject``
(closure to ≤ 0.08). ``TrialNum`` is 1-indexed and covers the whole trial; ``eval_mask`` is False in the first
5 bins of each Intertrial and True elsewhere.

M2: 10 leading bins outside any trial, then trials alternating centre (``tgt_loc`` (0.5, 0.5); the first trial
is the initialisation from a random start) and outward targets ``0.5 + offset`` with offsets ±0.2/±0.3/±0.4 on
index only, MRS only, both the same way or both opposite; per trial a reaction hold, a min-jerk movement to
within 0.03 of the target and a dwell, so every trial ends within 0.05 of ``tgt_loc``. Timestamps
``0.019 + 0.02 k`` (bin starts), ``eval_mask`` True inside trials.
"""

from __future__ import annotations

import numpy as np

from brainvla_jax.data.falcon import BIN

H1_TAGS: dict[str, str] = {
    "Reach": "ReachToObject",
    "Orient": "OrientHand",
    "Shape": "ShapeHand",
    "Grasp": "GraspObject",
    "Carry": "CarryObject",
    "Orient2": "OrientObject",
    "Release": "ReleaseObject",
}
H1_STATES: tuple[str, ...] = ("Intertrial", "Presentation") + tuple(H1_TAGS.values())
#: Four board locations (tx, ty, tz), along a line (ours).
H1_BOARD = np.array([[-0.6, 0.35, -0.25], [-0.2, 0.35, -0.25], [0.2, 0.35, -0.25], [0.6, 0.35, -0.25]])
H1_HOME = np.array([0.0, -0.45, 0.25])
H1_ROLL_RANGE = (0.6, 2.8)
GRASP_TYPES: tuple[str, ...] = ("pinch", "grasp", "scoop")
M2_PATTERNS: tuple[str, ...] = ("index", "mrs", "both-same", "both-opposite")
M2_OFFSETS: tuple[float, ...] = (0.2, 0.3, 0.4)
M2_T0 = 0.019


def _min_jerk(n: int) -> np.ndarray:
    """float64 [n]: min-jerk profile at (j+1)/n, j = 0..n-1 (ends at 1)."""
    tau = np.arange(1, n + 1) / n
    return 10 * tau**3 - 15 * tau**4 + 6 * tau**5



def _n_bins(rng, lo: float, hi: float) -> int:
    return max(3, int(round(rng.uniform(lo, hi) / BIN)))



# ----------------------------------------------------------------------------------------------- H1 behaviour

_H1_DUR = {  # seconds, uniform ranges (ours)
    "Intertrial": (0.3, 0.6), "Presentation": (0.3, 0.5), "Reach": (0.8, 1.2), "Orient": (0.5, 0.8),
    "Shape": (0.4, 0.6), "Grasp": (0.4, 0.7), "Carry": (0.8, 1.2), "Orient2": (0.5, 0.8), "Release": (0.4, 0.6),
}


def _feasible_sign(rng, value: float, delta: float, lo: float, hi: float) -> int:
    s = int(rng.choice([-1, 1]))
    if not (lo <= value + s * delta <= hi):
        s = -s
    return s


def h1_behaviour(rng, duration_s: float):
    """Pose trajectory [T, 7] (clean), state index per bin, epochs, trial numbers, trial variants."""
    pose = np.concatenate([H1_HOME + rng.uniform(-0.05, 0.05, 3), [rng.uniform(1.2, 2.2)],
                           rng.uniform(0.02, 0.1, 2), [rng.uniform(0.3, 0.7)]])
    chunks, states, epochs, trial_num, variants = [], [], [], [], []
    t = 0
    k = 0
    while True:
        plan = []  # (state, n_bins, end_pose)
        p = pose.copy()
        here = int(np.argmin(np.linalg.norm(H1_BOARD - p[:3], axis=1)))
        item = int(rng.choice([i for i in range(4) if i != here or np.linalg.norm(H1_BOARD[i] - p[:3]) > 0.2]))
        target = int(rng.choice([i for i in range(4) if i != item]))
        v = {"trial": k + 1, "item": item, "target": target}
        plan.append(("Intertrial", _n_bins(rng, *_H1_DUR["Intertrial"]), p.copy()))
        plan.append(("Presentation", _n_bins(rng, *_H1_DUR["Presentation"]), p.copy()))
        p[:3] = H1_BOARD[item]
        plan.append((H1_TAGS["Reach"], _n_bins(rng, *_H1_DUR["Reach"]), p.copy()))
        d = rng.uniform(0.4, 0.8)
        s = _feasible_sign(rng, p[3], d, *H1_ROLL_RANGE)
        p[3] += s * d
        v["orient_sign"] = s
        plan.append((H1_TAGS["Orient"], _n_bins(rng, *_H1_DUR["Orient"]), p.copy()))
        d = rng.uniform(0.25, 0.4)
        s = _feasible_sign(rng, p[6], d, 0.05, 0.95)
        p[6] += s * d
        v["thumb"] = "spread" if s > 0 else "inward"
        plan.append((H1_TAGS["Shape"], _n_bins(rng, *_H1_DUR["Shape"]), p.copy()))
        g = str(rng.choice(GRASP_TYPES))
        v["grasp"] = g
        if g in ("pinch", "grasp"):
            p[4] = rng.uniform(0.85, 0.95)
        if g in ("scoop", "grasp"):
            p[5] = rng.uniform(0.85, 0.95)
        plan.append((H1_TAGS["Grasp"], _n_bins(rng, *_H1_DUR["Grasp"]), p.copy()))
        p[:3] = H1_BOARD[target]
        plan.append((H1_TAGS["Carry"], _n_bins(rng, *_H1_DUR["Carry"]), p.copy()))
        d = rng.uniform(0.4, 0.8)
        s = _feasible_sign(rng, p[3], d, *H1_ROLL_RANGE)
        p[3] += s * d
        v["orient2_sign"] = s
        plan.append((H1_TAGS["Orient2"], _n_bins(rng, *_H1_DUR["Orient2"]), p.copy()))
        p[4:6] = rng.uniform(0.02, 0.08, 2)
        plan.append((H1_TAGS["Release"], _n_bins(rng, *_H1_DUR["Release"]), p.copy()))
        n_trial = sum(n for _, n, _ in plan)
        if k >= 2 and (t + n_trial) * BIN > duration_s:
            break
        prev = pose
        for state, n, end in plan:
            chunks.append(prev[None] + (end - prev)[None] * _min_jerk(n)[:, None])
            states.append(np.full(n, H1_STATES.index(state)))
            epochs.append((t, t + n, state))
            trial_num.append(np.full(n, k + 1.0))
            t += n
            prev = end
        pose = prev
        variants.append(v)
        k += 1
    return (np.concatenate(chunks), np.concatenate(states), epochs, np.concatenate(trial_num), variants)


# ----------------------------------------------------------------------------------------------- M2 behaviour


def m2_behaviour(rng, duration_s: float):
    """Positions [T, 2] (clean), context per bin, trials (start, stop, tgt, num), variants."""
    lead = 10
    pos = np.clip(0.5 + rng.uniform(-0.15, 0.15, 2), 0, 1)
    chunks = [np.repeat(pos[None], lead, 0)]
    ctx = [np.zeros(lead, dtype=int)]
    trials, variants = [], []
    t, k = lead, 0
    centre = np.array([0.5, 0.5])
    while True:
        if k % 2 == 1:
            pattern = str(rng.choice(M2_PATTERNS))
            off = float(rng.choice(M2_OFFSETS)) * float(rng.choice([-1, 1]))
            delta = {"index": (off, 0.0), "mrs": (0.0, off), "both-same": (off, off),
                     "both-opposite": (off, -off)}[pattern]
            tgt = centre + np.array(delta)
            phase, c = "outward", 2
        else:
            tgt, pattern, phase, c = centre.copy(), "centre", ("init" if k == 0 else "return"), (1 if k == 0 else 3)
        n_react = _n_bins(rng, 0.1, 0.25)
        n_move = _n_bins(rng, 0.3, 0.6)
        n_dwell = _n_bins(rng, 0.3, 0.5)
        n = n_react + n_move + n_dwell
        if k >= 2 and (t + n) * BIN > duration_s:
            break
        err = rng.normal(0, 1, 2)
        end = np.clip(tgt + 0.02 * err / max(1.0, np.linalg.norm(err)), 0, 1)  # within 0.02 of tgt (ours)
        seg = np.concatenate([np.repeat(pos[None], n_react, 0),
                              pos[None] + (end - pos)[None] * _min_jerk(n_move)[:, None],
                              np.repeat(end[None], n_dwell, 0)])
        chunks.append(seg)
        ctx.append(np.full(n, c))
        trials.append((t, t + n, tgt.astype(np.float32), k + 1))
        variants.append({"trial": k + 1, "phase": phase, "pattern": pattern, "tgt_loc": [float(x) for x in tgt],
                         "x0": [float(x) for x in pos]})
        pos = end
        t += n
        k += 1
    return np.concatenate(chunks), np.concatenate(ctx), trials, variants
