"""Space Carving: the sweep kernels against the voxel-by-voxel reference, the photo-hull property."""

import numpy as np
import pytest

import volrecon as vr
from volrecon.methods.space_carving import carving
from volrecon.methods.space_carving import kernels as sc_kernels
from volrecon.device import resolve_device, warp
from volrecon.errors import InputError
from volrecon.grid import make_grid
from volrecon.sampling import project_points

from ..conftest import HOST
from .conftest import scene_with_hull


wp = warp()


@wp.kernel
def _cover_both_ways(plane: sc_kernels.SweepPlane, cams: sc_kernels.SweepCameras,
                     occupancy: wp.array3d(dtype=wp.uint8), masks: wp.array(dtype=wp.uint8),
                     cells: wp.array(dtype=wp.uint8), walked: wp.array2d(dtype=wp.int32),
                     fast: wp.array2d(dtype=wp.int32), skipped: wp.array2d(dtype=wp.int32)):
    """Per (cell, view) of an inconsistent voxel: the cover test with every line walked, with
    the staying slabs' shortcut, and whether the shortcut decided."""
    t, i = wp.tid()
    if int(cells[t]) != sc_kernels.CELL_CARVE:
        return
    v = sc_kernels.plane_voxel(plane.axis, plane.index, t, plane.nb)
    walked[t, i] = int(sc_kernels.leaves_pixel_bare(plane, cams, occupancy, masks, cells, t, i, 0))
    fast[t, i] = int(sc_kernels.leaves_pixel_bare(plane, cams, occupancy, masks, cells, t, i, 1))
    cam = cams.cameras[i]
    pw = wp.transform_point(cams.g2w, wp.vec3(float(v[0]) + 0.5, float(v[1]) + 0.5, float(v[2]) + 0.5))
    x = sc_kernels.pixel_in_view(cam, pw)
    if x[2] > 0.0:
        fp = sc_kernels.footprint(x[0], x[1], 0.5 * cam.focal * cams.voxel_size / x[2], cam.width, cam.height)
        skipped[t, i] = int(sc_kernels.footprint_rays_meet_staying_voxels(occupancy, cells, plane, cams, cam,
                                                                           cams.cam_grid[i], v, fp, x[2]))


@pytest.fixture(scope="module")
def small_cup():
    return scene_with_hull("cup", views=8, size=(80, 60), resolution=14)


@pytest.fixture(scope="module")
def small_sphere():
    return scene_with_hull("sphere", views=12, size=(120, 90), resolution=20)


@pytest.mark.parametrize("options", [
    dict(),  # the paper's test: std per channel, from the visual hull
    dict(consistency="chi2", sigma0=0.03, min_cameras=3),
    dict(consistency="std", threshold=0.2),  # looser: some voxels survive, with colours
    dict(consistency="adaptive", threshold=0.12, texture_factor=1.0),  # plus the footprints' own spread
    dict(consistency="std", threshold=0.2, max_view_angle_deg=60.0),  # grazing cameras left out
    dict(consistency="std", threshold=0.05),  # most voxels inconsistent: the object pixels' rays keep some
    dict(consistency="std", cover_silhouettes=False),  # the paper's sweeps alone
], ids=["default", "chi2", "std-loose", "adaptive", "normal-angle", "covering", "no-cover"])
def test_sweeps_match_reference(device, small_cup, options):
    views, grid, hull_occ, _ = small_cup
    opts = carving.CarvingOptions(**options)
    dev = resolve_device(device)
    got = carving.carve(views, grid, hull_occ, dev, options=opts)
    want = carving.reference_carve(views, grid, hull_occ, opts, skip_hidden=carving.skips_hidden_marks(dev))
    assert got.report["per_sweep"] == want.report["per_sweep"]
    assert got.report["kept_covering"] == want.report["kept_covering"]
    if options.get("threshold") == 0.05:
        assert got.report["kept_covering"] > 10  # the cover test ran and decided
    np.testing.assert_array_equal(got.occupancy, want.occupancy)
    np.testing.assert_array_equal(got.colour_n, want.colour_n)
    np.testing.assert_allclose(got.colour_sum, want.colour_sum, atol=1e-4)
    np.testing.assert_allclose(got.colour_sq, want.colour_sq, atol=1e-4)
    assert got.report["converged"]
    assert hull_occ.sum() > got.occupancy.sum()  # something was carved: the comparison is not vacuous


