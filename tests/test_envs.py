"""D1/D2 scenes and pure MJX env steps: paper geometry, no-NaN vmapped rollouts, MJX vs C MuJoCo
kinematics, clipping, attach/detach, step_chunk, pose-map fitting and item/target placement."""

import functools
import itertools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

import brainvla_jax.envs as envs
from brainvla_jax.envs import base, d1_hand, d2_fingers

B = 16  # vmap batch (XLA:CPU deadlock note in platform.md: keep <= 64)


@functools.lru_cache(maxsize=None)
def params(scene, mode="kinematic"):
    return envs.make_params(scene, mode)


@functools.lru_cache(maxsize=None)
def jit_reset():
    return jax.jit(envs.reset)


@functools.lru_cache(maxsize=None)
def jit_step():
    return jax.jit(envs.step)


@functools.lru_cache(maxsize=None)
def jit_chunk():
    return jax.jit(envs.step_chunk)


def _init(scene, pose0, item=(0.05, 0.15, 1.006), target=(-0.05, 0.15, 1.02), goal=(0.5, 0.5)):
    if scene == "d1":
        return d1_hand.make_init(pose0, item, target)
    return d2_fingers.make_init(pose0, goal)


def _ranges(scene):
    return d1_hand.JOINT_RANGES if scene == "d1" else np.array([d2_fingers.JOINT_RANGE] * 2)


# ------------------------------------------------------------------ scene definitions (paper tables)


def test_d1_mjcf_matches_paper_table():
    m = mujoco.MjModel.from_xml_string(d1_hand.mjcf())
    assert m.opt.timestep == pytest.approx(0.02)
    np.testing.assert_array_equal(m.opt.gravity, 0.0)
    assert m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT
    assert (m.geom_contype == 0).all() and (m.geom_conaffinity == 0).all()
    jr = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j): tuple(m.jnt_range[j]) for j in range(m.njnt)}
    assert jr == {
        "tx": (-0.55, 0.55),
        "ty": (-0.35, 0.35),
        "tz": (-0.35, 0.35),
        "roll": (0.35, 3.14),
        "thumb": (-3.14, 3.14),
        "pinch": (0.0, 1.1),
        "scoop": (0.0, 1.1),
    }
    assert [int(m.jnt_qposadr[mujoco.mj_name2id(m, 3, n)]) for n in d1_hand.JOINT_NAMES] == list(range(7))
    body = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n)  # noqa: E731
    np.testing.assert_allclose(m.body_pos[body("hand")], [0.52, 0.28, 0.93])
    np.testing.assert_allclose(m.body_pos[body("board")], [0.0, 0.10, 0.95])
    q = np.zeros(4)
    mujoco.mju_euler2Quat(q, np.array([0.0, 0.0, -1.6]), "xyz")
    np.testing.assert_allclose(m.body_quat[body("board")], q, atol=1e-12)
    geom = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n)  # noqa: E731
    for i in range(4):
        assert m.geom_type[geom(f"source{i}")] == mujoco.mjtGeom.mjGEOM_CYLINDER
        np.testing.assert_allclose(m.geom_size[geom(f"source{i}")][:2], [0.028, 0.045])
        np.testing.assert_allclose(m.geom_size[geom(f"target{i}")][:2], [0.045, 0.006])
        assert m.geom_rgba[geom(f"source{i}")][0] > 0.5 > m.geom_rgba[geom(f"source{i}")][1]  # red
        assert m.geom_rgba[geom(f"target{i}")][1] > 0.5 > m.geom_rgba[geom(f"target{i}")][0]  # green
    assert m.nmocap == 2 and m.body_mocapid[body("item")] >= 0 and m.body_mocapid[body("target")] >= 0
    cam = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, n)  # noqa: E731
    for name, pos, xy in (
        ("front", (1.06, 0.72, 1.00), (0.72, -1.10, 0, 0.05, 0.02, -0.99)),
        ("closeup", (0.98, 0.58, 1.08), (0.64, -0.77, 0, 0.24, 0.16, -0.96)),
    ):
        c = cam(name)
        np.testing.assert_allclose(m.cam_pos[c], pos)
        x = np.array(xy[:3]) / np.linalg.norm(xy[:3])
        mat = np.zeros(9)
        mujoco.mju_quat2Mat(mat, m.cam_quat[c])
        np.testing.assert_allclose(mat.reshape(3, 3)[:, 0], x, atol=1e-6)  # camera x axis = given x
        assert m.cam_fovy[c] == pytest.approx(45.0)
    # floor plane + three walls, every geom a primitive the ray caster supports with distinct rgba
    assert m.geom_type[geom("floor")] == mujoco.mjtGeom.mjGEOM_PLANE
    assert all(geom(n) >= 0 for n in ("wall_back", "wall_left", "wall_right"))
    hand = [g for g in range(m.ngeom) if m.geom_bodyid[g] >= body("hand")]
    assert len({tuple(m.geom_rgba[g]) for g in hand}) == len(hand)
    np.testing.assert_allclose(m.actuator_gainprm[:, 0], 30.0)
    np.testing.assert_allclose(m.actuator_ctrlrange, [[-8, 8]] * 7)


