"""Language-target tables per dataset: raw (paper: masked mean of token embeddings), centred (ours), ortho
(control: random orthonormal per instruction), ctx / ctxc (ours: masked mean of the LLM's last hidden layer over
the instruction tokens, raw / centred). m2 from the trained stage-B policy; h1 from a seed-0 random tiny VLA."""
import numpy as np, torch
from brainvla_jax.data.episodes import EpisodeStore
from brainvla_jax.data import instructions as instr
from brainvla_jax.config import get_pipeline
from brainvla_jax.stages.policy import load_trained_policy, _vla_config
from vla_bridge import stages

def ctx_embed(model, tok, strs):
    bb = model.backbone
    out = []
    with torch.no_grad():
        for s in strs:
            ids = [tok.bos_id] + tok.encode(s.lower(), add_bos=False)
            x = bb.embed_tokens(torch.tensor([ids]))
            h = bb.decoder_hidden(x, None)
            out.append(h[0, 1:].float().mean(0).numpy())
    return np.stack(out)

def report(name, T):
    Tn = T / np.linalg.norm(T, axis=1, keepdims=True); S = Tn @ Tn.T
    nn = np.max(np.where(np.eye(len(S), dtype=bool), -9, S), axis=1)
    print(f"{name:30s} off-diag cos mean {S[~np.eye(len(S),dtype=bool)].mean():+.3f}  nearest-other cos mean {nn.mean():.3f} max {nn.max():.4f}")

for ds in ("m2", "h1"):
    store = EpisodeStore(f"/tmp/m1/{ds}.h5")
    strs = list(instr.instructions(ds))
    if ds == "m2":
        pol = load_trained_policy("/tmp/m11/m2/policy", store); model, tok = pol.model, pol.tokenizer
    else:
        model, tok = stages.initial_policy(_vla_config(get_pipeline("tiny-d1"), store), None, torch.device("cpu"))
    with torch.no_grad():
        raw = model.language_embeddings(tok, strs).float().numpy()
    ctx = ctx_embed(model, tok, strs)
    rng = np.random.default_rng(0)
    q, _ = np.linalg.qr(rng.standard_normal((raw.shape[1], len(strs))))
    tabs = dict(raw=raw, centred=raw - raw.mean(0), ortho=q.T.astype(np.float32), ctx=ctx, ctxc=ctx - ctx.mean(0))
    for k, v in tabs.items(): report(f"{ds} {k}", v)
    np.savez(f"/tmp/m1/targets_{ds}.npz", **tabs)
