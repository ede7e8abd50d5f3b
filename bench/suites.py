"""Benchmarks: each stage of the visual hull, side by side with baselines in the same run."""

from __future__ import annotations

import dataclasses
import datetime
import os
import subprocess
import time
from pathlib import Path

import numpy as np

from volrecon import hull
from volrecon.device import resolve_device, warp
from volrecon.errors import InputError
from volrecon.grid import make_grid
from volrecon.resident import upload_views
from volrecon.viewset import OBJECT
from volrecon.timing import StageClock, device_peak_bytes, host_peak_bytes


def _commit() -> str:
    if os.environ.get("VOLRECON_COMMIT"):  # the GPU machine's copy of the tree has no .git
        return os.environ["VOLRECON_COMMIT"]
    try:
        root = Path(__file__).resolve().parents[2]
        return subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, timeout=5).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _record(method: str, dev, grid, views, seconds: dict, **extra) -> dict:
    """A bench record in the layout DESIGN.md gives for bench/results/."""
    return {"method": method, "device": dev.description, "grid": list(grid.shape), "views": len(views),
            "image_size": views.image_sizes[0], "seconds": seconds,
            "peak_memory_bytes": {"host": host_peak_bytes(), "device": device_peak_bytes(dev)},
            "commit": _commit(), "date": datetime.date.today().isoformat(), **extra}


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
    return _record("visual_hull", dev, grid, views, seconds, baseline=baseline)


def run(devices=("auto",), resolutions=(128, 256), views: int = 36, size=(1024, 768), scene: str = "sphere",
        repeats: int = 5, baselines: bool = True) -> list[dict]:
    """The bench the issue asks for: visual hull at each resolution on each device."""
    from volrecon.synthetic import make_scene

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


def _convex_setup(views, resolution: int, device: str, photo_options=None):
    """Hull and photo-consistency of a convex run, each timed (device synchronised)."""
    from volrecon import photo

    dev = resolve_device(device)
    grid = make_grid(views.box_to_world, resolution)
    clock = StageClock(dev)
    hf = hull.visual_hull(views, grid, dev, clock)
    near = hull.check_box_in_view(views, grid)
    with clock.stage("photo"):
        pm = photo.photo_consistency(views, grid, hf.occupancy, dev, near, options=photo_options or photo.PhotoOptions())
    return dev, grid, hf, near, pm, clock


def _against_truth(views, grid, field, hull_field) -> dict:
    """IoU and chamfer (voxels) of a solution's level set and of the hull's, against the GT."""
    from volrecon import mesh, metrics

    truth_occ = views.ground_truth.occupancy(grid)
    truth_mesh = views.ground_truth.mesh()
    out = {}
    for name, f in (("", field), ("hull_", hull_field)):
        out[f"{name}iou"] = metrics.occupancy_iou(f < 0, truth_occ)
        v, fa = mesh.extract_surface(f, grid)
        out[f"{name}chamfer_voxels"] = metrics.chamfer_voxels(v, fa, *truth_mesh, grid.voxel_size) if len(fa) else None
    return out


# Beside the default (the paper's scheme: epsilon fixed at 1e-3 from the visual hull), the run
# that continues epsilon from 0.1 to the minimiser of the relaxed problem.
RELAXED_MINIMUM = {"epsilon_start": 0.1}


def _variants(base, projections, relaxed_minimum: bool):
    out = []
    for projection in projections:
        out.append((projection, {**base.__dict__, "projection": projection}))
        if relaxed_minimum:
            out.append((f"{projection}_relaxed_minimum", {**base.__dict__, "projection": projection, **RELAXED_MINIMUM}))
    return out


