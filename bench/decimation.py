"""Issue 19: the result's mesh decimated to 20k faces, its surface error against the full mesh in
voxels, on the synthetic scenes, the Middlebury dino and the NeRF lego (the hull; `python3.11 dev.py
python bench/decimation.py OUT.json [--faces 20000] [--device cpu]`). The decimation's seconds are
the report's stage."""
import argparse
import json
import sys
import time
from pathlib import Path

import volrecon as vr

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
CASES = [("sample:cup", 128), ("sample:cup", 256), ("sample:torus", 128), ("sample:sphere", 128),
         (str(SHARED / "middlebury" / "dinoSparseRing"), 128), (str(SHARED / "nerf_synthetic" / "lego_400"), 128)]


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("json")
    p.add_argument("--faces", type=int, default=20000)
    p.add_argument("--device", default="cpu")
    args = p.parse_args()
    rows = []
    for source, resolution in CASES:
        if not source.startswith("sample:") and not Path(source).exists():
            print(f"skipped {source}: not here", file=sys.stderr)
            continue
        views = vr.load_views(source, **({"views": 36, "size": (640, 480)} if source.startswith("sample:") else {}))
        t0 = time.perf_counter()
        res = vr.reconstruct(views, resolution=resolution, device=args.device, faces=args.faces)
        d = res.report["decimation"]
        row = {"views": source.split("/")[-1], "grid": res.report["grid"], "faces_before": d["faces_before"],
               "faces": d["faces"], **{k: round(v, 4) for k, v in d["error"].items()},
               "decimate_seconds": round(res.report["seconds"]["decimate"], 3),
               "total_seconds": round(res.report["seconds"]["total"], 3),
               "silhouette_iou_mean": res.report["metrics"]["silhouette_iou_mean"],
               "wall_seconds": round(time.perf_counter() - t0, 3)}
        rows.append(row)
        print(json.dumps(row))
    Path(args.json).write_text(json.dumps({"device": args.device, "target_faces": args.faces, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
