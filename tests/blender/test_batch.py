"""The headless entries: ``python -m addon scene.blend ...`` and the register_cli_command handler."""

import json
import os
import subprocess
import sys

import bpy
import pytest

from addon import cli
from sample_scenes import scenes

from ..conftest import ROOT


def test_python_m_addon_on_a_blend(tmp_path, empty_scene):
    scenes.build("sphere", cameras=8, size=(96, 72), samples=1)
    scene_file = tmp_path / "in.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(scene_file))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), str(ROOT / "native")])}
    r = subprocess.run([sys.executable, "-m", "addon", str(scene_file), "--resolution", "40",
                        "--save", str(tmp_path / "out.blend"), "--ply", str(tmp_path / "out.ply"),
                        "--report", str(tmp_path / "r.json"), "--keep-pieces"], capture_output=True, text=True,
                       env=env, cwd=ROOT, timeout=900)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["grid"] == [40, 40, 40] and report["metrics"]["silhouette_iou_min"] > 0.95
    assert report["pieces"]["kept_all"] is True and report["pieces"]["count"] >= 1
    assert (tmp_path / "out.ply").stat().st_size > 1000
    # The saved file holds the result, and the input .blend is untouched.
    bpy.ops.wm.open_mainfile(filepath=str(tmp_path / "out.blend"))
    assert "Reconstructions" in bpy.data.collections and bpy.data.collections["Reconstructions"].objects
    bpy.ops.wm.open_mainfile(filepath=str(scene_file))
    assert "Reconstructions" not in bpy.data.collections


def test_cli_command_handler_reports_bad_input(empty_scene, capsys):
    # What `blender -b x.blend --command volrecon ...` calls: an empty scene has no cameras.
    assert cli.cli_command(["--resolution", "32"]) == 2
    assert "no cameras" in capsys.readouterr().err


def test_cli_refuses_an_output_it_cannot_write_before_working(tmp_path, empty_scene, capsys):
    scenes.build("sphere", cameras=4, size=(64, 48), samples=1)
    blocker = tmp_path / "a file, not a folder"
    blocker.write_text("")
    assert cli.cli_command(["--resolution", "24", "--ply", str(blocker / "out.ply")]) == 2
    assert "cannot write the mesh" in capsys.readouterr().err
    assert "Reconstructions" not in bpy.data.collections  # nothing ran


def test_batch_cli_runs_the_method_and_options_saved_in_the_blend(tmp_path, empty_scene):
    scene = scenes.build("sphere", cameras=8, size=(96, 72), samples=2)
    s = scene.volrecon
    s.method, s.resolution, s.space_carving_threshold, s.box = "space_carving", 24, 0.3, \
        scene.objects["Reconstruction Box"]
    s.faces = 400
    scene_file = tmp_path / "saved.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(scene_file))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), str(ROOT / "native")])}

    def run(*flags):
        report = tmp_path / f"r{len(list(tmp_path.glob('r*.json')))}.json"
        r = subprocess.run([sys.executable, "-m", "addon", str(scene_file), "--report", str(report), *flags],
                           capture_output=True, text=True, env=env, cwd=ROOT, timeout=900)
        assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
        return json.loads(report.read_text())

    saved = run()
    assert saved["method"] == "space_carving" and saved["carved"]["threshold"] == pytest.approx(0.3)
    assert saved["grid"][0] == 24 or max(saved["grid"]) == 24
    assert saved["decimation"]["target_faces"] == 400 and saved["decimation"]["faces"] <= 400
    assert "decimation" not in run("--faces", "0")  # 0 keeps every face
    flagged = run("--space-carving-threshold", "0.2", "--resolution", "20")
    assert flagged["carved"]["threshold"] == pytest.approx(0.2) and max(flagged["grid"]) == 20
    other = run("--method", "visual_hull")
    assert other["method"] == "visual_hull" and max(other["grid"]) == 24
