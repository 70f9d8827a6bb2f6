"""MuJoCo's OpenGL renderer as a drop-in backend of :func:`brainvla_jax.envs.render.render` (CPU hosts).

Why: on a host without an accelerator the JAX ray caster costs ~40 ms per 256² D1 frame on 2 cores, while
``mujoco.Renderer`` (EGL/OSMesa, Mesa's software rasteriser) draws the same frame in a few ms. On such hosts
the observation renderer can call MuJoCo's renderer through ``jax.pure_callback`` **(ours)**: the poses still
come from MJX inside the jitted rollout (geom/camera poses after kinematics + camlight), only the rasterising
runs on the host, so nothing else in the rollout changes. With ``offsamples=0`` (set here on the host copy of
the model) its pixels match the ray caster's to the parity measured by ``tests/test_render.py`` (segmentation
agreement ≥ 0.999, mean |ΔRGB| ≈ 0.02-0.06/255). On a GPU the ray caster stays the default: a host callback
inside a GPU rollout would be a device->host round trip per query.

Selection (``render.scene_render_params(..., backend=...)``, default from ``BRAINVLA_RENDERER``):
``"jax"`` always ray casts; ``"mujoco"`` always uses this module (error if no GL context); ``"auto"`` uses this
module when JAX's default backend is the CPU and a headless GL context can be made, else the ray caster.
"""

from __future__ import annotations

import atexit
import concurrent.futures
import copy
import functools
import hashlib
import os
import queue
import threading

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

BACKENDS = ("auto", "jax", "mujoco")

_MODELS: dict[str, mujoco.MjModel] = {}  # key -> host copy of the model (offsamples = 0)
_RENDERERS: dict = {}  # (key, H, W) -> (MjModel, MjData, Renderer), used only on the GL thread
# Every GL call runs on this one thread: XLA invokes host callbacks on its own worker threads, and an EGL
# context made current on one of those crashed the process when XLA resumed (measured, Mesa llvmpipe).
_JOBS: queue.Queue = queue.Queue()


def _gl_worker():
    while True:
        fn, args, done = _JOBS.get()
        try:
            done.set_result(fn(*args))
        except BaseException as e:  # noqa: BLE001 - handed back to the caller
            done.set_exception(e)


def _on_gl_thread(fn, *args):
    """Run ``fn(*args)`` on the GL thread (a daemon, so it is still alive for the exit handler) and wait."""
    global _GL_THREAD
    if _GL_THREAD is None:
        _GL_THREAD = threading.Thread(target=_gl_worker, name="brainvla-gl", daemon=True)
        _GL_THREAD.start()
    done: concurrent.futures.Future = concurrent.futures.Future()
    _JOBS.put((fn, args, done))
    return done.result()


_GL_THREAD: threading.Thread | None = None


def default_backend() -> str:
    """The backend named by ``BRAINVLA_RENDERER`` (``auto`` when unset)."""
    b = os.environ.get("BRAINVLA_RENDERER", "auto").strip().lower() or "auto"
    if b not in BACKENDS:
        raise ValueError(f"BRAINVLA_RENDERER={b!r}: expected one of {BACKENDS}")
    return b


@functools.lru_cache(maxsize=1)
def gl_status() -> tuple[bool, str]:
    """(True, "") when a headless ``mujoco.Renderer`` can be created here, else (False, reason)."""
    try:
        m = mujoco.MjModel.from_xml_string("<mujoco><worldbody><geom size='0.1'/></worldbody></mujoco>")
        r = mujoco.Renderer(m, 8, 8)
        r.close()
        return True, ""
    except Exception as e:  # noqa: BLE001 - any failure means "no GL here"; the reason is reported
        return False, f"{type(e).__name__}: {e} (MUJOCO_GL={os.environ.get('MUJOCO_GL', '')!r})"