def test_d2_mjcf_matches_paper_table():
    m = mujoco.MjModel.from_xml_string(d2_fingers.mjcf())
    assert m.opt.timestep == pytest.approx(0.02)
    np.testing.assert_array_equal(m.opt.gravity, 0.0)
    assert m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT
    assert m.njnt == 2 and m.nq == 2
    for n in ("index", "mrs"):
        j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)
        assert m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE
        np.testing.assert_allclose(m.jnt_range[j], [0.0, 1.35])
    hand = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "hand")
    np.testing.assert_allclose(m.body_pos[hand], [0.08, 0.0, 0.035])
    q = np.zeros(4)
    mujoco.mju_euler2Quat(q, np.array([-0.8236, 0.0, -0.3491]), "xyz")
    np.testing.assert_allclose(m.body_quat[hand], q, atol=1e-12)
    geom = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n)  # noqa: E731
    assert m.geom_size[geom("index_target")][0] == pytest.approx(0.018)
    assert m.geom_size[geom("mrs_target")][0] == pytest.approx(0.020)
    assert m.geom_type[geom("thumb")] == mujoco.mjtGeom.mjGEOM_CAPSULE
    assert m.body_dofnum[m.geom_bodyid[geom("thumb")]] == 0  # fixed thumb
    for name, pos in (("front", (0.05, -0.70, 0.32)), ("top", (0.02, 0, 0.72)), ("closeup", (-0.04, -0.53, 0.25))):
        c = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, name)
        np.testing.assert_allclose(m.cam_pos[c], pos)
        assert m.cam_mode[c] == mujoco.mjtCamLight.mjCAMLIGHT_TARGETBODY and m.cam_targetbodyid[c] == hand
    np.testing.assert_allclose(m.actuator_gainprm[:, 0], 30.0)
    np.testing.assert_allclose(m.actuator_ctrlrange, [[-8, 8]] * 2)


# ------------------------------------------------------------------ rollouts


@functools.lru_cache(maxsize=None)
def _rollout_fn(scene, mode):
    p = params(scene, mode)

    def one(init, actions):
        s = envs.reset(p, init)

        def body(s, a):
            s = envs.step(p, s, a)
            return s, (s.qpos, envs.measurements(p, s), envs.proprio(p, s))

        return jax.lax.scan(body, s, actions)

    return jax.jit(jax.vmap(one))


@functools.lru_cache(maxsize=None)
def _random_rollout(scene, mode):
    """100 random-action steps of B worlds (same seed for both modes)."""
    rng = np.random.default_rng(0)
    D = 7 if scene == "d1" else 2
    actions = rng.normal(0.0, 0.05, (B, 100, D)).astype(np.float32)
    pose0 = rng.uniform(-0.3, 0.3, (B, D)) if scene == "d1" else rng.uniform(0, 1, (B, D))
    inits = jax.vmap(lambda p0: _init(scene, p0))(jnp.asarray(pose0, jnp.float32))
    final, (qpos, meas, prop) = _rollout_fn(scene, mode)(inits, jnp.asarray(actions))
    return pose0, actions, final, qpos, meas, prop


