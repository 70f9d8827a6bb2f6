"""The CPU hosts' observation backend (MuJoCo's OpenGL renderer through a host callback, envs/gl_backend.py):
same pixels as the JAX ray caster within the parity bounds of test_render.py, under jit, vmap and scan;
backend selection and its errors."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco import mjx

from brainvla_jax.envs import d1_hand, d2_fingers, gl_backend
from brainvla_jax.envs import render as R
from brainvla_jax.envs import render_params as RP

from test_render import MAE_TIGHT, SEG_TIGHT, _need_gl

pytestmark = pytest.mark.opengl


def _states(scene, n, seed):
    m = (d1_hand if scene == "d1" else d2_fingers).mj_model()
    rng = np.random.default_rng(seed)
    lo, hi = m.jnt_range[:, 0], m.jnt_range[:, 1]
    q = np.zeros((n, m.nq), np.float32)
    q[:, : len(lo)] = rng.uniform(lo, hi, (n, len(lo)))
    return m, q


def _frames(m, rparams, q):
    mm = mjx.put_model(m, impl="jax")
    d0 = mjx.make_data(mm, impl="jax")

    def one(qp):
        return R.render_data(rparams, mjx.camlight(mm, mjx.kinematics(mm, d0.replace(qpos=qp))))

    rgb, seg = jax.jit(jax.vmap(one))(jnp.asarray(q))
    return np.asarray(rgb).astype(np.int32), np.asarray(seg)


@pytest.mark.parametrize("scene", ["d1", "d2"])
def test_gl_backend_matches_ray_caster(scene):
    _need_gl()
    m, q = _states(scene, 6, seed=3)
    rgb_j, seg_j = _frames(m, RP.make_render_params(m, "front", 128, 128, backend="jax"), q)
    rgb_g, seg_g = _frames(m, RP.make_render_params(m, "front", 128, 128, backend="mujoco"), q)
    mae = np.abs(rgb_j - rgb_g).mean()
    agree = (seg_j == seg_g).mean()
    print(f"{scene}: mean |dRGB| {mae:.3f}/255, segmentation agreement {agree:.5f}")
    assert mae <= MAE_TIGHT and agree >= SEG_TIGHT
    # the frames depend on the state (not one cached image): different joint states give different pixels
    assert np.abs(rgb_g[0] - rgb_g[1]).mean() > 0.05


def test_gl_backend_inside_scan_follows_the_state():
    """Inside one jitted lax.scan (as in the rollout) each step's frame is the one of that step's state."""
    _need_gl()
    m, q = _states("d2", 3, seed=5)
    rp_g = RP.make_render_params(m, "front", 64, 64, backend="mujoco")
    rp_j = RP.make_render_params(m, "front", 64, 64, backend="jax")
    mm = mjx.put_model(m, impl="jax")
    d0 = mjx.make_data(mm, impl="jax")

    def run(rp):
        def body(c, qp):
            return c, R.render_data(rp, mjx.camlight(mm, mjx.kinematics(mm, d0.replace(qpos=qp))))[0]

        return np.asarray(jax.jit(lambda qs: jax.lax.scan(body, 0, qs)[1])(jnp.asarray(q))).astype(np.int32)

    g, j = run(rp_g), run(rp_j)
    assert np.abs(g - j).mean() <= MAE_TIGHT
    assert np.abs(g[0] - g[2]).mean() > 0.05


def test_backend_selection(monkeypatch):
    _need_gl()
    assert jax.default_backend() == "cpu"
    assert gl_backend.resolve("auto") == "mujoco"  # CPU-only JAX with a GL context
    assert gl_backend.resolve("jax") == "jax"
    monkeypatch.setenv("BRAINVLA_RENDERER", "jax")
    assert RP.scene_render_params("d2", height=32, width=32).gl_key is None
    monkeypatch.setenv("BRAINVLA_RENDERER", "mujoco")
    assert RP.scene_render_params("d2", height=32, width=32).gl_key is not None
    monkeypatch.setenv("BRAINVLA_RENDERER", "opengl")
    with pytest.raises(ValueError, match="BRAINVLA_RENDERER='opengl'"):
        RP.scene_render_params("d2", height=32, width=32)
    with pytest.raises(ValueError, match="unknown renderer backend 'vulkan'"):
        RP.scene_render_params("d2", height=32, width=32, backend="vulkan")


def test_mujoco_backend_without_gl_says_how_to_fix(monkeypatch):
    monkeypatch.setattr(gl_backend, "gl_status", lambda: (False, "EGLError: no display"))
    with pytest.raises(ValueError, match="MUJOCO_GL=egl"):
        gl_backend.resolve("mujoco")
    assert gl_backend.resolve("auto") == "jax"  # falls back to the ray caster, never fails


def test_batch_split_across_gl_processes_keeps_order(monkeypatch):
    """Frames drawn by 3 GL processes (uneven split of 5 worlds) are the frames one process draws, in order."""
    _need_gl()
    m, q = _states("d1", 5, seed=11)
    rp = RP.make_render_params(m, "front", 48, 48, backend="mujoco")
    monkeypatch.setenv("BRAINVLA_GL_PROCS", "1")
    one, _ = _frames(m, rp, q)
    monkeypatch.setenv("BRAINVLA_GL_PROCS", "3")
    three, _ = _frames(m, rp, q)
    np.testing.assert_array_equal(one, three)
    monkeypatch.setenv("BRAINVLA_GL_PROCS", "0")
    with pytest.raises(ValueError, match="BRAINVLA_GL_PROCS='0'"):
        RP.make_render_params(m, "front", 48, 48, backend="mujoco")
