"""Warp kernels of Space Carving (Kutulakos & Seitz, section 5), grouped by stage.

A sweep moves a plane of voxels along one grid axis. Each plane is two launches over its
voxels, each looping over the cameras:

test:  every surface voxel on the plane gathers the colours of the cameras in its pyramidal
       beam (Fig. 6: the cameras whose direction from the voxel centre leaves through the face
       the sweep comes from) whose pixel under the voxel is not yet marked, adds them to its
       running sums (sum, sum of squares, count: eq. 2) and is judged consistent or not.
       Voxels on one plane cannot occlude each other for the cameras of their beams (a ray that
       leaves through a voxel's back face crosses no other voxel of its plane), so the whole
       plane is judged at once from the marks of the planes before it.
cover: (with masks) an inconsistent voxel that is the last one left on the ray of an object
       pixel is kept: Definition 2 asks every non-background pixel to be the projection of a
       point of the shape, so such a voxel belongs to every photo-consistent subset.
apply: inconsistent voxels are carved; the kept ones mark their footprint in every camera on
       the swept side of the plane, for the planes after it.
colour: the carved shape's colour at any point: the trilinear mean of the colours of the kept,
       seen voxels among the eight around it (vertex colours, the colour error per view).

A voxel's footprint in a view is the square of pixels whose centres lie within half a projected
voxel of its projected centre; its colour in that view is the mean of the footprint's unmarked object pixels.
"""

import warp as wp
from ...kernels.common import Camera, project

wp.set_module_options({"enable_backward": False})

# Plane cells as the apply kernel reads them.
CELL_EMPTY = wp.constant(0)
CELL_KEEP = wp.constant(1)
CELL_CARVE = wp.constant(2)
CELL_LONE = wp.constant(3)  # inconsistent, but the last voxel on an object pixel's ray: kept
# Voxels the stereo saw through, as carving.seen_through_classes marks them.
SEEN_SKIN = wp.constant(1)
SEEN_DEEP = wp.constant(2)
OBJECT = wp.constant(255)  # as viewset.OBJECT
CONSISTENCY_STD = wp.constant(0)
CONSISTENCY_CHI2 = wp.constant(1)
CONSISTENCY_ADAPTIVE = wp.constant(2)
# At most this many samples per footprint axis are read for a colour (marking reads them all).
FOOTPRINT_SAMPLES = wp.constant(8)
# A kept voxel may mark nothing when the voxels this near it on its plane and the planes before
# it all stay (see hidden_behind_kept_voxels). At 128^3 from 36 views of 1024x768, two voxels kept
# every voxel of sample:cup, carved_box and bowl, and the torus's IoU (0.9816 against 0.9815,
# 6 of 204,661 voxels differ). One was too near: the torus 0.9783, the bowl 0.8716 against
# 0.8752. The footprints are squares of half a projected voxel: a line through a corner of the
# voxel in front can miss its square, and the next voxel's catches it.
HIDDEN_REACH = wp.constant(2)


# ---------------------------------------------------------------- helpers


@wp.struct
class SweepCameras:
    """The grid and the views as both plane launches read them."""

    g2w: wp.mat44
    w2g: wp.mat44
    voxel_size: float
    num_views: int
    cameras: wp.array(dtype=Camera)  # the view set's
    cam_grid: wp.array(dtype=wp.vec3)  # camera centres in grid coordinates
    # The start's occupied voxels lie in [occupied_lo, occupied_hi): carving only shrinks them,
    # so a voxel walk that leaves this box meets nothing more.
    occupied_lo: wp.vec3i
    occupied_hi: wp.vec3i


@wp.struct
class SweepPlane:
    axis: int
    sign: int  # 1: the plane moves towards +axis, the cameras below it are on the swept side
    index: int
    nb: int  # cells along axis (axis + 1) % 3


@wp.func
def plane_voxel(axis: int, index: int, t: int, nb: int):
    """Voxel (i, j, k) of cell ``t`` of the plane ``index`` across ``axis``; the plane's cells
    run over axis (axis + 1) % 3 fastest, then (axis + 2) % 3."""
    tb = t % nb
    tc = t / nb
    if axis == 0:
        return wp.vec3i(index, tb, tc)
    if axis == 1:
        return wp.vec3i(tc, index, tb)
    return wp.vec3i(tb, tc, index)


@wp.func
def listed_cell(row: int, cell_list: wp.array(dtype=wp.int32), list_first: int):
    """The plane cell of launch row ``row``: the row itself, or (``list_first`` >= 0) the
    entry of ``cell_list`` it points to (the CPU launches over the plane's occupied cells alone)."""
    if list_first < 0:
        return row
    return cell_list[list_first + row]


@wp.func
def is_occupied(occupancy: wp.array3d(dtype=wp.uint8), i: int, j: int, k: int):
    if i < 0 or j < 0 or k < 0:
        return False
    if i >= occupancy.shape[0] or j >= occupancy.shape[1] or k >= occupancy.shape[2]:
        return False
    return occupancy[i, j, k] != wp.uint8(0)


