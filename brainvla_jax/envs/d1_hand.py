"""D1: the 7-DoF hand workspace (FALCON H1 replay), built from the paper's appendix table.

Paper (table "MuJoCo scene configuration used for D1 reconstruction"): timestep 0.02 s, gravity 0,
floor plane + three walls, task board at (0, 0.10, 0.95) with euler (0, 0, -1.6), four source
(red cylinders r 0.028, half-length 0.045) / target (green cylinders r 0.045, half-length 0.006)
pairs along it, mocap bodies for the active item and target, hand root at (0.52, 0.28, 0.93) with
slides x in [-0.55, 0.55], y, z in [-0.35, 0.35], wrist roll hinge [0.35, 3.14], thumb hinge
[-3.14, 3.14], pinch and scoop finger-cluster hinges [0, 1.1]; cameras ``front`` (1.06, 0.72, 1.00)
xyaxes (0.72, -1.10, 0; 0.05, 0.02, -0.99) fovy 45 and ``closeup`` (0.98, 0.58, 1.08) xyaxes
(0.64, -0.77, 0; 0.24, 0.16, -0.96). Note: these xyaxes make the camera's "up" world -z, so the
``front`` image shows the world upside down (floor at the top); we keep the paper's axes exactly.

Ours (the paper is silent; all documented here):
  * Camera ``workspace`` (the CPU presets' D1 view, ``PipelineConfig.camera``): the front camera's position, re-aimed
    at the board's working region (where the hand, the item and the target are after the first reach) with fovy 21
    instead of 45 — a 2.2x zoom, so that at 112 px the working region gets about the pixels per metre the paper's
    224-px front view gives it. The first reach of a session (from the home position) leaves its view (about 1 %
    of the synthetic training frames; ``datasets.store_env`` warns above 10 %).
  * Hand geometry: wrist capsule, palm box, pinch cluster (index + middle capsules), scoop cluster
    (ring + little capsules), thumb capsule; the hand points along world -x towards the board; at
    roll = pi/2 the palm faces down. Fingers flex towards the palm side (+angle).
  * Hand reference point = site ``hand_ref`` 2.5 cm in front of the palm's distal edge on the palm
    side (the "hand-associated item reference point" of the success criteria).
  * Board: a 0.44 x 0.22 x 0.02 m plate on a slim pedestal; the four pairs sit 0.10 m apart along
    the board, sources on the side facing the hand (+x), targets behind them. Objects sit 1 mm above
    the plate so that no faces are coplanar (ray caster and OpenGL agree on the visible surface).
  * Active item / target (mocap): red / green cylinders 1.5 mm (item) and 0.5 mm (target) larger in
    radius and half-length than the board's, so that one placed on a board location covers the
    static one without coplanar faces (z-fighting).
  * ``target_pos`` (EnvInit, placement, measurements) is the point where the item centre is when
    the item rests on the target; the green disc is drawn ``TARGET_DROP`` below it.
  * Scene lights: the default headlight (ambient 0.1, diffuse 0.4) and one directional top light
    (diffuse 0.5), no shadows and no specular (matte), so the JAX ray caster reproduces
    MuJoCo's renderer; contacts disabled (``<flag contact="disable"/>``, contype = conaffinity = 0) and
    limit constraints disabled (targets are clipped instead, see ``base``).
  * Velocity actuators on all 7 joints (kv = 30, ctrlrange [-8, 8]; light hand, density 100) for
    the ``actuated`` mode.

  * Pose map (``fit_pose_map``): recorded 1st..99th percentiles onto ``TARGET_RANGES``; for the slides, the box
    the front camera sees (see there; docs/method.md "D1 frames carried no state").

Env (pure, one world; see ``base``): pose [7] = (tx, ty, tz, rx, g1 pinch, g2 scoop, g3 thumb) in RECORDED
units, the unclipped running sum of the actions from the recorded initial pose. Joint targets =
clip(scale * pose + offset, lo, hi) with the fitted ``PoseMap`` (``fit_pose_map``). The active item (mocap)
attaches to the hand while the closure max(pinch, scoop) >= 0.6 and the hand reference point is within
``grasp_dist`` = 0.065 of the item, keeping the offset it had at the attach moment **(ours: no snap, so the
item never jumps)**; when the closure drops below 0.6 it detaches and stays where it is. The same rule is
applied at ``reset`` **(ours)**. Measurements: ``d_item`` (hand reference point <-> item), ``d_target``
(item <-> target point), ``roll``, ``pinch``, ``scoop``, ``thumb`` (recorded-unit pose[3..6]). Proprio: the
pose [7] (recorded units).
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
from brainvla_jax.envs.camera_view import subtree_in_view
from brainvla_jax.envs.d1_pose_map import TARGET_RANGES, default_pose_map, fit_pose_map  # noqa: F401

DIM_NAMES = ("tx", "ty", "tz", "rx", "g1", "g2", "g3")
JOINT_NAMES = ("tx", "ty", "tz", "roll", "pinch", "scoop", "thumb")
JOINT_RANGES = np.array(  # pose order (tx, ty, tz, roll, pinch, scoop, thumb)
    [[-0.55, 0.55], [-0.35, 0.35], [-0.35, 0.35], [0.35, 3.14], [0.0, 1.1], [0.0, 1.1], [-3.14, 3.14]], np.float64
)
HAND_ROOT = (0.52, 0.28, 0.93)
BOARD_POS = (0.0, 0.10, 0.95)
BOARD_EULER = (0.0, 0.0, -1.6)
SOURCE_SIZE = (0.028, 0.045)  # radius, half-length
TARGET_SIZE = (0.045, 0.006)
ITEM_SIZE = (0.0295, 0.0465)  # active (mocap) item, ours: covers a board source
ACTIVE_TARGET_SIZE = (0.0455, 0.0065)  # active target disc, ours: covers a board target
TARGET_DROP = ITEM_SIZE[1] + ACTIVE_TARGET_SIZE[1]  # disc centre is this far below the target point
BOARD_HALF = (0.22, 0.11, 0.01)
SLOT_X = (-0.15, -0.05, 0.05, 0.15)  # board-local x of the four pairs
SOURCE_Y, TARGET_Y = 0.055, -0.055  # board-local y of sources / targets
LIFT = 0.001  # objects float 1 mm above the plate: no coplanar faces
GRASP_DIST = 0.065
CLOSURE_THRESHOLD = 0.6
_RGBA = {
    "floor": "0.36 0.38 0.42 1",
    "wall_back": "0.78 0.78 0.74 1",
    "wall_left": "0.70 0.73 0.78 1",
    "wall_right": "0.74 0.70 0.78 1",
    "board": "0.55 0.42 0.30 1",
    "pedestal": "0.42 0.42 0.46 1",
    "source": "0.62 0.12 0.12 1",
    "target": "0.15 0.55 0.22 1",
    "item": "0.95 0.10 0.10 1",
    "active_target": "0.10 0.85 0.25 1",
    "wrist": "0.45 0.47 0.55 1",
    "palm": "0.90 0.72 0.60 1",
    "index": "0.86 0.62 0.50 1",
    "middle": "0.82 0.60 0.48 1",
    "ring": "0.78 0.56 0.46 1",
    "little": "0.74 0.53 0.44 1",
    "thumb": "0.94 0.66 0.52 1",
}


def _slots_xml(c: dict) -> list[str]:
    """The board's source and target slots (geoms + sites), one MJCF fragment per slot."""
    bz = BOARD_HALF[2] + LIFT
    slots = []
    for i, x in enumerate(SLOT_X):
        slots.append(
            f'      <geom name="source{i}" type="cylinder" size="{SOURCE_SIZE[0]} {SOURCE_SIZE[1]}" '
            f'pos="{x} {SOURCE_Y} {bz + SOURCE_SIZE[1]:.4f}" rgba="{c["source"]}"/>\n'
            f'      <site name="source{i}" pos="{x} {SOURCE_Y} {bz + SOURCE_SIZE[1]:.4f}"/>\n'
            f'      <geom name="target{i}" type="cylinder" size="{TARGET_SIZE[0]} {TARGET_SIZE[1]}" '
            f'pos="{x} {TARGET_Y} {bz + TARGET_SIZE[1]:.4f}" rgba="{c["target"]}"/>\n'
            f'      <site name="target{i}" pos="{x} {TARGET_Y} {bz + TARGET_SIZE[1] + TARGET_DROP:.4f}"/>\n'
        )
    return slots


