"""The visual hull on synthetic scenes and the real dino, and what it refuses."""

import numpy as np
import pytest

import volrecon as vr
from volrecon.mesh import signed_volume
from volrecon.synthetic import make_scene

from ..conftest import DINO, HOST


def test_sphere_silhouettes_and_truth(device):
    views = make_scene("sphere", views=24, size=(640, 480), device=device)
    res = vr.reconstruct(views, resolution=128, device=device)
    m = res.report["metrics"]
    assert m["silhouette_iou_min"] >= 0.98
    # 24 views make a hull a little larger than the ball; these bounds leave room for that only.
    assert m["iou"] > 0.97
    assert m["chamfer_voxels"] < 0.8
    assert signed_volume(res.vertices, res.faces) > 0
    assert res.report["device"].startswith(device)
    assert res.occupancy.shape == tuple(res.report["grid"]) and res.field.dtype == np.float32


def test_result_contract(sphere_views):
    res = vr.reconstruct(sphere_views, resolution=48, device=HOST)
    assert res.vertices.dtype == np.float32 and res.faces.dtype == np.int32
    assert res.colors is not None and res.colors.shape == res.vertices.shape
    # Voxel centres map through grid_to_world; the field is negative exactly where occupied.
    np.testing.assert_array_equal(res.occupancy, res.field < 0)
    i = np.argwhere(res.occupancy)[0]
    centre = res.grid_to_world @ np.append(i + 0.5, 1.0)
    assert np.linalg.norm(centre[:3]) < 0.5 + res.report["voxel_size"]
    for key in ("method", "device", "grid", "voxel_size", "views", "image_sizes", "seconds",
                "peak_memory_bytes", "mesh", "metrics"):
        assert key in res.report
    assert res.report["seconds"]["total"] > 0


def test_smooth_surface_has_no_voxel_stairs(sphere_views):
    res = vr.reconstruct(sphere_views, resolution=48, device=HOST, colors=False)
    r = np.linalg.norm(res.vertices, axis=1)
    voxel = res.report["voxel_size"]
    # A binary-occupancy mesh scatters radii by ~0.3 voxels; the level set keeps them tight.
    assert np.std(r) / voxel < 0.12


def test_colors_follow_the_photos(sphere_views):
    res = vr.reconstruct(sphere_views, resolution=64, device=HOST)
    # Each vertex colour must be close to what the photos show at its projection in a view that sees it.
    P = sphere_views.projection_matrices()[0]
    q = res.vertices @ P[:, :3].T + P[:, 3]
    uv = q[:, :2] / q[:, 2:]
    c = sphere_views.camera_centers()[0]
    facing = np.einsum("ij,ij->i", res.vertices / np.linalg.norm(res.vertices, axis=1, keepdims=True),
                       (c - res.vertices) / np.linalg.norm(c - res.vertices, axis=1, keepdims=True)) > 0.7
    px = uv[facing].astype(int)
    seen = sphere_views.images[0][px[:, 1], px[:, 0]]
    err = np.abs(res.colors[facing] - seen).mean()
    assert err < 0.06


def test_torus_hole_is_open():
    views = make_scene("torus", views=24, size=(320, 240), device=HOST)
    res = vr.reconstruct(views, resolution=64, device=HOST, colors=False)
    g = np.linalg.inv(res.grid_to_world) @ np.array([0.0, 0.0, 0.0, 1.0])
    i, j, k = np.floor(g[:3]).astype(int)
    assert not res.occupancy[i, j, k]
    assert res.report["metrics"]["iou"] > 0.9


def test_unknown_pixels_constrain_nothing(sphere_views):
    # A view whose mask is all unknown must leave the hull as if it were absent.
    masks = [m.copy() for m in sphere_views.masks]
    masks[5][:] = 128
    marked = vr.ViewSet(K=sphere_views.K, world_to_cam=sphere_views.world_to_cam, masks=masks,
                        bbox=sphere_views.bbox)
    keep = [i for i in range(len(sphere_views)) if i != 5]
    dropped = vr.ViewSet(K=sphere_views.K[keep], world_to_cam=sphere_views.world_to_cam[keep],
                         masks=[sphere_views.masks[i] for i in keep], bbox=sphere_views.bbox)
    a = vr.reconstruct(marked, resolution=40, device=HOST, colors=False)
    b = vr.reconstruct(dropped, resolution=40, device=HOST, colors=False)
    np.testing.assert_allclose(a.field, b.field, atol=1e-6)


def test_oriented_box_from_matrix(sphere_views):
    # A rotated, non-uniformly scaled cube object's matrix_world as the box.
    angle = np.radians(30)
    R = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    M = np.eye(4)
    M[:3, :3] = R @ np.diag([0.7, 0.6, 0.55])
    views = vr.ViewSet(K=sphere_views.K, world_to_cam=sphere_views.world_to_cam, masks=sphere_views.masks,
                       bbox=M, ground_truth=sphere_views.ground_truth)
    res = vr.reconstruct(views, resolution=56, device=HOST, colors=False)
    assert res.report["grid"] == [56, 48, 44]
    assert res.report["metrics"]["iou"] > 0.93


