"""Benchmarks: each stage of the visual hull, side by side with baselines in the same run."""

from __future__ import annotations

import datetime
import os
import subprocess
import time
from pathlib import Path

import numpy as np

from . import hull
from .device import resolve_device, warp
from .grid import make_grid
from .resident import upload_views
from .timing import StageClock, device_peak_bytes, host_peak_bytes


def _commit() -> str:
    if os.environ.get("VOLRECON_COMMIT"):  # the GPU machine's copy of the tree has no .git
        return os.environ["VOLRECON_COMMIT"]
    try:
        root = Path(__file__).resolve().parents[2]
        return subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, timeout=5).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _median_seconds(fn, repeats: int, device) -> float:
    wp = warp()
    times = []
    for _ in range(repeats):
        wp.synchronize_device(device.name)
        t0 = time.perf_counter()
        fn()
        wp.synchronize_device(device.name)
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def open3d_carve_seconds(views, grid, repeats: int = 1) -> float | None:
    """Open3D's VoxelGrid.carve_silhouette on the same masks and grid, or None if not installed."""
    try:
        import open3d as o3d
    except ImportError:
        return None
    masks = [o3d.geometry.Image((m != 0).astype(np.float32)) for m in views.masks]
    params = []
    for i in range(len(views)):
        p = o3d.camera.PinholeCameraParameters()
        K = views.K[i]
        w, h = views.image_sizes[i]
        p.intrinsic = o3d.camera.PinholeCameraIntrinsic(w, h, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
        p.extrinsic = views.world_to_cam[i]
        params.append(p)
    corners = grid.corners()
    lo, hi = corners.min(axis=0), corners.max(axis=0)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        vg = o3d.geometry.VoxelGrid.create_dense(
            width=float(hi[0] - lo[0]), height=float(hi[1] - lo[1]), depth=float(hi[2] - lo[2]),
            voxel_size=float(grid.voxel_size), origin=lo, color=[0.5, 0.5, 0.5])
        for m, p in zip(masks, params):
            vg.carve_silhouette(m, p, keep_voxels_outside_image=True)
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def bench_visual_hull(views, resolution: int, device: str, *, repeats: int = 5, baselines: bool = True) -> dict:
    """Time each hull stage on ``views`` at ``resolution``; cold (first) run and warm medians.

    The cold run includes copying masks to the device; warm runs reuse the resident masks,
    as a second solve of the same scene does.
    """
    dev = resolve_device(device)
    grid = make_grid(views.box_to_world, resolution)
    views._cache.clear()
    cold = StageClock(dev)
    hull.visual_hull(views, grid, dev, cold)  # also compiles or loads the kernels
    views._cache.clear()
    cold = StageClock(dev)
    hull.visual_hull(views, grid, dev, cold)
    near = hull.check_box_in_view(views, grid)
    levels = hull.coverage_levels(views, grid, near)
    dv = upload_views(views, dev)
    holder = {}

    def prepare():
        holder["pyr"] = hull.build_pyramid(views, dv, levels)

    def carve():
        hull.carve(dv, holder["pyr"], grid)

    def both():
        prepare()
        carve()

    prepare()
    carve()
    seconds = {
        "hull": _median_seconds(both, repeats, dev),
        "prepare": _median_seconds(prepare, repeats, dev),
        "carve": _median_seconds(carve, repeats, dev),
        "cold_total": sum(cold.seconds.values()),
        "cold_upload": cold.seconds.get("upload", 0.0),
        "cold_download": cold.seconds.get("download", 0.0),
    }
    seconds["total"] = seconds["hull"]
    # Per launch, device synchronised around each: where the time goes (sums exceed "hull").
    runs = []
    for _ in range(repeats):
        kt = hull.KernelTimes(dev)
        hull.carve(dv, hull.build_pyramid(views, dv, levels, times=kt), grid, times=kt)
        runs.append(kt.seconds)
    seconds["kernels"] = {name: float(np.median([r[name] for r in runs])) for name in runs[0]}
    baseline = {}
    if baselines:
        seconds_bf = _median_seconds(lambda: hull.carve(dv, holder["pyr"], grid, brute_force=True), repeats, dev)
        baseline["brute_force_warp_seconds"] = seconds_bf
        baseline["brute_force_ratio"] = seconds_bf / seconds["hull"]
        if not dev.is_cuda:
            o3d = open3d_carve_seconds(views, grid)
            if o3d is not None:
                baseline["open3d_carve_silhouette_seconds"] = o3d
                # Our CPU hull from masks in memory, including the copy into device arrays.
                ours = seconds["hull"] + seconds["cold_upload"]
                baseline["open3d_ratio"] = o3d / ours
            else:
                baseline["open3d"] = "not installed"
    return {
        "method": "visual_hull",
        "device": dev.description,
        "grid": list(grid.shape),
        "views": len(views),
        "image_size": views.image_sizes[0],
        "seconds": seconds,
        "peak_memory_bytes": {"host": host_peak_bytes(), "device": device_peak_bytes(dev)},
        "commit": _commit(),
        "date": datetime.date.today().isoformat(),
        "baseline": baseline,
    }


def run(devices=("auto",), resolutions=(128, 256), views: int = 36, size=(1024, 768), scene: str = "sphere",
        repeats: int = 5, baselines: bool = True) -> list[dict]:
    """The bench the issue asks for: visual hull at each resolution on each device."""
    from .synthetic import make_scene

    records = []
    for device in devices:
        vs = make_scene(scene, views=views, size=size, device=device)
        for res in resolutions:
            rec = bench_visual_hull(vs, res, device, repeats=repeats, baselines=baselines)
            rec["scene"] = scene
            records.append(rec)
            s, b = rec["seconds"], rec["baseline"]
            line = (f"{rec['device']:<32} {res:>4}^3 {len(vs)} views {size[0]}x{size[1]}: hull "
                    f"{s['hull'] * 1e3:8.2f} ms (prepare {s['prepare'] * 1e3:.2f}, carve {s['carve'] * 1e3:.2f})")
            if "brute_force_warp_seconds" in b:
                line += f" | brute force {b['brute_force_warp_seconds'] * 1e3:.2f} ms ({b['brute_force_ratio']:.1f}x)"
            if "open3d_carve_silhouette_seconds" in b:
                line += f" | Open3D {b['open3d_carve_silhouette_seconds'] * 1e3:.0f} ms ({b['open3d_ratio']:.1f}x)"
            print(line, flush=True)
            print("    per launch (ms): " + ", ".join(f"{k} {v * 1e3:.3f}" for k, v in s["kernels"].items()), flush=True)
    return records
