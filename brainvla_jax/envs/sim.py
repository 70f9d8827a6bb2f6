"""A scene and its renderer as one typed object: :class:`SimParams` (the pytree a rollout is jitted over),
:class:`Env` (the scene's functions over it), :func:`observe` (the policy's image) and :func:`make_env`.

``observe(params, state)`` is the one observation path: ``render.render_state`` (kinematics -> camera/light
-> ray cast, or the GL backend) then ``render.observation_transform`` (centre crop of ``crop_area`` of the
image area, resize to ``obs_size``); with ``SimParams.frames == "white"`` (the component ablation's
"w/o vision": white images in training and in rollouts) it is a constant white image (uint8 255) instead.
Rollouts call it per query, :class:`FrameRenderer` calls :func:`observe_qpos` for stored GT states,
and the ``render`` command draws its frames through it. :func:`gt_replay` replays recorded per-bin actions
(the store build, the baselines' open-loop replay).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import flax.struct as struct
import jax
import jax.numpy as jnp
import numpy as np

from brainvla_jax.envs import base, registry, render, render_params


@struct.dataclass
class SimParams:
    """Env params + render params of one scene (arrays are leaves; sizes are static)."""

    env: base.EnvParams
    render: render_params.RenderParams
    obs_size: int = struct.field(pytree_node=False, default=render.OBS_SIZE)
    crop_area: float = struct.field(pytree_node=False, default=render.CROP_AREA)
    #: "rendered": the scene as the camera sees it; "white": a constant white image (nothing rendered)
    frames: str = struct.field(pytree_node=False, default="rendered")


#: the values of ``SimParams.frames`` / ``PipelineConfig.frames``
FRAME_MODES = ("rendered", "white")


def observe_qpos(params: SimParams, qpos, mocap_pos):
    """The policy's image of one world at (qpos [nq], mocap_pos [nmocap, 3]): uint8 [obs_size, obs_size, 3].

    The one place every frame a policy sees is made (stage B/C training frames through
    :class:`FrameRenderer` and its frame pools, rollout observations through :func:`observe`), so
    ``params.frames == "white"`` whitens all of them."""
    if params.frames == "white":
        return jnp.full((params.obs_size, params.obs_size, 3), 255, jnp.uint8)
    rgb, _ = render.render_qpos_state(params.env, params.render, qpos, mocap_pos)
    return render.observation_transform(rgb, out_size=params.obs_size, area=params.crop_area)


def observe(params: SimParams, state: base.EnvState):
    """The policy's image of one env state (vmappable over ``state``): uint8 [obs_size, obs_size, 3]."""
    return observe_qpos(params, state.qpos, state.mocap_pos)


@dataclass(frozen=True)
class Env:
    """A registered scene + its ``SimParams``: what ``rollout.RolloutSpec`` takes.

    The methods are pure functions of explicit ``SimParams`` (pass ``env.params`` or a sharded copy of it),
    for one world; the rollout vmaps them.
    """

    scene: base.Scene
    params: SimParams

    def reset(self, p: SimParams, init: base.EnvInit) -> base.EnvState:
        return self.scene.reset(p.env, init)

    def step_chunk(self, p: SimParams, state: base.EnvState, actions):
        return base.step_chunk(self.scene, p.env, state, actions)

    def proprio(self, p: SimParams, state: base.EnvState):
        return self.scene.proprio(p.env, state)

    def measurements(self, p: SimParams, state: base.EnvState) -> dict:
        return self.scene.measurements(p.env, state)

    def observe(self, p: SimParams, state: base.EnvState):
        return observe(p, state)

    def make_init(self, episode: Mapping) -> base.EnvInit:
        """The scene's init from a store episode (``init_pose`` and the scene's placement columns)."""
        return self.scene.episode_init(episode)

    @property
    def obs_size(self) -> int:
        return self.params.obs_size