@wp.func
def is_surface(occupancy: wp.array3d(dtype=wp.uint8), v: wp.vec3i):
    """An occupied voxel with an empty (or outside-the-grid) 6-neighbour."""
    i = v[0]
    j = v[1]
    k = v[2]
    return not (is_occupied(occupancy, i - 1, j, k) and is_occupied(occupancy, i + 1, j, k)
                and is_occupied(occupancy, i, j - 1, k) and is_occupied(occupancy, i, j + 1, k)
                and is_occupied(occupancy, i, j, k - 1) and is_occupied(occupancy, i, j, k + 1))


@wp.func
def occupancy_normal(occupancy: wp.array3d(dtype=wp.uint8), v: wp.vec3i):
    """Outward normal of the shape at voxel ``v``: the sum of the directions to its empty voxels
    of the 3x3x3 block around it (outside the grid counts as empty); zero when it has none."""
    n = wp.vec3(0.0)
    for a in range(-1, 2):
        for b in range(-1, 2):
            for c in range(-1, 2):
                if not is_occupied(occupancy, v[0] + a, v[1] + b, v[2] + c):
                    n += wp.vec3(float(a), float(b), float(c))
    length = wp.length(n)
    if length > 0.0:
        return n / length
    return n


@wp.func
def plane_cell(axis: int, v: wp.vec3i, nb: int):
    """The cell of voxel ``v`` on its plane across ``axis``: plane_voxel's inverse."""
    if axis == 0:
        return v[2] * nb + v[1]
    if axis == 1:
        return v[0] * nb + v[2]
    return v[1] * nb + v[0]


@wp.func
def kept_after_plane(occupancy: wp.array3d(dtype=wp.uint8), cells: wp.array(dtype=wp.uint8), plane: SweepPlane,
                     v: wp.vec3i):
    """Whether voxel ``v`` stays occupied once the plane is applied: on the plane, only its
    consistent voxels (every voxel judged inconsistent counts as carved, so the answer does not
    depend on the order the cover test runs in)."""
    if v[plane.axis] == plane.index:
        return cells[plane_cell(plane.axis, v, plane.nb)] == wp.uint8(CELL_KEEP)
    return occupancy[v[0], v[1], v[2]] != wp.uint8(0)


@wp.func
def walk_step(d: float):
    """A voxel walk's (Amanatides & Woo) step along one axis of direction ``d``."""
    if d > 0.0:
        return 1
    if d < 0.0:
        return -1
    return 0


@wp.func
def walk_first_crossing(cur: int, p: float, d: float):
    """The ray parameter at which the walk from ``p`` (in voxel ``cur``) first leaves it along one axis."""
    if d > 0.0:
        return (float(cur + 1) - p) / d
    if d < 0.0:
        return (float(cur) - p) / d
    return 1.0e30


@wp.func
def walk_crossing_step(d: float):
    """The ray parameter between two crossings along one axis."""
    if d != 0.0:
        return 1.0 / wp.abs(d)
    return 1.0e30


@wp.func
def walk_axis(t_max: wp.vec3):
    """The axis whose voxel boundary the walk crosses next."""
    if t_max[0] <= t_max[1] and t_max[0] <= t_max[2]:
        return 0
    if t_max[1] <= t_max[2]:
        return 1
    return 2


@wp.func
def walk_can_meet(occupancy: wp.array3d(dtype=wp.uint8), cur: wp.vec3i, step: wp.vec3i, lo: wp.vec3i,
                  hi: wp.vec3i):
    """Whether a walk at voxel ``cur`` moving by ``step`` can still cross a voxel of the box
    [lo, hi): it is inside the grid, and on no axis past the box and moving on or along it."""
    ok = bool(True)
    for a in range(3):
        if cur[a] < 0 or cur[a] >= occupancy.shape[a]:
            ok = False
        if (cur[a] < lo[a] and step[a] <= 0) or (cur[a] >= hi[a] and step[a] >= 0):
            ok = False
    return ok


@wp.func
def line_meets_kept_voxel(occupancy: wp.array3d(dtype=wp.uint8), cells: wp.array(dtype=wp.uint8),
                          plane: SweepPlane, v: wp.vec3i, p: wp.vec3, d: wp.vec3, lo: wp.vec3i, hi: wp.vec3i):
    """Whether either half-line from ``p`` (along ``d`` and along ``-d``, grid coordinates)
    crosses a voxel other than ``v`` that stays occupied: two voxel walks (Amanatides & Woo) from
    the voxel holding ``p`` until they leave the grid or can no longer enter the box [lo, hi) of
    the start's occupied voxels, a step of each in turn, so that the answer
    costs twice the shorter walk (one half-line mostly meets a voxel within a step or two, the
    other may cross the whole grid)."""
    start = wp.vec3i(int(wp.floor(p[0])), int(wp.floor(p[1])), int(wp.floor(p[2])))
    fwd = wp.vec3i(start[0], start[1], start[2])
    back = wp.vec3i(start[0], start[1], start[2])
    step = wp.vec3i(walk_step(d[0]), walk_step(d[1]), walk_step(d[2]))
    t_delta = wp.vec3(walk_crossing_step(d[0]), walk_crossing_step(d[1]), walk_crossing_step(d[2]))
    t_fwd = wp.vec3(walk_first_crossing(start[0], p[0], d[0]), walk_first_crossing(start[1], p[1], d[1]),
                    walk_first_crossing(start[2], p[2], d[2]))
    t_back = wp.vec3(walk_first_crossing(start[0], p[0], -d[0]), walk_first_crossing(start[1], p[1], -d[1]),
                     walk_first_crossing(start[2], p[2], -d[2]))
    fwd_on = bool(True)
    back_on = bool(True)
    n_steps = occupancy.shape[0] + occupancy.shape[1] + occupancy.shape[2] + 3
    for _ in range(n_steps):
        if fwd_on:
            if not walk_can_meet(occupancy, fwd, step, lo, hi):
                fwd_on = False
            elif (fwd[0] != v[0] or fwd[1] != v[1] or fwd[2] != v[2]) and kept_after_plane(occupancy, cells, plane,
                                                                                           fwd):
                return True
            else:
                a = walk_axis(t_fwd)
                fwd[a] = fwd[a] + step[a]
                t_fwd[a] = t_fwd[a] + t_delta[a]
        if back_on:
            if not walk_can_meet(occupancy, back, -step, lo, hi):
                back_on = False
            elif (back[0] != v[0] or back[1] != v[1] or back[2] != v[2]) and kept_after_plane(occupancy, cells, plane,
                                                                                              back):
                return True
            else:
                a = walk_axis(t_back)
                back[a] = back[a] - step[a]
                t_back[a] = t_back[a] + t_delta[a]
        if not fwd_on and not back_on:
            return False
    return False


