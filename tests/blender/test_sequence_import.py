"""A sequence's meshes imported as one object that plays them back, through the operator, and
again after the file is saved and opened."""

import json

import bpy
import numpy as np
import pytest

import volrecon as vr
from volrecon import mesh
from volrecon.sequence import write_sample_sequence

from .conftest import panel_rows, snapshot


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    """`volrecon sequence` output of a 3-frame sample, on an in-process Dask cluster."""
    from distributed import Client

    root = tmp_path_factory.mktemp("sequence")
    write_sample_sequence(root / "in", frames=3, views=8, size=(80, 60), device="cpu")
    with Client(processes=False, n_workers=1, threads_per_worker=1, dashboard_address=None) as client:
        doc = vr.reconstruct_sequence(root / "in", out=root / "out", client=client, resolution=24, device="cpu")
    assert [f["status"] for f in doc["frames"]] == ["done"] * 3
    return root / "out"


def _faces(path):
    return len(mesh.read_ply(path)[1])


def test_the_object_shows_each_frame_s_mesh(written, tmp_path, empty_scene):
    scene = empty_scene
    scene.frame_start, scene.frame_end = 10, 11
    assert bpy.ops.volrecon.import_sequence(directory=str(written)) == {"FINISHED"}
    [obj] = [o for o in bpy.data.objects if "volrecon_sequence" in o]
    assert scene.frame_end == 12  # widened to hold the three frames
    for frame, frame_id in ((10, "0000"), (11, "0001"), (12, "0002"), (30, "0002"), (1, "0000")):
        scene.frame_set(frame)
        assert obj.data.name == f"out.{frame_id}"
        assert len(obj.data.polygons) == _faces(written / f"{frame_id}.ply")
    assert obj.data.color_attributes.get("Color") is not None
    v, _, c = mesh.read_ply(written / "0000.ply", colors=True)
    co = np.empty(3 * len(obj.data.vertices), np.float32)
    bpy.data.meshes["out.0000"].vertices.foreach_get("co", co)
    np.testing.assert_array_equal(co.reshape(-1, 3), v)
    # Saved and opened again: the meshes are kept and the handler plays them.
    path, name = tmp_path / "sequence.blend", obj.name
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.open_mainfile(filepath=str(path))
    scene = bpy.context.scene
    obj = bpy.data.objects[name]
    scene.frame_set(11)
    assert obj.data.name == "out.0001" and len(obj.data.polygons) == _faces(written / "0001.ply")
    assert sorted(json.loads(obj["volrecon_sequence"])["frames"]) == ["0000", "0001", "0002"]


def test_a_folder_without_a_sequence_changes_nothing(tmp_path, empty_scene):
    before = snapshot(empty_scene)
    with pytest.raises(RuntimeError, match="cannot read .*sequence.json"):  # the operator's error report
        bpy.ops.volrecon.import_sequence(directory=str(tmp_path))
    assert snapshot(empty_scene) == before


def test_a_broken_mesh_adds_nothing(written, tmp_path, empty_scene):
    import shutil

    broken = tmp_path / "out"
    shutil.copytree(written, broken)
    (broken / "0001.ply").write_bytes(b"not a ply")
    before = snapshot(empty_scene)
    with pytest.raises(RuntimeError, match="0001.ply is not a PLY file"):
        bpy.ops.volrecon.import_sequence(directory=str(broken))
    assert snapshot(empty_scene) == before


def test_reconstruct_sequence_runs_the_folder_s_frames_and_plays_them(tmp_path, empty_scene):
    from addon.sequence import is_sequence

    write_sample_sequence(tmp_path / "in", frames=3, views=8, size=(80, 60), device="cpu")
    s = empty_scene.volrecon
    s.source, s.folder = "FOLDER", str(tmp_path / "in")
    s.sequence_out, s.sequence_workers, s.resolution, s.device = str(tmp_path / "out"), 2, 24, "cpu"
    assert is_sequence(s.folder) and not is_sequence(str(tmp_path / "in" / "0000"))
    assert bpy.ops.volrecon.reconstruct_sequence() == {"FINISHED"}
    doc = json.loads((tmp_path / "out" / "sequence.json").read_text())
    assert doc["engine"] == "dask" and [f["status"] for f in doc["frames"]] == ["done"] * 3
    [obj] = [o for o in bpy.data.objects if "volrecon_sequence" in o]
    empty_scene.frame_set(empty_scene.frame_start + 2)
    assert len(obj.data.polygons) == _faces(tmp_path / "out" / "0002.ply")
    # Run again: every frame is already there, and a second object plays them.
    assert bpy.ops.volrecon.reconstruct_sequence() == {"FINISHED"}
    doc = json.loads((tmp_path / "out" / "sequence.json").read_text())
    assert [f["status"] for f in doc["frames"]] == ["skipped"] * 3


def test_the_panel_offers_the_sequence_run_for_a_sequence_folder(tmp_path, empty_scene):
    write_sample_sequence(tmp_path / "in", frames=2, views=4, size=(32, 24), device="cpu")
    s = empty_scene.volrecon
    s.source = "FOLDER"
    for folder, offered in ((tmp_path / "in", True), (tmp_path / "in" / "0000", False)):
        s.folder = str(folder)
        drawn = panel_rows(empty_scene)
        assert ("volrecon.reconstruct_sequence" in drawn) == offered
        assert ("sequence_out" in drawn) == offered and "volrecon.import_sequence" in drawn
