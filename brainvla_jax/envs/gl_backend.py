"""MuJoCo's OpenGL renderer as a drop-in backend of :func:`brainvla_jax.envs.render.render` (CPU hosts).

Why: on a host without an accelerator the JAX ray caster costs ~40 ms per 256² D1 frame on 2 cores, while
``mujoco.Renderer`` (EGL/OSMesa, Mesa's software rasteriser) draws the same frame in a few ms. On such hosts
the observation renderer can call MuJoCo's renderer through ``jax.pure_callback`` **(ours)**: the poses still
come from MJX inside the jitted rollout (geom/camera poses after kinematics + camlight), only the rasterising
runs on the host - in a child process that owns every GL context (``brainvla_jax._gl_server``: Mesa's LLVM
in the main process crashed a later ``import torch``/triton) - so nothing else in the rollout changes. With
``offsamples=0`` (set in the server's copy of the model) its pixels match the ray caster's to the parity measured by ``tests/test_render.py`` (segmentation
agreement ≥ 0.999, mean |ΔRGB| ≈ 0.02-0.06/255). On a GPU the ray caster stays the default: a host callback
inside a GPU rollout would be a device->host round trip per query.

Selection (``render_params.scene_render_params(..., backend=...)``, default from ``BRAINVLA_RENDERER``):
``"jax"`` always ray casts; ``"mujoco"`` always uses this module (error if no GL context); ``"auto"`` uses this
module when JAX's default backend is the CPU and a headless GL context can be made, else the ray caster.
"""

from __future__ import annotations

import atexit
import concurrent.futures
import functools
import hashlib
import os
import pickle
import subprocess
import sys
import threading

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from brainvla_jax import _gl_server

BACKENDS = ("auto", "jax", "mujoco")

_MODELS: dict[str, bytes] = {}  # key -> pickled MjModel, sent to each GL server with its first frame


class _Server:
    """One GL child process (``brainvla_jax._gl_server``), started on first use. Calls are serialised by a
    lock: XLA may run host callbacks on several of its threads."""

    def __init__(self):
        self.proc = None
        self.sent: set = set()  # model keys this process already holds
        self.lock = threading.Lock()

    def call(self, *req, key: str | None = None):
        """Send one request and wait for the reply; ``key``: a model the request needs (sent once)."""
        with self.lock:
            if self.proc is None or self.proc.poll() is not None:
                self.proc = subprocess.Popen([sys.executable, "-m", "brainvla_jax._gl_server"],
                                             stdin=subprocess.PIPE, stdout=subprocess.PIPE)
                self.sent = set()
                atexit.register(self.close)
            if key is not None:  # ("draw", key, model_or_None, ...)
                req = req[:2] + (None if key in self.sent else _MODELS[key],) + req[2:]
            try:
                _gl_server._write(self.proc.stdin, req)
                out = _gl_server._read(self.proc.stdout)
            except (BrokenPipeError, OSError) as e:
                out = ("error", f"{type(e).__name__}: {e}")
            if out is None:
                out = ("error", f"the GL server exited (code {self.proc.poll()}); see its messages above")
            elif key is not None:
                self.sent.add(key)
        if isinstance(out, tuple) and len(out) == 2 and out[0] == "error":
            raise RuntimeError(f"MuJoCo OpenGL renderer (brainvla_jax._gl_server): {out[1]}")
        return out

    def close(self):
        if self.proc is not None and self.proc.poll() is None:
            self.proc.stdin.close()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()


def _n_servers() -> int:
    """GL processes a batch is split across: ``BRAINVLA_GL_PROCS``, default one per CPU core up to 4 (Mesa's
    rasteriser is partly serial: two processes drew 1.4x the frames of one on 2 cores, env_bench)."""
    v = os.environ.get("BRAINVLA_GL_PROCS", "")
    try:
        n = int(v) if v.strip() else min(4, os.cpu_count() or 1)
    except ValueError:
        n = 0
    if n < 1:
        raise ValueError(f"BRAINVLA_GL_PROCS={v!r}: expected a positive number of GL processes")
    return n


_SERVERS: list[_Server] = []
_POOL: concurrent.futures.ThreadPoolExecutor | None = None
_SERVERS_LOCK = threading.Lock()


def _servers(n: int) -> list[_Server]:
    global _POOL
    with _SERVERS_LOCK:  # first calls may come from several XLA threads at once
        while len(_SERVERS) < n:
            _SERVERS.append(_Server())
        if n > 1 and _POOL is None:
            _POOL = concurrent.futures.ThreadPoolExecutor(max_workers=4, thread_name_prefix="brainvla-gl")
        return _SERVERS[:n]


def default_backend() -> str:
    """The backend named by ``BRAINVLA_RENDERER`` (``auto`` when unset)."""
    b = os.environ.get("BRAINVLA_RENDERER", "auto").strip().lower() or "auto"
    if b not in BACKENDS:
        raise ValueError(f"BRAINVLA_RENDERER={b!r}: expected one of {BACKENDS}")
    return b


@functools.lru_cache(maxsize=1)
def gl_status() -> tuple[bool, str]:
    """(True, "") when the GL server can create a headless ``mujoco.Renderer``, else (False, reason)."""
    try:
        return tuple(_servers(1)[0].call("probe"))
    except RuntimeError as e:
        return False, str(e)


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
    """Keep ``mj_model`` for the GL server (multisampling is turned off there) and return its content key."""
    buf = np.empty(mujoco.mj_sizeModel(mj_model), np.uint8)
    mujoco.mj_saveModel(mj_model, None, buf)
    key = hashlib.sha1(buf.tobytes()).hexdigest()[:16]
    _n_servers()  # a bad BRAINVLA_GL_PROCS fails here, on the host, not inside a jitted callback
    _MODELS.setdefault(key, pickle.dumps(mj_model))
    return key


def _host_render(key, height, width, cam_id, want_seg, geom_xpos, geom_xmat, cam_xpos, cam_xmat):
    """The callback: the (flattened) batch split across the GL processes, drawn concurrently."""
    lead = cam_xpos.shape[:-1]
    ngeom = geom_xpos.shape[-2]
    arrays = (np.asarray(geom_xpos, np.float64).reshape((-1, ngeom, 3)),
              np.asarray(geom_xmat, np.float64).reshape((-1, ngeom, 9)),
              np.asarray(cam_xpos, np.float64).reshape((-1, 3)),
              np.asarray(cam_xmat, np.float64).reshape((-1, 9)))
    B = arrays[0].shape[0]
    servers = _servers(max(1, min(_n_servers(), B)))
    parts = np.array_split(np.arange(B), len(servers))

    def draw(srv, ix):
        return srv.call("draw", key, height, width, cam_id, want_seg, *(a[ix] for a in arrays), key=key)

    if len(servers) == 1:
        out = draw(servers[0], parts[0])
    else:
        out = np.concatenate(list(_POOL.map(draw, servers, parts)), 0)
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
