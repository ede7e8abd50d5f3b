"""The photo-consistency kernels against their numpy twins, on every device present."""

from dataclasses import replace

import numpy as np
import pytest

from volrecon import photo
from volrecon.device import available_devices, resolve_device, warp
from volrecon.errors import InputError
from volrecon.resident import upload_views
from volrecon.synthetic import scene_sdf_np

from ..conftest import HOST
from .conftest import scene_with_hull

wp = warp()
from volrecon.kernels.photo import peak_offset  # noqa: E402 (needs Warp, set up by warp())


@wp.kernel
def _peak_offsets(triples: wp.array(dtype=wp.vec3), out: wp.array(dtype=wp.float32)):
    t = wp.tid()
    out[t] = peak_offset(triples[t][0], triples[t][1], triples[t][2])


@pytest.fixture(scope="module")
def cup_small():
    return scene_with_hull("cup", views=12, size=(80, 60), resolution=24)


@pytest.fixture(scope="module")
def cup_medium():
    return scene_with_hull("cup", views=24, size=(200, 150), resolution=40)


def test_segments_match_numpy(device, cup_small):
    views, grid, occupancy, near = cup_small
    dev = resolve_device(device)
    plan = photo.plan_rays(views, grid, near, photo.PhotoOptions())
    wp = warp()
    occ_d = wp.array(occupancy.astype(np.uint8), dtype=wp.uint8, device=dev.name)
    cams = upload_views(views, dev).cameras
    got = photo.ray_segments(plan, grid, occ_d, cams, photo._device_rays(plan, dev), dev).numpy()
    z_in, z_out = photo.reference_segments(plan, grid, occupancy)
    hit = z_in < z_out
    assert hit.sum() > 1000 and (~hit).sum() > 1000  # rays that meet the hull and rays that miss it
    np.testing.assert_allclose(got[:, 0], z_in, atol=1e-4)
    np.testing.assert_allclose(got[:, 1], z_out, atol=1e-4)


@pytest.mark.parametrize("search", ["rays", "sweep"])
@pytest.mark.parametrize("patch_voxels, patch_plane, depth_step",
                         [(2.5, "fronto", 2.0), (7.0, "fronto", 2.0), (7.0, "hull", 2.0), (5.0, "best", 2.0),
                          (5.0, "best", 1.0)],
                         ids=["one-pixel-samples", "spaced-samples", "hull-tilted", "better-of-both",
                              "better-of-both-voxel-steps"])
def test_votes_match_numpy(device, cup_small, patch_voxels, patch_plane, depth_step, search):
    views, grid, occupancy, near = cup_small
    dev = resolve_device(device)
    options = photo.PhotoOptions(patch_voxels=patch_voxels, patch_plane=patch_plane, search=search,
                                 depth_step_voxels=depth_step)
    plan = photo.plan_rays(views, grid, near, options, search=search)
    assert (plan.cams["patch_step"] > 1).all() == (patch_voxels > 2.5)
    pm = photo.photo_consistency(views, grid, occupancy, dev, near, options=options)
    assert pm.stats["search"] == search
    depth, score, votes = photo.reference_votes(views, grid, occupancy, near, options=options, search=search)
    assert np.count_nonzero(depth) > 900  # the sweep's rays sit a patch step apart: 994 with 7-voxel patches
    # float32 against float64 NCC: near-ties between two local maxima may pick another depth
    # (wider patches have flatter NCC peaks: 5 % of rays differ, nearly all by one sample).
    rv, ri = plan.vote_view.astype(int), plan.vote_index.astype(int)
    step = photo._ray_geometry(plan, grid)(rv, ri)[5]
    error = np.abs(pm.best_depth - depth) / step
    same = error < 0.5
    assert same.mean() > 0.93
    # Within the sample, the depth is the maxima's parabola peaks: where a maximum is flat, or
    # counted on one side only, float32 rounding moves it (per-ray search 0.90-0.94 of the rays
    # within a hundredth of a sample; the sweep all of them).
    assert np.mean(error < 0.01) > 0.88
    # ... or count one neighbour's maximum that sits on the threshold on one side only (the
    # differences are one neighbour's share, 0.3-0.9; 2.1 % of the same-depth rays with 7-voxel
    # patches since the samples start at the hull's entry, 2.6 % of the per-ray search's since
    # its rays sit a patch step apart too).
    assert np.mean(np.abs(pm.best_score[same] - score[same]) < 1e-3) > 0.97
    assert abs(pm.votes.sum() - votes.sum()) < 0.03 * votes.sum()
    np.testing.assert_allclose(pm.rho, photo.rho_from_votes(pm.votes, mu=options.photo_mu, spread_voxels=0))


