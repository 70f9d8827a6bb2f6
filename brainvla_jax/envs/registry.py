"""The scene registry: scene name -> :class:`~brainvla_jax.envs.base.Scene` (re-exported by ``brainvla_jax.envs``).

The one place that maps names to scene modules. Within jit the scene is static (``EnvParams.scene``), so
generic callers look it up once at the top (``scene_of(params)``) and then call the scene's functions.
"""

from __future__ import annotations

import difflib

from brainvla_jax.envs import base, d1_hand, d2_fingers

SCENES: dict[str, base.Scene] = {s.name: s for s in (d1_hand.SCENE, d2_fingers.SCENE)}


def get_scene(name: str) -> base.Scene:
    """The registered scene ``name`` ("d1", "d2"); a clear error with a did-you-mean otherwise."""
    if isinstance(name, str) and name.lower() in SCENES:
        return SCENES[name.lower()]
    close = difflib.get_close_matches(str(name).lower(), SCENES, n=1, cutoff=0.5)
    hint = f"; did you mean {close[0]!r}?" if close else ""
    raise ValueError(f"Scene {name!r} not found. Available: {', '.join(SCENES)}{hint}")


def scene_of(params: base.EnvParams) -> base.Scene:
    """The scene that built ``params`` (static: a Python lookup, also under jit)."""
    return get_scene(params.scene)


# Generic entry points for callers that hold params of any scene: one static lookup, then the scene's own
# function (no per-scene switch here).


def make_params(scene: str, mode: base.Mode = "kinematic", **kwargs) -> base.EnvParams:
    """Params of a registered scene (``d1_hand.make_params`` / ``d2_fingers.make_params``)."""
    base.check_mode(mode)
    return get_scene(scene).make_params(mode=mode, **kwargs)


def reset(params: base.EnvParams, init: base.EnvInit) -> base.EnvState:
    return scene_of(params).reset(params, init)


def step(params: base.EnvParams, state: base.EnvState, action) -> base.EnvState:
    return scene_of(params).step(params, state, action)


def proprio(params: base.EnvParams, state: base.EnvState):
    return scene_of(params).proprio(params, state)


def measurements(params: base.EnvParams, state: base.EnvState) -> dict:
    return scene_of(params).measurements(params, state)


def step_chunk(params: base.EnvParams, state: base.EnvState, actions):
    """``base.step_chunk`` of the params' scene: (final state, measurements [H, ...])."""
    return base.step_chunk(scene_of(params), params, state, actions)
