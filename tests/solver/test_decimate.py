"""Decimation of the result's mesh: to a face count or an error bound, closed and outward still,
coloured and measured after it, its error against the full mesh in the report."""

import subprocess
import sys

import numpy as np
import pytest

import volrecon as vr
from volrecon import decimate, mesh
from volrecon.errors import InputError
from volrecon.synthetic import make_scene

from ..conftest import HOST


@pytest.fixture(scope="module")
def cup():
    views = make_scene("cup", views=12, size=(160, 120), device=HOST)
    return views, vr.reconstruct(views, resolution=48, device=HOST, colors=False)


def _edges_shared_twice(faces):
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return bool(np.all(counts == 2))


def test_to_a_face_count_the_surface_stays_closed_outward_and_near(cup):
    _, full = cup
    voxel = full.report["voxel_size"]
    assert len(full.faces) > 8000 and _edges_shared_twice(full.faces)
    out = decimate.decimate(full.vertices, full.faces, voxel_size=voxel, target_faces=2000)
    assert 1800 <= len(out.faces) <= 2000 and out.report["faces"] == len(out.faces)
    assert out.report["faces_before"] == len(full.faces)
    assert out.vertices.dtype == np.float32 and out.faces.dtype == np.int32
    assert out.faces.max() == len(out.vertices) - 1 and len(np.unique(out.faces)) == len(out.vertices)  # none left unused
    assert _edges_shared_twice(out.faces)
    vol_full, vol = mesh.signed_volume(full.vertices, full.faces), mesh.signed_volume(out.vertices, out.faces)
    assert vol > 0 and abs(vol - vol_full) < 0.01 * vol_full
    error = out.report["error"]
    assert 0 < error["mean_voxels"] < error["p95_voxels"] < error["max_voxels"] < 1.5
    # Measured on the float64 collapse; the float32 mesh it returns within a rounding of that.
    assert error == pytest.approx(decimate.surface_error(out.vertices, out.faces, full.vertices, full.faces, voxel),
                                  rel=1e-4)
    fewer = decimate.decimate(full.vertices, full.faces, voxel_size=voxel, target_faces=300)
    assert fewer.report["error"]["mean_voxels"] > error["mean_voxels"]  # fewer faces, further off
    same = decimate.decimate(full.vertices, full.faces, voxel_size=voxel, target_faces=10 ** 6)
    np.testing.assert_array_equal(same.faces, full.faces)
    assert same.report["error"]["max_voxels"] == 0.0


def test_to_an_error_bound_the_fewest_faces_within_it(cup):
    _, full = cup
    voxel = full.report["voxel_size"]
    loose = decimate.decimate(full.vertices, full.faces, voxel_size=voxel, max_error_voxels=0.3)
    tight = decimate.decimate(full.vertices, full.faces, voxel_size=voxel, max_error_voxels=0.1)
    for out, bound in ((loose, 0.3), (tight, 0.1)):
        assert out.report["error"]["p95_voxels"] <= bound
    assert len(loose.faces) < len(tight.faces) < len(full.faces)
    # Twice as many faces fewer than the loose bound's would pass it: the search did not stop early.
    half = decimate.decimate(full.vertices, full.faces, voxel_size=voxel, target_faces=len(loose.faces) // 2)
    assert half.report["error"]["p95_voxels"] > 0.3


def test_reconstruct_decimates_before_the_colours_and_the_metrics(cup):
    views, full = cup
    res = vr.reconstruct(views, resolution=48, device=HOST, faces=3000)
    d = res.report["decimation"]
    assert d["target_faces"] == 3000 and d["faces"] == len(res.faces) <= 3000 and d["faces_before"] == len(full.faces)
    assert res.report["mesh"]["faces"] == len(res.faces)
    assert res.colors is not None and len(res.colors) == len(res.vertices)
    assert "decimate" in res.report["seconds"]
    assert res.report["metrics"]["silhouette_iou_mean"] > full.report["metrics"]["silhouette_iou_mean"] - 0.005
    np.testing.assert_array_equal(res.occupancy, full.occupancy)  # the voxels are not decimated
    assert "decimation" not in full.report


@pytest.mark.parametrize("kw, match", [({"faces": 2, "max_error_voxels": None}, "at least 4"),
                                       ({"faces": 100, "max_error_voxels": 0.5}, "one of the two"),
                                       ({"faces": 2.5, "max_error_voxels": None}, "whole number"),
                                       ({"faces": None, "max_error_voxels": -1.0}, "positive"),
                                       ({"faces": "many", "max_error_voxels": None}, "must be a number")])
def test_bad_requests_are_refused_before_the_run(cup, kw, match):
    views, _ = cup
    with pytest.raises(InputError, match=match):
        vr.reconstruct(views, resolution=48, device=HOST, **kw)


def test_the_command_line_decimates(tmp_path):
    out, report = tmp_path / "m.ply", tmp_path / "r.json"
    subprocess.run([sys.executable, "-m", "volrecon", "reconstruct", "sample:sphere", "--resolution", "32",
                    "--device", HOST, "--faces", "500", "--out", str(out), "--report", str(report), "--quiet"],
                   check=True, capture_output=True)
    v, f = mesh.read_ply(out)
    assert 400 <= len(f) <= 500
    import json
    assert json.loads(report.read_text())["decimation"]["faces"] == len(f)
