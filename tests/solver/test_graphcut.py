"""Graph-cut surfaces (Paris, Sillion & Quan, section IV): layout, consistency kernel, passes, formulations."""

import numpy as np
import pytest

import volrecon as vr
from volrecon.methods.graph_cut import height_field as gc
from volrecon.methods.graph_cut.volumetric import volumetric_cut
from volrecon.device import resolve_device
from volrecon.errors import InputError
from volrecon.methods.graph_cut.surface_graph import HeightFieldTerms, solve_height_field
from volrecon.synthetic import make_scene

from ..conftest import HOST


@pytest.fixture(scope="module")
def relief():
    return make_scene("relief", views=12, size=(320, 240), device=HOST)


def relief_height(x, y):
    return 0.1 * np.sin(6 * x) * np.cos(5 * y) + 0.05 * np.sin(11 * x + 3 * y)


def true_depth_index(layout):
    """Per layout column, the continuous depth index where its ray meets the relief's top."""
    nx, ny, nz = layout.shape
    i, j = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    lo, hi = np.zeros((nx, ny)), np.full((nx, ny), nz - 1.0)
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        p = layout.points(i, j, mid)
        above = p[..., 2] > relief_height(p[..., 0], p[..., 1])
        lo, hi = np.where(above, mid, lo), np.where(above, hi, mid)
    k = 0.5 * (lo + hi)
    p = layout.points(i, j, k)
    return k, p


def test_consistency_kernel_matches_reference(device):
    views = make_scene("relief", views=8, size=(96, 72), device=HOST)
    layout = gc.surface_layout(views, 20)
    got = gc.layout_consistency(views, layout, resolve_device(device))
    want = gc.reference_layout_consistency(views, layout)
    # float32 against float64: a voxel whose centre projects onto a pixel's edge may read the
    # neighbouring mask pixel; allow a few such voxels, compare the rest exactly.
    agree = got.views == want.views
    assert agree.mean() > 0.995
    seen = (want.c < 1e29) & agree
    assert seen.sum() > 300  # the relief is in view: there is something to compare
    np.testing.assert_array_equal((got.c < 1e29)[agree], (want.c < 1e29)[agree])
    np.testing.assert_allclose(got.c[seen], want.c[seen], atol=2e-4)
    np.testing.assert_allclose(got.colour[seen], want.colour[seen], atol=1e-5)


def test_layout_has_the_constant_footprint(relief):
    """Each column is a ray from the scaling centre, and each plane a scaled copy of the first:
    voxels of one plane are evenly spaced, in proportion to its depth."""
    layout = gc.surface_layout(relief, 24)
    a, b = layout.reference_cameras
    centres = relief.camera_centers()
    np.testing.assert_allclose(layout.origin, 0.5 * (centres[a] + centres[b]))
    k = np.arange(layout.shape[2])
    column = layout.points(np.full_like(k, 5), np.full_like(k, 7), k)
    rays = column - layout.origin
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    np.testing.assert_allclose(rays, np.broadcast_to(rays[0], rays.shape), atol=1e-12)
    near, far = (layout.points(np.array([3, 4]), np.array([2, 2]), np.array([kk, kk])) for kk in (0, k[-1]))
    depth = [(p[0] - layout.origin) @ layout.axes[2] for p in (near, far)]
    ratio = np.linalg.norm(far[1] - far[0]) / np.linalg.norm(near[1] - near[0])
    assert ratio == pytest.approx(depth[1] / depth[0], rel=1e-9)
    ijk = np.array([[3.0, 4.0, 5.0], [10.5, 2.25, 7.0]])
    np.testing.assert_allclose(layout.indices(layout.points(*ijk.T)), ijk, atol=1e-9)


