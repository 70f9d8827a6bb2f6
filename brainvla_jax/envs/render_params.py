"""What the ray caster (:mod:`brainvla_jax.envs.render`) reads from a compiled MuJoCo model: the rendered geoms
(type, size, colour, material), the fixed lights, the headlight and the camera, as one :class:`RenderParams`.

Not rendered (documented limits, refused here with a ValueError where the model has them): textures, partial
transparency (geom alpha must be 0 or 1), meshes/height fields, lights on moving bodies. Geom groups >= 3
(MuJoCo's default viewer hides them too) and point lights (MuJoCo's classic renderer ignores them too) are
skipped.
"""

from __future__ import annotations

import flax.struct as struct
import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from brainvla_jax.envs import gl_backend

# MuJoCo geom type ids (mjtGeom).
PLANE, HFIELD, SPHERE, CAPSULE, ELLIPSOID, CYLINDER, BOX = 0, 1, 2, 3, 4, 5, 6
SUPPORTED_TYPES = (PLANE, SPHERE, CAPSULE, ELLIPSOID, CYLINDER, BOX)
_TYPE_NAMES = {0: "plane", 1: "hfield", 2: "sphere", 3: "capsule", 4: "ellipsoid", 5: "cylinder", 6: "box", 7: "mesh"}
_LIGHT_SPOT, _LIGHT_DIRECTIONAL, _LIGHT_POINT = 0, 1, 2
RENDER_SIZE = 256


@struct.dataclass
class RenderParams:
    """Everything the ray caster needs about one scene + camera (arrays are leaves, layout is static).

    The G rendered geoms are sorted by type; ``type_slices`` holds (type, start, stop) into them.
    """

    geom_id: jax.Array  # int32 [G]   MuJoCo geom id of each rendered geom
    size: jax.Array  # float32 [G, 3]
    rgb: jax.Array  # float32 [G, 3]
    emission: jax.Array  # float32 [G]
    specular: jax.Array  # float32 [G]
    shininess: jax.Array  # float32 [G]
    light_pos: jax.Array  # float32 [L, 3] world
    light_dir: jax.Array  # float32 [L, 3] world, direction the light travels (unit)
    light_ambient: jax.Array  # float32 [L, 3]
    light_diffuse: jax.Array  # float32 [L, 3]
    light_specular: jax.Array  # float32 [L, 3]
    light_directional: jax.Array  # bool [L]
    light_attenuation: jax.Array  # float32 [L, 3]
    light_cos_cutoff: jax.Array  # float32 [L]
    light_exponent: jax.Array  # float32 [L]
    head_ambient: jax.Array  # float32 [3] (zeros when the headlight is off)
    head_diffuse: jax.Array  # float32 [3]
    head_specular: jax.Array  # float32 [3]
    fovy: jax.Array  # float32 [] degrees
    znear: jax.Array  # float32 [] depth clip, model units
    zfar: jax.Array  # float32 []
    cam_id: int = struct.field(pytree_node=False, default=0)
    height: int = struct.field(pytree_node=False, default=RENDER_SIZE)
    width: int = struct.field(pytree_node=False, default=RENDER_SIZE)
    type_slices: tuple = struct.field(pytree_node=False, default=())
    # None: ray cast in JAX. Else the key of a host copy of the model drawn by MuJoCo's OpenGL renderer
    # (``gl_backend``, CPU hosts); the geometry fields above stay filled either way.
    gl_key: str | None = struct.field(pytree_node=False, default=None)