def test_the_coarse_pass_and_its_windows_match_numpy_and_keep_one_pass_votes(device, cup_medium):
    """Patch samples three or more pixels apart: the fronto-parallel sweep steps four depth steps
    at a time first, then every step near the coarse depth (a ray with a short search, every
    step at once). The kernels do as their numpy twin, and the votes stay one pass's."""
    views, grid, occupancy, near = cup_medium
    dev = resolve_device(device)
    two = photo.PhotoOptions(search="sweep", patch_plane="fronto", depth_step_voxels=1.0)
    one = replace(two, coarse_step_voxels=0.0)
    plan = photo.plan_rays(views, grid, near, two, search="sweep")
    assert two.coarse_steps == 4 and one.coarse_steps == 1
    assert (photo.coarse_factors(plan, two) == 4).all() and (photo.coarse_factors(plan, two, tilted=True) == 1).all()
    pm = photo.photo_consistency(views, grid, occupancy, dev, near, options=two)
    assert pm.stats["coarse_steps"] == 4
    depth, _, _ = photo.reference_votes(views, grid, occupancy, near, options=two, search="sweep")
    step = photo._ray_geometry(plan, grid)(plan.vote_view.astype(int), plan.vote_index.astype(int))[5]
    assert np.mean(np.abs(pm.best_depth - depth) / step < 0.5) > 0.97
    single = photo.photo_consistency(views, grid, occupancy, dev, near, options=one)
    voted, both = single.best_depth > 0, (single.best_depth > 0) & (pm.best_depth > 0)
    assert np.count_nonzero(pm.best_depth > 0) > 0.97 * np.count_nonzero(voted)
    assert np.mean(np.abs(pm.best_depth - single.best_depth)[both] / step[both] < 1.0) > 0.95


@pytest.mark.parametrize("plane_batch", [1, 3])
def test_sweep_votes_do_not_depend_on_how_many_planes_sample_together(device, cup_small, monkeypatch, plane_batch):
    """A GPU's sweep samples one plane at a time, the CPU's several: the same votes, up to the
    float rounding of running box sums over nodes no ray reads (their samples are of other planes)."""
    views, grid, occupancy, near = cup_small
    dev = resolve_device(device)
    setting = "SWEEP_PLANE_BATCH_GPU" if dev.is_cuda else "SWEEP_PLANE_BATCH_CPU"
    other = plane_batch if plane_batch != getattr(photo, setting) else 4  # always another batch than the default
    options = photo.PhotoOptions(search="sweep", patch_plane="best", depth_step_voxels=1.0)
    default = photo.photo_consistency(views, grid, occupancy, dev, near, options=options)
    monkeypatch.setattr(photo, setting, other)
    changed = photo.photo_consistency(views, grid, occupancy, dev, near, options=options)
    assert np.count_nonzero(default.best_depth) > 900
    np.testing.assert_array_equal(default.best_depth > 0, changed.best_depth > 0)
    assert np.mean(np.abs(default.best_depth - changed.best_depth) < 1e-4 * np.max(default.best_depth)) > 0.99
    np.testing.assert_allclose(default.votes.sum(), changed.votes.sum(), rtol=1e-3)


