import numpy as np, sys, torch
from brainvla_jax.stages.policy import load_trained_policy, _vla_config
from brainvla_jax.data.episodes import EpisodeStore
from brainvla_jax.data import instructions as instr
from brainvla_jax.config import get_pipeline
from vla_bridge import stages

def stats(name, L):
    L = np.asarray(L, np.float64)
    Ln = L / np.linalg.norm(L, axis=1, keepdims=True)
    S = Ln @ Ln.T
    off = S[~np.eye(len(S), dtype=bool)]
    # nearest neighbor margin: 1 - max off-diagonal cos per row
    nn = np.max(np.where(np.eye(len(S), dtype=bool), -9, S), axis=1)
    print(f"{name}: N={len(S)} offdiag cos mean {off.mean():.3f} min {off.min():.3f} max {off.max():.3f}; "
          f"per-row max off-diag mean {nn.mean():.3f}")
    return S

store = EpisodeStore("/tmp/m1/m2.h5")
pol = load_trained_policy("/tmp/m11/m2/policy", store)
for ds in ("m2", "h1"):
    strs = list(instr.instructions(ds))
    S = stats(f"trained m2 policy embed, {ds}", np.asarray(pol.language_targets(strs)))
    if ds == "m2": np.save("/tmp/m1/S_trained_m2.npy", S)
# fresh random tiny policy
cfg = get_pipeline("tiny-d2")
model, tok = stages.initial_policy(_vla_config(cfg, store), None, torch.device("cpu"))
for ds in ("m2", "h1"):
    strs = list(instr.instructions(ds))
    with torch.no_grad():
        L = model.language_embeddings(tok, strs).numpy()
    S = stats(f"random tiny init embed, {ds}", L)
    np.save(f"/tmp/m1/S_rand_{ds}.npy", S)
    ids = [tok.encode(s.lower(), add_bos=False) for s in strs]
    print("  token counts", [len(i) for i in ids])
