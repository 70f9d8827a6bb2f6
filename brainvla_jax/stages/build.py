"""Stage A: the episode store. Building it from a FALCON tree, reading sessions and episodes back out of it
(binned arrays for the baselines, the sessions of a split, an even subset of episodes). The env + renderer of a
store's scene is ``datasets.store_env(store, cfg)`` (a typed ``envs.Env``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from brainvla_jax.data.episodes import EpisodeStore


def load_split_recordings(data: str | Path, dataset: str, progress: bool = True) -> dict[str, list]:
    """discover() + load_recording() for the paper's train / val / test split of ``dataset``."""
    from brainvla_jax.data import falcon, splits

    sp = splits.discover(data, dataset)
    out = {}
    for name in ("train", "val", "test"):
        paths = getattr(sp, name)
        out[name] = [falcon.load_recording(p) for p in paths]
    return out


def build_store(data: str | Path, dataset: str, out: str | Path, progress: bool = True, force: bool = False) -> Path:
    """`brainvla build`: FALCON tree -> episode store (+ dataset_statistics.json merged beside it)."""
    from brainvla_jax import outputs
    from brainvla_jax.data import episodes

    out = episodes.check_output_path(out, force)
    with outputs.exclusive(out, "episode store"):  # a concurrent build of the same store fails before reading
        recs = load_split_recordings(data, dataset, progress)
        return episodes.build_from_recordings(recs, out, dataset=dataset, progress=progress, force=force)


def session_arrays(store: EpisodeStore, session: str) -> dict:
    """Binned counts [T, N] of a whole session, GT velocity [T, D] (NaN outside episodes) and the training
    mask (eval-mask bins inside episodes)."""
    from brainvla_jax.data import falcon

    sp = store.session_spikes(session)
    counts = falcon.bin_spikes(sp.spike_times, sp.spike_units, store.n_units, sp.bin_end)
    T = len(sp.bin_end)
    eps = store.episode_ids(session=session)
    D = store.episode(int(eps[0]))["action"].shape[1] if len(eps) else 1
    vel = np.full((T, D), np.nan, np.float32)
    mask = np.zeros(T, bool)
    for k in eps:
        e = store.episode(int(k))
        a, b = int(e["start_bin"]), int(e["stop_bin"])
        vel[a:b] = e["action"]
        mask[a:b] = e["eval_mask"]
    return dict(counts=counts, velocity=vel, mask=mask, episodes=eps)


def _episode_sessions(store: EpisodeStore, eps: np.ndarray) -> np.ndarray:
    col = store.column("episodes", "session")
    return np.array([col[int(k)].decode() for k in eps], dtype=object)


def sessions_of(store: EpisodeStore, split: str) -> list[str]:
    return sorted(set(_episode_sessions(store, store.episode_ids(split))))


def limit_episodes(store: EpisodeStore, eps: np.ndarray, max_n: int | None) -> np.ndarray:
    """At most ``max_n`` episodes, spread evenly over the sessions (keeps every session represented)."""
    if max_n is None or len(eps) <= max_n:
        return eps
    sess = _episode_sessions(store, eps)
    picks, names = [], sorted(set(sess))
    per = max(1, max_n // len(names))
    for s in names:
        picks.extend(eps[sess == s][:per])
    return np.array(sorted(picks[:max(max_n, len(names))]))


def _episode_segments(store: EpisodeStore, arrays: dict) -> dict[str, list[tuple[int, int]]]:
    """{session: [(start_bin, stop_bin)] of its episodes} (trial bounds: unlabelled structure)."""
    starts, stops = store.column("episodes", "start_bin"), store.column("episodes", "stop_bin")
    return {s: [(int(starts[k]), int(stops[k])) for k in a["episodes"]] for s, a in arrays.items()}
