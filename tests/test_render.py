"""The JAX ray caster against MuJoCo: C ``mj_multiRay`` geometry (no GL needed), the OpenGL renderer
(``mujoco.Renderer``, headless EGL/OSMesa) on random env states, analytic shading, the
observation transform, and compile counts."""

import functools
import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import brainvla_jax.envs as envs
from brainvla_jax.envs import base, d1_hand, d2_fingers, sim
from brainvla_jax.envs import render as R
from brainvla_jax.envs import render_params as RP

N_STATES = 20  # random states per scene for the OpenGL parity test
RES = 256  # the paper's render size
# The thresholds, and tighter regression bounds (measured values are printed; ~5x headroom).
SEG_MIN, MAE_MAX = 0.97, 12.0
SEG_TIGHT, MAE_TIGHT = 0.998, 0.3


@functools.lru_cache(maxsize=None)
def _gl_error():
    try:
        m = mujoco.MjModel.from_xml_string("<mujoco><worldbody><geom size='0.1'/></worldbody></mujoco>")
        r = mujoco.Renderer(m, 8, 8)
        r.close()
        return None
    except Exception as e:  # noqa: BLE001 — any failure means no GL context
        return f"{type(e).__name__}: {e}"


def _need_gl():
    """Skip (with the reason) on a machine without headless GL; in CI (``CI`` set to true/1, as ``.ci/run``
    does) the OpenGL parity tests must run, so a missing context is a failure there."""
    err = _gl_error()
    if err is not None:
        msg = f"no headless OpenGL context could be created (MUJOCO_GL=egl/osmesa): {err}"
        if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
            pytest.fail(f"{msg}. CI must run the OpenGL parity tests: install the headless GL packages "
                        "(scripts/setup.sh) or fix MUJOCO_GL.", pytrace=False)
        pytest.skip(msg)


@functools.lru_cache(maxsize=None)
def _params(scene):
    if scene == "d1":  # identity pose map: random poses are joint coordinates
        return d1_hand.make_params(pose_map=base.PoseMap(scale=jnp.ones(7), offset=jnp.zeros(7)))
    return d2_fingers.make_params()


def _mj(scene, offsamples=0):
    return envs.get_scene(scene).mj_model(offsamples)


@functools.lru_cache(maxsize=None)
def _states(scene, n=N_STATES, seed=0):
    """Random reachable states: joints uniform over their ranges; D1 item/target half on board slots."""
    rng = np.random.default_rng(seed)
    p = _params(scene)
    if scene == "d1":
        lo, hi = d1_hand.JOINT_RANGES.T
        pose = rng.uniform(lo, hi, (n, 7))
        src, tgt = d1_hand.board_locations()
        item = rng.uniform([-0.1, -0.1, 0.85], [0.7, 0.6, 1.25], (n, 3))
        target = rng.uniform([-0.1, -0.1, 0.9], [0.5, 0.6, 1.2], (n, 3))
        slot = rng.integers(0, 4, n)
        on_board = np.arange(n) % 2 == 0
        item[on_board], target[on_board] = src[slot[on_board]], tgt[(slot[on_board] + 1) % 4]
        inits = jax.vmap(d1_hand.make_init)(jnp.asarray(pose), jnp.asarray(item), jnp.asarray(target))
    else:
        inits = jax.vmap(d2_fingers.make_init)(jnp.asarray(rng.uniform(0, 1, (n, 2))), jnp.asarray(rng.uniform(0, 1, (n, 2))))
    return jax.jit(jax.vmap(envs.reset, in_axes=(None, 0)))(p, inits)


@functools.lru_cache(maxsize=None)
def _render_fn(scene, camera, res):
    rp = RP.scene_render_params(scene, camera, res, res, backend="jax")
    return rp, jax.jit(jax.vmap(R.render_state, in_axes=(None, None, 0)))


def _jax_render(scene, camera, states, res=RES):
    rp, fn = _render_fn(scene, camera, res)
    rgb, seg = fn(_params(scene), rp, states)
    return np.asarray(rgb), np.asarray(seg)


