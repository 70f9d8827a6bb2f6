# FALCON submission image for a BrainVLA-JAX decoder bundle (docs/falcon.md). Not built in CI.
#   docker build -f falcon/Dockerfile --build-arg BUNDLE=runs/h1/lstm-decoder -t brainvla-falcon .
#   docker run -v /path/to/falcon/data:/dataset/evaluation_data brainvla-falcon   # local minival
FROM python:3.11-slim
ARG BUNDLE
WORKDIR /brainvla
RUN apt-get update && apt-get install -y --no-install-recommends libegl1 libgl1-mesa-dri git && rm -rf /var/lib/apt/lists/*
COPY pyproject.toml README.md ./
COPY brainvla_jax ./brainvla_jax
COPY vla_bridge ./vla_bridge
COPY scripts ./scripts
COPY falcon ./falcon
# CPU torch first (scripts/setup.sh's order), then the project and the pinned evaluator
RUN python -m pip install --no-cache-dir torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu \
 && python -m pip install --no-cache-dir . falcon-challenge==1.0.2 \
 && (python -c "import torchvision" || python -m pip uninstall -y torchvision)  # as scripts/setup.sh
COPY ${BUNDLE} /decoder
# FALCON's evaluator reads these (falcon_challenge/evaluator.py)
ENV EVAL_DATA_PATH=/dataset/evaluation_data \
    PREDICTION_PATH=/submission/submission.csv \
    PREDICTION_PATH_LOCAL=/tmp/submission.pkl \
    GT_PATH=/tmp/ground_truth.pkl \
    MUJOCO_GL=egl \
    XLA_PYTHON_CLIENT_PREALLOCATE=false
CMD ["python", "falcon/submit.py", "--bundle", "/decoder", "--evaluation", "remote", "--phase", "test"]
