"""Which inputs does a trained stage-B policy use? (docs/method.md, "The tiny policies ignored their frames")

Teacher-forced MSE of the normalised action chunk on 256 fixed samples of a split (centre-cropped GT frames, GT
proprio, true instruction), then with one input shuffled across the samples: a policy that ignores its frames
gives the same predictions with shuffled frames. Also the instruction-lookup floor (each instruction's mean
target): what a policy that reads only the instruction can reach.

    python benchmarks/method_frames/sensitivity.py STORE.h5 POLICY_DIR PRESET [SPLIT]
"""

import dataclasses
import sys

import numpy as np
import torch

from brainvla_jax.config import get_pipeline
from brainvla_jax.data.episodes import EpisodeStore
from brainvla_jax.stages import policy as ps


def main(store_path, policy_dir, preset, split="train"):
    torch.set_num_threads(1)
    store = EpisodeStore(store_path)
    cfg = dataclasses.replace(get_pipeline(preset), stage_b_pool=0)
    bf = ps.stage_b_batches(store, 64, seed=7, cfg=cfg, split=split, crop=True)
    bs = [bf(i) for i in range(4)]
    policy = ps.load_trained_policy(policy_dir, store)  # its own pixel / proprio / action / prompt helpers
    ims = np.concatenate([b["images"] for b in bs])
    pro = np.concatenate([b["proprio"] for b in bs])
    ins = sum([list(b["instructions"]) for b in bs], [])
    target = policy.normalize_actions(np.concatenate([b["actions"] for b in bs])).cpu().numpy()
    perm = np.random.default_rng(0).permutation(len(ins))

    @torch.no_grad()
    def run(im, pr, it):  # the normalised chunk as the model outputs it (predict() would unnormalise it)
        out = []
        for i in range(0, len(it), 32):
            out.append(policy.model(policy.pixels(im[i:i + 32]), policy.instruction_prompts(it[i:i + 32]),
                                    policy.normalize_proprio(pr[i:i + 32]), None).float().cpu().numpy())
        return np.concatenate(out)

    base = run(ims, pro, ins)
    rows = {"true inputs": base, "frames shuffled": run(ims[perm], pro, ins),
            "proprio shuffled": run(ims, pro[perm], ins), "instruction shuffled": run(ims, pro, [ins[j] for j in perm])}
    lookup = np.zeros_like(target)
    for s in set(ins):
        m = np.array([x == s for x in ins])
        lookup[m] = target[m].mean(0)
    rows["instruction lookup (floor)"] = lookup
    print(f"split {split}, {len(ins)} samples; MSE (normalised) | mean change vs true inputs | per dimension")
    for k, p in rows.items():
        print(f"{k:28s} {((p - target) ** 2).mean():.4f} | {((p - base) ** 2).mean():.4f} |",
              np.round(((p - target) ** 2).mean((0, 1)), 4).tolist())
    print(f"{'predict the mean':28s} {((target - target.mean((0, 1))) ** 2).mean():.4f}")


if __name__ == "__main__":
    main(*sys.argv[1:])
