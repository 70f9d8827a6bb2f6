"""Batched ray-cast renderer in JAX for MuJoCo scenes made of analytic primitives (what it reads from the model:
:mod:`brainvla_jax.envs.render_params`).

One world per call (``render``); batching is ``jax.vmap`` / ``jax.lax.map`` at the call site
(``render_batch`` does the chunked version). Every pixel casts one ray from the MJCF camera
(pose from ``mjx`` data after kinematics + ``mjx.camlight``, ``fovy`` from the model), intersects
it analytically with every visible geom (plane, sphere, capsule, ellipsoid, cylinder, box), keeps
the nearest hit and shades it with MuJoCo's lighting model:

    colour = rgb * (sum_l ambient_l + sum_l diffuse_l * max(0, n . L_l)) + emission * rgb
             + sum_l specular_l * mat_specular * max(0, n . h_l) ** (128 * shininess)

with the headlight (a directional light along the camera's view direction, MuJoCo defaults
ambient 0.1, diffuse 0.4, specular 0.5) plus the model's active directional and spot lights (spot:
cutoff, exponent, attenuation 1 / (a0 + a1 d + a2 d^2)), h = the half vector towards a local viewer,
material defaults specular 0.5 / shininess 0.5 for geoms without a material; clamped to [0, 1] and
rounded to uint8. This is what MuJoCo's OpenGL renderer computes for an opaque, untextured scene
with ``castshadow="false"`` lights and ``offsamples=0``: flat faces match exactly, curved geoms
differ by a few levels where MuJoCo's tessellation shows (measured agreement printed by
tests/test_render.py). The project's scenes are matte (no specular) **(ours)**.

Not rendered (documented limits): shadows, textures, reflections, fog/haze, transparency
(geom alpha must be 0 or 1), sites, meshes/height fields, geom groups >= 3 (MuJoCo's default
viewer hides them too), point lights (MuJoCo's classic renderer ignores them too). Background pixels are black (MuJoCo's clear colour without a skybox)
and get segmentation id -1.

Observation transform (the paper's preprocessing): render at 256x256, center crop 90 % of the
*area* (side ``round(256 * sqrt(0.9)) = 243``, offset ``(256 - 243) // 2 = 6`` from the top/left),
resize to 224x224 with antialiased bilinear filtering (``jax.image.resize``'s kernel, applied as its
K <= 3 nonzero taps per output sample) **(ours: filter;
the paper's appendix says "resized to 256x256" — the design's 224 input of OpenVLA wins)**.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from brainvla_jax.envs import base, gl_backend
from brainvla_jax.envs.render_params import (BOX, CAPSULE, CYLINDER, ELLIPSOID, PLANE, RENDER_SIZE, SPHERE,
                                           RenderParams, make_render_params)

_INF = 1e30

OBS_SIZE = 224
CROP_AREA = 0.9


# ---------------------------------------------------------------------------------------------
# Ray-primitive intersections in the geom's local frame. o: [3] ray origin, d: [P, 3] directions
# (not unit: camera-frame z = -1, so t is the depth along the view axis). Returns t [P], _INF on
# a miss. Only entry points count (front faces), as MuJoCo culls back faces.


def _sphere_t(o, d, r):
    a = jnp.sum(d * d, -1)
    b = d @ o
    c = o @ o - r * r
    disc = b * b - a * c
    t = (-b - jnp.sqrt(jnp.maximum(disc, 0.0))) / a
    return jnp.where((disc >= 0.0) & (t > 0.0), t, _INF)


def _plane_t(o, d, s):
    dz = d[:, 2]
    t = -o[2] / jnp.where(dz < 0.0, dz, -1.0)
    x = o[0] + t * d[:, 0]
    y = o[1] + t * d[:, 1]
    inside = ((s[0] <= 0.0) | (jnp.abs(x) <= s[0])) & ((s[1] <= 0.0) | (jnp.abs(y) <= s[1]))
    return jnp.where((o[2] > 0.0) & (dz < 0.0) & inside, t, _INF)


def _safe_inv(x):
    return 1.0 / jnp.where(jnp.abs(x) < 1e-20, jnp.where(x >= 0.0, 1e-20, -1e-20), x)


def _box_t(o, d, s):
    inv = _safe_inv(d)
    t1 = (-s - o) * inv
    t2 = (s - o) * inv
    tn = jnp.max(jnp.minimum(t1, t2), -1)
    tf = jnp.min(jnp.maximum(t1, t2), -1)
    return jnp.where((tn <= tf) & (tn > 0.0), tn, _INF)


def _tube_t(o, d, r, h):
    """Entry into the infinite cylinder x^2 + y^2 = r^2, kept where |z| <= h."""
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    b = o[0] * d[:, 0] + o[1] * d[:, 1]
    c = o[0] ** 2 + o[1] ** 2 - r * r
    disc = b * b - a * c
    a_safe = jnp.where(a > 1e-20, a, 1.0)
    t = (-b - jnp.sqrt(jnp.maximum(disc, 0.0))) / a_safe
    z = o[2] + t * d[:, 2]
    return jnp.where((a > 1e-20) & (disc >= 0.0) & (t > 0.0) & (jnp.abs(z) <= h), t, _INF)


def _cylinder_t(o, d, s):
    r, h = s[0], s[1]
    side = _tube_t(o, d, r, h)
    dz = d[:, 2]
    zc = jnp.where(o[2] >= 0.0, h, -h)  # the cap facing the origin
    t = (zc - o[2]) * _safe_inv(dz)
    x = o[0] + t * d[:, 0]
    y = o[1] + t * d[:, 1]
    cap = jnp.where((jnp.abs(o[2]) > h) & (t > 0.0) & (x * x + y * y <= r * r), t, _INF)
    return jnp.minimum(side, cap)


def _capsule_t(o, d, s):
    r, h = s[0], s[1]
    ez = jnp.array([0.0, 0.0, 1.0], o.dtype) * h
    return jnp.minimum(_tube_t(o, d, r, h), jnp.minimum(_sphere_t(o - ez, d, r), _sphere_t(o + ez, d, r)))


def _ellipsoid_t(o, d, s):
    return _sphere_t(o / s, d / s, 1.0)


_INTERSECT = {
    PLANE: _plane_t,
    SPHERE: lambda o, d, s: _sphere_t(o, d, s[0]),
    CAPSULE: _capsule_t,
    ELLIPSOID: _ellipsoid_t,
    CYLINDER: _cylinder_t,
    BOX: _box_t,
}


def _local_normal(gtype, p, s):
    """Outward normal at local hit points p [P, 3] for per-pixel geom types gtype [P] and sizes s [P, 3]."""
    ez = jnp.array([0.0, 0.0, 1.0], p.dtype)
    n_plane = jnp.broadcast_to(ez, p.shape)
    n_sphere = p
    n_ell = p / (s * s)
    q = jnp.abs(p) / jnp.maximum(s, 1e-12)
    face = jnp.argmax(q, -1)
    n_box = jax.nn.one_hot(face, 3, dtype=p.dtype) * jnp.sign(p)
    rad = jnp.sqrt(p[:, 0] ** 2 + p[:, 1] ** 2) / jnp.maximum(s[:, 0], 1e-12)
    on_cap = jnp.abs(p[:, 2]) / jnp.maximum(s[:, 1], 1e-12) > rad
    n_cyl = jnp.where(on_cap[:, None], ez * jnp.sign(p[:, 2:3]), p * jnp.array([1.0, 1.0, 0.0], p.dtype))
    n_cap = p - ez * jnp.clip(p[:, 2:3], -s[:, 1:2], s[:, 1:2])
    g = gtype[:, None]
    n = jnp.select(
        [g == PLANE, g == SPHERE, g == CAPSULE, g == ELLIPSOID, g == CYLINDER],
        [n_plane, n_sphere, n_cap, n_ell, n_cyl],
        n_box,
    )
    return n / jnp.maximum(jnp.linalg.norm(n, axis=-1, keepdims=True), 1e-12)


def camera_rays(fovy, height: int, width: int):
    """Camera-frame ray directions [H*W, 3] (x right, y up, looking along -z; z component -1)."""
    tan = jnp.tan(jnp.deg2rad(fovy) / 2.0)
    u = (2.0 * (jnp.arange(width, dtype=jnp.float32) + 0.5) / width - 1.0) * tan * (width / height)
    v = (1.0 - 2.0 * (jnp.arange(height, dtype=jnp.float32) + 0.5) / height) * tan
    uu, vv = jnp.meshgrid(u, v)  # [H, W], row 0 = top of the image
    return jnp.stack([uu, vv, -jnp.ones_like(uu)], -1).reshape(-1, 3)


def _trace(rparams: RenderParams, geom_xpos, geom_xmat, cam_xpos, cam_xmat):
    """Nearest hits of all pixel rays: (t [P] depth, hit [P], k [P] index into rendered geoms,
    normal [P, 3] world, dw [P, 3] world ray directions)."""
    H, W = rparams.height, rparams.width
    dcam = camera_rays(rparams.fovy, H, W)  # [P, 3]
    dw = dcam @ cam_xmat.T  # world directions, [P, 3]
    P = H * W
    if not rparams.type_slices:
        z = jnp.zeros(P, jnp.int32)
        return jnp.full(P, _INF), jnp.zeros(P, bool), z, jnp.zeros((P, 3)), dw
    pos = geom_xpos[rparams.geom_id]
    mat = geom_xmat[rparams.geom_id]
    o_loc = jnp.einsum("gji,gj->gi", mat, cam_xpos[None, :] - pos)  # R^T (c - p), [G, 3]
    ts = []
    for gtype, a, b in rparams.type_slices:
        fn = _INTERSECT[gtype]

        def one(o, R, s, fn=fn):
            return fn(o, dw @ R, s)  # d_local = R^T d, as rows

        ts.append(jax.vmap(one)(o_loc[a:b], mat[a:b], rparams.size[a:b]))
    t_all = jnp.concatenate(ts, 0)  # [G, P]
    t_all = jnp.where((t_all > rparams.znear) & (t_all < rparams.zfar), t_all, _INF)
    k = jnp.argmin(t_all, 0)  # [P]
    t = jnp.take_along_axis(t_all, k[None], 0)[0]
    hit = t < _INF * 0.5
    gtypes = np.concatenate([np.full(b - a, gt, np.int32) for gt, a, b in rparams.type_slices])
    gtype = jnp.asarray(gtypes)[k]
    R = mat[k]  # [P, 3, 3]
    d_k = jnp.einsum("pji,pj->pi", R, dw)
    t_safe = jnp.where(hit, t, 0.0)
    p_loc = o_loc[k] + t_safe[:, None] * d_k
    n = jnp.einsum("pij,pj->pi", R, _local_normal(gtype, p_loc, rparams.size[k]))
    return t, hit, k, n, dw


def trace(rparams: RenderParams, geom_xpos, geom_xmat, cam_xpos, cam_xmat):
    """Geometry only: (depth float32 [H, W] along the camera axis, inf for background; seg int32 [H, W];
    normal float32 [H, W, 3] world unit normals). Arguments as for ``render``."""
    H, W = rparams.height, rparams.width
    t, hit, k, n, _ = _trace(rparams, geom_xpos, geom_xmat, cam_xpos, cam_xmat)
    seg = jnp.where(hit, rparams.geom_id[k] if rparams.type_slices else -1, -1).astype(jnp.int32)
    return jnp.where(hit, t, jnp.inf).reshape(H, W), seg.reshape(H, W), n.reshape(H, W, 3)


def render(rparams: RenderParams, geom_xpos, geom_xmat, cam_xpos, cam_xmat):
    """Ray-cast one world.

    Args:
      rparams: from ``make_render_params``.
      geom_xpos: float [ngeom, 3] world geom positions (all of the model's geoms, e.g. ``mjx.Data.geom_xpos``).
      geom_xmat: float [ngeom, 3, 3] world geom orientations.
      cam_xpos: float [3] position of the camera ``rparams.cam_id`` (``data.cam_xpos[cam_id]``).
      cam_xmat: float [3, 3] its orientation (columns = camera x, y, z axes in world).
    Returns:
      rgb uint8 [H, W, 3], seg int32 [H, W] (MuJoCo geom id of the visible geom, -1 for background).
    """
    H, W = rparams.height, rparams.width
    if rparams.gl_key is not None:
        return gl_backend.render(rparams, geom_xpos, geom_xmat, cam_xpos, cam_xmat)
    if not rparams.type_slices:
        return jnp.zeros((H, W, 3), jnp.uint8), jnp.full((H, W), -1, jnp.int32)
    t, hit, k, n, dw = _trace(rparams, geom_xpos, geom_xmat, cam_xpos, cam_xmat)
    t_safe = jnp.where(hit, t, 0.0)
    p_world = cam_xpos[None, :] + t_safe[:, None] * dw
    view = -dw / jnp.linalg.norm(dw, axis=-1, keepdims=True)  # towards the eye

    # Lights: headlight (directional, along the view axis) + model lights.
    fwd = -cam_xmat[:, 2]
    amb = rparams.head_ambient[None, :] + jnp.sum(rparams.light_ambient, 0)[None, :]
    ndl_h = jnp.maximum(n @ (-fwd), 0.0)
    diff = ndl_h[:, None] * rparams.head_diffuse[None, :]
    spec_exp = 128.0 * rparams.shininess[k]
    hvec = view - fwd[None, :]
    hvec = hvec / jnp.maximum(jnp.linalg.norm(hvec, axis=-1, keepdims=True), 1e-12)
    spec = jnp.where(ndl_h > 0, jnp.maximum(jnp.sum(n * hvec, -1), 0.0) ** spec_exp, 0.0)[:, None] * rparams.head_specular
    for li in range(rparams.light_pos.shape[0]):
        directional = rparams.light_directional[li]
        to_light = rparams.light_pos[li][None, :] - p_world
        dist = jnp.linalg.norm(to_light, axis=-1)
        ldir = jnp.where(directional, -rparams.light_dir[li][None, :], to_light / jnp.maximum(dist, 1e-12)[:, None])
        att = rparams.light_attenuation[li]
        atten = jnp.where(directional, 1.0, 1.0 / (att[0] + att[1] * dist + att[2] * dist * dist))
        cos_spot = jnp.sum(-ldir * rparams.light_dir[li][None, :], -1)
        spot = jnp.where(
            cos_spot >= rparams.light_cos_cutoff[li], jnp.maximum(cos_spot, 0.0) ** rparams.light_exponent[li], 0.0
        )
        spot = jnp.where(directional, 1.0, spot) * atten
        ndl = jnp.maximum(jnp.sum(n * ldir, -1), 0.0)
        diff = diff + (spot * ndl)[:, None] * rparams.light_diffuse[li][None, :]
        hl = view + ldir
        hl = hl / jnp.maximum(jnp.linalg.norm(hl, axis=-1, keepdims=True), 1e-12)
        s_l = jnp.where(ndl > 0, jnp.maximum(jnp.sum(n * hl, -1), 0.0) ** spec_exp, 0.0) * spot
        spec = spec + s_l[:, None] * rparams.light_specular[li][None, :]
    base = rparams.rgb[k]
    col = base * (amb + diff) + base * rparams.emission[k][:, None] + spec * rparams.specular[k][:, None]
    col = jnp.where(hit[:, None], col, 0.0)
    rgb = jnp.round(jnp.clip(col, 0.0, 1.0) * 255.0).astype(jnp.uint8).reshape(H, W, 3)
    seg = jnp.where(hit, rparams.geom_id[k], -1).astype(jnp.int32).reshape(H, W)
    return rgb, seg


def render_batch(rparams: RenderParams, geom_xpos, geom_xmat, cam_xpos, cam_xmat, chunk: int | None = None):
    """``render`` over a leading batch axis B; ``chunk`` worlds at a time (``lax.map``) to bound memory.

    Shapes: geom_xpos [B, ngeom, 3], geom_xmat [B, ngeom, 3, 3], cam_xpos [B, 3], cam_xmat [B, 3, 3]
    -> rgb uint8 [B, H, W, 3], seg int32 [B, H, W]. ``chunk=None`` vmaps the whole batch at once.
    """
    f = functools.partial(render, rparams)
    if chunk is None or chunk >= geom_xpos.shape[0]:
        return jax.vmap(f)(geom_xpos, geom_xmat, cam_xpos, cam_xmat)
    return jax.lax.map(lambda a: f(*a), (geom_xpos, geom_xmat, cam_xpos, cam_xmat), batch_size=int(chunk))


def render_data(rparams: RenderParams, data):
    """``render`` from an ``mjx.Data`` (one world) that has kinematics and camlight computed."""
    return render(rparams, data.geom_xpos, data.geom_xmat, data.cam_xpos[rparams.cam_id], data.cam_xmat[rparams.cam_id])


def crop_side(size: int = RENDER_SIZE, area: float = CROP_AREA) -> int:
    """Side of the centered square crop that keeps ``area`` of a ``size``-square image (256 -> 243)."""
    return int(round(size * math.sqrt(area)))


def observation_transform(rgb, out_size: int = OBS_SIZE, area: float = CROP_AREA):
    """Center crop ``area`` of the image area, then antialiased bilinear resize to out_size^2.

    Args:
      rgb: uint8 [..., S, S, 3] (jnp or np), normally S = 256.
    Returns:
      uint8 [..., out_size, out_size, 3] (jnp).
    """
    rgb = jnp.asarray(rgb)
    if rgb.ndim < 3 or rgb.shape[-1] != 3 or rgb.shape[-2] != rgb.shape[-3]:
        raise ValueError(f"expected a square RGB image [..., S, S, 3], got shape {tuple(rgb.shape)}")
    size = rgb.shape[-2]
    side = crop_side(size, area)
    off = (size - side) // 2
    crop = rgb[..., off : off + side, off : off + side, :].astype(jnp.float32)
    idx, w = _resample_taps(side, int(out_size))
    # Separable: rows then columns, each output pixel a K-tap weighted sum (K <= 3 for 243 -> 224), written as
    # K constant-index gathers (measured on 2 CPU cores: 4.6x faster than the dense resize, 2.5x than a matmul).
    K = idx.shape[1]
    rows = sum(crop[..., idx[:, k], :, :] * w[:, k, None, None] for k in range(K))
    out = sum(rows[..., :, idx[:, k], :] * w[None, :, k, None] for k in range(K))
    return jnp.round(jnp.clip(out, 0.0, 255.0)).astype(jnp.uint8)


@functools.lru_cache(maxsize=16)
def _resample_taps(in_size: int, out_size: int):
    """The 1-D antialiased bilinear resampling of ``jax.image.resize`` (in_size -> out_size) as sparse taps:
    (idx int32 [out, K], w float32 [out, K]). The dense weight matrix is read off by resizing the identity
    (the resize is linear and separable), then its K nonzeros per row are kept: the same function as the
    dense resize (to float32 rounding) with K instead of in_size multiply-adds per output sample."""
    with jax.ensure_compile_time_eval():  # constants, also when first called while tracing
        dense = np.asarray(jax.image.resize(jnp.eye(in_size, dtype=jnp.float32), (out_size, in_size),
                                            method="bilinear", antialias=True), np.float32)
    K = max(1, int((dense != 0).sum(1).max()))
    idx = np.argsort(dense == 0, axis=1, kind="stable")[:, :K].astype(np.int32)  # nonzero columns first
    return idx, np.take_along_axis(dense, idx, 1)


# ---------------------------------------------------------------------------------------------
# Plain entry point for tools and tests.


_checked: set = set()


@functools.lru_cache(maxsize=8)
def _qpos_renderer(mjcf_xml: str, camera, height: int, width: int):
    from mujoco import mjx

    mjm = mujoco.MjModel.from_xml_string(mjcf_xml)
    rp = make_render_params(mjm, camera, height, width)
    m = mjx.put_model(mjm, impl="jax")
    d0 = mjx.make_data(m, impl="jax")

    def one(qpos, mocap_pos):
        return render_data(rp, base.model_camera_data(m, d0, qpos, mocap_pos))

    return mjm, jax.jit(jax.vmap(one))


def render_qpos(mjcf_xml: str, qpos, mocap_pos, camera="front", height: int = RENDER_SIZE, width: int = RENDER_SIZE):
    """Render worlds given joint positions and mocap positions (jitted once per xml/camera/size/batch).

    Args:
      mjcf_xml: MJCF text of the scene.
      qpos: float [B, nq]; mocap_pos: float [B, nmocap, 3] (mocap orientations keep the model's).
    Returns:
      (rgb uint8 [B, H, W, 3], seg int32 [B, H, W]) as numpy arrays; seg holds MuJoCo geom ids, -1 = background.
    """
    mjm = mujoco.MjModel.from_xml_string(mjcf_xml) if mjcf_xml not in _checked else None
    if mjm is not None:
        if mjm.nv == 0:
            raise ValueError("the model has zero degrees of freedom, which MJX cannot scan; add a joint to a body")
        _checked.add(mjcf_xml)
    mjm, fn = _qpos_renderer(mjcf_xml, camera, int(height), int(width))
    qpos = np.asarray(qpos, np.float32)
    mocap_pos = np.asarray(mocap_pos, np.float32)
    if qpos.ndim != 2 or qpos.shape[1] != mjm.nq:
        raise ValueError(f"expected qpos [B, {mjm.nq}], got {qpos.shape}")
    if mocap_pos.shape != (qpos.shape[0], mjm.nmocap, 3):
        raise ValueError(f"expected mocap_pos [{qpos.shape[0]}, {mjm.nmocap}, 3], got {mocap_pos.shape}")
    rgb, seg = fn(jnp.asarray(qpos), jnp.asarray(mocap_pos))
    return np.asarray(rgb), np.asarray(seg)


# ---------------------------------------------------------------------------------------------
# Reference: MuJoCo's OpenGL renderer (headless: MUJOCO_GL=egl or osmesa).


def gl_render_qpos(mj_model: mujoco.MjModel, qpos, mocap_pos, camera="front", height=RENDER_SIZE, width=RENDER_SIZE):
    """Render the same states with ``mujoco.Renderer`` (rgb uint8 [B,H,W,3], seg int32 [B,H,W] geom ids).

    Segmentation pixels that show a non-geom object (e.g. a site) are -1 like background. Needs a
    headless OpenGL context (``MUJOCO_GL=egl`` or ``osmesa`` set before mujoco is imported).
    """
    qpos = np.asarray(qpos, np.float64)
    mocap_pos = np.asarray(mocap_pos, np.float64)
    d = mujoco.MjData(mj_model)
    r = mujoco.Renderer(mj_model, int(height), int(width))
    rgbs, segs = [], []
    try:
        for b in range(qpos.shape[0]):
            d.qpos[:] = qpos[b]
            if mj_model.nmocap:
                d.mocap_pos[:] = mocap_pos[b]
            mujoco.mj_forward(mj_model, d)
            r.disable_segmentation_rendering()
            r.update_scene(d, camera=camera)
            rgbs.append(r.render().copy())
            r.enable_segmentation_rendering()
            r.update_scene(d, camera=camera)
            s = r.render()
            segs.append(np.where(s[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), s[..., 0], -1).astype(np.int32))
    finally:
        r.close()
    return np.stack(rgbs), np.stack(segs)


# ---------------------------------------------------------------------------------------------
# Environment observations: THE render chain (kinematics -> camera/light -> ray cast -> crop). Rollouts,
# training frames (envs.sim.FrameRenderer) and the render command all go through ``render_state`` /
# ``envs.sim.observe``.


def render_qpos_state(env_params: base.EnvParams, rparams: RenderParams, qpos, mocap_pos):
    """Render one world at (qpos [nq], mocap_pos [nmocap, 3]): kinematics + camlight in MJX, then ray cast
    (or the GL backend). Returns (rgb uint8 [H, W, 3], seg int32 [H, W])."""
    return render_data(rparams, base.camera_data(env_params, qpos, mocap_pos))


def render_state(env_params: base.EnvParams, rparams: RenderParams, state: base.EnvState):
    """Render one env state: (rgb [H,W,3], seg [H,W]). Vmappable over ``state``."""
    return render_qpos_state(env_params, rparams, state.qpos, state.mocap_pos)