def bench_convex(views, resolution: int, device: str, *, projections=("euclidean", "iterative"),
                 photo_options=None, convex_options=None, relaxed_minimum: bool = True) -> dict:
    """Time the convex fusion's stages: photo-consistency on its own, constraints, and the
    optimisation with each projection from the same map (the paper's scheme, and continued to the
    relaxed minimum); kernels are compiled beforehand."""
    from volrecon.methods.convex import solver as convex

    base = convex_options or convex.ConvexOptions()
    # Compile every kernel on a small grid first: the timed runs measure work, not the compiler.
    _, g16, hf16, near16, pm16, _ = _convex_setup(views, 16, device, photo_options)
    convex.solve(convex.build_constraints(views, g16, hf16.occupancy, resolve_device(device), near16, options=base),
                 pm16.rho, options=convex.ConvexOptions(max_iterations=2))
    dev, grid, hf, near, pm, clock = _convex_setup(views, resolution, device, photo_options)
    seconds = {"hull": sum(clock.seconds[s] for s in ("upload", "prepare", "carve", "download")),
               "photo": clock.seconds["photo"]}
    runs = {}
    for name, fields in _variants(base, projections, relaxed_minimum):
        opts = convex.ConvexOptions(**fields)
        with clock.stage(f"constraints_{name}"):
            cons = convex.build_constraints(views, grid, hf.occupancy, dev, near, options=opts)
        with clock.stage(f"optimize_{name}"):
            sol = convex.solve(cons, pm.rho, options=opts)
        seconds[f"constraints_{name}"] = clock.seconds[f"constraints_{name}"]
        seconds[f"optimize_{name}"] = clock.seconds[f"optimize_{name}"]
        rep = sol.report
        runs[name] = {k: rep[k] for k in ("iterations", "converged", "before_threshold", "after_threshold",
                                          "gap", "mu", "object_rays", "domain_voxels", "epsilon_settled")}
        runs[name]["seconds_per_iteration"] = seconds[f"optimize_{name}"] / max(rep["iterations"], 1)
        runs[name]["options"] = {k: fields[k] for k in ("projection", "epsilon_start", "max_iterations")}
        if views.ground_truth is not None:
            runs[name].update(_against_truth(views, grid, sol.field, hf.field))
        del cons, sol
    first = projections[0]
    seconds["total"] = seconds["hull"] + seconds["photo"] + seconds[f"constraints_{first}"] + seconds[f"optimize_{first}"]
    seconds["share"] = {k: seconds[k] / seconds["total"] for k in
                        ("hull", "photo", f"constraints_{first}", f"optimize_{first}")}
    return _record("convex", dev, grid, views, seconds, runs=runs,
                   photo=pm.stats | {"ray_strides": sorted(set(pm.stats["ray_strides"]))},
                   baseline={"paper_table1_seconds": {"iterative": [7, 125], "euclidean": [20, 492],
                                                      "note": "Tesla C1060, 15-20 M voxels, photo-consistency excluded"}})


def epsilon_p(full: np.ndarray, part: np.ndarray) -> float:
    """(20): the relative deviation of a reconstruction from the one with every constraint."""
    full, part = np.asarray(full, bool), np.asarray(part, bool)
    return float(np.count_nonzero(full ^ part) / max(np.count_nonzero(full) + np.count_nonzero(part), 1))


def bench_fig10(views, resolution: int, device: str, *, fractions=(1.0, 0.5, 0.2, 0.04), seeds=(0, 1, 2),
                photo_options=None, convex_options=None) -> dict:
    """Fig. 10: epsilon_p against the fraction p of object constraints kept (random subsets),
    averaged over ``seeds``, for the default (the paper's scheme) and the relaxed minimum;
    every run shares one photo-consistency map."""
    from volrecon.methods.convex import solver as convex

    base = convex_options or convex.ConvexOptions()
    dev, grid, hf, near, pm, _ = _convex_setup(views, resolution, device, photo_options)
    out = {}
    for name, fields in (("paper_scheme", base.__dict__), ("relaxed_minimum", {**base.__dict__, **RELAXED_MINIMUM})):
        def occupancy(p, seed):
            opts = convex.ConvexOptions(**{**fields, "constraint_fraction": p, "seed": seed})
            return convex.solve(convex.build_constraints(views, grid, hf.occupancy, dev, near, options=opts),
                                pm.rho, options=opts).occupancy

        full = occupancy(1.0, 0)
        eps = {}
        for p in fractions:
            runs = [epsilon_p(full, occupancy(p, s)) for s in (seeds if p < 1.0 else (0,))]
            eps[str(p)] = {"mean": float(np.mean(runs)), "runs": runs}
        out[name] = eps
    return {"method": "convex_fig10", "device": dev.description, "grid": list(grid.shape), "views": len(views),
            "image_size": views.image_sizes[0], "projection": base.projection, "epsilon_p": out,
            "commit": _commit(), "date": datetime.date.today().isoformat(),
            "baseline": {"paper": "epsilon below 0.02 with 4% of the constraints (sow, Fig. 10)"}}


