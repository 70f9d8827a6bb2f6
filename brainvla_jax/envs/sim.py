"""A scene and its renderer as one typed object: :class:`SimParams` (the pytree a rollout is jitted over),
:class:`Env` (the scene's functions over it), :func:`observe` (the policy's image) and :func:`make_env`.

``observe(params, state)`` is the one observation path: ``render.render_state`` (kinematics -> camera/light
-> ray cast, or the GL backend) then ``render.observation_transform`` (centre crop of ``crop_area`` of the
image area, resize to ``obs_size``); with ``SimParams.frames == "white"`` (the component ablation's
"w/o vision": white images in training and in rollouts) it is a constant white image (uint8 255) instead.
Rollouts call it per query, ``data.samples.FrameRenderer`` calls :func:`observe_qpos` for stored GT states,
and the ``render`` command draws its frames through it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import flax.struct as struct
import jax.numpy as jnp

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
    ``data.samples.FrameRenderer`` and its frame pools, rollout observations through :func:`observe`), so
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
