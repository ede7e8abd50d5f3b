"""The level set a voxel result is meshed from, and its surface voxels: the kernels against numpy
on every device, and the numpy reference against cases worked by hand."""

import numpy as np

from volrecon import mesh
from volrecon.device import resolve_device


def _random_result(seed: int, shape=(13, 9, 11)):
    """A hull field (negative inside, a few NaNs) and kept voxels mostly inside it, some outside,
    touching every face of the grid."""
    rng = np.random.default_rng(seed)
    axes = [np.linspace(-1.2, 1.2, n) for n in shape]
    x, y, z = np.meshgrid(*axes, indexing="ij")
    hull_field = (np.sqrt(x ** 2 + 1.5 * y ** 2 + z ** 2) - 1.0 + 0.2 * rng.standard_normal(shape)).astype(np.float32)
    hull_field[rng.random(shape) < 0.01] = np.nan
    occupancy = (hull_field < 0) & (rng.random(shape) < 0.7)
    occupancy |= rng.random(shape) < 0.03
    return occupancy, hull_field


def test_the_level_set_kernel_matches_numpy(device):
    dev = resolve_device(device)
    for seed in range(3):
        occupancy, hull_field = _random_result(seed)
        want = mesh.surface_field(occupancy, hull_field)
        got = mesh.surface_field_on(occupancy, hull_field, dev)
        assert got.dtype == np.float32 and got.shape == occupancy.shape
        np.testing.assert_array_equal(got, want)  # the same choices, no arithmetic to round
        # Every kind of voxel is in the case: outside the hull, kept, the hull's outer layer shown, inner +0.5.
        assert (want == 0.5).any() and (want == -0.5).any() and np.isnan(want).any()
        assert ((want > -0.5) & (want < 0) & ~occupancy).any()


def test_the_level_set_by_hand():
    # A row of five voxels: hull over the middle three, the middle one kept.
    hull_field = np.array([0.7, -0.2, -0.9, -0.3, 0.4], np.float32).reshape(5, 1, 1)
    kept = np.array([False, False, True, False, False]).reshape(5, 1, 1)
    field = mesh.surface_field(kept, hull_field).ravel()
    # Outside the hull its field; the kept voxel the hull's up to -0.5; the hull's outer layer
    # beside a kept voxel the hull's field too.
    np.testing.assert_array_equal(field, np.float32([0.7, -0.2, -0.5, -0.3, 0.4]))
    # Kept outside the hull: the outer layer beside it is shown, the other end's is not.
    lone = np.array([True, False, False, False, False]).reshape(5, 1, 1)
    np.testing.assert_array_equal(mesh.surface_field(lone, hull_field).ravel(), np.float32([0.7, -0.2, 0.5, 0.5, 0.4]))


def test_the_surface_voxel_kernel_matches_numpy(device):
    dev = resolve_device(device)
    for seed in range(3):
        occupancy, _ = _random_result(seed)
        want = mesh.surface_voxels(occupancy)
        got = mesh.surface_voxels_on(occupancy, dev)
        assert 0 < len(want) < occupancy.sum()
        np.testing.assert_array_equal(got, want)
    cube = np.zeros((6, 6, 6), bool)
    cube[1:5, 1:5, 1:5] = True
    assert len(mesh.surface_voxels(cube)) == 4 ** 3 - 2 ** 3
    assert len(mesh.surface_voxels_on(np.ones((3, 3, 3), bool), dev)) == 26  # the border counts as outside
