"""Loaders, metrics and the command line."""

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest

import volrecon as vr
from volrecon import metrics
from volrecon.grid import make_grid
from volrecon.formats.common import quat_to_rot as _quat_to_rot
from volrecon.synthetic import make_scene

from ..conftest import DINO, HOST, ROOT


def test_view_set_folder_round_trip(tmp_path, sphere_views):
    vr.save_views(sphere_views, tmp_path)
    back = vr.load_views(tmp_path)
    np.testing.assert_allclose(back.K, sphere_views.K)
    np.testing.assert_allclose(back.world_to_cam, sphere_views.world_to_cam)
    np.testing.assert_array_equal(back.masks[3], sphere_views.masks[3])
    np.testing.assert_allclose(back.images[3], sphere_views.images[3], atol=0.5 / 255 + 1e-6)
    np.testing.assert_allclose(back.box_to_world, sphere_views.box_to_world)


def test_colmap_text_model(tmp_path, sphere_views):
    from volrecon.formats import save_colmap

    save_colmap(sphere_views, tmp_path)
    assert (tmp_path / "sparse" / "0" / "cameras.txt").read_text().splitlines()[1].split()[1] == "PINHOLE"
    views = vr.load_views(tmp_path)
    assert len(views) == len(sphere_views) and views.names[2] == f"{sphere_views.names[2]}.png"
    np.testing.assert_allclose(views.world_to_cam, sphere_views.world_to_cam, atol=1e-12)
    np.testing.assert_allclose(views.K, sphere_views.K, rtol=1e-15)
    np.testing.assert_array_equal(views.masks[1], sphere_views.masks[1])


def test_rotation_to_quaternion_and_back():
    from volrecon.formats.common import rot_to_quat as _rot_to_quat

    rng = np.random.default_rng(4)
    # Random rotations and the half-turns where the trace is -1 and w vanishes.
    rotations = [np.linalg.qr(rng.normal(size=(3, 3)))[0] for _ in range(50)] + [np.diag([1, -1, -1.0]),
                                                                                  np.diag([-1, 1, -1.0])]
    for R in rotations:
        R = R * np.sign(np.linalg.det(R))
        np.testing.assert_allclose(_quat_to_rot(*_rot_to_quat(R)), R, atol=1e-12)


def test_colmap_fisheye_is_refused_by_name(tmp_path):
    (tmp_path / "cameras.txt").write_text("1 OPENCV_FISHEYE 10 10 5 5 5 5 0.1 0 0 0\n")
    (tmp_path / "images.txt").write_text("")
    with pytest.raises(vr.InputError, match="OPENCV_FISHEYE"):
        vr.load_views(tmp_path)


def test_quaternion_is_a_rotation():
    R = _quat_to_rot(0.3, -0.2, 0.5, 0.7)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)


def test_middlebury_cameras_project_the_dino_box():
    views = vr.load_views(DINO)
    assert views.image_sizes[0] == [640, 480]
    lo = np.array([-0.061897, -0.018874, -0.057845])
    hi = np.array([0.010897, 0.068227, 0.015495])
    c = np.append((lo + hi) / 2, 1.0)
    for v in range(len(views)):
        q = views.projection_matrices()[v] @ c
        u, y = q[:2] / q[2]
        assert 0 <= u < 640 and 0 <= y < 480 and q[2] > 0
        assert views.masks[v][int(y), int(u)] == 255


def test_unknown_folder_is_a_clear_error(tmp_path):
    with pytest.raises(vr.InputError, match="the folder is empty") as empty:
        vr.load_views(tmp_path)
    for looked_for in ("views.json", "_par.txt", "cameras.bin", "transforms.json", "cameras.npz", "cameras.sfm",
                       "cameras.xml", "bundle.out"):
        assert looked_for in str(empty.value)
    (tmp_path / "photo.jpg").write_bytes(b"")
    (tmp_path / "sparse").mkdir()
    with pytest.raises(vr.InputError, match="it holds sparse/, photo.jpg"):
        vr.load_views(tmp_path)
    with pytest.raises(vr.InputError, match="does not exist"):
        vr.load_views(tmp_path / "nope")


def test_occupancy_from_mesh_matches_analytic_sphere():
    truth = make_scene("sphere", views=1, size=(16, 12), device=HOST).ground_truth
    v, f = truth.mesh()
    grid = make_grid(np.diag([0.6, 0.6, 0.6, 1.0]), 48)
    got = metrics.occupancy_from_mesh(v, f, grid)
    assert metrics.occupancy_iou(got, truth.occupancy(grid)) > 0.99


def test_point_mesh_distance_matches_brute_force():
    rng = np.random.default_rng(4)
    v = rng.normal(size=(30, 3))
    f = rng.integers(0, 30, size=(40, 3)).astype(np.int32)
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    p = rng.normal(size=(200, 3)) * 1.5
    got = metrics.point_mesh_distance(p, v, f, k=len(f))
    # Reference: dense samples on every triangle bound the distance from above, closely.
    s = rng.random((4000, 2))
    s = np.where(s.sum(1, keepdims=True) > 1, 1 - s, s)
    tri = v[f]
    dense = (tri[:, None, 0] + s[None, :, :1] * (tri[:, None, 1] - tri[:, None, 0])
             + s[None, :, 1:] * (tri[:, None, 2] - tri[:, None, 0])).reshape(-1, 3)
    from scipy.spatial import cKDTree

    ref, _ = cKDTree(dense).query(p)
    assert np.all(got <= ref + 1e-9) and np.all(ref - got < 0.05)


