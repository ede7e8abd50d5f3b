"""Warp kernels of the visual hull, grouped by stage.

search:   where the object can be, coarsely: a cell of the box goes when some view sees all of
          it in front, inside its image, over pooled blocks of background only.
prepare:  per-view non-background counts in blocks of 2^(L-1) pixels, their summed-area
          table, and coverage texels: boxes of 2^L pixels laid every block (a box-filtered
          silhouette sampled at half its width, so bilinear reconstruction stays accurate on
          slanted edges).
classify: cells of the grid, coarse to fine, as OUTSIDE / INSIDE / MIXED by exact counts of
          the texels under each cell's padded footprint; children of a decided cell inherit it.
finalize: every voxel gets the clamped level-set value; only voxels in MIXED finest cells
          project into the views.

The per-view level-set value is f_v = (0.5 - c_v) * max(2^L_v * z / (focal_v * voxel_size), 2),
where c_v is the bilinear coverage at the voxel's projection: zero on the silhouette edge,
one unit per voxel across it (the signed distance in voxels near the edge), so marching cubes
sees a smooth surface.
"""

import warp as wp
from .common import Camera, bilerp

wp.set_module_options({"enable_backward": False})

OUTSIDE = wp.constant(0)
INSIDE = wp.constant(1)
MIXED = wp.constant(2)
# Finest cells only: MIXED, and some view that decides nothing sees every voxel of the cell.
MIXED_SEEN = wp.constant(3)


# ---------------------------------------------------------------- helpers


@wp.struct
class HullCoverage:
    """A view's coverage texels and summed-area table as the hull kernels read them (its camera
    is the view set's Camera)."""

    level: int  # coverage boxes are 2^level pixels wide, laid every 2^(level-1) pixels
    cov_offset: int
    cov_w: int  # blocks of 2^(level-1) pixels across; as many coverage texels
    cov_h: int
    table_offset: int


@wp.func
def grid_point(g2w: wp.mat44, gx: float, gy: float, gz: float):
    return wp.transform_point(g2w, wp.vec3(gx, gy, gz))


@wp.func
def project_view(cam: Camera, p: wp.vec3):
    q = cam.proj * wp.vec4(p[0], p[1], p[2], 1.0)
    return wp.vec3(q[0], q[1], q[2])


@wp.func
def table_sum(table: wp.array(dtype=wp.int32), cover: HullCoverage, a0: int, b0: int, a1: int, b1: int):
    """Non-background pixels in blocks [a0, a1) x [b0, b1), from the view's summed-area table."""
    base = cover.table_offset
    stride = cover.cov_w + 1
    return (table[base + b1 * stride + a1] - table[base + b0 * stride + a1]
            - table[base + b1 * stride + a0] + table[base + b0 * stride + a0])


@wp.func
def count_in_rect(table: wp.array(dtype=wp.int32), cover: HullCoverage, x0: float, y0: float, x1: float, y1: float):
    """Pixels in the blocks under [x0, x1) x [y0, y1): (all of them, the non-background ones)."""
    scale = float(1 << (cover.level - 1))
    a0 = wp.clamp(int(wp.floor(x0 / scale)), 0, cover.cov_w)
    b0 = wp.clamp(int(wp.floor(y0 / scale)), 0, cover.cov_h)
    a1 = wp.clamp(int(wp.ceil(x1 / scale)), 0, cover.cov_w)
    b1 = wp.clamp(int(wp.ceil(y1 / scale)), 0, cover.cov_h)
    s = 1 << (cover.level - 1)
    return wp.vec2i((a1 - a0) * (b1 - b0) * s * s, table_sum(table, cover, a0, b0, a1, b1))