def _camera_id(mj_model: mujoco.MjModel, camera: str | int) -> int:
    if isinstance(camera, (int, np.integer)):
        if not 0 <= int(camera) < mj_model.ncam:
            raise ValueError(f"camera index {camera} out of range: the model has {mj_model.ncam} cameras")
        return int(camera)
    cid = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    if cid < 0:
        names = [mujoco.mj_id2name(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(mj_model.ncam)]
        raise ValueError(f"camera {camera!r} not found in the model; available cameras: {names}")
    return cid

def make_render_params(
    mj_model: mujoco.MjModel, camera: str | int = "front", height: int = RENDER_SIZE, width: int = RENDER_SIZE,
    backend: str = "jax",
) -> RenderParams:
    """Extract geoms (type, size, colour, material), lights and the camera from a compiled model.

    Args:
      mj_model: ``mujoco.MjModel`` (static geometry; poses come per call).
      camera: camera name or index.
      height, width: output resolution (static).
      backend: ``"jax"`` (the ray caster), ``"mujoco"`` (MuJoCo's OpenGL renderer through a host callback,
        same pixels within the parity thresholds) or ``"auto"`` (``"mujoco"`` on CPU-only JAX when a headless
        GL context exists); see ``gl_backend``.
    Raises:
      ValueError: for unsupported content (mesh/hfield geoms, textures, partial transparency,
        image lights), an unknown camera or a bad resolution.
    """
    if int(height) <= 0 or int(width) <= 0:
        raise ValueError(f"expected a positive render resolution, got {height}x{width}")
    cam_id = _camera_id(mj_model, camera)
    m = mj_model
    keep = _visible_geoms(m)
    gid = np.array([k[1] for k in keep], np.int32)
    rgb = np.array([k[2][:3] for k in keep], np.float32).reshape(-1, 3)
    mats = [k[3] for k in keep]
    emission = np.array([m.mat_emission[i] if i >= 0 else 0.0 for i in mats], np.float32)
    specular = np.array([m.mat_specular[i] if i >= 0 else 0.5 for i in mats], np.float32)
    shininess = np.array([m.mat_shininess[i] if i >= 0 else 0.5 for i in mats], np.float32)
    d, lights = _fixed_lights(m)
    lt = np.array([int(m.light_type[i]) for i in lights], np.int32)
    hl = m.vis.headlight
    on = float(hl.active != 0)
    f32 = lambda x, shape: np.asarray(x, np.float32).reshape(shape)  # noqa: E731
    L = len(lights)
    return RenderParams(
        geom_id=jnp.asarray(gid),
        size=jnp.asarray(f32(m.geom_size[gid], (-1, 3))),
        rgb=jnp.asarray(rgb),
        emission=jnp.asarray(emission),
        specular=jnp.asarray(specular),
        shininess=jnp.asarray(shininess),
        light_pos=jnp.asarray(f32(d.light_xpos[lights], (L, 3))),
        light_dir=jnp.asarray(f32(d.light_xdir[lights], (L, 3))),
        light_ambient=jnp.asarray(f32(m.light_ambient[lights], (L, 3))),
        light_diffuse=jnp.asarray(f32(m.light_diffuse[lights], (L, 3))),
        light_specular=jnp.asarray(f32(m.light_specular[lights], (L, 3))),
        light_directional=jnp.asarray(lt == _LIGHT_DIRECTIONAL),
        light_attenuation=jnp.asarray(f32(m.light_attenuation[lights], (L, 3))),
        light_cos_cutoff=jnp.asarray(
            np.where(lt == _LIGHT_SPOT, np.cos(np.deg2rad(m.light_cutoff[lights])), -1.0).astype(np.float32)
        ),
        light_exponent=jnp.asarray(np.where(lt == _LIGHT_SPOT, m.light_exponent[lights], 0.0).astype(np.float32)),
        head_ambient=jnp.asarray(f32(hl.ambient, (3,)) * on),
        head_diffuse=jnp.asarray(f32(hl.diffuse, (3,)) * on),
        head_specular=jnp.asarray(f32(hl.specular, (3,)) * on),
        fovy=jnp.asarray(np.float32(m.cam_fovy[cam_id])),
        znear=jnp.asarray(np.float32(m.vis.map.znear * m.stat.extent)),
        zfar=jnp.asarray(np.float32(m.vis.map.zfar * m.stat.extent)),
        cam_id=cam_id,
        height=int(height),
        width=int(width),
        type_slices=_type_slices(keep),
        gl_key=gl_backend.register(m) if gl_backend.resolve(backend) == "mujoco" else None,
    )


def _visible_geoms(m: mujoco.MjModel) -> list[tuple[int, int, np.ndarray, int]]:
    """(type, geom id, rgba, material id) of every rendered geom, sorted by type then id; unsupported content
    (textures, partial transparency, mesh/hfield geoms) is a ValueError."""
    keep = []
    for g in range(m.ngeom):
        if m.geom_group[g] >= 3:  # hidden by MuJoCo's default geomgroup visibility (0, 1, 2 on)
            continue
        rgba = np.array(m.geom_rgba[g], np.float64)
        mat = int(m.geom_matid[g])
        if mat >= 0:
            if m.mat_texid[mat].max() >= 0:
                raise ValueError(f"geom {g} uses a textured material; the ray caster renders untextured geoms only")
            if np.allclose(rgba, [0.5, 0.5, 0.5, 1.0]):  # MuJoCo: default geom rgba defers to the material
                rgba = np.array(m.mat_rgba[mat], np.float64)
        if rgba[3] == 0.0:
            continue
        if rgba[3] < 1.0:
            raise ValueError(
                f"geom {g} has alpha {rgba[3]}; expected opaque (1) or invisible (0) geoms — "
                "the ray caster has no transparency"
            )
        t = int(m.geom_type[g])
        if t not in SUPPORTED_TYPES:
            raise ValueError(
                f"geom {g} has type {_TYPE_NAMES.get(t, t)}; expected one of "
                f"{[_TYPE_NAMES[s] for s in SUPPORTED_TYPES]} — build the scene from primitives"
            )
        keep.append((t, g, rgba, mat))
    keep.sort(key=lambda x: (x[0], x[1]))
    return keep


def _type_slices(keep) -> tuple:
    """(type, start, stop) of each geom type present in the type-sorted ``keep``."""
    slices, start = [], 0
    for t in SUPPORTED_TYPES:
        n = sum(1 for k in keep if k[0] == t)
        if n:
            slices.append((t, start, start + n))
            start += n
    return tuple(slices)


def _fixed_lights(m: mujoco.MjModel):
    """(data after a forward pass, indices of the drawn lights): active spot and directional lights fixed in the
    world; lights on moving bodies are a ValueError."""
    # Light poses: lights attached to the world body are static; take them from a forward pass.
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    # MuJoCo's classic OpenGL renderer draws nothing for point lights (measured in 3.17: identical to
    # the light switched off), so they are skipped here too.
    lights = [i for i in range(m.nlight) if m.light_active[i] and int(m.light_type[i]) != _LIGHT_POINT]
    for i in lights:
        if int(m.light_type[i]) not in (_LIGHT_SPOT, _LIGHT_DIRECTIONAL):
            raise ValueError(f"light {i} has type {int(m.light_type[i])}; expected spot or directional lights")
        if m.light_bodyid[i] != 0 or m.light_mode[i] != 0:
            raise ValueError(f"light {i} is attached to a moving body or tracks one; expected fixed world lights")
    return d, lights


def scene_render_params(scene: str, camera: str = "front", height: int = RENDER_SIZE, width: int = RENDER_SIZE,
                        backend: str | None = None):
    """``make_render_params`` for a registered scene (``"d1"`` / ``"d2"``); ``backend`` defaults to
    ``BRAINVLA_RENDERER`` or ``"auto"`` (MuJoCo's renderer on CPU-only hosts with GL, else the ray caster)."""
    from brainvla_jax.envs import registry

    return make_render_params(registry.get_scene(scene).mj_model(), camera, height, width,
                              backend=gl_backend.default_backend() if backend is None else backend)
