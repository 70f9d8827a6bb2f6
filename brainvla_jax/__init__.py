"""BrainVLA-JAX: decode motor intent from neural spikes through a brain-conditioned VLA policy (JAX core)."""

import os as _os
import sys as _sys

# Headless Linux: MuJoCo's OpenGL renderer (the reference renderer, and the CPU hosts' observation backend,
# envs/gl_backend.py) needs an EGL context; mujoco reads MUJOCO_GL once, at its import. A user's own value wins.
if _sys.platform.startswith("linux") and not _os.environ.get("DISPLAY"):
    _os.environ.setdefault("MUJOCO_GL", "egl")
