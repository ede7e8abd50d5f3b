"""Convex silhouette and stereo fusion: the paper's guarantees on synthetic scenes and the dino."""

import numpy as np
import pytest

import volrecon as vr
from volrecon import formats, hull, photo
from volrecon.methods.convex import solver as convex
from volrecon.device import resolve_device
from volrecon.grid import make_grid
from volrecon.synthetic import make_scene
from volrecon.timing import StageClock

from ..conftest import DINO, HOST


def _solve(views, resolution, projection, **options):
    dev = resolve_device(HOST)
    grid = make_grid(views.box_to_world, resolution)
    solved = hull.visual_hull(views, grid, dev, StageClock(dev))
    occ, near = solved.occupancy, solved.near_depth
    # The solver's tests read the per-ray search's rho on every device: their bounds (the energy's
    # rises, the twin's gap) were measured on it. On the sweep's rho the iterative projection rose
    # 1.04 % in one iteration and the twin's bounds were 3.5 % apart after 12000 iterations. Since
    # the per-ray search spaces its rays a patch step apart, as the sweep does, they were 1.7 %
    # apart after 12000, 0.77 % after 24000. Its depths a voxel apart, as then: with the default
    # 1.5 voxels the twin's bounds were 1.02 % apart after 24000 iterations.
    rho = photo.photo_consistency(views, grid, occ, dev, near,
                                  options=photo.PhotoOptions(search="rays", depth_step_voxels=1.0)).rho
    opts = convex.ConvexOptions(projection=projection, **options)
    cons = convex.build_constraints(views, grid, occ, dev, near, options=opts)
    return grid, cons, convex.solve(cons, rho, options=opts)


