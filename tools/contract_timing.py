"""Whole-run seconds of reconstruct on the checkout given as argv[1] (its native/ on the path):
run it on two checkouts in turn to compare them side by side on one machine."""
import sys, time, json
root = sys.argv[1]
sys.path.insert(0, root + "/native")
import volrecon as vr
from volrecon.synthetic import make_scene
cases = [("sphere", dict(views=24, size=(320, 240)), "visual_hull", 128, {}),
         ("torus", dict(views=20, size=(320, 240)), "visual_hull", 160, {}),
         ("cup", dict(views=12, size=(160, 120)), "convex", 48, {"max_iterations": 40}),
         ("torus", dict(views=12, size=(160, 120)), "space_carving", 48, {"max_rounds": 4}),
         ("relief", dict(views=10, size=(160, 120)), "graph_cut", 64, {}),
         ("torus", dict(views=12, size=(160, 120)), "graph_cut", 48, {})]
out = {}
for scene, kw, method, res, opts in cases:
    v = make_scene(scene, device="cpu", **kw)
    v = __import__("dataclasses").replace(v, ground_truth=None, _cache={})
    vr.reconstruct(v, method=method, resolution=16 if scene != "relief" else 24, device="cpu", **opts)
    ts = []
    for _ in range(3):
        v = __import__("dataclasses").replace(v, _cache={})
        t = time.perf_counter(); vr.reconstruct(v, method=method, resolution=res, device="cpu", **opts); ts.append(time.perf_counter() - t)
    out[f"{method}-{scene}-{res}"] = min(ts)
print("RESULT" + json.dumps(out))
