"""Headless runs: ``blender -b scene.blend --command volrecon ...`` and ``python -m addon ...`` (pip bpy)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import bpy

import volrecon as vr
from volrecon.mesh import write_ply
from volrecon.options import add_option_flags, options_given

from . import scene_io


# The run finished, but the result disagrees with some views: the input is likely wrong.
EXIT_SUSPECT_VIEWS = 3
SOURCES = ["RENDER", "FOLDER", "BACKGROUND", "FOOTAGE"]
MASK_MODES = ["ALPHA", "MASK_FILE", "THRESHOLD", "CHROMA", "DATABLOCK"]


def parser() -> argparse.ArgumentParser:
    """Every flag defaults to "not given": the .blend's saved settings fill in the rest."""
    p = argparse.ArgumentParser(prog="volrecon", description="Reconstruct a mesh from a .blend's cameras, with the "
                                "method and settings saved in it unless a flag says otherwise")
    p.add_argument("blend", nargs="?", help=".blend to open (default: the one Blender has open)")
    p.add_argument("--method", default=None, choices=list(vr.methods()), help="default: the .blend's")
    p.add_argument("--formulation", default=None, choices=["auto", "height_field", "volumetric"],
                   help="graph_cut: as --graph-cut-formulation")
    p.add_argument("--reference-cameras", default=None,
                   help="graph_cut: two camera names, comma-separated (as --graph-cut-reference-cameras)")
    p.add_argument("--projection", default=None, choices=["euclidean", "iterative"],
                   help="convex: as --convex-projection")
    p.add_argument("--resolution", type=int, default=None)
    p.add_argument("--device", default=None)
    p.add_argument("--keep-pieces", action="store_true", default=None,
                   help="keep the pieces fewer than half the views see (default: the .blend's setting, else dropped)")
    p.add_argument("--source", choices=SOURCES, default=None)
    p.add_argument("--folder", default=None)
    p.add_argument("--frame-step", type=int, default=None, help="FOOTAGE: every k-th frame of the scene's range is a view")
    p.add_argument("--mask-mode", choices=MASK_MODES, default=None)
    p.add_argument("--mask", help="DATABLOCK masks: the Mask datablock's name")
    p.add_argument("--box", help="name of the box object")
    p.add_argument("--faces", type=int, help="decimate the mesh to about this many faces (0 keeps them all)")
    p.add_argument("--texture", type=int, help="bake a texture of this many texels a side (0: vertex colours only)")
    p.add_argument("--import-cameras", "--import-colmap", dest="import_cameras", metavar="PATH",
                   help="first import the cameras of this calibration folder or camera file (COLMAP, transforms.json, "
                        "cameras.npz, cameras.sfm, cameras.xml, bundle.out, *_par.txt) with their photos as camera "
                        "backgrounds (use --source BACKGROUND)")
    p.add_argument("--save", help="write the .blend with the result here")
    p.add_argument("--ply", help="write the mesh here")
    p.add_argument("--report", help="write the report here")
    add_option_flags(p, vr.methods())
    return p


def options_of(scene, args) -> scene_io.Options:
    """The run's settings: the scene's saved ones (when the add-on's settings are on it), each
    flag given replacing its own."""
    settings = getattr(scene, "volrecon", None)
    base = scene_io.Options.from_settings(settings) if settings is not None else scene_io.Options()
    changes = {}
    for flag, field_name in (("resolution", "resolution"), ("device", "device"), ("source", "source"),
                             ("folder", "folder"), ("frame_step", "frame_step"), ("mask_mode", "mask_mode"),
                             ("mask", "mask_datablock"), ("box", "box"), ("keep_pieces", "keep_pieces"), ("faces", "faces"),
                             ("texture", "texture")):
        if getattr(args, flag) is not None:
            changes[field_name] = getattr(args, flag)
    method = args.method or base.method
    values = dict(base.method_options) if method == base.method else {}
    legacy = {"graph_cut": {"formulation": args.formulation}, "convex": {"projection": args.projection}}
    if args.reference_cameras:
        legacy["graph_cut"]["reference_cameras"] = tuple(n.strip() for n in args.reference_cameras.split(","))
    values.update({k: v for k, v in legacy.get(method, {}).items() if v is not None})
    values.update(options_given(args, method, vr.methods()[method].Options.specs()))
    return dataclasses.replace(base, method=method, method_options=values, **changes)


def run(argv) -> int:
    args = parser().parse_args(argv)
    if args.blend:
        blend = Path(args.blend).expanduser().resolve()
        if not blend.is_file():
            print(f"volrecon: error: the .blend {blend} does not exist", file=sys.stderr)
            return 2
        try:
            bpy.ops.wm.open_mainfile(filepath=str(blend))
        except RuntimeError as exc:
            print(f"volrecon: error: cannot open {blend}: {str(exc).strip()}", file=sys.stderr)
            return 2
    from volrecon.formats import check_writable

    try:  # refuse outputs that cannot be written before any work
        for path, what in ((args.ply, "mesh"), (args.report, "report"), (args.save, ".blend")):
            check_writable(path, what)
    except vr.InputError as exc:
        print(f"volrecon: error: {exc}", file=sys.stderr)
        return 2
    scene = bpy.context.scene
    try:
        if args.import_cameras:
            scene_io.import_camera_model(scene, Path(args.import_cameras).expanduser().resolve())
        options = options_of(scene, args)  # checked, with the cameras, before any pixel is read
        result = scene_io.solve_scene(scene, options)
    except vr.InputError as exc:
        print(f"volrecon: error: {exc}", file=sys.stderr)
        return EXIT_SUSPECT_VIEWS if isinstance(exc, vr.EmptyResult) else 2
    obj, report = scene_io.place_result(scene, result, voxels=options.voxels), result.report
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
    print(f"{obj.name}: {report['method']}, {report['mesh']['faces']} faces, silhouette IoU min "
          f"{m['silhouette_iou_min']:.4f}, {report['seconds']['total']:.2f} s on {report['device']}")
    for warning in report.get("warnings", ()):
        print(f"volrecon: warning: {warning}", file=sys.stderr)
    return EXIT_SUSPECT_VIEWS if report.get("suspect_views") else 0


def cli_command(argv) -> int:
    return run(argv)