@wp.func
def coverage_at(coverage: wp.array(dtype=wp.float32), cover: HullCoverage, u: float, y: float):
    # Texel j is the box over blocks j and j + 1: its centre is at (j + 1) blocks.
    block = float(1 << (cover.level - 1))
    w = cover.cov_w
    h = cover.cov_h
    tx = u / block - 1.0
    ty = y / block - 1.0
    fx0 = wp.floor(tx)
    fy0 = wp.floor(ty)
    ax = tx - fx0
    ay = ty - fy0
    x0 = wp.clamp(int(fx0), 0, w - 1)
    x1 = wp.clamp(int(fx0) + 1, 0, w - 1)
    y0 = wp.clamp(int(fy0), 0, h - 1)
    y1 = wp.clamp(int(fy0) + 1, 0, h - 1)
    base = cover.cov_offset
    c00 = coverage[base + y0 * w + x0]
    c10 = coverage[base + y0 * w + x1]
    c01 = coverage[base + y1 * w + x0]
    c11 = coverage[base + y1 * w + x1]
    return bilerp(c00, c10, c01, c11, ax, ay)


# ---------------------------------------------------------------- search


# The cell's projected box is widened by this many pixels: float32 rounding may then keep a cell
# that float64 would let go, never the reverse (the search must stay a bound from below).
SEARCH_SLACK_PIXELS = wp.constant(1.0e-2)


@wp.func
def cell_seen_empty(
    cell: wp.vec3i,
    cuts: int,
    unit_to_world: wp.mat44,
    cams: wp.array(dtype=Camera),
    covers: wp.array(dtype=HullCoverage),
    table: wp.array(dtype=wp.int32),
    num_views: int,
):
    """Whether some view sees ``cell`` of the unit cube [-1, 1]^3 cut ``cuts``^3 over background
    only (the views' block counts at the search's levels)."""
    scale = 2.0 / float(cuts)
    for v in range(num_views):
        cam = cams[v]
        u0 = float(1.0e30)
        u1 = float(-1.0e30)
        y0 = float(1.0e30)
        y1 = float(-1.0e30)
        front = int(1)
        for c in range(8):
            g = wp.vec3(float(cell[0] + c / 4) * scale - 1.0, float(cell[1] + (c / 2) % 2) * scale - 1.0,
                        float(cell[2] + c % 2) * scale - 1.0)
            q = project_view(cam, wp.transform_point(unit_to_world, g))
            if q[2] <= 1.0e-9:
                front = 0
            else:
                u0 = wp.min(u0, q[0] / q[2])
                u1 = wp.max(u1, q[0] / q[2])
                y0 = wp.min(y0, q[1] / q[2])
                y1 = wp.max(y1, q[1] / q[2])
        u0 -= SEARCH_SLACK_PIXELS
        y0 -= SEARCH_SLACK_PIXELS
        u1 += SEARCH_SLACK_PIXELS
        y1 += SEARCH_SLACK_PIXELS
        if front == 0 or u0 < 0.0 or y0 < 0.0 or u1 >= float(cam.width) or y1 >= float(cam.height):
            continue
        cover = covers[v]
        block = float(1 << (cover.level - 1))
        a0 = wp.clamp(int(wp.floor(u0 / block)), 0, cover.cov_w - 1)
        a1 = wp.clamp(int(wp.floor(u1 / block)), 0, cover.cov_w - 1) + 1
        b0 = wp.clamp(int(wp.floor(y0 / block)), 0, cover.cov_h - 1)
        b1 = wp.clamp(int(wp.floor(y1 / block)), 0, cover.cov_h - 1) + 1
        if table_sum(table, cover, a0, b0, a1, b1) == 0:
            return True
    return False


@wp.func
def search_kept_at(kept: wp.array3d(dtype=wp.uint8), i: int, j: int, k: int):
    n = kept.shape[0]
    if i < 0 or j < 0 or k < 0 or i >= n or j >= n or k >= n:
        return False
    return kept[i, j, k] != wp.uint8(0)


@wp.func
def search_enclosed(kept: wp.array3d(dtype=wp.uint8), i: int, j: int, k: int):
    """Whether kept cell (i, j, k)'s six neighbours are all kept: settled at this size, not halved
    (the object can come nearest only through a boundary cell)."""
    return (search_kept_at(kept, i - 1, j, k) and search_kept_at(kept, i + 1, j, k)
            and search_kept_at(kept, i, j - 1, k) and search_kept_at(kept, i, j + 1, k)
            and search_kept_at(kept, i, j, k - 1) and search_kept_at(kept, i, j, k + 1))


