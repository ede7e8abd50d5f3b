#!/usr/bin/env bash
# Dask's wheels for the GPU machine (Python 3.12, no package registry) into .device/dask (~5 MB):
# carry them with the call that stages warp part 1; `bash bench/gpu_run.sh sequence` unpacks them.
set -euo pipefail
cd "$(dirname "$0")/.."
rm -rf .device/dask
python3.11 -m pip download -q --only-binary=:all: --python-version 3.12 --implementation cp --abi cp312 \
    --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 --platform manylinux_2_28_x86_64 \
    --platform any -d .device/dask dask==2026.11.0 distributed==2026.11.0
du -sh .device/dask