def test_a_maximum_sits_where_the_parabola_through_its_scores_peaks(device):
    """A vote's depth within its sample: exact for scores on a parabola, 0 where a side has no
    score (-1) or the three are flat, never past half a sample; the kernel as its numpy twin."""
    vertex = np.array([0.3, -0.45, 0.0, 0.5])
    x = np.array([-1.0, 0.0, 1.0])
    triples = 0.9 - 0.2 * (x[None, :] - vertex[:, None]) ** 2
    np.testing.assert_allclose(photo._peak_offset(*triples.T), vertex, atol=1e-12)
    sides = np.array([[-1.0, 0.9, 0.8], [0.8, 0.9, -1.0], [0.9, 0.9, 0.9], [0.2, 0.9, 0.95]])
    np.testing.assert_array_equal(photo._peak_offset(*sides.T), [0.0, 0.0, 0.0, 0.5])
    rng = np.random.default_rng(0)
    noisy = np.concatenate([triples, sides, rng.uniform(-1, 1, (200, 3))]).astype(np.float32)
    dev = resolve_device(device)
    out = wp.empty(len(noisy), dtype=wp.float32, device=dev.name)
    wp.launch(_peak_offsets, dim=len(noisy), device=dev.name,
              inputs=[wp.array(noisy, dtype=wp.vec3, device=dev.name), out])
    np.testing.assert_allclose(out.numpy(), photo._peak_offset(*noisy.astype(np.float64).T), atol=1e-5)


@pytest.mark.parametrize("depth_step", [1.0, 2.0])
def test_sweep_rays_sit_on_the_patch_lattice_and_its_planes_step_the_depth_step_at_most(cup_small, depth_step):
    """The sweep's rays are the patch's sample nodes (their block centres inside the image); a
    tile's rays share one plane family; each ray's planes begin at or just before its hull entry
    and step it ``depth_step_voxels`` at most; the tilted family keeps the hull's slant to within
    its bin."""
    views, grid, occupancy, near = cup_small
    options = photo.PhotoOptions(search="sweep", patch_voxels=5.0, depth_step_voxels=depth_step)
    plan = photo.plan_rays(views, grid, near, options, search="sweep")
    np.testing.assert_array_equal(plan.strides, plan.cams["patch_step"])
    assert np.all((plan.rays_shape - 1) * plan.strides[:, None] + plan.strides[:, None] // 2
                  <= np.array(views.image_sizes) - 1)
    seg_in, seg_out = photo.reference_segments(plan, grid, occupancy)
    segments = np.stack([seg_in, seg_out], axis=1)
    rv, ri = plan.vote_view, plan.vote_index
    _, _, d, _, _, _ = photo._ray_geometry(plan, grid)(rv.astype(int), ri.astype(int))
    slants = photo.reference_patch_slants(plan, grid, occupancy, seg_in, options)
    for tilted in (False, True):
        planes = photo.sweep_planes(plan, grid, views, segments, slants, options, tilted=tilted)
        z0, dz, steps, slant = planes.depths()
        hit = steps > 0
        assert hit.sum() > 1000
        z_in = seg_in[plan.segment_offset[rv] + ri]
        assert np.all(z0[hit] <= z_in[hit] + 1e-9) and np.all(z0[hit] > z_in[hit] - dz[hit] - 1e-9)
        assert np.all(dz * np.linalg.norm(d, axis=1) <= depth_step * grid.voxel_size * (1 + 1e-9))
        # The tile's most oblique ray takes the whole step (the spacing is the tile's smallest).
        assert np.any(dz * np.linalg.norm(d, axis=1) > 0.999 * depth_step * grid.voxel_size)
        for task in np.unique(planes.task)[:50]:
            mine = planes.task == task
            assert len(np.unique(planes.m[mine], axis=0)) == 1 and len(np.unique(rv[mine])) == 1
        if not tilted:
            assert not slant.any()
        else:
            # The normal's tangent moved by half a bin (1 / patch_voxels) at most.
            focal = plan.cams["focal"][rv]
            moved = np.linalg.norm(slant - slants, axis=1) * focal
            assert np.count_nonzero(slants.any(axis=1)) > 0.5 * len(slants)
            assert np.percentile(moved, 95) < 0.75 / options.patch_voxels * 1.5


