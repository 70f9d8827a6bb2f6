"""The rollout the product runs (``stages.rollout.causal_rollout`` -> ``rollout.make_policy_rollout``, the host-called
policy path), checked against an independent per-episode reference loop:

- closed-loop causality: the same pure-JAX policy through the production path equals the reference rollout,
  spikes after query k change nothing up to query k, and frames / proprio follow the simulated state;
- each of the 7 modality rows reaches the policy's input as a white image / zero proprio / zero latents
  exactly where the row says (a recording stub policy observes it);
- sharded over 8 fake CPU devices = unsharded, and a second batch of the same shapes compiles nothing.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from brainvla_jax import rollout
from brainvla_jax import datasets
from brainvla_jax.stages import rollout as rollout_stage
from brainvla_jax.data import windows
from brainvla_jax.data.episodes import EpisodeStore
from brainvla_jax.policy import MODALITIES, Observation

RENDER, OBS = 64, 56  # small frames: the protocol is tested, not image quality


def _setup(path, ids):
    store = EpisodeStore(path)
    env = datasets.store_env(store, render_size=RENDER, obs_size=OBS)
    eps = [store.episode(int(k)) for k in ids]
    # the synthetic spikes lie on a 1 ms grid that meets the 20 ms bin edges, where float32 (on device) and
    # float64 (host reference) may disagree on window membership (windows.window_tokens_jax): move them
    # 0.3 ms off the grid so the reference is exact
    spikes = {s: dataclasses.replace(sp, spike_times=sp.spike_times + 3e-4)
              for s, sp in ((s, store.session_spikes(s)) for s in {e["session"] for e in eps})}
    return store, env, eps, spikes


def _encode(params, unit, time, typ, mask):
    """Stand-in encoder: 1 + mean spike time in the window (permutation invariant: token order is free)."""
    m = (mask & (typ == windows.SPIKE)).astype(jnp.float32)
    v = (time * m).sum(-1) / jnp.maximum(m.sum(-1), 1.0) + 0.1 * m.sum(-1) / 64.0
    return (1.0 + jnp.broadcast_to(v[:, None, None], (unit.shape[0], 38, 4))) * params


def _apply(obs: Observation):
    """Pure-JAX D2 policy whose chunk depends on the image, the proprio and the latents (and moves the scene)."""
    img = obs.image.astype(jnp.float32).mean(axis=(1, 2, 3)) / 255.0
    lat = obs.latents.mean(axis=(1, 2))
    x = 3.0 * (obs.proprio - 0.5) + 0.5 * img[:, None] + 2.0 * (lat[:, None] - 1.5)
    base = 0.03 * jnp.tanh(x) * jnp.array([1.0, -1.0])
    return jnp.broadcast_to(base[:, None, :], (obs.proprio.shape[0], 8, 2))


class _HostPolicy:
    """The pure-JAX policy behind the host ``infer`` protocol; records what it was given."""

    chunk, action_dim = 8, 2

    def __init__(self):
        self.seen = []
        self._f = jax.jit(_apply)

    def infer(self, obs):
        self.devices = len(obs.image.sharding.device_set)
        self.seen.append(jax.tree.map(np.asarray, obs))
        return self._f(obs)


def _reference(env, ep, sp, n_units, enc_params, n_queries):
    """Independent reference: one episode, a Python loop over queries, host (numpy) tokenisation of the causal
    window [bin_end[k] - 1 s, bin_end[k]) from the session's absolute spike times."""
    reset = jax.jit(env.reset)
    observe = jax.jit(lambda p, s: (env.observe(p, s), env.proprio(p, s)))
    step = jax.jit(env.step_chunk)
    apply = jax.jit(_apply)
    state = reset(env.params, jax.tree.map(jnp.asarray, env.make_init(ep)))
    start = int(ep["start_bin"])
    acts, xs, frames = [], [], []
    for q in range(n_queries):
        img, prop = observe(env.params, state)
        k = start + 8 * q
        tok = windows.tokenize_windows(sp.spike_times, sp.spike_units, n_units, np.array([sp.bin_end[k]]))
        lat = _encode(enc_params, *(jnp.asarray(a) for a in (tok.unit, tok.time, tok.type, tok.mask)))
        chunk = apply(Observation(image=img[None], proprio=prop[None], latents=lat))
        state, meas = step(env.params, state, chunk[0])
        acts.append(np.asarray(chunk[0])); xs.append(np.asarray(meas["x"])); frames.append(np.asarray(img))
    return np.concatenate(acts), np.concatenate(xs), frames