@wp.func
def pixel_left_bare(occupancy: wp.array3d(dtype=wp.uint8), cells: wp.array(dtype=wp.uint8), plane: SweepPlane,
                    cams: SweepCameras, cam: Camera, cam_grid: wp.vec3, masks: wp.array(dtype=wp.uint8),
                    v: wp.vec3i, px: int, py: int, depth: float):
    """Whether object pixel (px, py) of the view would show no voxel once ``v`` is carved: its
    line, walked both ways from the depth of ``v``, meets no other voxel that stays."""
    if masks[cam.pixel_offset + wp.int64(py * cam.width + px)] != wp.uint8(OBJECT):
        return False
    ray = cam.rays * wp.vec3(float(px) + 0.5, float(py) + 0.5, 1.0)
    p = wp.transform_point(cams.w2g, cam.centre + ray * depth)
    return not line_meets_kept_voxel(occupancy, cells, plane, v, p, p - cam_grid, cams.occupied_lo,
                                     cams.occupied_hi)


@wp.func
def beam_axis(d: wp.vec3):
    """The axis a direction leaves a voxel through: its largest component (ties: lowest axis)."""
    ax = wp.abs(d[0])
    ay = wp.abs(d[1])
    az = wp.abs(d[2])
    if ax >= ay and ax >= az:
        return 0
    if ay >= az:
        return 1
    return 2


@wp.func
def pixel_in_view(cam: Camera, pw: wp.vec3):
    """(u, y, depth) of world point ``pw`` in view ``cam``; depth -1 when it is behind the camera
    or outside the image."""
    x = project(cam, pw)
    if x[2] <= 0.0:
        return wp.vec3(0.0, 0.0, -1.0)
    u = x[0] / x[2]
    y = x[1] / x[2]
    if u < 0.0 or y < 0.0 or u >= float(cam.width) or y >= float(cam.height):
        return wp.vec3(0.0, 0.0, -1.0)
    return wp.vec3(u, y, x[2])


@wp.func
def footprint(u: float, y: float, radius: float, width: int, height: int):
    """Pixel range (x0, x1, y0, y1), inclusive: the pixels whose centres lie within ``radius``
    of (u, y) along each axis, and always the pixel under (u, y). Centres, not edges: symmetric
    scenes put voxel edges exactly on pixel edges, and an edge test would then hang on rounding."""
    return wp.vec4i(wp.clamp(wp.min(int(wp.ceil(u - radius - 0.5)), int(u)), 0, width - 1),
                    wp.clamp(wp.max(int(wp.floor(u + radius - 0.5)), int(u)), 0, width - 1),
                    wp.clamp(wp.min(int(wp.ceil(y - radius - 0.5)), int(y)), 0, height - 1),
                    wp.clamp(wp.max(int(wp.floor(y + radius - 0.5)), int(y)), 0, height - 1))


@wp.func
def footprint_step(fp: wp.vec4i):
    """Pixels between the samples a footprint is read at: at most FOOTPRINT_SAMPLES per axis."""
    return (wp.max(fp[1] - fp[0] + 1, fp[3] - fp[2] + 1) + FOOTPRINT_SAMPLES - 1) / FOOTPRINT_SAMPLES