def _compare(rgb, seg, grgb, gseg):
    agree = float((seg == gseg).mean())
    mae = float(np.abs(rgb.astype(np.int32) - grgb.astype(np.int32)).mean())
    return agree, mae


# ------------------------------------------------------------------ geometry vs C MuJoCo (no GL)


@pytest.mark.parametrize("scene,camera", [("d1", "front"), ("d1", "workspace"), ("d2", "front"), ("d2", "top")])
def test_ray_geometry_matches_mj_multiray(scene, camera):
    """Per-pixel nearest geom, depth and normal equal C MuJoCo's analytic ray casts (incl. cylinders)."""
    res = 64
    states = jax.tree_util.tree_map(lambda x: x[:4], _states(scene))
    p = _params(scene)
    rp = RP.scene_render_params(scene, camera, res, res, backend="jax")

    @jax.jit
    def geo(states):
        def one(s):
            d = base.render_data(p, s)
            return R.trace(rp, d.geom_xpos, d.geom_xmat, d.cam_xpos[rp.cam_id], d.cam_xmat[rp.cam_id]) + (
                d.cam_xpos[rp.cam_id],
                d.cam_xmat[rp.cam_id],
            )

        return jax.vmap(one)(states)

    depth, seg, normal, cpos, cmat = map(np.asarray, geo(states))
    m = _mj(scene)
    d = mujoco.MjData(m)
    dirs = np.asarray(R.camera_rays(float(m.cam_fovy[rp.cam_id]), res, res), np.float64)
    n_agree = n_total = 0
    for b in range(4):
        d.qpos[:] = np.asarray(states.qpos[b])
        d.mocap_pos[:] = np.asarray(states.mocap_pos[b])
        mujoco.mj_forward(m, d)
        np.testing.assert_allclose(cpos[b], d.cam_xpos[rp.cam_id], atol=1e-5)
        vec = dirs @ d.cam_xmat[rp.cam_id].reshape(3, 3).T  # depth units: camera-frame z = -1
        gid = np.zeros(res * res, np.int32)
        dist = np.zeros(res * res)
        nrm = np.zeros(res * res * 3)
        groups = np.array([1, 1, 1, 0, 0, 0], np.uint8)
        mujoco.mj_multiRay(m, d, d.cam_xpos[rp.cam_id].copy(), vec.reshape(-1), groups, 1, -1, gid, dist, nrm, res * res, 1e6)
        gid = np.where(gid >= 0, gid, -1)
        s = seg[b].reshape(-1)
        same = s == gid
        n_agree += same.sum()
        n_total += same.size
        both = same & (gid >= 0)
        np.testing.assert_allclose(depth[b].reshape(-1)[both], dist[both], rtol=1e-4, atol=1e-4)
        cos = np.sum(normal[b].reshape(-1, 3)[both] * nrm.reshape(-1, 3)[both], -1)
        assert np.quantile(cos, 0.999) > 0.9999 and cos.min() > 0.0  # edge pixels of boxes may pick the other face
    frac = n_agree / n_total
    print(f"\n[{scene}/{camera}] mj_multiRay segmentation agreement {frac:.5f} over {n_total} pixels")
    assert frac >= 0.999


# ------------------------------------------------------------------ analytic shading


