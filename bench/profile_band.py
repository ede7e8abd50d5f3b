"""Where the band hull's time goes on a device, step by step and by function (issue 17):
`python3 bench/profile_band.py cuda:0 256,512,1024` on the GPU machine."""
import cProfile, os, pstats, sys, time, io
import numpy as np
from volrecon import band, hull
from volrecon.device import resolve_device, warp
from volrecon.grid import make_grid
from volrecon.resident import upload_views
from volrecon.synthetic import make_scene
from bench.peer_torchhull import cube_of

dev = resolve_device(sys.argv[1] if len(sys.argv) > 1 else "cuda:0")
wp = warp()
vs = make_scene(os.environ.get("SCENE", "cup"), views=36, size=(1024, 768), device=dev.name)
corner, side = cube_of(vs)
cube = vs.with_box((corner, corner + side))
upload_views(cube, dev)
sync = lambda: wp.synchronize_device(dev.name)
for n in [int(x) for x in (sys.argv[2] if len(sys.argv) > 2 else "256,512,1024").split(",")]:
    grid = make_grid(cube.box_to_world, n, check_memory=False)
    def ours():
        v, f = band.band_surface(band.hull_band(cube, grid, dev), grid, dev, keep_on_device=True)
        return v, f
    ours(); sync()
    T = {}
    def step(name, fn):
        sync(); t0 = time.perf_counter(); r = fn(); sync(); T[name] = T.get(name, 0) + time.perf_counter() - t0; return r
    t_all = time.perf_counter()
    dv = step("upload", lambda: upload_views(cube, dev))
    box_near = step("check_box_in_view", lambda: hull.check_box_in_view(cube, grid))
    obj = step("object_near_depth", lambda: hull.object_near_depth(cube, grid, dev))
    near = np.where(np.isfinite(obj) & (obj > box_near), obj, box_near)
    levels = hull.coverage_levels(cube, grid, near)
    pyr = step("build_pyramid", lambda: hull.build_pyramid(cube, dv, levels))
    b = step("carve_band", lambda: band._carve_band(dv, pyr, grid))
    occ = step("occupied_cells", lambda: band._occupied_cells(b, dev))
    seen = step("blocks_near_depth", lambda: hull.device_blocks_near_depth(occ, grid.grid_to_world, dv))
    sharper = hull.sharper_levels(cube, grid, near, levels, seen)
    T["recarve"] = sharper is not None
    st = step("hull_stats", lambda: band._edge_views_sum(b, dev))
    out = step("band_surface", lambda: band.band_surface(b, grid, dev, keep_on_device=True))
    T["sum"] = time.perf_counter() - t_all
    T["band_count"] = b.count
    T["finest_cells"] = int(np.prod(b.cells_shape))
    sync(); t0 = time.perf_counter(); ours(); sync(); T["whole"] = time.perf_counter() - t0
    print(n, {k: (round(v, 4) if isinstance(v, float) else v) for k, v in T.items()}, flush=True)
    pr = cProfile.Profile(); pr.enable(); ours(); sync(); pr.disable()
    s = io.StringIO(); pstats.Stats(pr, stream=s).sort_stats("cumulative").print_stats(30); print(s.getvalue()[:6000])

# The host's time over many whole runs at the first size, by function (Python's own time).
grid = make_grid(cube.box_to_world, int((sys.argv[2] if len(sys.argv) > 2 else "256").split(",")[0]), check_memory=False)
pr = cProfile.Profile(); pr.enable()
for _ in range(50):
    band.band_surface(band.hull_band(cube, grid, dev), grid, dev, keep_on_device=True)
sync(); pr.disable()
s = io.StringIO(); pstats.Stats(pr, stream=s).sort_stats("tottime").print_stats(40); print(s.getvalue()[:9000])

# The object search's two ways of ending, and its first lattice (cells a side, rounds), in turn on
# the same card: the host reading each round's count (stop_early) or every round launched and the
# end decided on the device.
ways = {f"{cells}/{rounds}/{'host' if early else 'device'}": (cells, rounds, early)
        for cells, rounds in ((8, 4), (16, 3), (32, 2)) for early in (True, False)}
times = {w: [] for w in ways}
saved = hull.OBJECT_SEARCH_CELLS, hull.OBJECT_SEARCH_ROUNDS
for _ in range(30):
    for w, (cells, rounds, early) in ways.items():
        hull.OBJECT_SEARCH_CELLS, hull.OBJECT_SEARCH_ROUNDS = cells, rounds
        sync(); t0 = time.perf_counter(); hull._object_near_depth_kernels(cube, dev, stop_early=early); sync()
        times[w].append(time.perf_counter() - t0)
hull.OBJECT_SEARCH_CELLS, hull.OBJECT_SEARCH_ROUNDS = saved
print("object search ms (median of 30, in turn):", {w: round(float(np.median(t)) * 1e3, 3) for w, t in times.items()})
