#!/usr/bin/env bash
# On the GPU machine (Python 3.12, numpy 2; Blender only as bench/stage_blender_device.sh stages it). Results land in $OUT.
#   bash bench/gpu_run.sh bench   visual-hull bench, then the convex bench at 256^3
#   bash bench/gpu_run.sh tests   solver tests with the GPU as their only device, then Fig. 10
#   bash bench/gpu_run.sh issue17   the band hull's tests, profile and torchhull beside it (one call;
#     start torchhull's compile first, in the background, in the call that stages warp part 1)
#   bash bench/gpu_run.sh photo_search / gcmemory   one call each
#   bash bench/gpu_run.sh changed   after kernels changed: their tests, the whole runs, torchhull at 256-512
#   bash bench/gpu_run.sh coarse    convex's coarse level beside none at 256^3, after the changed kernels' tests
#   bash bench/gpu_run.sh kernels   GPU time per kernel inside the whole runs and the band hull
#   bash bench/gpu_run.sh sequence  issue 18's frames per second on one GPU worker (.device/dask carried)
#   bash bench/gpu_run.sh texture   issue 19's texture tests on CUDA and the 4k bake (.device/tex, .device/lego)
#   BASE_TREE=/tmp/ab/base bash bench/gpu_run.sh band_ab   the band hull beside an older tree's, and
#     each beside torchhull (BAND_ROUNDS=1 PEER_BASE=0: one round in turn, this tree alone beside it)
#   bash bench/gpu_run.sh blender   issue 17's Blender cancel tests on the GPU (Python 3.11 and bpy from
#     bench/stage_blender_device.sh, /tmp/blender-stage/install.sh sourced)
set -uo pipefail
export PYTHONPATH="native${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1
export VOLRECON_KERNEL_CACHE=/tmp/volrecon-kernels VOLRECON_DINO="$PWD/.device/dino"
# The staged Warp has no CPU compiler: tests run their kernels and scenes on the GPU alone.
export VOLRECON_TEST_DEVICES=cuda:0 VOLRECON_TEST_HOST_DEVICE=cuda:0
quiet() { grep -v "^Module\|took"; }
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
python3 -c "import numpy, skimage, scipy; print('numpy', numpy.__version__, 'skimage', skimage.__version__)"
if [ "${1:-bench}" = tiny ]; then
  # Least device time: the hull targets and the new kernels' tests on CUDA.
  timeout 100 python3 -m bench --device cuda:0 --resolutions 256,512 --repeats 20 \
      --json "$OUT/bench_gpu.json" 2>&1 | quiet | tee "$OUT/bench_gpu.log"
  timeout 120 python3 -m pytest tests/solver/test_photo.py tests/solver/test_convex_kernels.py -q \
      -p no:cacheprovider > "$OUT/tests_gpu.log" 2>&1
  tail -8 "$OUT/tests_gpu.log"
elif [ "${1:-bench}" = short ]; then
  # One call when device time is short: hull targets, the kernels' tests on CUDA, convex at 256^3.
  timeout 120 python3 -m bench --device cuda:0 --resolutions 256,512 --repeats 20 \
      --json "$OUT/bench_gpu.json" 2>&1 | quiet | tee "$OUT/bench_gpu.log"
  timeout 150 python3 -m pytest tests/solver/test_hull_kernels.py tests/solver/test_photo.py \
      tests/solver/test_convex_kernels.py tests/solver/test_raster.py -q -p no:cacheprovider > "$OUT/tests_gpu.log" 2>&1
  tail -5 "$OUT/tests_gpu.log"
  timeout "${CONVEX_SECONDS:-200}" python3 -m bench --method convex --device cuda:0 --resolutions 256 \
      --json "$OUT/bench_convex_gpu.json" 2>&1 | quiet | tee "$OUT/bench_convex_gpu.log"