@pytest.mark.parametrize("mode", ["kinematic", "actuated"])
@pytest.mark.parametrize("scene", ["d1", "d2"])
def test_random_actions_vmap_100_steps_no_nan(scene, mode):
    pose0, actions, final, qpos, meas, prop = _random_rollout(scene, mode)
    D = actions.shape[-1]
    leaves = jax.tree_util.tree_leaves((final, qpos, meas, prop))
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in leaves if jnp.issubdtype(x.dtype, jnp.floating))
    lo, hi = _ranges(scene)[:, 0], _ranges(scene)[:, 1]
    q = np.asarray(qpos)[..., :D]
    tol = 1e-6 if mode == "kinematic" else 0.02  # servo tracking of clipped targets
    assert (q >= lo - tol).all() and (q <= hi + tol).all()
    assert np.asarray(final.t).tolist() == [100] * B
    if scene == "d1":  # pose is the unclipped running sum of the actions
        np.testing.assert_allclose(final.pose, pose0 + actions.sum(1), atol=1e-4)
        assert set(meas) == {"d_item", "d_target", "roll", "pinch", "scoop", "thumb"}
    else:
        assert set(meas) == {"x"} and meas["x"].shape == (B, 100, 2)


@pytest.mark.parametrize("scene", ["d1", "d2"])
def test_actuated_tracks_kinematic_targets(scene):
    """kv = 30 velocity servos + implicitfast follow the replay joint targets on the light hands."""
    qk = np.asarray(_random_rollout(scene, "kinematic")[3])
    qa = np.asarray(_random_rollout(scene, "actuated")[3])
    err = np.abs(qk - qa)
    # the mean error is tiny; the worst case is a 2.4-sigma D2 step above the ctrlrange (8 rad/s * 0.02 s)
    assert err.max() < 0.15 and err.mean() < 0.005, (err.max(), err.mean())
    assert np.abs(np.asarray(_random_rollout(scene, "actuated")[2].qvel)).max() > 0  # real dynamics


# ------------------------------------------------------------------ MJX vs C MuJoCo


@pytest.mark.parametrize("scene", ["d1", "d2"])
def test_mjx_kinematics_matches_mujoco(scene):
    m = d1_hand.mj_model() if scene == "d1" else d2_fingers.mj_model()
    p = params(scene)
    rng = np.random.default_rng(1)
    n = 8
    qpos = rng.uniform(m.jnt_range[:, 0], m.jnt_range[:, 1], (n, m.nq)).astype(np.float32)
    mocap = rng.uniform(-0.3, 0.3, (n, m.nmocap, 3)).astype(np.float32) + np.float32([0.0, 0.1, 0.9])

    @jax.jit
    def fk(q, mp):
        d = jax.vmap(lambda a, b: mjx.camlight(p.model, base.kinematics(p, a, b)))(q, mp)
        return d.site_xpos, d.geom_xpos, d.geom_xmat, d.cam_xpos, d.cam_xmat

    site, gpos, gmat, cpos, cmat = map(np.asarray, fk(jnp.asarray(qpos), jnp.asarray(mocap)))
    d = mujoco.MjData(m)
    for i in range(n):
        d.qpos[:] = qpos[i]
        d.mocap_pos[:] = mocap[i]
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_camlight(m, d)
        np.testing.assert_allclose(site[i], d.site_xpos, atol=1e-5)
        np.testing.assert_allclose(gpos[i], d.geom_xpos, atol=1e-5)
        np.testing.assert_allclose(gmat[i].reshape(-1, 9), d.geom_xmat, atol=1e-5)
        np.testing.assert_allclose(cpos[i], d.cam_xpos, atol=1e-5)
        np.testing.assert_allclose(cmat[i].reshape(-1, 9), d.cam_xmat, atol=1e-5)


# ------------------------------------------------------------------ semantics