def run_convex(devices=("auto",), resolutions=(128,), views: int = 36, size=(1024, 768), scene: str = "cup",
               fig10: bool = False) -> list[dict]:
    """The convex fusion's bench (``fig10``: the epsilon_p experiment instead) per device and resolution."""
    from volrecon.synthetic import make_scene

    records = []
    for device in devices:
        vs = make_scene(scene, views=views, size=size, device=device)
        for res in resolutions:
            if fig10:
                rec = bench_fig10(vs, res, device)
                for regime, eps in rec["epsilon_p"].items():
                    print(f"{rec['device']:<32} {res:>4}^3 {scene} ({regime}): epsilon_p "
                          + ", ".join(f"p={p} {e['mean']:.4f}" for p, e in eps.items()), flush=True)
            else:
                rec = bench_convex(vs, res, device)
                s = rec["seconds"]
                line = (f"{rec['device']:<32} {res:>4}^3 {len(vs)} views {size[0]}x{size[1]}: photo {s['photo']:.2f} s"
                        f" | hull {s['hull']:.3f} s")
                for proj, r in rec["runs"].items():
                    line += (f"\n    {proj}: constraints {s[f'constraints_{proj}']:.2f} s, optimize "
                             f"{s[f'optimize_{proj}']:.2f} s ({r['iterations']} it), gap {r['gap']:.2f}")
                    if "iou" in r:
                        line += (f", IoU {r['iou']:.3f} (hull {r['hull_iou']:.3f}), chamfer "
                                 f"{r['chamfer_voxels']:.2f} (hull {r['hull_chamfer_voxels']:.2f}) voxels")
                print(line, flush=True)
            rec["scene"] = scene
            records.append(rec)
    return records


def bench_space_carving(views, resolution: int, device: str, **options) -> dict:
    """One Space Carving run through ``reconstruct`` (kernels compiled beforehand on 16^3): its
    stages, the carving report, IoU, chamfer and colour error beside the visual hull's."""
    from volrecon.reconstruct import reconstruct

    reconstruct(views, method="space_carving", resolution=16, device=device, **options)
    hull_run = reconstruct(views, method="visual_hull", resolution=resolution, device=device, colors=False)
    run = reconstruct(views, method="space_carving", resolution=resolution, device=device, **options)
    r = run.report
    dev = resolve_device(device)
    grid = make_grid(views.box_to_world, resolution)
    hull_metrics = {k: hull_run.report["metrics"].get(k) for k in ("iou", "chamfer_voxels", "silhouette_iou_mean")}
    return _record("space_carving", dev, grid, views, r["seconds"], carved=r["carved"],
                   metrics={k: v for k, v in r["metrics"].items() if not k.endswith("per_view")},
                   options=options, baseline={"visual_hull": hull_metrics,
                                              "paper": "gargoyle: 51 M voxels, 16 views of 486x720, 250 min on an "
                                                       "SGI O2 R10000/175 MHz"})


def cubic_box(views):
    """``views`` with its box grown to a cube about its centre (its longest side), so that a
    resolution of N lays N^3 voxels, as the paper's gargoyle grid is."""
    m = views.box_to_world
    half = np.linalg.norm(m[:3, :3], axis=0).max()
    centre = m[:3, 3]
    return views.with_box((centre - half, centre + half))


