#!/usr/bin/env bash
# Compiles the `cuda` feature on a machine without a GPU, a CUDA driver or a system CUDA
# toolkit, so that it cannot rot: the CUDA compiler and headers come from NVIDIA's PyPI
# wheels (CUDA 13.0: its `nvidia-cuda-nvcc` wheel carries nvcc itself; the cu12 wheels
# carry only ptxas), candle's kernels are compiled for CUDA_COMPUTE_CAP (default 90,
# H100), and `cargo clippy` type-checks and lints every target of the crates with the
# feature. Nothing is linked: candle links the driver library (libcuda), which only a
# machine with a driver has. docs/installation.md says how to build for a GPU;
# docs/performance.md what this costs.
#
# Usage: tools/check-cuda.sh   (env: CUDA_COMPUTE_CAP, CUDA_VENV)
set -euo pipefail
cd "$(dirname "$0")/.."

venv="${CUDA_VENV:-$PWD/.venv-cuda}"
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
  "$venv/bin/pip" install --quiet --disable-pip-version-check \
    "nvidia-cuda-nvcc==13.0.*" "nvidia-cuda-runtime==13.0.*" "nvidia-cuda-cccl==13.0.*" \
    "nvidia-nvvm==13.0.*" "nvidia-cuda-crt==13.0.*"
fi
cuda="$("$venv/bin/python" -c 'import nvidia, os; print(os.path.join(list(nvidia.__path__)[0], "cu13"))')"
export PATH="$cuda/bin:$PATH" CUDA_HOME="$cuda" CUDA_ROOT="$cuda"
export CUDA_COMPUTE_CAP="${CUDA_COMPUTE_CAP:-90}"
nvcc --version | tail -n 2

cargo clippy -p avavla -p avavla-model -p avavla-train --all-targets \
  --features avavla/cuda,avavla-model/cuda,avavla-train/cuda -- -D warnings
