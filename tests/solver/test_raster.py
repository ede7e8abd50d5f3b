"""The depth rasteriser against a plain numpy point-in-triangle reference."""

import numpy as np

from volrecon import mesh
from volrecon.device import resolve_device
from volrecon.synthetic import look_at
from volrecon.viewset import ViewSet

from ..conftest import HOST


def _reference_depth(K, E, size, vertices, faces):
    w, h = size
    ys, xs = np.mgrid[0:h, 0:w] + 0.5
    depth = np.full((h, w), np.inf)
    q = (vertices @ E[:3, :3].T + E[:3, 3]) @ K.T
    uv, z = q[:, :2] / q[:, 2:], q[:, 2]
    for f in faces:
        (ax, ay), (bx, by), (cx, cy) = uv[f]
        area = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
        w0 = ((cx - bx) * (ys - by) - (cy - by) * (xs - bx)) / area
        w1 = ((ax - cx) * (ys - cy) - (ay - cy) * (xs - cx)) / area
        w2 = 1 - w0 - w1
        inside = (w0 >= -1e-6) & (w1 >= -1e-6) & (w2 >= -1e-6)
        zz = 1.0 / (w0 / z[f[0]] + w1 / z[f[1]] + w2 / z[f[2]])
        depth = np.where(inside, np.minimum(depth, zz), depth)
    return depth


def test_depth_buffer_matches_numpy(device):
    rng = np.random.default_rng(3)
    # A cube, randomly turned, seen from two cameras.
    c = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * 0.3
    faces = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                      [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]], np.int32)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    verts = (c @ q.T).astype(np.float32)
    K = np.array([[90.0, 0, 40], [0, 90.0, 30], [0, 0, 1]])
    E = np.stack([look_at([2.0, 0.5, 0.7]), look_at([-0.4, -2.2, 1.0])])
    views = ViewSet(K=[K, K], world_to_cam=E, masks=[np.full((60, 80), 255, np.uint8)] * 2, bbox=((-1,) * 3, (1,) * 3))
    got = mesh.depth_buffers(views, verts, faces, resolve_device(device))
    for i in range(2):
        ref = _reference_depth(K, E[i], (80, 60), verts.astype(np.float64), faces)
        # Pixel centres that sit exactly on an edge may fall either way: allow a handful.
        assert np.count_nonzero(np.isfinite(got[i]) != np.isfinite(ref)) <= 3
        both = np.isfinite(got[i]) & np.isfinite(ref)
        assert both.sum() > 500
        np.testing.assert_allclose(got[i][both], ref[both], rtol=1e-4)


def test_a_reused_depth_buffer_draws_what_a_new_one_does(device):
    """A buffer drawn into again (the mesh after its stray pieces are dropped) holds nothing of
    the first mesh: the same depths as a new buffer, inf where the second mesh is absent."""
    dev = resolve_device(device)
    views, grid, vertices, faces = _cup_hull_mesh(4, 24)
    half = faces[vertices[faces[:, 0], 2] > np.median(vertices[:, 2])]  # the upper part of the mesh
    _, first = mesh.depth_buffers(views, vertices, faces, dev, keep_on_device=True)
    again = mesh.depth_buffers(views, vertices, half, dev, reuse=first)
    fresh = mesh.depth_buffers(views, vertices, half, dev)
    for got, want, whole in zip(again, fresh, mesh.depth_buffers(views, vertices, faces, dev)):
        assert np.isinf(want).sum() > np.isinf(whole).sum()  # the second mesh leaves pixels bare
        np.testing.assert_array_equal(got, want)


def _cup_hull_mesh(num_views, resolution):
    """sample:cup's views and the mesh of their visual hull (the numpy level set)."""
    from volrecon.grid import make_grid
    from volrecon.hull import reference_level_set, coverage_levels, check_box_in_view
    from volrecon.synthetic import make_scene

    views = make_scene("cup", views=num_views, size=(120, 90), device=HOST)
    grid = make_grid(views.box_to_world, resolution)
    field = reference_level_set(views, grid, coverage_levels(views, grid, check_box_in_view(views, grid)))
    return views, grid, *mesh.extract_surface(field, grid)


def test_vertex_colors_match_numpy(device):
    views, grid, verts, faces = _cup_hull_mesh(9, 32)
    dev = resolve_device(device)
    maps, flat = mesh.depth_buffers(views, verts, faces, dev, keep_on_device=True)
    got = mesh.vertex_colors(views, verts, faces, flat, dev, depth_tolerance=1.5 * grid.voxel_size)
    ref = mesh.reference_vertex_colors(views, verts, faces, maps, depth_tolerance=1.5 * grid.voxel_size)
    # float32 kernel vs float64 numpy: a vertex exactly at the depth tolerance may flip a view.
    close = np.abs(got - ref).max(axis=1) < 1e-3
    assert close.mean() > 0.99


def test_closed_mesh_culling_keeps_every_depth(device):
    # The cup's hull has a cavity: faces turned away from a camera lie behind nearer ones there
    # too. Drawing only the faces turned to each camera must change no depth, in any chunking.
    views, _, verts, faces = _cup_hull_mesh(6, 32)
    dev = resolve_device(device)
    every = mesh.depth_buffers(views, verts, faces, dev)
    turned = mesh.depth_buffers(views, verts, faces, dev, closed=True)
    saved = mesh.RASTER_PROJECTED_BYTES
    try:
        mesh.RASTER_PROJECTED_BYTES = 2 * len(verts) * 12  # two views' projections at a time
        chunked = mesh.depth_buffers(views, verts, faces, dev, closed=True)
    finally:
        mesh.RASTER_PROJECTED_BYTES = saved
    for a, b, c in zip(every, turned, chunked):
        assert np.isfinite(a).sum() > 1000
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(b, c)


def test_silhouette_iou_on_device_matches_numpy(device):
    from volrecon import metrics

    original, _, verts, faces = _cup_hull_mesh(5, 24)
    # The mesh is the hull of the unchanged masks; unknown pixels count in neither set.
    masks = [m.copy() for m in original.masks]
    masks[1][20:50, 30:70] = 128
    masks[2][:] = 0  # a view whose mask misses the object: IoU 0
    views = ViewSet(K=original.K, world_to_cam=original.world_to_cam, masks=masks, images=original.images,
                    bbox=original.bbox)
    dev = resolve_device(device)
    maps, flat = mesh.depth_buffers(views, verts, faces, dev, keep_on_device=True)
    want = metrics.silhouette_iou(views.masks, maps)
    got = metrics.silhouette_iou_on(views, flat, dev)
    assert want[2] == 0.0 and 0.5 < want[0] < 1.0
    np.testing.assert_allclose(got, want, rtol=1e-12)