@wp.kernel
def search_cells_kept(
    c_begin: int,
    coarser: wp.array3d(dtype=wp.uint8),
    unit_to_world: wp.mat44,
    cams: wp.array(dtype=Camera),
    covers: wp.array(dtype=HullCoverage),
    table: wp.array(dtype=wp.int32),
    num_views: int,
    state: wp.array(dtype=wp.int32),
    kept: wp.array3d(dtype=wp.uint8),
):
    """The object search's test of a round on the box cut n^3: of the cells to test (every one in
    the first round, when ``coarser`` is empty; else the halves of the cells ``coarser`` kept on
    its boundary; none once the search has ended, ``state[0]``), those that no view sees over
    background only."""
    i, j, k = wp.tid()
    i = i + c_begin
    keep = wp.uint8(0)
    tested = False
    if state[0] == 0:
        tested = coarser.shape[0] == 0
        if not tested and search_kept_at(coarser, i / 2, j / 2, k / 2):
            tested = not search_enclosed(coarser, i / 2, j / 2, k / 2)
    if tested:
        if not cell_seen_empty(wp.vec3i(i, j, k), kept.shape[0], unit_to_world, cams, covers, table, num_views):
            keep = wp.uint8(1)
    kept[i, j, k] = keep


@wp.kernel
def search_settle(
    kept: wp.array3d(dtype=wp.uint8),
    boundary: int,
    lattice_to_world: wp.mat44,
    num_views: int,
    cams: wp.array(dtype=Camera),
    most: int,
    nearest: wp.array2d(dtype=wp.float32),
    state: wp.array(dtype=wp.int32),
):
    """A round's kept cells, their nearest corners folded into ``nearest`` (rows per first index,
    as :func:`blocks_near_depth`): the enclosed ones', the boundary ones counted into ``state[1]``
    (``boundary`` 0); the boundary ones', when the round ended the search with them unsettled
    (``boundary`` 1, ``state[2]``). One launch even on the CPU: the count's atomics are safe only
    so (2M cells at most)."""
    i, j, k = wp.tid()
    if kept[i, j, k] == wp.uint8(0):
        return
    enclosed = search_enclosed(kept, i, j, k)
    if boundary == 0:
        if enclosed:
            fold_block_near_depth(i, j, k, 1.0, lattice_to_world, num_views, cams, most, 0, nearest)
        else:
            wp.atomic_add(state, 1, 1)
    elif state[2] != 0 and not enclosed:
        fold_block_near_depth(i, j, k, 1.0, lattice_to_world, num_views, cams, most, 0, nearest)


@wp.kernel
def search_decide(state: wp.array(dtype=wp.int32), last: int, budget: int):
    """After a round's count (one thread): the search ends when no boundary cell is left, or,
    with its boundary cells settled as they are, in the last round or when their halves would
    pass the budget. ``state``: ended, the round's boundary count, settle the boundary."""
    if state[0] != 0:
        return
    left = state[1]
    state[1] = 0
    if left == 0:
        state[0] = 1
    elif last != 0 or 8 * left > budget:
        state[0] = 1
        state[2] = 1


# ---------------------------------------------------------------- prepare


@wp.func
def block_of(cover: HullCoverage, t: int):
    """(x, y) of block ``t`` of a view, or (-1, -1) past its last block."""
    if t >= cover.cov_w * cover.cov_h:
        return wp.vec2i(-1, -1)
    return wp.vec2i(t % cover.cov_w, t / cover.cov_w)


