"""Validity checks of the causal rollout engine (issue: rollout engine, section 4)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from brainvla_jax import evaluate, rollout
from brainvla_jax.stages import build
from brainvla_jax.data.episodes import EpisodeStore
from brainvla_jax.policy import Observation

RENDER, OBS = 64, 56  # small frames: these tests check the protocol, not image quality


def _setup(path, n=None):
    store = EpisodeStore(path)
    env = build.StoreEnv.for_store(store, render_size=RENDER, obs_size=OBS)
    ids = np.arange(len(store)) if n is None else np.arange(min(n, len(store)))
    eps = [store.episode(int(k)) for k in ids]
    spikes = {s: store.session_spikes(s) for s in {e["session"] for e in eps}}
    return store, env, eps, spikes


def _gt_actions(eps, Q, A):
    acts = np.zeros((len(eps), Q * 8, A), np.float32)
    for i, e in enumerate(eps):
        n = min(int(e["length"]), Q * 8)
        acts[i, :n] = e["action"][:n]
    return acts


@pytest.mark.parametrize("ds", ["h1", "m2"])
def test_gt_action_policy_reproduces_gt_replay(debug_stores, ds):
    store, env, eps, spikes = _setup(debug_stores[ds], n=8)
    batch, maxsp = rollout.pack_episodes(eps, spikes, env.make_init)
    spec = rollout.RolloutSpec(env=env, n_units=store.n_units, max_spikes=maxsp)
    fn = rollout.make_jax_rollout(spec, None, rollout.replay_apply)
    A = eps[0]["action"].shape[1]
    out = fn(None, jnp.asarray(_gt_actions(eps, batch.n_queries, A)), env.params, rollout.shard_batch(batch, None))
    meas = build.rollout_meas(ds, jax.tree.map(np.asarray, out["meas"]))
    # the simulated measurements equal the stored GT replay bin for bin
    for i, e in enumerate(eps):
        n = int(e["length"])
        for k in meas:
            np.testing.assert_allclose(meas[k][i, :n], e[f"meas_{k}"], atol=1e-5)
    # the open-loop replay (no rendering, no encoder) gives the same simulated measurements
    rep = rollout.make_open_loop_replay(spec)(env.params, jnp.asarray(_gt_actions(eps, batch.n_queries, A)),
                                             rollout.shard_batch(batch, None))
    for k, v in build.rollout_meas(ds, jax.tree.map(np.asarray, rep["meas"])).items():
        np.testing.assert_array_equal(v, meas[k])
    res = evaluate.score(ds, eps, np.asarray(out["action"]), meas, method="gt")
    assert res.sr_pooled == 1.0 and res.n_scored > 0
    assert res.r2_mean == pytest.approx(1.0)
    assert res.n_bad_actions == 0


def test_zero_policy_scores_what_the_metrics_predict(debug_stores):
    store, env, eps, spikes = _setup(debug_stores["m2"])
    batch, maxsp = rollout.pack_episodes(eps, spikes, env.make_init)
    spec = rollout.RolloutSpec(env=env, n_units=store.n_units, max_spikes=maxsp)
    fn = rollout.make_jax_rollout(spec, None, rollout.replay_apply)
    zeros = jnp.zeros((len(eps), batch.n_queries * 8, 2), jnp.float32)
    out = fn(None, zeros, env.params, rollout.shard_batch(batch, None))
    res = evaluate.score("m2", eps, np.asarray(out["action"]), method="zero")
    # by hand: with no motion the fingers stay at clip(x0); success iff that is within 0.15 of the target
    hand = [bool(np.linalg.norm(np.clip(e["init_pose"], 0, 1) - e["goal"]) < 0.15) for e in eps]
    got = [ep["success"] for ep in res.per_episode]
    assert got == hand
    # R² of all-zero predictions per session: 1 − Σy² / Σ(y − ȳ)² pooled over dims (variance weighted)
    for sid, v in res.per_session.items():
        y = np.concatenate([e["action"][e["eval_mask"]] for e in eps if e["session"] == sid]).astype(np.float64)
        expect = 1 - (y ** 2).sum() / ((y - y.mean(0)) ** 2).sum()
        assert v["r2"] == pytest.approx(expect, rel=1e-6)
    # the simulated state never moved
    x = np.asarray(out["meas"]["x"])
    for i, e in enumerate(eps):
        np.testing.assert_allclose(x[i, :int(e["length"])], np.broadcast_to(np.clip(e["init_pose"], 0, 1), (int(e["length"]), 2)), atol=1e-6)


class _ChunkPolicy:
    """Deterministic pure-JAX test policy: action = f(proprio, image mean, latents mean) — depends on
    the evolving observation, so batching bugs would show."""

    chunk, action_dim = 8, 2

    @staticmethod
    def apply(params, obs: Observation, q):
        img = obs.image.astype(jnp.float32).mean(axis=(1, 2, 3)) / 255.0
        lat = obs.latents.mean(axis=(1, 2)) if obs.latents is not None else 0.0
        base = 0.01 * jnp.tanh(params * (obs.proprio - 0.5) + img[:, None] + lat[:, None])
        return jnp.broadcast_to(base[:, None, :], (obs.proprio.shape[0], 8, 2))


def _encode(params, unit, time, typ, mask):
    # a cheap stand-in encoder: spike-count-weighted mean time per window, broadcast to 38 × 4 latents
    m = (mask & (typ == 0)).astype(jnp.float32)
    v = (time * m).sum(-1) / jnp.maximum(m.sum(-1), 1.0)
    return jnp.broadcast_to(v[:, None, None], (unit.shape[0], 38, 4)) * params


def test_batched_equals_one_by_one_and_sharded(debug_stores):
    store, env, eps, spikes = _setup(debug_stores["m2"], n=8)
    batch, maxsp = rollout.pack_episodes(eps, spikes, env.make_init)
    spec = rollout.RolloutSpec(env=env, n_units=store.n_units, max_spikes=maxsp)
    fn = rollout.make_jax_rollout(spec, _encode, _ChunkPolicy.apply)
    p = jnp.float32(3.0)
    full = fn(jnp.float32(1.0), p, env.params, rollout.shard_batch(batch, None))
    act = np.asarray(full["action"])
    for i in range(len(eps)):
        b1, _ = rollout.pack_episodes([eps[i]], spikes, env.make_init, max_spikes=maxsp)
        o1 = fn(jnp.float32(1.0), p, env.params, rollout.shard_batch(b1, None))
        n = int(eps[i]["length"])
        # XLA may reduce in a different order at another batch size: equal to float32 rounding
        np.testing.assert_allclose(np.asarray(o1["action"])[0, :n], act[i, :n], rtol=1e-5, atol=1e-8)
    mesh = jax.sharding.Mesh(np.array(jax.devices()[:8]), ("data",))
    assert len(jax.devices()) >= 8
    fns = rollout.make_jax_rollout(spec, _encode, _ChunkPolicy.apply, mesh=mesh)
    sh = fns(jnp.float32(1.0), p, env.params, rollout.shard_batch(batch, mesh))
    # per-device batch 1 vs 8: equal to float32 rounding (XLA's reduction order depends on the shape)
    np.testing.assert_allclose(np.asarray(sh["action"]), act, rtol=1e-5, atol=1e-8)
    assert len(sh["action"].sharding.device_set) == 8
    # and the scores are identical
    r_b = evaluate.score("m2", eps, act)
    r_s = evaluate.score("m2", eps, np.asarray(sh["action"]))
    assert [e["success"] for e in r_b.per_episode] == [e["success"] for e in r_s.per_episode]
    assert r_b.r2_mean == pytest.approx(r_s.r2_mean, abs=1e-5)


def test_nan_actions_are_flagged_and_fail_without_stopping_the_batch(debug_stores):
    store, env, eps, spikes = _setup(debug_stores["m2"], n=4)
    batch, maxsp = rollout.pack_episodes(eps, spikes, env.make_init)
    spec = rollout.RolloutSpec(env=env, n_units=store.n_units, max_spikes=maxsp)
    fn = rollout.make_jax_rollout(spec, None, rollout.replay_apply)
    acts = _gt_actions(eps, batch.n_queries, 2)
    acts[1, 3] = np.nan  # one bin of episode 1
    out = fn(None, jnp.asarray(acts), env.params, rollout.shard_batch(batch, None))
    bad = np.asarray(out["bad"])
    assert bad[1, 3] and bad.sum() == 1
    x = np.asarray(out["meas"]["x"])
    assert np.isfinite(x).all()  # the env kept going (NaN replaced by a zero step)
    res = evaluate.score("m2", eps, np.asarray(out["action"]), bad=bad)
    succ = [ep["success"] for ep in res.per_episode]
    assert succ[1] is False and all(succ[i] for i in (0, 2, 3))
    assert res.n_bad_actions == 1


def test_second_rollout_of_same_shape_compiles_nothing(debug_stores):
    store, env, eps, spikes = _setup(debug_stores["m2"], n=4)
    batch, maxsp = rollout.pack_episodes(eps, spikes, env.make_init)
    spec = rollout.RolloutSpec(env=env, n_units=store.n_units, max_spikes=maxsp)
    fn = rollout.make_jax_rollout(spec, _encode, _ChunkPolicy.apply)
    b = rollout.shard_batch(batch, None)
    jax.block_until_ready(fn(jnp.float32(1.0), jnp.float32(2.0), env.params, b))
    n0 = fn._cache_size()
    b2 = rollout.shard_batch(batch.replace(flags=np.zeros_like(np.asarray(batch.flags))), None)
    jax.block_until_ready(fn(jnp.float32(0.5), jnp.float32(1.0), env.params, b2))
    assert fn._cache_size() == n0 == 1


def test_modality_flags_white_image_zero_proprio_zero_latents(debug_stores):
    store, env, eps, spikes = _setup(debug_stores["m2"], n=2)
    flags = np.array([[0, 0, 0], [1, 1, 1]], np.float32)
    batch, maxsp = rollout.pack_episodes(eps, spikes, env.make_init, flags=flags)
    spec = rollout.RolloutSpec(env=env, n_units=store.n_units, max_spikes=maxsp)
    obs = jax.jit(rollout.observe_fn(spec, _encode))(jnp.float32(1.0), env.params, rollout.shard_batch(batch, None),
                                                      jax.vmap(lambda i: env.reset(env.params, i))(batch.init), 0)
    img = np.asarray(obs.image)
    assert (img[0] == 255).all() and not (img[1] == 255).all()
    assert (np.asarray(obs.proprio)[0] == 0).all() and (np.asarray(obs.proprio)[1] != 0).any()
    assert (np.asarray(obs.latents)[0] == 0).all()


def test_pack_episodes_rejects_empty():
    with pytest.raises(ValueError, match="no episodes"):
        rollout.pack_episodes([], {}, lambda e: e)