def make_env(scene: str, *, pose_map=None, mode: base.Mode = "kinematic", camera: str = "front",
             render_size: int = render_params.RENDER_SIZE, obs_size: int = render.OBS_SIZE,
             crop_area: float = render.CROP_AREA, backend: str | None = None, frames: str = "rendered") -> Env:
    """The :class:`Env` of a registered scene.

    pose_map: a ``PoseMap`` or (scale [D], offset [D]) for scenes whose pose map is fitted (D1); ignored by
    scenes with a fixed map (D2). backend: the renderer (see ``render_params.scene_render_params``).
    frames: "rendered" or "white" (every observation a constant white image; :data:`FRAME_MODES`).
    """
    if frames not in FRAME_MODES:
        raise ValueError(f"make_env: frames must be one of {', '.join(FRAME_MODES)}, got {frames!r}.")
    sc = registry.get_scene(scene)
    kw = {}
    if sc.fits_pose_map and pose_map is not None:
        if not isinstance(pose_map, base.PoseMap):
            pose_map = base.PoseMap(scale=jnp.asarray(pose_map[0], jnp.float32),
                                    offset=jnp.asarray(pose_map[1], jnp.float32))
        kw["pose_map"] = pose_map
    ep = sc.make_params(mode=mode, **kw)
    rp = render_params.scene_render_params(sc.name, camera=camera, height=render_size, width=render_size,
                                           backend=backend)
    return Env(scene=sc, params=SimParams(env=ep, render=rp, obs_size=int(obs_size), crop_area=float(crop_area),
                                          frames=frames))


class FrameRenderer:
    """Render policy observations (uint8 [B, 224, 224, 3]) from stored GT states, jitted once per batch size.

    crop=True: the evaluation view (256² render, 90 % area centre crop, resize 224), what the rollout policy
    sees. crop=False: the full 256² frame resized to 224, for stage B, whose OFT augmentation takes a random
    90 % crop (so training crops are distributed around the evaluation's centre crop, as in OpenVLA-OFT).
    """

    def __init__(self, env: Env, crop: bool = True):
        params = env.params
        if not crop:  # the full frame resized (stage B random-crops it)
            params = params.replace(crop_area=1.0)
        self._fn = jax.jit(jax.vmap(lambda qpos, mocap: observe_qpos(params, qpos, mocap)))

    def __call__(self, qpos, mocap_pos) -> jax.Array:
        return self._fn(jnp.asarray(qpos, jnp.float32), jnp.asarray(mocap_pos, jnp.float32))


# ------------------------------------------------------------------------------------------------------------
# ground-truth replay (the store build, the open-loop replay of the baselines, the trajectory plots)


def _pow2(n: int) -> int:
    return 1 << max(0, int(np.ceil(np.log2(max(n, 1)))))


_REPLAY_CACHE: dict = {}


def _gt_replay_fn():
    """jit(params, init, actions [n, D]) -> (qpos [n, nq], mocap [n, nm, 3] before each action, meas after)."""
    if "fn" not in _REPLAY_CACHE:
        def run(params, init, actions):
            scene = registry.scene_of(params)  # static: one lookup per trace
            s0 = scene.reset(params, init)

            def body(s, a):
                s2 = scene.step(params, s, a)
                return s2, (s.qpos, s.mocap_pos, scene.measurements(params, s2))

            _, out = jax.lax.scan(body, s0, actions)
            return out

        _REPLAY_CACHE["fn"] = jax.jit(run)
    return _REPLAY_CACHE["fn"]


def gt_replay(params, init, actions: np.ndarray) -> dict:
    """Replay ground-truth per-bin actions [n, D] from ``init``; numpy results for the n bins.

    Returns qpos [n, nq] and mocap_pos [n, nm, 3] of the state *before* each bin's action (what a frame at
    that bin shows) and the measurements *after* it (what the success criteria read at that bin). The action
    sequence is zero-padded to a power of two so few lengths compile.
    """
    n, d = actions.shape
    pad = np.zeros((_pow2(n), d), np.float32)
    pad[:n] = actions
    qpos, mocap, meas = _gt_replay_fn()(params, init, jnp.asarray(pad))
    return dict(qpos=np.asarray(qpos)[:n], mocap_pos=np.asarray(mocap)[:n],
                meas={k: np.asarray(v)[:n] for k, v in meas.items()})