def _hand_xml(c: dict, r) -> str:
    """The hand body of :func:`mjcf`: 3 slides + roll, pinch (index, middle), scoop (ring, little), thumb."""
    return f"""    <body name="hand" pos="{HAND_ROOT[0]} {HAND_ROOT[1]} {HAND_ROOT[2]}">
      <inertial pos="0 0 0" mass="0.05" diaginertia="2e-5 2e-5 2e-5"/>
      <joint name="tx" type="slide" axis="1 0 0" range="{r[0, 0]} {r[0, 1]}"/>
      <joint name="ty" type="slide" axis="0 1 0" range="{r[1, 0]} {r[1, 1]}"/>
      <joint name="tz" type="slide" axis="0 0 1" range="{r[2, 0]} {r[2, 1]}"/>
      <body name="wrist">
        <joint name="roll" type="hinge" axis="1 0 0" range="{r[3, 0]} {r[3, 1]}"/>
        <geom name="wrist" type="capsule" fromto="0.035 0 0 -0.015 0 0" size="0.018" rgba="{c["wrist"]}"/>
        <geom name="palm" type="box" pos="-0.06 0 0" size="0.045 0.013 0.042" rgba="{c["palm"]}"/>
        <site name="hand_ref" pos="-0.13 -0.035 0"/>
        <body name="pinch" pos="-0.105 0 0.02">
          <joint name="pinch" type="hinge" axis="0 0 1" range="{r[4, 0]} {r[4, 1]}"/>
          <geom name="index" type="capsule" fromto="0 0 0.011 -0.075 0 0.011" size="0.0085" rgba="{c["index"]}"/>
          <geom name="middle" type="capsule" fromto="0 0 -0.009 -0.08 0 -0.009" size="0.0085" rgba="{c["middle"]}"/>
        </body>
        <body name="scoop" pos="-0.105 0 -0.02">
          <joint name="scoop" type="hinge" axis="0 0 1" range="{r[5, 0]} {r[5, 1]}"/>
          <geom name="ring" type="capsule" fromto="0 0 0.009 -0.072 0 0.009" size="0.0082" rgba="{c["ring"]}"/>
          <geom name="little" type="capsule" fromto="0 0 -0.011 -0.058 0 -0.011" size="0.0075" rgba="{c["little"]}"/>
        </body>
        <body name="thumb" pos="-0.03 -0.012 0.042">
          <joint name="thumb" type="hinge" axis="1 0 0" range="{r[6, 0]} {r[6, 1]}"/>
          <geom name="thumb" type="capsule" fromto="0 0 0 -0.05 -0.03 0.02" size="0.0105" rgba="{c["thumb"]}"/>
        </body>
      </body>
    </body>
"""