@wp.func
def footprint_colour(images: wp.array(dtype=wp.vec3), masks: wp.array(dtype=wp.uint8), use_masks: int,
                     marks: wp.array(dtype=wp.uint8), base: wp.int64, width: int, fp: wp.vec4i, centre: wp.int64):
    """(r, g, b, texture): the mean colour of the footprint's unmarked object pixels (a kept voxel
    of an earlier plane that hides part of the footprint must not tint it; without such pixels,
    the unmarked ones; without those, the (unmarked) pixel under the centre), and the variance of
    those pixels about it (largest channel): how much the colour may move with a slightly
    different footprint."""
    step = footprint_step(fp)
    open_sum = wp.vec3(0.0)
    obj_sum = wp.vec3(0.0)
    open_sq = wp.vec3(0.0)
    obj_sq = wp.vec3(0.0)
    n_open = int(0)
    n_obj = int(0)
    py = fp[2]
    while py <= fp[3]:
        px = fp[0]
        while px <= fp[1]:
            at = base + wp.int64(py * width + px)
            if marks[at] == wp.uint8(0):
                c = images[at]
                open_sum += c
                open_sq += wp.cw_mul(c, c)
                n_open += 1
                if use_masks == 0 or masks[at] != wp.uint8(0):
                    obj_sum += c
                    obj_sq += wp.cw_mul(c, c)
                    n_obj += 1
            px += step
        py += step
    if n_obj > 0:
        return mean_and_spread(obj_sum, obj_sq, n_obj)
    if n_open > 0:
        return mean_and_spread(open_sum, open_sq, n_open)
    c = images[centre]
    return wp.vec4(c[0], c[1], c[2], 0.0)


@wp.func
def mean_and_spread(s: wp.vec3, q: wp.vec3, n: int):
    """(mean r, g, b, largest channel's variance) of n colours from their sum and sum of squares."""
    k = float(n)
    m = s / k
    var = float(0.0)
    for c in range(3):
        var = wp.max(var, q[c] / k - m[c] * m[c])
    return wp.vec4(m[0], m[1], m[2], wp.max(var, 0.0))


@wp.func
def is_consistent(s: wp.vec3, q: wp.vec3, texture: float, count: int, mode: int, threshold: float,
                  texture_factor: float, min_cameras: int, chi2_limit: wp.array(dtype=wp.float32)):
    """Section 5.4: the colours' standard deviation per channel against ``threshold`` (std), or
    lambda = (K - 1) sigma^2 / sigma_0^2 summed over channels against the chi-square quantile of
    3 (K - 1) degrees of freedom (chi2; ``threshold`` is sigma_0), or (adaptive) against
    ``threshold`` + ``texture_factor`` * the footprints' own standard deviation (``texture``: the
    sum of their variances). Fewer than ``min_cameras`` colours are always consistent."""
    if count < min_cameras or count < 2:
        return True
    k = float(count)
    var = wp.vec3(0.0)
    for c in range(3):
        var[c] = wp.max(q[c] - s[c] * s[c] / k, 0.0) / (k - 1.0)
    if mode == CONSISTENCY_STD:
        return wp.max(var[0], wp.max(var[1], var[2])) <= threshold * threshold
    if mode == CONSISTENCY_ADAPTIVE:
        limit = threshold + texture_factor * wp.sqrt(texture / k)
        return wp.max(var[0], wp.max(var[1], var[2])) <= limit * limit
    lam = (k - 1.0) * (var[0] + var[1] + var[2]) / wp.max(threshold * threshold, 1.0e-30)
    return lam <= chi2_limit[count]


# ---------------------------------------------------------------- sweep


@wp.kernel
def test_plane(
    t0: int,
    plane: SweepPlane,
    cams: SweepCameras,
    occupancy: wp.array3d(dtype=wp.uint8),
    masks: wp.array(dtype=wp.uint8),
    use_masks: int,
    images: wp.array(dtype=wp.vec3),
    marks: wp.array(dtype=wp.uint8),
    mode: int,
    threshold: float,
    texture_factor: float,
    min_cos: float,
    min_cameras: int,
    chi2_limit: wp.array(dtype=wp.float32),
    colour_sum: wp.array3d(dtype=wp.vec3),
    colour_sq: wp.array3d(dtype=wp.vec3),
    colour_texture: wp.array3d(dtype=wp.float32),
    colour_n: wp.array3d(dtype=wp.int32),
    seen_through: wp.array3d(dtype=wp.uint8),
    seen_factor: float,
    cells: wp.array(dtype=wp.uint8),
    cell_list: wp.array(dtype=wp.int32),
    list_first: int,
):
    t = listed_cell(t0 + wp.tid(), cell_list, list_first)
    v = plane_voxel(plane.axis, plane.index, t, plane.nb)
    if occupancy[v[0], v[1], v[2]] == wp.uint8(0):
        cells[t] = wp.uint8(CELL_EMPTY)
        return
    if not is_surface(occupancy, v):
        cells[t] = wp.uint8(CELL_KEEP)  # seen by no camera: occluded on every side
        return
    pg = wp.vec3(float(v[0]) + 0.5, float(v[1]) + 0.5, float(v[2]) + 0.5)
    pw = wp.transform_point(cams.g2w, pg)
    s = colour_sum[v[0], v[1], v[2]]
    q = colour_sq[v[0], v[1], v[2]]
    tex = colour_texture[v[0], v[1], v[2]]
    n = colour_n[v[0], v[1], v[2]]
    normal = wp.vec3(0.0)
    if min_cos > -1.0:
        normal = occupancy_normal(occupancy, v)
    for i in range(cams.num_views):
        d = cams.cam_grid[i] - pg
        if beam_axis(d) != plane.axis or d[plane.axis] * float(plane.sign) >= 0.0:
            continue
        if min_cos > -1.0 and wp.length(normal) > 0.0 and wp.dot(normal, wp.normalize(d)) < min_cos:
            continue  # a grazing view sees the voxel's staircase, not the surface through it
        cam = cams.cameras[i]
        x = pixel_in_view(cam, pw)
        if x[2] <= 0.0:
            continue
        w = cam.width
        base = cam.pixel_offset
        centre = base + wp.int64(int(x[1]) * w + int(x[0]))
        if marks[centre] != wp.uint8(0):
            continue  # a kept voxel of an earlier plane hides this one
        fp = footprint(x[0], x[1], 0.5 * cam.focal * cams.voxel_size / x[2], w, cam.height)
        fc = footprint_colour(images, masks, use_masks, marks, base, w, fp, centre)
        c = wp.vec3(fc[0], fc[1], fc[2])
        s += c
        q += wp.cw_mul(c, c)
        tex += fc[3]
        n += 1
    colour_sum[v[0], v[1], v[2]] = s
    colour_sq[v[0], v[1], v[2]] = q
    colour_texture[v[0], v[1], v[2]] = tex
    colour_n[v[0], v[1], v[2]] = n
    # Voxels the stereo rays saw through (SEEN_DEEP: beyond the hull's skin) show the views
    # something behind them: carved, or in the skin judged against a tighter threshold.
    seen = int(seen_through[v[0], v[1], v[2]])
    scale = threshold
    if seen == SEEN_SKIN:
        scale = threshold * seen_factor
    if seen != SEEN_DEEP and is_consistent(s, q, tex, n, mode, scale, texture_factor, min_cameras, chi2_limit):
        cells[t] = wp.uint8(CELL_KEEP)
    else:
        cells[t] = wp.uint8(CELL_CARVE)