def test_shading_matches_mujoco_lighting_model():
    """Face-on box: colour = rgb * (ambient + diffuse * n.L) per light, rounded (MuJoCo's model)."""
    xml = """<mujoco><visual><headlight ambient="0.1 0.1 0.1" diffuse="0.4 0.4 0.4" specular="0 0 0"/></visual>
    <worldbody><light directional="true" dir="0 0.8660254 -0.5" diffuse="0.6 0.6 0.6" ambient="0.05 0.05 0.05"
      specular="0 0 0" castshadow="false"/>
    <body><joint type="slide"/><geom type="box" size="1 1 0.1" rgba="0.8 0.6 0.4 1"/></body>
    <camera name="c" pos="0 0 3" xyaxes="1 0 0 0 1 0" fovy="30"/></worldbody></mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    rgb, seg = R.render_qpos(xml, np.zeros((1, 1)), np.zeros((1, 0, 3)), "c", 16, 16)
    light = 0.1 + 0.05 + 0.4 * 1.0 + 0.6 * 0.5
    expect = np.round(np.float32([0.8, 0.6, 0.4]) * light * 255).astype(np.uint8)
    assert (seg == 0).all()
    np.testing.assert_array_equal(rgb[0].reshape(-1, 3), np.broadcast_to(expect, (256, 3)))
    assert m.ngeom == 1
    with pytest.raises(ValueError, match="zero degrees of freedom"):
        R.render_qpos(xml.replace('<joint type="slide"/>', ""), np.zeros((1, 0)), np.zeros((1, 0, 3)), "c", 8, 8)


def test_background_and_unsupported_geoms():
    xml = """<mujoco><worldbody><body><joint type="slide"/><geom type="sphere" size="0.1" pos="0 0 -5"/></body>
    <camera name="c" pos="0 0 0" xyaxes="1 0 0 0 1 0"/></worldbody></mujoco>"""
    rgb, seg = R.render_qpos(xml, np.zeros((1, 1)), np.zeros((1, 0, 3)), "c", 32, 32)
    assert seg[0, 0, 0] == -1 and (rgb[0, 0, 0] == 0).all()  # black background, id -1
    assert seg[0, 16, 16] == 0
    bad = """<mujoco><asset><mesh name="t" vertex="0 0 0 1 0 0 0 1 0 0 0 1"/></asset>
    <worldbody><geom type="mesh" mesh="t"/><camera name="c" pos="0 0 3"/></worldbody></mujoco>"""
    with pytest.raises(ValueError, match="type mesh"):
        RP.make_render_params(mujoco.MjModel.from_xml_string(bad), "c")
    with pytest.raises(ValueError, match="available cameras"):
        RP.make_render_params(_mj("d1"), "nope")
    with pytest.raises(ValueError, match=r"qpos \[B, 7\]"):
        R.render_qpos(d1_hand.mjcf(), np.zeros((2, 3)), np.zeros((2, 2, 3)), "front", 8, 8)


# ------------------------------------------------------------------ OpenGL parity


@pytest.mark.opengl
@pytest.mark.parametrize("scene", ["d1", "d2"])
def test_parity_with_mujoco_opengl_renderer(scene):
    _need_gl()
    states = _states(scene)
    rgb, seg = _jax_render(scene, "front", states)
    qpos, mocap = np.asarray(states.qpos), np.asarray(states.mocap_pos)
    grgb, gseg = R.gl_render_qpos(_mj(scene, 0), qpos, mocap, "front", RES, RES)
    agree, mae = _compare(rgb, seg, grgb, gseg)
    fg = gseg >= 0
    per_state = [_compare(rgb[i], seg[i], grgb[i], gseg[i]) for i in range(N_STATES)]
    worst_agree, worst_mae = min(a for a, _ in per_state), max(e for _, e in per_state)
    # against MuJoCo's default 4x multisampling too (what a viewer shows)
    mrgb, _ = R.gl_render_qpos(_mj(scene, None), qpos, mocap, "front", RES, RES)
    _, mae_ms = _compare(rgb, seg, mrgb, gseg)
    print(
        f"\n[{scene}] {N_STATES} random states at {RES}x{RES}, offsamples=0: segmentation agreement {agree:.5f} "
        f"(worst state {worst_agree:.5f}), mean |RGB diff| {mae:.4f}/255 (worst state {worst_mae:.4f}/255, "
        f"on geom pixels {np.abs(rgb.astype(int) - grgb.astype(int))[fg].mean():.4f}/255); "
        f"vs default offsamples=4: {mae_ms:.4f}/255"
    )
    assert agree >= SEG_MIN and mae <= MAE_MAX
    assert agree >= SEG_TIGHT and mae <= MAE_TIGHT and worst_agree >= 0.99
    assert mae_ms <= 2.0
    # every scene geom class that matters is really in view somewhere (the test is not vacuous)
    names = {mujoco.mj_id2name(_mj(scene), mujoco.mjtObj.mjOBJ_GEOM, g) for g in np.unique(gseg) if g >= 0}
    need = {"item", "target", "palm", "index", "board", "source0"} if scene == "d1" else {"palm", "index", "ring", "index_target", "mrs_target"}
    assert need <= names, need - names


@pytest.mark.opengl
@pytest.mark.parametrize("scene,camera", [("d1", "closeup"), ("d1", "workspace"), ("d2", "top"), ("d2", "closeup")])
def test_parity_other_cameras(scene, camera):
    _need_gl()
    states = jax.tree_util.tree_map(lambda x: x[:4], _states(scene))
    rgb, seg = _jax_render(scene, camera, states, 128)
    grgb, gseg = R.gl_render_qpos(_mj(scene, 0), np.asarray(states.qpos), np.asarray(states.mocap_pos), camera, 128, 128)
    agree, mae = _compare(rgb, seg, grgb, gseg)
    print(f"\n[{scene}/{camera}] 4 states 128x128: segmentation {agree:.5f}, MAE {mae:.4f}/255")
    assert agree >= SEG_TIGHT and mae <= MAE_TIGHT


@pytest.mark.opengl
def test_parity_specular_spot_and_directional_lights():
    """Generic scenes: default materials (specular 0.5, shininess 0.5), a spot light with attenuation,
    a directional light and an (ignored) point light, all primitive types, seen from an angle."""
    _need_gl()
    xml = """<mujoco><visual><quality offsamples="0"/></visual><worldbody>
    <light pos="0.5 -1 2" dir="-0.2 0.4 -1" castshadow="false" cutoff="40" exponent="5" attenuation="1 0.1 0"/>
    <light directional="true" dir="0.3 0.3 -1" diffuse="0.3 0.3 0.3" castshadow="false"/>
    <light type="point" pos="-1 0 1" castshadow="false"/>
    <body><joint name="s" type="slide" axis="1 0 0"/>
      <geom type="sphere" size="0.3" pos="-0.4 0 0" rgba="0.8 0.3 0.3 1"/>
      <geom type="box" size="0.25 0.2 0.15" pos="0.4 0 0" euler="0.3 0.4 0" rgba="0.3 0.8 0.3 1"/>
      <geom type="capsule" size="0.1 0.3" pos="0 0.5 0" euler="0 1.2 0" rgba="0.3 0.3 0.8 1"/>
      <geom type="cylinder" size="0.15 0.2" pos="-0.2 -0.5 -0.2" euler="0.5 0 0" rgba="0.8 0.8 0.2 1"/>
      <geom type="ellipsoid" size="0.2 0.1 0.15" pos="0.5 -0.5 0.1" euler="0.2 0.5 0.1" rgba="0.7 0.3 0.8 1"/>
    </body>
    <geom type="plane" size="3 3 0.1" pos="0 0 -0.5" rgba="0.5 0.5 0.5 1"/>
    <camera name="c" pos="0 -2.5 1.5" xyaxes="1 0 0 0 0.5 0.866"/></worldbody></mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    qpos = np.array([[0.0], [0.2], [-0.3]], np.float32)
    rgb, seg = R.render_qpos(xml, qpos, np.zeros((3, 0, 3)), "c", 128, 128)
    grgb, gseg = R.gl_render_qpos(m, qpos, np.zeros((3, 0, 3)), "c", 128, 128)
    agree, mae = _compare(rgb, seg, grgb, gseg)
    print(f"\n[generic lights+specular] segmentation {agree:.5f}, MAE {mae:.4f}/255")
    assert len(np.unique(gseg)) == 7  # background + 6 geoms in view
    assert agree >= SEG_TIGHT and mae <= 0.6