def test_occupancy_behind_kernel_matches_numpy(relief, device):
    """The voxels behind two passes' heights in their domains: the kernel against numpy, on a
    grid that reaches past the layout's columns on some sides."""
    from volrecon.grid import make_grid

    layout = gc.surface_layout(relief, 24)
    grid = make_grid(relief.box_to_world @ np.diag([1.4, 1.4, 1.4, 1.0]), 28)
    rng = np.random.default_rng(3)
    nx, ny, nz = layout.shape
    passes = [gc.SurfacePass(height=rng.uniform(-1, nz, (nx, ny)), cut_height=None, domain=rng.random((nx, ny)) < 0.7,
                             chi=(None, None), vertices=None, faces=None) for _ in range(2)]
    want = gc.occupancy_behind(grid, layout, passes)
    got = gc.occupancy_behind_on(grid, layout, passes, resolve_device(device))
    assert got.shape == want.shape and 0.1 < want.mean() < 0.9
    column = np.rint(layout.indices(grid.voxel_centers().reshape(-1, 3))[:, :2])
    assert np.any((column < 0) | (column >= [nx, ny]))  # voxels off the layout's columns
    assert np.count_nonzero(got != want) <= 2  # float64 in both; a tie may round apart
    assert not gc.occupancy_behind(grid, layout, []).any()


def test_formulation_follows_the_cameras(relief):
    assert gc.separating_frame(relief) is not None
    cup = make_scene("cup", views=12, size=(96, 72), device=HOST)
    assert gc.separating_frame(cup) is None  # cameras below and above: no separating plane
    with pytest.raises(InputError, match="no plane separates"):
        vr.reconstruct(cup, method="graph_cut", resolution=16, device=HOST, formulation="height_field")
    with pytest.raises(InputError, match="reference_cameras"):
        gc.separating_frame(relief, (3, 3))


def test_relief_depth_error_below_a_pixel(relief):
    """sample:relief at 64 voxels: median depth error at the reference view under a pixel's
    footprint, and the PDE (8) lowers it from the discrete cut's staircase."""
    smooth = vr.reconstruct(relief, method="graph_cut", resolution=64, device=HOST)
    staircase = vr.reconstruct(relief, method="graph_cut", resolution=64, device=HOST, smoothing_iterations=0)
    m, m0 = smooth.report["metrics"], staircase.report["metrics"]
    assert smooth.report["flow"]["formulation"] == "height_field"
    assert m["depth_coverage"] > 0.7
    assert m["depth_median_pixels"] < 0.8
    assert m["depth_median_pixels"] < m0["depth_median_pixels"]
    passes = smooth.report["flow"]["passes"]
    assert len(passes) == 1  # one object: nothing behind it
    assert passes[0]["flow"] == pytest.approx(passes[0]["energy"]["total"], rel=1e-6)


def test_convex_term_removes_the_staircase_on_a_slope():
    """A slope inside a band of uniform consistency (Fig. 4's ambiguity): the linear term's cut
    steps by two voxels at places (Fig. 13a); the convex term's ramp never steps by more than one."""
    nx, ny, nz = 24, 6, 24
    k = np.arange(nz)[None, None, :]
    slope = 4 + 0.6 * np.arange(nx)[:, None, None]
    c = np.where(np.abs(k - slope) <= 3, 0.05, 1.0) * np.ones((nx, ny, nz))
    ones = np.ones((nx, ny))
    terms = HeightFieldTerms(c, 0.5 * ones, 0.5 * ones, 0.05 * ones, 0.05 * ones)
    f_linear, _ = solve_height_field(terms, smoothing="linear", engine="bk")
    assert np.abs(np.diff(f_linear, axis=0)).max() > 1
    for engine in ("bk", "push_relabel"):
        f_convex, _ = solve_height_field(terms, smoothing="convex", engine=engine, device=HOST)
        assert np.abs(np.diff(f_convex, axis=0)).max() <= 1, engine


def test_second_pass_reconstructs_behind_an_occluder():
    """relief_occluded: a bar floats over the relief. Pass 1 takes the bar; the bar's pixels are
    flagged occluded and pass 2 finds the relief, under the bar too."""
    views = make_scene("relief_occluded", views=12, size=(320, 240), device=HOST)
    layout = gc.surface_layout(views, 64)
    passes = gc.height_field_surfaces(views, layout, resolve_device(HOST), options=gc.GraphCutOptions())
    assert len(passes) >= 2
    bar_z = passes[0].vertices[:, 2]
    assert np.median(bar_z) > 0.4  # the first surface is the bar (z 0.45 - 0.55)
    k_true, p = true_depth_index(layout)
    top = (np.abs(p[..., 0]) < 0.47) & (np.abs(p[..., 1]) < 0.47)
    under = top & (np.abs(p[..., 1]) < 0.06)
    right = np.zeros_like(top)
    for s in passes[1:]:
        right |= s.domain & (np.abs(s.height - k_true) < 1.5)
    assert (right & top).sum() > 0.8 * top.sum()
    assert (right & under).sum() > 0.6 * under.sum()


