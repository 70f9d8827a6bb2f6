"""D2: the two-finger-group hand (FALCON M2 replay), built from the paper's appendix table.

Paper (table "MuJoCo scene configuration used for D2 reconstruction"): timestep 0.02 s, gravity 0,
hinge joints index and MRS (middle-ring-small group) in [0, 1.35] rad, fixed thumb, hand at
(0.08, 0, 0.035) with euler (-0.8236, 0, -0.3491), mocap target spheres (index r 0.018 red, MRS
r 0.020 yellow), fingertip sites, cameras ``front`` (0.05, -0.70, 0.32), ``top`` (0.02, 0, 0.72),
``closeup`` (-0.04, -0.53, 0.25) all targeting the hand (``mode="targetbody"``; MuJoCo/MJX compute
their orientation), optional velocity actuators kv = 30 with ctrlrange [-8, 8]. Replay: normalised
position increments -> integrate -> clip [0, 1] -> x 1.35 rad; centre (0.675, 0.675), extended
(0, 0), flexed (1.35, 1.35).

Ours (the paper is silent): hand geometry (forearm, palm box, fixed thumb, an index capsule and
three MRS capsules on one hinge; a human-like hand scaled 1.5x so that it fills more of the
45-degree ``front`` view); the hand geometry is turned by ``PALM_YAW`` about the hand's z axis (a
child body ``palm_frame``; the camera target stays the paper's ``hand`` body) so that the fingers
stand side by side yet their flexion shows in the ``front`` view; the MRS fingertip site is the
ring fingertip (the group's centre); a floor plane and a back wall as backdrop; camera fovy 45
(MuJoCo's default); matte lighting (headlight + one directional light, no shadows, no specular);
contacts and limit constraints disabled (targets are clipped, see ``base``). Targets: the spheres
are placed at the fingertip positions the fingers have at joint = 1.35 * tgt_loc (kinematics at
``reset``).

Env (pure, one world; see ``base``): pose [2] = x, normalised finger positions; x_{t+1} = clip(x_t + v_t,
0, 1) per bin (equal to the D2 success integration of the metrics; the paper's replay clips the cumulative
sum once, which differs once the sum leaves [0, 1] and comes back), joints = 1.35 * x. Measurements and
proprio: x [2] (in ``actuated`` mode the x of the actual joints). D2 has no item, attach rule or hand
reference point: its params / init / state carry none of D1's fields.
"""

from __future__ import annotations

import functools

import flax.struct as struct
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from brainvla_jax.envs import base

DIM_NAMES = ("index", "mrs")
JOINT_NAMES = ("index", "mrs")
JOINT_RANGE = (0.0, 1.35)
SCALE = 1.35
HAND_POS = (0.08, 0.0, 0.035)
HAND_EULER = (-0.8236, 0.0, -0.3491)
INDEX_TARGET_RADIUS = 0.018
MRS_TARGET_RADIUS = 0.020
CENTER = (0.675, 0.675)
PALM_YAW = -0.6  # (ours) hand geometry turned about the hand's z so flexion shows in the front view

_RGBA = {
    "floor": "0.36 0.38 0.42 1",
    "wall": "0.72 0.74 0.78 1",
    "forearm": "0.45 0.47 0.55 1",
    "palm": "0.90 0.72 0.60 1",
    "thumb": "0.94 0.66 0.52 1",
    "index": "0.86 0.62 0.50 1",
    "middle": "0.80 0.58 0.47 1",
    "ring": "0.76 0.55 0.45 1",
    "small": "0.72 0.52 0.43 1",
    "index_target": "0.90 0.12 0.12 1",
    "mrs_target": "0.95 0.85 0.10 1",
}