@wp.kernel
def count_blocks(
    v_begin: int,
    masks: wp.array(dtype=wp.uint8),
    cams: wp.array(dtype=Camera),
    covers: wp.array(dtype=HullCoverage),
    counts: wp.array(dtype=wp.int32),
):
    """Non-background pixels per block, row-major per view."""
    v, t = wp.tid()
    v = v + v_begin
    cam = cams[v]
    cover = covers[v]
    xy = block_of(cover, t)
    if xy[0] < 0:
        return
    tx = xy[0]
    ty = xy[1]
    s = 1 << (cover.level - 1)
    base = cam.pixel_offset
    other = int(0)
    for yy in range(ty * s, ty * s + s):
        for xx in range(tx * s, tx * s + s):
            # Pixels past the image edge pad the last blocks as "unknown": no constraint.
            if xx >= cam.width or yy >= cam.height:
                other += 1
            elif masks[base + wp.int64(yy * cam.width + xx)] != wp.uint8(0):
                other += 1
    counts[cover.cov_offset + t] = other


@wp.func
def run_before(scan: wp.array(dtype=wp.int32), start: int):
    """Sum of everything before ``start`` in an inclusive scan."""
    total = int(0)
    if start > 0:
        total = scan[start - 1]
    return total


@wp.kernel
def row_sums_transposed(v_begin: int, covers: wp.array(dtype=HullCoverage), scanned: wp.array(dtype=wp.int32),
                        out: wp.array(dtype=wp.int32)):
    """Prefix sums along each row (from one scan of all rows), written column-major per view."""
    v, t = wp.tid()
    v = v + v_begin
    cover = covers[v]
    w = cover.cov_w
    h = cover.cov_h
    xy = block_of(cover, t)
    if xy[0] < 0:
        return
    x = xy[0]
    y = xy[1]
    row = cover.cov_offset + y * w
    out[cover.cov_offset + x * h + y] = scanned[cover.cov_offset + t] - run_before(scanned, row)


@wp.kernel
def table_from_columns(v_begin: int, covers: wp.array(dtype=HullCoverage), scanned: wp.array(dtype=wp.int32),
                       table: wp.array(dtype=wp.int32)):
    """Summed-area table (h + 1) x (w + 1), first row and column zero, from one scan of the
    column-major row sums."""
    v, t = wp.tid()
    v = v + v_begin
    cover = covers[v]
    w = cover.cov_w
    h = cover.cov_h
    xy = block_of(cover, t)
    if xy[0] < 0:
        return
    x = xy[0]
    y = xy[1]
    col = cover.cov_offset + x * h
    tb = cover.table_offset
    table[tb + (y + 1) * (w + 1) + x + 1] = scanned[col + y] - run_before(scanned, col)
    if x == 0:
        table[tb + (y + 1) * (w + 1)] = 0
    if y == 0:
        table[tb + x + 1] = 0
        if x == 0:
            table[tb] = 0


@wp.kernel
def coverage_from_table(v_begin: int, covers: wp.array(dtype=HullCoverage), table: wp.array(dtype=wp.int32),
                        coverage: wp.array(dtype=wp.float32)):
    """Coverage of the box over blocks [j, j + 2) per axis; blocks past the edge are unknown."""
    v, t = wp.tid()
    v = v + v_begin
    cover = covers[v]
    w = cover.cov_w
    h = cover.cov_h
    xy = block_of(cover, t)
    if xy[0] < 0:
        return
    tx = xy[0]
    ty = xy[1]
    a1 = wp.min(tx + 2, w)
    b1 = wp.min(ty + 2, h)
    inside = table_sum(table, cover, tx, ty, a1, b1)
    s = 1 << (cover.level - 1)
    missing = 4 - (a1 - tx) * (b1 - ty)
    coverage[cover.cov_offset + t] = float(inside + missing * s * s) / float(4 * s * s)


# ---------------------------------------------------------------- classify


