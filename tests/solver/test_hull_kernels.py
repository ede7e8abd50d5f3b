"""Every hull kernel against its plain numpy reference, on every device present."""

import numpy as np
import pytest

from volrecon import hull
from volrecon.device import resolve_device, warp
from volrecon.grid import make_grid
from volrecon.resident import upload_views
from volrecon.synthetic import make_scene
from volrecon.viewset import ViewSet

from ..conftest import HOST


def _small_views(seed):
    rng = np.random.default_rng(seed)
    vs = make_scene("torus", views=7, size=(96, 72), device=HOST)
    masks = [m.copy() for m in vs.masks]
    # Unknown blocks and a view cut at the border exercise every branch of the kernels.
    masks[1][10:30, 20:50] = 128
    masks[2][:, :30] = 0
    E = vs.world_to_cam.copy()
    E[3, :3, 3] += rng.normal(0, 0.3, 3)
    return ViewSet(K=vs.K, world_to_cam=E, masks=masks, images=vs.images, bbox=vs.bbox)


def _prepared(seed, device, *, level_zero=False, kernels=None):
    views = _small_views(seed)
    dev = resolve_device(device)
    grid = make_grid(views.box_to_world, 40)
    levels = hull.coverage_levels(views, grid, hull.check_box_in_view(views, grid))
    if level_zero:
        levels[0] = 1  # level 1 has single-pixel blocks: the reference must agree there too
    dv = upload_views(views, dev)
    return views, grid, levels, dv, hull.build_pyramid(views, dv, levels, kernels=kernels)


@pytest.mark.parametrize("seed", [0, 1])
def test_coverage_and_table_match_numpy(device, seed):
    # The Warp kernels on every device; on the CPU also the numpy path that runs there by default.
    for kernels in ([True, False] if device == "cpu" else [True]):
        _check_pyramid(*_prepared(seed, device, level_zero=True, kernels=kernels))


