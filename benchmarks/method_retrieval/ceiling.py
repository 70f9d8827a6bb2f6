"""How decodable is the instruction id from (a) the 1-s causal spike window (binned counts), (b) the GT
kinematics of the window? Multinomial logistic regression trained on train sessions; top-1 on train/val/test."""
import sys, numpy as np
from sklearn.linear_model import LogisticRegression
from sklearn.preprocessing import StandardScaler
from brainvla_jax.data.episodes import EpisodeStore
from brainvla_jax.data.samples import StoreSampler

path = sys.argv[1]
store = EpisodeStore(path)
NB = 5  # 5 x 200 ms sub-bins of the 1-s window
def feats(split, n=3000, seed=0):
    s = StoreSampler(store, split, 1, seed=seed)
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(s), min(n, len(s)), replace=False)
    X = np.zeros((len(idx), NB * store.n_units), np.float32)
    for j, i in enumerate(idx):
        sp = s.spikes[s.data.session[i]]
        te = s.data.t_end[i]
        m = (sp.spike_times > te - 1.0) & (sp.spike_times <= te)
        b = np.clip(((sp.spike_times[m] - (te - 1.0)) / (1.0 / NB)).astype(int), 0, NB - 1)
        np.add.at(X[j], b * store.n_units + sp.spike_units[m], 1)
    a = s.arrays(idx, ("instruction_id", "pose", "chunk"))
    K = np.concatenate([a["pose"].reshape(len(idx), -1), a["chunk"].reshape(len(idx), -1)], 1)
    return X, K, a["instruction_id"], s
out = {}
Xtr, Ktr, ytr, _ = feats("train", 6000)
cnt = np.bincount(ytr, minlength=18)
print("train class freq", np.round(cnt / cnt.sum(), 3).tolist())
sc = StandardScaler().fit(np.sqrt(Xtr)); clf = LogisticRegression(C=0.05, max_iter=2000).fit(sc.transform(np.sqrt(Xtr)), ytr)
sk = StandardScaler().fit(Ktr); clk = LogisticRegression(C=1.0, max_iter=3000).fit(sk.transform(Ktr), ytr)
for split in ("train", "val", "test"):
    X, K, y, _ = feats(split, 2000, seed=7)
    p = clf.predict(sc.transform(np.sqrt(X))); pk = clk.predict(sk.transform(K))
    print(f"{split}: n={len(y)} spikes->instr top1 {np.mean(p == y):.3f} | GT pose+future chunk->instr top1 {np.mean(pk == y):.3f}")
