"""Command line: ``python -m volrecon reconstruct ...`` (benchmarks: ``python3.11 dev.py bench``, from the repository)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _reconstruct(args) -> int:
    import volrecon as vr
    from volrecon import mesh, metrics
    from volrecon.grid import make_grid
    from volrecon.formats import check_writable
    from volrecon.options import options_given

    check_writable(args.out, "mesh")
    check_writable(args.report, "report")
    if args.out and Path(args.out).suffix.lower() == ".obj" and args.texture is None:
        raise vr.InputError(f"{args.out}: an OBJ is written with its texture; ask for one (--texture 4096)")
    method = vr.get_method(args.method)
    given = options_given(args, method.name, method.Options.specs())
    if args.projection is not None and method.name == "convex":
        given.setdefault("projection", args.projection)
    options = vr.method_options(method, **given)
    views = vr.load_views(args.input)
    good = getattr(views, "good_views", None)

    def progress(fraction, stage):
        if not args.quiet:
            print(f"  {fraction * 100:5.1f}%  {stage}", file=sys.stderr, flush=True)

    res = vr.reconstruct(views, method=method.name, resolution=args.resolution, device=args.device,
                         progress=progress, metrics_views=good, options=options, keep_pieces=args.keep_pieces,
                         faces=args.faces, max_error_voxels=args.max_error_voxels, texture=args.texture)
    if args.gt:
        gv, gf = mesh.read_ply(args.gt)
        grid = make_grid(views.box_to_world, args.resolution)
        m = res.report["metrics"]
        m["iou"] = metrics.occupancy_iou(res.occupancy, metrics.occupancy_from_mesh(gv, gf, grid))
        m["chamfer_voxels"] = metrics.chamfer_voxels(res.vertices, res.faces, gv, gf, grid.voxel_size)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        write_mesh(args.out, res)
        print(f"mesh: {args.out}")
    if args.report:
        Path(args.report).parent.mkdir(parents=True, exist_ok=True)
        Path(args.report).write_text(json.dumps(res.report, indent=1))
        print(f"report: {args.report}")
    m = res.report["metrics"]
    summary = {k: m[k] for k in ("silhouette_iou_min", "silhouette_iou_mean", "iou", "chamfer_voxels") if k in m}
    print(json.dumps({"device": res.report["device"], "grid": res.report["grid"],
                      "seconds": round(res.report["seconds"]["total"], 3), **summary}))
    for warning in res.report.get("warnings", ()):
        print(f"volrecon: warning: {warning}", file=sys.stderr)
    # 3: the run finished, but the result disagrees with some views (the input is likely wrong).
    return 3 if res.report.get("suspect_views") else 0


def write_mesh(path, res) -> None:
    """The result's mesh by the file's suffix: .ply (vertex colours), .glb (the texture, or the
    vertex colours), .obj (with its .mtl and .png: needs the texture)."""
    from volrecon import mesh
    from volrecon.formats import gltf

    suffix = Path(path).suffix.lower()
    if suffix == ".glb":
        gltf.write_glb(path, res.vertices, res.faces, colors=res.colors, uvs=res.uvs, texture=res.texture)
    elif suffix == ".obj":
        gltf.write_obj(path, res.vertices, res.faces, uvs=res.uvs, texture=res.texture)
    else:
        mesh.write_ply(path, res.vertices, res.faces, res.colors)


def _sequence(args) -> int:
    import volrecon as vr
    from volrecon.options import options_given

    method = vr.get_method(args.method)
    given = options_given(args, method.name, method.Options.specs())
    client = None
    if args.scheduler:
        from distributed import Client

        client = Client(args.scheduler)

    def progress(entry):
        if not args.quiet:
            detail = entry.get("error") or (f"{entry['seconds']:.2f} s, {entry['faces']} faces" if "seconds" in entry
                                            else "already written")
            print(f"  frame {entry['frame']}: {entry['status']} ({detail})", file=sys.stderr, flush=True)

    try:
        doc = vr.reconstruct_sequence(args.sequence, out=args.out, client=client, workers=args.workers,
                                      method=method.name, resolution=args.resolution, device=args.device,
                                      box=args.box, options=given, progress=progress)
    except KeyboardInterrupt:
        print("volrecon: stopped; the frames written so far are complete, and a second run goes on from them",
              file=sys.stderr)
        return 130
    finally:
        if client is not None:
            client.close()
    counts = {s: sum(1 for f in doc["frames"] if f["status"] == s) for s in ("done", "skipped", "failed")}
    print(json.dumps({"engine": doc["engine"], "scheduler": doc["scheduler"], **counts,
                      "sequence": str(Path(args.out) / "sequence.json")}))
    return 4 if counts["failed"] else 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="volrecon", description="Volumetric reconstruction from calibrated views")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("reconstruct", help="reconstruct a mesh from a view set")
    r.add_argument("input", help="a views folder or camera file: views.json, Middlebury, COLMAP (text or binary), "
                   "transforms.json, IDR/NeuS cameras.npz, Meshroom cameras.sfm, Metashape cameras.xml, Bundler "
                   "bundle.out; or sample:NAME")
    r.add_argument("--method", default="visual_hull")
    r.add_argument("--projection", default=None, choices=["euclidean", "iterative"],
                   help="convex: how the silhouette constraints are kept (as --convex-projection)")
    r.add_argument("--resolution", type=int, default=128)
    r.add_argument("--device", default="auto")
    r.add_argument("--out", help="mesh to write: .ply, .glb (glTF) or .obj (with .mtl and .png; needs --texture)")
    r.add_argument("--report", help="report .json to write")
    r.add_argument("--gt", help="ground-truth mesh .ply for IoU and chamfer")
    r.add_argument("--keep-pieces", action="store_true",
                   help="keep the result's pieces that fewer than half the views see (dropped otherwise)")
    r.add_argument("--faces", type=int, help="decimate the mesh to about this many faces")
    r.add_argument("--max-error", type=float, dest="max_error_voxels",
                   help="or to the fewest faces within this surface error of the full mesh (voxels, 95th percentile)")
    r.add_argument("--texture", type=int, help="bake a texture of this many texels a side (256-8192) from the photos")
    r.add_argument("--quiet", action="store_true")
    from volrecon.methods import methods
    from volrecon.options import add_option_flags

    add_option_flags(r, methods())
    q = sub.add_parser("sequence", help="reconstruct every frame of a sequence on a Dask cluster")
    q.add_argument("sequence", help="a folder of frames, each a views folder of any camera format (or frames/<id>/ beside one camera model)")
    q.add_argument("--out", required=True, help="folder for <frame>.ply, <frame>.json and sequence.json")
    q.add_argument("--method", default="visual_hull")
    q.add_argument("--resolution", type=int, default=128)
    q.add_argument("--device", default="auto")
    q.add_argument("--box", default="views", choices=["views", "auto", "union"],
                   help="each frame's own box, an automatic box per frame, or one box around every frame")
    q.add_argument("--workers", type=int, default=2, help="workers of the local cluster (without --scheduler)")
    q.add_argument("--scheduler", help="address of a running Dask scheduler (tcp://host:8786) to run the frames on")
    q.add_argument("--quiet", action="store_true")
    add_option_flags(q, methods())
    args = p.parse_args(argv)
    from volrecon.errors import EmptyResult, InputError

    try:
        if args.command == "sequence":
            return _sequence(args)
        return _reconstruct(args)
    except InputError as exc:
        print(f"volrecon: error: {exc}", file=sys.stderr)
        return 3 if isinstance(exc, EmptyResult) else 2


if __name__ == "__main__":
    sys.exit(main())