@wp.kernel
def classify_cells(
    a_begin: int,
    level: int,
    cell_size: wp.array(dtype=wp.int32),
    level_offset: wp.array(dtype=wp.int32),
    level_shape: wp.array2d(dtype=wp.int32),
    status: wp.array(dtype=wp.uint8),
    grid_shape: wp.vec3i,
    g2w: wp.mat44,
    num_views: int,
    cams: wp.array(dtype=Camera),
    covers: wp.array(dtype=HullCoverage),
    table: wp.array(dtype=wp.int32),
    finest: int,
    edge_views: wp.array2d(dtype=wp.uint32),
):
    a, b, c = wp.tid()
    a = a + a_begin
    sy = level_shape[level, 1]
    sz = level_shape[level, 2]
    out = level_offset[level] + (a * sy + b) * sz + c
    s = cell_size[level]
    if level > 0:
        ps = cell_size[level - 1] / s
        py = level_shape[level - 1, 1]
        pz = level_shape[level - 1, 2]
        parent = status[level_offset[level - 1] + ((a / ps) * py + b / ps) * pz + c / ps]
        if parent != wp.uint8(MIXED):
            status[out] = parent
            return
    i0 = a * s
    j0 = b * s
    k0 = c * s
    if i0 >= grid_shape[0] or j0 >= grid_shape[1] or k0 >= grid_shape[2]:
        status[out] = wp.uint8(OUTSIDE)
        return
    # The box spanned by the voxel centres of this cell.
    lo = wp.vec3(float(i0) + 0.5, float(j0) + 0.5, float(k0) + 0.5)
    hi = wp.vec3(
        float(wp.min(i0 + s, grid_shape[0])) - 0.5,
        float(wp.min(j0 + s, grid_shape[1])) - 0.5,
        float(wp.min(k0 + s, grid_shape[2])) - 0.5,
    )
    inside_ok = bool(True)
    seen_whole = bool(False)
    cell = (a * sy + b) * sz + c
    if finest != 0:
        for word in range(edge_views.shape[1]):
            edge_views[cell, word] = wp.uint32(0)
    for v in range(num_views):
        cam = cams[v]
        cover = covers[v]
        umin = float(1.0e30)
        vmin = float(1.0e30)
        umax = float(-1.0e30)
        vmax = float(-1.0e30)
        behind = bool(False)
        for corner in range(8):
            gx = lo[0]
            gy = lo[1]
            gz = lo[2]
            if corner & 1:
                gx = hi[0]
            if corner & 2:
                gy = hi[1]
            if corner & 4:
                gz = hi[2]
            q = project_view(cam, grid_point(g2w, gx, gy, gz))
            if q[2] <= 1.0e-6:
                behind = True
            else:
                umin = wp.min(umin, q[0] / q[2])
                umax = wp.max(umax, q[0] / q[2])
                vmin = wp.min(vmin, q[1] / q[2])
                vmax = wp.max(vmax, q[1] / q[2])
        edge = bool(False)
        if behind:
            # Part of the cell is behind this camera: its projection is not the corners' hull.
            inside_ok = False
            edge = True
        width = float(cam.width)
        height = float(cam.height)
        if not behind and not (umax < 0.0 or vmax < 0.0 or umin >= width or vmin >= height):
            whole = umin >= 0.0 and vmin >= 0.0 and umax < width and vmax < height
            # Bilinear coverage at a point reads boxes reaching one box width (2^level px) away.
            pad = float(1 << cover.level) + 1.0
            counts = count_in_rect(table, cover, wp.max(umin - pad, 0.0), wp.max(vmin - pad, 0.0),
                                   wp.min(umax + pad, width), wp.min(vmax + pad, height))
            if whole and counts[1] == 0:
                status[out] = wp.uint8(OUTSIDE)
                return
            if counts[1] < counts[0]:
                inside_ok = False
                edge = True
            elif whole:
                seen_whole = True  # f <= -1 at every voxel here: this view cannot raise the max
            else:
                edge = True  # it alone may see some voxels of the cell
        if edge and finest != 0:
            edge_views[cell, v / 32] = edge_views[cell, v / 32] | (wp.uint32(1) << wp.uint32(v % 32))
    if inside_ok and seen_whole:
        status[out] = wp.uint8(INSIDE)
    elif seen_whole and finest != 0:
        status[out] = wp.uint8(MIXED_SEEN)
    else:
        status[out] = wp.uint8(MIXED)


# ---------------------------------------------------------------- finalize


