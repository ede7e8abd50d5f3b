"""Convex 256^3 on sample:cup (36 views of 1024x768) on cuda:0 with the photo stage's two depth
searches in turn, two runs each after a warm-up: `PYTHONPATH=native:. python3 bench/photo_search_ab.py`
(the report's stages per run, without the comparison with the true shape)."""
import json, sys
import volrecon as vr
from volrecon.synthetic import make_scene
vs = make_scene("cup", views=36, size=(1024, 768), device="cuda:0")
vs.ground_truth = None
for s in ("rays", "sweep"):
    vr.reconstruct(vs, method="convex", resolution=32, device="cuda:0", search=s)
for _ in range(2):
    for s in ("rays", "sweep"):
        vs._cache.clear()
        rep = vr.reconstruct(vs, method="convex", resolution=256, device="cuda:0", search=s).report
        print(json.dumps({"search": s, "seconds": {k: round(v, 3) for k, v in rep["seconds"].items()}}), flush=True)