def test_sweep_is_the_cpu_default_and_needs_no_ray_stride():
    opts = photo.PhotoOptions()
    assert photo.search_for(opts, resolve_device("cpu")) == "sweep"
    assert photo.search_for(photo.PhotoOptions(ray_stride=3), resolve_device("cpu")) == "rays"
    for name in available_devices():
        if name.startswith("cuda"):
            assert photo.search_for(opts, resolve_device(name)) == "rays"
    with pytest.raises(InputError, match="ray_stride"):
        photo.PhotoOptions(search="sweep", ray_stride=3)


@pytest.mark.parametrize("max_tilt_deg", [60.0, 20.0])
def test_hull_tilted_patches_follow_the_hull(device, cup_small, max_tilt_deg):
    """The tilt is the hull's: zero for fronto-parallel patches, and for the hull's plane a depth
    slope whose tangent stays within max_tilt_deg; the kernels as their numpy twin (scipy's
    Gaussian, gradient and trilinear reads)."""
    views, grid, occupancy, near = cup_small
    dev = resolve_device(device)
    plan = photo.plan_rays(views, grid, near, photo.PhotoOptions())
    z_in, _ = photo.reference_segments(plan, grid, occupancy)
    flat = photo.patch_slants(plan, grid, occupancy, z_in, photo.PhotoOptions(patch_plane="fronto"), views=views,
                              device=dev)
    assert flat.shape == (len(plan.vote_view), 2) and not flat.any()
    options = photo.PhotoOptions(patch_plane="hull", max_tilt_deg=max_tilt_deg)
    tilted = photo.patch_slants(plan, grid, occupancy, z_in, options, views=views, device=dev)
    want = photo.reference_patch_slants(plan, grid, occupancy, z_in, options)
    tangent = np.linalg.norm(tilted, axis=1) * plan.cams["focal"][plan.vote_view]
    assert np.count_nonzero(tangent > 0.1) > 0.5 * len(tangent)
    assert tangent.max() <= np.tan(np.radians(max_tilt_deg)) * (1 + 1e-5)
    assert np.count_nonzero((tangent > 0.99 * np.tan(np.radians(max_tilt_deg)))) > 100  # the cap binds on some
    # float32 against float64: a slope per pixel, so a thousandth of the largest.
    np.testing.assert_allclose(tilted, want, rtol=0, atol=1e-3 * np.abs(want).max())
    assert np.mean(np.all(np.abs(tilted - want) <= 1e-4 * np.abs(want).max(), axis=1)) > 0.999


def test_best_plane_keeps_the_higher_score_per_ray(device, cup_small):
    """patch_plane="best" over the whole segment is the fronto-parallel and the hull-tilted vote,
    per ray the one whose NCC score is higher (ties stay fronto-parallel), and both planes win
    some rays."""
    views, grid, occupancy, near = cup_small
    dev = resolve_device(device)
    maps = {plane: photo.photo_consistency(views, grid, occupancy, dev, near,
                                           options=photo.PhotoOptions(patch_plane=plane, tilted_window_voxels=0))
            for plane in ("fronto", "hull", "best")}
    fronto, hull, best = maps["fronto"], maps["hull"], maps["best"]
    tilted_wins = hull.best_score > fronto.best_score
    assert 0.02 < tilted_wins.mean() < 0.98
    np.testing.assert_array_equal(best.best_score, np.maximum(fronto.best_score, hull.best_score))
    np.testing.assert_array_equal(best.best_depth, np.where(tilted_wins, hull.best_depth, fronto.best_depth))


