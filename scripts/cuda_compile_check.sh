#!/usr/bin/env bash
# Compile-only check of the CUDA sources on a machine with nvcc but no GPU.
#
#   bash scripts/cuda_compile_check.sh                  this tree
#   bash scripts/cuda_compile_check.sh a.patch b.patch+c.patch
#                                                       this tree, then one copy per
#                                                       argument with those patches applied
#
# Each csrc/cuda/*.cu is compiled for sm_90 with the build's flags (CMakeLists.txt)
# against the CPU torch wheel's headers, and registration.cpp with the CUDA macros
# on; ptxas' register, stack and spill figures of every kernel are printed, and
# spills flagged. Nothing is linked or run: a device call (scripts/gpu_check.sh)
# is still what tests a change, but a compile error or a new spill shows here first
# at no device time. About 1.5 minutes per tree on 2 cores.
#
# Environment: PYTHON (an interpreter with torch; default .venv/bin/python, then
# python3), NVCC (default $CUDACXX, then /usr/local/cuda/bin/nvcc), SWR_ARCH (default 90).
set -uo pipefail
# Stays in the caller's directory, so that patch paths are read from there.
ROOT=$(cd "$(dirname "$0")/.." && pwd)
source "$ROOT/scripts/patched_tree.sh"  # copy_tree, missing_patch, apply_patches
for item in "$@"; do
  p=$(missing_patch "$item") || { echo "cuda_compile_check: no such patch: $p" >&2; exit 2; }
done
PY="${PYTHON:-}"
if [ -z "$PY" ]; then
  if [ -x "$ROOT/.venv/bin/python" ]; then PY=$ROOT/.venv/bin/python; else PY=python3; fi
fi
NVCC="${NVCC:-${CUDACXX:-/usr/local/cuda/bin/nvcc}}"
ARCH="${SWR_ARCH:-90}"
# torch's directory, its C++ ABI flag and Python's include directory, one per line.
INFO=$("$PY" -W ignore -c "import os, sysconfig, torch
print(os.path.dirname(torch.__file__), int(torch.compiled_with_cxx11_abi()), sysconfig.get_paths()['include'], sep='\n')" 2>/dev/null) || {
  echo "cuda_compile_check: '$PY' cannot import torch (set PYTHON, or run 'bash scripts/run.sh test' once)" >&2; exit 2; }
{ read -r TORCH_DIR; read -r ABI; read -r PY_INCLUDE; } <<<"$INFO"
[ -x "$NVCC" ] || { echo "cuda_compile_check: nvcc not found at '$NVCC' (set NVCC)" >&2; exit 2; }
# The torch CPU wheel lacks the generated c10/cuda/impl/cuda_cmake_macros.h; this
# define makes c10 skip it (shared/notes: build-and-device.md).
DEFS=(-DSPARSE_WAM_RT_WITH_CUDA -DUSE_CUDA -DC10_CUDA_NO_CMAKE_CONFIGURE_FILE -D_GLIBCXX_USE_CXX11_ABI="$ABI")
WORK=$(mktemp -d /tmp/swr_cucheck.XXXXXX)
trap 'rm -rf "$WORK"' EXIT

# Compiles the tree in $1; prints one line per file and the ptxas table.
check_tree() {
  local tree=$1 label=$2 rc=0 f log inc
  inc=(-I"$tree/csrc" -isystem "$TORCH_DIR/include" -isystem "$TORCH_DIR/include/torch/csrc/api/include")
  for f in "$tree"/csrc/cuda/*.cu; do
    log="$WORK/$label.$(basename "$f").log"
    if "$NVCC" -std=c++20 -arch="sm_$ARCH" -O3 -lineinfo --expt-relaxed-constexpr -Xptxas -v \
         "${DEFS[@]}" "${inc[@]}" -c "$f" -o "$WORK/out.o" >"$log" 2>&1; then
      echo "[$label] ok   csrc/cuda/$(basename "$f")"
    else
      echo "[$label] FAIL csrc/cuda/$(basename "$f")"; grep -m 20 -E "error|Error" "$log"; rc=1
    fi
  done
  log="$WORK/$label.registration.log"
  if c++ -std=c++20 -O1 -fsyntax-only "${DEFS[@]}" "${inc[@]}" -isystem "$(dirname "$NVCC")/../include" -isystem "$PY_INCLUDE" \
       "$tree/csrc/registration.cpp" >"$log" 2>&1; then
    echo "[$label] ok   csrc/registration.cpp (with the CUDA macros)"
  else
    echo "[$label] FAIL csrc/registration.cpp"; grep -m 20 -E "error" "$log"; rc=1
  fi
  cat "$WORK/$label".*.cu.log | "$PY" -c '
import re, subprocess, sys
text = sys.stdin.read()
rows = []
for m in re.finditer(r"Compiling entry function \x27(\w+)\x27.*?\n(.*?)Used (\d+) registers", text, re.S):
    name, between, regs = m.group(1), m.group(2), int(m.group(3))
    s = re.search(r"(\d+) bytes stack frame, (\d+) bytes spill stores, (\d+) bytes spill loads", between)
    stack, st, ld = map(int, s.groups()) if s else (0, 0, 0)
    rows.append((name, regs, stack, st, ld))
names = [r[0] for r in rows]
try:
    names = subprocess.run(["c++filt"], input="\n".join(names), capture_output=True, text=True).stdout.split("\n")
except OSError:
    pass
print(f"  {len(rows)} kernels; registers, stack / spill stores / spill loads (bytes):")
for (raw, regs, stack, st, ld), name in zip(rows, names):
    name = re.sub(r"sparse_wam_rt::(\(anonymous namespace\)::)?|cuda::|^void ", "", name or raw)
    name = name.split("(", 1)[0]  # the template arguments tell the instances apart
    flag = "  <- spills" if st or ld else ""
    print(f"  {regs:4d} regs  {stack:4d}/{st:4d}/{ld:4d}  {name[:110]}{flag}")
'
  return $rc
}

status=0
check_tree "$ROOT" this-tree || status=1
n=0
for item in "$@"; do
  n=$((n + 1)) label=$(basename "${item##*+}" .patch)
  copy="$WORK/tree$n"
  (cd "$ROOT" && copy_tree "$copy")
  if ! apply_patches "$copy" "$item" >"$WORK/patch.log" 2>&1; then
    echo "[$label] the patches do not apply: $item"; cat "$WORK/patch.log"; status=1; continue
  fi
  check_tree "$copy" "$label" || status=1
done
exit $status