def test_step_chunk_equals_eight_single_steps():
    rng = np.random.default_rng(2)
    for scene in ("d1", "d2"):
        p = params(scene)
        D = p.dim
        s0 = jit_reset()(p, _init(scene, np.full(D, 0.2, np.float32)))
        acts = jnp.asarray(rng.normal(0, 0.05, (8, D)), jnp.float32)
        sc, meas = jit_chunk()(p, s0, acts)
        s = s0
        for k in range(8):
            s = jit_step()(p, s, acts[k])
            for key, v in envs.measurements(p, s).items():
                np.testing.assert_allclose(meas[key][k], v, atol=1e-6)
        for a, b in zip(jax.tree_util.tree_leaves(sc), jax.tree_util.tree_leaves(s)):
            np.testing.assert_allclose(a, b, atol=1e-6)


def test_joint_clipping_and_pose_semantics():
    p = params("d1")
    s = jit_reset()(p, _init("d1", np.zeros(7)))
    big = jnp.asarray([10.0, -10.0, 10.0, 10.0, 10.0, -10.0, 10.0], jnp.float32)
    s = jit_step()(p, s, big)
    lo, hi = d1_hand.JOINT_RANGES[:, 0], d1_hand.JOINT_RANGES[:, 1]
    np.testing.assert_allclose(s.qpos, np.where(np.asarray(big) > 0, hi, lo), atol=1e-6)
    np.testing.assert_allclose(s.pose, big, atol=1e-6)  # recorded-unit pose is not clipped
    s = jit_step()(p, s, -0.5 * big)  # still beyond the range: stays clipped
    np.testing.assert_allclose(s.qpos, np.where(np.asarray(big) > 0, hi, lo), atol=1e-6)
    s = jit_step()(p, s, -0.5 * big)  # back at pose 0 -> joint = offset (the sub-range centre)
    np.testing.assert_allclose(s.qpos, d1_hand.TARGET_RANGES.mean(1), atol=1e-5)
    # D2: x = clip(x + v, 0, 1) at every step; joints = 1.35 x
    p2 = params("d2")
    s2 = jit_reset()(p2, _init("d2", [1.7, -0.2]))  # x0 is clipped at reset, like the metrics' x_0
    np.testing.assert_allclose(s2.pose, [1.0, 0.0])
    s2 = jit_step()(p2, s2, jnp.asarray([0.5, -0.5]))
    np.testing.assert_allclose(s2.pose, [1.0, 0.0])
    s2 = jit_step()(p2, s2, jnp.asarray([-0.25, 0.25]))
    np.testing.assert_allclose(s2.pose, [0.75, 0.25])
    np.testing.assert_allclose(s2.qpos, [0.75 * 1.35, 0.25 * 1.35], atol=1e-6)
    np.testing.assert_allclose(envs.measurements(p2, s2)["x"], [0.75, 0.25])
    np.testing.assert_allclose(envs.proprio(p2, s2), [0.75, 0.25])


@jax.jit
def _ref_point_jit(p, pose):
    q = base.joint_targets(p, pose)
    return base.kinematics(p, q, p.data0.mocap_pos).site_xpos[p.ref_site]


def _ref_point(p, pose):
    return np.asarray(_ref_point_jit(p, jnp.asarray(pose, jnp.float32)))


def test_attach_follow_release():
    p = params("d1")
    pose0 = np.zeros(7, np.float32)
    ref0 = _ref_point(p, pose0)
    item = ref0 + np.float32([0.03, 0.0, 0.0])  # within the 0.065 grasp distance
    s = jit_reset()(p, d1_hand.make_init(pose0, item, (0.0, 0.0, 0.0)))
    assert not bool(s.attached)
    m = envs.measurements(p, s)
    assert float(m["d_item"]) == pytest.approx(0.03, abs=1e-5)
    close = np.zeros(7, np.float32)
    close[4] = 0.35  # pinch 0.35 -> 0.7 over two steps
    s = jit_step()(p, s, close)
    assert not bool(s.attached)  # closure 0.35 < 0.6
    s = jit_step()(p, s, close)
    assert bool(s.attached)
    np.testing.assert_allclose(s.mocap_pos[p.item_mocap], item, atol=1e-6)  # no jump at attach
    move = np.zeros(7, np.float32)
    move[:3] = [-0.05, 0.02, 0.03]
    for _ in range(3):
        s = jit_step()(p, s, move)
    np.testing.assert_allclose(s.mocap_pos[p.item_mocap], item + 3 * move[:3], atol=1e-5)  # follows, offset kept
    assert float(envs.measurements(p, s)["d_item"]) == pytest.approx(0.03, abs=1e-5)
    # scoop alone also holds it (closure = max(pinch, scoop)); then release below 0.6
    swap = np.zeros(7, np.float32)
    swap[4], swap[5] = -0.5, 0.65
    s = jit_step()(p, s, swap)
    assert bool(s.attached)
    rel = np.zeros(7, np.float32)
    rel[5] = -0.1  # scoop 0.55 < 0.6, pinch 0.2
    s = jit_step()(p, s, rel)
    assert not bool(s.attached)
    held = np.asarray(s.mocap_pos[p.item_mocap])
    s = jit_step()(p, s, move)
    np.testing.assert_allclose(s.mocap_pos[p.item_mocap], held)  # stays where it was released
    assert float(envs.measurements(p, s)["d_item"]) > 0.05