# ------------------------------------------------------------------ observation transform, compiles


def test_observation_transform_crop_geometry():
    assert R.crop_side(256) == 243
    # a horizontal ramp: output column j samples crop column (j + 0.5) * 243 / 224 - 0.5, i.e.
    # image column 6 + that; antialiased linear filtering keeps a linear ramp linear.
    ramp = np.broadcast_to(np.arange(256, dtype=np.uint8)[None, :, None], (256, 256, 3))
    out = np.asarray(R.observation_transform(ramp))
    assert out.shape == (224, 224, 3) and out.dtype == np.uint8
    j = np.arange(8, 216)  # away from the border where the filter is truncated
    expect = 6 + (j + 0.5) * 243 / 224 - 0.5
    assert np.abs(out[100, j, 0] - expect).max() <= 0.51
    # the 6 leading / 7 trailing rows and columns are cut away entirely
    img = np.zeros((256, 256, 3), np.uint8)
    img[:6], img[249:], img[:, :6], img[:, 249:] = 255, 255, 255, 255
    assert int(np.asarray(R.observation_transform(img)).max()) == 0
    img[6] = 255  # the first kept row shows up in the first output row
    o = np.asarray(R.observation_transform(img))
    assert o[0].min() > 100 and o[5:].max() == 0
    # leading batch dims; constant images stay constant
    batch = np.full((2, 3, 256, 256, 3), 77, np.uint8)
    ob = np.asarray(R.observation_transform(batch))
    assert ob.shape == (2, 3, 224, 224, 3) and (ob == 77).all()
    with pytest.raises(ValueError, match="square RGB"):
        R.observation_transform(np.zeros((256, 200, 3), np.uint8))