def mjcf(offsamples: int | None = None) -> str:
    """The D1 scene as MJCF text (open it with ``python -m mujoco.viewer``).

    Args:
      offsamples: optional ``<visual><quality offsamples>``; 0 turns off MuJoCo's multisampling for
        pixel-exact comparisons (default: MuJoCo's 4).
    """
    c = _RGBA
    q = "" if offsamples is None else f'\n    <quality offsamples="{int(offsamples)}"/>'
    slots = _slots_xml(c)
    r = JOINT_RANGES
    return f"""<mujoco model="brainvla_d1_hand">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.02" gravity="0 0 0" integrator="implicitfast">
    <flag contact="disable" limit="disable"/>
  </option>
  <visual>
    <headlight ambient="0.1 0.1 0.1" diffuse="0.4 0.4 0.4" specular="0 0 0"/>{q}
  </visual>
  <default>
    <geom contype="0" conaffinity="0" density="100"/>
    <site group="4" size="0.005"/>
    <velocity kv="30" ctrlrange="-8 8"/>
  </default>
  <worldbody>
    <light name="top" directional="true" castshadow="false" pos="0.3 0.3 2.5" dir="-0.25 -0.15 -1"
           diffuse="0.5 0.5 0.5" ambient="0 0 0" specular="0 0 0"/>
    <geom name="floor" type="plane" size="2 2 0.05" rgba="{c["floor"]}"/>
    <geom name="wall_back" type="box" pos="-0.62 0.35 1.0" size="0.02 0.99 1.0" rgba="{c["wall_back"]}"/>
    <geom name="wall_left" type="box" pos="0.39 -0.62 1.0" size="0.99 0.02 1.0" rgba="{c["wall_left"]}"/>
    <geom name="wall_right" type="box" pos="0.39 1.32 1.0" size="0.99 0.02 1.0" rgba="{c["wall_right"]}"/>
    <camera name="front" pos="1.06 0.72 1.00" xyaxes="0.72 -1.10 0 0.05 0.02 -0.99" fovy="45"/>
    <camera name="closeup" pos="0.98 0.58 1.08" xyaxes="0.64 -0.77 0 0.24 0.16 -0.96" fovy="45"/>
    <camera name="workspace" pos="1.06 0.72 1.00" xyaxes="0.431 -0.901 -0.037 0.224 0.147 -0.963" fovy="21"/>
    <body name="board" pos="{BOARD_POS[0]} {BOARD_POS[1]} {BOARD_POS[2]}" euler="{BOARD_EULER[0]} {BOARD_EULER[1]} {BOARD_EULER[2]}">
      <geom name="board" type="box" size="{BOARD_HALF[0]} {BOARD_HALF[1]} {BOARD_HALF[2]}" rgba="{c["board"]}"/>
      <geom name="pedestal" type="box" size="0.03 0.03 0.47" pos="0 0 -0.48" rgba="{c["pedestal"]}"/>
{"".join(slots)}    </body>
    <body name="item" mocap="true" pos="0.05 0.15 1.02">
      <geom name="item" type="cylinder" size="{ITEM_SIZE[0]} {ITEM_SIZE[1]}" rgba="{c["item"]}"/>
    </body>
    <body name="target" mocap="true" pos="-0.05 0.15 0.968">
      <geom name="target" type="cylinder" size="{ACTIVE_TARGET_SIZE[0]} {ACTIVE_TARGET_SIZE[1]}" rgba="{c["active_target"]}"/>
    </body>
{_hand_xml(c, r)}  </worldbody>
  <actuator>
{"".join(f'    <velocity name="{j}" joint="{j}"/>{chr(10)}' for j in JOINT_NAMES)}  </actuator>
</mujoco>
"""


