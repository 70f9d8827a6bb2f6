"""The child process that owns every OpenGL context of the CPU observation backend (envs/gl_backend.py).

Run as ``python -m brainvla_jax._gl_server``; it talks to its parent over stdin/stdout with length-prefixed
pickles (``_read`` / ``_write``). Why a process and not a thread: Mesa's software rasteriser loads its own
LLVM, and importing torch's triton into a process that already holds it crashed the interpreter (measured:
SIGSEGV in ``import triton`` after the first EGL context). Here the parent never loads Mesa at all.

Requests: ``("probe",)`` -> ``(True, "")`` or ``(False, reason)``; ``("draw", model_key, model_pickle_or_None,
height, width, cam_id, want_seg, geom_xpos [B,G,3], geom_xmat [B,G,9], cam_xpos [B,3], cam_xmat [B,9])`` ->
frames ``uint8 [B,H,W,3]`` (or seg ``int32 [B,H,W]``). Any failure answers ``("error", text)``. EOF on stdin ends it.
Imports only numpy and mujoco (no JAX), so it starts in about a second.
"""

from __future__ import annotations

import os
import pickle
import struct
import sys


def _read(f):
    head = f.read(8)
    if len(head) < 8:
        return None
    (n,) = struct.unpack("<Q", head)
    return pickle.loads(f.read(n))


def _write(f, obj):
    b = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    f.write(struct.pack("<Q", len(b)))
    f.write(b)
    f.flush()


def _probe():
    import mujoco

    try:
        m = mujoco.MjModel.from_xml_string("<mujoco><worldbody><geom size='0.1'/></worldbody></mujoco>")
        r = mujoco.Renderer(m, 8, 8)
        r.close()
        return True, ""
    except Exception as e:  # noqa: BLE001 - any failure means "no GL here"; the reason goes back
        return False, f"{type(e).__name__}: {e} (MUJOCO_GL={os.environ.get('MUJOCO_GL', '')!r})"


def _draw(models, renderers, key, model_pickle, height, width, cam_id, want_seg, gp, gm, cp, cm):
    import mujoco
    import numpy as np

    if key not in models:
        if model_pickle is None:
            raise KeyError(f"model {key} was never sent to the GL server")
        m = pickle.loads(model_pickle)
        m.vis.quality.offsamples = 0  # the ray caster's pixels: no multisampling
        models[key] = m
    k = (key, height, width)
    if k not in renderers:
        m = models[key]
        d = mujoco.MjData(m)
        mujoco.mj_forward(m, d)  # fixed world lights: their poses once (render.py rejects moving lights)
        renderers[k] = (m, d, mujoco.Renderer(m, height, width))
    m, d, r = renderers[k]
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
        out[b] = np.where(img[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), img[..., 0], -1) if want_seg else img
    return out


def main():
    fin = sys.stdin.buffer
    fout = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)  # anything a library prints goes to stderr, never into the reply stream
    models, renderers = {}, {}
    try:
        while True:
            req = _read(fin)
            if req is None:
                break
            try:
                if req[0] == "probe":
                    _write(fout, _probe())
                elif req[0] == "draw":
                    _write(fout, _draw(models, renderers, *req[1:]))
                else:
                    _write(fout, ("error", f"unknown request {req[0]!r}"))
            except Exception as e:  # noqa: BLE001 - reported to the parent, which raises it
                _write(fout, ("error", f"{type(e).__name__}: {e}"))
    finally:
        for _, _, r in renderers.values():
            r.close()


if __name__ == "__main__":
    main()
