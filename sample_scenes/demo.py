"""The README's first command: build the Suzanne sample scene, render its 24 cameras with Cycles,
reconstruct the visual hull, and write a .blend, a .ply and a report.json."""

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import bpy  # noqa: E402

import addon  # noqa: E402
from addon import cli  # noqa: E402
from sample_scenes import scenes  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--scene", default="suzanne", choices=scenes.SCENES)
    p.add_argument("--out", default=str(ROOT / "out" / "demo"))
    p.add_argument("--resolution", type=int, default=128)
    p.add_argument("--device", default="auto")
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    addon.register()
    scenes.build(args.scene)
    scene_file = out / f"{args.scene}_scene.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(scene_file))
    code = cli.run([str(scene_file), "--resolution", str(args.resolution), "--device", args.device,
                    "--save", str(out / f"{args.scene}_reconstructed.blend"), "--ply", str(out / f"{args.scene}.ply"),
                    "--report", str(out / "report.json")])
    if code == 0:
        report = json.loads((out / "report.json").read_text())
        print(f"done: {json.dumps(report['metrics'])}")
    return code


if __name__ == "__main__":
    sys.exit(main())