def test_no_attach_when_far_or_open():
    p = params("d1")
    pose0 = np.zeros(7, np.float32)
    pose0[4] = 0.9  # closed hand
    far = _ref_point(p, pose0) + np.float32([0.0, 0.07, 0.0])  # 7 cm > 0.065
    s = jit_reset()(p, d1_hand.make_init(pose0, far, (0.0, 0.0, 0.0)))
    s = jit_step()(p, s, np.zeros(7, np.float32))
    assert not bool(s.attached)
    near = _ref_point(p, pose0) + np.float32([0.0, 0.05, 0.0])
    s = jit_reset()(p, d1_hand.make_init(pose0, near, (0.0, 0.0, 0.0)))
    assert bool(s.attached)  # the rule also holds at reset (ours)


def test_d1_measurements_are_recorded_units_and_target_point():
    p = params("d1")
    pose0 = np.float32([0.1, -0.1, 0.05, 4.0, 0.3, 0.2, -2.0])  # roll 4.0 is beyond the hinge range
    src, tgt = d1_hand.board_locations()
    s = jit_reset()(p, d1_hand.make_init(pose0, tgt[1], tgt[1]))
    m = envs.measurements(p, s)
    assert float(m["d_target"]) == pytest.approx(0.0, abs=1e-6)
    assert [float(m[k]) for k in ("roll", "pinch", "scoop", "thumb")] == pytest.approx([4.0, 0.3, 0.2, -2.0])
    np.testing.assert_allclose(envs.proprio(p, s), pose0)
    # the green disc is drawn under the target point: resting item on the board's target disc
    np.testing.assert_allclose(s.mocap_pos[p.target_mocap][2], tgt[1][2] - d1_hand.TARGET_DROP, atol=1e-6)
    assert float(tgt[1][2] - d1_hand.TARGET_DROP) == pytest.approx(0.95 + 0.01 + 0.001 + 0.006, abs=1e-5)
    assert src.shape == (4, 3) and tgt.shape == (4, 3)
    assert np.all(np.abs(src[:, 2] - (0.961 + 0.045)) < 1e-5)  # sources stand on the board plate


def test_d2_targets_at_fingertips_for_goal():
    p = params("d2")
    goal = np.float32([0.2, 0.85])
    s = jit_reset()(p, d2_fingers.make_init([0.5, 0.5], goal))
    s = jit_step()(p, s, jnp.asarray(goal - 0.5))
    np.testing.assert_allclose(s.pose, goal, atol=1e-6)
    d = base.kinematics(p, s.qpos, s.mocap_pos)
    tips = np.asarray(d.site_xpos)[list(p.tip_sites)]
    np.testing.assert_allclose(s.mocap_pos, tips, atol=1e-5)


def test_bad_inputs_raise_value_error():
    p = params("d1")
    s = jit_reset()(p, _init("d1", np.zeros(7)))
    with pytest.raises(ValueError, match="last dimension 7"):
        envs.step(p, s, jnp.zeros(2))
    with pytest.raises(ValueError, match="actions"):
        envs.step_chunk(p, s, jnp.zeros(7))
    with pytest.raises(ValueError, match=r"Scene 'd3' not found\. Available: d1, d2; did you mean 'd\d'"):
        envs.make_params("d3")
    with pytest.raises(ValueError, match="unknown mode"):
        envs.make_params("d1", "dynamic")
    with pytest.raises(ValueError, match=r"positions \[n, 7\]"):
        d1_hand.fit_pose_map(np.zeros((10, 2)))


