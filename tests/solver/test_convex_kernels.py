"""The convex-fusion kernels against their numpy twins, on every device present."""

import numpy as np
import pytest

from volrecon.methods.convex import solver as convex
from volrecon.device import resolve_device, warp
from volrecon.grid import make_grid

from .conftest import scene_with_hull


def _fields(shape, seed):
    rng = np.random.default_rng(seed)
    u = rng.random(shape).astype(np.float32)
    u[rng.random(shape) < 0.3] = 1.0  # plateaus, where g is largest
    rho = rng.uniform(0.01, 1.0, shape).astype(np.float32)
    domain = rng.random(shape) < 0.8
    u[~domain] = 0.0
    return u, rho, domain


@pytest.mark.parametrize("with_regional", [False, True], ids=["paper", "regional"])
def test_diffusivity_sor_and_energy_match_numpy(device, with_regional):
    wp = warp()
    dev = resolve_device(device)
    shape = (9, 10, 11)
    grid = make_grid(np.diag([4.5, 5.0, 5.5, 1.0]), 11)
    assert grid.shape == shape
    u, rho, domain = _fields(shape, 0)
    # A regional term of both signs, as free-space cost less the balloon makes it.
    regional = np.random.default_rng(1).uniform(-0.3, 0.6, shape).astype(np.float32) if with_regional else None
    f_d = wp.array(regional.ravel(), dtype=wp.float32, device=dev.name) if with_regional else None
    u_d = wp.array(u.ravel(), dtype=wp.float32, device=dev.name)
    rho_d = wp.array(rho.ravel(), dtype=wp.float32, device=dev.name)
    g_d = wp.empty(u.size, dtype=wp.float32, device=dev.name)
    convex.update_diffusivity(u_d, rho_d, g_d, grid, dev, epsilon=1e-3)
    g_ref = convex.reference_diffusivity(u.astype(np.float64), rho, 1e-3)
    np.testing.assert_allclose(g_d.numpy().reshape(shape), g_ref, rtol=1e-4)
    e = convex.energy(u_d, rho_d, grid, dev, f_d)
    assert e == pytest.approx(convex.reference_energy(u.astype(np.float64), rho, regional), rel=1e-5)
    # The solver's pass that gives the energy and the next diffusivity at once: the same of both.
    g_fused = wp.zeros(u.size, dtype=wp.float32, device=dev.name)
    assert convex.energy(u_d, rho_d, grid, dev, f_d, diffusivity_into=g_fused, epsilon=1e-3) == e
    np.testing.assert_array_equal(g_fused.numpy(), g_d.numpy())
    # Over a domain's voxels and their neighbours only (u 0 elsewhere): the same energy to the
    # bit, the same diffusivity wherever an SOR update reads it.
    part = domain.copy()
    part[6:] = False
    part[:, :, 7:] = False
    part_d = wp.array(np.where(part, u, 0.0).ravel(), dtype=wp.float32, device=dev.name)
    g_all = wp.zeros(u.size, dtype=wp.float32, device=dev.name)
    g_near = wp.zeros(u.size, dtype=wp.float32, device=dev.name)
    support = convex.support_columns(grid, dev, part)
    assert support.shape[0] < shape[0] * shape[1]
    assert (convex.energy(part_d, rho_d, grid, dev, f_d, diffusivity_into=g_near, epsilon=1e-3, support=support)
            == convex.energy(part_d, rho_d, grid, dev, f_d, diffusivity_into=g_all, epsilon=1e-3))
    near = np.pad(part, 1)
    near = near | np.roll(near, 1, 0) | np.roll(near, -1, 0) | np.roll(near, 1, 1) | np.roll(near, -1, 1) \
        | np.roll(near, 1, 2) | np.roll(near, -1, 2)
    near = near[1:-1, 1:-1, 1:-1]
    np.testing.assert_array_equal(g_near.numpy().reshape(shape)[near], g_all.numpy().reshape(shape)[near])
    convex.sor_sweeps(u_d, g_d, convex.colour_classes(domain, dev), grid, dev, omega=1.3, sweeps=1, regional=f_d)
    ref = convex.reference_sor_half_sweep(u, g_ref, domain, 0, 1.3, regional)
    ref = convex.reference_sor_half_sweep(ref, g_ref, domain, 1, 1.3, regional)
    np.testing.assert_allclose(u_d.numpy().reshape(shape), ref, atol=2e-5)
    if with_regional:  # the term moves the update: the same sweep without it lands elsewhere
        plain = convex.reference_sor_half_sweep(u, g_ref, domain, 0, 1.3)
        assert np.abs(plain - convex.reference_sor_half_sweep(u, g_ref, domain, 0, 1.3, regional)).max() > 1e-4
    assert np.all(u_d.numpy().reshape(shape)[~domain] == 0)