@functools.lru_cache(maxsize=4)
def mj_model(offsamples: int | None = None) -> mujoco.MjModel:
    """Compiled ``mujoco.MjModel`` of ``mjcf(offsamples)`` (cached; do not mutate)."""
    return mujoco.MjModel.from_xml_string(mjcf(offsamples))


@functools.lru_cache(maxsize=1)
def _board_locations_np():
    m = mj_model()
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    sid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, n)  # noqa: E731
    src = np.stack([d.site_xpos[sid(f"source{i}")] for i in range(4)]).astype(np.float32)
    tgt = np.stack([d.site_xpos[sid(f"target{i}")] for i in range(4)]).astype(np.float32)
    return src, tgt


def board_locations() -> tuple[np.ndarray, np.ndarray]:
    """World coordinates of the 4 source and 4 target locations: (sources [4, 3], targets [4, 3]).

    Sources are item centres (an item standing on the board there); targets are target points
    (the item centre when it rests on that target), matching ``EnvInit.item_pos`` / ``target_pos``.
    """
    src, tgt = _board_locations_np()
    return src.copy(), tgt.copy()


def hand_in_front_view(qpos, crop_area: float = 0.9, camera: str = "front") -> float:
    """How far out the hand reaches at joint position ``qpos`` [7], in half-widths of the observation crop (< 1:
    in view); ``envs.camera_view.subtree_in_view`` of the hand and ``hand_ref``."""
    return subtree_in_view(mj_model(), qpos, "hand", camera, crop_area, sites=("hand_ref",))


