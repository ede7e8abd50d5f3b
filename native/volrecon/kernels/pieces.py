"""Warp kernels of a result's connected pieces (26-connected occupied voxels), grouped by stage.

join:   union-find over flat voxel indices: each occupied voxel joins its 13 occupied neighbours
        of lower index; a root always takes the smaller of two roots as its parent (by compare
        and swap), so a piece's root is its first voxel in C order.
label:  every voxel's root, then the roots numbered in index order (an inclusive scan of the
        root flags): the numbering scipy.ndimage.label gives, 0 off the pieces.
tally:  per piece, its voxels and its bounding box.
seen:   per piece and view, whether one of its surface voxels' centres is the nearest surface at
        its pixel (within a tolerance) in the depth buffer of the whole result.

The joins need atomics that hold across threads: on the CPU they run as one launch on one thread.
"""

import warp as wp
from .common import Camera, project

wp.set_module_options({"enable_backward": False})

NO_PIECE = wp.constant(-1)


@wp.func
def flat_index(i: int, j: int, k: int, ny: int, nz: int):
    return (i * ny + j) * nz + k


# ---------------------------------------------------------------- join


@wp.kernel
def pieces_start(occupancy: wp.array3d(dtype=wp.uint8), parent: wp.array(dtype=wp.int32)):
    i, j, k = wp.tid()
    me = flat_index(i, j, k, occupancy.shape[1], occupancy.shape[2])
    parent[me] = wp.where(occupancy[i, j, k] != wp.uint8(0), me, NO_PIECE)


@wp.func
def root_of(parent: wp.array(dtype=wp.int32), i: int):
    r = i
    while parent[r] != r:
        r = parent[r]
    return r


@wp.func
def fresh_root_of(parent: wp.array(dtype=wp.int32), i: int):
    """root_of through atomic reads: what another thread's swap wrote, not a cached copy."""
    r = i
    up = wp.atomic_add(parent, r, 0)
    while up != r:
        r = up
        up = wp.atomic_add(parent, r, 0)
    return r


@wp.func
def join(parent: wp.array(dtype=wp.int32), a: int, b: int):
    ra = root_of(parent, a)
    rb = root_of(parent, b)
    while ra != rb:
        hi = wp.max(ra, rb)
        lo = wp.min(ra, rb)
        old = wp.atomic_cas(parent, hi, hi, lo)
        if old == hi:
            ra = lo
            rb = lo
        else:  # another join gave hi a parent first: join from the roots as they are now
            ra = fresh_root_of(parent, old)
            rb = fresh_root_of(parent, lo)


@wp.kernel
def pieces_join(occupancy: wp.array3d(dtype=wp.uint8), parent: wp.array(dtype=wp.int32)):
    i, j, k = wp.tid()
    if occupancy[i, j, k] == wp.uint8(0):
        return
    nx = occupancy.shape[0]
    ny = occupancy.shape[1]
    nz = occupancy.shape[2]
    me = flat_index(i, j, k, ny, nz)
    # The 13 of the 26 neighbours that come earlier in C order.
    for o in range(13):
        di = int(-1)
        dj = o / 3 - 1
        dk = o % 3 - 1
        if o >= 9:
            di = 0
            dj = wp.where(o < 12, -1, 0)
            dk = wp.where(o < 12, o - 10, -1)
        a = i + di
        b = j + dj
        c = k + dk
        if a >= 0 and b >= 0 and c >= 0 and a < nx and b < ny and c < nz:
            if occupancy[a, b, c] != wp.uint8(0):
                join(parent, me, flat_index(a, b, c, ny, nz))


# ---------------------------------------------------------------- label


@wp.kernel
def pieces_roots(parent: wp.array(dtype=wp.int32), is_root: wp.array(dtype=wp.int32)):
    t = wp.tid()
    is_root[t] = wp.where(parent[t] == t, 1, 0)


@wp.kernel
def pieces_number(parent: wp.array(dtype=wp.int32), rank: wp.array(dtype=wp.int32),
                  labels: wp.array(dtype=wp.int32)):
    """``rank``: the inclusive scan of the root flags, so a root's own rank is its label."""
    t = wp.tid()
    p = parent[t]
    label = int(0)
    if p != NO_PIECE:
        label = rank[root_of(parent, p)]
    labels[t] = label


# ---------------------------------------------------------------- tally


@wp.kernel
def pieces_tally(labels: wp.array3d(dtype=wp.int32), voxels: wp.array(dtype=wp.int64),
                 lo: wp.array2d(dtype=wp.int32), hi: wp.array2d(dtype=wp.int32)):
    i, j, k = wp.tid()
    label = labels[i, j, k]
    if label == 0:
        return
    p = label - 1
    wp.atomic_add(voxels, p, wp.int64(1))
    at = wp.vec3i(i, j, k)
    for a in range(3):
        wp.atomic_min(lo, p, a, at[a])
        wp.atomic_max(hi, p, a, at[a])


# ---------------------------------------------------------------- seen


@wp.kernel
def pieces_seen(labels: wp.array3d(dtype=wp.int32), cams: wp.array(dtype=Camera), num_views: int,
                grid_to_world: wp.mat44, depth: wp.array(dtype=wp.float32), tolerance: float,
                seen: wp.array2d(dtype=wp.int32)):
    """seen[piece, view] = 1 where a surface voxel of the piece (one with an empty 6-neighbour,
    or on the grid's border) is within ``tolerance`` of the nearest surface at its pixel."""
    i, j, k = wp.tid()
    label = labels[i, j, k]
    if label == 0:
        return
    nx = labels.shape[0]
    ny = labels.shape[1]
    nz = labels.shape[2]
    surface = i == 0 or j == 0 or k == 0 or i == nx - 1 or j == ny - 1 or k == nz - 1
    if not surface:
        surface = (labels[i - 1, j, k] == 0 or labels[i + 1, j, k] == 0 or labels[i, j - 1, k] == 0
                   or labels[i, j + 1, k] == 0 or labels[i, j, k - 1] == 0 or labels[i, j, k + 1] == 0)
    if not surface:
        return
    centre = wp.transform_point(grid_to_world, wp.vec3(float(i) + 0.5, float(j) + 0.5, float(k) + 0.5))
    for v in range(num_views):
        cam = cams[v]
        q = project(cam, centre)
        if q[2] > 0.0:
            u = q[0] / q[2]
            y = q[1] / q[2]
            if u >= 0.0 and y >= 0.0 and u < float(cam.width) and y < float(cam.height):
                pixel = cam.pixel_offset + wp.int64(int(y) * cam.width + int(u))
                if q[2] <= depth[pixel] + tolerance:
                    seen[label - 1, v] = 1
