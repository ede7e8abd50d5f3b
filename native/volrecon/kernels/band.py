"""Warp kernels of the hull's band: its surface without a dense grid.

The classification passes leave every finest cell (4 voxels on a side) outside, inside or
undecided. Only the undecided cells' voxels need the level set; the surface lies in them, or
between decided cells of both kinds. Marching cubes then runs on the cubes (between voxel
centres) whose corners differ in sign, found cell by cell.
"""

import warp as wp

from .common import Camera
from .hull import INSIDE, MIXED, MIXED_SEEN, OUTSIDE, HullCoverage, voxel_level_set

wp.set_module_options({"enable_backward": False})

CELL = wp.constant(wp.int32(4))  # the finest cells' edge, in voxels
CELL_VOXELS = wp.constant(wp.int32(64))
# Beyond the grid the field is outside, as the dense path pads it: shapes that touch the box close.
OUTSIDE_VALUE = wp.constant(1.0)


# ---------------------------------------------------------------- the band's voxels


@wp.kernel
def flag_band(status: wp.array(dtype=wp.uint8), finest_offset: int, flags: wp.array(dtype=wp.int32)):
    c = wp.tid()
    flags[c] = wp.where(status[finest_offset + c] >= wp.uint8(MIXED), 1, 0)


@wp.kernel
def list_band(flags: wp.array(dtype=wp.int32), ends: wp.array(dtype=wp.int32), band_cells: wp.array(dtype=wp.int32),
              band_slot: wp.array(dtype=wp.int32)):
    """The undecided cells in order (``ends``: the flags' inclusive scan), and each cell's slot in
    that list (-1 for decided cells)."""
    c = wp.tid()
    if flags[c] != 0:
        band_cells[ends[c] - 1] = c
        band_slot[c] = ends[c] - 1
    else:
        band_slot[c] = -1


@wp.kernel
def band_field(
    b_begin: int,
    band_cells: wp.array(dtype=wp.int32),
    cells_shape: wp.vec3i,
    grid_shape: wp.vec3i,
    status: wp.array(dtype=wp.uint8),
    finest_offset: int,
    g2w: wp.mat44,
    voxel_size: float,
    num_views: int,
    cams: wp.array(dtype=Camera),
    covers: wp.array(dtype=HullCoverage),
    coverage: wp.array(dtype=wp.float32),
    edge_views: wp.array2d(dtype=wp.uint32),
    values: wp.array(dtype=wp.float32),
):
    """The level set at the 64 voxels of each undecided cell (outside past the grid's end)."""
    b, local = wp.tid()
    b = b + b_begin
    cell = band_cells[b]
    cz = cell % cells_shape[2]
    cy = (cell / cells_shape[2]) % cells_shape[1]
    cx = cell / (cells_shape[2] * cells_shape[1])
    i = cx * CELL + local / 16
    j = cy * CELL + (local / 4) % 4
    k = cz * CELL + local % 4
    out = wp.int64(b) * wp.int64(CELL_VOXELS) + wp.int64(local)
    if i >= grid_shape[0] or j >= grid_shape[1] or k >= grid_shape[2]:
        values[out] = OUTSIDE_VALUE
        return
    seen = status[finest_offset + cell] == wp.uint8(MIXED_SEEN)
    values[out] = voxel_level_set(g2w, float(i) + 0.5, float(j) + 0.5, float(k) + 0.5, voxel_size, num_views,
                                  cams, covers, coverage, edge_views, cell, seen)


@wp.kernel
def edge_views_sum(band_cells: wp.array(dtype=wp.int32), edge_views: wp.array2d(dtype=wp.uint32),
                   total: wp.array(dtype=wp.int64)):
    """The views the undecided cells still project into, summed over them (the hull's stats)."""
    b = wp.tid()
    cell = band_cells[b]
    n = int(0)
    for w in range(edge_views.shape[1]):
        bits = edge_views[cell, w]
        while bits != wp.uint32(0):
            bits = bits & (bits - wp.uint32(1))
            n += 1
    wp.atomic_add(total, 0, wp.int64(n))


@wp.kernel
def occupied_cells(status: wp.array(dtype=wp.uint8), finest_offset: int, band_slot: wp.array(dtype=wp.int32),
                   values: wp.array(dtype=wp.float32), occupied: wp.array(dtype=wp.uint8)):
    """Cells holding an occupied voxel: inside ones, and undecided ones with a voxel below zero."""
    c = wp.tid()
    st = status[finest_offset + c]
    hit = wp.uint8(0)
    if st == wp.uint8(INSIDE):
        hit = wp.uint8(1)
    elif st >= wp.uint8(MIXED):
        base = wp.int64(band_slot[c]) * wp.int64(CELL_VOXELS)
        for n in range(64):
            if values[base + wp.int64(n)] < 0.0:
                hit = wp.uint8(1)
    occupied[c] = hit