@pytest.mark.parametrize("search", ["rays", "sweep"])
def test_tilted_search_ends_a_window_past_the_fronto_parallel_vote(device, cup_small, search):
    """With tilted_window_voxels, "best" keeps a tilted vote only from the hull's entry to that
    many voxels past the ray's fronto-parallel vote (anywhere in the segment where that ray did
    not vote), and still finds some deeper than the window's end would allow were it not there."""
    views, grid, occupancy, near = cup_small
    dev = resolve_device(device)
    window = 2.0

    def run(**kw):
        return photo.photo_consistency(views, grid, occupancy, dev, near, options=photo.PhotoOptions(search=search, **kw))

    fronto, whole, best = run(patch_plane="fronto"), run(tilted_window_voxels=0), run(tilted_window_voxels=window)
    plan = photo.plan_rays(views, grid, near, photo.PhotoOptions(), search=search)
    step = photo._ray_geometry(plan, grid)(plan.vote_view.astype(int), plan.vote_index.astype(int))[5]
    tilted = best.best_score > fronto.best_score
    voted = fronto.best_score > 0
    assert np.count_nonzero(tilted & voted) > 100
    # A voxel's step of slack: the sweep's planes step up to a voxel past the window's end.
    assert np.all(best.best_depth[tilted & voted] <= fronto.best_depth[tilted & voted] + (window + 1.01) * step[tilted & voted])
    # Without the window the tilted pass wins some rays deeper than that.
    deeper = (whole.best_score > fronto.best_score) & voted & (whole.best_depth > fronto.best_depth + (window + 1.01) * step)
    assert np.count_nonzero(deeper) > 0


def test_free_space_matches_numpy(device, cup_small):
    views, grid, occupancy, near = cup_small
    pm = photo.photo_consistency(views, grid, occupancy, resolve_device(device), near)
    # The twin marches from the kernel's depths: the votes' float32/float64 near-ties stay out.
    want = photo.reference_free_space(views, grid, occupancy, near, pm.best_depth, search=pm.stats["search"])
    assert want.sum() > 100 and np.count_nonzero(want) > 200
    assert np.all(pm.free[~occupancy] == 0)  # only hull voxels gather free space
    np.testing.assert_allclose(pm.free, want, atol=2e-3)


@pytest.mark.parametrize("skin", [0.5, 1.0, 1.5, 2.5, 3.2])
def test_the_skin_kernels_match_the_distance_transform(device, skin):
    """The hull's skin measured by the kernels (up to the skin's reach) against scipy's whole
    Euclidean distance transform: blobs that touch the grid's faces (voxels past the grid do
    not count as off the hull), with holes of one voxel and thin walls."""
    from scipy.ndimage import distance_transform_edt, gaussian_filter

    rng = np.random.default_rng(7)
    hull = gaussian_filter(rng.random((23, 30, 17)), 2.0) > 0.5
    hull[rng.random(hull.shape) < 0.01] = False
    hull[:, :, 0] = True
    assert 0.2 < hull.mean() < 0.8
    want = distance_transform_edt(hull) > skin
    got = photo.deeper_than(hull, skin, device=resolve_device(device))
    assert want.any() and (skin < 1 or (hull & ~want).any())  # under a voxel no hull voxel is skin
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(photo.deeper_than(hull, skin), want)  # the reference path


def test_free_space_lands_in_the_cavity(cup_medium):
    """The cup's cavity (air the hull fills) is seen through by several views; its walls mostly
    not: the regional term's evidence, checked against the true shape."""
    views, grid, occupancy, near = cup_medium
    pm = photo.photo_consistency(views, grid, occupancy, resolve_device(HOST), near)
    sdf = scene_sdf_np("cup", grid.voxel_centers()) / grid.voxel_size
    air, solid = occupancy & (sdf > 1), occupancy & (sdf < -1)
    assert air.sum() > 1000 and solid.sum() > 1000
    assert np.median(pm.free[air]) > 2.0
    assert np.median(pm.free[solid]) < 0.5 * np.median(pm.free[air])


def test_votes_land_on_the_surface(cup_medium):
    # Not on cup_small: at 24^3 from 80x60 images the share of votes within 1.5 voxels sat at
    # 0.898-0.902 by search and device, on the test's edge; here both searches give 0.934.
    views, grid, occupancy, near = cup_medium
    pm = photo.photo_consistency(views, grid, occupancy, resolve_device(HOST), near)
    dist = np.abs(scene_sdf_np("cup", grid.voxel_centers())) / grid.voxel_size
    assert pm.votes[dist < 1.5].sum() > 0.9 * pm.votes.sum()
    assert pm.rho.max() == 1.0 and np.all(pm.rho > 0)
    assert pm.rho[dist < 1].mean() < pm.rho[dist > 3].mean() - 0.05