elif [ "${1:-bench}" = peer ]; then
  # torchhull beside the band hull (issue 17): its CUDA code compiles on first import.
  export PYTHONPATH="/tmp/torchhull-site:$PYTHONPATH"
  timeout "${COMPILE_SECONDS:-420}" python3 -c "import torchhull; print('torchhull ready')" 2>&1 | tail -3
  timeout "${PEER_SECONDS:-400}" python3 -m bench --peer torchhull --device cuda:0 --scene "${PEER_SCENES:-cup}" \
      --levels "${PEER_LEVELS:-8,9,10,11}" --repeats "${PEER_REPEATS:-15}" --json "$OUT/peer_torchhull.json" 2>&1 | quiet
elif [ "${1:-bench}" = whole ]; then
  # Issue 17: what the user waits for on the GPU, each method's whole reconstruct (report "total").
  for spec in ${WHOLE_SPECS:-"visual_hull:cup:256,512,1024:36:1024x768" "graph_cut:relief:256:12:640x480" \
               "space_carving:cup:368:16:640x480" "convex:cup:256:36:1024x768"}; do
    IFS=: read -r method scene res views size <<< "$spec"
    timeout "${WHOLE_SECONDS:-200}" python3 -m bench --method whole --device cuda:0 --methods "$method" --scene "$scene" \
        --resolutions "$res" --views "$views" --size "$size" --repeats 3 --json "$OUT/whole_${method}.json" 2>&1 | quiet
  done
elif [ "${1:-bench}" = issue17 ]; then
  # Issue 17's band hull in one call (under 10 minutes), after torchhull's compile has started: its
  # tests on CUDA, its profile (the object search's two endings in turn), torchhull beside it.
  timeout 90 python3 -m pytest tests/solver/test_band.py tests/solver/test_hull_kernels.py tests/solver/test_raster.py \
      -q -p no:cacheprovider > "$OUT/tests_gpu.log" 2>&1
  tail -1 "$OUT/tests_gpu.log"
  PYTHONPATH=".:$PYTHONPATH" timeout 120 python3 bench/profile_band.py cuda:0 256,512,1024,2048 2>&1 | grep -E "^[0-9]+ |object search" \
      | tee "$OUT/profile_band.txt"
  PEER_SCENES="${PEER_SCENES:-cup,sphere}" PEER_SECONDS="${PEER_SECONDS:-300}" bash "$0" peer
elif [ "${1:-bench}" = changed ]; then
  # One call after kernels changed: their tests on CUDA, the whole runs they weigh in, torchhull at
  # 256^3 and 512^3 (its compile started in the call that staged warp part 1).
  timeout "${TEST_SECONDS:-200}" python3 -m pytest tests/solver/test_photo.py tests/solver/test_launch.py \
      tests/solver/test_convex_kernels.py tests/solver/test_convex.py tests/solver/test_band.py \
      tests/solver/test_carving.py -q -p no:cacheprovider \
      > "$OUT/tests_gpu.log" 2>&1
  grep -E "FAILED|ERROR|passed|failed" "$OUT/tests_gpu.log" | tail -12
  WHOLE_SECONDS=140 WHOLE_SPECS="${WHOLE_SPECS:-space_carving:cup:368:16:640x480 convex:cup:256:36:1024x768}" bash "$0" whole
  PEER_LEVELS="${PEER_LEVELS:-8,9}" PEER_SCENES="${PEER_SCENES:-cup,sphere}" PEER_SECONDS="${PEER_SECONDS:-150}" \
      COMPILE_SECONDS="${COMPILE_SECONDS:-60}" bash "$0" peer
elif [ "${1:-bench}" = coarse ]; then
  # Convex's coarse level beside none at 256^3, in turn, after the photo, carving and convex tests on CUDA.
  timeout "${TEST_SECONDS:-240}" python3 -m pytest tests/solver/test_photo.py tests/solver/test_carving.py \
      tests/solver/test_convex.py -k "not box_start" -q -p no:cacheprovider > "$OUT/tests_gpu.log" 2>&1
  grep -E "FAILED|ERROR|passed|failed" "$OUT/tests_gpu.log" | tail -12
  for c in 0 1 0 1; do
    PYTHONPATH=".:$PYTHONPATH" timeout 120 python3 bench/whole_ab.py "c$c" convex:cup:256:36:1024x768 2 cuda:0 \
        coarse_levels=$c ${TRUTH:-} 2>&1 | grep tree | tee -a "$OUT/convex_coarse.jsonl"
  done
