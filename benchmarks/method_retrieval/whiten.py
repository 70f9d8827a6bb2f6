import numpy as np
def whiten(T, eps=1e-3):
    """ZCA over the instruction table: centre, then scale every principal direction of the table to unit
    variance (eps relative to the largest eigenvalue keeps null directions at 0)."""
    X = T - T.mean(0)
    U, s, Vt = np.linalg.svd(X, full_matrices=False)
    keep = s > eps * s[0]
    return (U[:, keep] * np.sqrt(len(T))) @ Vt[keep]  # = X V diag(1/s) V^T * sqrt(N)
for ds in ("m2", "h1"):
    d = dict(np.load(f"/tmp/m1/targets_{ds}.npz"))
    d["raww"] = whiten(d["raw"]).astype(np.float32); d["ctxw"] = whiten(d["ctx"]).astype(np.float32)
    for k in ("raww", "ctxw"):
        T = d[k]; Tn = T / np.linalg.norm(T, axis=1, keepdims=True); S = Tn @ Tn.T
        nn = np.max(np.where(np.eye(len(S), dtype=bool), -9, S), axis=1)
        print(ds, k, f"nearest-other cos mean {nn.mean():.3f} max {nn.max():.3f}")
    np.savez(f"/tmp/m1/targets_{ds}.npz", **d)