# ---------------------------------------------------------------- the cubes marching cubes needs


@wp.func
def value_at(i: int, j: int, k: int, grid_shape: wp.vec3i, cells_shape: wp.vec3i, status: wp.array(dtype=wp.uint8),
             finest_offset: int, band_slot: wp.array(dtype=wp.int32), values: wp.array(dtype=wp.float32),
             dense: wp.array3d(dtype=wp.float32)):
    """The level set at voxel (i, j, k): from ``dense`` when it is given (a field on the whole grid);
    else the hull's, +-1 in decided cells and the band's value in the others."""
    if i < 0 or j < 0 or k < 0 or i >= grid_shape[0] or j >= grid_shape[1] or k >= grid_shape[2]:
        return OUTSIDE_VALUE
    if dense.shape[0] > 0:
        return dense[i, j, k]
    cell = ((i / CELL) * cells_shape[1] + j / CELL) * cells_shape[2] + k / CELL
    st = status[finest_offset + cell]
    if st == wp.uint8(INSIDE):
        return -1.0
    if st == wp.uint8(OUTSIDE):
        return 1.0
    local = ((i % CELL) * CELL + j % CELL) * CELL + k % CELL
    return values[wp.int64(band_slot[cell]) * wp.int64(CELL_VOXELS) + wp.int64(local)]


@wp.func
def cell_kind(cx: int, cy: int, cz: int, cells_shape: wp.vec3i, status: wp.array(dtype=wp.uint8), finest_offset: int):
    """1 inside, 2 outside (and past the grid), 4 undecided: bits, so that a group's OR tells its mix.
    Without statuses (a dense field) every cell in the grid is undecided."""
    if cx < 0 or cy < 0 or cz < 0 or cx >= cells_shape[0] or cy >= cells_shape[1] or cz >= cells_shape[2]:
        return 2
    if status.shape[0] == 0:
        return 4
    st = status[finest_offset + (cx * cells_shape[1] + cy) * cells_shape[2] + cz]
    if st == wp.uint8(INSIDE):
        return 1
    if st == wp.uint8(OUTSIDE):
        return 2
    return 4


owner_rows = wp.types.vector(length=25, dtype=wp.int32)  # an owner's corner signs: a 5-bit z row per (x, y)


@wp.kernel
def owned_cubes(
    o_begin: int,
    grid_shape: wp.vec3i,
    cells_shape: wp.vec3i,
    status: wp.array(dtype=wp.uint8),
    finest_offset: int,
    band_slot: wp.array(dtype=wp.int32),
    values: wp.array(dtype=wp.float32),
    dense: wp.array3d(dtype=wp.float32),
    crossing: wp.array3d(dtype=wp.uint64),
    counts: wp.array3d(dtype=wp.int32),
    tally: wp.array(dtype=wp.int32),
):
    """Per owner (a cell's worth of cubes whose first corner is voxel 4o - 1 to 4o + 2 on each
    axis, so that the cubes reaching past the grid's start are owned too), the cubes whose corners
    differ in sign: marked in ``crossing`` (bit (x * 4 + y) * 4 + z of the owner) and counted. An
    owner whose eight cells are all decided alike has none. With a ``tally`` (a GPU's), the owners
    that have some are counted in its first entry."""
    ox, oy, oz = wp.tid()
    ox = ox + o_begin
    mix = int(0)
    for dx in range(2):
        for dy in range(2):
            for dz in range(2):
                mix = mix | cell_kind(ox - 1 + dx, oy - 1 + dy, oz - 1 + dz, cells_shape, status, finest_offset)
    if mix == 1 or mix == 2:
        crossing[ox, oy, oz] = wp.uint64(0)
        counts[ox, oy, oz] = 0
        return
    # The owner's 5^3 corners read once (a z row of five signs per (x, y)), where each of
    # its 64 cubes reading its own eight read most corners eight times. Each corner finds its own
    # cell: with the eight cells' value offsets read first into a local vector and indexed per
    # corner (21db98e), this pass took 2.8 ms at 512^3 on an H200, where the count and write
    # passes before it took 2.0 together, and this way 0.8 ms (why, not profiled).
    rows = owner_rows()
    for a in range(5):
        for b in range(5):
            row = int(0)
            for c in range(5):
                if value_at(ox * CELL - 1 + a, oy * CELL - 1 + b, oz * CELL - 1 + c, grid_shape, cells_shape,
                            status, finest_offset, band_slot, values, dense) < 0.0:
                    row = row | (int(1) << c)
            rows[a * 5 + b] = row
    mask = wp.uint64(0)
    for q in range(64):
        x = q / 16
        y = (q / 4) % 4
        z = q % 4
        if ox * CELL - 1 + x < grid_shape[0] and oy * CELL - 1 + y < grid_shape[1] \
                and oz * CELL - 1 + z < grid_shape[2]:
            # The cube's eight signs: two z neighbours from each of its four rows.
            below = ((rows[x * 5 + y] >> z) & 3) | (((rows[x * 5 + y + 1] >> z) & 3) << 2)
            below = below | (((rows[(x + 1) * 5 + y] >> z) & 3) << 4)
            below = below | (((rows[(x + 1) * 5 + y + 1] >> z) & 3) << 6)
            if below != 0 and below != 255:
                mask = mask | (wp.uint64(1) << wp.uint64(q))
    crossing[ox, oy, oz] = mask
    counts[ox, oy, oz] = wp.bit_count(mask)
    if mask != wp.uint64(0) and tally.shape[0] > 0:
        wp.atomic_add(tally, 0, 1)


