"""GPU time per kernel and copy inside one whole reconstruct (issue 17): `python3 bench/kernel_times.py
method:scene:resolution:views:WxH ... [--no-graphs]` on the GPU machine, after a warm-up at 32^3.
With --no-graphs the launches CUDA graphs would replay run one by one, each kernel timed apart.
``space_carving:...:rounds=N`` stops Space Carving after N rounds (each round is the same work)."""
import sys, time
import volrecon as vr
from volrecon import device as device_module
from volrecon.device import warp
from volrecon.synthetic import make_scene
from bench.gpu_timing import by_activity

wp = warp()
specs = [a for a in sys.argv[1:] if a != "--no-graphs"]
device_module.RECORD_GRAPHS = "--no-graphs" not in sys.argv[1:]
for spec in specs:
    method, scene, res, views, size, *extra = spec.split(":")
    options = {k: int(v) for k, v in (e.split("=") for e in extra)}
    rounds = {"max_rounds": options["rounds"]} if "rounds" in options else {}
    w, h = (int(x) for x in size.split("x"))
    vs = make_scene(scene, views=int(views), size=(w, h), device="cuda:0")
    vr.reconstruct(vs, method=method, resolution=32, device="cuda:0")
    vs._cache.clear()
    wp.timing_begin(cuda_filter=wp.TIMING_ALL)
    t0 = time.perf_counter()
    rep = vr.reconstruct(vs, method=method, resolution=int(res), device="cuda:0", **rounds).report
    wall = time.perf_counter() - t0
    results = wp.timing_end()
    rows = by_activity(results)
    gpu = sum(ms for _, _, ms in rows) / 1e3
    print(f"{spec}: wall {wall:.2f} s, GPU activity {gpu:.2f} s, activities {len(results)}")
    print("  stages", {k: round(v, 3) for k, v in rep["seconds"].items()})
    for k, n, ms in rows[:22]:
        print(f"  {ms / 1e3:8.3f} s {n:7d}x  {k}")
