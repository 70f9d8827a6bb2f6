"""Linear ceiling of the instruction id from spikes (as ceiling.py: 5 x 200 ms counts of the 1-s causal window,
multinomial logistic regression on 6,000 training samples, top-1 on 2,000 samples per split) under per-session
normalisations of the counts (docs/method.md, "Session 2026-12-22 (15)"):

- ``global``: none (sqrt counts, one standard scaler) — ceiling.py's read-out;
- ``session-z``: each session z-scored with its own statistics over its sampled windows (non-causal: an upper
  bound of what per-session normalisation can give);
- ``block-ratio`` / ``block-logratio``: counts divided by each unit's rate in the session's first CAL seconds
  (the calibration block), as sqrt(count x rref / rcal) or log1p(count) - log1p(rcal / 5).

usage: ceiling_norm.py STORE [CAL_SECONDS=10]"""
import sys

import numpy as np
from sklearn.linear_model import LogisticRegression
from sklearn.preprocessing import StandardScaler

from brainvla_jax.data.episodes import EpisodeStore
from brainvla_jax.data.samples import StoreSampler

path = sys.argv[1]
CAL = float(sys.argv[2]) if len(sys.argv) > 2 else 10.0
store = EpisodeStore(path)
NB, N = 5, store.n_units


def feats(split, n, seed):
    s = StoreSampler(store, split, 1, seed=seed)
    idx = np.random.default_rng(seed).choice(len(s), min(n, len(s)), replace=False)
    X = np.zeros((len(idx), NB * N), np.float32)
    R = np.zeros((len(idx), N), np.float32)
    rates = {}
    for j, i in enumerate(idx):
        k = s.data.session[i]
        sp, te = s.spikes[k], s.data.t_end[i]
        if k not in rates:
            m = sp.spike_times < sp.spike_times.min() + CAL
            rates[k] = np.bincount(sp.spike_units[m], minlength=N) / CAL
        m = (sp.spike_times > te - 1.0) & (sp.spike_times <= te)
        b = np.clip(((sp.spike_times[m] - (te - 1.0)) / (1.0 / NB)).astype(int), 0, NB - 1)
        np.add.at(X[j], b * N + sp.spike_units[m], 1)
        R[j] = rates[k]
    y = s.arrays(idx, ("instruction_id",))["instruction_id"]
    return X, R, y, np.asarray(s.data.session)[idx]


def session_z(X, sess):
    Z = np.zeros_like(X)
    for k in np.unique(sess):
        m = sess == k
        Z[m] = (X[m] - X[m].mean(0)) / (X[m].std(0) + 0.1)
    return Z


Xtr, Rtr, ytr, str_ = feats("train", 6000, 0)
ev = {sp: feats(sp, 2000, 7) for sp in ("train", "val", "test")}
rref = Rtr.mean(0) + 0.5
variants = {"global": lambda X, R, s: np.sqrt(X),
            "session-z": lambda X, R, s: session_z(np.sqrt(X), s),
            "block-ratio": lambda X, R, s: np.sqrt(X * np.tile(rref / (R + 0.5), NB)),
            "block-logratio": lambda X, R, s: np.log1p(X) - np.tile(np.log1p(R / NB), NB)}
for name, f in variants.items():
    Ztr = f(Xtr, Rtr, str_)
    sc = StandardScaler().fit(Ztr)
    clf = LogisticRegression(C=0.05, max_iter=2000).fit(sc.transform(Ztr), ytr)
    res = []
    for sp, (X, R, y, ss) in ev.items():
        p = clf.predict(sc.transform(f(X, R, ss)))
        res.append(f"{sp} {np.mean(p == y):.3f}")
        if sp == "test":
            res.append("per test session " + " ".join(f"{np.mean(p[ss == k] == y[ss == k]):.2f}" for k in np.unique(ss)))
    print(path, f"cal {CAL:g} s", name, " | ".join(res), flush=True)