def mjcf(offsamples: int | None = None) -> str:
    """The D2 scene as MJCF text (``offsamples=0`` turns off MuJoCo's multisampling)."""
    c = _RGBA
    q = "" if offsamples is None else f'\n    <quality offsamples="{int(offsamples)}"/>'
    lo, hi = JOINT_RANGE
    return f"""<mujoco model="brainvla_d2_fingers">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.02" gravity="0 0 0" integrator="implicitfast">
    <flag contact="disable" limit="disable"/>
  </option>
  <visual>
    <headlight ambient="0.1 0.1 0.1" diffuse="0.4 0.4 0.4" specular="0 0 0"/>{q}
  </visual>
  <default>
    <geom contype="0" conaffinity="0" density="100"/>
    <site group="4" size="0.004"/>
    <velocity kv="30" ctrlrange="-8 8"/>
  </default>
  <worldbody>
    <light name="top" directional="true" castshadow="false" pos="0 -0.3 1.0" dir="0.1 0.3 -1"
           diffuse="0.5 0.5 0.5" ambient="0 0 0" specular="0 0 0"/>
    <geom name="floor" type="plane" pos="0 0 -0.12" size="1 1 0.05" rgba="{c["floor"]}"/>
    <geom name="wall" type="box" pos="0 0.45 0.45" size="1 0.02 0.6" rgba="{c["wall"]}"/>
    <camera name="front" pos="0.05 -0.70 0.32" mode="targetbody" target="hand" fovy="45"/>
    <camera name="top" pos="0.02 0 0.72" mode="targetbody" target="hand" fovy="45"/>
    <camera name="closeup" pos="-0.04 -0.53 0.25" mode="targetbody" target="hand" fovy="45"/>
    <body name="index_target" mocap="true" pos="0.12 -0.05 0.12">
      <geom name="index_target" type="sphere" size="{INDEX_TARGET_RADIUS}" rgba="{c["index_target"]}"/>
    </body>
    <body name="mrs_target" mocap="true" pos="0.06 -0.05 0.12">
      <geom name="mrs_target" type="sphere" size="{MRS_TARGET_RADIUS}" rgba="{c["mrs_target"]}"/>
    </body>
    <body name="hand" pos="{HAND_POS[0]} {HAND_POS[1]} {HAND_POS[2]}" euler="{HAND_EULER[0]} {HAND_EULER[1]} {HAND_EULER[2]}">
      <body name="palm_frame" euler="0 0 {PALM_YAW}">
      <geom name="forearm" type="capsule" fromto="0 0 -0.07 0 0 -0.14" size="0.04" rgba="{c["forearm"]}"/>
      <geom name="palm" type="box" size="0.063 0.0195 0.072" rgba="{c["palm"]}"/>
      <geom name="thumb" type="capsule" fromto="0.063 -0.009 -0.0375 0.117 -0.045 0.0225" size="0.017" rgba="{c["thumb"]}"/>
      <body name="index" pos="0.0405 0 0.072">
        <joint name="index" type="hinge" axis="1 0 0" range="{lo} {hi}"/>
        <geom name="index" type="capsule" fromto="0 0 0 0 0 0.1125" size="0.014" rgba="{c["index"]}"/>
        <site name="index_tip" pos="0 0 0.1125"/>
      </body>
      <body name="mrs" pos="-0.018 0 0.072">
        <joint name="mrs" type="hinge" axis="1 0 0" range="{lo} {hi}"/>
        <geom name="middle" type="capsule" fromto="0.0255 0 0 0.0255 0 0.12" size="0.014" rgba="{c["middle"]}"/>
        <geom name="ring" type="capsule" fromto="-0.0045 0 0 -0.0045 0 0.111" size="0.0135" rgba="{c["ring"]}"/>
        <geom name="small" type="capsule" fromto="-0.033 0 0 -0.033 0 0.09" size="0.012" rgba="{c["small"]}"/>
        <site name="mrs_tip" pos="-0.0045 0 0.111"/>
      </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <velocity name="index" joint="index"/>
    <velocity name="mrs" joint="mrs"/>
  </actuator>
</mujoco>
"""


@functools.lru_cache(maxsize=4)
def mj_model(offsamples: int | None = None) -> mujoco.MjModel:
    """Compiled ``mujoco.MjModel`` of ``mjcf(offsamples)`` (cached; do not mutate)."""
    return mujoco.MjModel.from_xml_string(mjcf(offsamples))


@struct.dataclass(kw_only=True)
class D2Params(base.EnvParams):
    """D2 params: the shared ones plus the fingertip sites that place the target spheres."""

    tip_sites: tuple = struct.field(pytree_node=False, default=())  # (index_tip, mrs_tip) site ids


@struct.dataclass(kw_only=True)
class D2Init(base.EnvInit):
    """pose0 [2] initial x (clipped to [0, 1] at reset); goal [2] target location (normalised, ``tgt_loc``)."""

    goal: jax.Array


