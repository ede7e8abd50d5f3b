"""The visual hull with its mesh beside torchhull (vc-bonn/torchhull, MIT: a sparse-octree CUDA
hull with marching cubes) on the same card, masks, cameras and cube: ``dev.py bench --peer
torchhull`` on the GPU machine (torchhull from ../shared/tools/torchhull-device).

Each side is timed from masks resident on the device to a mesh on the device (the card
synchronised), after a warm-up run that compiles, the two in turn within each repeat (medians);
both meshes are then judged against the
scene's true shape on one evaluation lattice (IoU of the voxel centres each mesh encloses), and
against each other. Rows: ``{"grid", "views", "volrecon_seconds", "torchhull_seconds", "iou", ...}``.
"""

from __future__ import annotations

import time

import numpy as np

from volrecon import band, metrics
from volrecon.device import resolve_device, warp
from volrecon.grid import make_grid
from volrecon.resident import upload_views
from volrecon.viewset import BACKGROUND

# The lattice both meshes are judged on: finer costs host memory (a bool per point) for nothing
# the comparison needs.
EVALUATION_GRID = 384


def cube_of(views):
    """The smallest axis-aligned cube holding the views' box: (corner, side)."""
    corners = views.box_corners()
    lo, hi = corners.min(axis=0), corners.max(axis=0)
    side = float((hi - lo).max())
    centre = (lo + hi) / 2.0
    return centre - side / 2.0, side


def _torchhull_inputs(views, torch):
    masks = np.stack([(m != BACKGROUND).astype(np.float32) for m in views.masks])[..., None]
    K4 = np.zeros((len(views), 4, 4))
    K4[:, :3, :3] = views.K
    K4[:, 3, 3] = 1.0
    transforms = K4 @ views.world_to_cam
    return (torch.from_numpy(masks).cuda(), torch.from_numpy(transforms.astype(np.float32)).cuda())


def _timed_in_turn(sides: dict, repeats: int):
    """Median seconds per side, the sides run in turn within each repeat (so that a busy moment
    of the card falls on both), and each side's last output."""
    times = {name: [] for name in sides}
    outs = {}
    for _ in range(repeats):
        for name, (fn, sync) in sides.items():
            sync()
            t0 = time.perf_counter()
            outs[name] = fn()
            sync()
            times[name].append(time.perf_counter() - t0)
    return {name: float(np.median(t)) for name, t in times.items()}, outs


def _enclosed(vertices, faces, grid) -> np.ndarray:
    return metrics.occupancy_from_mesh(np.asarray(vertices, np.float64), np.asarray(faces, np.int64), grid)


def run(scenes=("cup", "sphere"), levels=(8, 9, 10, 11), views: int = 36, size=(1024, 768), device: str = "cuda:0",
        repeats: int = 5) -> list[dict]:
    import torch
    import torchhull
    from volrecon.synthetic import make_scene

    dev = resolve_device(device)
    wp = warp()
    rows = []
    for scene in scenes:
        vs = make_scene(scene, views=views, size=size, device=device)
        corner, side = cube_of(vs)
        cube = vs.with_box((corner, corner + side))
        upload_views(cube, dev)
        masks, transforms = _torchhull_inputs(cube, torch)
        judge = make_grid(cube.box_to_world, EVALUATION_GRID)
        truth = vs.ground_truth.occupancy(judge)
        for level in levels:
            n = 1 << level
            # The band holds no dense grid: make_grid's check prices one (206 GB at 2048^3).
            grid = make_grid(cube.box_to_world, n, check_memory=False)

            def ours():
                v, f = band.band_surface(band.hull_band(cube, grid, dev), grid, dev, keep_on_device=True)
                return v, f

            def theirs():
                return torchhull.visual_hull(masks, transforms, level, corner.tolist(), side, masks_partial=False,
                                             transforms_convention="opencv", unique_verts=True)

            row = {"scene": scene, "grid": n, "views": len(vs), "image_size": list(size)}
            sides = {}
            try:
                ours()  # compiles, and fills the kernel cache
                sides["volrecon"] = (ours, lambda: wp.synchronize_device(dev.name))
            except Exception as exc:  # a failure at one size is a result to record, not the end of the bench
                row["volrecon_error"] = f"{type(exc).__name__}: {exc}"
            try:
                theirs()
                torch.cuda.reset_peak_memory_stats()
                sides["torchhull"] = (theirs, torch.cuda.synchronize)
            except Exception as exc:
                row["torchhull_error"] = f"{type(exc).__name__}: {exc}"
            seconds, outs = _timed_in_turn(sides, repeats)
            v_ours = f_ours = v_th = f_th = None
            if "volrecon" in outs:
                row["volrecon_seconds"] = seconds["volrecon"]
                v_ours, f_ours = (a.numpy() for a in outs.pop("volrecon"))
                row["volrecon_faces"] = int(len(f_ours))
                # Warp's pool keeps its high-water mark for the process: the largest run so far.
                row["volrecon_peak_device_bytes"] = int(wp.get_mempool_used_mem_high(dev.name))
            if "torchhull" in outs:
                row["torchhull_seconds"] = seconds["torchhull"]
                v_th, f_th = (a.cpu().numpy() for a in outs.pop("torchhull"))
                row["torchhull_faces"] = int(len(f_th))
                row["torchhull_peak_device_bytes"] = int(torch.cuda.max_memory_allocated())
                torch.cuda.empty_cache()
            occ_ours = _enclosed(v_ours, f_ours, judge) if v_ours is not None and len(f_ours) else None
            occ_th = _enclosed(v_th, f_th, judge) if v_th is not None and len(f_th) else None
            if occ_ours is not None:
                row["volrecon_iou_to_truth"] = metrics.occupancy_iou(occ_ours, truth)
            if occ_th is not None:
                row["torchhull_iou_to_truth"] = metrics.occupancy_iou(occ_th, truth)
            if occ_ours is not None and occ_th is not None:
                row["iou"] = metrics.occupancy_iou(occ_ours, occ_th)
            rows.append(row)
            print({k: (round(x, 5) if isinstance(x, float) else x) for k, x in row.items()}, flush=True)
    return rows