@wp.func
def voxel_stays(occupancy: wp.array3d(dtype=wp.uint8), cells: wp.array(dtype=wp.uint8), plane: SweepPlane,
                w: wp.vec3i):
    return is_occupied(occupancy, w[0], w[1], w[2]) and kept_after_plane(occupancy, cells, plane, w)


@wp.func
def footprint_corner_point(cams: SweepCameras, cam: Camera, fp: wp.vec4i, corner: int, depth: float):
    """Grid coordinates of the point at ``depth`` on the ray of corner pixel ``corner`` (bit 0:
    right, bit 1: bottom) of footprint ``fp``, as :func:`pixel_left_bare` places its points."""
    px = fp[0]
    if (corner & 1) != 0:
        px = fp[1]
    py = fp[2]
    if (corner & 2) != 0:
        py = fp[3]
    ray = cam.rays * wp.vec3(float(px) + 0.5, float(py) + 0.5, 1.0)
    return wp.transform_point(cams.w2g, cam.centre + ray * depth)


@wp.func
def layer_rectangle_stays(occupancy: wp.array3d(dtype=wp.uint8), cells: wp.array(dtype=wp.uint8),
                          plane: SweepPlane, cams: SweepCameras, p0: wp.vec3, p1: wp.vec3, p2: wp.vec3, p3: wp.vec3,
                          cam_grid: wp.vec3, axis: int, layer: int):
    """Whether every voxel of layer ``layer`` across ``axis`` that the lines from ``cam_grid``
    through the corner points p0..p3 cross its middle plane in stays: 1 yes, 0 no, -1 when that
    rectangle spans more than 16 voxels or lies off the start's occupied box (no later layer
    on that side is worth trying)."""
    b = (axis + 1) % 3
    c = (axis + 2) % 3
    mid = float(layer) + 0.5
    q_lo = wp.vec2(1.0e30)
    q_hi = wp.vec2(-1.0e30)
    for corner in range(4):
        p = p0
        if corner == 1:
            p = p1
        elif corner == 2:
            p = p2
        elif corner == 3:
            p = p3
        d = p - cam_grid
        q = p + d * ((mid - p[axis]) / d[axis])
        q_lo = wp.min(q_lo, wp.vec2(q[b], q[c]))
        q_hi = wp.max(q_hi, wp.vec2(q[b], q[c]))
    margin = 0.01
    b0 = int(wp.floor(q_lo[0] - margin))
    b1 = int(wp.floor(q_hi[0] + margin))
    c0 = int(wp.floor(q_lo[1] - margin))
    c1 = int(wp.floor(q_hi[1] + margin))
    if (b1 - b0 + 1) * (c1 - c0 + 1) > 16:
        return -1
    if b1 < cams.occupied_lo[b] or b0 >= cams.occupied_hi[b] or c1 < cams.occupied_lo[c] or c0 >= cams.occupied_hi[c]:
        return -1
    for wb in range(b0, b1 + 1):
        for wc in range(c0, c1 + 1):
            w = wp.vec3i(0, 0, 0)
            w[axis] = layer
            w[b] = wb
            w[c] = wc
            if not voxel_stays(occupancy, cells, plane, w):
                return 0
    return 1


