"""The causal rollout engine (the paper's protocol, batched over episodes, sharded over devices).

At query time t (every ``chunk`` = 8 bins) the policy gets the causal neural window [t − 1 s, t] (spikes up to
the end of the current bin; zero-padded before the recording start), the **current rendered observation of the
simulated state** and the current proprio; it returns an 8-step action chunk; the env executes all 8 bins; the
window advances by 8 bins; until the episode ends. No ground-truth image or state is used after the initial one.

Episodes (D1 trials, D2 trials) of one or many sessions are padded to a common number of queries with masks and
run together under ``vmap``; the batch axis is sharded over a ``Mesh`` ("data") when one is given. Everything
between policy calls — spike-window tokenisation from the episode's spike list, the encoder, rendering and the
env substeps — runs on the accelerator:

- a pure-JAX policy runs the whole rollout as one ``lax.scan`` (:func:`make_jax_rollout`, jitted once);
- the torch policy is called between chunks (:func:`make_policy_rollout`): two jitted functions (observe,
  execute) around ``policy.infer``, arrays crossing through DLPack inside ``vla_bridge``.

Non-finite actions are flagged per step (``bad``), replaced by zeros for stepping (so the batch keeps going) and
make every segment/trial they touch count as a failure in :mod:`brainvla_jax.evaluate`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from brainvla_jax.data import windows
from brainvla_jax.envs.base import EnvInit
from brainvla_jax.envs.sim import Env
from brainvla_jax.policy import Observation, apply_modality_flags

WINDOW = 1.0
BIN = 0.02


@struct.dataclass
class EpisodeBatch:
    """Static-shape inputs of a batched rollout (E episodes, Q queries, S spikes max, D action dims).

    All times are float32 seconds relative to each episode's ``time_base`` (= first query end − 1 s − margin),
    which keeps 1 ms spike resolution in float32 for sessions of any length.
    """

    init: EnvInit             # per-episode env init (the scene's EnvInit subclass), leading axis E
    length: jax.Array         # int32 [E] bins in the episode
    t_end: jax.Array          # float32 [E, Q] window end of each query (relative)
    spike_times: jax.Array    # float32 [E, S] (relative, sorted, padding = +inf)
    spike_units: jax.Array    # int32 [E, S]
    n_spikes: jax.Array       # int32 [E]
    flags: jax.Array          # float32 [E, 3] modality flags (vision, proprio, neural), 1 keep / 0 remove
    instruction_ids: jax.Array  # int32 [E, Q] instruction at each query bin (oracle conditioning only)
    # float32 [E, Q, N] spike-rate normalisation of each query's window (windows.running_unit_bias; None = off)
    unit_bias: jax.Array | None = None

    @property
    def n_episodes(self) -> int:
        return int(self.length.shape[0])

    @property
    def n_queries(self) -> int:
        return int(self.t_end.shape[1])


def bucket(n: int, minimum: int = 64) -> int:
    """Round up to a power of two (≥ minimum): bucketed static shapes so similar batches share one compile."""
    b = minimum
    while b < n:
        b *= 2
    return b


def pack_episodes(episodes: list[dict], spikes_by_session: dict[str, Any], make_init: Callable[[dict], Any],
                  chunk: int = 8, flags: np.ndarray | None = None, min_queries: int = 1,
                  max_spikes: int | None = None, spike_norm_s: float = 0.0,
                  n_units: int | None = None, empty_holds: bool = False) -> tuple[EpisodeBatch, int]:
    """Build an :class:`EpisodeBatch` from store episodes (host side, once per evaluation).

    episodes: dicts from ``EpisodeStore.episode``; spikes_by_session: ``SessionSpikes`` per session id;
    make_init: episode dict -> env init pytree (numpy leaves); spike_norm_s > 0: each query's
    ``windows.running_unit_bias`` over that many seconds of the session's past, for ``n_units`` units (the
    recorded spikes do not depend on the policy, so it is computed here, once). ``instruction_ids`` (the oracle's
    conditioning): a query bin outside every instructed segment gets the last instruction before it, else the
    next one; ``empty_holds``: -1 instead (no instruction: the empty prompt of a policy trained on the holds,
    ``PipelineConfig.stage_b_holds``). Returns (batch,
    max_window_spikes): the largest number of spikes any single window holds — the static ``max_spikes`` of the
    on-device tokeniser, bucketed.
    """
    E = len(episodes)
    if E == 0:
        raise ValueError("pack_episodes: no episodes to roll out (empty split or session filter)")
    if spike_norm_s > 0 and not n_units:
        raise ValueError("pack_episodes: spike_norm_s > 0 needs n_units (the recording's units)")
    lengths = np.array([int(e["length"]) for e in episodes], np.int32)
    # queries rounded up to a multiple of 8 (static shapes: batches of similar length share one compile;
    # the padded queries run on masked bins and cost at most 7 extra policy calls)
    Q = max(min_queries, int(np.ceil(int(np.ceil(lengths.max() / chunk)) / 8.0)) * 8)
    t_end = np.zeros((E, Q), np.float64)
    per_ep_spikes, max_win, unit_bias, unit_index = [], 0, [], {}
    for i, e in enumerate(episodes):
        sp = spikes_by_session[e["session"]]
        start = int(e["start_bin"])
        qbins = start + np.arange(Q) * chunk
        qbins_c = np.minimum(qbins, len(sp.bin_end) - 1)
        te = sp.bin_end[qbins_c] + (qbins - qbins_c) * BIN  # past the session end: extrapolate (masked anyway)
        base = te[0] - WINDOW - 1.0
        lo = np.searchsorted(sp.spike_times, te[0] - WINDOW, side="left")
        hi = np.searchsorted(sp.spike_times, te[-1], side="left")
        st, su = sp.spike_times[lo:hi], sp.spike_units[lo:hi]
        # largest window count (for the static gather size)
        a = np.searchsorted(st, te - WINDOW, side="left")
        b = np.searchsorted(st, te, side="left")
        max_win = max(max_win, int((b - a).max(initial=0)))
        per_ep_spikes.append((st - base, su))
        t_end[i] = te - base
        if spike_norm_s > 0:
            if e["session"] not in unit_index:  # the session's spikes grouped by unit, once
                unit_index[e["session"]] = windows.unit_spike_index(sp.spike_times, sp.spike_units, n_units)
            unit_bias.append(windows.running_unit_bias(sp.spike_times, sp.spike_units, n_units, te,
                                                       windows.session_start(sp.bin_end), spike_norm_s,
                                                       index=unit_index[e["session"]]))
    S = bucket(max(len(s[0]) for s in per_ep_spikes) + 1)
    spike_times = np.full((E, S), np.inf, np.float32)
    spike_units = np.zeros((E, S), np.int32)
    n_spikes = np.zeros(E, np.int32)
    for i, (st, su) in enumerate(per_ep_spikes):
        spike_times[i, :len(st)] = st
        spike_units[i, :len(su)] = su
        n_spikes[i] = len(st)
    instr = np.zeros((E, Q), np.int32)
    for i, e in enumerate(episodes):
        ids = np.asarray(e.get("bin_instruction_id", np.full(int(e["length"]), -1)), np.int64)
        # bins without an instruction (inter-trial states): carry the last one forward, else the next (ours)
        valid = np.nonzero(ids >= 0)[0]
        qb = np.minimum(np.arange(Q) * chunk, len(ids) - 1)  # each query's bin
        if empty_holds:
            instr[i] = ids[qb]
        elif len(valid):
            last = np.maximum.accumulate(np.where(ids >= 0, np.arange(len(ids)), -1))
            instr[i] = np.where(last >= 0, ids[np.maximum(last, 0)], ids[valid[0]])[qb]
    inits = [make_init(e) for e in episodes]
    init = jax.tree.map(lambda *xs: np.stack(xs), *inits)
    if flags is None:
        flags = np.ones((E, 3), np.float32)
    batch = EpisodeBatch(init=init, length=lengths, t_end=t_end.astype(np.float32), spike_times=spike_times,
                         spike_units=spike_units, n_spikes=n_spikes, flags=np.asarray(flags, np.float32),
                         instruction_ids=instr, unit_bias=np.stack(unit_bias) if unit_bias else None)
    return batch, bucket(max_win if max_spikes is None else max_spikes, 64)


def shard_batch(batch: EpisodeBatch, mesh: Mesh | None) -> EpisodeBatch:
    """Put a batch on device(s): sharded along episodes over ``mesh``'s "data" axis, or committed to the default
    device (uncommitted inputs cause silent recompiles, platform.md)."""
    if mesh is None:
        dev = jax.devices()[0]
        return jax.tree.map(lambda x: jax.device_put(x, dev), batch)
    n = mesh.shape["data"]
    if batch.n_episodes % n:
        raise ValueError(f"{batch.n_episodes} episodes do not split evenly over {n} devices; pad the batch "
                         f"with pad_batch(batch, multiple={n})")
    sh = NamedSharding(mesh, P("data"))
    return jax.tree.map(lambda x: jax.device_put(x, sh), batch)


def pad_batch(batch: EpisodeBatch, multiple: int) -> tuple[EpisodeBatch, int]:
    """Pad the episode axis to a multiple (repeating episode 0 with length 0); returns (batch, n_real)."""
    E = batch.n_episodes
    pad = (-E) % multiple
    if pad == 0:
        return batch, E
    def padx(x):
        x = np.asarray(x)
        return np.concatenate([x, np.repeat(x[:1], pad, axis=0)], axis=0)
    out = jax.tree.map(padx, batch)
    length = np.asarray(out.length).copy()
    length[E:] = 0
    return out.replace(length=length), E


@dataclass(frozen=True)
class RolloutSpec:
    """Static parts of a rollout: the env, the renderer and the token budget."""

    env: Env                  # the scene + renderer (envs.make_env / datasets.store_env); its SimParams are the
                              # ``env_params`` argument of the rollout functions
    n_units: int
    max_spikes: int
    chunk: int = 8
    render_chunk: int | None = 256  # worlds rendered at a time (lax.map) to bound memory at large batches


def _tokens(spec: RolloutSpec, batch: EpisodeBatch, q):
    t_end = batch.t_end[:, q]
    tok = jax.vmap(windows.window_tokens_jax, in_axes=(0, 0, 0, None, 0, None))(
        batch.spike_times, batch.spike_units, batch.n_spikes, spec.n_units, t_end, spec.max_spikes)
    return tok


def observe_fn(spec: RolloutSpec, encode: Callable | None):
    """(enc_params, env_params, batch, state, q) -> Observation for the current query (pure)."""
    env = spec.env

    def observe(enc_params, env_params, batch: EpisodeBatch, state, q):
        one = lambda s: env.observe(env_params, s)
        E = jax.tree.leaves(state)[0].shape[0]
        if spec.render_chunk is None or E <= spec.render_chunk:
            image = jax.vmap(one)(state)
        else:
            image = jax.lax.map(one, state, batch_size=spec.render_chunk)
        prop = jax.vmap(lambda s: env.proprio(env_params, s))(state)
        lat = None
        if encode is not None:
            unit, time, typ, mask = _tokens(spec, batch, q)
            if batch.unit_bias is None:
                lat = encode(enc_params, unit, time, typ, mask)
            else:  # the spike-rate normalisation of this query's windows
                lat = encode(enc_params, unit, time, typ, mask, batch.unit_bias[:, q])
        obs = Observation(image=image, proprio=prop, latents=lat, instruction_ids=batch.instruction_ids[:, q])
        f = batch.flags
        return apply_modality_flags(obs, f[:, 0], f[:, 1], f[:, 2])

    return observe


def execute_fn(spec: RolloutSpec):
    """(env_params, batch, state, chunk [E,8,A], q) -> (state, step outputs) (pure)."""
    env = spec.env

    def execute(env_params, batch: EpisodeBatch, state, chunk, q):
        bad = ~jnp.all(jnp.isfinite(chunk), axis=-1)                       # [E, 8]
        safe = jnp.where(bad[..., None], 0.0, chunk)
        state, meas = jax.vmap(lambda s, a: env.step_chunk(env_params, s, a))(state, safe)
        return state, dict(action=chunk, bad=bad, meas=meas)

    return execute


def _stack_outputs(outs):
    """[Q] of {action [E,8,A], bad [E,8], meas {k: [E,8]}} (scan-stacked: leading Q) -> per-bin [E, Q*8, ...]."""
    def merge(x):
        x = jnp.moveaxis(x, 0, 1)                          # [E, Q, 8, ...]
        return x.reshape(x.shape[0], x.shape[1] * x.shape[2], *x.shape[3:])
    return jax.tree.map(merge, outs)


def make_jax_rollout(spec: RolloutSpec, encode: Callable | None, policy_apply: Callable,
                     mesh: Mesh | None = None):
    """A jitted full rollout for a pure-JAX policy: one ``lax.scan`` over queries, vmapped over episodes.

    encode(enc_params, unit, time, type, mask) -> latents [E, 38, Dm] (or None for no neural input);
    policy_apply(pol_params, obs, q) -> raw chunk [E, 8, A].
    Returns ``rollout(enc_params, pol_params, env_params, batch) -> dict(action [E, Q*8, A], bad, meas)``.
    Create it once at the top of an evaluation and call it for every batch of the same shapes.
    """
    observe = observe_fn(spec, encode)
    execute = execute_fn(spec)
    env = spec.env

    def rollout(enc_params, pol_params, env_params, batch: EpisodeBatch):
        state0 = jax.vmap(lambda i: env.reset(env_params, i))(batch.init)

        def body(state, q):
            obs = observe(enc_params, env_params, batch, state, q)
            chunk = policy_apply(pol_params, obs, q)
            state, out = execute(env_params, batch, state, chunk, q)
            return state, out

        _, outs = jax.lax.scan(body, state0, jnp.arange(batch.n_queries))
        return _stack_outputs(outs)

    if mesh is None:
        return jax.jit(rollout)
    rep = NamedSharding(mesh, P())
    data = NamedSharding(mesh, P("data"))
    return jax.jit(rollout, in_shardings=(rep, rep, rep, data), out_shardings=data)


def make_policy_rollout(spec: RolloutSpec, encode: Callable | None, mesh: Mesh | None = None):
    """A causal rollout for a host-called policy (``policy.infer(obs) -> chunk``), e.g. the torch VLA.

    Observation, execution and reset are jitted once here: create it once per evaluation and call the
    returned ``run(policy, enc_params, env_params, batch, progress=False)`` for every batch, so batches of
    the same shapes share one compile. The only host round-trip is the policy call between chunks (DLPack
    zero-copy on GPU). With ``mesh``, pass a batch sharded by ``shard_batch(batch, mesh)``: the parameters are
    replicated, the episodes (and the policy's chunks) split over the "data" axis.
    Returns the same dict as :func:`make_jax_rollout`'s function.
    """
    observe = jax.jit(observe_fn(spec, encode))
    execute = jax.jit(execute_fn(spec))
    reset = jax.jit(lambda p, init: jax.vmap(lambda i: spec.env.reset(p, i))(init))
    rep = None if mesh is None else NamedSharding(mesh, P())
    data = None if mesh is None else NamedSharding(mesh, P("data"))

    def run(policy, enc_params, env_params, batch: EpisodeBatch, progress: bool = False):
        if mesh is not None:
            enc_params, env_params = jax.device_put((enc_params, env_params), rep)
        state = reset(env_params, batch.init)
        outs = []
        it = range(batch.n_queries)
        if progress:
            from tqdm.auto import tqdm
            it = tqdm(it, desc="rollout queries", leave=False)
        for q in it:
            qa = jnp.int32(q)
            obs = observe(enc_params, env_params, batch, state, qa)
            chunk = jnp.asarray(policy.infer(obs), jnp.float32)
            if mesh is not None:
                chunk = jax.device_put(chunk, data)
            state, out = execute(env_params, batch, state, chunk, qa)
            outs.append(out)
        stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *outs)
        return _stack_outputs(stacked)

    run.observe, run.execute, run.reset = observe, execute, reset
    return run


def rollout_with_policy(spec: RolloutSpec, encode: Callable | None, policy, enc_params, env_params,
                        batch: EpisodeBatch, progress: bool = False):
    """One batch through :func:`make_policy_rollout` (compiles per call: prefer ``make_policy_rollout`` in
    loops over batches)."""
    return make_policy_rollout(spec, encode)(policy, enc_params, env_params, batch, progress=progress)


def make_open_loop_replay(spec: RolloutSpec):
    """A jitted open-loop replay: the env driven by fixed per-bin actions [E, Q*8, A], nothing observed or
    encoded (the baselines' success rates: decoded velocities replayed from the recorded initial state).
    Returns ``replay(env_params, actions, batch) -> dict(action, bad, meas)`` like the rollouts."""
    execute = execute_fn(spec)
    env = spec.env

    def replay(env_params, actions, batch: EpisodeBatch):
        state0 = jax.vmap(lambda i: env.reset(env_params, i))(batch.init)

        def body(state, q):
            return execute(env_params, batch, state, replay_apply(actions, None, q, spec.chunk), q)

        _, outs = jax.lax.scan(body, state0, jnp.arange(batch.n_queries))
        return _stack_outputs(outs)

    return jax.jit(replay)


def replay_apply(actions: jax.Array, _obs: Observation, q, chunk: int = 8) -> jax.Array:
    """``policy_apply`` for open-loop replay: ``pol_params`` are fixed per-bin actions [E, Q*8, A] (GT, or a
    baseline's decoded velocities); returns chunk q. Passing the actions as params (not a closure) keeps one
    compile for every batch of the same shape."""
    return jax.lax.dynamic_slice_in_dim(actions, q * chunk, chunk, axis=1)
