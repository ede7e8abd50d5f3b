"""A result's pieces and the views that see them: hidden pieces are stray, the main body is not."""

import numpy as np
import pytest
from scipy.ndimage import binary_erosion

import volrecon as vr
from volrecon import hull, mesh, pieces
from volrecon.device import resolve_device
from volrecon.grid import make_grid
from volrecon.synthetic import make_scene
from volrecon.timing import StageClock

from ..conftest import HOST


def _sphere_body():
    """The visual hull of a small sphere scene: views, grid, occupancy."""
    views = make_scene("sphere", views=12, size=(96, 72), device=HOST)
    grid = make_grid(views.box_to_world, 24)
    return views, grid, hull.visual_hull(views, grid, resolve_device(HOST), StageClock()).occupancy


def _pieces_of(views, grid, occupancy):
    """The pieces of ``occupancy``, seen through the depth buffers of its own mesh."""
    dev = resolve_device(HOST)
    vertices, faces = mesh.extract_surface(mesh.surface_field(occupancy, None), grid)
    depths = mesh.depth_buffers(views, vertices, faces, dev)
    return pieces.find_pieces(occupancy, grid, views, depths, tolerance=1.5 * grid.voxel_size)


def test_a_piece_inside_a_hollow_is_seen_by_no_view():
    views, grid, body = _sphere_body()
    occupancy = body & ~binary_erosion(body, iterations=4)  # a shell with a hollow inside
    centre = tuple(np.argwhere(body).mean(axis=0).astype(int))
    assert not occupancy[centre]
    occupancy[centre] = True
    found = _pieces_of(views, grid, occupancy)
    assert found.count == 2
    inner = found.labels[centre]
    assert found.seen_by[inner - 1] == 0 and found.voxels[inner - 1] == 1
    assert found.seen_by[2 - inner] == len(views)  # the shell: every view
    np.testing.assert_array_equal(pieces.stray_pieces(found, len(views)), [inner])


def test_a_speck_beside_the_body_is_seen_yet_dropped():
    """A lone voxel one voxel off the sphere's surface: within the tolerance of the body's depth
    in every view that sees that side, so no longer stray by the views alone; it fits in 2x2x2
    voxels, so it is a speck. Pieces of 2 x 3 voxels are not."""
    views, grid, body = _sphere_body()
    occupancy = body.copy()
    top = np.argwhere(body)[np.argmax(np.argwhere(body)[:, 2])]
    speck = (top[0], top[1], top[2] + 2)
    assert not body[speck]
    occupancy[speck] = True
    found = _pieces_of(views, grid, occupancy)
    assert found.count == 2
    label = found.labels[speck]
    assert 2 * found.seen_by[label - 1] >= len(views)  # not stray by the views
    np.testing.assert_array_equal(found.extent[label - 1], [1, 1, 1])
    np.testing.assert_array_equal(pieces.speck_pieces(found), [label])
    np.testing.assert_array_equal(pieces.pieces_to_drop(found, len(views)), [label])
    bar = pieces.Pieces(labels=np.zeros((4, 4, 4), np.int32), count=2, seen_by=np.array([9, 9]),
                        voxels=np.array([500, 6]), extent=np.array([[9, 9, 9], [2, 3, 1]]))
    assert len(pieces.speck_pieces(bar)) == 0


def test_the_most_seen_piece_is_never_stray():
    labels = np.zeros((4, 4, 4), np.int32)
    found = pieces.Pieces(labels=labels, count=3, seen_by=np.array([1, 2, 2]), voxels=np.array([9, 3, 5]))
    np.testing.assert_array_equal(pieces.stray_pieces(found, 10), [1, 2])  # piece 3: most seen, then largest


def test_pieces_dropped_already_are_neither_asked_about_nor_the_most_seen():
    # Piece 1, a speck gone before the mesh was drawn, "seen" by most views; 2 and 3 seen by few.
    found = pieces.Pieces(labels=np.zeros((4, 4, 4), np.int32), count=3, seen_by=np.array([9, 1, 2]),
                          voxels=np.array([8, 30, 20]), extent=np.array([[2, 2, 2], [5, 5, 5], [4, 4, 4]]))
    np.testing.assert_array_equal(pieces.pieces_to_drop(found, 10), [2, 3])  # piece 1 the most seen
    np.testing.assert_array_equal(pieces.pieces_to_drop(found, 10, dropped=[1]), [2])  # 3: most seen left
    np.testing.assert_array_equal(pieces.stray_pieces(found, 10, dropped=[1]), [2])
    assert len(pieces.speck_pieces(found, dropped=[1])) == 0


def test_reconstruct_reports_pieces_and_keeps_them_when_asked():
    views = make_scene("torus", views=12, size=(96, 72), device=HOST)
    run = vr.reconstruct(views, resolution=24, device=HOST, colors=False)
    assert run.report["pieces"] == {"count": 1, "seen_by_fewer_than_half": 0, "specks": 0, "kept_all": False,
                                    "dropped": 0, "dropped_voxels": 0}
    kept = vr.reconstruct(views, resolution=24, device=HOST, colors=False, keep_pieces=True)
    assert kept.report["pieces"]["kept_all"] is True
    np.testing.assert_array_equal(kept.occupancy, run.occupancy)


def test_voxels_per_piece_counted_by_slabs(monkeypatch):
    # The counts are taken a slab of labels at a time (bincount's int64 copy of every label would
    # be 7 GB at 1024^3): slabs that split pieces give the whole-array counts.
    rng = np.random.default_rng(3)
    labels = rng.integers(0, 6, size=(9, 7, 5)).astype(np.int32)
    monkeypatch.setattr(pieces, "COUNT_SLAB_VOXELS", 17)
    assert np.array_equal(pieces._label_counts(labels, 5), np.bincount(labels.ravel(), minlength=6)[1:])



