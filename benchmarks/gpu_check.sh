#!/usr/bin/env bash
# The renderer's GPU check (issue 7): install gsplat, compare the CUDA backend with the CPU
# backend and the reference pixel by pixel, and run the benchmark with CUDA cases added.
#
#   bash benchmarks/gpu_check.sh            # from the repository root, on a CUDA machine
#
# Needs: an NVIDIA GPU, python >= 3.10, and either network access to PyPI or a folder of
# wheels in $WHEELS (torch with CUDA, gsplat, and tactoflow's dependencies):
#   WHEELS=/path/to/wheels bash benchmarks/gpu_check.sh
# gsplat without a prebuilt wheel for the installed torch/CUDA compiles its kernels on
# first use (several minutes, needs nvcc); prebuilt ones: https://docs.gsplat.studio/whl
# Output: gpu_check.log in $OUT (or the working directory).
set -euo pipefail
cd "$(dirname "$0")/.."
out="${OUT:-.}"
log="$out/gpu_check.log"
venv="${GPU_VENV:-/tmp/tactoflow-gpu-venv}"
pip_opts=()
if [[ -n "${WHEELS:-}" ]]; then pip_opts=(--no-index --find-links "$WHEELS"); fi

{
  echo "== machine"; nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv || true
  uptime; nproc
  if [[ ! -x "$venv/bin/python" ]]; then python3 -m venv "$venv"; fi
  # shellcheck disable=SC1091
  . "$venv/bin/activate"
  echo "== install"
  python -m pip install -q "${pip_opts[@]}" torch  # the default PyPI torch wheel is a CUDA build
  python -m pip install -q "${pip_opts[@]}" "gsplat>=1.4" -e . -e ./plugins/renderer_splat pytest pytest-timeout scikit-image
  python - <<'PY'
import torch, gsplat
print("torch", torch.__version__, "cuda", torch.version.cuda, "device", torch.cuda.get_device_name(0))
print("gsplat", gsplat.__version__)
PY
  echo "== compile gsplat kernels once (may take minutes without a prebuilt wheel)"
  python - <<'PY'
from tactoflow_renderer_splat import Camera, render
from tactoflow_renderer_splat.synthetic import random_gaussians
r = render(random_gaussians(100), Camera.orbit(width=32, height=32, distance=100), "cuda")
print("cuda render ok, coverage", float(r.alpha.mean()))
PY
  echo "== CUDA vs CPU vs reference, pixel by pixel"
  python -m pytest -q -rs tests/test_render_cuda.py tests/test_render_backends.py -p no:cacheprovider
  echo "== benchmark (CPU cases, then the same scenes on CUDA)"
  PYTHONPATH=plugins/renderer_splat python benchmarks/bench_render.py --repeats 7 --cuda
} 2>&1 | tee "$log"