@wp.kernel
def list_owners(crossing: wp.array(dtype=wp.uint64), tally: wp.array(dtype=wp.int32),
                listed: wp.array(dtype=wp.int32)):
    """The owners with crossing cubes (flat indices; in any order, as a GPU's atomics leave them:
    each cube's place in the list comes from its owner's end, not from here)."""
    o = wp.tid()
    if crossing[o] != wp.uint64(0):
        listed[wp.atomic_add(tally, 1, 1)] = o


@wp.kernel
def listed_owner_cubes(
    l_begin: int,
    listed: wp.array(dtype=wp.int32),
    grid_shape: wp.vec3i,
    cells_shape: wp.vec3i,
    status: wp.array(dtype=wp.uint8),
    finest_offset: int,
    band_slot: wp.array(dtype=wp.int32),
    values: wp.array(dtype=wp.float32),
    dense: wp.array3d(dtype=wp.float32),
    crossing: wp.array3d(dtype=wp.uint64),
    ends: wp.array3d(dtype=wp.int32),
    cubes: wp.array(dtype=wp.vec3i),
    corner_values: wp.array(dtype=wp.float32),
    case_tri_range: wp.array(dtype=wp.int32),
    own_vertices: wp.array(dtype=wp.int32),
    triangles: wp.array(dtype=wp.int32),
):
    """Per listed owner and each of its 64 cubes that crosses, the cube's first corner and its
    eight values at its place in the owners' order (its owner's end, ``ends``, less the owner's
    crossing cubes from it on), in Warp's marching-cubes corner order, with the vertices it makes
    (its own crossing edges) and its triangles. A thread per cube: an owner's cubes one after
    another on one thread waited out 8 dependent reads per cube."""
    l, q = wp.tid()
    o = listed[l + l_begin]
    oz = o % crossing.shape[2]
    oy = (o / crossing.shape[2]) % crossing.shape[1]
    ox = o / (crossing.shape[2] * crossing.shape[1])
    mask = crossing[ox, oy, oz]
    if (mask >> wp.uint64(q)) & wp.uint64(1) == wp.uint64(0):
        return
    out = ends[ox, oy, oz] - wp.bit_count(mask >> wp.uint64(q))
    i = ox * CELL - 1 + q / 16
    j = oy * CELL - 1 + (q / 4) % 4
    k = oz * CELL - 1 + q % 4
    cubes[out] = wp.vec3i(i, j, k)
    base = wp.int64(8) * wp.int64(out)
    # Warp's corner order: (0,0,0) (1,0,0) (1,1,0) (0,1,0), then the same at z + 1.
    for dz in range(2):
        at = base + wp.int64(4 * dz)
        corner_values[at] = value_at(i, j, k + dz, grid_shape, cells_shape, status, finest_offset, band_slot, values,
                                     dense)
        corner_values[at + wp.int64(1)] = value_at(i + 1, j, k + dz, grid_shape, cells_shape, status, finest_offset,
                                                   band_slot, values, dense)
        corner_values[at + wp.int64(2)] = value_at(i + 1, j + 1, k + dz, grid_shape, cells_shape, status,
                                                   finest_offset, band_slot, values, dense)
        corner_values[at + wp.int64(3)] = value_at(i, j + 1, k + dz, grid_shape, cells_shape, status, finest_offset,
                                                   band_slot, values, dense)
    code = cube_case(corner_values, base)
    triangles[out] = (case_tri_range[code + 1] - case_tri_range[code]) / 3
    own_vertices[out] = own_edges_before(corner_values, base, 3)


# ---------------------------------------------------------------- marching cubes on the listed cubes
# Every edge whose ends differ in sign is the x, y or z edge at corner 0 of exactly one listed
# cube (the cube whose first corner is the edge's lower end; it crosses, so it is listed): that
# cube makes the edge's vertex, and the other cubes find it through the owners' bits, so vertices
# are shared without sorting the corners.