@struct.dataclass(kw_only=True)
class D1Params(base.EnvParams):
    """D1 params: the shared ones plus the item/target rule's constants."""

    target_drop: jax.Array  # float32 [3] target disc centre = target point + target_drop
    grasp_dist: jax.Array  # float32 [] attach distance (0.065)
    attach_closure: jax.Array  # float32 [] closure needed to attach (0.6)
    release_closure: jax.Array  # float32 [] closure below which the item detaches (0.6)
    ref_site: int = struct.field(pytree_node=False, default=-1)  # hand reference site id


@struct.dataclass(kw_only=True)
class D1Init(base.EnvInit):
    """pose0 [7] recorded units; item_pos [3] item centre (world); target_pos [3] target point = where the
    item centre is when it rests on the target (the disc is drawn ``target_drop`` below it)."""

    item_pos: jax.Array
    target_pos: jax.Array


@struct.dataclass(kw_only=True)
class D1State(base.EnvState):
    """pose: recorded-unit pose [7] (unclipped); mocap_pos: (item, target disc)."""

    attached: jax.Array  # bool []  item attached to the hand
    offset: jax.Array  # float32 [3] item - hand reference point at the attach moment
    hand_ref: jax.Array  # float32 [3] hand reference point (world) in this state


def _attach(params: D1Params, pose, ref, mocap_pos, attached, offset):
    """The attach/detach rule; returns (mocap_pos, attached, offset)."""
    item = mocap_pos[params.item_mocap]
    closure = jnp.maximum(pose[4], pose[5])
    near = jnp.linalg.norm(ref - item) <= params.grasp_dist
    attach_now = (~attached) & (closure >= params.attach_closure) & near
    release_now = attached & (closure < params.release_closure)
    attached_new = (attached & ~release_now) | attach_now
    offset = jnp.where(attach_now, item - ref, offset)
    item_new = jnp.where(attached_new, ref + offset, item)
    return mocap_pos.at[params.item_mocap].set(item_new), attached_new, offset


def reset(params: D1Params, init: D1Init) -> D1State:
    """Initial state of one episode (see ``D1Init``)."""
    D = params.dim
    base.check_vec("init.pose0", init.pose0, D)
    f32 = jnp.float32
    pose = jnp.asarray(init.pose0, f32)
    qpos = jnp.asarray(params.data0.qpos).at[:D].set(base.joint_targets(params, pose))
    mocap = jnp.asarray(params.data0.mocap_pos)
    mocap = mocap.at[params.item_mocap].set(jnp.asarray(init.item_pos, f32))
    mocap = mocap.at[params.target_mocap].set(jnp.asarray(init.target_pos, f32) + params.target_drop)
    ref = base.kinematics(params, qpos, mocap).site_xpos[params.ref_site]
    mocap, attached, offset = _attach(params, pose, ref, mocap, jnp.array(False), jnp.zeros(3, f32))
    return D1State(pose=pose, qpos=qpos.astype(f32), qvel=jnp.zeros(params.model.nv, f32),
                   mocap_pos=mocap.astype(f32), attached=attached, offset=offset, hand_ref=ref.astype(f32),
                   t=jnp.array(0, jnp.int32))