def test_progress_and_cancel_leave_no_output(sphere_views):
    seen = []
    vr.reconstruct(sphere_views, resolution=32, device=HOST, progress=lambda f, s: seen.append((f, s)))
    stages = [s for _, s in seen]
    assert "carve" in stages and "mesh" in stages and seen[-1][0] == 1.0
    assert all(0.0 <= f <= 1.0 for f, _ in seen)
    calls = []

    def cancel():
        calls.append(1)
        return len(calls) > 2

    with pytest.raises(vr.Cancelled):
        vr.reconstruct(sphere_views, resolution=32, device=HOST, cancel=cancel)


def test_dino_whole_silhouettes():
    views = vr.load_views(DINO)
    assert len(views) == 16 and len(views.good_views) == 15
    res = vr.reconstruct(views, resolution=96, device=HOST, metrics_views=views.good_views)
    m = res.report["metrics"]
    assert m["silhouette_iou_mean"] >= 0.95
    assert m["silhouette_iou_min"] >= 0.9


# ---------------------------------------------------------------- bad input


def test_all_masks_empty(sphere_views):
    with pytest.raises(vr.InputError, match="all masks are empty"):
        vr.ViewSet(K=sphere_views.K, world_to_cam=sphere_views.world_to_cam,
                   masks=[np.zeros_like(m) for m in sphere_views.masks], bbox=sphere_views.bbox)


def test_no_views():
    with pytest.raises(vr.InputError, match="no views"):
        vr.ViewSet(K=np.zeros((0, 3, 3)), world_to_cam=np.zeros((0, 4, 4)), masks=[], bbox=((0, 0, 0), (1, 1, 1)))


def test_image_and_mask_sizes_must_agree(sphere_views):
    images = list(sphere_views.images)
    images[3] = images[3][:100]
    with pytest.raises(vr.InputError, match="view 3"):
        vr.ViewSet(K=sphere_views.K, world_to_cam=sphere_views.world_to_cam, masks=sphere_views.masks,
                   images=images, bbox=sphere_views.bbox)


def test_box_behind_every_camera(sphere_views):
    # Put the box far behind camera 0 and every other camera: at the far side of each, beyond the origin.
    far = vr.ViewSet(K=sphere_views.K[:1], world_to_cam=sphere_views.world_to_cam[:1], masks=sphere_views.masks[:1],
                     bbox=None if False else (sphere_views.camera_centers()[0] * 2 - 0.1,
                                              sphere_views.camera_centers()[0] * 2 + 0.1))
    with pytest.raises(vr.InputError, match="behind every camera"):
        vr.reconstruct(far, resolution=16, device=HOST)


def test_resolution_too_large_is_refused_with_the_number(sphere_views):
    with pytest.raises(vr.InputError, match=r"needs a 4096x4096x4096 grid and up to [\d.]+ [GT]B of memory"):
        vr.reconstruct(sphere_views, resolution=4096, device=HOST)


def test_bad_method_device_and_resolution(sphere_views):
    with pytest.raises(vr.InputError, match="unknown method"):
        vr.reconstruct(sphere_views, method="nerf")
    with pytest.raises(vr.InputError, match="needs the views' photos"):
        vr.reconstruct(vr.ViewSet(K=sphere_views.K, world_to_cam=sphere_views.world_to_cam, masks=sphere_views.masks,
                                  bbox=sphere_views.box_to_world), method="graph_cut")
    with pytest.raises(vr.InputError, match="unknown device"):
        vr.reconstruct(sphere_views, device="tpu")
    with pytest.raises(vr.InputError, match="resolution"):
        vr.reconstruct(sphere_views, resolution=1)


def test_inputs_are_not_changed(sphere_views):
    before = [m.copy() for m in sphere_views.masks]
    K = sphere_views.K.copy()
    vr.reconstruct(sphere_views, resolution=24, device=HOST, colors=False)
    assert all(np.array_equal(a, b) for a, b in zip(before, sphere_views.masks))
    np.testing.assert_array_equal(K, sphere_views.K)


def test_too_large_grid_offers_the_largest_that_fits(sphere_views):
    from volrecon.grid import BYTES_PER_VOXEL, make_grid

    limit = 200 ** 3 * BYTES_PER_VOXEL
    with pytest.raises(vr.InputError, match=r"the largest resolution that fits is (\d+)") as info:
        make_grid(sphere_views.box_to_world, 512, memory_limit=limit)
    fits = int(info.value.args[0].rsplit(" ", 1)[-1].rstrip(")"))
    assert make_grid(sphere_views.box_to_world, fits, memory_limit=limit).num_voxels * BYTES_PER_VOXEL <= limit
    with pytest.raises(vr.InputError):
        make_grid(sphere_views.box_to_world, fits + 1, memory_limit=limit)


def test_auto_box_finds_the_object(sphere_views):
    """From a box far too large, and from one too small, the coarse hull settles on a box that
    holds the sphere (radius 0.5) with a little margin."""
    import dataclasses

    from volrecon.hull import auto_box

    for region in (((-3, -3, -3), (3, 3, 3)), ((-0.3, -0.3, -0.3), (0.3, 0.3, 0.3))):
        views = dataclasses.replace(sphere_views, bbox=region, _cache={})
        lo, hi = auto_box(views, device=HOST)
        assert np.all(lo < -0.5) and np.all(hi > 0.5), (region, lo, hi)
        assert np.all(lo > -0.75) and np.all(hi < 0.75), (region, lo, hi)