@wp.func
def edges_cross(a: float, b: float):
    return (a < 0.0) != (b < 0.0)


@wp.func
def cube_case(corner_values: wp.array(dtype=wp.float32), base: wp.int64):
    """Warp's marching-cubes case: bit c for a corner at or above the level."""
    code = int(0)
    for c in range(8):
        if corner_values[base + wp.int64(c)] >= 0.0:
            code = code | (int(1) << int(c))
    return code


@wp.func
def along(axis: int):
    """The corner one step from corner 0 along ``axis`` (x, y, z: corners 1, 3, 4)."""
    return wp.where(axis == 0, 1, wp.where(axis == 1, 3, 4))


@wp.func
def own_edges_before(corner_values: wp.array(dtype=wp.float32), base: wp.int64, axis: int):
    """How many of the cube's own crossing edges (x, y, z at corner 0) come before ``axis`` (3: all)."""
    v0 = corner_values[base]
    n = int(0)
    for a in range(3):
        if a < axis and edges_cross(v0, corner_values[base + wp.int64(along(a))]):
            n += 1
    return n


@wp.func
def edge_vertex(corner_values: wp.array(dtype=wp.float32), vertex_ends: wp.array(dtype=wp.int32), cube: int,
                axis: int):
    """The vertex on listed cube ``cube``'s own crossing edge along ``axis``."""
    base = wp.int64(8) * wp.int64(cube)
    return vertex_ends[cube] - own_edges_before(corner_values, base, 3) + own_edges_before(corner_values, base, axis)


@wp.func
def listed_cube(i: int, j: int, k: int, crossing: wp.array3d(dtype=wp.uint64), ends: wp.array3d(dtype=wp.int32)):
    """The list index of crossing cube (i, j, k): its owner's end less the owner's cubes from it on."""
    q = (((i + 1) % CELL) * CELL + (j + 1) % CELL) * CELL + (k + 1) % CELL
    ox = (i + 1) / CELL
    oy = (j + 1) / CELL
    oz = (k + 1) / CELL
    return ends[ox, oy, oz] - wp.bit_count(crossing[ox, oy, oz] >> wp.uint64(q))


@wp.kernel
def emit_mesh(
    c_begin: int,
    cubes: wp.array(dtype=wp.vec3i),
    corner_values: wp.array(dtype=wp.float32),
    crossing: wp.array3d(dtype=wp.uint64),
    ends: wp.array3d(dtype=wp.int32),
    vertex_ends: wp.array(dtype=wp.int32),
    triangle_ends: wp.array(dtype=wp.int32),
    case_tri_range: wp.array(dtype=wp.int32),
    tri_edges: wp.array(dtype=wp.int32),
    edge_owner: wp.array(dtype=wp.vec3i),
    edge_axis: wp.array(dtype=wp.int32),
    g2w: wp.mat44,
    vertices: wp.array(dtype=wp.vec3),
    indices: wp.array(dtype=wp.int32),
):
    """Per listed cube, its own vertices in axis order (world coordinates, voxel i's centre at
    i + 0.5; placed on the edge as Warp's sparse marching cubes places them) and its triangles,
    each corner the vertex of the cube that owns the edge (``edge_owner``: that cube's offset)."""
    c = wp.tid() + c_begin
    p = cubes[c]
    base = wp.int64(8) * wp.int64(c)
    v0 = corner_values[base]
    lo = wp.vec3(float(p[0]), float(p[1]), float(p[2]))
    at = edge_vertex(corner_values, vertex_ends, c, 0)
    for axis in range(3):
        v1 = corner_values[base + wp.int64(along(axis))]
        if edges_cross(v0, v1):
            hi = lo + wp.vec3(wp.where(axis == 0, 1.0, 0.0), wp.where(axis == 1, 1.0, 0.0), wp.where(axis == 2, 1.0, 0.0))
            g = wp.lerp(lo, hi, wp.clamp((0.0 - v0) / (v1 - v0), 0.0, 1.0)) + wp.vec3(0.5, 0.5, 0.5)
            vertices[at] = wp.transform_point(g2w, g)
            at += 1
    code = cube_case(corner_values, base)
    tri_begin = case_tri_range[code]
    n_tri = (case_tri_range[code + 1] - tri_begin) / 3
    out = triangle_ends[c] - n_tri
    for t in range(3 * n_tri):
        e = tri_edges[tri_begin + t]
        q = p + edge_owner[e]
        owner = listed_cube(q[0], q[1], q[2], crossing, ends)
        indices[3 * out + t] = edge_vertex(corner_values, vertex_ends, owner, edge_axis[e])
