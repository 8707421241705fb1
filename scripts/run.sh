#!/usr/bin/env bash
# One entry point that sets up everything on a fresh machine, then runs a job.
#
#   bash scripts/run.sh demo [args...]   the main job: dense vs Sparse-WAM demo
#   bash scripts/run.sh test [pytest args...]   the test suite
#   bash scripts/run.sh bench [args...]  kernel micro-benchmarks (bench/kernels.py)
#
# Set-up (idempotent): a virtual environment in .venv (or $SWR_VENV); torch is
# reused from the base interpreter ($PYTHON, default python3) when it has one
# (the venv then sees its site-packages, even where $PYTHON is itself a venv's),
# else the CPU build torch==2.13.0 is installed; then build
# tools, test tools, and the extension itself (pip --no-build-isolation).
# Without a job name it runs the tests.
set -euo pipefail
cd "$(dirname "$0")/.."
job="${1:-test}"
shift || true
case "$job" in  # before the set-up, which takes minutes on a fresh machine
  test|demo|bench) ;;
  *) echo "unknown job '$job' (expected test, demo or bench)" >&2; exit 2 ;;
esac

PY="${PYTHON:-python3}"
VENV="${SWR_VENV:-.venv}"
if [ ! -x "$VENV/bin/python" ]; then
  if "$PY" -c "import torch" >/dev/null 2>&1; then
    echo "[setup] creating $VENV on top of the base interpreter's torch" >&2
    "$PY" -m venv --system-site-packages "$VENV"
  else
    echo "[setup] creating $VENV" >&2
    "$PY" -m venv "$VENV"
  fi
fi
VPY="$VENV/bin/python"
if ! "$VPY" -c "import torch" >/dev/null 2>&1 && "$PY" -c "import torch" >/dev/null 2>&1; then
  # $PY is itself a virtual environment's: --system-site-packages shows its base
  # interpreter's packages, not its own, so point the new venv at its torch.
  torch_site=$("$PY" -c "import os, torch; print(os.path.dirname(os.path.dirname(torch.__file__)))")
  venv_site=$("$VPY" -c "import sysconfig; print(sysconfig.get_paths()['purelib'])")
  echo "[setup] reusing torch from $torch_site" >&2
  echo "$torch_site" > "$venv_site/_swr_base_torch.pth"
fi
if ! "$VPY" -c "import torch" >/dev/null 2>&1; then
  # Pinned on purpose: a bare `torch` would resolve to a multi-GB CUDA build.
  echo "[setup] installing torch==2.13.0 (CPU build)" >&2
  "$VPY" -m pip install -q torch==2.13.0
fi
need=()
for mod in scikit_build_core:scikit-build-core ninja:ninja pytest:pytest hypothesis:hypothesis numpy:numpy; do
  "$VPY" -c "import ${mod%%:*}" >/dev/null 2>&1 || need+=("${mod##*:}")
done
# The build needs CMake >= 3.24 (CMakeLists.txt); --no-build-isolation fetches none.
cmake_version=$(cmake --version 2>/dev/null | head -1 | awk '{print $3}')
if ! { [ -n "$cmake_version" ] && printf '3.24\n%s\n' "$cmake_version" | sort -V -C; } \
   && ! "$VPY" -c "import cmake" >/dev/null 2>&1; then
  need+=("cmake>=3.24")
fi
if [ ${#need[@]} -gt 0 ]; then
  echo "[setup] installing ${need[*]}" >&2
  "$VPY" -m pip install -q "${need[@]}"
fi
echo "[setup] building sparse_wam_rt against torch $("$VPY" -c 'import torch; print(torch.__version__)')" >&2
"$VPY" -m pip install -q --no-build-isolation --no-deps -e .

case "$job" in
  test)  exec "$VPY" -m pytest -q -p no:cacheprovider "$@" ;;
  demo)  exec "$VPY" -m sparse_wam_rt demo "$@" ;;
  bench) exec "$VPY" bench/kernels.py "$@" ;;
  *) echo "unknown job '$job' (expected test, demo or bench)" >&2; exit 2 ;;
esac
