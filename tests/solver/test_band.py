"""The hull's band surface (no dense grid) against marching cubes of the dense hull."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from volrecon import band, hull, mesh, metrics
from volrecon.device import resolve_device
from volrecon.grid import Grid, make_grid
from volrecon.synthetic import make_scene
from volrecon.timing import StageClock

from ..conftest import HOST


@pytest.mark.parametrize("scene,resolution", [("cup", 48), ("torus", 61)])
def test_band_surface_is_the_dense_hulls(device, scene, resolution):
    views = make_scene(scene, views=12, size=(320, 240), device=HOST)
    grid = make_grid(views.box_to_world, resolution)  # 61: cells that run past the grid's end
    dev = resolve_device(device)
    dense = hull.visual_hull(views, grid, dev, StageClock(dev))
    want_v, want_f = mesh.extract_surface(dense.field, grid)
    got_v, got_f, stats = band.hull_surface(views, grid, dev)
    # The band's stats counted on the device are the dense hull's counted in numpy.
    assert stats.keys() == dense.stats.keys() and stats["finest_cells_mixed"] > 0
    for key, value in dense.stats.items():
        assert stats[key] == pytest.approx(value, rel=1e-12), key
    # Every vertex of ours is one of scikit-image's (Lewiner's method adds a few inside cubes).
    offset, _ = cKDTree(want_v).query(got_v)
    assert offset.max() < 1e-3 * grid.voxel_size
    assert len(want_v) - 20 <= len(got_v) <= len(want_v)
    assert mesh.signed_volume(got_v, got_f) == pytest.approx(mesh.signed_volume(want_v, want_f), rel=1e-3)
    # Closed: every edge is shared by exactly two faces.
    edges = np.sort(np.concatenate([got_f[:, [0, 1]], got_f[:, [1, 2]], got_f[:, [2, 0]]]), axis=1)
    _, uses = np.unique(edges, axis=0, return_counts=True)
    assert np.all(uses == 2)
    enclosed = metrics.occupancy_from_mesh(got_v.astype(np.float64), got_f, grid)
    assert metrics.occupancy_iou(enclosed, metrics.occupancy_from_mesh(want_v.astype(np.float64), want_f, grid)) > 0.999


def test_band_of_a_hull_touching_the_box_closes(device):
    # A box cut through the sphere: the hull fills cells up to the grid's side.
    views = make_scene("sphere", views=12, size=(320, 240), device=HOST).with_box(((-0.6, -0.6, -0.3), (0.6, 0.6, 0.3)))
    grid = make_grid(views.box_to_world, 40)
    dev = resolve_device(device)
    dense = hull.visual_hull(views, grid, dev, StageClock(dev))
    want_v, want_f = mesh.extract_surface(dense.field, grid)
    got_v, got_f, _ = band.hull_surface(views, grid, dev)
    assert len(got_f) == len(want_f)
    assert mesh.signed_volume(got_v, got_f) == pytest.approx(mesh.signed_volume(want_v, want_f), rel=1e-3)


def test_dense_surface_is_scikit_images(device):
    # Marching cubes of a field on the whole grid, as a CUDA run meshes every method's result.
    views = make_scene("torus", views=12, size=(320, 240), device=HOST)
    grid = make_grid(views.box_to_world, 45)
    dev = resolve_device(device)
    field = hull.visual_hull(views, grid, dev, StageClock(dev)).field
    want_v, want_f = mesh.extract_surface(field, grid)
    got_v, got_f = band.dense_surface(field, grid, dev)
    offset, _ = cKDTree(want_v).query(got_v)
    assert offset.max() < 1e-3 * grid.voxel_size
    assert len(want_v) - 20 <= len(got_v) <= len(want_v)
    assert mesh.signed_volume(got_v, got_f) == pytest.approx(mesh.signed_volume(want_v, want_f), rel=1e-3)


def test_host_mesh_pads_only_a_field_that_reaches_the_border():
    # Scikit-image meshes the field itself when every border voxel is outside (no padded copy,
    # 4 GB at 1024^3): the mesh is the padded field's, face for face.
    views = make_scene("torus", views=12, size=(320, 240), device=HOST)
    grid = make_grid(views.box_to_world, 37)
    field = hull.visual_hull(views, grid, resolve_device(HOST), StageClock()).field
    assert mesh._outside_on_every_face(field)
    got_v, got_f = mesh.extract_surface(field, grid)
    padded = np.pad(field, 1, constant_values=1.0)
    shift = np.eye(4)
    shift[:3, 3] = -1.0  # the padded grid starts a voxel before the field's
    want_v, want_f = mesh.extract_surface(padded, Grid(padded.shape, grid.grid_to_world @ shift, grid.voxel_size))
    assert got_f.shape == want_f.shape
    np.testing.assert_allclose(got_v[got_f], want_v[want_f], atol=1e-5 * grid.voxel_size)
    # A field that does reach the border is padded: its mesh still closes.
    cut = field[:, :, field.shape[2] // 2:]
    assert not mesh._outside_on_every_face(cut)
    v, f = mesh.extract_surface(cut, Grid(cut.shape, grid.grid_to_world, grid.voxel_size))
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    assert np.all(np.unique(edges, axis=0, return_counts=True)[1] == 2)


def test_host_mesh_of_a_field_with_no_inside_is_empty_and_one_voxel_is_not():
    grid = Grid((6, 5, 4), np.eye(4), 1.0)
    empty_v, empty_f = mesh.extract_surface(np.ones(grid.shape, np.float32), grid)
    assert empty_v.shape == (0, 3) and empty_f.shape == (0, 3)
    field = np.ones(grid.shape, np.float32)
    field[0, 2, 1] = -1.0  # on the border: the padded branch
    v, f = mesh.extract_surface(field, grid)
    assert len(f) > 0 and mesh.signed_volume(v, f) > 0
