"""Shared types of the scenes: pose map, params, init, state, the ``Scene`` record and MJX kinematics.

Everything here is a function of explicit pytrees, written for ONE world: batch with ``jax.vmap`` at the
call site, jit at the top of the loop. One ``step`` is one 20 ms bin (the MJCF timestep is 0.02 s);
``step_chunk`` runs the policy's chunk of actions (8 per query) as one ``lax.scan``.

Each scene module (``d1_hand``, ``d2_fingers``) subclasses ``EnvParams`` / ``EnvInit`` / ``EnvState`` with
its own fields (D2 carries no D1 item/attach fields) and exports ``SCENE``, a :class:`Scene` holding its
reset / step / proprio / measurements; ``brainvla_jax.envs`` maps scene names to them. This module imports
no scene module (no import circle).

Modes (``EnvParams.mode``, static):
  * ``"kinematic"`` (default, the paper's replay): integrate the action into the pose, map it to joint
    targets, clip to the joint ranges, set ``qpos`` (and mocap), and run ``mjx.kinematics`` for site
    positions. No dynamics.
  * ``"actuated"``: the same joint targets are tracked by the MJCF's velocity actuators
    (``ctrl = clip((q_target - q) / dt, ctrlrange)``, kv = 30) through ``mjx.step`` with the implicitfast
    integrator. Joint limits are enforced by clipping the targets, not by MuJoCo's limit constraints: the
    scenes set ``<flag limit="disable"/>`` because soft limit constraints next to the stiff kv = 30 servos on
    the light hands blew up at dt = 0.02 (measured: metres of overshoot within 3 steps with C MuJoCo too)
    **(ours)**.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Literal

import flax.struct as struct
import jax
import jax.numpy as jnp
from mujoco import mjx

Mode = Literal["kinematic", "actuated"]
MODES = ("kinematic", "actuated")


@struct.dataclass
class PoseMap:
    """Per-dimension affine map from recorded pose units to joint coordinates: q = scale * pose + offset."""

    scale: jax.Array  # float32 [D]
    offset: jax.Array  # float32 [D]

    def apply(self, pose):
        return self.scale * pose + self.offset


@struct.dataclass(kw_only=True)
class EnvParams:
    """Static scene constants shared by every scene. ``model``/``data0`` are the MJX model and a blank Data."""

    model: mjx.Model
    data0: mjx.Data
    pose_map: PoseMap
    jnt_lo: jax.Array  # float32 [D] joint range of the D controlled joints (qpos[:D])
    jnt_hi: jax.Array  # float32 [D]
    ctrl_lo: jax.Array  # float32 [D] velocity-actuator ctrlrange (actuated mode)
    ctrl_hi: jax.Array  # float32 [D]
    scene: str = struct.field(pytree_node=False, default="")  # registry name; selects the Scene (static)
    mode: str = struct.field(pytree_node=False, default="kinematic")
    dim: int = struct.field(pytree_node=False, default=0)
    item_mocap: int = struct.field(pytree_node=False, default=0)  # D1 item / D2 index target
    target_mocap: int = struct.field(pytree_node=False, default=1)  # D1 target / D2 MRS target


@struct.dataclass(kw_only=True)
class EnvInit:
    """Per-episode initial conditions for ``reset`` (scenes add their own fields). pose0: [D] initial pose."""

    pose0: jax.Array


@struct.dataclass(kw_only=True)
class EnvState:
    """State of one world shared by every scene (scenes add their own fields)."""

    pose: jax.Array  # float32 [D]   the commanded pose (scene units)
    qpos: jax.Array  # float32 [nq]
    qvel: jax.Array  # float32 [nv]  zeros in kinematic mode
    mocap_pos: jax.Array  # float32 [nmocap, 3]
    t: jax.Array  # int32 []  bins since reset


@dataclass(frozen=True)
class Scene:
    """One registered scene: its name, action dimension and pure single-world functions.

    reset(params, init) -> state; step(params, state, action [D]) -> state; proprio(params, state) -> [D];
    measurements(params, state) -> dict of the per-state quantities the success criteria read;
    make_params(mode=..., **kw) -> params; mj_model(offsamples=None) -> the compiled ``mujoco.MjModel``;
    episode_init(episode) -> init from a store episode mapping (``init_pose`` + the scene's placement keys).
    fits_pose_map: whether ``make_params`` takes a fitted ``pose_map`` (D1) or has a fixed one (D2).
    """

    name: str
    dim: int
    joint_names: tuple
    fits_pose_map: bool
    make_params: Callable
    episode_init: Callable
    reset: Callable
    step: Callable
    proprio: Callable
    measurements: Callable
    mj_model: Callable
    mjcf: Callable


def check_mode(mode: str) -> None:
    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r}; expected one of {MODES}")


def check_vec(name: str, x, n: int) -> None:
    if jnp.shape(x)[-1:] != (n,):
        raise ValueError(f"expected {name} with last dimension {n}, got shape {jnp.shape(x)}")


def model_kinematics(model: mjx.Model, data0: mjx.Data, qpos, mocap_pos) -> mjx.Data:
    """``mjx.kinematics`` of one world of ``model`` at (qpos [nq], mocap_pos [nmocap, 3])."""
    return mjx.kinematics(model, data0.replace(qpos=qpos, mocap_pos=mocap_pos))


def kinematics(params: EnvParams, qpos, mocap_pos) -> mjx.Data:
    """``mjx.kinematics`` of one world at (qpos [nq], mocap_pos [nmocap, 3])."""
    return model_kinematics(params.model, params.data0, qpos, mocap_pos)


def model_camera_data(model: mjx.Model, data0: mjx.Data, qpos, mocap_pos) -> mjx.Data:
    """Kinematics + camera/light poses (``mjx.camlight``) of one world: what the renderer reads."""
    return mjx.camlight(model, model_kinematics(model, data0, qpos, mocap_pos))


def camera_data(params: EnvParams, qpos, mocap_pos) -> mjx.Data:
    """``model_camera_data`` of a scene's params."""
    return model_camera_data(params.model, params.data0, qpos, mocap_pos)


def render_data(params: EnvParams, state: EnvState) -> mjx.Data:
    """``camera_data`` of a state."""
    return camera_data(params, state.qpos, state.mocap_pos)


def joint_targets(params: EnvParams, pose):
    """Joint coordinates [D] for a pose: clip(scale * pose + offset, lo, hi)."""
    return jnp.clip(params.pose_map.apply(pose), params.jnt_lo, params.jnt_hi)


def actuate(params: EnvParams, state: EnvState, q_target, mocap_pos):
    """One mjx.step with velocity commands that drive the controlled joints to q_target: (qpos, qvel)."""
    D = params.dim
    dt = params.model.opt.timestep
    ctrl = jnp.clip((q_target - state.qpos[:D]) / dt, params.ctrl_lo, params.ctrl_hi)
    d = params.data0.replace(qpos=state.qpos, qvel=state.qvel, mocap_pos=mocap_pos, ctrl=ctrl)
    d = mjx.step(params.model, d)
    return d.qpos, d.qvel


def track(params: EnvParams, state: EnvState, q_target):
    """(qpos, qvel) after moving the controlled joints to q_target: set (kinematic) or tracked (actuated)."""
    if params.mode == "actuated":
        return actuate(params, state, q_target, state.mocap_pos)
    return state.qpos.at[: params.dim].set(q_target), state.qvel


def step_chunk(scene: Scene, params: EnvParams, state: EnvState, actions):
    """Run a chunk of actions [H, D] (H = 8 per policy query) of ``scene`` as one ``lax.scan``.

    Returns (final state, measurements after each step with a leading [H] axis).
    """
    if jnp.ndim(actions) != 2:
        raise ValueError(f"expected actions [H, {params.dim}], got shape {jnp.shape(actions)}")
    check_vec("actions", actions, params.dim)

    def body(s, a):
        s = scene.step(params, s, a)
        return s, scene.measurements(params, s)

    return jax.lax.scan(body, state, actions)