def _both_ways(views, grid, occupancy, device):
    """The pieces of ``occupancy`` by the kernels on ``device`` and by scipy and numpy, both seen
    through the depth buffers of its own mesh."""
    vertices, faces = mesh.extract_surface(mesh.surface_field(occupancy, None), grid)
    maps, depth = mesh.depth_buffers(views, vertices, faces, device, keep_on_device=True)
    tolerance = 1.5 * grid.voxel_size
    return (pieces.find_pieces(occupancy, grid, views, depth, tolerance=tolerance, device=device),
            pieces.find_pieces(occupancy, grid, views, maps, tolerance=tolerance))


def test_the_kernels_label_and_ask_the_views_as_scipy_and_numpy_do(device):
    """The device path against the host's: random blobs (over a hundred pieces, two joined only
    at a corner, some on the grid's faces) numbered as scipy.ndimage.label numbers them, with
    the same sizes, boxes and views that see them; the shell with a voxel in its hollow too."""
    from scipy.ndimage import gaussian_filter

    dev = resolve_device(device)
    views = make_scene("sphere", views=12, size=(96, 72), device=HOST)
    grid = make_grid(views.box_to_world, 40)
    blobs = gaussian_filter(np.random.default_rng(3).random(grid.shape), 1.0) > 0.54
    blobs[4:8, 4:8, 4:8] = False
    blobs[5, 5, 5] = blobs[6, 6, 6] = True  # one piece through a corner
    got, want = _both_ways(views, grid, blobs, dev)
    assert want.count > 100 and blobs[0].any() and blobs[:, :, -1].any()
    assert want.labels[5, 5, 5] == want.labels[6, 6, 6] > 0
    assert got.count == want.count
    np.testing.assert_array_equal(got.labels, want.labels)
    np.testing.assert_array_equal(got.voxels, want.voxels)
    np.testing.assert_array_equal(got.extent, want.extent)
    assert want.seen_by.min() < 6 < want.seen_by.max()  # pieces hidden behind others from half the views or more
    np.testing.assert_array_equal(got.seen_by, want.seen_by)
    _, small_grid, body = _sphere_body()
    shell = body & ~binary_erosion(body, iterations=4)
    shell[tuple(np.argwhere(body).mean(axis=0).astype(int))] = True
    got, want = _both_ways(views, small_grid, shell, dev)
    assert want.count == 2 and sorted(want.seen_by) == [0, len(views)]
    np.testing.assert_array_equal(got.labels, want.labels)
    np.testing.assert_array_equal(got.seen_by, want.seen_by)
    one, _ = _both_ways(views, small_grid, body, dev)
    assert one.count == 1 and one.seen_by is None and one.voxels[0] == body.sum()


@pytest.mark.parametrize("boxed_share", [1 / 8, 0.0])
def test_specks_go_before_the_mesh_is_made_and_stray_pieces_after(device, boxed_share, monkeypatch):
    """The run's mesh stage drops a speck before it makes the mesh and a stray piece (a 3^3 block
    in a hollow, no speck) after the views are asked: the mesh, depth buffers and report are
    those of the field without both, on every device, the pieces cleared box by box or by one
    pass over the grid."""
    import sys

    from volrecon.reconstruct import _mesh_without_stray_pieces

    monkeypatch.setattr(sys.modules["volrecon.reconstruct"], "BOXED_SHARE", boxed_share)
    dev = resolve_device(device)
    views, grid, body = _sphere_body()
    shell = body & ~binary_erosion(body, iterations=4)
    centre = tuple(np.argwhere(body).mean(axis=0).astype(int))
    occupancy = shell.copy()
    inner = tuple(slice(c - 1, c + 2) for c in centre)
    occupancy[inner] = True
    top = np.argwhere(body)[np.argmax(np.argwhere(body)[:, 2])]
    speck = (top[0], top[1], top[2] + 2)
    occupancy[speck] = True
    field = mesh.surface_field(occupancy, None)
    given = occupancy.copy(), field.copy()
    occ, out_field, vertices, faces, depths, report = _mesh_without_stray_pieces(
        views, grid, dev, occupancy, field, keep=False, clock=StageClock())
    np.testing.assert_array_equal(occupancy, given[0])  # the inputs are not changed
    np.testing.assert_array_equal(field, given[1])
    np.testing.assert_array_equal(occ, shell)
    gone = occupancy & ~shell
    want_field = np.where(gone, np.maximum(field, np.float32(0.5)), field)
    np.testing.assert_array_equal(out_field, want_field)
    want_vertices, want_faces = mesh.extract_surface(want_field, grid, device=dev)
    np.testing.assert_array_equal(vertices, want_vertices)
    np.testing.assert_array_equal(faces, want_faces)
    want_maps = mesh.depth_buffers(views, want_vertices, want_faces, dev, closed=True)
    for got_map, want_map in zip(depths[0], want_maps):
        np.testing.assert_array_equal(got_map, want_map)
    assert report == {"count": 3, "seen_by_fewer_than_half": 1, "specks": 1, "kept_all": False, "dropped": 2,
                      "dropped_voxels": 28}
    kept = _mesh_without_stray_pieces(views, grid, dev, occupancy, field, keep=True, clock=StageClock())
    np.testing.assert_array_equal(kept[0], occupancy)
    assert kept[5] == {"count": 3, "seen_by_fewer_than_half": 1, "specks": 1, "kept_all": True, "dropped": 0,
                       "dropped_voxels": 0}