def test_chamfer_and_iou_basics():
    truth = make_scene("sphere", views=1, size=(16, 12), device=HOST).ground_truth
    v, f = truth.mesh()
    assert metrics.chamfer_voxels(v, f, v, f, 0.01) < 1e-4  # float32 vertices
    # A sphere grown by 0.02 is 2 voxels of 0.01 away everywhere.
    assert metrics.chamfer_voxels(v * (0.52 / 0.5), f, v, f, 0.01) == pytest.approx(2.0, abs=0.05)
    a = np.zeros((4, 4, 4), bool)
    a[:2] = True
    b = np.zeros_like(a)
    b[1:3] = True
    assert metrics.occupancy_iou(a, b) == pytest.approx(1 / 3)


def test_cli_reconstruct_writes_mesh_and_report(tmp_path):
    out, rep = tmp_path / "m.ply", tmp_path / "r.json"
    import os

    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT / "native"),
                                                                     os.environ.get("PYTHONPATH")]))}
    r = subprocess.run([sys.executable, "-m", "volrecon", "reconstruct", "sample:sphere", "--resolution", "40",
                        "--device", HOST, "--out", str(out), "--report", str(rep), "--quiet"],
                       capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stderr
    report = json.loads(rep.read_text())
    assert report["method"] == "visual_hull" and report["grid"] == [40, 40, 40]
    assert report["metrics"]["silhouette_iou_min"] > 0.95
    from volrecon.mesh import read_ply

    v, f = read_ply(out)
    assert len(f) == report["mesh"]["faces"] and len(v) == report["mesh"]["vertices"]
    r = subprocess.run([sys.executable, "-m", "volrecon", "reconstruct", str(tmp_path / "none")],
                       capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 2 and "does not exist" in r.stderr


def test_chroma_key_mask_on_a_green_screen(sphere_views):
    """The sphere (its photo in grey, so no part of it shares the screen's hue) composited on a green
    screen with a stray speck of colour: the key gives back the true silhouette, its outline unknown."""
    from volrecon.formats.images import chroma_key_mask

    truth = sphere_views.masks[0] == 255
    grey = np.repeat(sphere_views.images[0].mean(axis=2, keepdims=True), 3, axis=2)
    img = np.where(truth[..., None], grey, np.array([0.1, 0.75, 0.15], np.float32))
    img[5:8, 5:8] = [0.8, 0.2, 0.2]  # a speck that is not green: dropped as not the largest region
    mask = chroma_key_mask(img, edge=2)
    certain = mask != 128
    assert np.all((mask[certain] == 255) == truth[certain])
    assert mask[5:8, 5:8].max() == 0
    unknown = mask == 128
    assert 0 < unknown.sum() < 0.2 * truth.sum()
    assert np.array_equal(chroma_key_mask(img, edge=0) == 255, truth)


def test_cli_refuses_an_unwritable_output_before_working(tmp_path, capsys):
    """An output under a file (no folder can be made there) or onto a folder: a clear error and
    exit 2 before any work (the views path does not even exist, and that is not what is reported)."""
    from volrecon.__main__ import main

    blocker = tmp_path / "a file"
    blocker.write_text("x")
    cases = [(["--out", str(blocker / "mesh.ply")], "cannot write the mesh to"),
             (["--out", str(tmp_path)], "it is a folder"),
             (["--report", str(blocker / "r.json")], "cannot write the report to")]
    for extra, message in cases:
        assert main(["reconstruct", str(tmp_path / "no such views"), *extra]) == 2
        err = capsys.readouterr().err
        assert message in err and "does not exist" not in err


def test_nerf_synthetic_lego_cameras_and_masks():
    """The lego's held-out views (transforms_test.json): Blender camera axes turned into OpenCV,
    masks from alpha. A hull from 10 of them draws back into the other 10."""
    from volrecon.device import resolve_device

    from ..conftest import LEGO

    views = vr.load_views(LEGO, split="test")
    assert len(views) == 20 and tuple(views.image_sizes[0]) == (400, 400)
    m = views.masks[0]
    assert set(np.unique(m)) <= {0, 128, 255} and 0.05 < np.mean(m == 255) < 0.6
    # Every camera looks at the scene's centre: the origin lands inside the image, in front.
    P = views.projection_matrices()
    q = P[:, :, 3]
    assert np.all(q[:, 2] > 0)
    uv = q[:, :2] / q[:, 2:3]
    assert np.all(np.abs(uv - 200) < 120)
    def subset(idx):
        idx = list(idx)
        return dataclasses.replace(views, K=views.K[idx], world_to_cam=views.world_to_cam[idx],
                                   masks=[views.masks[i] for i in idx], images=[views.images[i] for i in idx],
                                   names=[views.names[i] for i in idx])

    first, rest = subset(range(0, 20, 2)), subset(range(1, 20, 2))
    run = vr.reconstruct(first, resolution=48, device=HOST, colors=False)
    held = metrics.held_out_silhouettes(rest, run.vertices, run.faces, resolve_device(HOST))
    assert held["silhouette_iou_min"] > 0.85 and len(held["silhouette_iou_per_view"]) == 10


def test_nerf_synthetic_refuses_a_bad_transforms_file(tmp_path):
    (tmp_path / "transforms_train.json").write_text('{"camera_angle_x": 0.7, "frames": [{"file_path": "./a"}]}')
    with pytest.raises(vr.InputError, match="frame 0"):
        vr.load_views(tmp_path)
    (tmp_path / "transforms_train.json").write_text('{"frames": []}')
    with pytest.raises(vr.InputError, match="lists no frames"):
        vr.load_views(tmp_path)
    (tmp_path / "transforms_train.json").write_text('{"camera_angle_x": 0.7}')
    with pytest.raises(vr.InputError, match="not a NeRF transforms file"):
        vr.load_views(tmp_path)