@wp.func
def footprint_rays_meet_staying_voxels(occupancy: wp.array3d(dtype=wp.uint8), cells: wp.array(dtype=wp.uint8),
                                       plane: SweepPlane, cams: SweepCameras, cam: Camera, cam_grid: wp.vec3,
                                       v: wp.vec3i, fp: wp.vec4i, depth: float):
    """Whether the lines of all the footprint's pixels are sure to meet a voxel other than ``v``
    that stays, so that none is left bare and none needs its walk. Each line is the pixel's
    viewing ray; it crosses the middle plane of each voxel layer across the axis the view looks
    down most inside the rectangle spanned by the footprint's corner pixels (a ray's meeting
    with a plane is a projective function of the pixel: its extremes lie at corners). When every
    voxel of that rectangle stays in some layer, the walk of :func:`line_meets_kept_voxel` meets
    one: it starts in the grid (the points at ``depth`` lie within the corners' box), crosses
    every voxel on the way to it, and wherever it is past the occupied box it heads into it.
    The layers are tried outwards from ``v`` on both sides in turn: the one beside it mostly
    answers, and where the voxels around ``v`` are carved with it (a cavity's air, a plane at a
    time), a wall further along the lines does."""
    axis = beam_axis(wp.vec3(float(v[0]) + 0.5, float(v[1]) + 0.5, float(v[2]) + 0.5) - cam_grid)
    p0 = footprint_corner_point(cams, cam, fp, 0, depth)
    p1 = footprint_corner_point(cams, cam, fp, 1, depth)
    p2 = footprint_corner_point(cams, cam, fp, 2, depth)
    p3 = footprint_corner_point(cams, cam, fp, 3, depth)
    p_lo = wp.min(wp.min(p0, p1), wp.min(p2, p3))
    p_hi = wp.max(wp.max(p0, p1), wp.max(p2, p3))
    s0 = (p0 - cam_grid)[axis]
    s1 = (p1 - cam_grid)[axis]
    s2 = (p2 - cam_grid)[axis]
    s3 = (p3 - cam_grid)[axis]
    if wp.abs(s0) < 1.0e-6 or wp.abs(s1) < 1.0e-6 or wp.abs(s2) < 1.0e-6 or wp.abs(s3) < 1.0e-6:
        return False
    if wp.sign(s1) != wp.sign(s0) or wp.sign(s2) != wp.sign(s0) or wp.sign(s3) != wp.sign(s0):
        return False
    margin = 0.01
    for a in range(3):
        if int(wp.floor(p_lo[a] - margin)) < 0 or int(wp.floor(p_hi[a] + margin)) >= occupancy.shape[a]:
            return False
    lo = cams.occupied_lo[axis]
    hi = cams.occupied_hi[axis]
    below = v[axis] - 1
    above = v[axis] + 1
    while below >= lo or above < hi:
        if below >= lo:
            r = layer_rectangle_stays(occupancy, cells, plane, cams, p0, p1, p2, p3, cam_grid, axis, below)
            if r == 1:
                return True
            below = wp.where(r < 0, lo - 1, below - 1)
        if above < hi:
            r = layer_rectangle_stays(occupancy, cells, plane, cams, p0, p1, p2, p3, cam_grid, axis, above)
            if r == 1:
                return True
            above = wp.where(r < 0, hi, above + 1)
    return False


@wp.func
def leaves_pixel_bare(plane: SweepPlane, cams: SweepCameras, occupancy: wp.array3d(dtype=wp.uint8),
                      masks: wp.array(dtype=wp.uint8), cells: wp.array(dtype=wp.uint8), t: int, i: int,
                      shortcut: int):
    """Whether carving the voxel of plane cell ``t`` would leave an object pixel of its footprint
    in view ``i`` bare: the pixel under its centre, and the footprint's pixels as its colour
    samples them. ``shortcut``: 1 to skip the walks when the voxels beside it settle the answer
    (:func:`footprint_rays_meet_staying_voxels`)."""
    v = plane_voxel(plane.axis, plane.index, t, plane.nb)
    pw = wp.transform_point(cams.g2w, wp.vec3(float(v[0]) + 0.5, float(v[1]) + 0.5, float(v[2]) + 0.5))
    cam = cams.cameras[i]
    x = pixel_in_view(cam, pw)
    if x[2] <= 0.0:
        return False
    fp = footprint(x[0], x[1], 0.5 * cam.focal * cams.voxel_size / x[2], cam.width, cam.height)
    if shortcut != 0 and footprint_rays_meet_staying_voxels(occupancy, cells, plane, cams, cam, cams.cam_grid[i], v,
                                                             fp, x[2]):
        return False
    bare = pixel_left_bare(occupancy, cells, plane, cams, cam, cams.cam_grid[i], masks, v, int(x[0]), int(x[1]), x[2])
    step = footprint_step(fp)
    py = fp[2]
    while py <= fp[3] and not bare:
        px = fp[0]
        while px <= fp[1] and not bare:
            bare = pixel_left_bare(occupancy, cells, plane, cams, cam, cams.cam_grid[i], masks, v, px, py, x[2])
            px += step
        py += step
    return bare