def run_space_carving(devices=("auto",), resolutions=(128,), views: int = 36, size=(1024, 768), scene: str = "cup",
                      cube: bool = False, **options) -> list[dict]:
    """The Space Carving bench per device and resolution (``cube``: on a cubic box)."""
    from volrecon.synthetic import make_scene

    records = []
    for device in devices:
        vs = make_scene(scene, views=views, size=size, device=device)
        if cube:
            vs = cubic_box(vs)
        for res in resolutions:
            rec = bench_space_carving(vs, res, device, **options)
            s, c, m = rec["seconds"], rec["carved"], rec["metrics"]
            hull_m = rec["baseline"]["visual_hull"]
            print(f"{rec['device']:<32} {res:>4}^3 {scene} {len(vs)} views {size[0]}x{size[1]}: sweeps "
                  f"{s['sweeps']:.2f} s, total {s['total']:.2f} s, {c['rounds']} rounds, kept {c['kept_voxels']} of "
                  f"{c['start_voxels']}; IoU {m.get('iou', float('nan')):.3f} (hull {hull_m['iou'] or float('nan'):.3f}), "
                  f"colour error {m['colour_error_mean']:.4f}; peak device {rec['peak_memory_bytes']['device'] / 2**30:.2f} GiB",
                  flush=True)
            rec["scene"] = scene
            records.append(rec)
    return records


def bench_maxflow(views, resolution: int, device: str, *, engines=("bk", "push_relabel")) -> dict:
    """The convex height-field graph of one relief pass (the layout at ``resolution``), cut by each
    engine on the same graph: graph build, the engine's own build and the cut, and the flows."""
    from volrecon.methods.graph_cut import height_field as gc
    from volrecon.methods.graph_cut.maxflow import min_cut
    from volrecon.methods.graph_cut.surface_graph import height_field_graph

    dev = resolve_device(device)
    layout = gc.surface_layout(views, resolution)
    t0 = time.perf_counter()
    cons = gc.layout_consistency(views, layout, dev)
    terms, domain, _, _, run = gc.column_terms(cons, gc.GraphCutOptions())
    terms, _ = gc.crop_to_runs(terms, run)  # the graph a pass cuts
    consistency_s = time.perf_counter() - t0
    engines_out = {}
    for engine in engines:
        before = host_peak_bytes()
        t0 = time.perf_counter()
        graph = height_field_graph(terms)
        graph_s = time.perf_counter() - t0
        cut = min_cut(graph, engine=engine, device=dev)
        engines_out[engine] = {"graph_seconds": graph_s, **{f"{k}_seconds": v for k, v in cut.seconds.items()},
                               "build_and_cut_seconds": graph_s + sum(cut.seconds.values()), "flow": cut.flow,
                               "host_peak_bytes": host_peak_bytes(), "host_peak_rise_bytes": host_peak_bytes() - before,
                               "device_peak_bytes": device_peak_bytes(dev) if engine == "push_relabel" else 0,
                               "report": cut.report}
        del graph, cut
    shape = np.shape(terms.consistency)
    nodes = 5 * shape[0] * shape[1] * (shape[2] + 1)
    return {"method": "graph_cut_maxflow", "device": dev.description, "grid": list(shape), "layout": list(layout.shape),
            "views": len(views),
            "image_size": views.image_sizes[0], "seconds": {"consistency": consistency_s,
                                                            **{e: r["build_and_cut_seconds"] for e, r in engines_out.items()}},
            "voxels": int(np.prod(shape)), "nodes": nodes, "domain_columns": int(domain.sum()),
            "engines": engines_out, "commit": _commit(), "date": datetime.date.today().isoformat(),
            "peak_memory_bytes": {"host": host_peak_bytes(), "device": device_peak_bytes(dev)},
            "baseline": {"paper": "1-10 M voxels: about 15 min for the cut plus 5 min for consistency, 300-700 MB, "
                                  "Xeon 2.4 GHz"}}


