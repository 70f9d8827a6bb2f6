"""BrainVLA as a FALCON ``BCIDecoder``: streamed bins → causal 1 s spike window → encoder → VLA → chunk → MJX.

The decoder keeps its own scene (``envs.make_env``: the MJX env + renderer of the dataset) and runs the
causal rollout's own per-query pieces (:func:`brainvla_jax.rollout.make_policy_rollout`'s jitted ``reset``,
``observe`` and ``execute``) on a one-query :class:`~brainvla_jax.rollout.EpisodeBatch` per call:

- every bin, the served counts are appended to the last 50 bins of history (zeros before the stream start);
- at bins 0, 8, 16, … since ``reset`` it rebuilds the causal window ``[bin_end − 1 s, bin_end)`` as spikes
  (:func:`brainvla_jax.streaming.spread_spikes`: c spikes of a bin evenly spaced inside it, ours), renders
  the *simulated* state, asks the policy for an 8-step chunk and integrates the whole chunk in the env;
- ``predict`` returns the chunk's action for the current bin (non-finite actions as the zeros the env
  executed, ours: FALCON's R² cannot score NaN).

That is the batched causal rollout bin by bin (tests/test_falcon_decoders.py checks the two agree on an
episode). FALCON streams whole sessions with no trial starts (H1 and M2 are "continual"), so the scene starts
from the bundle's initial state (ours: the median training initial pose; D1 item / target of the first
training episode) and runs on across trials: with no recorded state, the decoder never sees the true scene.

The bundle (:meth:`BrainVLADecoder.save`): ``decoder.json`` (kind, dataset, encoder config, scene config,
preset name for the record, initial state, max spikes), ``encoder.safetensors`` (the spike encoder's
parameters), ``policy/`` (the stage B policy in OpenVLA-OFT's layout, with its ``dataset_statistics.json``:
the proprio / action normalisation of the training sessions). Neural input needs no normalisation statistics
(spike tokens).
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from vla_bridge.falcon import _task  # first: it fails with the fix when falcon-challenge is missing

from falcon_challenge.config import FalconConfig  # noqa: E402
from falcon_challenge.interface import BCIDecoder  # noqa: E402

from brainvla_jax import bundles, streaming  # noqa: E402

KIND = "brainvla"


def _scene_env(scene: dict):
    from brainvla_jax import datasets, envs

    pm = scene.get("pose_map")
    pm = None if pm is None else (np.asarray(pm[0], np.float32), np.asarray(pm[1], np.float32))
    return envs.make_env(datasets.get_dataset(scene["dataset"]).scene, pose_map=pm,
                         mode=scene.get("mode", "kinematic"), camera=scene.get("camera", "front"),
                         render_size=int(scene["render_size"]), obs_size=int(scene["obs_size"]))


def _default_init(store) -> dict:
    """(ours) The scene's starting state for a stream: median training initial pose; D1 item / target of the
    first training episode, D2 goal of the first training episode."""
    eps = store.episode_ids("train")
    if len(eps) == 0:
        eps = store.episode_ids()
    first = store.episode(int(eps[0]))
    poses = np.stack([store.episode(int(k))["init_pose"] for k in eps])
    return {"init_pose": np.median(poses, axis=0).astype(np.float32).tolist(),
            "item_pos": np.asarray(first["item_pos"], np.float32).tolist(),
            "target_pos": np.asarray(first["target_pos"], np.float32).tolist(),
            "goal": np.asarray(first["goal"], np.float32).tolist()}


class BrainVLADecoder(BCIDecoder):
    """The brain-conditioned VLA, streamed. Build with :meth:`from_runs` or :meth:`from_pretrained`."""

    def __init__(self, policy, encoder, enc_params, enc_rest, scene: dict, init: dict, n_units: int,
                 batch_size: int = 1, policy_dir: str | Path | None = None, preset: str | None = None,
                 chunk: int = 8, max_spikes: int = 64):
        from brainvla_jax import rollout

        dataset = scene["dataset"]
        super().__init__(FalconConfig(task=_task(dataset)), batch_size)
        self.dataset, self.scene, self.init, self.n_units = dataset, dict(scene), dict(init), int(n_units)
        self.policy, self.policy_dir, self.preset, self.chunk = policy, policy_dir, preset, int(chunk)
        self.encoder, self.enc_params, self.enc_rest = encoder, enc_params, enc_rest
        self.env = _scene_env(scene)
        self.max_spikes = rollout.bucket(int(max_spikes), 64)
        self._rollouts: dict[int, Any] = {}
        self.reset([""] * batch_size)

    # ---------------------------------------------------------------------------------------------- pieces

    def _encode_fn(self):
        from flax import nnx

        gd = self.encoder

        def encode(params, unit, time, typ, mask):
            p, rest = params
            return nnx.merge(gd, p, rest)(unit, time, typ, mask)

        return encode

    def _run(self):
        """The rollout's jitted pieces for the current token budget (one compile per ``max_spikes``)."""
        from brainvla_jax import rollout

        if self.max_spikes not in self._rollouts:
            spec = rollout.RolloutSpec(env=self.env, n_units=self.n_units, max_spikes=self.max_spikes,
                                       chunk=self.chunk)
            self._rollouts[self.max_spikes] = rollout.make_policy_rollout(spec, self._encode_fn())
        return self._rollouts[self.max_spikes]

    def _init_batch(self, init: dict | None, B: int):
        import jax

        if init is None:
            one = self.env.make_init({k: np.asarray(v, np.float32) for k, v in self.init.items()})
            inits = [one] * B
        else:
            inits = list(init) if isinstance(init, (list, tuple)) else [init] * B
            if len(inits) != B:
                raise ValueError(f"reset(init=...): {len(inits)} initial states for {B} streams.")
        return jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *inits)

    # ---------------------------------------------------------------------------------------------- FALCON

    def reset(self, dataset_tags: Sequence[str] = ("",), init=None):
        """Start ``len(dataset_tags)`` streams: empty spike history, the scene at its initial state.

        init: optional env init pytree (``env.make_init(episode)``), one for all streams or a list with one
        per stream (e.g. to start from a recorded episode's state); default the bundle's initial state.
        """
        import jax

        B = len(dataset_tags)
        self._init = self._init_batch(init, B)
        dev = jax.devices()[0]
        self._state = self._run().reset(self.env.params, jax.device_put(self._init, dev))
        self._hist = np.zeros((B, streaming.WINDOW_BINS, self.n_units))
        self._k = 0
        self._actions = np.zeros((B, self.chunk, 7 if self.dataset == "h1" else 2), np.float32)

    def on_done(self, dones):
        return None

    def _query(self):
        import jax
        import jax.numpy as jnp

        from brainvla_jax import rollout

        B, W = self._hist.shape[0], streaming.WINDOW_BINS
        # window-relative times, offset by 1 s as pack_episodes' time base (window [1 s, 2 s), query at 2 s)
        be = 1.0 + (np.arange(W) + 1) * streaming.BIN
        spikes = [streaming.spread_spikes(self._hist[b], be) for b in range(B)]
        need = max(len(t) for t, _ in spikes)
        if need > self.max_spikes:
            self.max_spikes = rollout.bucket(need, 64)
        S = rollout.bucket(max(need, 1) + 1)
        st = np.full((B, S), np.inf, np.float32)
        su = np.zeros((B, S), np.int32)
        for b, (t, u) in enumerate(spikes):
            st[b, :len(t)], su[b, :len(u)] = t, u
        batch = rollout.EpisodeBatch(
            init=self._init, length=np.full(B, self.chunk, np.int32),
            t_end=np.full((B, 1), 1.0 + W * streaming.BIN, np.float32), spike_times=st, spike_units=su,
            n_spikes=np.array([len(t) for t, _ in spikes], np.int32), flags=np.ones((B, 3), np.float32),
            instruction_ids=np.zeros((B, 1), np.int32))
        batch = rollout.shard_batch(batch, None)
        run, q = self._run(), jnp.int32(0)
        obs = run.observe((self.enc_params, self.enc_rest), self.env.params, batch, self._state, q)
        chunk = jnp.asarray(self.policy.infer(obs), jnp.float32)
        self._state, out = run.execute(self.env.params, batch, self._state, chunk, q)
        a = np.asarray(jax.device_get(out["action"]), np.float32)
        self._actions = np.where(np.isfinite(a), a, 0.0).astype(np.float32)

    def predict(self, neural_observations: np.ndarray) -> np.ndarray:
        """Counts of one bin ``[B, N]`` (or ``[N]`` for one stream) → velocity ``[B, D]`` for that bin."""
        c = streaming._as_batch(neural_observations, self.n_units, "BrainVLADecoder.predict")
        if c.shape[0] != self._hist.shape[0]:
            raise ValueError(f"got {c.shape[0]} streams after reset() for {self._hist.shape[0]}: call "
                             f"reset(dataset_tags) with one tag per stream first.")
        self._hist = np.concatenate([self._hist[:, 1:], c[:, None]], axis=1)
        j = self._k % self.chunk
        if j == 0:
            self._query()
        self._k += 1
        return self._actions[:, j].copy()

    def decode(self, counts) -> np.ndarray:
        """Stream one session ``[T, N]`` from a reset (the bundle's initial state); ``[T, D]``."""
        c = np.asarray(counts)
        self.reset([""])
        return np.stack([self.predict(c[t][None])[0] for t in range(c.shape[0])])

    # ---------------------------------------------------------------------------------------------- bundles

    @classmethod
    def from_runs(cls, store_path, policy_dir, encoder_dir=None, preset: str | None = None,
                  batch_size: int = 1, conditioning: str = "neural") -> "BrainVLADecoder":
        """A decoder from our run directories: the store (scene, pose map, statistics, initial state), the stage B
        policy and the stage C encoder (``encoder_dir=None``: a freshly initialised encoder of the right width,
        for plumbing tests only — it decodes nothing)."""
        from flax import nnx

        from brainvla_jax import datasets
        from brainvla_jax.config import get_pipeline
        from brainvla_jax.stages import encoder as encoder_stage
        from brainvla_jax.stages.policy import check_camera
        from brainvla_jax.data.episodes import EpisodeStore
        from vla_bridge import stages

        store = EpisodeStore(store_path)
        try:
            name = preset or {"h1": "debug", "m2": "debug-d2"}[store.dataset]
            cfg = get_pipeline(name)
            check_camera(cfg, policy_dir, "the FALCON BrainVLA bundle")  # its scene renders cfg.camera
            policy = stages.load_frozen_policy(policy_dir, store.stats, datasets.get_dataset(store.dataset).instructions,
                                               conditioning)
            out_dim = policy.cfg.hidden_size
            if encoder_dir is not None:
                cfg.require_raw_spikes("the FALCON streaming BrainVLA decoder")
                encode_fn, params = encoder_stage.load_encoder(encoder_dir, cfg, store)
                del encode_fn
                state, ecfg = encoder_stage._encoder_state(cfg, store, out_dim, 1e-3)
                model = nnx.merge(state.graphdef, params, state.frozen)
                enc = model.encoder
            else:
                state, ecfg = encoder_stage._encoder_state(cfg, store, out_dim, 1e-3)
                enc = state.model().encoder
            gd, p, rest = nnx.split(enc, nnx.Param, ...)
            scene = dict(dataset=store.dataset, render_size=cfg.render_size, obs_size=cfg.obs_size, camera=cfg.camera,
                         mode="kinematic", pose_map=[np.asarray(x).tolist() for x in store.pose_map])
            init = _default_init(store)
            n_units = store.n_units
            stats = store.stats
        finally:
            store.close()
        d = Path(policy_dir)
        d = d / "final" if (d / "final").exists() else d
        dec = cls(policy, gd, p, rest, scene, init, n_units, batch_size=batch_size, policy_dir=d, preset=name)
        dec.encoder_config, dec._stats = ecfg, stats
        return dec

    def save(self, d: str | Path) -> Path:
        """Write the self-describing bundle (see the module docstring) to ``d``."""
        d = Path(d)
        if self.policy_dir is None:
            raise ValueError("this decoder has no policy directory to copy (build it with from_runs or "
                             "from_pretrained).")
        d.mkdir(parents=True, exist_ok=True)
        if (d / "policy").exists():
            shutil.rmtree(d / "policy")
        shutil.copytree(Path(self.policy_dir).resolve(), d / "policy", symlinks=False,
                        ignore=shutil.ignore_patterns("trainer_state*"))  # optimizer state: not needed to decode
        if not (d / "policy" / "dataset_statistics.json").exists():
            from vla_bridge import checkpoint as vck

            vck.save_dataset_statistics(d / "policy", self._stats)
        bundles.save_arrays(d / "encoder.safetensors", {f"params{k}": v for k, v in
                                                           bundles.tree_arrays(self.enc_params).items()})
        meta = dict(kind=KIND, dataset=self.dataset, n_units=self.n_units, out_dim=7 if self.dataset == "h1" else 2,
                    encoder=dataclasses.asdict(self.encoder_config), scene=self.scene, init=self.init,
                    preset=self.preset, chunk=self.chunk, max_spikes=self.max_spikes,
                    conditioning=getattr(self.policy, "conditioning", "neural"),
                    spike_times_within_bin="evenly spaced: bin start + (j + 0.5) * bin / count (ours)",
                    normalisation="policy/dataset_statistics.json: proprio / action bounds of the training sessions")
        (d / "decoder.json").write_text(json.dumps(meta, indent=1, sort_keys=True))
        return d

    @classmethod
    def from_pretrained(cls, d: str | Path, batch_size: int = 1) -> "BrainVLADecoder":
        """Load a bundle written by :meth:`save`: no store and no preset name needed."""
        from flax import nnx

        from brainvla_jax.encoder.model import SpikeEncoder
        from vla_bridge import checkpoint as vck
        from vla_bridge import stages

        d = Path(d)
        meta = bundles.read_meta(d)
        if meta.get("kind") != KIND:
            raise ValueError(f"{d}: a {meta.get('kind')!r} bundle, not a BrainVLA one; load it with "
                             "vla_bridge.falcon.load_decoder.")
        ecfg = bundles.encoder_config_from_dict(meta["encoder"])
        gd, p, rest = nnx.split(SpikeEncoder(ecfg, nnx.Rngs(0)), nnx.Param, ...)
        p = bundles.restore_tree(p, {k[len("params"):]: v for k, v in
                                        bundles.load_arrays(d / "encoder.safetensors").items()}, f"{d} (encoder)")
        stats = vck.load_dataset_statistics(d / "policy" / "dataset_statistics.json")
        scene_name = {"h1": "d1", "m2": "d2"}[meta["dataset"]]
        policy = stages.load_frozen_policy(d / "policy", stats, scene_name, meta.get("conditioning", "neural"))
        dec = cls(policy, gd, p, rest, meta["scene"], meta["init"], meta["n_units"], batch_size=batch_size,
                  policy_dir=d / "policy", preset=meta.get("preset"), chunk=int(meta.get("chunk", 8)),
                  max_spikes=int(meta.get("max_spikes", 64)))
        dec.encoder_config = ecfg
        return dec
