"""Benchmarks, from the repository: ``python3.11 dev.py bench ...`` (``python -m bench``).

They stay outside the shipped package: a user's install needs none of this, and the records in
``bench/results/`` are this repository's.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from . import suites


def _bench(args) -> int:

    if args.device == "all":
        from volrecon.device import available_devices

        devices = available_devices()
    else:
        devices = [d.strip() for d in args.device.split(",")]
    size = tuple(int(x) for x in args.size.lower().split("x"))
    resolutions = [int(r) for r in args.resolutions.split(",")]
    if args.peer:
        if args.peer != "torchhull":
            raise SystemExit(f"bench --peer must be torchhull, got {args.peer!r}")
        from . import peer_torchhull

        records = peer_torchhull.run(scenes=(args.scene or "cup,sphere").split(","),
                                     levels=[int(x) for x in args.levels.split(",")], views=args.views, size=size,
                                     device=devices[0] if devices[0] not in ("all", "auto") else "cuda:0",
                                     repeats=args.repeats)
    elif args.method == "whole":
        records = suites.run_whole(devices=devices, resolutions=resolutions, views=args.views, size=size,
                                   scene=args.scene or "sphere", methods=(args.methods or "visual_hull").split(","),
                                   repeats=args.repeats, baselines=not args.no_baselines,
                                   photo_search=args.photo_search)
    elif args.method == "memory":
        from . import memory

        records = memory.run_memory(devices=devices, cases=memory.FIT_CASES if args.fit else
                                    memory.SIZE_CASES if args.sizes else None,
                                    methods=args.methods.split(",") if args.methods else None)
        if args.fit:
            measured = [r for r in records if "error" not in r]
            memory.fit([r for r in measured if r["device"] == "cpu"], "host")
            cuda = [r for r in measured if r["device"] != "cpu"]
            if cuda:
                memory.fit(cuda, "host")
                memory.fit(cuda, "device")
    elif args.method == "visual_hull":
        records = suites.run(devices=devices, resolutions=resolutions, views=args.views, size=size,
                            scene=args.scene or "sphere", repeats=args.repeats, baselines=not args.no_baselines)
    elif args.method in ("convex", "fig10"):
        records = suites.run_convex(devices=devices, resolutions=resolutions, views=args.views, size=size,
                                   scene=args.scene or "cup", fig10=args.method == "fig10")
    elif args.method == "space_carving":
        options = {} if args.threshold is None else {"threshold": args.threshold}
        records = suites.run_space_carving(devices=devices, resolutions=resolutions, views=args.views, size=size,
                                          scene=args.scene or "cup", cube=args.cube, **options)
    elif args.method == "graph_cut":
        counts = [int(c) for c in args.camera_counts.split(",")] if args.camera_counts else []
        records = suites.run_graph_cut(devices=devices, resolutions=resolutions, views=args.views, size=size,
                                      scene=args.scene or "relief", camera_counts=counts,
                                      maxflow_resolution=args.maxflow_resolution, filling=args.filling)
    else:
        raise SystemExit(f"bench --method must be visual_hull, convex, fig10, space_carving, graph_cut, memory or whole, "
                         f"got {args.method!r}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(records, indent=1))
        print(f"bench records: {args.json}")
    return 0


def main(argv=None) -> int:
    b = argparse.ArgumentParser(prog="dev.py bench", description="time the solver stages")
    b.add_argument("--device", default="all", help="'all' (every device present) or a list, e.g. cpu,cuda:0")
    b.add_argument("--json", help="write the bench records here")
    b.add_argument("--resolutions", default="128,256")
    b.add_argument("--views", type=int, default=36)
    b.add_argument("--size", default="1024x768")
    b.add_argument("--scene", default=None, help="synthetic scene (default: sphere; cup for convex and space_carving)")
    b.add_argument("--method", default="visual_hull",
                   help="visual_hull, convex, fig10 (epsilon_p vs p), space_carving, graph_cut, memory (estimate vs peak) "
                        "or whole (the whole reconstruct of --methods)")
    b.add_argument("--camera-counts", default=None, help="graph_cut: view counts to compare, e.g. 5,10,20 (Fig. 15)")
    b.add_argument("--maxflow-resolution", type=int, default=None,
                   help="graph_cut: also cut one relief graph at this layout resolution with each engine")
    b.add_argument("--filling", action="store_true",
                   help="graph_cut: the relief zoomed in until it fills every view, and no silhouettes (masks all object)")
    b.add_argument("--cube", action="store_true",
                   help="space_carving: grow the box to a cube, so --resolutions N lays N^3 voxels")
    b.add_argument("--threshold", type=float, default=None, help="space_carving: the colour threshold")
    b.add_argument("--sizes", action="store_true",
                   help="memory: each method's peaks at 256^3 and 512^3 on the whole-run benches' views (README table)")
    b.add_argument("--fit", action="store_true",
                   help="memory: run the fitting cases and print the memory model's coefficients")
    b.add_argument("--methods", default=None,
                   help="--method whole: the methods to run end to end, e.g. visual_hull,convex,space_carving,graph_cut "
                        "(default visual_hull); --method memory: only these methods' cases (default all)")
    b.add_argument("--peer", default=None,
                   help="torchhull: the hull with its mesh beside torchhull's on the same GPU (scenes from --scene, "
                        "default cup,sphere; octree levels from --levels)")
    b.add_argument("--levels", default="8,9,10,11", help="--peer: octree levels, 2^level voxels a side")
    b.add_argument("--repeats", type=int, default=5)
    b.add_argument("--photo-search", default=None,
                   help="--method whole: the photo stage's depth search (rays or sweep) in place of the device's default")
    b.add_argument("--no-baselines", action="store_true")
    args = b.parse_args(argv)
    from volrecon.errors import InputError

    try:
        return _bench(args)
    except InputError as exc:
        print(f"bench: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