def bench_graph_cut(views, resolution: int, device: str, **options) -> dict:
    """One graph_cut run through ``reconstruct`` (kernels compiled beforehand on 16 voxels)."""
    from volrecon.reconstruct import reconstruct

    try:  # compiles the kernels; so coarse a grid may find no consistent surface, which is fine here
        reconstruct(views, method="graph_cut", resolution=16, device=device, **options)
    except InputError:
        pass
    run = reconstruct(views, method="graph_cut", resolution=resolution, device=device, **options)
    r = run.report
    extra = {}
    if r["flow"]["formulation"] == "volumetric":
        hull_run = reconstruct(views, method="visual_hull", resolution=resolution, device=device, colors=False)
        extra["baseline"] = {"visual_hull": {k: hull_run.report["metrics"].get(k) for k in ("iou", "chamfer_voxels")}}
    flow = {k: v for k, v in r["flow"].items() if k != "passes"}
    flow["passes"] = [{k: v for k, v in p.items() if k != "cut_seconds"} for p in r["flow"].get("passes", [])]
    return _record("graph_cut", resolve_device(device), make_grid(views.box_to_world, resolution), views, r["seconds"],
                   flow=flow, metrics={k: v for k, v in r["metrics"].items() if not k.endswith("per_view")},
                   options=options, **extra)


def filling_relief(views: int, size, device: str):
    """sample:relief zoomed in: the surface a face, a wall or a terrain would be, with no silhouette.

    The cameras keep their poses; the focal length is 4 image widths (the sample's 1.6), so each
    view sees 0.3-0.4 of the relief's 1.2 width and 96-100 % of its pixels are relief. Every mask
    is all object, and the box is the central 0.8 x 0.8, which every view sees most of."""
    from volrecon.synthetic import make_scene

    vs = make_scene("relief", views=views, size=size, device=device, focal_scale=4.0)
    vs = dataclasses.replace(vs, masks=[np.full_like(m, OBJECT) for m in vs.masks])
    return vs.with_box(((-0.4, -0.4, -0.3), (0.4, 0.4, 0.2)))


def run_graph_cut(devices=("auto",), resolutions=(64,), views: int = 12, size=(320, 240), scene: str = "relief",
                  camera_counts=(), maxflow_resolution: int | None = None, filling: bool = False) -> list[dict]:
    """The graph-cut bench: quality per resolution, the camera-count study (Fig. 15), and both
    max-flow engines on one relief graph. ``filling``: :func:`filling_relief` instead of ``scene``."""
    from volrecon.synthetic import make_scene

    records = []
    for device in devices:
        counts = list(camera_counts) or [views]
        for n in counts:
            vs = filling_relief(n, size, device) if filling else make_scene(scene, views=n, size=size, device=device)
            for res in resolutions:
                rec = bench_graph_cut(vs, res, device)
                m, s = rec["metrics"], rec["seconds"]
                quality = (f"depth error at {m.get('depth_reference_view')}: median {m.get('depth_median_pixels', float('nan')):.3f} px, "
                           f"RMS {m.get('depth_rms_pixels', float('nan')):.2f} px, coverage {m.get('depth_coverage', 0):.2f}"
                           if "depth_rms_pixels" in m else
                           f"IoU {m.get('iou', float('nan')):.3f} (hull {rec.get('baseline', {}).get('visual_hull', {}).get('iou') or float('nan'):.3f})")
                print(f"{rec['device']:<32} {res:>4} {scene} {n} views {size[0]}x{size[1]}: cut stage {s.get('cut', 0):.2f} s, "
                      f"total {s['total']:.2f} s; {quality}", flush=True)
                rec["scene"] = scene + (" (filling the views, no silhouettes)" if filling else "")
                records.append(rec)
        if maxflow_resolution:
            vs = make_scene(scene, views=views, size=size, device=device)
            rec = bench_maxflow(vs, maxflow_resolution, device,
                                engines=("bk", "push_relabel") if resolve_device(device).is_cuda else ("bk",))
            line = ", ".join(f"{e} {r['build_and_cut_seconds']:.2f} s (flow {r['flow']:.6g})" for e, r in rec["engines"].items())
            print(f"{rec['device']:<32} maxflow on {rec['grid']} ({rec['voxels'] / 1e6:.1f} M voxels, {rec['nodes'] / 1e6:.1f} M "
                  f"nodes): consistency {rec['seconds']['consistency']:.2f} s; build + cut: {line}", flush=True)
            records.append(rec)
    return records