def test_observe_shape_and_no_recompile():
    """observe() gives [224, 224, 3] uint8; a second call at the same shape compiles nothing when the
    inputs are committed device arrays (``jax.device_put(x, device)``, like the outputs of a jitted
    env step). Host arrays or uncommitted ``device_put(x)`` inputs are a different cache key in JAX —
    the silent recompile of platform.md, shown here too so that the advice stays true."""
    scene = "d2"
    p = _params(scene)
    rp = RP.scene_render_params(scene, "front", backend="jax")  # the ray caster's observe
    sp = sim.SimParams(env=p, render=rp)
    obs = jax.jit(jax.vmap(sim.observe, in_axes=(None, 0)))
    states = jax.tree_util.tree_map(lambda x: x[:4], _states(scene))
    host = jax.tree_util.tree_map(np.asarray, states)
    o1 = obs(sp, jax.device_put(host, jax.devices()[0]))
    assert o1.shape == (4, 224, 224, 3) and o1.dtype == jnp.uint8
    stepped = jax.jit(jax.vmap(envs.step, in_axes=(None, 0, 0)))(p, states, jnp.full((4, 2), 0.05))
    o2 = obs(sp, stepped)
    assert obs._cache_size() == 1
    assert not np.array_equal(np.asarray(o1), np.asarray(o2))  # the fingers moved
    o3 = obs(sp, host)  # uncommitted host input: one more compile (JAX behaviour)
    assert obs._cache_size() == 2
    np.testing.assert_array_equal(np.asarray(o1), np.asarray(o3))
    # observe == observation_transform(render at 256)
    rgb, _ = _jax_render(scene, "front", states)
    np.testing.assert_array_equal(np.asarray(o1), np.asarray(R.observation_transform(rgb)))


def test_render_batch_chunked_equals_vmapped():
    scene = "d2"
    p = _params(scene)
    rp = RP.scene_render_params(scene, "front", 32, 32, backend="jax")
    states = jax.tree_util.tree_map(lambda x: x[:6], _states(scene))
    d = jax.jit(jax.vmap(base.render_data, in_axes=(None, 0)))(p, states)
    cam = rp.cam_id
    args = (d.geom_xpos, d.geom_xmat, d.cam_xpos[:, cam], d.cam_xmat[:, cam])
    a = jax.jit(lambda *x: R.render_batch(rp, *x))(*args)
    b = jax.jit(lambda *x: R.render_batch(rp, *x, chunk=4))(*args)
    for u, v in zip(a, b):
        np.testing.assert_array_equal(np.asarray(u), np.asarray(v))
    assert a[0].shape == (6, 32, 32, 3) and a[1].shape == (6, 32, 32)