@pytest.fixture(scope="module")
def sphere_constraints_setup():
    return scene_with_hull("sphere", views=8, size=(64, 48), resolution=20)


@pytest.mark.parametrize("projection", ["iterative", "euclidean"])
def test_rays_and_projection_match_numpy(device, sphere_constraints_setup, projection):
    wp = warp()
    views, grid, occ, near = sphere_constraints_setup
    dev = resolve_device(device)
    opts = convex.ConvexOptions(projection=projection, dykstra_cycles=3)
    cons = convex.build_constraints(views, grid, occ, dev, near, options=opts)
    rays = cons.ray_table()
    ref_rays = convex.reference_rays(views, grid, cons)
    assert (rays >= 0).sum() > 1000
    assert np.mean(rays == ref_rays) > 0.999  # float32 projection may tip a centre over a block edge
    rng = np.random.default_rng(1)
    u = np.zeros(grid.shape, np.float32)
    u[cons.domain] = rng.random(cons.num_domain).astype(np.float32) * 0.2
    u_d = wp.array(u.ravel(), dtype=wp.float32, device=dev.name)
    convex.Projector(cons, projection, cycles=3)(u_d)
    got = u_d.numpy().reshape(grid.shape)[cons.domain]
    want = convex.reference_project(u[cons.domain], rays, projection, cycles=3)
    np.testing.assert_allclose(got, want, atol=2e-5)
    # The simple projection ends inside the box; every object ray of the last view is met.
    assert got.min() >= 0
    last = rays[-1]
    sums = np.bincount(last[last >= 0], weights=got[last >= 0])
    if projection == "euclidean":
        assert sums[np.unique(last[last >= 0])].min() >= 1 - 1e-4


def test_dykstra_stops_at_the_first_cycle_that_moves_nothing(device, sphere_constraints_setup):
    """Dykstra's cycles end once one moves neither u nor a kept increment (every later one would
    repeat it): a feasible u is left as it is after one cycle; an infeasible one takes more."""
    wp = warp()
    views, grid, occ, near = sphere_constraints_setup
    dev = resolve_device(device)
    cons = convex.build_constraints(views, grid, occ, dev, near, options=convex.ConvexOptions())
    full = cons.domain.astype(np.float32)  # every object ray sums its voxel count >= 1, inside [0, 1]
    u_d = wp.array(full.ravel(), dtype=wp.float32, device=dev.name)
    project = convex.Projector(cons, "euclidean", cycles=3)
    project(u_d)
    assert project.cycles_run == 1
    np.testing.assert_array_equal(u_d.numpy().reshape(grid.shape), full)
    low = np.where(cons.domain, 0.05, 0.0).astype(np.float32)
    project = convex.Projector(cons, "euclidean", cycles=3)
    project(wp.array(low.ravel(), dtype=wp.float32, device=dev.name))
    assert project.cycles_run >= 2


