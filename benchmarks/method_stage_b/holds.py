"""Where a D1 rollout's R² goes in the holds (issue 11, session 19): roll a stage-B policy (the oracle, or BrainVLA
with ``--encoder``) out on the test episodes, report its R² overall, on the instructed bins only and with its hold
actions zeroed post hoc, each hold's share of the residual per dimension, and plot tx of twelve episodes (recorded
against rolled out, segment boundaries in grey).

    python benchmarks/method_stage_b/holds.py --store runs/quickstart/h1/episodes.h5 \
        --policy runs/quickstart/h1/policy [--encoder runs/quickstart/h1/encoder] --out /tmp/holds

The holds are the bins of an episode that no task instruction covers (``bin_instruction_id`` −1: each trial's
Intertrial and Presentation); ``PipelineConfig.stage_b_holds`` trains stage B on them (docs/method.md).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def hold_report(episodes: list[dict], actions: np.ndarray) -> dict:
    """R² of rolled-out ``actions`` [E, T, A] against the episodes' recorded ones on their scored bins: all, the
    instructed bins only, the holds' predictions set to zero; the holds' share of the bins and of the residual."""
    from brainvla_jax import metrics
    from brainvla_jax.evaluate import _r2_per_dim

    ys, ps, hs = [], [], []
    for i, e in enumerate(episodes):
        n, m = int(e["length"]), np.asarray(e["eval_mask"], bool)
        ys.append(np.asarray(e["action"], np.float64)[m])
        ps.append(np.asarray(actions[i, :n], np.float64)[m])
        hs.append(np.asarray(e["bin_instruction_id"])[m] < 0)
    y, p, h = map(np.concatenate, (ys, ps, hs))
    zeroed = np.where(h[:, None], 0.0, p)
    r2 = lambda a, b: float(metrics.r2_variance_weighted(a, b))  # noqa: E731
    res = ((y - p) ** 2).sum(0)
    return dict(hold_share=float(h.mean()), r2=r2(y, p), r2_instructed=r2(y[~h], p[~h]), r2_holds_zeroed=r2(y, zeroed),
                per_dim_r2=_r2_per_dim(y, p), per_dim_r2_holds_zeroed=_r2_per_dim(y, zeroed),
                hold_residual_share=(((y[h] - p[h]) ** 2).sum(0) / np.maximum(res, 1e-12)).tolist())


def plot_tx(episodes: list[dict], actions: np.ndarray, path: Path, n: int = 12) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(3, 4, figsize=(20, 9))
    for ax, i in zip(axs.ravel(), range(min(n, len(episodes)))):
        e = episodes[i]
        T, pose = int(e["length"]), np.asarray(e["pose"])
        ax.plot(pose[:, 0], "k", label="recorded tx")
        ax.plot(pose[0, 0] + np.concatenate([[0.0], np.cumsum(actions[i, :T - 1, 0])]), "C1", label="rollout tx")
        for t in np.flatnonzero(np.diff(np.asarray(e["bin_instruction_id"])) != 0):
            ax.axvline(t + 1, color="0.8", lw=0.5)
        ax.set_title(f"{e['session']} trial {e['trial']}")
    axs.ravel()[0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=60)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--store", required=True)
    ap.add_argument("--policy", required=True)
    ap.add_argument("--encoder", default=None)
    ap.add_argument("--preset", default="tiny-d1")
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)

    from brainvla_jax import datasets
    from brainvla_jax.config import get_pipeline
    from brainvla_jax.data.episodes import EpisodeStore
    from brainvla_jax.stages import rollout as R
    from brainvla_jax.stages.build import limit_episodes

    cfg, out = get_pipeline(a.preset), Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    with EpisodeStore(a.store) as store:
        policy, encode, params = R.load_models(cfg, store, a.policy, a.encoder)
        eps = limit_episodes(store, store.episode_ids("test"), cfg.max_test_episodes)
        episodes, o = R.causal_rollout(store, eps, policy, encode, params, ("full",), cfg.rollout_batch, False,
                                       env=datasets.store_env(store, cfg), spike_norm_s=cfg.spike_norm_s)["full"]
    rep = dict(policy=str(a.policy), encoder=a.encoder, empty_holds=bool(policy.empty_holds),
               **hold_report(episodes, o["action"]))
    (out / "holds.json").write_text(json.dumps(rep, indent=1) + "\n")
    plot_tx(episodes, o["action"], out / "tx_trajectories.png")
    print(json.dumps({k: (np.round(v, 3).tolist() if isinstance(v, (list, float)) else v) for k, v in rep.items()}))


if __name__ == "__main__":
    main()
