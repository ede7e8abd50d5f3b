"""Headless runs: ``blender -b scene.blend --command volrecon ...`` and ``python -m addon ...`` (pip bpy)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import bpy

import volrecon as vr
from volrecon.mesh import write_ply

from . import scene_io


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="volrecon", description="Reconstruct a mesh from a .blend's cameras")
    p.add_argument("blend", nargs="?", help=".blend to open (default: the one Blender has open)")
    p.add_argument("--method", default="visual_hull", choices=["visual_hull", "convex", "space_carving", "graph_cut"])
    p.add_argument("--formulation", default="auto", choices=["auto", "height_field", "volumetric"],
                   help="graph_cut: open height field (cameras on one side) or closed volumetric surface")
    p.add_argument("--reference-cameras", default=None,
                   help="graph_cut: two camera names, comma-separated, that set the layout (default: the farthest pair)")
    p.add_argument("--projection", default="euclidean", choices=["euclidean", "iterative"],
                   help="convex: how the silhouette constraints are kept")
    p.add_argument("--resolution", type=int, default=128)
    p.add_argument("--device", default="auto")
    p.add_argument("--source", choices=["RENDER", "FOLDER", "BACKGROUND", "FOOTAGE"], default="RENDER")
    p.add_argument("--folder", default="")
    p.add_argument("--frame-step", type=int, default=1, help="FOOTAGE: every k-th frame of the scene's range is a view")
    p.add_argument("--mask-mode", choices=["ALPHA", "MASK_FILE", "THRESHOLD", "CHROMA", "DATABLOCK"], default="ALPHA")
    p.add_argument("--mask", help="DATABLOCK masks: the Mask datablock's name")
    p.add_argument("--box", help="name of the box object")
    p.add_argument("--import-colmap", metavar="DIR",
                   help="first import this COLMAP text model's cameras with their photos (use --source BACKGROUND)")
    p.add_argument("--save", help="write the .blend with the result here")
    p.add_argument("--ply", help="write the mesh here")
    p.add_argument("--report", help="write the report here")
    return p


def run(argv) -> int:
    args = parser().parse_args(argv)
    if args.blend:
        bpy.ops.wm.open_mainfile(filepath=str(Path(args.blend).resolve()))
    from volrecon.loaders import check_writable

    try:  # refuse outputs that cannot be written before any work
        for path, what in ((args.ply, "mesh"), (args.report, "report"), (args.save, ".blend")):
            check_writable(path, what)
    except vr.InputError as exc:
        print(f"volrecon: error: {exc}", file=sys.stderr)
        return 2
    scene = bpy.context.scene
    if args.import_colmap:
        try:
            scene_io.import_colmap(scene, args.import_colmap)
        except vr.InputError as exc:
            print(f"volrecon: error: {exc}", file=sys.stderr)
            return 2
    settings = getattr(scene, "volrecon", None)
    box = args.box or (settings.box.name if settings is not None and settings.box else None)
    reference = None
    if args.reference_cameras:
        reference = tuple(n.strip() for n in args.reference_cameras.split(","))
        if len(reference) != 2:
            print(f"volrecon: error: --reference-cameras needs two camera names, got {args.reference_cameras!r}",
                  file=sys.stderr)
            return 2
    options = scene_io.Options(method=args.method, projection=args.projection, resolution=args.resolution, device=args.device,
                               source=args.source, folder=args.folder, mask_mode=args.mask_mode, box=box,
                               graph_cut_formulation=args.formulation, reference_cameras=reference,
                               frame_step=args.frame_step, mask_datablock=args.mask)
    try:
        result = scene_io.solve_scene(scene, options)
    except vr.InputError as exc:
        print(f"volrecon: error: {exc}", file=sys.stderr)
        return 2
    obj, report = scene_io.place_result(scene, result), result.report
    if args.ply:
        write_ply(args.ply, result.vertices, result.faces, result.colors)
        print(f"mesh: {Path(args.ply).resolve()}")
    if args.report:
        Path(args.report).write_text(json.dumps(report, indent=1))
        print(f"report: {Path(args.report).resolve()}")
    if args.save:
        bpy.ops.wm.save_as_mainfile(filepath=str(Path(args.save).resolve()), copy=True)
        print(f"blend: {Path(args.save).resolve()}")
    m = report["metrics"]
    print(f"{obj.name}: {report['mesh']['faces']} faces, silhouette IoU min {m['silhouette_iou_min']:.4f}, "
          f"{report['seconds']['total']:.2f} s on {report['device']}")
    return 0


def cli_command(argv) -> int:
    return run(argv)