def test_dykstra_skips_rays_sure_to_be_met_and_lands_on_the_same_u(device, sphere_constraints_setup):
    """The CPU's Dykstra skips the steps of rays whose slack outlasts their blocks' moves
    (MetRays): over projections with moves between them (small ones, and drops that break rays)
    u is the same to the bit as with every ray stepped, and some steps were skipped."""
    wp = warp()
    views, grid, occ, near = sphere_constraints_setup
    dev = resolve_device(device)
    cons = convex.build_constraints(views, grid, occ, dev, near, options=convex.ConvexOptions())
    skipping = convex.Projector(cons, "euclidean", cycles=3)
    if dev.is_cuda:
        assert skipping.met is None  # a GPU steps every ray
        return
    every = convex.Projector(cons, "euclidean", cycles=3)
    every.met = None
    rng = np.random.default_rng(3)
    u = np.where(cons.domain, rng.random(grid.shape) * 0.4 + 0.3, 0.0).astype(np.float32)
    a = wp.array(u.ravel(), dtype=wp.float32, device=dev.name)
    b = wp.array(u.ravel(), dtype=wp.float32, device=dev.name)
    for call in range(12):
        skipping(a)
        every(b)
        np.testing.assert_array_equal(a.numpy(), b.numpy())
        move = (rng.random(grid.shape) < 0.05) * rng.normal(0.0, 0.05, grid.shape)
        if call % 4 == 2:
            move -= (rng.random(grid.shape) < 0.02) * 0.8
        u = np.where(cons.domain, a.numpy().reshape(grid.shape) + move, 0.0).astype(np.float32)
        a.assign(u.ravel())
        b.assign(u.ravel())
    met = skipping.met
    assert 0 < met.steps < 0.8 * met.ray_passes
    assert skipping.cycles_run == every.cycles_run
    # The runs name each ray's voxels' blocks.
    from volrecon.methods.convex import kernels as k

    edge = int(k.BLOCK_EDGE)
    blocks = -(-np.array(grid.shape) // edge)
    rays, start, members = cons.rays.numpy(), cons.ray_start.numpy(), cons.members.numpy()
    runs, run_start = met.runs.numpy(), met.run_start.numpy()
    for p in rng.choice(len(rays), 50, replace=False):
        i, j, kk = np.unravel_index(members[start[rays[p]]:start[rays[p] + 1]], grid.shape)
        want = np.bincount(((i // edge) * blocks[1] + j // edge) * blocks[2] + kk // edge, minlength=blocks.prod())
        got = np.bincount(runs[run_start[p]:run_start[p + 1]] >> 8, weights=runs[run_start[p]:run_start[p + 1]] & 255,
                          minlength=blocks.prod())
        np.testing.assert_array_equal(got, want)
    # The slack decides: a step claimed met is skipped even where u falls short, taken once it is not.
    low = wp.zeros(grid.num_voxels, dtype=wp.float32, device=dev.name)  # every object ray short of 1
    kept = wp.zeros(len(cons.status), dtype=wp.float32, device=dev.name)
    for slack, want in ((1.0e30, k.RAY_SKIPPED), (-1.0e30, k.RAY_MOVES)):
        met.slack.fill_(slack)
        wp.launch(k.step_rays_unless_met, dim=met.num_rays, device=dev.name,
                  inputs=[0, cons.rays, met.ray_view, low, cons.members, cons.ray_start, kept, 1.0, met.run_start,
                          met.runs, met.block_moves, met.slack, met.moves_then, met.moving, met.view_moving])
        assert np.all(met.moving.numpy()[:met.num_rays] == want)


def test_resample_matches_numpy(device):
    """A coarse solution read at a finer grid's voxel centres, the start of a coarse-to-fine run."""
    dev = resolve_device(device)
    box = np.diag([1.0, 0.8, 0.6, 1.0])
    box[:3, 3] = (0.2, -0.1, 0.3)
    coarse, fine = make_grid(box, 7), make_grid(box, 15)
    u = np.random.default_rng(3).random(coarse.shape).astype(np.float32)
    got = convex.resample(u, coarse, fine, dev)
    assert got.shape == fine.shape
    np.testing.assert_allclose(got, convex.reference_resample(u, coarse, fine), atol=1e-5)
    # The same grid reads back its own values.
    np.testing.assert_allclose(convex.resample(u, coarse, coarse, dev), u, atol=1e-6)
