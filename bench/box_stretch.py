"""The issue-16 box check: each scene's hull in its tight box and in that box stretched 97% of the way
to a camera, at the same voxel size (the stretched box grows the tight grid's own extent by whole
voxels, so the two grids share their voxels). Synthetic scenes are judged by IoU against the true
shape, the NeRF lego (100 training views, its auto box) by the silhouette IoU of its 20 test views.

    python3.11 dev.py python -m bench.box_stretch --device cpu --json out.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

import volrecon as vr
from volrecon import metrics
from volrecon.device import resolve_device
from volrecon.grid import make_grid

LEGO = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "nerf_synthetic" / "lego_400"


def stretched(views: vr.ViewSet, resolution: int, camera: int, fraction: float = 0.97):
    """(tight views, stretched views, the stretched grid's resolution)."""
    grid = make_grid(views.box_to_world, resolution)
    size = grid.voxel_size
    lo = grid.grid_to_world[:3, 3]
    hi = lo + np.array(grid.shape) * size
    target = (lo + hi) / 2 + fraction * (views.camera_centers()[camera] - (lo + hi) / 2)
    big_lo = lo - np.ceil(np.maximum(lo - target, 0) / size) * size
    big_hi = hi + np.ceil(np.maximum(target - hi, 0) / size) * size
    return views.with_box((lo, hi)), views.with_box((big_lo, big_hi)), int(round((big_hi - big_lo).max() / size))


def main(argv=None) -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--device", default="auto")
    parser.add_argument("--resolutions", default="64,96")
    parser.add_argument("--scenes", default="sphere,torus,eyes,lego")
    parser.add_argument("--camera", type=int, default=0)
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    dev = resolve_device(args.device)
    rows = []
    for name in args.scenes.split(","):
        if name == "lego":
            views = vr.load_views(LEGO, device=args.device)
            views, held = views.with_box(vr.auto_box(views, device=args.device)), vr.load_views(LEGO, split="test")
        else:
            views, held = vr.load_views(f"sample:{name}", views=16, size=(200, 150), device=args.device), None
        for res in (int(r) for r in args.resolutions.split(",")):
            tight, big, big_res = stretched(views, res, args.camera)
            row = {"scene": name, "resolution": res, "stretched_resolution": big_res,
                   "judged_by": "test-view silhouette IoU mean" if held else "IoU vs the true shape"}
            for key, v, r in (("tight", tight, res), ("stretched", big, big_res)):
                try:
                    run = vr.reconstruct(v, resolution=r, device=args.device, colors=False)
                except vr.InputError as exc:
                    row[key] = f"error: {exc}"
                    continue
                if held is not None:
                    row[key] = metrics.held_out_silhouettes(held, run.vertices, run.faces, dev)["silhouette_iou_mean"]
                else:
                    row[key] = run.report["metrics"]["iou"]
                row[f"{key}_coverage_levels"] = run.report["hull"]["coverage_levels"]
            rows.append(row)
            print(json.dumps({k: v for k, v in row.items() if "levels" not in k}), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
