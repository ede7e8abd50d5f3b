#!/usr/bin/env python3
"""Build the installable extension zip: manifest, the add-on, the volrecon wheel and the wheels
it needs (warp-lang, scikit-image, PyMaxflow, dask and their dependencies; not numpy, which Blender ships).

    python tools/build_extension.py --out dist [--platforms linux-x64,windows-x64,macos-arm64]

Uses Blender's own extension builder from the bpy wheel (the code of `blender --command extension build`).
"""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# What the solver imports at run time; numpy stays Blender's own. Dask runs the panel's
# Reconstruct Sequence (a sequence's frames on a local cluster).
RUNTIME = ["warp-lang==1.19.0", "scikit-image==0.26.0", "PyMaxflow==1.3.2", "fast-simplification==0.2.0",
           "xatlas==0.0.11", "dask==2026.11.0", "distributed==2026.11.0"]
SKIP = {"numpy"}
PIP_PLATFORMS = {
    "linux-x64": ["manylinux_2_28_x86_64", "manylinux_2_27_x86_64", "manylinux_2_24_x86_64",
                  "manylinux_2_17_x86_64", "manylinux2014_x86_64"],
    "windows-x64": ["win_amd64"],
    "macos-arm64": ["macosx_11_0_arm64", "macosx_12_0_arm64", "macosx_13_0_arm64", "macosx_14_0_arm64"],
}


def blender_ext_script() -> Path:
    import importlib.util

    spec = importlib.util.find_spec("bpy")
    if spec is None:
        raise SystemExit("the bpy package is not installed (python3.11 dev.py python tools/build_extension.py)")
    bases = list(spec.submodule_search_locations or []) or [str(Path(spec.origin).parent)]
    hits = sorted(h for b in bases for h in Path(b).glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
    if not hits:
        raise SystemExit("Blender's blender_ext.py was not found in the bpy package")
    return hits[-1]


def download_wheels(platform: str, dest: Path) -> list[Path]:
    """Runtime wheels for one Blender platform (Python 3.11), numpy left out."""
    tmp = dest / f"_{platform}"
    tmp.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "pip", "download", "-q", "--only-binary=:all:", "--python-version", "3.11",
           "--implementation", "cp", "-d", str(tmp)]
    for tag in PIP_PLATFORMS[platform]:
        cmd += ["--platform", tag]
    subprocess.run(cmd + RUNTIME, check=True)
    kept = []
    for whl in sorted(tmp.glob("*.whl")):
        name = re.split(r"-\d", whl.name, maxsplit=1)[0].lower().replace("_", "-")
        if name in SKIP:
            continue
        target = dest / whl.name
        shutil.move(str(whl), target)
        kept.append(target)
    shutil.rmtree(tmp)
    return kept


def build(out: Path, platforms: list[str]) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as td:
        src = Path(td) / "volrecon"
        shutil.copytree(ROOT / "addon", src, ignore=shutil.ignore_patterns("__pycache__", "__main__.py"))
        wheels = src / "wheels"
        wheels.mkdir()
        subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(wheels),
                        str(ROOT / "native")], check=True)
        for p in platforms:
            download_wheels(p, wheels)
        names = sorted(w.name for w in wheels.glob("*.whl"))
        manifest = (ROOT / "blender_manifest.toml").read_text()
        manifest = re.sub(r"^platforms = .*$", "platforms = [" + ", ".join(f'"{p}"' for p in platforms) + "]",
                          manifest, flags=re.M)
        manifest = re.sub(r"^wheels = .*$", "wheels = [\n" + "".join(f'  "./wheels/{n}",\n' for n in names) + "]",
                          manifest, flags=re.M)
        (src / "blender_manifest.toml").write_text(manifest)
        cmd = [sys.executable, str(blender_ext_script()), "build", "--source-dir", str(src), "--output-dir", str(out)]
        if len(platforms) > 1:
            cmd.append("--split-platforms")
        subprocess.run(cmd, check=True)
    zips = sorted(out.glob("volrecon-*.zip"))
    for z in zips:
        subprocess.run([sys.executable, str(blender_ext_script()), "validate", str(z)], check=True)
    return zips


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default=str(ROOT / "dist"))
    p.add_argument("--platforms", default="linux-x64", help=f"comma-separated, of {', '.join(PIP_PLATFORMS)}")
    args = p.parse_args(argv)
    platforms = [s.strip() for s in args.platforms.split(",")]
    unknown = [s for s in platforms if s not in PIP_PLATFORMS]
    if unknown:
        raise SystemExit(f"unknown platform(s) {unknown}; choose from {list(PIP_PLATFORMS)}")
    for z in build(Path(args.out), platforms):
        print(f"extension: {z} ({z.stat().st_size / 1e6:.0f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