def resolve(backend: str) -> str:
    """``"jax"`` or ``"mujoco"`` for a requested backend (see the module docstring)."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown renderer backend {backend!r}; expected one of {BACKENDS}")
    if backend == "auto":
        return "mujoco" if jax.default_backend() == "cpu" and gl_status()[0] else "jax"
    if backend == "mujoco" and not gl_status()[0]:
        raise ValueError(f"renderer backend 'mujoco' needs a headless OpenGL context, which failed: {gl_status()[1]}; "
                         "set MUJOCO_GL=egl (or osmesa) before importing mujoco, or use backend 'jax'")
    return backend


def register(mj_model: mujoco.MjModel) -> str:
    """Keep a host copy of ``mj_model`` (multisampling off) and return its content key."""
    buf = np.empty(mujoco.mj_sizeModel(mj_model), np.uint8)
    mujoco.mj_saveModel(mj_model, None, buf)
    key = hashlib.sha1(buf.tobytes()).hexdigest()[:16]
    if key not in _MODELS:
        host = copy.copy(mj_model)
        host.vis.quality.offsamples = 0
        _MODELS[key] = host
    return key


def _renderer(key: str, height: int, width: int):
    k = (key, height, width)
    if k not in _RENDERERS:
        m = _MODELS[key]
        d = mujoco.MjData(m)
        mujoco.mj_forward(m, d)  # fixed world lights: their poses once (render.py rejects moving lights)
        first = not _RENDERERS
        _RENDERERS[k] = (m, d, mujoco.Renderer(m, height, width))
        if first:  # registered after mujoco's EGL module, so it runs before that module's own exit handler
            atexit.register(_close_all)
    return _RENDERERS[k]


def _close_all():
    """At exit: free the GL contexts on the thread that owns them (Renderer.__del__ elsewhere complains)."""
    def close():
        for _, _, r in _RENDERERS.values():
            r.close()
        _RENDERERS.clear()

    if _RENDERERS:
        _on_gl_thread(close)


def _host_render(*args):
    """The callback: hands the batch to the GL thread and waits for its frames."""
    return _on_gl_thread(_draw, *args)


def _draw(key, height, width, cam_id, want_seg, geom_xpos, geom_xmat, cam_xpos, cam_xmat):
    m, d, r = _renderer(key, height, width)
    lead = cam_xpos.shape[:-1]
    gp = np.asarray(geom_xpos, np.float64).reshape((-1, m.ngeom, 3))
    gm = np.asarray(geom_xmat, np.float64).reshape((-1, m.ngeom, 9))
    cp = np.asarray(cam_xpos, np.float64).reshape((-1, 3))
    cm = np.asarray(cam_xmat, np.float64).reshape((-1, 9))
    if want_seg:
        r.enable_segmentation_rendering()
    else:
        r.disable_segmentation_rendering()
    shape, dtype = ((height, width), np.int32) if want_seg else ((height, width, 3), np.uint8)
    out = np.empty((gp.shape[0],) + shape, dtype)
    for b in range(gp.shape[0]):
        d.geom_xpos[:] = gp[b]
        d.geom_xmat[:] = gm[b]
        d.cam_xpos[cam_id] = cp[b]
        d.cam_xmat[cam_id] = cm[b]
        r.update_scene(d, camera=cam_id)
        img = r.render()
        if want_seg:
            out[b] = np.where(img[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), img[..., 0], -1)
        else:
            out[b] = img
    return out.reshape(lead + out.shape[1:])


def render(rparams, geom_xpos, geom_xmat, cam_xpos, cam_xmat):
    """Same contract as ``render.render`` (one world, vmappable): (rgb uint8 [H,W,3], seg int32 [H,W]).

    RGB and segmentation are two callbacks, so a caller that drops ``seg`` (every observation path) pays
    for one pass only: XLA removes the unused pure callback.
    """
    H, W = rparams.height, rparams.width
    args = (geom_xpos.astype(jnp.float32), geom_xmat.astype(jnp.float32),
            cam_xpos.astype(jnp.float32), cam_xmat.astype(jnp.float32))
    rgb = jax.pure_callback(functools.partial(_host_render, rparams.gl_key, H, W, rparams.cam_id, False),
                            jax.ShapeDtypeStruct((H, W, 3), jnp.uint8), *args, vmap_method="broadcast_all")
    seg = jax.pure_callback(functools.partial(_host_render, rparams.gl_key, H, W, rparams.cam_id, True),
                            jax.ShapeDtypeStruct((H, W), jnp.int32), *args, vmap_method="broadcast_all")
    return rgb, seg
