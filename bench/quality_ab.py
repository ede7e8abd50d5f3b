"""One method's whole reconstruct on a synthetic scene with the comparison with the known shape, for
an A/B of two trees or options: `PYTHONPATH=TREE/native:. python3 bench/quality_ab.py LABEL
method:scene:resolution:views:WxH [device [option=value ...]]` (a warm-up run first; one JSON line: the
report's stages, IoU and chamfer to the true shape, mean silhouette IoU)."""
import json
import sys

import volrecon as vr
from volrecon.synthetic import make_scene

label, spec = sys.argv[1], sys.argv[2]
device = sys.argv[3] if len(sys.argv) > 3 else "cuda:0"
options = {k: float(v) for k, v in (a.split("=") for a in sys.argv[4:])}
method, scene, res, views, size = spec.split(":")
w, h = (int(x) for x in size.split("x"))
vs = make_scene(scene, views=int(views), size=(w, h), device=device)
vr.reconstruct(vs, method=method, resolution=int(res), device=device, **options)
vs._cache.clear()
rep = vr.reconstruct(vs, method=method, resolution=int(res), device=device, **options).report
m = rep["metrics"]
print(json.dumps({"tree": label, "spec": spec, "options": options, "iou": round(m["iou"], 4),
                  "chamfer_voxels": round(m["chamfer_voxels"], 3), "silhouette_iou_mean": round(m["silhouette_iou_mean"], 4),
                  "seconds": {k: round(v, 3) for k, v in rep["seconds"].items()}}), flush=True)
