"""Compatibility names for callers written before the scene registry (``pipeline.StoreEnv`` until it is
switched to ``envs.make_env``). New code imports from ``brainvla_jax.envs`` (registry + base) directly.

Every function here is the registry's generic entry point (one static scene lookup, then the scene's own
function); nothing is switched on the scene name.
"""

from brainvla_jax.envs.base import (  # noqa: F401
    MODES,
    EnvInit,
    EnvParams,
    EnvState,
    Mode,
    PoseMap,
    check_mode,
    joint_targets,
    kinematics,
    render_data,
)
from brainvla_jax.envs.registry import (  # noqa: F401
    SCENES,
    make_params,
    measurements,
    proprio,
    reset,
    step,
    step_chunk,
)
