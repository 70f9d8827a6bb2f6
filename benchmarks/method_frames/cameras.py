"""D1's front and workspace cameras side by side (issue 11, session 16), and a stage-B policy's oracle rollouts.

    python benchmarks/method_frames/cameras.py --store runs/qs/h1/episodes.h5 --out docs/img/d1_cameras.png
    python benchmarks/method_frames/cameras.py --store runs/qs/h1/episodes.h5 --policy runs/qs/h1/policy \
        --preset tiny-d1 --out docs/img/d1_oracle_workspace.png   # --camera front: a front-camera policy

Without ``--policy``: the policy's view (the centre crop at the preset's 112 px) of three test episodes at six bins
(trial start, reach, grasp, carry, release), front camera above, workspace camera below. With ``--policy``: the
policy rolled out on the true instruction (the oracle) on six test episodes — the recorded pose (black) against
the rollout's running sum (orange) per dimension, with the item / target distance and the Reach / Carry
tolerances (0.055 / 0.070 m) — and its per-task success rates printed.
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

NAMES = ["tx", "ty", "tz", "roll", "pinch", "scoop", "thumb"]


def frames_figure(store, cfg, out, episodes=(1, 3, 13)):
    import matplotlib.pyplot as plt

    from brainvla_jax import datasets
    from brainvla_jax.envs.sim import FrameRenderer

    ids = store.episode_ids("test")
    cams = ("front", "workspace")
    fig, axs = plt.subplots(len(cams) * len(episodes), 6, figsize=(12, 2.1 * len(cams) * len(episodes)))
    for j, cam in enumerate(cams):
        fr = FrameRenderer(datasets.store_env(store, dataclasses.replace(cfg, camera=cam)), crop=True)
        for i, k in enumerate(episodes):
            e = store.episode(int(ids[k]))
            bins = [0] + [int(s["start"]) + 10 for s in e["segments"] if s["task"] in ("Reach", "Grasp", "Carry",
                                                                                       "Release")][:4] + [int(e["length"]) - 1]
            imgs = np.asarray(fr(e["qpos"][bins], e["mocap_pos"][bins]))
            for c, (b, im) in enumerate(zip(bins, imgs)):
                ax = axs[j * len(episodes) + i, c]
                ax.imshow(im)
                ax.set_xticks([]), ax.set_yticks([])
                ax.set_title(f"{cam}, test ep {k}, bin {b}", fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=80)


def oracle_figure(store, cfg, policy_dir, out, episodes=(1, 3, 5, 13, 16, 20)):
    import matplotlib.pyplot as plt

    from brainvla_jax import datasets
    from brainvla_jax.stages.build import limit_episodes
    from brainvla_jax.stages.rollout import causal_rollout, load_models, score_rollouts

    policy, _, _ = load_models(cfg, store, policy_dir)
    eps = limit_episodes(store, store.episode_ids("test"), cfg.max_test_episodes)
    res = causal_rollout(store, eps, policy, None, None, ("full",), cfg.rollout_batch, False,
                         env=datasets.store_env(store, cfg))
    r = score_rollouts(store.dataset, res, "oracle")["full"]
    print(f"oracle R² {r.r2_mean:.3f}, SR {r.sr_pooled:.3f};", {t: round(v["pooled"], 3) for t, v in r.per_task_sr.items()})
    episodes_, o = res["full"]
    sel = [i for i in episodes if i < len(episodes_)]
    fig, axs = plt.subplots(len(sel), 9, figsize=(20, 1.9 * len(sel)), squeeze=False)
    for row, i in enumerate(sel):
        e = episodes_[i]
        n = int(e["length"])
        pr = e["pose"][:1] + np.concatenate([np.zeros((1, 7)), np.cumsum(np.nan_to_num(o["action"][i, :n]), 0)[:-1]])
        for d in range(7):
            axs[row, d].plot(e["pose"][:, d], "k", lw=1)
            axs[row, d].plot(pr[:, d], "C1", lw=1)
        for c, (key, tol) in enumerate((("d_item", 0.055), ("d_target", 0.070))):
            axs[row, 7 + c].plot(e[f"meas_{key}"], "k", lw=1)
            axs[row, 7 + c].plot(o["meas"][key][i, :n], "C1", lw=1)
            axs[row, 7 + c].axhline(tol, ls=":", lw=0.8)
        for s in e["segments"]:
            for a in axs[row]:
                a.axvline(s["start"], color="0.85", lw=0.5)
        axs[row, 0].set_ylabel(f"test ep {i}", fontsize=8)
    for d, name in enumerate(NAMES + ["d_item (m)", "d_target (m)"]):
        axs[0, d].set_title(name, fontsize=8)
    fig.suptitle(f"oracle rollouts ({cfg.camera} camera): GT black, rollout orange; R² {r.r2_mean:.2f}, "
                 f"SR {r.sr_pooled:.2f}", fontsize=9)
    fig.tight_layout()
    fig.savefig(out, dpi=70)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--policy", default=None)
    ap.add_argument("--preset", default="tiny-d1")
    ap.add_argument("--camera", default=None, help="override the preset's camera (a policy trained on another one)")
    a = ap.parse_args(argv)

    import matplotlib

    matplotlib.use("Agg")
    from brainvla_jax.config import get_pipeline
    from brainvla_jax.data.episodes import EpisodeStore

    cfg = get_pipeline(a.preset)
    if a.camera:
        cfg = dataclasses.replace(cfg, camera=a.camera)
    with EpisodeStore(a.store) as store:
        if a.policy is None:
            frames_figure(store, cfg, a.out)
        else:
            oracle_figure(store, cfg, a.policy, a.out)


if __name__ == "__main__":
    main()