def step(params: D1Params, state: D1State, action) -> D1State:
    """Advance one world by one 20 ms bin. action: float [7] recorded-unit velocity."""
    base.check_vec("action", action, params.dim)
    pose = state.pose + jnp.asarray(action, jnp.float32)
    qpos, qvel = base.track(params, state, base.joint_targets(params, pose))
    ref = base.kinematics(params, qpos, state.mocap_pos).site_xpos[params.ref_site]
    mocap, attached, offset = _attach(params, pose, ref, state.mocap_pos, state.attached, state.offset)
    return D1State(pose=pose, qpos=qpos, qvel=qvel, mocap_pos=mocap, attached=attached, offset=offset,
                   hand_ref=ref, t=state.t + 1)


def proprio(params: D1Params, state: D1State):
    """Proprioceptive state [7]: the pose (recorded units)."""
    return state.pose


def measurements(params: D1Params, state: D1State) -> dict:
    """Per-state scalars of the D1 success criteria."""
    item = state.mocap_pos[params.item_mocap]
    target = state.mocap_pos[params.target_mocap] - params.target_drop
    return {
        "d_item": jnp.linalg.norm(state.hand_ref - item),
        "d_target": jnp.linalg.norm(item - target),
        "roll": state.pose[3],
        "pinch": state.pose[4],
        "scoop": state.pose[5],
        "thumb": state.pose[6],
    }


def make_params(
    mode: base.Mode = "kinematic",
    pose_map: base.PoseMap | None = None,
    grasp_dist: float = GRASP_DIST,
    attach_closure: float = CLOSURE_THRESHOLD,
    release_closure: float = CLOSURE_THRESHOLD,
) -> D1Params:
    """D1Params for D1 (mode ``"kinematic"`` or ``"actuated"``; ``pose_map`` from ``fit_pose_map``)."""
    base.check_mode(mode)
    m = mj_model()
    pm = default_pose_map() if pose_map is None else pose_map
    if np.shape(pm.scale) != (7,) or np.shape(pm.offset) != (7,):
        raise ValueError(f"expected a PoseMap with scale/offset [7], got {np.shape(pm.scale)}/{np.shape(pm.offset)}")
    mx = mjx.put_model(m, impl="jax")
    jid = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in JOINT_NAMES]
    if [int(m.jnt_qposadr[j]) for j in jid] != list(range(7)):
        raise RuntimeError("D1 MJCF joint order must match the pose order")
    mocap = lambda n: int(m.body_mocapid[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n)])  # noqa: E731
    f = lambda x: jnp.asarray(np.asarray(x, np.float32))  # noqa: E731
    return D1Params(
        model=mx,
        data0=mjx.make_data(mx, impl="jax"),
        pose_map=base.PoseMap(scale=f(pm.scale), offset=f(pm.offset)),
        jnt_lo=f(m.jnt_range[jid, 0]),
        jnt_hi=f(m.jnt_range[jid, 1]),
        ctrl_lo=f(m.actuator_ctrlrange[:, 0]),
        ctrl_hi=f(m.actuator_ctrlrange[:, 1]),
        target_drop=f([0.0, 0.0, -TARGET_DROP]),
        grasp_dist=f(grasp_dist),
        attach_closure=f(attach_closure),
        release_closure=f(release_closure),
        scene="d1",
        mode=mode,
        dim=7,
        ref_site=mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "hand_ref"),
        item_mocap=mocap("item"),
        target_mocap=mocap("target"),
    )


def make_init(pose0, item_pos, target_pos) -> D1Init:
    """D1Init for one episode: pose0 [7] recorded units, item_pos [3], target_pos [3] (world)."""
    f = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    return D1Init(pose0=f(pose0), item_pos=f(item_pos), target_pos=f(target_pos))


def snap(point, locations, tol: float):
    """``point`` [3] moved to the nearest of ``locations`` [k, 3] if it is within ``tol``, else unchanged."""
    point = np.asarray(point, np.float32)
    dist = np.linalg.norm(np.asarray(locations) - point, axis=1)
    i = int(np.argmin(dist))
    return (np.asarray(locations[i], np.float32) if dist[i] <= tol else point), (i if dist[i] <= tol else -1)