def test_marks_only_where_a_later_voxel_reads_them_carve_the_same(small_cup):
    """Kept voxels mark only the views whose marks a voxel of a later plane may read (in its
    beam, its footprint meeting theirs): the same carving and colours as marking every view on
    the swept side, with fewer marks."""
    views, grid, hull_occ, _ = small_cup
    opts = carving.CarvingOptions(consistency="std", threshold=0.2)
    fewer = carving.reference_carve(views, grid, hull_occ, opts)
    every = carving.reference_carve(views, grid, hull_occ, opts, every_mark=True)
    assert fewer.report["per_sweep"] == every.report["per_sweep"]
    np.testing.assert_array_equal(fewer.occupancy, every.occupancy)
    np.testing.assert_array_equal(fewer.colour_n, every.colour_n)
    np.testing.assert_array_equal(fewer.colour_sum, every.colour_sum)
    assert hull_occ.sum() > fewer.occupancy.sum()


@pytest.mark.parametrize("by_view", [True, False], ids=["thread-per-view", "thread-per-cell"])
def test_both_cover_kernels_match_reference(device, small_cup, monkeypatch, by_view):
    """The cover test's two kernels (a GPU's thread per cell and view, the CPU's per cell with
    its views in turn), each on every device, against the reference, where it keeps many voxels."""
    views, grid, hull_occ, _ = small_cup
    monkeypatch.setattr(carving, "cover_by_view", lambda dev: by_view)
    opts = carving.CarvingOptions(consistency="std", threshold=0.05)
    dev = resolve_device(device)
    got = carving.carve(views, grid, hull_occ, dev, options=opts)
    want = carving.reference_carve(views, grid, hull_occ, opts, skip_hidden=carving.skips_hidden_marks(dev))
    assert got.report["kept_covering"] == want.report["kept_covering"] > 10
    assert got.report["per_sweep"] == want.report["per_sweep"]
    np.testing.assert_array_equal(got.occupancy, want.occupancy)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_staying_slabs_shortcut_gives_the_walks_answer(device, small_sphere, axis):
    """The cover test's shortcut (lines sure to meet voxels that stay are not walked) answers as
    the walks do, for every inconsistent voxel of a middle plane and every view, and
    decides a good share of them (else this compares nothing)."""
    views, grid, hull_occ, _ = small_sphere
    dev = resolve_device(device)
    shape = tuple(int(n) for n in grid.shape)
    occ = np.ascontiguousarray(hull_occ, np.uint8)
    sv = carving._SweepViews(views, grid, dev, use_masks=True)
    cams = sv.sweep_cameras(grid, *carving._occupied_range(wp.array(occ, dtype=wp.uint8, device=dev.name)))
    plane = carving.sweep_plane(axis, 1, shape[axis] // 2, shape[(axis + 1) % 3])
    # The plane's surface voxels judged inconsistent, its inner ones consistent, as cells
    # t = b + nb c (b along axis + 1, c along axis + 2: plane_voxel's order).
    in_plane_order = lambda a: np.moveaxis(a, axis, 0)[plane.index].T if axis == 1 else np.moveaxis(a, axis, 0)[plane.index]
    on_plane, inner = in_plane_order(occ.astype(bool)), in_plane_order(_inner_voxels(hull_occ))
    cells_h = np.where(on_plane, np.where(inner, int(sc_kernels.CELL_KEEP), int(sc_kernels.CELL_CARVE)), 0).astype(np.uint8).T.ravel()
    cells = wp.array(cells_h, dtype=wp.uint8, device=dev.name)
    n_cells = cells_h.size
    out = [wp.zeros((n_cells, len(views)), dtype=wp.int32, device=dev.name) for _ in range(3)]
    wp.launch(_cover_both_ways, dim=(n_cells, len(views)), device=dev.name,
              inputs=[plane, cams, wp.array(occ, dtype=wp.uint8, device=dev.name), sv.dv.masks, cells] + out)
    walked, fast, skipped = (a.numpy() for a in out)
    carve_cells = cells_h == int(sc_kernels.CELL_CARVE)
    assert carve_cells.sum() > 20
    np.testing.assert_array_equal(fast, walked)
    assert skipped[carve_cells].mean() > 0.05, skipped[carve_cells].mean()
    assert not walked[skipped == 1].any()


@pytest.mark.parametrize("axis, sign", [(0, 1), (1, -1), (0, -1)])
def test_hidden_voxels_mark_nothing(device, small_sphere, axis, sign):
    """One plane applied on fresh marks: the kept voxels mark their footprints in the views on
    the swept side that a later voxel may read; with skip_hidden, except those whose near block
    on the plane and the planes before it all stays (the reference's test). Those hidden voxels
    had pixels of their own. (The ring's cameras lie in no z sweep's beam: those mark nothing.)"""
    views, grid, hull_occ, _ = small_sphere
    dev = resolve_device(device)
    shape = tuple(int(n) for n in grid.shape)
    sv = carving._SweepViews(views, grid, dev, use_masks=True)
    occ_d = wp.array(np.ascontiguousarray(hull_occ, np.uint8), dtype=wp.uint8, device=dev.name)
    cams = sv.sweep_cameras(grid, *carving._occupied_range(occ_d))
    plane = carving.sweep_plane(axis, sign, shape[axis] // 2, shape[(axis + 1) % 3])
    on_plane = [v for v in np.argwhere(hull_occ) if v[axis] == plane.index]
    cells_h = np.zeros(shape[(axis + 1) % 3] * shape[(axis + 2) % 3], np.uint8)
    for v in on_plane:
        b, c = v[(axis + 1) % 3], v[(axis + 2) % 3]
        cells_h[c * plane.nb + b] = int(sc_kernels.CELL_KEEP)  # every voxel of the plane consistent
    cells_d = wp.array(cells_h, dtype=wp.uint8, device=dev.name)
    every_view = wp.ones(len(views), dtype=wp.uint8, device=dev.name)

    def kernel_marks(skip_hidden: int) -> np.ndarray:
        marks = wp.zeros(sv.num_pixels, dtype=wp.uint8, device=dev.name)
        counters = [wp.zeros(1, dtype=wp.int32, device=dev.name) for _ in range(2)]
        wp.launch(sc_kernels.apply_plane, dim=len(cells_h), device=dev.name,
                  inputs=[0, plane, cams, every_view, cells_d, occ_d, marks] + counters
                  + [skip_hidden, wp.zeros(1, dtype=wp.int32, device=dev.name), -1])
        return marks.numpy()

    P = views.projection_matrices().astype(np.float32)  # as reference_carve takes them
    focal = np.sqrt(views.K[:, 0, 0] * views.K[:, 1, 1]).astype(np.float32)
    cam_grid = grid.to_grid(views.camera_centers()).astype(np.float32)
    g2w = grid.grid_to_world.astype(np.float32)

    def reference_marks(hidden_ones_mark: bool, every_mark: bool = False) -> np.ndarray:
        marks_h = [np.zeros((h, w), np.uint8) for w, h in views.image_sizes]
        for v in on_plane:
            if hidden_ones_mark or not carving._reference_hidden(hull_occ, v, axis, sign):
                carving._reference_mark(marks_h, v, axis, sign, views, grid, P, g2w, cam_grid, focal, every_mark)
        return np.concatenate([m.ravel() for m in marks_h])

    hidden = sum(carving._reference_hidden(hull_occ, v, axis, sign) for v in on_plane)
    assert 0 < hidden < len(on_plane)
    want_skipped, want_all = reference_marks(hidden_ones_mark=False), reference_marks(hidden_ones_mark=True)
    np.testing.assert_array_equal(kernel_marks(1), want_skipped)
    np.testing.assert_array_equal(kernel_marks(0), want_all)
    assert want_skipped.sum() < want_all.sum()  # the hidden voxels had pixels of their own
    assert want_all.sum() < reference_marks(True, every_mark=True).sum()  # views no later voxel reads


def _inner_voxels(occ: np.ndarray) -> np.ndarray:
    """Occupied voxels whose six neighbours are occupied (outside the grid counts as empty)."""
    padded = np.pad(np.asarray(occ, bool), 1)
    inner = padded[1:-1, 1:-1, 1:-1].copy()
    for a in range(3):
        for step in (1, -1):
            inner &= np.roll(padded, step, axis=a)[1:-1, 1:-1, 1:-1]
    return inner


@pytest.mark.parametrize("options", [dict(consistency="std", threshold=0.2), dict(consistency="chi2", sigma0=0.05)],
                         ids=["std", "chi2"])
def test_seen_through_voxels_match_reference(device, small_cup, options):
    """Voxels the stereo saw through: SEEN_DEEP ones carved whatever their colours (unless an
    object pixel needs them), SEEN_SKIN ones judged against free_space_factor of the threshold."""
    views, grid, hull_occ, _ = small_cup
    rng = np.random.default_rng(3)
    seen = np.where(hull_occ, rng.choice([carving.SEEN_NONE, carving.SEEN_SKIN, carving.SEEN_DEEP], size=grid.shape,
                                         p=[0.6, 0.25, 0.15]), carving.SEEN_NONE).astype(np.uint8)
    opts = carving.CarvingOptions(**options)
    dev = resolve_device(device)
    got = carving.carve(views, grid, hull_occ, dev, options=opts, seen_through=seen)
    want = carving.reference_carve(views, grid, hull_occ, opts, seen_through=seen, skip_hidden=carving.skips_hidden_marks(dev))
    assert got.report["per_sweep"] == want.report["per_sweep"]
    assert got.report["kept_covering"] == want.report["kept_covering"]
    np.testing.assert_array_equal(got.occupancy, want.occupancy)
    np.testing.assert_array_equal(got.colour_n, want.colour_n)
    assert got.report["seen_through_voxels"] == [int(((seen == c) & hull_occ).sum())
                                                 for c in (carving.SEEN_SKIN, carving.SEEN_DEEP)]
    colours_alone = carving.carve(views, grid, hull_occ, dev, options=opts)
    assert got.occupancy.sum() < colours_alone.occupancy.sum()  # the classes carved more


def test_counts_hold_when_planes_carve_thousands(device, sphere_views):
    """Every voxel of a 105^3 box seen through (SEEN_DEEP) is carved, a plane of 11025 at a
    time, with 24 views: enough work that the CPU splits each plane over its cores. The report's
    counts are every one of them (CPU atomics across threads lose counts, so the host counts the
    cells there)."""
    grid = make_grid(sphere_views.box_to_world, 105)
    start = np.ones(grid.shape, bool)
    seen = np.full(grid.shape, carving.SEEN_DEEP, np.uint8)
    opts = carving.CarvingOptions(consistency="std", cover_silhouettes=False)
    got = carving.carve(sphere_views, grid, start, resolve_device(device), options=opts, seen_through=seen)
    assert not got.occupancy.any()
    assert got.report["carved_voxels"] == start.size
    assert sum(got.report["per_sweep"][0]) == start.size and got.report["converged"]

def test_chi2_limits_are_the_chi_square_quantiles():
    from scipy.stats import chi2

    for confidence in (0.5, 0.9, 0.99, 0.999):
        limits = carving.chi2_limits(120, confidence)
        k = np.arange(2, 121)
        np.testing.assert_allclose(limits[2:], chi2.ppf(confidence, 3 * (k - 1)), rtol=1e-6)
        assert (limits[:2] == 0).all()


def test_seen_through_classes():
    hull = np.zeros((12, 12, 12), bool)
    hull[2:10, 2:10, 2:10] = True
    free = np.zeros(hull.shape)
    free[3, 5, 5] = free[6, 6, 6] = 4.0  # one in the skin, one deep
    free[6, 5, 5] = 2.0  # too few views
    free[0, 0, 0] = 9.0  # off the hull
    options = carving.CarvingOptions(free_space_views=3, free_space_skin_voxels=2.5)
    got = carving.seen_through_classes(free, hull, options)
    assert got.dtype == np.uint8 and got[3, 5, 5] == carving.SEEN_SKIN and got[6, 6, 6] == carving.SEEN_DEEP
    assert np.count_nonzero(got) == 2
    with pytest.raises(InputError, match="shape"):
        carving.seen_through_classes(free[:-1], hull, options)


def test_box_start_matches_reference(device, small_sphere):
    """From the box the masks are ignored; a background that changes per view carves away."""
    views, grid, _, _ = small_sphere
    views = _noisy_background(views)
    opts = carving.CarvingOptions(start="box", consistency="std", threshold=0.1, min_cameras=3)
    box = np.ones(grid.shape, bool)
    dev = resolve_device(device)
    got = carving.carve(views, grid, box, dev, options=opts)
    want = carving.reference_carve(views, grid, box, opts, skip_hidden=carving.skips_hidden_marks(dev))
    np.testing.assert_array_equal(got.occupancy, want.occupancy)
    assert got.report["per_sweep"] == want.report["per_sweep"]


def _noisy_background(views):
    """The same views with a different background colour in each photo (the gargoyle's trick).
    Flat, not per-pixel noise: a footprint's mean of noise is nearly the same grey in every view."""
    rng = np.random.default_rng(7)
    images = []
    for image, mask in zip(views.images, views.masks):
        backdrop = rng.random(3).astype(np.float32)
        images.append(np.where((mask == 0)[..., None], backdrop, image).astype(np.float32))
    return vr.ViewSet(K=views.K, world_to_cam=views.world_to_cam, masks=list(views.masks), images=images,
                      bbox=views.box_to_world, ground_truth=views.ground_truth)


def test_box_start_segments_the_object(small_sphere):
    views, grid, hull_occ, _ = small_sphere
    views = _noisy_background(views)
    got = carving.carve(views, grid, np.ones(grid.shape, bool), resolve_device(HOST),
                        options=carving.CarvingOptions(start="box", consistency="std", threshold=0.1, min_cameras=3))
    truth = views.ground_truth.occupancy(grid)
    outside_hull = got.occupancy & ~hull_occ
    # Nearly all of the box outside the hull is carved by photo-consistency alone (2.5 % is left
    # at 20^3 from 12 views of 120x90).
    assert outside_hull.sum() < 0.05 * (~hull_occ).sum()
    assert vr.metrics.occupancy_iou(got.occupancy, truth) > 0.85


def _visibility_from_shape(views, grid, occ, use_masks=True):
    """For every kept voxel and camera: does the camera see it in its beam's sweep, by the marks
    the final shape lays down, and with what footprint colour. Computed from the shape alone,
    independently of the sweeps."""
    P = views.projection_matrices()
    cams = grid.to_grid(views.camera_centers())
    focal = 0.5 * (views.K[:, 0, 0] + views.K[:, 1, 1])
    kept = np.argwhere(occ)
    centres_grid = kept + 0.5
    centres = grid.voxel_centers(kept)
    seen = np.zeros((len(kept), len(views)), bool)
    colours = {}
    for c in range(len(views)):
        w, h = views.image_sizes[c]
        u, y, z, front = project_points(P[c], centres, z_min=0.0)
        inside = front & (u >= 0) & (y >= 0) & (u < w) & (y < h)
        d = cams[c] - centres_grid
        dominant = np.argmax(np.abs(d), axis=1)
        fps = {}
        for axis in range(3):
            for sign in (1, -1):
                order = kept[:, axis] if sign > 0 else grid.shape[axis] - 1 - kept[:, axis]
                marker = inside & (d[:, axis] * sign < 0)
                first = np.full((h, w), np.iinfo(np.int64).max)
                for i in np.flatnonzero(marker):
                    x0, x1, y0, y1 = carving._reference_footprint((u[i], y[i], z[i]),
                                                                  0.5 * focal[c] * grid.voxel_size / z[i], (w, h))
                    fps[i] = (x0, x1, y0, y1)
                    block = first[y0:y1 + 1, x0:x1 + 1]
                    np.minimum(block, order[i], out=block)
                in_beam = marker & (dominant == axis)
                px, py = u.astype(int), y.astype(int)
                visible = in_beam & (first[np.clip(py, 0, h - 1), np.clip(px, 0, w - 1)] >= order)
                seen[:, c] |= visible
                for i in np.flatnonzero(visible):
                    colours[(i, c)] = carving._reference_colour(views.images[c], views.masks[c], use_masks, fps[i],
                                                                first < order[i], (px[i], py[i]))[0]
    return kept, seen, colours


def _footprint_cover(views, grid, occupancy):
    """Per view, the object pixels that the footprints of ``occupancy``'s voxels cover."""
    centres = grid.voxel_centers(np.argwhere(occupancy))
    focal = np.sqrt(views.K[:, 0, 0] * views.K[:, 1, 1])
    covered = []
    for cam, (w, h) in enumerate(views.image_sizes):
        u, y, z, front = project_points(views.projection_matrices()[cam], centres, z_min=0.0)
        r = 0.5 * focal[cam] * grid.voxel_size / z
        hit = np.zeros((h, w), bool)
        for uu, yy, rr in zip(u[front], y[front], r[front]):
            x0, x1, y0, y1 = carving._reference_footprint((uu, yy, 0.0), rr, (w, h))
            hit[y0:y1 + 1, x0:x1 + 1] = True
        covered.append(hit & (views.masks[cam] == 255))
    return covered


def test_object_pixels_stay_covered(small_sphere):
    """Definition 2: every object pixel shows the shape. At a threshold that finds nearly every
    voxel inconsistent, the sweeps alone carve the sphere away; with the cover test the kept
    voxels' footprints still cover the object pixels the hull's covered."""
    views, grid, hull_occ, _ = small_sphere
    dev = resolve_device(HOST)
    bare = carving.carve(views, grid, hull_occ, dev, options=carving.CarvingOptions(
        consistency="std", threshold=0.03, cover_silhouettes=False))
    kept = carving.carve(views, grid, hull_occ, dev, options=carving.CarvingOptions(consistency="std", threshold=0.03))
    assert bare.report["kept_voxels"] < 0.02 * hull_occ.sum()
    assert kept.report["kept_covering"] > 0 and kept.report["kept_voxels"] < 0.5 * hull_occ.sum()
    for want, got in zip(_footprint_cover(views, grid, hull_occ), _footprint_cover(views, grid, kept.occupancy)):
        assert not (got & ~want).any()
        assert got.sum() >= 0.95 * want.sum(), (got.sum(), want.sum())  # measured: 0.969


def test_photo_hull_property(small_sphere):
    """No voxel of the result is photo-inconsistent from the cameras that see it, and carving the
    result again changes nothing."""
    views, grid, hull_occ, _ = small_sphere
    opts = carving.CarvingOptions(consistency="std", threshold=0.12)
    dev = resolve_device(HOST)
    result = carving.carve(views, grid, hull_occ, dev, options=opts)
    assert result.report["converged"] and result.report["carved_voxels"] > 0
    assert result.report["kept_voxels"] > 0.8 * hull_occ.sum()
    again = carving.carve(views, grid, result.occupancy, dev, options=opts)
    assert again.report["carved_voxels"] == 0
    np.testing.assert_array_equal(again.occupancy, result.occupancy)

    kept, seen, footprint_colours = _visibility_from_shape(views, grid, result.occupancy)
    surface = set(map(tuple, carving.surface_voxels(result.occupancy)))
    checked = 0
    for i, v in enumerate(map(tuple, kept)):
        if v not in surface:
            continue
        colours = [footprint_colours[(i, c)] for c in np.flatnonzero(seen[i])]
        assert len(colours) == result.colour_n[v], v  # the sweeps saw it from exactly these cameras
        if len(colours) >= opts.min_cameras:
            assert np.std(colours, axis=0, ddof=1).max() <= opts.threshold + 1e-6, v
            np.testing.assert_allclose(np.mean(colours, axis=0), result.mean_colours(np.array([v]))[0], atol=1e-5)
            checked += 1
    assert checked > 100


def test_reconstruct_space_carving(sphere_views):
    res = vr.reconstruct(sphere_views, method="space_carving", resolution=32, device=HOST)
    r = res.report
    assert r["method"] == "space_carving"
    carved = r["carved"]
    assert carved["converged"] and carved["kept_voxels"] == int(res.occupancy.sum())
    assert carved["start_voxels"] - carved["kept_voxels"] == carved["carved_voxels"]
    assert len(carved["per_sweep"]) == carved["rounds"] and all(len(s) == 6 for s in carved["per_sweep"])
    assert "sweeps" in r["seconds"]
    assert res.colors is not None and res.colors.shape == res.vertices.shape
    assert res.surface_voxels.shape[1] == 3 and res.voxel_colors.shape == res.surface_voxels.shape
    assert res.occupancy[tuple(res.surface_voxels.T)].all()
    assert r["metrics"]["iou"] > 0.9
    # The coloured voxels redraw the photos: far closer than a flat grey would.
    assert r["metrics"]["colour_error_coverage"] > 0.95
    grey = np.mean([np.abs(im[m == 255] - 0.5).mean() for im, m in zip(sphere_views.images, sphere_views.masks)])
    assert r["metrics"]["colour_error_mean"] < 0.25 * grey


def test_options_are_checked(sphere_views):
    for bad in (dict(consistency="ncc"), dict(threshold=0), dict(min_cameras=1), dict(start="sphere"),
                dict(confidence=1.0), dict(max_rounds=0)):
        with pytest.raises(InputError):
            vr.reconstruct(sphere_views, method="space_carving", resolution=16, device=HOST, **bad)
    with pytest.raises(InputError, match="unknown option"):
        vr.reconstruct(sphere_views, method="space_carving", resolution=16, device=HOST, projection="iterative")
    masks_only = vr.ViewSet(K=sphere_views.K, world_to_cam=sphere_views.world_to_cam, masks=sphere_views.masks,
                            bbox=sphere_views.box_to_world)
    with pytest.raises(InputError, match="photos"):
        vr.reconstruct(masks_only, method="space_carving", resolution=16, device=HOST)


def test_middlebury_dino():
    """The real dino photos (turntable light, sensor noise) at 64^3, defaults: the silhouettes
    kept (mean IoU 0.982; the hull's 0.986)."""
    from ..conftest import DINO

    views = vr.load_views(DINO)
    res = vr.reconstruct(views, method="space_carving", resolution=64, device=HOST)
    r, m = res.report, res.report["metrics"]
    print(f"dino 64^3 space carving: kept {r['carved']['kept_voxels']} of {r['carved']['start_voxels']}, "
          f"{r['carved']['rounds']} rounds, silhouette IoU min {m['silhouette_iou_min']:.4f} mean "
          f"{m['silhouette_iou_mean']:.4f}, colour error {m['colour_error_mean']:.4f}")
    assert r["carved"]["converged"] and r["carved"]["carved_voxels"] > 0
    assert m["silhouette_iou_mean"] > 0.975 and m["colour_error_mean"] < 0.07


def test_cup_concavity_is_carved():
    """sample:cup at 64^3 from 36 views of 400x300. The paper's colour test alone barely carves the
    cap the hull puts over the cavity (IoU 0.358 against the hull's 0.354); with the stereo's free
    space (the default) 0.681, 2.2 % of the true voxels lost and 76 % of the hull's air carved."""
    from volrecon.synthetic import make_scene

    views = make_scene("cup", views=36, size=(400, 300), device=HOST)
    hull_run = vr.reconstruct(views, method="visual_hull", resolution=64, device=HOST, colors=False)
    colours_alone = vr.reconstruct(views, method="space_carving", resolution=64, device=HOST, colors=False,
                                   free_space_views=0)
    run = vr.reconstruct(views, method="space_carving", resolution=64, device=HOST)
    truth = views.ground_truth.occupancy(make_grid(views.box_to_world, 64))
    air = hull_run.occupancy & ~truth
    print(f"cup 64^3: IoU {run.report['metrics']['iou']:.4f} (colours alone "
          f"{colours_alone.report['metrics']['iou']:.4f}, hull {hull_run.report['metrics']['iou']:.4f}), true "
          f"voxels lost {(truth & ~run.occupancy).sum() / truth.sum():.4f}, hull's air carved "
          f"{(air & ~run.occupancy).sum() / air.sum():.4f}")
    assert "photo" in run.report["seconds"] and "photo" not in colours_alone.report["seconds"]
    assert colours_alone.report["metrics"]["iou"] < hull_run.report["metrics"]["iou"] + 0.05
    assert run.report["metrics"]["iou"] > 0.62
    assert (truth & ~run.occupancy).sum() < 0.04 * truth.sum()
    assert (air & ~run.occupancy).sum() > 0.6 * air.sum()


def test_colour_lookup_kernel_matches_numpy(device):
    # A random carved shape with colour statistics: unseen voxels, voxels seen by fewer cameras
    # than asked, points outside the grid and on its faces.
    rng = np.random.default_rng(5)
    grid = make_grid(np.diag([1.5, 1.0, 0.8, 1.0]), 18)
    shape = grid.shape
    occ = rng.random(shape) < 0.6
    n = np.where(occ, rng.integers(0, 5, shape), 0).astype(np.int32)
    colour_sum = (rng.random(shape + (3,)) * n[..., None]).astype(np.float32)
    voxels = carving.CarvedVoxels(occupancy=occ, colour_sum=colour_sum, colour_sq=colour_sum ** 2, colour_n=n, report={})
    lo, hi = grid.corners().min(axis=0), grid.corners().max(axis=0)
    points = rng.uniform(lo - 0.1 * (hi - lo), hi + 0.1 * (hi - lo), size=(4000, 3))
    points[:50] = grid.corners()[rng.integers(0, 8, 50)]
    for min_cameras in (1, 3):
        want = carving.colour_lookup(grid, voxels, min_cameras)(points)
        got = carving.colour_lookup(grid, voxels, min_cameras, device=resolve_device(device))(points)
        grey = np.all(want == np.float32(carving.UNSEEN_COLOUR), axis=1)
        assert 100 < grey.sum() < len(points) - 1000  # unseen or outside, and coloured points
        np.testing.assert_allclose(got, want, atol=1e-4)


def test_beam_views_are_the_views_some_voxel_puts_in_each_sweeps_beam():
    """A kept voxel marks its footprint only in beam_views' views: every (sweep, view) in which
    some voxel of the box has the view in its beam must be there, and no other (brute force over
    the voxel centres, with the kernels' beam rule: the largest component, ties to the lowest axis)."""
    rng = np.random.default_rng(3)
    lo, hi = np.array([2, 1, 3]), np.array([9, 7, 8])
    # Cameras around and inside the box, some on the diagonals where the beam changes across it.
    cams = np.concatenate([rng.uniform(-12, 20, (40, 3)), [[5.5, 4.0, 30.0], [20.0, 20.0, 5.5], [5.5, 4.0, 5.5]]])
    centres = np.stack(np.meshgrid(*[np.arange(a, b) + 0.5 for a, b in zip(lo, hi)], indexing="ij"), -1).reshape(-1, 3)
    d = cams[:, None, :] - centres[None]
    mag = np.abs(d)
    beam = np.where((mag[..., 0] >= mag[..., 1]) & (mag[..., 0] >= mag[..., 2]), 0,
                    np.where(mag[..., 1] >= mag[..., 2], 1, 2))
    expected = np.zeros((len(carving.SWEEPS), len(cams)), np.uint8)
    for s, (axis, sign) in enumerate(carving.SWEEPS):
        expected[s] = np.any((beam == axis) & (d[..., axis] * sign < 0), axis=1)
    got = carving.beam_views(cams, lo, hi)
    np.testing.assert_array_equal(got, expected)
    assert expected.sum() > 0 and (expected == 0).sum() > 0


def test_mean_colours_and_seen_count_kernels_match_numpy(device):
    """The kept voxels' mean colours gathered by a kernel where the grids are, and the report's
    count of voxels seen by enough cameras, against numpy over the same grids."""
    dev = resolve_device(device)
    rng = np.random.default_rng(3)
    shape = (6, 5, 4)
    occ = rng.random(shape) < 0.6
    n = rng.integers(0, 4, shape).astype(np.int32)
    colour_sum = (rng.random(shape + (3,)) * n[..., None]).astype(np.float32)
    on_device = carving.CarvedVoxels(
        occupancy=occ, report={}, colour_sq=colour_sum ** 2,
        colour_sum=wp.array(colour_sum, dtype=wp.vec3, device=dev.name),
        colour_n=wp.array(n, dtype=wp.int32, device=dev.name))
    on_host = carving.CarvedVoxels(occupancy=occ, colour_sum=colour_sum, colour_sq=colour_sum ** 2, colour_n=n,
                                   report={})
    indices = np.argwhere(occ)
    assert (n[occ] == 0).any() and (n[occ] > 0).any()  # unseen voxels and seen ones both
    np.testing.assert_array_equal(on_device.mean_colours(indices, device=dev), on_host.mean_colours(indices))
    np.testing.assert_array_equal(on_device.colour_n, n)  # brought to the host when read
    occ_d = wp.array(occ.astype(np.uint8), dtype=wp.uint8, device=dev.name)
    for min_cameras in (1, 2, 3):
        got = carving._seen_voxels(occ_d, wp.array(n, dtype=wp.int32, device=dev.name), min_cameras, dev)
        assert got == np.count_nonzero(occ & (n >= min_cameras)) > 0
