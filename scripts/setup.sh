#!/usr/bin/env bash
# Set up BrainVLA-JAX in ./.venv on a fresh machine (CPU). Usage: bash scripts/setup.sh [--test]
#   --test  also installs the test-only extras (pytest, pytest-xdist, scikit-learn, the export readers).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}

# Headless OpenGL for MuJoCo's reference renderer (tests compare our JAX renderer against it).
if [ "${1:-}" = "--test" ] && command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
  if ! ldconfig -p | grep -q libEGL_mesa; then
    { apt-get update -qq >/dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libegl1 libegl-mesa0 libgl1-mesa-dri libosmesa6 >/dev/null; } \
      || echo "warning: could not install the headless OpenGL packages; the renderer-parity tests will say so"
  fi
fi

[ -x .venv/bin/python ] || "$PY" -m venv .venv
. .venv/bin/activate
python -m pip install -q --upgrade pip >/dev/null
# torch first, pinned: the CPU wheel on disk. A bare `torch` requirement could pull a multi-GB CUDA build, and so
# could a package that needs a newer torch (timm -> torchvision 0.29 -> torch>=2.14): every later install keeps
# the pin through scripts/constraints.txt.
python -m pip install -q torch==2.13.0
PIN=(-c scripts/constraints.txt)
# The official FALCON package (the `falcon` extra): our FALCON decoders implement its interface, `brainvla
# falcon-eval` scores with its evaluator, and the reader-parity test compares against its reader.
if [ "${1:-}" = "--test" ]; then
  python -m pip install -q "${PIN[@]}" -e ".[test,falcon]"
  # The export read-back tests: pyarrow (LeRobot's parquet) and TFDS's RLDS parser (no TensorFlow; ~100 MB).
  python -m pip install -q "${PIN[@]}" pyarrow==26.0.1 tensorflow-datasets==4.9.10
else
  python -m pip install -q "${PIN[@]}" -e ".[falcon]"
fi
# timm pulls PyPI's torchvision, a CUDA build that cannot import beside the CPU torch wheel
# ("operator torchvision::nms does not exist"). vla_bridge ships a stand-in for the one class timm needs.
if ! python -c "import torchvision" >/dev/null 2>&1; then python -m pip uninstall -y -q torchvision || true; fi
# fail loudly if anything replaced the CPU torch (a CUDA build here is 5.5 GB and not what the numbers were taken on)
python -c "import sys, torch; sys.exit(0 if torch.__version__.split('+')[0] == '2.13.0' and not torch.version.cuda else 1)" \
  || { echo "error: torch is $(python -c 'import torch; print(torch.__version__)'), not the CPU 2.13.0 wheel; something upgraded it (see scripts/constraints.txt)" >&2; exit 1; }
python -c "import brainvla_jax, vla_bridge, timm, mujoco.mjx" 2>/dev/null && echo "brainvla: environment ready in .venv"