@wp.func
def voxel_level_set(g2w: wp.mat44, gx: float, gy: float, gz: float, voxel_size: float, num_views: int,
                    cams: wp.array(dtype=Camera), covers: wp.array(dtype=HullCoverage),
                    coverage: wp.array(dtype=wp.float32),
                    edge_views: wp.array2d(dtype=wp.uint32), cell: int, seen_already: bool):
    """Clamped max over views of the per-view level set; with ``cell`` >= 0 only the views
    flagged in ``edge_views[cell]`` (the others give <= -1 there, or see nothing)."""
    p = grid_point(g2w, gx, gy, gz)
    best = float(-1.0e30)
    seen = seen_already
    for v in range(num_views):
        if cell >= 0:
            if (edge_views[cell, v / 32] & (wp.uint32(1) << wp.uint32(v % 32))) == wp.uint32(0):
                continue
        cam = cams[v]
        q = project_view(cam, p)
        if q[2] <= 1.0e-6:
            continue
        u = q[0] / q[2]
        y = q[1] / q[2]
        if u < 0.0 or y < 0.0 or u >= float(cam.width) or y >= float(cam.height):
            continue
        seen = True
        cover = covers[v]
        cov = coverage_at(coverage, cover, u, y)
        # Scaled to reach +-1 before the ramp saturates, so decided cells (+-1) agree with it;
        # scaling moves no zero crossing.
        f = (0.5 - cov) * wp.max(float(1 << cover.level) * q[2] / (cam.focal * voxel_size), 2.0)
        best = wp.max(best, f)
        if best >= 1.0:
            break
    if not seen:
        best = 1.0
    return wp.clamp(best, -1.0, 1.0)


@wp.kernel
def finalize_field(
    i_begin: int,
    num_levels: int,
    cell_size: wp.array(dtype=wp.int32),
    level_offset: wp.array(dtype=wp.int32),
    level_shape: wp.array2d(dtype=wp.int32),
    status: wp.array(dtype=wp.uint8),
    g2w: wp.mat44,
    voxel_size: float,
    num_views: int,
    cams: wp.array(dtype=Camera),
    covers: wp.array(dtype=HullCoverage),
    coverage: wp.array(dtype=wp.float32),
    edge_views: wp.array2d(dtype=wp.uint32),
    field: wp.array3d(dtype=wp.float32),
    occupancy: wp.array3d(dtype=wp.uint8),
):
    i, j, k = wp.tid()
    i = i + i_begin
    cell = int(0)
    st = wp.uint8(MIXED)
    for level in range(num_levels):
        s = cell_size[level]
        cell = ((i / s) * level_shape[level, 1] + j / s) * level_shape[level, 2] + k / s
        st = status[level_offset[level] + cell]
        if st == wp.uint8(INSIDE):
            field[i, j, k] = -1.0
            occupancy[i, j, k] = wp.uint8(1)
            return
        if st == wp.uint8(OUTSIDE):
            field[i, j, k] = 1.0
            occupancy[i, j, k] = wp.uint8(0)
            return
    f = voxel_level_set(g2w, float(i) + 0.5, float(j) + 0.5, float(k) + 0.5, voxel_size, num_views, cams, covers,
                        coverage, edge_views, cell, st == wp.uint8(MIXED_SEEN))
    field[i, j, k] = f
    if f < 0.0:
        occupancy[i, j, k] = wp.uint8(1)
    else:
        occupancy[i, j, k] = wp.uint8(0)


@wp.kernel
def brute_force_field(i_begin: int, g2w: wp.mat44, voxel_size: float, num_views: int,
                      cams: wp.array(dtype=Camera), covers: wp.array(dtype=HullCoverage),
                      coverage: wp.array(dtype=wp.float32), no_views: wp.array2d(dtype=wp.uint32),
                      field: wp.array3d(dtype=wp.float32)):
    """Every voxel against every view: the bench's baseline and the classifier's check."""
    i, j, k = wp.tid()
    i = i + i_begin
    field[i, j, k] = voxel_level_set(g2w, float(i) + 0.5, float(j) + 0.5, float(k) + 0.5, voxel_size,
                                     num_views, cams, covers, coverage, no_views, -1, False)