def test_rho_never_reaches_zero():
    rho = photo.rho_from_votes(np.array([[[0.0, 1.0, 50.0]]]), mu=4.0, spread_voxels=0)
    assert rho[0, 0, 0] == 1.0 and rho[0, 0, 1] == pytest.approx(np.exp(-4.0))
    assert rho[0, 0, 2] == pytest.approx(photo.RHO_FLOOR)  # exp(-200) would underflow to 0


def test_textureless_rays_do_not_vote(cup_small):
    views, grid, occupancy, near = cup_small
    flat = type(views)(K=views.K, world_to_cam=views.world_to_cam, masks=views.masks,
                       images=[np.full_like(im, 0.5) for im in views.images], bbox=views.bbox)
    pm = photo.photo_consistency(flat, grid, occupancy, resolve_device(HOST), near)
    assert pm.stats["rays"] > 0 and pm.stats["rays_voted"] == 0 and np.all(pm.rho == 1.0)


def test_photo_needs_images(cup_small):
    views, grid, occupancy, near = cup_small
    bare = type(views)(K=views.K, world_to_cam=views.world_to_cam, masks=views.masks, bbox=views.bbox)
    with pytest.raises(InputError, match="photos"):
        photo.photo_consistency(bare, grid, occupancy, resolve_device(HOST), near)
    with pytest.raises(InputError, match="neighbours"):
        photo.photo_consistency(views, grid, occupancy, resolve_device(HOST), near,
                                options=photo.PhotoOptions(neighbours=9))


@pytest.mark.parametrize("resolution", [20, 21])
def test_pooled_photo_matches_voxel_by_voxel_pooling(device, resolution):
    """Votes and free space pooled onto the convex solver's coarse grid (half the voxels along
    the box, rounding may shift it by part of a voxel) as each fine centre's coarse voxel says:
    votes summed times the area ratio, free space averaged; in numpy and in the kernel."""
    from volrecon.grid import make_grid
    from volrecon.viewset import box_to_world_matrix

    box = box_to_world_matrix((np.array([-1.0, -0.6, -0.3]), np.array([1.0, 0.7, 0.8])))
    fine, coarse = make_grid(box, resolution), make_grid(box, resolution // 2)
    rng = np.random.default_rng(resolution)
    votes = rng.random(fine.shape).astype(np.float32)
    free = rng.integers(0, 6, fine.shape).astype(np.float32)
    got = [photo.pooled_photo(votes, free, fine, coarse),
           photo.pooled_photo(votes, free, fine, coarse, device=resolve_device(device))]
    cell = np.clip(np.floor(coarse.to_grid(fine.voxel_centers().reshape(-1, 3)) + photo.TIE_NUDGE).astype(int), 0,
                   np.array(coarse.shape) - 1)
    flat = np.ravel_multi_index(cell.T, coarse.shape)
    n = int(np.prod(coarse.shape))
    counts = np.bincount(flat, minlength=n)
    want_votes = np.bincount(flat, weights=votes.ravel(), minlength=n) * (fine.voxel_size / coarse.voxel_size) ** 2
    want_free = np.bincount(flat, weights=free.ravel(), minlength=n) / np.maximum(counts, 1)
    assert counts.min() > 0  # every coarse voxel pooled something: the comparison covers the grid
    for got_votes, got_free in got:
        np.testing.assert_allclose(got_votes.ravel(), want_votes, rtol=1e-5)
        np.testing.assert_allclose(got_free.ravel(), want_free, rtol=1e-5)
    np.testing.assert_allclose(got[1][0], got[0][0], rtol=1e-6)  # the same sums in the same order
    with pytest.raises(InputError, match="fine grid"):
        photo.pooled_photo(votes[:-1], free, fine, coarse)
