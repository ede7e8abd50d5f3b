"""From a voxel result to what its mesh is cut from: the level set (the hull's own field at the
hull's edges) and the result's surface voxels. ``volrecon.mesh``'s numpy functions of the same
names are their reference; these run where the grid is large (at 368^3 the numpy passes took
1 s of a Space Carving run on the host between its GPU stages)."""

import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.func
def neighbour_at(i: int, j: int, k: int, n: int):
    """The ``n``-th 6-neighbour (0-5) of voxel (i, j, k)."""
    step = 1 - 2 * (n % 2)
    axis = n // 2
    return wp.vec3i(i + wp.where(axis == 0, step, 0), j + wp.where(axis == 1, step, 0),
                    k + wp.where(axis == 2, step, 0))


@wp.func
def in_grid(v: wp.vec3i, shape: wp.vec3i):
    return v[0] >= 0 and v[1] >= 0 and v[2] >= 0 and v[0] < shape[0] and v[1] < shape[1] and v[2] < shape[2]


@wp.kernel
def level_set(
    i_begin: int,
    occupancy: wp.array3d(dtype=wp.uint8),
    hull_field: wp.array3d(dtype=wp.float32),
    field: wp.array3d(dtype=wp.float32),
):
    """As mesh.surface_field with a hull field: outside the hull its field; inside +0.5, except
    the kept voxels and the hull's outer layer next to one, which take the hull's field up to -0.5."""
    i, j, k = wp.tid()
    i += i_begin
    h = hull_field[i, j, k]
    if not (h < 0.0):  # outside the hull (a NaN too, as numpy's comparison reads it)
        field[i, j, k] = h
        return
    shape = wp.vec3i(occupancy.shape[0], occupancy.shape[1], occupancy.shape[2])
    shown = occupancy[i, j, k] != wp.uint8(0)
    if not shown:
        beside_outside = False
        beside_kept = False
        for n in range(6):
            v = neighbour_at(i, j, k, n)
            if in_grid(v, shape):
                if not (hull_field[v[0], v[1], v[2]] < 0.0):
                    beside_outside = True
                if occupancy[v[0], v[1], v[2]] != wp.uint8(0):
                    beside_kept = True
        shown = beside_outside and beside_kept
    value = 0.5
    if shown:
        value = wp.max(h, -0.5)
    field[i, j, k] = value


@wp.kernel
def surface_flags(i_begin: int, occupancy: wp.array3d(dtype=wp.uint8), flags: wp.array3d(dtype=wp.uint8)):
    """As mesh.surface_voxels: 1 where a kept voxel has an empty 6-neighbour or lies on the grid's border."""
    i, j, k = wp.tid()
    i += i_begin
    on_surface = wp.uint8(0)
    if occupancy[i, j, k] != wp.uint8(0):
        shape = wp.vec3i(occupancy.shape[0], occupancy.shape[1], occupancy.shape[2])
        for n in range(6):
            v = neighbour_at(i, j, k, n)
            if not in_grid(v, shape):
                on_surface = wp.uint8(1)
            elif occupancy[v[0], v[1], v[2]] == wp.uint8(0):
                on_surface = wp.uint8(1)
    flags[i, j, k] = on_surface
