#!/usr/bin/env bash
# The shortest full GPU session in one call (about 9 minutes): build, the whole
# test suite (CUDA cases included), the kernel benchmark, and the end-to-end
# benchmark with eager and CUDA-graph backends. Logs and JSON go to $OUT.
# scripts/gpu_check.sh (wheel into a clean target, sanitizers) and
# scripts/gpu_e2e.sh (torch.compile variants too) are the longer versions.
set -uo pipefail
cd "$(dirname "$0")/.."
export PYTHONUNBUFFERED=1 PATH="/usr/local/cuda/bin:$PATH"
export SPARSE_WAM_RT_CUDA=ON SPARSE_WAM_RT_CUDA_ARCHITECTURES=90 CMAKE_BUILD_PARALLEL_LEVEL="$(nproc)"
OUT="${OUT:-$PWD/out}"; mkdir -p "$OUT"
PY="${PYTHON:-python}"
{
  date -u +%FT%TZ; nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
  t0=$SECONDS
  "$PY" -m pip install -q --no-build-isolation --no-deps --no-index -e . || { echo "BUILD FAILED"; exit 1; }
  echo "build: $((SECONDS - t0)) s"
  # The engine's CUDA cases first, on their own, so that their report survives a later time-out.
  timeout 60 "$PY" -m pytest tests/test_backends.py tests/test_engine.py -q -p no:cacheprovider -rfE -k cuda
  echo "engine cuda tests rc=$?"
  timeout 110 "$PY" -m pytest tests -q -p no:cacheprovider -rfE --durations=5 --deselect tests/test_backends.py
  echo "tests rc=$?"
  timeout 80 "$PY" bench/kernels.py --device cuda --json "$OUT/bench_kernels.json"; echo "kernels rc=$?"
  export SWR_E2E_PRESETS="${SWR_E2E_PRESETS:-fastwam-joint:eager,graphs:60 cosmos3-edge:eager,graphs:80 cosmos3-nano:eager,graphs:90}"
  for item in $SWR_E2E_PRESETS; do
    name=${item%%:*}; rest=${item#*:}; backends=${rest%%:*}; limit=${rest##*:}
    timeout "$limit" "$PY" bench/e2e.py --presets "$name" --backends "$backends" --json "$OUT/e2e_$name.json"
    echo "e2e $name rc=$?"
  done
  echo "total: $SECONDS s"
} 2>&1 | tee "$OUT/gpu_session.log"