def _d2_ids(store, n, min_len=40):
    """The first n D2 episodes long enough for several queries and late enough for spikes before them."""
    ids = [k for k in range(len(store)) if int(store.episode(k)["length"]) >= min_len]
    if len(ids) < n:
        raise ValueError(f"debug store: expected >= {n} episodes of >= {min_len} bins, got {len(ids)}")
    return ids[:n]


@pytest.fixture(scope="module")
def d2(debug_stores):
    with EpisodeStore(debug_stores["m2"]) as s:
        ids = _d2_ids(s, 4)
    store, env, eps, spikes = _setup(debug_stores["m2"], ids)
    batch, maxsp = rollout.pack_episodes(eps, spikes, env.make_init)
    spec = rollout.RolloutSpec(env=env, n_units=store.n_units, max_spikes=maxsp)
    return dict(store=store, env=env, eps=eps, spikes=spikes, batch=batch, spec=spec, ids=ids)


def test_production_rollout_equals_independent_reference_and_is_closed_loop(d2):
    env, eps, spikes, batch, spec = d2["env"], d2["eps"], d2["spikes"], d2["batch"], d2["spec"]
    enc_params = jnp.float32(1.0)
    pol = _HostPolicy()
    out = rollout.make_policy_rollout(spec, _encode)(pol, enc_params, env.params, rollout.shard_batch(batch, None))
    act, x = np.asarray(out["action"]), np.asarray(out["meas"]["x"])
    # the pure-JAX scan rollout (make_jax_rollout) runs the same policy to the same actions
    jfn = rollout.make_jax_rollout(spec, _encode, lambda p, obs, q: _apply(obs))
    np.testing.assert_allclose(np.asarray(jfn(enc_params, None, env.params, rollout.shard_batch(batch, None))["action"]),
                               act, rtol=1e-5, atol=1e-7)
    for i, e in enumerate(eps[:2]):
        n = int(e["length"])
        nq = -(-n // 8)
        ra, rx, frames = _reference(env, e, spikes[e["session"]], d2["store"].n_units, enc_params, nq)
        np.testing.assert_allclose(act[i, :n], ra[:n], rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(x[i, :n], rx[:n], atol=1e-6)
        # the policy moved the scene, and every query observed the moved scene: the proprio it received at
        # query q is the state after the previous chunk; the frames differ between queries
        prop_seen = np.stack([s.proprio[i] for s in pol.seen[:nq]])
        np.testing.assert_allclose(prop_seen[1:], x[i, 7:8 * (nq - 1):8], atol=1e-6)
        assert np.abs(prop_seen[-1] - prop_seen[0]).max() > 0.02
        imgs = [s.image[i] for s in pol.seen[:nq]]
        assert all(not np.array_equal(imgs[q], imgs[q + 1]) for q in range(min(nq - 1, 3)))
        np.testing.assert_array_equal(imgs[nq - 1], frames[nq - 1])
        # the latents seen differ between queries (the window moves with the query)
        lats = np.stack([s.latents[i].mean() for s in pol.seen[:nq]])
        assert len(np.unique(lats)) > 1


def test_spikes_after_query_k_do_not_change_chunks_up_to_k(d2):
    env, batch, spec = d2["env"], d2["batch"], d2["spec"]
    run = rollout.make_policy_rollout(spec, _encode)
    base = np.asarray(run(_HostPolicy(), jnp.float32(1.0), env.params, rollout.shard_batch(batch, None))["action"])
    k = 2
    te = np.asarray(batch.t_end)[:, k]                                  # end of query k's window, per episode
    st = np.asarray(batch.spike_times).copy()
    future = st >= te[:, None]
    assert future[np.isfinite(st)].any()
    # drop every spike at or after the end of query k's window (keeps the arrays sorted)
    st[future] = np.inf
    n = (~future & np.isfinite(st)).sum(1).astype(np.int32)
    cut = batch.replace(spike_times=st, n_spikes=n)
    got = np.asarray(run(_HostPolicy(), jnp.float32(1.0), env.params, rollout.shard_batch(cut, None))["action"])
    np.testing.assert_array_equal(got[:, :8 * (k + 1)], base[:, :8 * (k + 1)])
    # ... and the spikes that were removed do matter from query k + 1 on
    assert np.abs(got[:, 8 * (k + 1):8 * (k + 2)] - base[:, 8 * (k + 1):8 * (k + 2)]).max() > 1e-6


class _RecordingPolicy:
    """Stub policy for the modality rows: records, per row of the batch, whether the image it got is white,
    the proprio zero and the latents zero, and writes the three answers into the chunk it returns."""

    chunk, action_dim = 8, 2

    def __init__(self):
        self.seen = []

    def infer(self, obs):
        img, prop, lat = (np.asarray(a) for a in (obs.image, obs.proprio, obs.latents))
        white = (img == 255).reshape(len(img), -1).all(1)
        zp = (prop == 0).all(1)
        zl = (lat == 0).reshape(len(lat), -1).all(1)
        self.seen.append(np.stack([white, zp, zl], 1))
        code = np.stack([white * 1.0 + zl * 2.0, zp * 1.0], 1).astype(np.float32)  # [B, 2]
        return np.repeat(code[:, None, :], 8, axis=1)


def test_each_modality_row_reaches_the_policy_input(d2):
    store, env = d2["store"], d2["env"]
    pol = _RecordingPolicy()
    ids = np.array(d2["ids"][:2])
    res = rollout_stage.causal_rollout(store, ids, pol, _encode, jnp.float32(1.0), modalities=tuple(MODALITIES),
                                  batch_size=64, progress=False, env=env)
    assert list(res) == list(MODALITIES)
    seen = np.stack(pol.seen)                                           # [Q, 7 * 2 items, 3]
    for v, (name, m) in enumerate(MODALITIES.items()):
        want = np.array([not m.vision, not m.proprio, not m.neural])
        for j in range(len(ids)):
            got = seen[:, v * len(ids) + j]                             # item order: variant-major
            assert (got == want).all(), (name, j, got[0], want)
        # the row's rollout output is the one its own observations produced
        eps, o = res[name]
        for j, e in enumerate(eps):
            a = o["action"][j, :int(e["length"])]
            np.testing.assert_array_equal(a[:, 0], (not m.vision) * 1.0 + (not m.neural) * 2.0)
            np.testing.assert_array_equal(a[:, 1], (not m.proprio) * 1.0)


class _CountingEnv:
    """envs.Env wrapper counting how often reset / observe / step_chunk are traced."""

    def __init__(self, env):
        self._env, self.params, self.n = env, env.params, {"reset": 0, "observe": 0, "step": 0}
        self.make_init, self.proprio = env.make_init, env.proprio

    def reset(self, p, i):
        self.n["reset"] += 1
        return self._env.reset(p, i)

    def observe(self, p, s):
        self.n["observe"] += 1
        return self._env.observe(p, s)

    def step_chunk(self, p, s, a):
        self.n["step"] += 1
        return self._env.step_chunk(p, s, a)


def test_pipeline_rollout_compiles_once_for_batches_of_one_shape(d2):
    store = d2["store"]
    env = _CountingEnv(d2["env"])
    # two batches of the same shapes (the same two episodes twice, batch_size 2)
    ids = np.array([d2["ids"][0], d2["ids"][1]] * 2)
    rollout_stage.causal_rollout(store, ids, _HostPolicy(), _encode, jnp.float32(1.0), batch_size=2, progress=False,
                            env=env)
    assert env.n == {"reset": 1, "observe": 1, "step": 1}, env.n


def test_production_rollout_sharded_equals_unsharded(d2):
    env, batch, spec = d2["env"], d2["batch"], d2["spec"]
    assert len(jax.devices()) >= 8
    mesh = jax.sharding.Mesh(np.array(jax.devices()[:8]), ("data",))
    padded, n_real = rollout.pad_batch(batch, 8)
    assert padded.n_episodes == 8 and n_real == len(d2["eps"])
    one = rollout.make_policy_rollout(spec, _encode)(_HostPolicy(), jnp.float32(1.0), env.params,
                                                    rollout.shard_batch(padded, None))
    pol = _HostPolicy()
    sh = rollout.make_policy_rollout(spec, _encode, mesh=mesh)(pol, jnp.float32(1.0), env.params,
                                                               rollout.shard_batch(padded, mesh))
    # the episodes really were split: the policy saw observations spread over the 8 devices
    assert len(sh["action"].sharding.device_set) == 8
    assert len(pol.seen) == padded.n_queries and pol.devices == 8
    # per-device batch 1 vs 8: equal to float32 rounding (XLA's reduction order depends on the shape)
    np.testing.assert_allclose(np.asarray(sh["action"])[:n_real], np.asarray(one["action"])[:n_real],
                               rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(np.asarray(sh["meas"]["x"])[:n_real], np.asarray(one["meas"]["x"])[:n_real],
                               atol=1e-6)


def test_query_instruction_ids_follow_the_bins(debug_stores):
    """Oracle conditioning: each query carries its bin's instruction; gaps (-1) take the last one, else the next."""
    with EpisodeStore(debug_stores["h1"]) as store:
        eps = [store.episode(k) for k in range(min(6, len(store)))]
    assert any((e["bin_instruction_id"] < 0).any() for e in eps)  # the gap rule is exercised
    batch, _ = rollout.pack_episodes(eps, {e["session"]: _Spikes() for e in eps}, lambda e: np.zeros(1))
    got = np.asarray(batch.instruction_ids)
    for i, e in enumerate(eps):
        ids = np.asarray(e["bin_instruction_id"])
        for q in range(got.shape[1]):
            b = min(8 * q, len(ids) - 1)
            before, after = ids[:b + 1][ids[:b + 1] >= 0], ids[b:][ids[b:] >= 0]
            want = before[-1] if len(before) else after[0]
            assert got[i, q] == want, (i, q)
    assert len(np.unique(got)) > 2
    # a designed episode: a gap before the first segment, between segments and after the last
    ids = np.array([-1] * 5 + [3] * 10 + [-1] * 12 + [5] * 9 + [-1] * 20)
    ep = dict(length=len(ids), session="s", start_bin=0, bin_instruction_id=ids)
    b, _ = rollout.pack_episodes([ep], {"s": _Spikes()}, lambda e: np.zeros(1))
    # query bins 0, 8, 16, 24, 32, 40, 48, then past the end (the last bin's carried id)
    np.testing.assert_array_equal(np.asarray(b.instruction_ids)[0], [3, 3, 3, 3, 5, 5, 5, 5])


class _Spikes:
    """A session with no spikes on a 20 ms grid long enough for any debug episode."""

    spike_times = np.zeros(0)
    spike_units = np.zeros(0, np.int32)
    bin_end = np.arange(1, 100_000) * 0.02


def _encode_bias(params, unit, time, typ, mask, unit_bias):
    """Stand-in encoder that writes each window's spike-rate normalisation into the latents (weighted sum over
    units), so that the policy sees which ``unit_bias`` reached the encoder at every query."""
    w = jnp.arange(1, unit_bias.shape[1] + 1, dtype=jnp.float32)
    v = (unit_bias * w).sum(-1)
    return jnp.broadcast_to(v[:, None, None], (unit.shape[0], 38, 4)) * params


def test_rollout_gives_each_query_its_own_causal_spike_rate_normalisation(d2):
    """``spike_norm_s`` > 0: at query q of an episode the encoder gets each unit's log(10 Hz / rate) over the
    session's last 30 s before that query's window end (a direct count, here) — not one per episode, nothing
    from after the query; the oracle path (no encoder) gets none."""
    store, env = d2["store"], d2["env"]
    ids = np.array(d2["ids"][:2])
    pol = _HostPolicy()
    rollout_stage.causal_rollout(store, ids, pol, _encode_bias, jnp.float32(1.0), batch_size=2, progress=False,
                                 env=env, spike_norm_s=30.0)
    seen = np.stack([np.asarray(o.latents)[:, 0, 0] for o in pol.seen])          # [Q, E]
    w = np.arange(1, store.n_units + 1)
    for j, k in enumerate(ids):
        e = store.episode(int(k))
        sp = store.session_spikes(e["session"])
        t0 = sp.bin_end[0] - (sp.bin_end[1] - sp.bin_end[0])
        for q in range(int(np.ceil(int(e["length"]) / 8))):
            te = sp.bin_end[int(e["start_bin"]) + 8 * q]
            lo = max(t0, te - 30.0)
            n = np.array([np.sum((sp.spike_times >= lo) & (sp.spike_times < te) & (sp.spike_units == u))
                          for u in range(store.n_units)])
            want = np.log(10.0) - np.log(np.maximum(n / max(te - lo, 1.0), 1.0))
            assert seen[q, j] == pytest.approx(float((want * w).sum()), rel=1e-5, abs=1e-4), (j, q)
    assert len({round(float(x), 4) for x in seen[:, 0]}) > 1  # it changes over the episode
    batch, _ = rollout.pack_episodes([store.episode(int(k)) for k in ids], d2["spikes"], env.make_init)
    assert batch.unit_bias is None
    with pytest.raises(ValueError, match="needs n_units"):
        rollout.pack_episodes([store.episode(int(k)) for k in ids], d2["spikes"], env.make_init, spike_norm_s=30.0)