# ---------------------------------------------------------------- the hull's depth per view


@wp.kernel
def occupied_blocks(b_begin: int, voxels: wp.array3d(dtype=wp.uint8), blocks: wp.array3d(dtype=wp.uint8)):
    """Blocks of 4^3 voxels holding an occupied one (voxels past the grid's end count as empty)."""
    bx, by, bz = wp.tid()
    bx = bx + b_begin
    hit = wp.uint8(0)
    for q in range(64):
        i = bx * 4 + q / 16
        j = by * 4 + (q / 4) % 4
        k = bz * 4 + q % 4
        if i < voxels.shape[0] and j < voxels.shape[1] and k < voxels.shape[2]:
            if voxels[i, j, k] != wp.uint8(0):
                hit = wp.uint8(1)
    blocks[bx, by, bz] = hit


@wp.func
def fold_block_near_depth(bx: int, by: int, bz: int, block: float, g2w: wp.mat44, num_views: int,
                          cams: wp.array(dtype=Camera), most: int, in_front_only: int,
                          nearest: wp.array2d(dtype=wp.float32)):
    """Block (bx, by, bz)'s nearest depth per view into ``nearest[bx]``, if at least ``most``
    views see its centre: see :func:`blocks_near_depth`."""
    lo = wp.vec3(float(bx), float(by), float(bz)) * block
    centre = grid_point(g2w, lo[0] + 0.5 * block, lo[1] + 0.5 * block, lo[2] + 0.5 * block)
    seen = int(0)
    for v in range(num_views):
        cam = cams[v]
        q = project_view(cam, centre)
        if q[2] > 1.0e-9:
            u = q[0] / q[2]
            y = q[1] / q[2]
            if u >= 0.0 and y >= 0.0 and u < float(cam.width) and y < float(cam.height):
                seen += 1
    if seen < most:
        return
    origin = grid_point(g2w, lo[0], lo[1], lo[2])
    for v in range(num_views):
        cam = cams[v]
        # Depth is linear along the block's edges: its nearest corner, unless that one is behind.
        z0 = project_view(cam, origin)[2]
        steps = wp.vec3(0.0)
        nearest_corner = z0
        for a in range(3):
            edge = wp.vec3(g2w[0, a], g2w[1, a], g2w[2, a]) * block
            steps[a] = cam.proj[2, 0] * edge[0] + cam.proj[2, 1] * edge[1] + cam.proj[2, 2] * edge[2]
            nearest_corner += wp.min(steps[a], 0.0)
        depth = nearest_corner
        if nearest_corner <= 0.0 and in_front_only != 0:
            depth = float(1.0e30)
            for c in range(8):
                z = z0 + float(c / 4) * steps[0] + float((c / 2) % 2) * steps[1] + float(c % 2) * steps[2]
                if z > 0.0:
                    depth = wp.min(depth, z)
        # Most blocks lie behind the row's nearest so far: reading first spares the atomics
        # that a whole row of threads would otherwise queue on one address.
        if depth < 1.0e30 and depth < nearest[bx, v]:
            wp.atomic_min(nearest, bx, v, depth)


@wp.kernel
def blocks_near_depth(
    b_begin: int,
    blocks: wp.array3d(dtype=wp.uint8),
    block: float,
    g2w: wp.mat44,
    num_views: int,
    cams: wp.array(dtype=Camera),
    most: int,
    in_front_only: int,
    nearest: wp.array2d(dtype=wp.float32),
):
    """Per view, the nearest depth of the marked blocks (of ``block`` voxels on a side) that at
    least ``most`` views see at their centre: a min over the block's corners (those in front of
    the view with ``in_front_only``), into ``nearest[bx]`` (one row per first index, so that CPU
    slabs never add into one row)."""
    bx, by, bz = wp.tid()
    bx = bx + b_begin
    if blocks[bx, by, bz] != wp.uint8(0):
        fold_block_near_depth(bx, by, bz, block, g2w, num_views, cams, most, in_front_only, nearest)