@jax.jit
def _replay(params: D1Params, init: D1Init, actions):
    s0 = reset(params, init)

    def body(s, a):
        s = step(params, s, a)
        return s, (s.hand_ref, s.mocap_pos[params.item_mocap], s.attached)

    _, (ref, item, att) = jax.lax.scan(body, s0, actions)
    return (
        jnp.concatenate([s0.hand_ref[None], ref]),
        jnp.concatenate([s0.mocap_pos[params.item_mocap][None], item]),
        jnp.concatenate([s0.attached[None], att]),
    )


def replay(params: D1Params, poses, item_pos, target_pos):
    """Replay a recorded pose sequence [T, 7] (actions = its differences) from ``reset``.

    Returns numpy (hand_ref [T, 3], item [T, 3], attached [T]) of the states 0..T-1. The sequence is
    padded to a power-of-two length internally so that few lengths compile.
    """
    poses = np.asarray(poses, np.float32)
    if poses.ndim != 2 or poses.shape[1] != 7 or poses.shape[0] < 1:
        raise ValueError(f"expected poses [T, 7] with T >= 1, got shape {poses.shape}")
    T = poses.shape[0]
    n = max(1, int(2 ** np.ceil(np.log2(max(T - 1, 1)))))
    actions = np.zeros((n, 7), np.float32)
    actions[: T - 1] = np.diff(poses, axis=0)
    init = make_init(poses[0], item_pos, target_pos)
    ref, item, att = _replay(params, init, jnp.asarray(actions))
    return np.asarray(ref)[:T], np.asarray(item)[:T], np.asarray(att)[:T]


def placement_from_replay(params: D1Params, poses, grasp_end: int, carry_end: int, snap_tol: float = 0.03):
    """Place the active item and target of a trial from its ground-truth replay (ours, spec).

    H1 records no object positions. The item goes where the GT hand reference point is at the end
    of the trial's grasp segment (state index ``grasp_end``); the GT replay is then run with the item
    there and the target point goes where the GT item is at ``carry_end`` (the end of carry/release)
    — the hand reference point at that bin if the item is not attached then. Each is snapped to
    the nearest of the four board locations (``board_locations``) only if within ``snap_tol``.

    Args:
      params: D1 EnvParams (its PoseMap defines the replay).
      poses: float [T, 7] recorded poses of the trial (the episode's states 0..T-1).
      grasp_end, carry_end: state indices in [0, T).
    Returns:
      (item_pos [3], target_pos [3]) numpy float32, world coordinates, for ``make_init``.
    """
    if not isinstance(params, D1Params):
        raise ValueError(f"placement_from_replay is for the D1 scene (D1Params), got {type(params).__name__}")
    poses = np.asarray(poses, np.float32)
    T = poses.shape[0] if poses.ndim == 2 else 0
    for name, k in (("grasp_end", grasp_end), ("carry_end", carry_end)):
        if not 0 <= int(k) < max(T, 1) or T == 0:
            raise ValueError(f"expected {name} in [0, {T}) for poses of shape {poses.shape}, got {k}")
    src, tgt = board_locations()
    far = np.array([0.0, 0.0, -10.0], np.float32)  # item out of reach: the first replay only needs hand_ref
    ref, _, _ = replay(params, poses, far, far)
    item_pos, _ = snap(ref[int(grasp_end)], src, snap_tol)
    ref, item, att = replay(params, poses, item_pos, far)
    end = item[int(carry_end)] if att[int(carry_end)] else ref[int(carry_end)]
    target_pos, _ = snap(end, tgt, snap_tol)
    return item_pos.astype(np.float32), target_pos.astype(np.float32)


def episode_init(ep) -> D1Init:
    """The init of a store episode (keys init_pose, item_pos, target_pos)."""
    return make_init(ep["init_pose"], ep["item_pos"], ep["target_pos"])


SCENE = base.Scene(name="d1", dim=7, joint_names=JOINT_NAMES,
                   fits_pose_map=True, make_params=make_params, episode_init=episode_init, reset=reset, step=step,
                   proprio=proprio, measurements=measurements, mj_model=mj_model, mjcf=mjcf)