elif [ "${1:-bench}" = kernels ]; then
  # GPU time per kernel inside whole runs (what the card does, beside what the host does), and the band hull's.
  PYTHONPATH=".:$PYTHONPATH" timeout 120 python3 bench/band_kernel_times.py "${BAND_SCENES:-sphere,cup}" "${BAND_SIZES:-256,512}" \
      2>&1 | quiet | tee "$OUT/band_kernel_times.txt"
  PYTHONPATH=".:$PYTHONPATH" timeout 300 python3 bench/kernel_times.py ${KERNEL_SPECS:-convex:cup:256:36:1024x768 \
      space_carving:cup:368:16:640x480} 2>&1 | quiet | tee "$OUT/kernel_times.txt"
elif [ "${1:-bench}" = sequence ]; then
  # Issue 18: frames per second of the hull at 256^3, 16 views, one GPU worker. Dask travels as wheels
  # (bench/stage_dask_device.sh fills .device/dask; carry it with the call that stages warp part 1).
  python3 -c "import glob, os, zipfile; os.makedirs('/tmp/dask-site', exist_ok=True); [zipfile.ZipFile(w).extractall('/tmp/dask-site') for w in glob.glob('.device/dask/*.whl')]"
  PYTHONPATH="/tmp/dask-site:.:$PYTHONPATH" timeout "${SEQUENCE_SECONDS:-400}" python3 bench/sequence_gpu.py \
      "$OUT/sequence_gpu.json" 2>&1 | quiet | grep -v "distributed\." | tail -20
elif [ "${1:-bench}" = texture ]; then
  # Issue 19: the texture's tests on CUDA and the 4k bake's seconds on the GPU (lego, cup, torus).
  # xatlas and fast-simplification travel as wheels in .device/tex, the lego in .device/lego.
  python3 -c "import glob, os, zipfile; os.makedirs('/tmp/tex-site', exist_ok=True); [zipfile.ZipFile(w).extractall('/tmp/tex-site') for w in glob.glob('.device/tex/*.whl')]"
  export PYTHONPATH="/tmp/tex-site:$PYTHONPATH" VOLRECON_LEGO="$PWD/.device/lego"
  timeout "${TEST_SECONDS:-200}" python3 -m pytest tests/solver/test_texture.py tests/solver/test_raster.py \
      tests/solver/test_decimate.py -q -p no:cacheprovider > "$OUT/tests_texture_gpu.log" 2>&1
  grep -E "FAILED|ERROR|passed|failed" "$OUT/tests_texture_gpu.log" | tail -12
  PYTHONPATH=".:$PYTHONPATH" timeout "${TEXTURE_SECONDS:-300}" python3 bench/texture_psnr.py "$OUT/texture_psnr_4k_gpu.json" \
      --texture 4096 --device cuda:0 2>&1 | quiet
elif [ "${1:-bench}" = gcmemory ]; then
  # The README's memory table's missing row: graph cut at 256^3 and 512^3 (512^3 ran past 120 s before).
  MEMORY_CASE_SECONDS=400 timeout 560 python3 -m bench --method memory --sizes --methods graph_cut --device cuda:0 \
      --json "$OUT/memory_graph_cut_gpu.json" 2>&1 | quiet | tee "$OUT/memory_graph_cut_gpu.log"
elif [ "${1:-bench}" = photo_search ]; then
  # Issue 17: the photo stage's two depth searches in turn on one card, in the whole runs it weighs most in.
  for spec in ${PHOTO_SPECS:-"space_carving:cup:368:16:640x480" "convex:cup:256:36:1024x768"}; do
    IFS=: read -r method scene res views size <<< "$spec"
    for search in rays sweep; do
      timeout "${WHOLE_SECONDS:-150}" python3 -m bench --method whole --device cuda:0 --methods "$method" --scene "$scene" \
          --resolutions "$res" --views "$views" --size "$size" --repeats 1 --photo-search "$search" \
          --json "$OUT/whole_${method}_${search}.json" 2>&1 | quiet
    done
  done
