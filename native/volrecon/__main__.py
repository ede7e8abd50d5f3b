"""Command line: ``python -m volrecon reconstruct ...`` and ``python -m volrecon bench ...``."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _reconstruct(args) -> int:
    import volrecon as vr
    from volrecon import mesh, metrics
    from volrecon.grid import make_grid
    from volrecon.loaders import check_writable

    check_writable(args.out, "mesh")
    check_writable(args.report, "report")
    views = vr.load_views(args.input)
    good = getattr(views, "good_views", None)

    def progress(fraction, stage):
        if not args.quiet:
            print(f"  {fraction * 100:5.1f}%  {stage}", file=sys.stderr, flush=True)

    options = {"projection": args.projection} if args.method == "convex" else {}
    res = vr.reconstruct(views, method=args.method, resolution=args.resolution, device=args.device,
                         progress=progress, metrics_views=good, **options)
    if args.gt:
        gv, gf = mesh.read_ply(args.gt)
        grid = make_grid(views.box_to_world, args.resolution)
        m = res.report["metrics"]
        m["iou"] = metrics.occupancy_iou(res.occupancy, metrics.occupancy_from_mesh(gv, gf, grid))
        m["chamfer_voxels"] = metrics.chamfer_voxels(res.vertices, res.faces, gv, gf, grid.voxel_size)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        mesh.write_ply(args.out, res.vertices, res.faces, res.colors)
        print(f"mesh: {args.out}")
    if args.report:
        Path(args.report).parent.mkdir(parents=True, exist_ok=True)
        Path(args.report).write_text(json.dumps(res.report, indent=1))
        print(f"report: {args.report}")
    m = res.report["metrics"]
    summary = {k: m[k] for k in ("silhouette_iou_min", "silhouette_iou_mean", "iou", "chamfer_voxels") if k in m}
    print(json.dumps({"device": res.report["device"], "grid": res.report["grid"],
                      "seconds": round(res.report["seconds"]["total"], 3), **summary}))
    return 0


def _bench(args) -> int:
    from volrecon import bench

    if args.device == "all":
        from volrecon.device import available_devices

        devices = available_devices()
    else:
        devices = [d.strip() for d in args.device.split(",")]
    size = tuple(int(x) for x in args.size.lower().split("x"))
    resolutions = [int(r) for r in args.resolutions.split(",")]
    if args.method == "visual_hull":
        records = bench.run(devices=devices, resolutions=resolutions, views=args.views, size=size,
                            scene=args.scene or "sphere", repeats=args.repeats, baselines=not args.no_baselines)
    elif args.method in ("convex", "fig10"):
        records = bench.run_convex(devices=devices, resolutions=resolutions, views=args.views, size=size,
                                   scene=args.scene or "cup", fig10=args.method == "fig10")
    elif args.method == "space_carving":
        options = {} if args.threshold is None else {"threshold": args.threshold}
        records = bench.run_space_carving(devices=devices, resolutions=resolutions, views=args.views, size=size,
                                          scene=args.scene or "cup", cube=args.cube, **options)
    elif args.method == "graph_cut":
        counts = [int(c) for c in args.camera_counts.split(",")] if args.camera_counts else []
        records = bench.run_graph_cut(devices=devices, resolutions=resolutions, views=args.views, size=size,
                                      scene=args.scene or "relief", camera_counts=counts,
                                      maxflow_resolution=args.maxflow_resolution)
    else:
        raise SystemExit(f"bench --method must be visual_hull, convex, fig10, space_carving or graph_cut, "
                         f"got {args.method!r}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(records, indent=1))
        print(f"bench records: {args.json}")
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="volrecon", description="Volumetric reconstruction from calibrated views")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("reconstruct", help="reconstruct a mesh from a view set")
    r.add_argument("input", help="view-set folder (views.json), Middlebury folder, COLMAP model or sample:NAME")
    r.add_argument("--method", default="visual_hull")
    r.add_argument("--projection", default="euclidean", choices=["euclidean", "iterative"],
                   help="convex: how the silhouette constraints are kept")
    r.add_argument("--resolution", type=int, default=128)
    r.add_argument("--device", default="auto")
    r.add_argument("--out", help="mesh .ply to write")
    r.add_argument("--report", help="report .json to write")
    r.add_argument("--gt", help="ground-truth mesh .ply for IoU and chamfer")
    r.add_argument("--quiet", action="store_true")
    b = sub.add_parser("bench", help="time the solver stages")
    b.add_argument("--device", default="all", help="'all' (every device present) or a list, e.g. cpu,cuda:0")
    b.add_argument("--json", help="write the bench records here")
    b.add_argument("--resolutions", default="128,256")
    b.add_argument("--views", type=int, default=36)
    b.add_argument("--size", default="1024x768")
    b.add_argument("--scene", default=None, help="synthetic scene (default: sphere; cup for convex and space_carving)")
    b.add_argument("--method", default="visual_hull",
                   help="visual_hull, convex, fig10 (epsilon_p vs p), space_carving or graph_cut")
    b.add_argument("--camera-counts", default=None, help="graph_cut: view counts to compare, e.g. 5,10,20 (Fig. 15)")
    b.add_argument("--maxflow-resolution", type=int, default=None,
                   help="graph_cut: also cut one relief graph at this layout resolution with each engine")
    b.add_argument("--cube", action="store_true",
                   help="space_carving: grow the box to a cube, so --resolutions N lays N^3 voxels")
    b.add_argument("--threshold", type=float, default=None, help="space_carving: the colour threshold")
    b.add_argument("--repeats", type=int, default=5)
    b.add_argument("--no-baselines", action="store_true")
    args = p.parse_args(argv)
    from volrecon.errors import InputError

    try:
        return _reconstruct(args) if args.command == "reconstruct" else _bench(args)
    except InputError as exc:
        print(f"volrecon: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
