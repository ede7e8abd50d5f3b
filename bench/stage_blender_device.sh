#!/usr/bin/env bash
# The Blender tier on the GPU machine (issue 17's cancel test on a GPU). That machine has Python
# 3.12 and no package registry, and pip's bpy is built for Python 3.11 alone. This stages, as one
# xz archive cut into parts of 56 MiB (.device/blender/1..N, ignored by git):
#   - Python 3.11: this machine's python3.11, without its own tests and site-packages;
#   - the cp311 wheels the Blender tier needs, unpacked: bpy, scikit-image and what it needs,
#     PyMaxflow, pytest (the versions requirements.txt pins);
#   - the system libraries bpy and Python link against (a GPU server need not have them).
# Warp comes from ../shared/tools/warp-device-stage: its Python part serves every Python version.
#
# On the GPU machine, one call per part, back to back (each within 30 s of the one before):
#   carry [".device/blender/K"], command: bash .device/blender/K/keep.sh
# and once warp is staged as well:
#   source /tmp/blender-stage/install.sh && bash bench/gpu_run.sh blender
set -euo pipefail
cd "$(dirname "$0")/.."
PART_BYTES=$((56 * 1024 * 1024))  # a part and the working tree within a call's 64 MiB
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
mkdir -p "$work/root/site" "$work/root/syslibs" "$work/wheels"

pin() { grep -E "^$1==" requirements.txt; }
python3.11 -m pip download -q --only-binary=:all: --python-version 3.11 --implementation cp --abi cp311 \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
    --platform any -d "$work/wheels" "$(pin bpy)" "$(pin scikit-image)" "$(pin PyMaxflow)" "$(pin pytest)"
for wheel in "$work"/wheels/*.whl; do
  python3.11 -m zipfile -e "$wheel" "$work/root/site"
done

base=$(python3.11 -c 'import sys; print(sys.base_prefix)')
cp -a "$base" "$work/root/python"
stdlib="$work/root/python/lib/python3.11"
rm -rf "$stdlib/test" "$stdlib/site-packages" "$stdlib/idlelib" "$stdlib/tkinter" "$stdlib/turtledemo" \
    "$stdlib/ensurepip" "$stdlib"/config-3.11-*/libpython3.11.a "$work/root/python/lib/libpython3.11.a"
find "$work/root" -name __pycache__ -prune -exec rm -rf {} +
mkdir -p "$stdlib/site-packages"

# bpy's own lib/ holds the rest; what it and Python's extension modules take from the system
# (ldd) goes in syslibs/, but for glibc's own libraries (they must match the C library loaded)
# and the C++ runtime. A list written by hand missed libSM, libICE, libuuid and libGL's, and bpy
# failed to import on the GPU machine.
base_libs='^(libc|libm|libdl|libpthread|librt|libutil|libresolv|libanl|libnss_[a-z]+|libgcc_s|libstdc\+\+|ld-linux-x86-64)\.so'
for binary in "$work"/root/site/bpy/__init__.so $(find "$work/root/site/bpy/lib" -name '*.so*' -type f) \
              "$work"/root/python/bin/python3.11 "$stdlib"/lib-dynload/*.so; do
  ldd "$binary" 2>/dev/null | awk '$3 ~ /^\/(usr\/)?lib/ {print $1, $3}'
done | sort -u | while read -r lib path; do
  [[ "$lib" =~ $base_libs ]] || cp -L "$path" "$work/root/syslibs/$lib"
done
for lib in libX11.so.6 libSM.so.6 libGL.so.1; do  # those the import needs first: a sign that ldd ran
  [ -e "$work/root/syslibs/$lib" ] || { echo "$lib is not on this machine: install it first" >&2; exit 1; }
done
ls "$work/root/syslibs"

tar -C "$work/root" -cf - . | xz -6 -T0 > "$work/blender.tar.xz"
rm -rf .device/blender
mkdir -p .device/blender
grep -qx '/.device/' .git/info/exclude 2>/dev/null || echo '/.device/' >> .git/info/exclude
split -b "$PART_BYTES" -d -a 2 "$work/blender.tar.xz" "$work/part_"
parts=("$work"/part_*)
for k in "${!parts[@]}"; do
  dir=".device/blender/$((k + 1))"
  mkdir -p "$dir"
  mv "${parts[$k]}" "$dir/"
  cat > "$dir/keep.sh" <<'SH'
# On the GPU machine: keep this call's part where the next calls find it (a carried folder does
# not outlive its call).
mkdir -p /tmp/blender-stage && cp "$(dirname "${BASH_SOURCE[0]}")"/part_* /tmp/blender-stage/ && ls /tmp/blender-stage
SH
done
last=".device/blender/${#parts[@]}"
cat > "$last/install.sh" <<SH
# Sourced on the GPU machine once every part is in /tmp/blender-stage ($((${#parts[@]})) parts):
# Python 3.11 with bpy in /tmp/py311; PY311 runs it, PY311_PATH goes before the project's PYTHONPATH.
if [ "\$(ls /tmp/blender-stage/part_* 2>/dev/null | wc -l)" != "${#parts[@]}" ]; then
  echo "/tmp/blender-stage holds \$(ls /tmp/blender-stage/part_* 2>/dev/null | wc -l) of ${#parts[@]} parts" >&2
  return 1
fi
if [ ! -x /tmp/py311/python/bin/python3.11 ]; then
  mkdir -p /tmp/py311 && cat /tmp/blender-stage/part_* | xz -d -T0 | tar -C /tmp/py311 -xf - || return 1
fi
export PY311=/tmp/py311/python/bin/python3.11
export PY311_PATH=/tmp/py311/site:/tmp/warp-site
export LD_LIBRARY_PATH=/tmp/py311/python/lib:/tmp/py311/syslibs\${LD_LIBRARY_PATH:+:\$LD_LIBRARY_PATH}
SH
# The last part's call keeps install.sh beside the parts.
cat >> "$last/keep.sh" <<'SH'
cp "$(dirname "${BASH_SOURCE[0]}")"/install.sh /tmp/blender-stage/
SH
du -sh .device/blender/*
echo "staged ${#parts[@]} parts: one device call per part (bash .device/blender/K/keep.sh), then source /tmp/blender-stage/install.sh"