elif [ "${1:-bench}" = band_ab ]; then
  # The band hull of this tree beside an older one's (BASE_TREE: a folder holding its native/, e.g.
  # `git archive f49047a native | tar -x -C .device/ab/base`, carried and copied to /tmp first):
  # wall and GPU time per kernel in turn, then each beside torchhull (its compile started earlier).
  [ -d "${BASE_TREE:-}/native" ] || { echo "BASE_TREE must hold the older tree's native/"; exit 2; }
  for round in $(seq "${BAND_ROUNDS:-2}"); do
    for tree in "$BASE_TREE/native" native; do
      echo "== $tree, round $round" | tee -a "$OUT/band_ab_kernel_times.txt"
      PYTHONPATH="$tree:/tmp/warp-site:." timeout 100 python3 bench/band_kernel_times.py "${BAND_SCENES:-sphere,cup}" \
          "${BAND_SIZES:-256,512,1024}" 2>&1 | quiet | tee -a "$OUT/band_ab_kernel_times.txt"
    done
  done
  export PYTHONPATH="/tmp/torchhull-site:$PYTHONPATH"
  timeout "${COMPILE_SECONDS:-60}" python3 -c "import torchhull; print('torchhull ready')" 2>&1 | tail -1
  for tree in native $([ "${PEER_BASE:-1}" = 1 ] && echo "$BASE_TREE/native"); do
    name=$([ "$tree" = native ] && echo new || echo base)
    PYTHONPATH="/tmp/torchhull-site:$tree:/tmp/warp-site:." timeout "${PEER_SECONDS:-200}" python3 -m bench --peer torchhull \
        --device cuda:0 --scene "${PEER_SCENES:-cup,sphere}" --levels "${PEER_LEVELS:-8,9,10}" --repeats "${PEER_REPEATS:-25}" \
        --json "$OUT/peer_torchhull_$name.json" 2>&1 | quiet
  done
elif [ "${1:-bench}" = blender ]; then
  # Issue 17: the Blender tier's cancel tests on the GPU (a run's device is "auto": CUDA here), in
  # Python 3.11 with pip's bpy (bench/stage_blender_device.sh; source /tmp/blender-stage/install.sh first).
  [ -n "${PY311:-}" ] || { echo "source /tmp/blender-stage/install.sh first"; exit 2; }
  PYTHONPATH="$PY311_PATH:$PYTHONPATH:." timeout "${TEST_SECONDS:-500}" "$PY311" -m pytest tests/blender/test_responsive.py \
      -k "${BLENDER_TESTS:-cancel}" -q -s -p no:cacheprovider > "$OUT/tests_blender_gpu.log" 2>&1
  grep -E "cancel latency|FAILED|ERROR|passed|failed" "$OUT/tests_blender_gpu.log" | tail -20
elif [ "${1:-bench}" = gputests ]; then
  # Issue 17's kernels against their references on CUDA.
  timeout "${TEST_SECONDS:-200}" python3 -m pytest tests/solver/test_band.py tests/solver/test_raster.py \
      tests/solver/test_hull_kernels.py tests/solver/test_maxflow.py ${MORE_TESTS:-} -q -p no:cacheprovider \
      > "$OUT/tests_gpu.log" 2>&1
  grep -E "FAILED|ERROR|passed|failed" "$OUT/tests_gpu.log" | tail -25
elif [ "${1:-bench}" = bench ]; then
  timeout "${BENCH_SECONDS:-150}" python3 -m bench --device cuda:0 \
      --resolutions "${BENCH_RES:-128,256,512}" --repeats 20 --json "$OUT/bench_gpu.json" 2>&1 | quiet | tee "$OUT/bench_gpu.log"
  timeout "${CONVEX_SECONDS:-300}" python3 -m bench --method convex --device cuda:0 \
      --resolutions "${CONVEX_RES:-256}" --json "$OUT/bench_convex_gpu.json" 2>&1 | quiet | tee "$OUT/bench_convex_gpu.log"
