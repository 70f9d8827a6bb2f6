import sys, numpy as np
sys.argv = ["x", sys.argv[1]]
exec(open("/tmp/m1/ceiling.py").read().split("out = {}")[0])
Xtr, Ktr, ytr, _ = feats("train", 6000)
sc = StandardScaler().fit(np.sqrt(Xtr)); clf = LogisticRegression(C=0.05, max_iter=2000).fit(sc.transform(np.sqrt(Xtr)), ytr)
for split in ("val", "test"):
    X, K, y, s = feats(split, 3000, seed=7)
    rng = np.random.default_rng(7); idx = rng.choice(len(s), min(3000, len(s)), replace=False)
    sess = s.data.session[idx]
    p = clf.predict(sc.transform(np.sqrt(X)))
    for k, name in enumerate(s.sessions):
        m = sess == k
        print(split, name, int(m.sum()), f"{np.mean(p[m] == y[m]):.3f}")
