"""Fingerprints (SHA-256) of every method's result on small synthetic scenes, on one device.

Run before and after a change that must not change behaviour, then compare the two files:

    python3.11 dev.py python tools/mesh_fingerprints.py --out before.json
    python3.11 dev.py python tools/mesh_fingerprints.py --out after.json --against before.json
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

import numpy as np

import volrecon as vr
from volrecon.synthetic import make_scene

# (case name, scene, method, resolution, options)
CASES = [
    ("hull-sphere-64", "sphere", "visual_hull", 64, {}),
    ("hull-cup-48", "cup", "visual_hull", 48, {}),
    ("convex-cup-32", "cup", "convex", 32, {}),
    ("convex-cup-32-iterative", "cup", "convex", 32, {"projection": "iterative"}),
    ("convex-cup-40-coarse", "cup", "convex", 40, {"coarse_levels": 1, "epsilon_start": 0.1, "max_iterations": 60}),
    ("carving-cup-32", "cup", "space_carving", 32, {}),
    ("carving-cup-24-box", "cup", "space_carving", 24, {"threshold": 0.3, "start": "box", "max_rounds": 4}),
    ("graphcut-relief-40", "relief", "graph_cut", 40, {}),
    ("graphcut-relief-32-linear", "relief", "graph_cut", 32, {"smoothing": "linear", "reference_cameras": (0, 3)}),
    ("graphcut-cup-24-volumetric", "cup", "graph_cut", 24, {}),
    ("graphcut-cup-24-core", "cup", "graph_cut", 24, {"formulation": "volumetric", "volumetric_source": "core"}),
]
SCENES = {"sphere": dict(views=16, size=(200, 150)), "cup": dict(views=12, size=(160, 120)),
          "relief": dict(views=10, size=(160, 120))}


def _digest(a) -> str | None:
    if a is None:
        return None
    a = np.ascontiguousarray(a)
    return hashlib.sha256(str(a.dtype).encode() + str(a.shape).encode() + a.tobytes()).hexdigest()[:20]


def fingerprint(res) -> dict:
    out = {name: _digest(getattr(res, name, None))
           for name in ("vertices", "faces", "colors", "occupancy", "field", "surface_voxels", "voxel_colors")}
    if getattr(res, "voxels", None) is not None:  # the method contract's name for the carved voxels
        out["surface_voxels"] = _digest(res.voxels.indices)
        out["voxel_colors"] = _digest(res.voxels.colors)
    out["faces_count"] = int(len(res.faces))
    out["metrics"] = {k: v for k, v in res.report["metrics"].items()}
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--device", default="cpu")
    p.add_argument("--out", required=True)
    p.add_argument("--against", help="a fingerprint file to compare with")
    p.add_argument("--only", help="comma-separated case names")
    args = p.parse_args(argv)
    views = {name: make_scene(name, device=args.device, **kw) for name, kw in SCENES.items()}
    only = set(args.only.split(",")) if args.only else None
    results = {}
    for name, scene, method, resolution, options in CASES:
        if only and name not in only:
            continue
        res = vr.reconstruct(views[scene], method=method, resolution=resolution, device=args.device, **options)
        results[name] = fingerprint(res)
        print(name, results[name]["faces_count"], results[name]["vertices"], flush=True)
    Path(args.out).write_text(json.dumps({"device": args.device, "cases": results}, indent=1))
    if not args.against:
        return 0
    before = json.loads(Path(args.against).read_text())["cases"]
    differ = 0
    for name, now in results.items():
        was = before.get(name)
        fields = [k for k in now if was is None or was.get(k) != now[k]]
        print(f"{name}: {'same, bit for bit' if not fields else 'DIFFERS in ' + ', '.join(fields)}")
        differ += bool(fields)
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main())
