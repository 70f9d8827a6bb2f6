"""Stage A: the episode store. Building it from a FALCON tree, reading sessions and episodes back out of it
(binned arrays for the baselines, the sessions of a split, an even subset of episodes), and the env + renderer of
its scene (:class:`StoreEnv`) that every later stage steps and draws.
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


class StoreEnv:
    """The env + renderer of a store's scene as one pytree of params and pure functions (for rollout.py).

    ``params`` = (EnvParams, RenderParams); functions take it first: reset, step_chunk, proprio, observe.
    """

    def __init__(self, dataset: str, pose_map=None, mode: str = "kinematic", camera: str = "front",
                 render_size: int = 256, obs_size: int = 224):
        import jax.numpy as jnp

        from brainvla_jax.envs import core, d1_hand, d2_fingers, render

        self.dataset = dataset
        if dataset == "h1":
            pm = None if pose_map is None else core.PoseMap(scale=jnp.asarray(pose_map[0], jnp.float32),
                                                           offset=jnp.asarray(pose_map[1], jnp.float32))
            ep = d1_hand.make_params(mode=mode, pose_map=pm)
            self.mj_model = d1_hand.mj_model()
        else:
            ep = d2_fingers.make_params(mode=mode)
            self.mj_model = d2_fingers.mj_model()
        self.scene = "d1" if dataset == "h1" else "d2"
        rp = render.scene_render_params(self.scene, camera=camera, height=render_size, width=render_size)
        self.params = (ep, rp)
        self.render_size, self.obs_size = render_size, obs_size
        self._core, self._render = core, render

    def reset(self, p, init):
        return self._core.reset(p[0], init)

    def step_chunk(self, p, state, actions):
        return self._core.step_chunk(p[0], state, actions)

    def proprio(self, p, state):
        return self._core.proprio(p[0], state)

    def observe(self, p, state):
        rgb, _ = self._render.render_state(p[0], p[1], state)
        return self._render.observation_transform(rgb, out_size=self.obs_size)

    def make_init(self, ep: dict):
        from brainvla_jax.envs import d1_hand, d2_fingers

        if self.dataset == "h1":
            return d1_hand.make_init(ep["init_pose"], ep["item_pos"], ep["target_pos"])
        return d2_fingers.make_init(ep["init_pose"], ep["goal"])

    @classmethod
    def for_store(cls, store: EpisodeStore, cfg=None, **kw) -> "StoreEnv":
        """The store's scene; ``cfg`` (a PipelineConfig) sets the render/observation sizes."""
        if cfg is not None:
            kw.setdefault("render_size", cfg.render_size)
            kw.setdefault("obs_size", cfg.obs_size)
        return cls(store.dataset, pose_map=store.pose_map, **kw)


def rollout_meas(dataset: str, meas: dict) -> dict:
    """Rename rollout measurements to the store's names (D2: x [.., 2] -> x_index, x_mrs)."""
    if dataset == "m2" and "x" in meas:
        x = np.asarray(meas["x"])
        return {"x_index": x[..., 0], "x_mrs": x[..., 1]}
    return {k: np.asarray(v) for k, v in meas.items()}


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