@wp.kernel
def cover_object_pixels(
    t0: int,
    plane: SweepPlane,
    cams: SweepCameras,
    occupancy: wp.array3d(dtype=wp.uint8),
    masks: wp.array(dtype=wp.uint8),
    cells: wp.array(dtype=wp.uint8),
    shortcut: int,
    cell_list: wp.array(dtype=wp.int32),
    list_first: int,
):
    """An inconsistent voxel is kept (CELL_LONE) when, in some view, it would leave an object
    pixel of its footprint bare: a thread per cell, its views in turn until one is (the CPU's).
    ``shortcut`` as :func:`leaves_pixel_bare` takes it."""
    t = listed_cell(t0 + wp.tid(), cell_list, list_first)
    if int(cells[t]) != CELL_CARVE:
        return
    for i in range(cams.num_views):
        if leaves_pixel_bare(plane, cams, occupancy, masks, cells, t, i, shortcut):
            cells[t] = wp.uint8(CELL_LONE)
            return


@wp.kernel
def cover_object_pixels_by_view(
    t0: int,
    plane: SweepPlane,
    cams: SweepCameras,
    occupancy: wp.array3d(dtype=wp.uint8),
    masks: wp.array(dtype=wp.uint8),
    cells: wp.array(dtype=wp.uint8),
):
    """:func:`cover_object_pixels` with a thread per (cell, view), a GPU's: a plane holds few
    inconsistent voxels, each walking many lines, and a thread for all the views of one left the
    card waiting on the longest (on the CPU the views in turn stop at the first bare one, and
    measure faster). The walks read the plane's cells only as kept or not, so a view's thread
    marking its voxel CELL_LONE changes no other thread's answer."""
    t, i = wp.tid()
    t += t0
    if int(cells[t]) != CELL_CARVE:
        return
    if leaves_pixel_bare(plane, cams, occupancy, masks, cells, t, i, 0):
        cells[t] = wp.uint8(CELL_LONE)


@wp.func
def hidden_behind_kept_voxels(occupancy: wp.array3d(dtype=wp.uint8), cells: wp.array(dtype=wp.uint8),
                              plane: SweepPlane, v: wp.vec3i):
    """Whether every voxel within HIDDEN_REACH of kept voxel ``v`` on its plane and on the
    HIDDEN_REACH planes before it stays (on its plane: judged consistent), the whole block inside
    the grid. Its lines to the cameras on the swept side cross those voxels first, and they have
    marked (or, on its plane, mark now) the pixels its footprint would."""
    r = HIDDEN_REACH
    for a in range(3):
        if v[a] - r < 0 or v[a] + r >= occupancy.shape[a]:
            return False
    ax = plane.axis
    back = wp.vec3i(0, 0, 0)
    along_b = wp.vec3i(0, 0, 0)
    along_c = wp.vec3i(0, 0, 0)
    back[ax] = -plane.sign
    along_b[(ax + 1) % 3] = 1
    along_c[(ax + 2) % 3] = 1
    t = plane_cell(ax, v, plane.nb)
    for c in range(-r, r + 1):
        for b in range(-r, r + 1):
            if cells[t + c * plane.nb + b] != wp.uint8(CELL_KEEP):
                return False
    for a in range(1, r + 1):
        for c in range(-r, r + 1):
            for b in range(-r, r + 1):
                w = v + back * a + along_b * b + along_c * c
                if occupancy[w[0], w[1], w[2]] == wp.uint8(0):
                    return False
    return True


@wp.func
def read_in_beam(d: wp.vec3, axis: int, radius: float):
    """Whether a voxel of a later plane may read the marks a kept voxel puts in a view, ``d`` its
    direction to the camera (grid units) and ``radius`` its footprint's (pixels): the reader's
    footprint meets this one, so its line to the camera passes within L voxels of this voxel,
    L = sqrt(2) (max(r, 1/2) + max(r_w, 1/2)) / (2 r) with the reader's r_w at most 1.1 r (it
    lies further along the line); and the view is in its beam (its direction's largest part
    along the sweep's axis), which moves each part by at most L. Hence the marks can be read
    only where |d_axis| - |d_other| >= -sqrt(2) L, -2.1 - 1 / r at the least; 2.5 + 1 / r is
    kept. On the CPU the marks were most of a sweep's time."""
    along = wp.abs(d[axis])
    across = wp.max(wp.abs(d[(axis + 1) % 3]), wp.abs(d[(axis + 2) % 3]))
    return along - across >= -(2.5 + 1.0 / wp.max(radius, 1.0e-6))


