"""Where a body appears in a camera's observation crop (MuJoCo kinematics on the CPU; scene checks and tests).

``subtree_in_view`` answers "does the policy see this body?" without rendering: the largest |image coordinate|
of the geom centres of ``body``'s subtree (and optional sites) in ``camera``'s view, in units of the half-width
of the observation's centre crop (the paper: 90 % of the area). Below 1: inside the frame the policy sees.
"""

from __future__ import annotations

import mujoco
import numpy as np


def subtree_in_view(model: mujoco.MjModel, qpos, body: str, camera: str, crop_area: float = 0.9,
                    sites: tuple[str, ...] = ()) -> float:
    """Largest |x/z| or |y/z| (camera frame) of the geom centres of ``body``'s subtree and of ``sites``, over
    ``tan(fovy / 2) * sqrt(crop_area)``; ``inf`` when any of them is behind the camera."""
    d = mujoco.MjData(model)
    d.qpos[:len(np.ravel(qpos))] = np.ravel(np.asarray(qpos, np.float64))
    mujoco.mj_kinematics(model, d)
    mujoco.mj_camlight(model, d)
    cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    below = {mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, body)}
    for b in range(model.nbody):  # bodies are stored parents first
        if model.body_parentid[b] in below:
            below.add(b)
    pts = [d.geom_xpos[g] for g in range(model.ngeom) if model.geom_bodyid[g] in below]
    pts += [d.site_xpos[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, s)] for s in sites]
    rot, pos = d.cam_xmat[cam].reshape(3, 3), d.cam_xpos[cam]
    half = np.tan(np.deg2rad(model.cam_fovy[cam]) / 2) * np.sqrt(crop_area)
    worst = 0.0
    for p in pts:
        x, y, z = rot.T @ (p - pos)  # camera frame: x right, y up, looking along -z
        if z >= 0:
            return float("inf")
        worst = max(worst, abs(x / -z) / half, abs(y / -z) / half)
    return worst
