"""The band hull on a GPU (issue 17): wall per whole run (median of 20) and GPU time per kernel.
`python3 bench/band_kernel_times.py sphere,cup 256,512` on the GPU machine."""
import sys, time
import numpy as np
from volrecon import band
from volrecon.device import resolve_device, warp
from volrecon.grid import make_grid
from volrecon.resident import upload_views
from volrecon.synthetic import make_scene
from bench.gpu_timing import by_activity
from bench.peer_torchhull import cube_of

dev = resolve_device("cuda:0")
wp = warp()
for scene in sys.argv[1].split(","):
    vs = make_scene(scene, views=36, size=(1024, 768), device=dev.name)
    corner, side = cube_of(vs)
    cube = vs.with_box((corner, corner + side))
    upload_views(cube, dev)
    for n in [int(x) for x in sys.argv[2].split(",")]:
        grid = make_grid(cube.box_to_world, n, check_memory=False)
        ours = lambda: band.band_surface(band.hull_band(cube, grid, dev), grid, dev, keep_on_device=True)
        ours(); wp.synchronize_device(dev.name)
        walls = []
        for _ in range(20):
            t0 = time.perf_counter(); ours(); wp.synchronize_device(dev.name); walls.append(time.perf_counter() - t0)
        wp.timing_begin(cuda_filter=wp.TIMING_ALL)
        ours()
        res = wp.timing_end()
        rows = by_activity(res, width=50)
        print(f"{scene} {n}: wall median {np.median(walls) * 1e3:.2f} ms (min {min(walls) * 1e3:.2f}), "
              f"GPU activity {sum(ms for _, _, ms in rows):.2f} ms in {len(res)}")
        for k, c, ms in rows[:14]:
            print(f"   {ms:7.3f} ms {c:4d}x {k}")
