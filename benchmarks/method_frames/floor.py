"""How much can the frames add to a stage-B policy at most? (docs/method.md, "The tiny policies ignored their
frames")

Gradient-boosted trees (sklearn) regress the normalised action chunk from (instruction one-hot, proprio) and from
(instruction, proprio, item/target positions = what the frames show) on 8,000 training samples; MSE on 3,000
validation samples. The gap is what vision can add beyond the timing ambiguity no policy can resolve.

    python benchmarks/method_frames/floor.py STORE.h5
"""

import sys

import numpy as np
from sklearn.ensemble import HistGradientBoostingRegressor

from brainvla_jax.data.episodes import EpisodeStore
from brainvla_jax.data.samples import StoreSampler


def samples(store, split, n, seed):
    entry = store.stats[next(iter(store.stats))] if "action" not in store.stats else store.stats
    q01, q99 = np.array(entry["action"]["q01"]), np.array(entry["action"]["q99"])
    s = StoreSampler(store, split, 1)
    idx = np.sort(np.random.default_rng(seed).choice(len(s), min(n, len(s)), replace=False))
    a = s.arrays(idx, ("pose", "chunk", "instruction_id", "mocap_pos"))
    y = np.clip(2 * (a["chunk"] - q01) / (q99 - q01) - 1, -1, 1).reshape(len(idx), -1)
    base = np.concatenate([np.eye(32)[a["instruction_id"]], a["pose"]], 1)
    return base, np.concatenate([base, a["mocap_pos"].reshape(len(idx), -1)], 1), y


def main(store_path):
    store = EpisodeStore(store_path)
    tb, tf, ty = samples(store, "train", 8000, 0)
    vb, vf, vy = samples(store, "val", 3000, 1)

    def fit(xt, xv):
        pred = np.stack([HistGradientBoostingRegressor(max_iter=200).fit(xt, ty[:, j]).predict(xv)
                         for j in range(ty.shape[1])], 1)
        return ((pred - vy) ** 2).mean()

    lookup = np.zeros_like(vy)
    for i in range(32):
        mt, mv = tb[:, i] > 0, vb[:, i] > 0
        if mt.any():
            lookup[mv] = ty[mt].mean(0)
    print(f"validation MSE: predict the mean {((vy - ty.mean(0)) ** 2).mean():.4f}; instruction lookup "
          f"{((lookup - vy) ** 2).mean():.4f}; trees on instruction + proprio {fit(tb, vb):.4f}; "
          f"+ item/target positions {fit(tf, vf):.4f}")


if __name__ == "__main__":
    main(sys.argv[1])
