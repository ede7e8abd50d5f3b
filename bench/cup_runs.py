"""The issue-15 runs on sample:cup (36 views of 400x300) and the convex-scene check, each method at
the given resolutions on one device: IoU against the analytic cup, pieces, the whole run's time.

    python3 -m bench.cup_runs --device cuda:0 --resolutions 128,256 --json out.json
"""

from __future__ import annotations

import argparse
import json
import time

import volrecon as vr
from volrecon.synthetic import make_scene


def main(argv=None) -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--device", default="auto")
    parser.add_argument("--resolutions", default="128,256")
    parser.add_argument("--methods", default="visual_hull,convex,graph_cut,space_carving")
    parser.add_argument("--scenes", default="cup")
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    runs = []
    for scene in args.scenes.split(","):
        views = make_scene(scene, views=36, size=(400, 300), device=args.device)
        for res in (int(r) for r in args.resolutions.split(",")):
            for method in args.methods.split(","):
                t = time.perf_counter()
                r = vr.reconstruct(views, method=method, resolution=res, device=args.device, colors=False)
                total = time.perf_counter() - t
                rep = r.report
                row = {"scene": scene, "resolution": res, "method": method, "iou": rep["metrics"]["iou"],
                       "silhouette_iou_min": rep["metrics"]["silhouette_iou_min"],
                       "pieces": rep["pieces"]["count"] - rep["pieces"]["dropped"],
                       "dropped": rep["pieces"]["dropped"], "seconds_total": round(total, 3),
                       "seconds": {k: round(v, 3) for k, v in rep["seconds"].items()}}
                if "energy" in rep:
                    row.update(gap=rep["energy"]["gap"], iterations=rep["energy"]["iterations"])
                runs.append(row)
                print(json.dumps(row), flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"device": args.device, "runs": runs}, f, indent=1)


if __name__ == "__main__":
    main()