def run_whole(devices=("auto",), resolutions=(128,), views: int = 36, size=(1024, 768), scene: str = "sphere",
              methods=("visual_hull",), repeats: int = 3, baselines: bool = True,
              photo_search: str | None = None) -> list[dict]:
    """What a user waits for: the whole ``reconstruct`` (views to mesh, colours and report) of each
    method, with the views' device copies dropped before each run so that uploads count, and on the
    CPU Open3D's ``carve_silhouette`` on the same masks and grid after each hull run. The record
    keeps the run of median total; the ratio is of the two medians. The report's ``total`` leaves
    out the comparison with the scene's known shape (bench-only).

    ``photo_search``: the photo stage's depth search for every method that has one, in place of
    the device's default ("rays" or "sweep": an A/B of the two on one card; Space Carving's free
    space takes no search option of its own)."""
    import volrecon as vr
    from volrecon import photo
    from volrecon.synthetic import make_scene

    if photo_search is not None:
        if photo_search not in photo.SEARCHES:
            raise ValueError(f"photo_search must be one of {photo.SEARCHES}, got {photo_search!r}")
        default_search = photo.search_for
        photo.search_for = lambda options, device: photo_search if options.search == "auto" else \
            default_search(options, device)
        try:
            return run_whole(devices=devices, resolutions=resolutions, views=views, size=size, scene=scene,
                             methods=methods, repeats=repeats, baselines=baselines)
        finally:
            photo.search_for = default_search

    records = []
    for device in devices:
        vs = make_scene(scene, views=views, size=size, device=device)
        for res in resolutions:
            grid = make_grid(vs.box_to_world, res)
            for method in methods:
                vs._cache.clear()
                # Compiles or loads the kernels: a coarse grid runs the same ones in a fraction of the time.
                vr.reconstruct(vs, method=method, resolution=min(res, 32), device=device)
                dev = resolve_device(device)
                beside = baselines and method == "visual_hull" and not dev.is_cuda
                runs, o3d_runs = [], []
                # On the CPU Open3D runs after each of ours: this machine's speed drifts over a
                # minute, and the ratio is of the medians of runs taken in turn.
                for _ in range(repeats if method == "visual_hull" else 1):
                    vs._cache.clear()
                    runs.append(vr.reconstruct(vs, method=method, resolution=res, device=device).report)
                    if beside:
                        o3d_runs.append(open3d_carve_seconds(vs, grid))
                totals = [r["seconds"]["total"] for r in runs]
                median = sorted(runs, key=lambda r: r["seconds"]["total"])[len(runs) // 2]
                rec = _record(method, dev, grid, vs, median["seconds"], scene=scene, metrics=median["metrics"],
                              totals=totals)
                rec["peak_memory_bytes"] = median["peak_memory_bytes"]
                if method != "visual_hull":
                    rec["photo_search"] = photo.search_for(photo.PhotoOptions(), dev)
                if beside:
                    o3d = None if o3d_runs[0] is None else float(np.median(o3d_runs))
                    rec["baseline"] = ({"open3d_carve_silhouette_seconds": o3d, "open3d_seconds_each": o3d_runs,
                                        "open3d_ratio": o3d / float(np.median(totals))}
                                       if o3d is not None else {"open3d": "not installed"})
                records.append(rec)
                line = f"{rec['device']:<24} {method:<14} {res:>4}^3 {len(vs)} views {size[0]}x{size[1]}: total " \
                       f"{median['seconds']['total']:.3f} s (median of {len(runs)}: " + ", ".join(
                           f"{k} {v:.3f}" for k, v in median["seconds"].items() if k != "total") + ")"
                if rec.get("baseline", {}).get("open3d_ratio"):
                    line += f" | Open3D {rec['baseline']['open3d_carve_silhouette_seconds']:.3f} s " \
                            f"({rec['baseline']['open3d_ratio']:.2f}x)"
                print(line, flush=True)
    return records
