# Sourced by gpu_check.sh (step ab) and cuda_compile_check.sh: a copy of this
# tree with kernel patches applied, so that both scripts test the same tree.

# copy_tree DEST: what the wheel and its tests are built from (a patch may touch
# tests, docs and scripts as well as csrc/). Run from the repository root.
copy_tree() {
  mkdir -p "$1" && cp -r CMakeLists.txt pyproject.toml README.md csrc python tests scripts bench "$1/"
}

# missing_patch "a.patch[+b.patch...]": prints the first of the patches that is
# not a file (relative paths from the current directory) and fails; succeeds
# quietly when every one exists.
missing_patch() {
  local p
  local -a files
  IFS=+ read -ra files <<<"$1"
  for p in "${files[@]}"; do
    [ -f "$p" ] || { echo "$p"; return 1; }
  done
}

# apply_patches TREE "a.patch[+b.patch...]": applies the patches to TREE in that
# order; relative patch paths are taken from the current directory.
apply_patches() {
  local tree=$1 p abs
  local -a files
  IFS=+ read -ra files <<<"$2"
  for p in "${files[@]}"; do
    abs=$(realpath -e "$p") || return 1
    (cd "$tree" && { git apply "$abs" || patch -p1 --quiet --forward < "$abs"; }) || return 1
  done
}
