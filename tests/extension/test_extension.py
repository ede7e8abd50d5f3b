"""Tier 3: build the extension zip, install it into pip bpy as a user would, and use it."""

import json
import os
import subprocess
import sys
import zipfile

import pytest

from ..conftest import ROOT

pytest.importorskip("bpy", reason="the extension tier needs pip bpy (python3.11 dev.py test installs it)")


@pytest.fixture(scope="module")
def extension_zip(tmp_path_factory):
    out = tmp_path_factory.mktemp("dist")
    subprocess.run([sys.executable, str(ROOT / "tools" / "build_extension.py"), "--out", str(out)], check=True,
                   timeout=1800)
    zips = sorted(out.glob("volrecon-*.zip"))
    assert len(zips) == 1
    return zips[0]


def test_zip_holds_manifest_addon_and_wheels(extension_zip):
    names = zipfile.ZipFile(extension_zip).namelist()
    assert "blender_manifest.toml" in names and "__init__.py" in names and "scene_io.py" in names
    wheels = [n for n in names if n.startswith("wheels/")]
    for needed in ("volrecon-", "warp_lang-", "scikit_image-", "scipy-", "fast_simplification-", "xatlas-"):
        assert any(n.startswith("wheels/" + needed) for n in wheels), needed
    assert not any(n.startswith("wheels/numpy-") for n in wheels)
    manifest = zipfile.ZipFile(extension_zip).read("blender_manifest.toml").decode()
    assert 'platforms = ["linux-x64"]' in manifest and "./wheels/warp_lang-" in manifest


def test_installed_extension_reconstructs(extension_zip, tmp_path):
    # A fresh user folder, and no native/ on the path: volrecon must come from the extension.
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["BLENDER_USER_RESOURCES"] = str(tmp_path / "blender_user")
    env["VOLRECON_KERNEL_CACHE"] = str(tmp_path / "kernels")
    r = subprocess.run([sys.executable, str(ROOT / "tests" / "extension" / "drive_extension.py"), str(extension_zip)],
                       capture_output=True, text=True, env=env, timeout=1800, cwd=tmp_path)
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("EXTENSION_RESULT ")]
    assert r.returncode == 0 and lines, r.stdout[-3000:] + r.stderr[-3000:]
    got = json.loads(lines[-1].split(" ", 1)[1])
    assert got["install"] == ["FINISHED"] and got["enabled"] and got["operator"] == ["FINISHED"]
    assert str(tmp_path / "blender_user") in got["volrecon_file"], got["volrecon_file"]
    assert got["collection"] == "Reconstructions" and got["faces"] > 1000
    assert got["report"]["grid"] == [64, 64, 64]
    assert got["report"]["metrics"]["silhouette_iou_min"] > 0.95
    # The preferences: the device a scene on Auto takes, the GPU memory cap, the kernel cache in the user folder.
    assert got["report"]["device"] == "cpu" and got["gpu_memory_cap"] == 2_500_000_000
    assert str(tmp_path / "blender_user") in got["kernel_cache"], got["kernel_cache"]