elif [ "${1:-bench}" = carving ]; then
  # Space Carving: its tests on CUDA, the paper's gargoyle size (368^3, 16 views of 640x480), 256^3 from 36 views.
  timeout 200 python3 -m pytest tests/solver/test_carving.py -q -p no:cacheprovider -x > "$OUT/tests_carving_gpu.log" 2>&1
  tail -4 "$OUT/tests_carving_gpu.log"
  for th in ${CARVING_THRESHOLDS:-0.15}; do
    timeout 150 python3 -m bench --method space_carving --device cuda:0 --resolutions 368 --views 16 \
        --size 640x480 --cube --threshold "$th" --json "$OUT/bench_carving_368cube_$th.json" 2>&1 | quiet
    timeout 150 python3 -m bench --method space_carving --device cuda:0 --resolutions 256 --views 36 \
        --size 1024x768 --threshold "$th" --json "$OUT/bench_carving_256_$th.json" 2>&1 | quiet
    timeout 120 python3 -m bench --method space_carving --device cuda:0 --resolutions 368 --views 16 \
        --size 640x480 --threshold "$th" --json "$OUT/bench_carving_368_$th.json" 2>&1 | quiet
  done
elif [ "${1:-bench}" = memory ]; then
  # Memory: the fitting runs (host and GPU per stage), then the checking runs against the model.
  nvidia-smi --query-gpu=name --format=csv,noheader > "$OUT/card.txt"
  if [ -z "${MEMORY_CHECK_ONLY:-}" ]; then
    timeout "${FIT_SECONDS:-420}" python3 -m bench --method memory --fit --device cuda:0 \
        --json "$OUT/memory_fit_gpu.json" 2>&1 | quiet | tee "$OUT/memory_fit_gpu.log"
  fi
  if [ -n "${MEMORY_SIZES:-}" ]; then
    # The README's table: each method's host and GPU peaks at 256^3 and 512^3.
    MEMORY_CASE_SECONDS="${CASE_SECONDS:-150}" timeout "${SIZES_SECONDS:-560}" python3 -m bench --method memory --sizes \
        --device cuda:0 --json "$OUT/memory_sizes_gpu.json" 2>&1 | quiet | tee "$OUT/memory_sizes_gpu.log"
  elif [ -z "${MEMORY_FIT_ONLY:-}" ]; then
    timeout "${CHECK_SECONDS:-200}" python3 -m bench --method memory --device cuda:0 \
        --json "$OUT/memory_gpu.json" 2>&1 | quiet | tee "$OUT/memory_gpu.log"
  fi
elif [ "${1:-bench}" = graphcut ]; then
  # Graph cut: max-flow, graph and pipeline tests on CUDA, the relief's depth error, the camera study,
  # both engines on one ~8 M-voxel relief graph, the cup through the volumetric graph.
  timeout 200 python3 -m pytest tests/solver/test_maxflow.py tests/solver/test_surface_graph.py tests/solver/test_graphcut.py \
      -q -p no:cacheprovider > "$OUT/tests_graphcut_gpu.log" 2>&1
  tail -4 "$OUT/tests_graphcut_gpu.log"
  timeout 200 python3 -m bench --method graph_cut --device cuda:0 --resolutions 128,256 --views 12 --size 640x480 \
      --maxflow-resolution "${MAXFLOW_RES:-284}" --json "$OUT/bench_graphcut.json" 2>&1 | quiet
  timeout 120 python3 -m bench --method graph_cut --device cuda:0 --resolutions 128 --camera-counts 5,10,20 \
      --size 640x480 --json "$OUT/bench_graphcut_cameras.json" 2>&1 | quiet
  timeout 100 python3 -m bench --method graph_cut --scene cup --device cuda:0 --resolutions 128 --views 36 \
      --size 1024x768 --json "$OUT/bench_graphcut_cup.json" 2>&1 | quiet
else
  timeout "${TEST_SECONDS:-360}" python3 -m pytest tests/solver -q -p no:cacheprovider 2>&1 > "$OUT/tests_gpu.log"
  tail -15 "$OUT/tests_gpu.log"
  if [ -n "${FIG10_RES:-}" ]; then
    timeout "${FIG10_SECONDS:-200}" python3 -m bench --method fig10 --device cuda:0 \
        --resolutions "$FIG10_RES" --size 1024x768 --json "$OUT/bench_fig10_gpu.json" 2>&1 | quiet | tee "$OUT/bench_fig10_gpu.log"
  fi
fi