@wp.kernel
def apply_plane(
    t0: int,
    plane: SweepPlane,
    cams: SweepCameras,
    marking: wp.array(dtype=wp.uint8),
    cells: wp.array(dtype=wp.uint8),
    occupancy: wp.array3d(dtype=wp.uint8),
    marks: wp.array(dtype=wp.uint8),
    carved: wp.array(dtype=wp.int32),
    kept_lone: wp.array(dtype=wp.int32),
    skip_hidden: int,
    cell_list: wp.array(dtype=wp.int32),
    list_first: int,
):
    """Carves the plane's inconsistent voxels; the kept ones mark their footprints in the views
    on the swept side, those :func:`hidden_behind_kept_voxels` finds hidden excepted when
    ``skip_hidden`` is 1."""
    t = listed_cell(t0 + wp.tid(), cell_list, list_first)
    cell = int(cells[t])
    if cell == CELL_EMPTY:
        return
    if cell == CELL_LONE:
        wp.atomic_add(kept_lone, 0, 1)
    v = plane_voxel(plane.axis, plane.index, t, plane.nb)
    if cell == CELL_CARVE:  # a CELL_LONE voxel is kept, and marks like any kept one
        occupancy[v[0], v[1], v[2]] = wp.uint8(0)
        wp.atomic_add(carved, 0, 1)
        return
    if skip_hidden != 0 and hidden_behind_kept_voxels(occupancy, cells, plane, v):
        return
    pg = wp.vec3(float(v[0]) + 0.5, float(v[1]) + 0.5, float(v[2]) + 0.5)
    pw = wp.transform_point(cams.g2w, pg)
    for i in range(cams.num_views):
        if marking[i] == wp.uint8(0):
            continue  # never in this sweep's beam: nothing reads its marks
        d = cams.cam_grid[i] - pg
        if d[plane.axis] * float(plane.sign) >= 0.0:
            continue  # the plane has not passed this camera's side yet
        cam = cams.cameras[i]
        x = pixel_in_view(cam, pw)
        if x[2] <= 0.0:
            continue
        radius = 0.5 * cam.focal * cams.voxel_size / x[2]
        if not read_in_beam(d, plane.axis, radius):
            continue
        w = cam.width
        fp = footprint(x[0], x[1], radius, w, cam.height)
        base = cam.pixel_offset
        for py in range(fp[2], fp[3] + 1):
            for px in range(fp[0], fp[1] + 1):
                marks[base + wp.int64(py * w + px)] = wp.uint8(1)


# ---------------------------------------------------------------- colour


@wp.func
def voxel_mean(colour_n: wp.array3d(dtype=wp.int32), colour_sum: wp.array3d(dtype=wp.vec3), i: int, j: int, k: int,
               unseen: wp.vec3):
    """Voxel (i, j, k)'s mean colour over the cameras that saw it, ``unseen`` where none did."""
    count = colour_n[i, j, k]
    if count > 0:
        return colour_sum[i, j, k] / float(count)
    return unseen


@wp.kernel
def trilinear_seen_colours(
    p_begin: int,
    points: wp.array(dtype=wp.vec3),
    w2g: wp.mat44,
    occupancy: wp.array3d(dtype=wp.uint8),
    colour_n: wp.array3d(dtype=wp.int32),
    colour_sum: wp.array3d(dtype=wp.vec3),
    min_cameras: int,
    unseen: wp.vec3,
    colours: wp.array(dtype=wp.vec3),
):
    """As carving._trilinear_seen: the kept voxels seen by ``min_cameras`` cameras, each its mean
    colour; a seen voxel counts even at zero trilinear weight (1e-6 more)."""
    t = wp.tid() + p_begin
    g = wp.transform_point(w2g, points[t]) - wp.vec3(0.5, 0.5, 0.5)
    fx = wp.floor(g[0])
    fy = wp.floor(g[1])
    fz = wp.floor(g[2])
    frac = g - wp.vec3(fx, fy, fz)
    total = wp.vec3(0.0, 0.0, 0.0)
    weight = float(0.0)
    for corner in range(8):
        ox = corner & 1
        oy = (corner >> 1) & 1
        oz = (corner >> 2) & 1
        i = int(fx) + ox
        j = int(fy) + oy
        k = int(fz) + oz
        inside = i >= 0 and j >= 0 and k >= 0
        if inside and i < occupancy.shape[0] and j < occupancy.shape[1] and k < occupancy.shape[2]:
            count = colour_n[i, j, k]
            if occupancy[i, j, k] != wp.uint8(0) and count >= min_cameras:
                mean = voxel_mean(colour_n, colour_sum, i, j, k, unseen)
                w = (wp.where(ox == 1, frac[0], 1.0 - frac[0]) * wp.where(oy == 1, frac[1], 1.0 - frac[1])
                     * wp.where(oz == 1, frac[2], 1.0 - frac[2])) + 1.0e-6
                total = total + mean * w
                weight = weight + w
    out = unseen
    if weight > 0.0:
        out = total / wp.max(weight, 1.0e-12)
    colours[t] = wp.vec3(wp.clamp(out[0], 0.0, 1.0), wp.clamp(out[1], 0.0, 1.0), wp.clamp(out[2], 0.0, 1.0))


@wp.kernel
def voxel_mean_colours(
    i_begin: int,
    indices: wp.array(dtype=wp.vec3i),
    colour_n: wp.array3d(dtype=wp.int32),
    colour_sum: wp.array3d(dtype=wp.vec3),
    unseen: wp.vec3,
    means: wp.array(dtype=wp.vec3),
):
    """As carving.CarvedVoxels.mean_colours: each voxel's mean colour, ``unseen`` where no camera saw it."""
    t = wp.tid() + i_begin
    v = indices[t]
    means[t] = voxel_mean(colour_n, colour_sum, v[0], v[1], v[2], unseen)


@wp.kernel
def count_seen_voxels(occupancy: wp.array3d(dtype=wp.uint8), colour_n: wp.array3d(dtype=wp.int32), min_cameras: int,
                      total: wp.array(dtype=wp.int32)):
    """The kept voxels seen by at least ``min_cameras`` cameras, added into ``total`` (atomics: a GPU's)."""
    i, j, k = wp.tid()
    if occupancy[i, j, k] != wp.uint8(0) and colour_n[i, j, k] >= min_cameras:
        wp.atomic_add(total, 0, 1)