@struct.dataclass(kw_only=True)
class D2State(base.EnvState):
    """pose: commanded x [2] in [0, 1]; mocap_pos: (index target, MRS target)."""


def reset(params: D2Params, init: D2Init) -> D2State:
    """Initial state of one trial: fingers at clip(x0, 0, 1), target spheres at the goal's fingertips."""
    D = params.dim
    base.check_vec("init.pose0", init.pose0, D)
    f32 = jnp.float32
    pose = jnp.clip(jnp.asarray(init.pose0, f32), 0.0, 1.0)
    qpos = jnp.asarray(params.data0.qpos).at[:D].set(base.joint_targets(params, pose))
    goal_q = jnp.asarray(params.data0.qpos).at[:D].set(base.joint_targets(params, jnp.clip(init.goal, 0.0, 1.0)))
    d = base.kinematics(params, goal_q, params.data0.mocap_pos)
    mocap = jnp.asarray(params.data0.mocap_pos)
    mocap = mocap.at[params.item_mocap].set(d.site_xpos[params.tip_sites[0]])
    mocap = mocap.at[params.target_mocap].set(d.site_xpos[params.tip_sites[1]])
    return D2State(pose=pose, qpos=qpos.astype(f32), qvel=jnp.zeros(params.model.nv, f32),
                   mocap_pos=mocap.astype(f32), t=jnp.array(0, jnp.int32))


def step(params: D2Params, state: D2State, action) -> D2State:
    """Advance one world by one 20 ms bin. action: float [2] dx."""
    base.check_vec("action", action, params.dim)
    pose = jnp.clip(state.pose + jnp.asarray(action, jnp.float32), 0.0, 1.0)
    qpos, qvel = base.track(params, state, base.joint_targets(params, pose))
    return D2State(pose=pose, qpos=qpos, qvel=qvel, mocap_pos=state.mocap_pos, t=state.t + 1)


def proprio(params: D2Params, state: D2State):
    """Proprioceptive x [2]: the commanded x; in actuated mode the x of the actual joints."""
    if params.mode == "actuated":
        return (state.qpos[: params.dim] - params.pose_map.offset) / params.pose_map.scale
    return state.pose


def measurements(params: D2Params, state: D2State) -> dict:
    """Per-state quantities of the D2 success criterion: x [2]."""
    return {"x": proprio(params, state)}


def make_params(mode: base.Mode = "kinematic") -> D2Params:
    """D2Params for D2 (joints = 1.35 * x, ``mode`` ``"kinematic"`` or ``"actuated"``)."""
    base.check_mode(mode)
    m = mj_model()
    mx = mjx.put_model(m, impl="jax")
    site = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, n)  # noqa: E731
    mocap = lambda n: int(m.body_mocapid[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n)])  # noqa: E731
    f = lambda x: jnp.asarray(np.asarray(x, np.float32))  # noqa: E731
    return D2Params(
        model=mx,
        data0=mjx.make_data(mx, impl="jax"),
        pose_map=base.PoseMap(scale=f([SCALE, SCALE]), offset=f([0.0, 0.0])),
        jnt_lo=f([JOINT_RANGE[0]] * 2),
        jnt_hi=f([JOINT_RANGE[1]] * 2),
        ctrl_lo=f(m.actuator_ctrlrange[:, 0]),
        ctrl_hi=f(m.actuator_ctrlrange[:, 1]),
        scene="d2",
        mode=mode,
        dim=2,
        tip_sites=(site("index_tip"), site("mrs_tip")),
        item_mocap=mocap("index_target"),
        target_mocap=mocap("mrs_target"),
    )


def make_init(x0, goal) -> D2Init:
    """D2Init for one trial: x0 [2] initial normalised position, goal [2] (``tgt_loc``)."""
    f = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    return D2Init(pose0=f(x0), goal=f(goal))


def episode_init(ep) -> D2Init:
    """The init of a store episode (keys init_pose, goal)."""
    return make_init(ep["init_pose"], ep["goal"])


SCENE = base.Scene(name="d2", dim=2, joint_names=JOINT_NAMES,
                   fits_pose_map=False, make_params=make_params, episode_init=episode_init, reset=reset, step=step,
                   proprio=proprio, measurements=measurements, mj_model=mj_model, mjcf=mjcf)
