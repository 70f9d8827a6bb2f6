"""MuJoCo scenes D1 (hand workspace) and D2 (two finger groups), pure MJX env steps, JAX ray-cast renderer.

Modules: ``base`` (shared types: PoseMap, EnvParams/EnvInit/EnvState, Scene; kinematics, step_chunk),
``d1_hand`` / ``d2_fingers`` (one per scene: MJCF, its params/init/state, reset/step/proprio/measurements,
pose maps, placement; each exports ``SCENE``), ``registry`` (scene name -> Scene, re-exported here),
``render`` (the ray caster, observation_transform, render_state, render_qpos, the OpenGL reference),
``render_params`` (RenderParams: geoms, lights and camera read from the model; scene_render_params),
``gl_backend`` (MuJoCo's OpenGL renderer as a backend), ``sim`` (SimParams, Env, observe, make_env).
The function ``render.render`` is deliberately not re-exported here, so that ``brainvla_jax.envs.render``
stays the module. ``envs`` imports nothing of ``brainvla_jax`` above it (tests/test_import_rules.py).
"""

from brainvla_jax.envs.base import EnvInit, EnvParams, EnvState, PoseMap, Scene
from brainvla_jax.envs.registry import (
    SCENES,
    get_scene,
    make_params,
    measurements,
    proprio,
    reset,
    scene_of,
    step,
    step_chunk,
)
from brainvla_jax.envs.render import observation_transform, render_batch, render_qpos
from brainvla_jax.envs.render_params import RenderParams, make_render_params, scene_render_params
from brainvla_jax.envs.sim import Env, SimParams, make_env, observe, observe_qpos

__all__ = [
    "SCENES",
    "Env",
    "EnvInit",
    "EnvParams",
    "EnvState",
    "PoseMap",
    "RenderParams",
    "Scene",
    "SimParams",
    "get_scene",
    "make_env",
    "make_params",
    "make_render_params",
    "measurements",
    "observation_transform",
    "observe",
    "observe_qpos",
    "proprio",
    "render_batch",
    "render_qpos",
    "reset",
    "scene_of",
    "scene_render_params",
    "step",
    "step_chunk",
]