# ------------------------------------------------------------------ pose map and placement


def test_d1_pose_map_targets_keep_the_hand_in_the_front_view():
    """Every corner of the slides' target box (fit_pose_map's image of the recorded 1st..99th percentiles),
    with the roll, pinch, scoop and thumb at both ends of theirs, keeps every hand geom inside the policy's 90 %
    centre crop of the paper's front camera, with a margin. The old middle-90 % box failed this: the hand was
    in view in 3 % of the training frames and the active item/target in none."""
    tr = d1_hand.TARGET_RANGES
    worst = 0.0
    for corner in itertools.product(*tr[:3]):
        for roll, grip, thumb in itertools.product(tr[3], tr[4], tr[6]):
            q = np.concatenate([corner, [roll, grip, grip, thumb]])
            worst = max(worst, d1_hand.hand_in_front_view(q))
    assert worst <= 0.85, worst
    # the measure can fail: the old box's corner, and a hand behind the camera
    assert d1_hand.hand_in_front_view([0.495, 0.315, 0.315, 1.7, 0.5, 0.5, 0.0]) > 1.0
    assert d1_hand.hand_in_front_view([0.55, 0.35, 0.0, 1.7, 0.5, 0.5, 0.0]) > 1.0


def test_fit_pose_map():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(5000, 7)) * np.float32([0.1, 0.2, 0.05, 0.3, 0.4, 0.5, 0.6])
    x[:, 3] += 1.5  # roll already in radians inside the hinge range: identity
    pm = d1_hand.fit_pose_map(x)
    p1, p99 = np.percentile(x, 1, 0), np.percentile(x, 99, 0)
    tr = d1_hand.TARGET_RANGES
    mapped_lo = np.asarray(pm.scale) * p1 + np.asarray(pm.offset)
    mapped_hi = np.asarray(pm.scale) * p99 + np.asarray(pm.offset)
    others = [0, 1, 2, 4, 5, 6]
    np.testing.assert_allclose(mapped_lo[others], tr[others, 0], atol=1e-5)
    np.testing.assert_allclose(mapped_hi[others], tr[others, 1], atol=1e-5)
    assert float(pm.scale[3]) == 1.0 and float(pm.offset[3]) == 0.0
    assert np.all(np.asarray(pm.scale) > 0)
    # roll outside the hinge range but narrower than it: shifted, radians kept
    x2 = x.copy()
    x2[:, 3] -= 1.5
    pm2 = d1_hand.fit_pose_map(x2)
    assert float(pm2.scale[3]) == 1.0
    assert float(pm2.offset[3]) == pytest.approx(tr[3].mean() - (np.percentile(x2[:, 3], 1) + np.percentile(x2[:, 3], 99)) / 2, abs=1e-5)
    # a constant dim and NaN rows
    x3 = x.copy()
    x3[:, 6] = 0.25
    x3[::7] = np.nan
    pm3 = d1_hand.fit_pose_map(x3)
    assert float(pm3.scale[6]) == 1.0 and float(pm3.offset[6]) == pytest.approx(tr[6].mean() - 0.25)
    assert np.all(np.isfinite(np.asarray(pm3.offset)))
    with pytest.raises(ValueError, match="at least 2"):
        d1_hand.fit_pose_map(np.full((5, 7), np.nan))


def _trial(p, start_ref_offset, grasp_point, carry_point, n_reach=10, n_close=4, n_carry=10):
    """A synthetic pose sequence: reach to grasp_point, close the pinch, carry to carry_point."""
    pose0 = np.zeros(7, np.float32)
    ref0 = _ref_point(p, pose0)
    # default PoseMap has scale 1 on translations: pose translation = world displacement of the hand
    p_grasp = np.asarray(grasp_point, np.float32) - ref0
    p_carry = np.asarray(carry_point, np.float32) - ref0
    start = p_grasp + np.asarray(start_ref_offset, np.float32)
    poses = []
    for k in range(n_reach):
        pz = np.zeros(7, np.float32)
        pz[:3] = start + (p_grasp - start) * k / (n_reach - 1)
        poses.append(pz)
    for k in range(1, n_close + 1):
        pz = poses[-1].copy()
        pz[4] = 0.8 * k / n_close
        poses.append(pz)
    grasp_end = len(poses) - 1
    for k in range(1, n_carry + 1):
        pz = poses[-1].copy()
        pz[:3] = p_grasp + (p_carry - p_grasp) * k / n_carry
        poses.append(pz)
    return np.stack(poses), grasp_end, len(poses) - 1


