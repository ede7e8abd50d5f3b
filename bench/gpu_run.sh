#!/usr/bin/env bash
# On the GPU machine (no Blender, Python 3.12, numpy 2): the visual-hull bench, then the solver
# tests with the GPU as their only device. Results land in $OUT.
set -uo pipefail
export PYTHONPATH="native${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1
export VOLRECON_KERNEL_CACHE=/tmp/volrecon-kernels VOLRECON_DINO="$PWD/.device/dino"
# The staged Warp has no CPU compiler: tests run their kernels and scenes on the GPU alone.
export VOLRECON_TEST_DEVICES=cuda:0 VOLRECON_TEST_HOST_DEVICE=cuda:0
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
python3 -c "import numpy, skimage, scipy; print('numpy', numpy.__version__, 'skimage', skimage.__version__)"
timeout "${BENCH_SECONDS:-300}" python3 -m volrecon bench --device "${BENCH_DEVICES:-cuda:0}" \
    --resolutions "${BENCH_RES:-128,256,512}" --repeats 20 --json "$OUT/bench_gpu.json" 2>&1 \
    | grep -v "^Module\|took" | tee "$OUT/bench_gpu.log"
timeout "${TEST_SECONDS:-240}" python3 -m pytest tests/solver -q -p no:cacheprovider 2>&1 > "$OUT/tests_gpu.log"
tail -15 "$OUT/tests_gpu.log"