def test_closed_object_uses_the_volumetric_graph():
    cup = make_scene("cup", views=16, size=(160, 120), device=HOST)
    run = vr.reconstruct(cup, method="graph_cut", resolution=32, device=HOST, colors=False)
    flow = run.report["flow"]
    assert flow["formulation"] == "volumetric" and flow["source"] == "balloon"
    hull = vr.reconstruct(cup, method="visual_hull", resolution=32, device=HOST, colors=False)
    assert not np.any(run.occupancy & ~hull.occupancy)  # never outside the hull
    assert run.report["metrics"]["iou"] > 0.8 * hull.report["metrics"]["iou"]
    core = vr.reconstruct(cup, method="graph_cut", resolution=32, device=HOST, colors=False,
                          volumetric_source="core", core_voxels=2)
    assert core.report["flow"]["source"] == "core"


def test_free_space_term_opens_the_cup():
    """The balloon alone keeps the hull's filled cavity; the views that see the cup's floor
    through it cut it open."""
    cup = make_scene("cup", views=24, size=(160, 120), device=HOST)
    hull_iou = vr.reconstruct(cup, method="visual_hull", resolution=40, device=HOST,
                              colors=False).report["metrics"]["iou"]
    balloon = vr.reconstruct(cup, method="graph_cut", resolution=40, device=HOST, colors=False, free_space_weight=0.0)
    fused = vr.reconstruct(cup, method="graph_cut", resolution=40, device=HOST, colors=False)
    assert "free_space_weight" not in balloon.report["flow"]
    assert fused.report["flow"]["free_space_weight"] == 0.5 and fused.report["flow"]["free_space_voxels"] > 1000
    assert balloon.report["metrics"]["iou"] < hull_iou + 0.02
    assert fused.report["metrics"]["iou"] > hull_iou + 0.15


@pytest.mark.parametrize("options, message", [
    (dict(formulation="mesh"), "formulation"),
    (dict(smoothing="quadratic"), "smoothing"),
    (dict(consistency_threshold=0), "consistency_threshold"),
    (dict(max_passes=0), "max_passes"),
    (dict(volumetric_source="seed"), "volumetric_source"),
    (dict(nonsense=1), "unknown option"),
])
def test_bad_options_are_refused(relief, options, message):
    with pytest.raises(InputError, match=message):
        vr.reconstruct(relief, method="graph_cut", resolution=16, device=HOST, **options)


def test_cancel_during_the_cut(relief, device):
    stages = []
    with pytest.raises(vr.Cancelled):
        vr.reconstruct(relief, method="graph_cut", resolution=32, device=device, progress=lambda f, s: stages.append(s),
                       cancel=lambda: bool(stages) and stages[-1] == "cut")
    assert stages[-1] == "cut"


def test_relief_that_fills_every_view():
    """Paris et al.'s main case, a surface with no silhouette: sample:relief zoomed in (focal 4
    image widths, every mask object, the central 0.8 x 0.8 box), 12 views of 320x240. At 64: median
    depth error 0.97 px, coverage 0.86 (0.45 px at 128, 0.19 px at 256: bench --filling)."""
    import dataclasses

    views = make_scene("relief", views=12, size=(320, 240), device=HOST, focal_scale=4.0)
    views = dataclasses.replace(views, masks=[np.full_like(m, 255) for m in views.masks])
    views = views.with_box(((-0.4, -0.4, -0.3), (0.4, 0.4, 0.2)))
    run = vr.reconstruct(views, method="graph_cut", resolution=64, device=HOST, colors=False)
    m = run.report["metrics"]
    assert run.report["flow"]["formulation"] == "height_field"
    assert m["depth_coverage"] > 0.8
    assert m["depth_median_pixels"] < 1.2
