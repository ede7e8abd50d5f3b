"""One method's whole reconstruct, timed without the bench-only comparison with the known shape,
for an A/B of two trees on one card: `PYTHONPATH=TREE/native:. python3 bench/whole_ab.py LABEL
method:scene:resolution:views:WxH [runs [device]]` (a warm-up at 32^3 first; the report's stages per run;
the device cuda:0 unless given)."""
import json
import sys

import volrecon as vr
from volrecon.synthetic import make_scene

label, spec = sys.argv[1], sys.argv[2]
runs = int(sys.argv[3]) if len(sys.argv) > 3 else 1
device = sys.argv[4] if len(sys.argv) > 4 else "cuda:0"
method, scene, res, views, size = spec.split(":")
w, h = (int(x) for x in size.split("x"))
vs = make_scene(scene, views=int(views), size=(w, h), device=device)
vs.ground_truth = None  # the comparison with the true shape is the bench's, not the user's wait
vr.reconstruct(vs, method=method, resolution=32, device=device)
for _ in range(runs):
    vs._cache.clear()
    rep = vr.reconstruct(vs, method=method, resolution=int(res), device=device).report
    print(json.dumps({"tree": label, "spec": spec, "seconds": {k: round(v, 3) for k, v in rep["seconds"].items()},
                      "silhouette_iou_mean": rep["metrics"]["silhouette_iou_mean"]}), flush=True)