def _block_hits(views, grid, cons, voxels: np.ndarray) -> np.ndarray:
    """How many of ``voxels`` (bool grid) project into each block, by numpy projection."""
    idx = np.argwhere(voxels)
    centres = grid.voxel_centers(idx)
    hits = np.zeros(len(cons.status), np.int64)
    P = views.projection_matrices()
    for v in range(len(views)):
        q = centres @ P[v, :, :3].T + P[v, :, 3]
        z = q[:, 2]
        ok = z > 1e-9
        x = q[ok, 0] / z[ok]
        y = q[ok, 1] / z[ok]
        w, h = views.image_sizes[v]
        inside = (x >= 0) & (y >= 0) & (x < w) & (y < h)
        b = int(cons.block[v])
        bw = cons.blocks_shape[v, 0]
        flat = cons.block_offset[v] + (y[inside].astype(int) // b) * bw + x[inside].astype(int) // b
        hits += np.bincount(flat, minlength=len(cons.status))
    return hits


def check_proposition_3(views, grid, cons, occupancy):
    """Every certain-object block some domain voxel projects into meets an occupied voxel; no
    certain-background block meets one. Returns the number of object blocks checked."""
    assert not np.any(occupancy & ~cons.domain)
    reachable = _block_hits(views, grid, cons, cons.domain) > 0
    met = _block_hits(views, grid, cons, occupancy)
    objects = (cons.status == convex.BLOCK_OBJECT) & reachable
    assert objects.sum() > 100
    assert np.all(met[objects] > 0), f"{np.count_nonzero(met[objects] == 0)} object rays meet no voxel"
    assert np.all(met[cons.status == convex.BLOCK_BACKGROUND] == 0)
    return int(objects.sum())


@pytest.fixture(scope="module")
def cup_views():
    return make_scene("cup", views=24, size=(160, 120), device=HOST)


@pytest.mark.parametrize("projection", ["euclidean", "iterative"])
def test_proposition_3_and_energy_trace_on_the_cup(cup_views, projection):
    grid, cons, sol = _solve(cup_views, 32, projection)
    check_proposition_3(cup_views, grid, cons, sol.occupancy)
    trace = np.array(sol.report["trace"])
    assert trace[-1] < trace[0]
    assert np.all(np.diff(trace) <= 0.01 * trace[:-1]), "the energy rose by more than 1% in an outer iteration"
    assert 0 < sol.mu <= 0.5
    assert sol.report["gap"] >= 1.0 - 1e-6  # the relaxed minimum is a lower bound of the binary one
    assert sol.report["after_threshold"] == pytest.approx(
        convex.reference_energy(sol.occupancy.astype(np.float64), sol.rho), rel=1e-4)


def test_lowest_energy_threshold_keeps_the_silhouettes(cup_views):
    grid, cons, sol = _solve(cup_views, 24, "iterative", threshold="lowest_energy", max_iterations=40)
    check_proposition_3(cup_views, grid, cons, sol.occupancy)
    closest = sol.report["closest_threshold"]
    assert sol.mu <= closest["mu"] and sol.report["after_threshold"] <= closest["after_threshold"]


def test_proposition_3_on_the_dino():
    views = formats.load_views(str(DINO))
    grid, cons, sol = _solve(views, 40, "euclidean", max_iterations=30)
    assert check_proposition_3(views, grid, cons, sol.occupancy) > 1000


def test_fewer_constraints_still_hold_the_kept_ones(cup_views):
    grid, cons, sol = _solve(cup_views, 32, "iterative", constraint_fraction=0.2, seed=3)
    assert cons.stats["object_rays_dropped"] > 4 * cons.stats["object_rays"] - 1000
    check_proposition_3(cup_views, grid, cons, sol.occupancy)


def test_reconstruct_convex_reports_energy(cup_views):
    res = vr.reconstruct(cup_views, method="convex", resolution=24, device=HOST, colors=False,
                         projection="iterative", max_iterations=20)
    e = res.report["energy"]
    assert res.report["method"] == "convex" and e["projection"] == "iterative"
    assert len(e["trace"]) == e["iterations"] + 1 and e["gap"] == pytest.approx(e["after_threshold"] / e["before_threshold"])
    assert {"photo", "constraints", "optimize"} <= set(res.report["seconds"])
    assert res.report["photo"]["rays_voted"] > 0
    assert len(res.faces) > 0 and res.occupancy.shape == tuple(res.report["grid"])


def test_free_space_term_carves_the_cup_and_keeps_the_silhouettes(cup_views):
    """The regional term opens the cavity the hull fills (the paper's energy alone does not, on
    this scene), and the threshold (12) still keeps every object ray (Proposition 3)."""
    hull_iou = vr.reconstruct(cup_views, method="visual_hull", resolution=40, device=HOST,
                              colors=False).report["metrics"]["iou"]
    paper = vr.reconstruct(cup_views, method="convex", resolution=40, device=HOST, colors=False,
                           free_space_weight=0.0)
    fused = vr.reconstruct(cup_views, method="convex", resolution=40, device=HOST, colors=False)
    assert paper.report["metrics"]["iou"] < hull_iou + 0.05
    assert fused.report["metrics"]["iou"] > hull_iou + 0.15
    assert fused.report["energy"]["gap"] < 2.0
    grid = make_grid(cup_views.box_to_world, 40)
    solved = hull.visual_hull(cup_views, grid, resolve_device(HOST), StageClock())
    cons = convex.build_constraints(cup_views, grid, solved.occupancy, resolve_device(HOST), solved.near_depth,
                                    options=convex.ConvexOptions())
    check_proposition_3(cup_views, grid, cons, fused.occupancy)


def test_coarse_to_fine_keeps_the_silhouettes(cup_views):
    res = vr.reconstruct(cup_views, method="convex", resolution=36, device=HOST, colors=False,
                         coarse_levels=1, epsilon_start=0.1)
    e = res.report["energy"]
    assert e["coarse"]["grid"][0] == 18 and e["coarse"]["coarse"] is None  # 36 -> 18, and no level below 16
    assert "coarse" in res.report["seconds"]
    grid = make_grid(cup_views.box_to_world, 36)
    solved = hull.visual_hull(cup_views, grid, resolve_device(HOST), StageClock())
    cons = convex.build_constraints(cup_views, grid, solved.occupancy, resolve_device(HOST), solved.near_depth,
                                    options=convex.ConvexOptions())
    check_proposition_3(cup_views, grid, cons, res.occupancy)


def test_convex_rejects_bad_options(cup_views):
    with pytest.raises(vr.InputError, match="projection"):
        vr.reconstruct(cup_views, method="convex", resolution=16, device=HOST, projection="dykstra")
    with pytest.raises(vr.InputError, match="constraint_fraction"):
        vr.reconstruct(cup_views, method="convex", resolution=16, device=HOST, constraint_fraction=1.5)
    with pytest.raises(vr.InputError, match="coarse_levels"):
        vr.reconstruct(cup_views, method="convex", resolution=16, device=HOST, coarse_levels=-1)
    with pytest.raises(vr.InputError, match="unknown option"):
        vr.reconstruct(cup_views, method="convex", resolution=16, device=HOST, lambda_=2)
    with pytest.raises(vr.InputError, match="rho"):
        vr.reconstruct(cup_views, method="convex", resolution=16, device=HOST, rho=np.ones((3, 3, 3)))
    bare = vr.ViewSet(K=cup_views.K, world_to_cam=cup_views.world_to_cam, masks=cup_views.masks, bbox=cup_views.bbox)
    with pytest.raises(vr.InputError, match="photos"):
        vr.reconstruct(bare, method="convex", resolution=16, device=HOST)


def test_convex_refuses_a_solve_that_does_not_fit(cup_views, monkeypatch):
    import volrecon.device

    dev = resolve_device(HOST)
    grid = make_grid(cup_views.box_to_world, 16)
    occ = hull.visual_hull(cup_views, grid, dev, StageClock(dev)).occupancy
    monkeypatch.setattr(volrecon.device, "free_memory", lambda device: 1000)
    with pytest.raises(vr.InputError, match="needs about"):
        convex.build_constraints(cup_views, grid, occ, dev, hull.check_box_in_view(cup_views, grid),
                                 options=convex.ConvexOptions())


def test_primal_dual_twin_certifies_the_relaxed_minimum(cup_views):
    """The certified reference (Chambolle-Pock, diagonal preconditioning): its dual value bounds
    the relaxed minimum from below and its projected iterate from above, and they meet. The
    project's solver, stopped by its tolerance, lands above that bound (sample:cup at 32^3 from
    36 views of 400x300: 10.6 % above it, its threshold's IoU 0.615 against the minimiser's 0.571)."""
    grid, cons, sol = _solve(cup_views, 16, "euclidean")
    rays = convex.reference_rays(cup_views, grid, cons)
    # 24000: with rays a patch step apart the bounds were 1.7 % apart after 12000, 0.94 % after
    # 20000 (with the two-plane votes' rho and rays a voxel's footprint apart, 1.3 % after 6000).
    pd = convex.reference_primal_dual(sol.rho, cons.domain, rays, iterations=24000, report_every=4000)
    assert pd.lower <= pd.upper
    assert pd.gap < 0.01 * pd.upper, (pd.upper, pd.lower)
    assert pd.trace[-1][2] > pd.trace[0][2]  # the bound rose as the dual converged
    ours = convex.reference_energy(sol.u, sol.rho)
    assert ours >= pd.lower - 1e-6 * abs(pd.lower)  # no feasible u lies below a dual bound
    # The projected iterate meets every object ray (Proposition 3's premise).
    sums = np.zeros(int(rays.max()) + 1)
    flat = np.flatnonzero(cons.domain)
    for v in range(rays.shape[0]):
        ok = rays[v] >= 0
        sums += np.bincount(rays[v, ok], weights=pd.u.ravel()[flat][ok], minlength=len(sums))
    hit = np.zeros(len(sums), bool)
    for v in range(rays.shape[0]):
        hit[rays[v, rays[v] >= 0]] = True
    assert sums[hit].min() >= 1.0 - 1e-3


@pytest.mark.parametrize("block", [1, 2, 3, 5])
def test_block_status_is_every_pixel_of_the_block(block):
    """A block is background when all its pixels are, object when all are, free otherwise;
    blocks the image's edge cuts are free (the pad beyond the edge is neither)."""
    from volrecon.methods.convex.solver import BLOCK_BACKGROUND, BLOCK_FREE, BLOCK_OBJECT, block_status
    from volrecon.viewset import BACKGROUND, OBJECT

    rng = np.random.default_rng(block)
    mask = np.where(rng.random((23, 31)) < 0.5, OBJECT, BACKGROUND).astype(np.uint8)
    mask[:12, :15] = OBJECT
    mask[12:, 15:] = BACKGROUND
    got = block_status(mask, block)
    bh, bw = -(-23 // block), -(-31 // block)
    assert got.shape == (bh, bw)
    for by in range(bh):
        for bx in range(bw):
            tile = mask[by * block:(by + 1) * block, bx * block:(bx + 1) * block]
            whole = tile.shape == (block, block)
            want = (BLOCK_OBJECT if whole and (tile == OBJECT).all() else
                    BLOCK_BACKGROUND if whole and (tile == BACKGROUND).all() else BLOCK_FREE)
            assert got[by, bx] == want, (by, bx)
    assert {BLOCK_OBJECT, BLOCK_BACKGROUND} <= set(np.unique(got).tolist())