def test_placement_from_replay_free_and_snapped():
    p = params("d1")
    src, tgt = d1_hand.board_locations()
    # free placement: far from the board, no snapping
    g, c = np.float32([0.35, 0.3, 0.95]), np.float32([0.3, 0.45, 1.05])
    poses, ge, ce = _trial(p, [0.1, 0.0, 0.05], g, c)
    item, target = d1_hand.placement_from_replay(p, poses, ge, ce)
    np.testing.assert_allclose(item, g, atol=1e-5)
    np.testing.assert_allclose(target, c, atol=1e-4)  # item attached with zero offset -> carried to c
    ref, itm, att = d1_hand.replay(p, poses, item, target)
    assert att[ce] and not att[0]
    # the GT replay scores as a perfect carry
    assert np.linalg.norm(itm[ce] - target) < 1e-4
    # within 3 cm of a board location: snapped exactly onto it
    g2 = src[2] + np.float32([0.015, -0.01, 0.005])
    # the item attaches with offset item - ref = src[2] - g2 and is carried with it: aim the carry so
    # that the item ends 1.6 cm from a board target
    c2 = tgt[1] - (src[2] - g2) + np.float32([0.01, -0.012, 0.0])
    poses, ge, ce = _trial(p, [0.1, 0.05, 0.05], g2, c2)
    item, target = d1_hand.placement_from_replay(p, poses, ge, ce)
    np.testing.assert_allclose(item, src[2], atol=1e-6)
    np.testing.assert_allclose(target, tgt[1], atol=1e-6)
    # beyond the tolerance: not snapped
    item3, _ = d1_hand.placement_from_replay(p, poses, ge, ce, snap_tol=0.01)
    np.testing.assert_allclose(item3, g2, atol=1e-5)
    with pytest.raises(ValueError, match="carry_end"):
        d1_hand.placement_from_replay(p, poses, ge, len(poses))


# ------------------------------------------------------------------ scene registry


def test_registry_names_scenes_and_rejects_unknown_with_a_suggestion():
    assert sorted(envs.SCENES) == ["d1", "d2"]
    assert envs.get_scene("D1") is d1_hand.SCENE and envs.get_scene("d2") is d2_fingers.SCENE
    with pytest.raises(ValueError, match=r"Scene 'hand' not found\. Available: d1, d2$"):
        envs.get_scene("hand")
    with pytest.raises(ValueError, match="did you mean 'd1'"):
        envs.get_scene("d1x")


@pytest.mark.parametrize("name", sorted(envs.SCENES))
def test_every_registered_scene_dispatches_to_its_own_functions(name):
    sc = envs.get_scene(name)
    p = sc.make_params()
    assert p.scene == name and p.dim == sc.dim and envs.scene_of(p) is sc
    s = jit_reset()(p, _init(name, np.full(sc.dim, 0.5, np.float32)))
    s, meas = jit_chunk()(p, s, jnp.full((8, sc.dim), 0.01, jnp.float32))
    assert all(bool(jnp.all(jnp.isfinite(v))) for v in jax.tree.leaves(meas))
    assert jax.tree.structure(s) == jax.tree.structure(sc.reset(p, _init(name, np.zeros(sc.dim, np.float32))))


def test_d2_carries_no_d1_fields():
    p, init = params("d2"), _init("d2", np.zeros(2))
    s = jit_reset()(p, init)
    for obj, d1_only in ((p, ("target_drop", "grasp_dist", "attach_closure", "ref_site")),
                         (init, ("item_pos", "target_pos")), (s, ("attached", "offset", "hand_ref"))):
        assert not any(hasattr(obj, f) for f in d1_only), type(obj).__name__
