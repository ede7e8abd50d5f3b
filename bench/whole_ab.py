"""One method's whole reconstruct, for an A/B of two trees or options on one card:
`PYTHONPATH=TREE/native:. python3 bench/whole_ab.py LABEL method:scene:resolution:views:WxH [runs
[device]] [option=value ...] [--truth]` (a warm-up at 32^3 first, at the full size with --truth;
the report's stages per run; the device cuda:0 unless given). Timed without the bench-only
comparison with the known shape, unless --truth asks for it: then each run's line also holds the
IoU and chamfer to the true shape. Option values are numbers."""
import json
import sys

import volrecon as vr
from volrecon.synthetic import make_scene

truth = "--truth" in sys.argv
args = [a for a in sys.argv[1:] if a != "--truth" and "=" not in a]
options = {k: float(v) for k, v in (a.split("=", 1) for a in sys.argv[1:] if "=" in a)}
label, spec = args[0], args[1]
runs = int(args[2]) if len(args) > 2 else 1
device = args[3] if len(args) > 3 else "cuda:0"
method, scene, res, views, size = spec.split(":")
w, h = (int(x) for x in size.split("x"))
vs = make_scene(scene, views=int(views), size=(w, h), device=device)
if not truth:
    vs.ground_truth = None  # the comparison with the true shape is the bench's, not the user's wait
vr.reconstruct(vs, method=method, resolution=int(res) if truth else 32, device=device, **options)
for _ in range(runs):
    vs._cache.clear()
    rep = vr.reconstruct(vs, method=method, resolution=int(res), device=device, **options).report
    m = rep["metrics"]
    line = {"tree": label, "spec": spec, "options": options, "seconds": {k: round(v, 3) for k, v in rep["seconds"].items()},
            "silhouette_iou_mean": m["silhouette_iou_mean"]}
    if truth:
        line.update(iou=round(m["iou"], 4), chamfer_voxels=round(m["chamfer_voxels"], 3))
    print(json.dumps(line), flush=True)
