#!/usr/bin/env bash
# One GPU call: every benchmark of issue #16, each under its own time limit (the call has 600 s).
# Needs .whl/ (mujoco, mujoco-mjx and friends, bench_h1.h5, bench_m2.h5) and .gl/ (EGL loaders) carried; see docs/benchmarks.md.
# Results: $OUT/gpu_results.tgz (every log and JSON; the device returns at most 8 files).
set -o pipefail
for f in .gl/*.deb; do dpkg -x "$f" /; done; ldconfig
egl=/usr/local/nvidia/share/glvnd/egl_vendor.d/10_nvidia.json
[ -f "$egl" ] && export __EGL_VENDOR_LIBRARY_FILENAMES=$egl
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site .whl/*.whl || exit 1
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1 MUJOCO_GL=egl XLA_PYTHON_CLIENT_PREALLOCATE=false
R=${OUT:-/tmp/out}/r; mkdir -p "$R"
{ date -u; nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader; nproc; python3 --version; } | tee "$R/machine.txt"
python3 -c "import jax, mujoco, flax, torch, transformers, timm, peft; print('jax', jax.__version__, jax.devices(), 'mujoco', mujoco.__version__, 'flax', flax.__version__, 'torch', torch.__version__, 'transformers', transformers.__version__, 'timm', timm.__version__, 'peft', peft.__version__)" 2>&1 | tee -a "$R/machine.txt"
# ONLY="env enc" T_ENC=150 bash benchmarks/gpu_all.sh runs a subset with its own limits (a re-run of what timed
# out); default: all, under the limits below
f() { n=$1; t=$2; shift 2; [ -n "$ONLY" ] && [[ " $ONLY " != *" $n "* ]] && return 0; echo "== $n ($(date -u +%T))"; timeout "$t" "$@" 2>&1 | grep -v "Failed to import" > "$R/$n.log"; echo "rc=$?"; tail -n "${TAIL:-14}" "$R/$n.log"; }
f vla ${T_VLA:-140} python3 benchmarks/vla_bench.py --out "$R/vla.json"
f env ${T_ENV:-90} python3 benchmarks/env_bench.py --scenes d1,d2 --batches ${ENV_BATCHES:-64,512,4096} --reps 3 --renderer-frames ${ENV_FRAMES:-300} --out "$R/env.json"
f rollout ${T_ROLLOUT:-90} python3 benchmarks/rollout_bench.py --store .whl/bench_h1.h5 --batches ${ROLL_BATCHES:-256,1024,4096} --queries 16 --cpu-worlds 128 --out "$R/rollout.json"
f enc ${T_ENC:-70} python3 benchmarks/encoder_bench.py --out "$R/enc.json"
f rollvla ${T_ROLLVLA:-110} python3 benchmarks/rollout_bench.py --store .whl/bench_h1.h5 --batches 256 --queries 16 --encoder paper --torch-policy paper --torch-batches 16,64 --cpu-worlds 16 --out "$R/rollout_vla.json"
f vlacg ${T_VLACG:-140} python3 benchmarks/vla_bench.py --cuda-graphs --batches ${VLACG_BATCHES:-1,32} --no-train --out "$R/vla_cg.json"
f vlacomp ${T_VLACOMP:-200} python3 benchmarks/vla_bench.py --compile --batches ${VLACOMP_BATCHES:-32} --no-train --out "$R/vla_compile.json"
# the vmapped sweep's XLA:GPU compilation with the autotuner off / with cuBLAS instead of Triton GEMMs (issue 14:
# the K = 4 stacked program compiled for 96 s on the H100 against 9 s at K = 1); sequential arm timed on one cell
sweepx() { f "$1" "$2" env XLA_FLAGS="$3" python3 benchmarks/sweep_bench.py --ks ${SWEEPX_KS:-4,16} --steps ${SWEEP_STEPS:-30} --seq-cells 1 --store .whl/bench_m2.h5 --json "$R/$1.json"; }
sweepx sweep_noat ${T_SWEEP_NOAT:-150} --xla_gpu_autotune_level=0
sweepx sweep_cublas ${T_SWEEP_CUBLAS:-150} --xla_gpu_enable_triton_gemm=false
f sweepprobe ${T_SWEEPPROBE:-190} env XLA_FLAGS=--xla_gpu_print_compilation_stats TF_CPP_MIN_LOG_LEVEL=0 TF_CPP_VMODULE=gpu_compiler=2,nvptx_compiler=2 python3 benchmarks/sweep_compile_probe.py --ks ${PROBE_KS:-1,4} --store .whl/bench_m2.h5 --json "$R/sweep_probe.json"
f vlacgc ${T_VLACGC:-250} python3 benchmarks/vla_bench.py --compile --cuda-graphs --batches ${VLACGC_BATCHES:-1,32} --no-train --out "$R/vla_compile_cg.json"
f sweep ${T_SWEEP:-60} python3 benchmarks/sweep_bench.py --ks ${SWEEP_KS:-1,4,8} --steps ${SWEEP_STEPS:-30} ${SWEEP_ARGS} --store .whl/bench_m2.h5 --json "$R/sweep.json"
tar -C "$R/.." -czf "${OUT:-/tmp/out}/gpu_results.tgz" r && rm -rf "$R"