def _check_pyramid(views, grid, levels, dv, pyr):
    cov = pyr.coverage.numpy()
    table = pyr.table.numpy()
    cams = pyr.covers.numpy()
    for v in range(len(views)):
        ref = hull.reference_coverage(views.masks[v], int(levels[v]))
        h, w = ref.shape
        got = cov[cams["cov_offset"][v]: cams["cov_offset"][v] + h * w].reshape(h, w)
        np.testing.assert_allclose(got, ref, atol=1e-6)
        blocks = hull.reference_blocks(views.masks[v], int(levels[v]))
        # An independent count: a reshape-sum rather than the halving adds.
        s = 1 << (int(levels[v]) - 1)
        m = views.masks[v]
        padded = np.ones((-(-m.shape[0] // s) * s, -(-m.shape[1] // s) * s))
        padded[:m.shape[0], :m.shape[1]] = m != 0
        np.testing.assert_array_equal(blocks, padded.reshape(h, s, w, s).sum(axis=(1, 3)))
        sat = np.zeros((h + 1, w + 1), np.int64)
        sat[1:, 1:] = np.cumsum(np.cumsum(blocks, 0), 1)
        got_t = table[cams["table_offset"][v]: cams["table_offset"][v] + (h + 1) * (w + 1)].reshape(h + 1, w + 1)
        np.testing.assert_array_equal(got_t, sat)


@pytest.mark.parametrize("seed", [0, 1])
def test_level_set_matches_numpy_and_coarse_to_fine_matches_brute_force(device, seed):
    views, grid, levels, dv, pyr = _prepared(seed, device, kernels=True)
    brute, _, _ = hull.carve(dv, pyr, grid, brute_force=True)
    brute = brute.numpy()
    ref = hull.reference_level_set(views, grid, levels)
    np.testing.assert_allclose(brute, ref, atol=2e-4)
    field, occ, _ = hull.carve(dv, pyr, grid)
    field, occ = field.numpy(), occ.numpy().view(bool)
    # The coarse passes may only decide cells whose every voxel the brute force saturates.
    np.testing.assert_allclose(field, brute, atol=1e-5)
    np.testing.assert_array_equal(occ, field < 0)
    assert occ.any() and not occ.all()


def test_cell_sizes_cover_grid():
    assert hull.cell_sizes((128, 128, 128)) == [16, 4]
    assert hull.cell_sizes((512, 300, 200)) == [64, 16, 4]
    assert hull.cell_sizes((20, 20, 20)) == [4]


@pytest.mark.parametrize("seed", [0, 1])
def test_object_search_kernel_matches_numpy(device, seed):
    views = _small_views(seed)
    # A box five times the object's: the search halves its cells down to where the object is.
    vast = ViewSet(K=views.K, world_to_cam=views.world_to_cam, masks=views.masks, images=views.images,
                   bbox=views.box_to_world @ np.diag([5.0, 5.0, 5.0, 1.0]))
    for vs in (views, vast):
        tables, blocks = hull._pooled_masks(vs)
        ref_test = hull._cells_seen_empty_numpy(vs, tables, blocks)
        kept_of = hull._search_cells_kept(vs, upload_views(vs, resolve_device(device)))
        for n in (8, 16, 32):
            cells = np.argwhere(np.ones((n, n, n), bool)).astype(np.float64)
            first_round = warp().empty((0, 0, 0), dtype=warp().uint8, device=resolve_device(device).name)
            ref, got = ref_test(cells, n), kept_of(first_round, n).numpy().ravel() == 0
            # float32 may keep a cell on a hair's doubt (its box within 0.01 pixel of a block's
            # edge: 2 cells in 749 here), never let go of one numpy keeps.
            assert not np.any(got & ~ref)
            assert np.count_nonzero(ref & ~got) <= max(4, ref.sum() // 50), n
            assert 0 < ref.sum() < len(cells)
        grid = make_grid(vs.box_to_world, 40)
        got, ref = hull.object_near_depth(vs, grid, resolve_device(device)), hull.object_near_depth(vs, grid)
        # Still a bound from below (to float32's rounding), and where a cell kept on doubt is the
        # nearest, a fine cell nearer.
        assert np.all(got <= ref * (1 + 1e-6))
        np.testing.assert_allclose(got, ref, rtol=0.01)
        # Every round launched, as a GPU runs them (the rounds past the end test no cell).
        np.testing.assert_array_equal(hull._object_near_depth_kernels(vs, resolve_device(device), stop_early=False),
                                      hull._object_near_depth_kernels(vs, resolve_device(device), stop_early=True))


@pytest.mark.parametrize("shape", [(72, 96), (70, 90), (64, 128)])
def test_block_counts_at_every_level_match_a_plain_sum(shape):
    # Blocks of 2, 4 and 8 pixels that divide the image take a faster path than the others.
    rng = np.random.default_rng(7)
    mask = rng.choice(np.array([0, 128, 255], np.uint8), size=shape, p=[0.5, 0.2, 0.3])
    for level in range(1, 6):
        s = 1 << (level - 1)
        padded = np.ones((-(-shape[0] // s) * s, -(-shape[1] // s) * s), np.int64)  # past the edge: unknown
        padded[:shape[0], :shape[1]] = mask != 0
        want = padded.reshape(padded.shape[0] // s, s, padded.shape[1] // s, s).sum(axis=(1, 3))
        np.testing.assert_array_equal(hull.reference_blocks(mask, level), want)


@pytest.mark.parametrize("resolution,camera_inside", [(40, False), (42, False), (40, True)])
def test_near_depth_kernels_match_numpy(device, resolution, camera_inside):
    views = _small_views(1)
    grid = make_grid(views.box_to_world, resolution)
    if camera_inside:  # blocks reaching behind a camera: their corners in front only
        E = views.world_to_cam.copy()
        E[0, :3, 3] = -E[0, :3, :3] @ views.box_to_world[:3, 3]
        views = ViewSet(K=views.K, world_to_cam=E, masks=views.masks, images=views.images, bbox=views.bbox)
    rng = np.random.default_rng(resolution)
    occ = rng.random(grid.shape) < 0.002
    dv = upload_views(views, resolve_device(device))
    want = hull.occupied_near_depth(occ, grid, views)
    assert np.isfinite(want).all() and np.unique(want).size > 1
    wp = warp()
    got = hull.device_occupied_near_depth(wp.array(occ.astype(np.uint8), dtype=wp.uint8, device=dv.device.name),
                                          grid, dv)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)  # float32 sums of world coordinates near 1
    # The object search's cells of the box cut n^3, a corner behind a camera included.
    marked = rng.random((16, 16, 16)) < 0.05
    got = hull.device_blocks_near_depth(wp.array(marked.astype(np.uint8), dtype=wp.uint8, device=dv.device.name),
                                        hull._search_lattice_to_world(views, 16), dv, block=1, in_front_only=False)
    np.testing.assert_allclose(got, hull._cells_near_depth_numpy(views)(np.argwhere(marked).astype(np.float64), 16),
                               rtol=1e-5, atol=1e-6)
    # No block marked, or none that most views see: no depth at all.
    b = hull.OCCUPIED_BLOCK
    none = wp.zeros(tuple(-(-n // b) for n in grid.shape), dtype=wp.uint8, device=dv.device.name)
    assert np.isinf(hull.device_blocks_near_depth(none, grid.grid_to_world, dv)).all()


def test_occupied_near_depth_pools_blocks_as_a_plain_any():
    views = _small_views(0)
    box = views.box_to_world.copy()
    box[:3, :3] = np.eye(3) * np.abs(box[:3, :3]).max()  # a cube about the box's centre
    for resolution in (40, 42):  # 40^3 takes the uint32 path along z: its axes divide by 4
        grid = make_grid(box, resolution)
        assert grid.shape == (resolution,) * 3
        occ = np.zeros(grid.shape, bool)
        occ[tuple(n // 3 for n in grid.shape)] = True
        occ[tuple(n // 2 + 1 for n in grid.shape)] = True
        b = hull.OCCUPIED_BLOCK
        blocks = np.zeros([-(-n // b) for n in grid.shape], bool)
        for idx in np.argwhere(occ):
            blocks[tuple(idx // b)] = True
        want = hull.blocks_near_depth(blocks, grid, views)
        assert np.isfinite(want).all()
        np.testing.assert_array_equal(hull.occupied_near_depth(occ, grid, views), want)
        saved = hull.NEAR_DEPTH_CHUNK
        try:
            hull.NEAR_DEPTH_CHUNK = 1  # a block at a time: the same nearest depths
            np.testing.assert_array_equal(hull.blocks_near_depth(blocks, grid, views), want)
        finally:
            hull.NEAR_DEPTH_CHUNK = saved
