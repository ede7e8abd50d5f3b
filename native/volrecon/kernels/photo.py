"""Warp kernels of the photo-consistency map, grouped by stage.

segments: per view, along the ray of each (strided) pixel, the depths where it first enters and
          first leaves the visual hull. The object lies inside the hull, so the first surface a
          ray meets lies in that first segment; a point deeper along a neighbour's ray than the
          neighbour's first exit sits behind some other part of the hull and counts as hidden.
votes:    per reference ray, depths sampled depth_step_voxels apart through its first hull
          segment; at each depth the fronto-parallel patch around the pixel is warped into each
          neighbour view and scored by normalised cross-correlation. Each neighbour's local NCC maxima
          (above a threshold) are summed with a Parzen window of one sample; the ray votes for
          the depth of the global maximum, with that score. The depth is refined within the
          sample: each maximum sits where the parabola through its three scores peaks, and the
          vote at the mean of those positions, weighted as the Parzen sum at the winning sample.
sweep:    the same votes on the CPU with the patch samples shared: rays sit on the patch's own
          sample lattice, and the rays of a tile (and of one patch plane: fronto-parallel, or
          one bin of the hull's normals) sample each neighbour once per lattice node and depth
          plane; every patch of the tile reads its 49 samples from there instead of warping its
          own.
scatter:  votes land in the voxel at the winning depth.
free:     each voting ray saw through the voxels in front of its depth: it adds its weight
          (a view's worth) to the hull voxels it crosses up to a margin before that depth.
slants:   the hull's normal where each voting ray enters it, as the patch plane's depth slope:
          the occupancy smoothed by a Gaussian (three separable passes), its central-difference
          gradient read trilinearly at the entry point.
pool:     the votes and free space read on a coarser grid of the same box: per coarse voxel
          the sum (votes, times the area ratio) and the mean (free space) of the fine voxels
          whose centres it holds, a run along each axis.
skin:     the squared distance from each voxel to the nearest voxel off the hull, up to a reach
          (three separable passes of a lower envelope over 2 reach + 1 voxels): what tells the
          free space in the hull's skin from the deeper one.
"""

from typing import Any

import warp as wp
from .common import Camera, sample_bilinear, to_fixed

wp.set_module_options({"enable_backward": False})

MAX_NEIGHBOURS = 6
vec_neighbours = wp.types.vector(length=MAX_NEIGHBOURS, dtype=wp.float32)
# Parzen sums at three samples and their sums of maxima positions (weighted alike).
vec6 = wp.types.vector(length=6, dtype=wp.float32)
vec_neighbours_int = wp.types.vector(length=MAX_NEIGHBOURS, dtype=wp.int32)
NO_SCORE = wp.constant(-1.0)
# Parzen window of one depth sample: weight of the samples either side of a local maximum.
PARZEN_SIDE = wp.constant(0.60653066)  # exp(-1/2)


@wp.struct
class RayView:
    """A view's rays as the photo kernels cast them (its pinhole is its Camera: depth z along
    ``rays * (u, y, 1)`` from the centre)."""

    stride: int  # rays every stride pixels, at the stride block's centre pixel
    rays_w: int
    rays_h: int
    segment_offset: int
    patch_step: int  # pixels between patch samples, so a patch spans a few voxel footprints


# ---------------------------------------------------------------- helpers


@wp.func
def grey_at(grey: wp.array(dtype=wp.float32), cam: Camera, px: int, py: int):
    x = wp.clamp(px, 0, cam.width - 1)
    y = wp.clamp(py, 0, cam.height - 1)
    return grey[cam.pixel_offset + wp.int64(y * cam.width + x)]


@wp.func
def box_entry_exit(origin: wp.vec3, direction: wp.vec3, dims: wp.vec3i, z_min: float):
    """Depth range (z0, z1) of a grid-coordinate ray inside the grid box [0, dims]; z0 >= z1 if none."""
    z0 = z_min
    z1 = float(1.0e30)
    for a in range(3):
        o = origin[a]
        d = direction[a]
        hi = float(dims[a])
        if wp.abs(d) < 1.0e-12:
            if o < 0.0 or o > hi:
                z1 = -1.0
        else:
            ta = (0.0 - o) / d
            tb = (hi - o) / d
            z0 = wp.max(z0, wp.min(ta, tb))
            z1 = wp.min(z1, wp.max(ta, tb))
    return wp.vec2(z0, z1)


@wp.func
def occupied_at(occupancy: wp.array3d(dtype=wp.uint8), g: wp.vec3, dims: wp.vec3i):
    i = int(wp.floor(g[0]))
    j = int(wp.floor(g[1]))
    k = int(wp.floor(g[2]))
    if i < 0 or j < 0 or k < 0 or i >= dims[0] or j >= dims[1] or k >= dims[2]:
        return False
    return occupancy[i, j, k] != wp.uint8(0)


@wp.func
def first_segment(occupancy: wp.array3d(dtype=wp.uint8), w2g: wp.mat44, dims: wp.vec3i, cam: Camera,
                  u: float, y: float, step_z: float):
    """(z_in, z_out) of the first run of hull voxels along the ray of pixel (u, y), sampled
    every ``step_z`` of depth at the centres of the steps; z_in >= z_out when the ray misses."""
    d_world = cam.rays * wp.vec3(u, y, 1.0)
    origin = wp.transform_point(w2g, cam.centre)
    direction = wp.transform_vector(w2g, d_world)
    span = box_entry_exit(origin, direction, dims, 1.0e-6)
    z_in = float(0.0)
    z_out = float(0.0)
    if span[0] >= span[1]:
        return wp.vec2(z_in, z_out)
    steps = int(wp.ceil((span[1] - span[0]) / step_z))
    inside = int(0)
    for s in range(steps):
        z = span[0] + (float(s) + 0.5) * step_z
        occ = occupied_at(occupancy, origin + direction * z, dims)
        if inside == 0 and occ:
            inside = 1
            z_in = z - 0.5 * step_z
        elif inside == 1 and not occ:
            z_out = z - 0.5 * step_z
            return wp.vec2(z_in, z_out)
    if inside == 1:
        z_out = span[1]
    return wp.vec2(z_in, z_out)


@wp.func
def neighbour_sees(nb: Camera, nb_ray: RayView, segments: wp.array(dtype=wp.vec2), centre: wp.vec3,
                   visibility_slack: float):
    """Whether a neighbour sees the point it projects to (homogeneous ``centre``): inside its
    image, and no deeper than its own ray's first hull exit (plus the slack)."""
    return sees_in_blocks(float(nb.width), float(nb.height), float(nb_ray.stride), nb_ray.rays_w, nb_ray.rays_h,
                          nb_ray.segment_offset, segments, centre, visibility_slack)


@wp.func
def sees_in_blocks(width: float, height: float, stride: float, rays_w: int, rays_h: int, segment_offset: int,
                   segments: wp.array(dtype=wp.vec2), centre: wp.vec3, visibility_slack: float):
    """``neighbour_sees`` from the neighbour's image size and ray blocks: a kernel that asks
    for every ray and plane keeps these beside it rather than copy the Camera each time."""
    if centre[2] <= 1.0e-9:
        return False
    cu = centre[0] / centre[2]
    cv = centre[1] / centre[2]
    if cu < 0.0 or cv < 0.0 or cu >= width or cv >= height:
        return False
    # The pixel's block, int(cu) / stride as a float division: exact below 2^24 (the quotient's
    # rounding error stays under the 1 / stride to the next integer), and far faster on a CPU.
    bx = wp.min(int(float(int(cu)) / stride), rays_w - 1)
    by = wp.min(int(float(int(cv)) / stride), rays_h - 1)
    return centre[2] <= segments[segment_offset + by * rays_w + bx][1] + visibility_slack


@wp.func
def rays_per_voxel(cam: Camera, voxel_size: float, z: float, stride: int):
    """About (focal * voxel / z / stride)^2 rays of a view cross a voxel at depth z (at least 1):
    a ray's vote weighs one over that, so each view gives a voxel one vote's worth."""
    per_voxel = cam.focal * voxel_size / (z * float(stride))
    return wp.max(per_voxel * per_voxel, 1.0)


@wp.func
def ray_pixel(cam: Camera, ray: RayView, r: int):
    """Pixel coordinates of the centre pixel of ray ``r``'s stride block."""
    bx = r % ray.rays_w
    by = r / ray.rays_w
    px = wp.min(bx * ray.stride + ray.stride / 2, cam.width - 1)
    py = wp.min(by * ray.stride + ray.stride / 2, cam.height - 1)
    return wp.vec2i(px, py)


# ---------------------------------------------------------------- segments


@wp.kernel
def first_segments(
    cams: wp.array(dtype=Camera),
    ray_views: wp.array(dtype=RayView),
    ray_view: wp.array(dtype=wp.int32),
    ray_index: wp.array(dtype=wp.int32),
    r_begin: int,
    occupancy: wp.array3d(dtype=wp.uint8),
    w2g: wp.mat44,
    dims: wp.vec3i,
    voxel_size: float,
    segments: wp.array(dtype=wp.vec2),
):
    t = wp.tid() + r_begin
    cam = cams[ray_view[t]]
    ray = ray_views[ray_view[t]]
    pix = ray_pixel(cam, ray, ray_index[t])
    u = float(pix[0]) + 0.5
    y = float(pix[1]) + 0.5
    step_z = voxel_size / wp.length(cam.rays * wp.vec3(u, y, 1.0))
    segments[ray.segment_offset + ray_index[t]] = first_segment(occupancy, w2g, dims, cam, u, y, step_z)


# ---------------------------------------------------------------- votes


@wp.func
def ncc_from_sums(n: float, s1: float, s2: float, rs: float, ref_mean: float, ref_var: float):
    """NCC of n neighbour samples (their sum, sum of squares, and sum of products with the
    reference) with a reference patch of the given mean and variance; NO_SCORE when flat."""
    mean = s1 / n
    var = s2 / n - mean * mean
    if var < 1.0e-8:
        return NO_SCORE
    return (rs / n - ref_mean * mean) / wp.sqrt(ref_var * var)


@wp.func
def peak_offset(before: float, peak: float, after: float):
    """Where the parabola through a local maximum's scores (the samples before, at and after
    it) peaks, in samples from it (within half a sample); 0 where a side has no score."""
    if before == NO_SCORE or after == NO_SCORE:
        return 0.0
    curve = before - 2.0 * peak + after
    if curve >= 0.0:
        return 0.0
    return wp.clamp(0.5 * (before - after) / curve, -0.5, 0.5)


@wp.func
def patch_ncc(grey: wp.array(dtype=wp.float32), ref: Camera, patch_step: int, nb: Camera, px: int, py: int, radius: int,
              ref_mean: float, ref_var: float, b: wp.vec3, q0: wp.vec3, qx: wp.vec3, qy: wp.vec3, z: float,
              slant: wp.vec2):
    """NCC of the reference patch around (px, py) with its warp into the neighbour by the plane
    through depth z whose depth at pixel offset (dx, dy) is z / (1 + dx slant_x + dy slant_y)
    (slant 0: fronto-parallel); that pixel lands at the projection b + z_k (q0 + dx qx + dy qy)."""
    n = float(0.0)
    s1 = float(0.0)
    s2 = float(0.0)
    rs = float(0.0)
    for dy in range(-radius, radius + 1):
        for dx in range(-radius, radius + 1):
            ox = dx * patch_step
            oy = dy * patch_step
            z_k = z / (1.0 + float(ox) * slant[0] + float(oy) * slant[1])
            q = b + (q0 + qx * float(ox) + qy * float(oy)) * z_k
            if q[2] <= 1.0e-9:
                return NO_SCORE
            s = sample_bilinear(grey, nb.pixel_offset, nb.width, nb.height, q[0] / q[2], q[1] / q[2])
            r = grey_at(grey, ref, px + ox, py + oy)
            n += 1.0
            s1 += s
            s2 += s * s
            rs += r * s
    return ncc_from_sums(n, s1, s2, rs, ref_mean, ref_var)


@wp.kernel
def vote_rays(
    cams: wp.array(dtype=Camera),
    ray_views: wp.array(dtype=RayView),
    ray_view: wp.array(dtype=wp.int32),
    ray_index: wp.array(dtype=wp.int32),
    r_begin: int,
    neighbours: wp.array2d(dtype=wp.int32),
    pair_a: wp.array2d(dtype=wp.mat33),
    pair_b: wp.array2d(dtype=wp.vec3),
    grey: wp.array(dtype=wp.float32),
    segments: wp.array(dtype=wp.vec2),
    w2g: wp.mat44,
    dims: wp.vec3i,
    voxel_size: float,
    depth_step_voxels: float,
    radius: int,
    min_ref_std: float,
    ncc_threshold: float,
    visibility_slack: float,
    slants: wp.array(dtype=wp.vec2),
    prior_depth: wp.array(dtype=wp.float32),
    window_voxels: float,
    best_depth: wp.array(dtype=wp.float32),
    best_score: wp.array(dtype=wp.float32),
    vote_point: wp.array(dtype=wp.vec3),
    vote_weight: wp.array(dtype=wp.float32),
):
    t = wp.tid() + r_begin
    v = ray_view[t]
    ref = cams[v]
    ref_ray = ray_views[v]
    pix = ray_pixel(ref, ref_ray, ray_index[t])
    px = pix[0]
    py = pix[1]
    best_depth[t] = 0.0
    best_score[t] = 0.0
    vote_point[t] = wp.vec3(0.0, 0.0, 0.0)
    vote_weight[t] = 0.0
    seg = segments[ref_ray.segment_offset + ray_index[t]]
    if seg[0] >= seg[1]:
        return
    # The reference patch's statistics, once per ray.
    n = float(0.0)
    s1 = float(0.0)
    s2 = float(0.0)
    for dy in range(-radius, radius + 1):
        for dx in range(-radius, radius + 1):
            r = grey_at(grey, ref, px + dx * ref_ray.patch_step, py + dy * ref_ray.patch_step)
            n += 1.0
            s1 += r
            s2 += r * r
    ref_mean = s1 / n
    ref_var = s2 / n - ref_mean * ref_mean
    if ref_var < min_ref_std * min_ref_std:
        return
    u = float(px) + 0.5
    y = float(py) + 0.5
    ray = ref.rays * wp.vec3(u, y, 1.0)
    voxel_z = voxel_size / wp.length(ray)  # a voxel's depth along the ray
    step_z = depth_step_voxels * voxel_z
    origin = wp.transform_point(w2g, ref.centre)
    direction = wp.transform_vector(w2g, ray)
    seg_end = seg[1]
    # The tilted pass of "best": no deeper than window_voxels past the ray's earlier vote.
    if window_voxels > 0.0:
        if prior_depth[t] > 0.0:
            seg_end = wp.min(seg_end, prior_depth[t] + window_voxels * voxel_z)
    steps = wp.max(int(wp.ceil((seg_end - seg[0]) / step_z)), 0)
    num_nb = int(0)
    for j in range(MAX_NEIGHBOURS):
        if neighbours[v, j] >= 0:
            num_nb += 1
    prev2 = vec_neighbours()
    prev1 = vec_neighbours()
    for j in range(MAX_NEIGHBOURS):
        prev2[j] = NO_SCORE
        prev1[j] = NO_SCORE
    acc_m2 = float(0.0)  # Parzen sums at samples s-2, s-1, s
    acc_m1 = float(0.0)
    acc_0 = float(0.0)
    at_m2 = float(0.0)  # and their sums of weight times maximum position
    at_m1 = float(0.0)
    at_0 = float(0.0)
    best = float(0.0)
    best_s = int(-1)
    best_at = float(0.0)
    # Two virtual samples past the end let the last real samples be maxima and be finalised.
    for s in range(steps + 2):
        z = seg[0] + float(s) * step_z
        for j in range(num_nb):
            c = NO_SCORE
            if s < steps:
                nb = cams[neighbours[v, j]]
                nb_ray = ray_views[neighbours[v, j]]
                a = pair_a[v, j]
                b = pair_b[v, j]
                q0 = a * wp.vec3(u, y, 1.0)
                qx = wp.vec3(a[0, 0], a[1, 0], a[2, 0])
                qy = wp.vec3(a[0, 1], a[1, 1], a[2, 1])
                if neighbour_sees(nb, nb_ray, segments, b + q0 * z, visibility_slack):
                    c = patch_ncc(grey, ref, ref_ray.patch_step, nb, px, py, radius, ref_mean, ref_var, b,
                                  q0, qx, qy, z, slants[t])
            m = prev1[j]
            if m > ncc_threshold and m > prev2[j] and m >= c:
                at = float(s - 1) + peak_offset(prev2[j], m, c)
                acc_m2 += PARZEN_SIDE * m
                acc_m1 += m
                acc_0 += PARZEN_SIDE * m
                at_m2 += PARZEN_SIDE * m * at
                at_m1 += m * at
                at_0 += PARZEN_SIDE * m * at
            prev2[j] = prev1[j]
            prev1[j] = c
        # Sample s-2 has all its contributions now.
        if s >= 2 and acc_m2 > best:
            best = acc_m2
            best_s = s - 2
            best_at = at_m2
        acc_m2 = acc_m1
        acc_m1 = acc_0
        acc_0 = 0.0
        at_m2 = at_m1
        at_m1 = at_0
        at_0 = 0.0
    if best_s < 0:
        return
    z_best = seg[0] + best_at / best * step_z
    best_depth[t] = z_best
    best_score[t] = best
    vote_point[t] = origin + direction * z_best
    vote_weight[t] = best / rays_per_voxel(ref, voxel_size, z_best, ref_ray.stride)


@wp.kernel
def keep_better_vote(
    other_depth: wp.array(dtype=wp.float32),
    other_score: wp.array(dtype=wp.float32),
    other_point: wp.array(dtype=wp.vec3),
    other_weight: wp.array(dtype=wp.float32),
    best_depth: wp.array(dtype=wp.float32),
    best_score: wp.array(dtype=wp.float32),
    vote_point: wp.array(dtype=wp.vec3),
    vote_weight: wp.array(dtype=wp.float32),
):
    """A ray scored under two patch planes keeps the vote whose NCC score is higher."""
    t = wp.tid()
    if other_score[t] > best_score[t]:
        best_depth[t] = other_depth[t]
        best_score[t] = other_score[t]
        vote_point[t] = other_point[t]
        vote_weight[t] = other_weight[t]


@wp.kernel
def scatter_votes(r_begin: int, vote_point: wp.array(dtype=wp.vec3), vote_weight: wp.array(dtype=wp.float32),
                  dims: wp.vec3i, votes: wp.array(dtype=wp.int64)):
    """Each vote spread trilinearly over the 8 voxels whose centres surround its point: a ray's
    depth is continuous, and nearest-voxel votes alias into holes in the surface. The sums are
    fixed point (see to_fixed), so they do not depend on the order the threads add in."""
    t = wp.tid() + r_begin
    w = vote_weight[t]
    if w <= 0.0:
        return
    g = vote_point[t] - wp.vec3(0.5, 0.5, 0.5)
    i0 = int(wp.floor(g[0]))
    j0 = int(wp.floor(g[1]))
    k0 = int(wp.floor(g[2]))
    f = g - wp.vec3(float(i0), float(j0), float(k0))
    for c in range(8):
        i = i0 + c / 4
        j = j0 + (c / 2) % 2
        k = k0 + c % 2
        if i >= 0 and j >= 0 and k >= 0 and i < dims[0] and j < dims[1] and k < dims[2]:
            wi = wp.where(c / 4 == 1, f[0], 1.0 - f[0])
            wj = wp.where((c / 2) % 2 == 1, f[1], 1.0 - f[1])
            wk = wp.where(c % 2 == 1, f[2], 1.0 - f[2])
            wp.atomic_add(votes, (i * dims[1] + j) * dims[2] + k, to_fixed(w * wi * wj * wk))


# ---------------------------------------------------------------- sweep

# A lattice node's sample where the patch plane lies behind the neighbour: the patch has no score.
NO_SAMPLE = wp.constant(-1.0e30)
NEVER = wp.constant(1073741824)


@wp.func
def window_ncc(node_sample: wp.array(dtype=wp.float32), node_ref: wp.array(dtype=wp.float32), sample_base: int,
               ref_base: int, window: int, cx: int, cy: int, radius: int, ref_mean: float, ref_var: float):
    """NCC of the reference patch centred on window node (cx, cy) with the neighbour samples
    stored for the current plane (``patch_ncc`` with the samples read, not warped)."""
    n = float(0.0)
    s1 = float(0.0)
    s2 = float(0.0)
    rs = float(0.0)
    for dy in range(-radius, radius + 1):
        row = (cy + dy) * window + cx
        for dx in range(-radius, radius + 1):
            s = node_sample[sample_base + row + dx]
            if s == NO_SAMPLE:
                return NO_SCORE
            r = node_ref[ref_base + row + dx]
            n += 1.0
            s1 += s
            s2 += s * s
            rs += r * s
    return ncc_from_sums(n, s1, s2, rs, ref_mean, ref_var)


@wp.func
def node_terms(node_sample: wp.array(dtype=wp.float32), node_ref: wp.array(dtype=wp.float32), sample_base: int,
               ref_base: int, k: int):
    """(sample, its square, its product with the reference, 1 if missing) of one window node."""
    # Without a branch: a vec4 chosen between two returns went through the stack, whose
    # two float stores and one wide load stalled the box sums on store forwarding (perf).
    s = node_sample[sample_base + k]
    missing = s == NO_SAMPLE
    v = wp.where(missing, 0.0, s)
    return wp.vec4(v, v * v, v * node_ref[ref_base + k], wp.where(missing, 1.0, 0.0))


@wp.func
def window_box_sums(node_sample: wp.array(dtype=wp.float32), node_ref: wp.array(dtype=wp.float32),
                    sample_base: int, ref_base: int, window: int, radius: int, x_lo: int, y_lo: int, x_hi: int,
                    y_hi: int, column_sums: wp.array(dtype=wp.vec4), column_base: int,
                    box_sums: wp.array(dtype=wp.vec4), box_base: int):
    """The node terms summed over the (2 radius + 1)^2 patch of every tile node whose patch lies
    in the window's part [x_lo, x_hi) x [y_lo, y_hi): running sums down the columns, then along
    the rows (``box_sums_cost`` additions)."""
    tile = window - 2 * radius
    side = 2 * radius + 1
    for x in range(x_lo, x_hi):
        acc = wp.vec4(0.0, 0.0, 0.0, 0.0)
        for y in range(y_lo, y_lo + side):
            acc = acc + node_terms(node_sample, node_ref, sample_base, ref_base, y * window + x)
        column_sums[column_base + y_lo * window + x] = acc
        for row in range(y_lo + 1, y_hi - side + 1):
            acc = acc + node_terms(node_sample, node_ref, sample_base, ref_base, (row + side - 1) * window + x) \
                - node_terms(node_sample, node_ref, sample_base, ref_base, (row - 1) * window + x)
            column_sums[column_base + row * window + x] = acc
    for row in range(y_lo, y_hi - side + 1):
        acc = wp.vec4(0.0, 0.0, 0.0, 0.0)
        for x in range(x_lo, x_lo + side):
            acc = acc + column_sums[column_base + row * window + x]
        box_sums[box_base + row * tile + x_lo] = acc
        for col in range(x_lo + 1, x_hi - side + 1):
            acc = acc + column_sums[column_base + row * window + col + side - 1] \
                - column_sums[column_base + row * window + col - 1]
            box_sums[box_base + row * tile + col] = acc


@wp.func
def box_sums_cost(x_lo: int, y_lo: int, x_hi: int, y_hi: int, radius: int):
    """About the additions ``window_box_sums`` makes over that part: four per node and column
    step, four per node and row step."""
    return 4 * (x_hi - x_lo) * (2 * (y_hi - y_lo) - 2 * radius)


@wp.func
def boxed_ncc(sums: wp.vec4, radius: int, ref_mean: float, ref_var: float):
    """``window_ncc`` from a patch's box sums."""
    if sums[3] > 0.5:
        return NO_SCORE
    return ncc_from_sums(float((2 * radius + 1) * (2 * radius + 1)), sums[0], sums[1], sums[2], ref_mean, ref_var)


@wp.func
def init_node(k: int, origin_block: wp.vec2i, window: int, step: int, grey: wp.array(dtype=wp.float32), ref: Camera,
              m: wp.vec3, v: int, num_nb: int, plane_batch: int, cells: int, pair_a: wp.array2d(dtype=wp.mat33),
              ref_base: int, sample_base: int, warp_base: int, node_ref: wp.array(dtype=wp.float32),
              node_lo: wp.array(dtype=wp.int32), node_hi: wp.array(dtype=wp.int32),
              node_sample: wp.array(dtype=wp.float32), node_warp: wp.array(dtype=wp.vec4)):
    """A sweep task's window node ``k`` before its planes: the reference's grey there, no plane
    asked for yet, and its warp into each neighbour."""
    px = (origin_block[0] + k % window) * step + step / 2
    py = (origin_block[1] + k / window) * step + step / 2
    node_ref[ref_base + k] = grey_at(grey, ref, px, py)
    node_lo[ref_base + k] = NEVER
    node_hi[ref_base + k] = -1
    # The node's point on plane c is the neighbour's homogeneous pixel b + w c, w the same on
    # every plane: w = (a (u, y, 1)) / mu, its fourth part 1 where the plane meets the node's ray.
    uy1 = wp.vec3(float(px) + 0.5, float(py) + 0.5, 1.0)
    mu = wp.dot(m, uy1)
    for j in range(num_nb):
        for p in range(plane_batch):
            # Box sums may read nodes no ray needs.
            node_sample[sample_base + (j * plane_batch + p) * cells + k] = 0.0
        w = wp.vec4(0.0, 0.0, 0.0, 0.0)
        if mu > 1.0e-12:
            aw = (pair_a[v, j] * uy1) / mu
            w = wp.vec4(aw[0], aw[1], aw[2], 1.0)
        node_warp[warp_base + j * cells + k] = w


@wp.kernel
def sweep_votes(
    task_begin: int,
    cams: wp.array(dtype=Camera),
    ray_views: wp.array(dtype=RayView),
    task_view: wp.array(dtype=wp.int32),
    task_origin: wp.array(dtype=wp.vec2i),
    task_plane: wp.array(dtype=wp.vec4),
    task_rays: wp.array(dtype=wp.vec2i),
    ray_block: wp.array(dtype=wp.vec2i),
    ray_span: wp.array(dtype=wp.vec2i),
    ray_out: wp.array(dtype=wp.int32),
    neighbours: wp.array2d(dtype=wp.int32),
    pair_a: wp.array2d(dtype=wp.mat33),
    pair_b: wp.array2d(dtype=wp.vec3),
    grey: wp.array(dtype=wp.float32),
    segments: wp.array(dtype=wp.vec2),
    w2g: wp.mat44,
    voxel_size: float,
    radius: int,
    window: int,
    max_rays: int,
    slots: int,
    plane_batch: int,
    min_ref_std: float,
    ncc_threshold: float,
    visibility_slack: float,
    node_ref: wp.array(dtype=wp.float32),
    node_lo: wp.array(dtype=wp.int32),
    node_hi: wp.array(dtype=wp.int32),
    node_sample: wp.array(dtype=wp.float32),
    node_warp: wp.array(dtype=wp.vec4),
    column_sums: wp.array(dtype=wp.vec4),
    box_sums: wp.array(dtype=wp.vec4),
    ray_stats: wp.array(dtype=wp.vec2),
    ray_prev: wp.array(dtype=wp.vec2),
    ray_acc: wp.array(dtype=vec6),
    ray_best: wp.array(dtype=wp.vec3),
    best_depth: wp.array(dtype=wp.float32),
    best_score: wp.array(dtype=wp.float32),
    vote_point: wp.array(dtype=wp.vec3),
    vote_weight: wp.array(dtype=wp.float32),
):
    """One task: the rays of one tile of one view, under one family of patch planes
    m . (u, y, 1) z = c, swept over c = s * dc. Lattice node (i, j) of the task's window (origin
    ``task_origin`` in ray blocks) is the pixel (block * stride + stride / 2); a ray is the node
    at its block and searches planes ``ray_span`` = (first, count) as ``vote_rays`` searches its
    depths (the same local maxima, Parzen sums and visibility). The scratch arrays hold one slot
    per task of a launch, side by side.

    Where enough of the tile's rays search a plane, each neighbour's patch sums (samples, their
    squares, their products with the reference, and the samples missing) come from running box
    sums over the window, a few additions a ray; otherwise each ray sums its own 49 samples."""
    t = wp.tid() + task_begin
    # A GPU's threads each hold a slot; the CPU runs a launch's tasks one after another in one slot.
    slot = wp.tid() % slots
    v = task_view[t]
    ref = cams[v]
    ref_ray = ray_views[v]
    step = ref_ray.stride
    origin_block = task_origin[t]
    plane = task_plane[t]
    m = wp.vec3(plane[0], plane[1], plane[2])
    dc = plane[3]
    first_ray = task_rays[t][0]
    count = task_rays[t][1]
    cells = window * window
    ref_base = slot * cells
    warp_base = slot * MAX_NEIGHBOURS * cells
    sample_base = warp_base * plane_batch
    state = slot * max_rays
    tile = window - 2 * radius
    column_base = slot * window * tile
    box_base = slot * MAX_NEIGHBOURS * tile * tile
    num_nb = int(0)
    # Each neighbour's image size and ray blocks, read once: the visibility test runs for every
    # ray, plane and neighbour, and a Camera copied there each time stalled it (perf).
    nb_width = vec_neighbours()
    nb_height = vec_neighbours()
    nb_stride = vec_neighbours()
    nb_rays_w = vec_neighbours_int()
    nb_rays_h = vec_neighbours_int()
    nb_segments = vec_neighbours_int()
    for j in range(MAX_NEIGHBOURS):
        if neighbours[v, j] >= 0:
            num_nb += 1
            nb_view = neighbours[v, j]
            nb_width[j] = float(cams[nb_view].width)
            nb_height[j] = float(cams[nb_view].height)
            nb_stride[j] = float(ray_views[nb_view].stride)
            nb_rays_w[j] = ray_views[nb_view].rays_w
            nb_rays_h[j] = ray_views[nb_view].rays_h
            nb_segments[j] = ray_views[nb_view].segment_offset
    # The window's part the patches of the rays that meet the hull cover: (x0, y0, x1, y1),
    # exclusive. Nothing reads the rest (a hull-tilted task often holds a few rays).
    x_lo = window
    y_lo = window
    x_hi = int(0)
    y_hi = int(0)
    for i in range(count):
        r = first_ray + i
        if ray_span[r][1] > 0:
            x_lo = wp.min(x_lo, ray_block[r][0] - origin_block[0] - radius)
            y_lo = wp.min(y_lo, ray_block[r][1] - origin_block[1] - radius)
            x_hi = wp.max(x_hi, ray_block[r][0] - origin_block[0] + radius + 1)
            y_hi = wp.max(y_hi, ray_block[r][1] - origin_block[1] + radius + 1)
    for k_row in range(y_lo, y_hi):
        for k_col in range(x_lo, x_hi):
            init_node(k_row * window + k_col, origin_block, window, step, grey, ref, m, v, num_nb, plane_batch, cells,
                      pair_a, ref_base, sample_base, warp_base, node_ref, node_lo, node_hi, node_sample, node_warp)
    s_lo = int(NEVER)
    s_hi = int(-1)
    # The part the rays that search cover.
    x_lo = window
    y_lo = window
    x_hi = int(0)
    y_hi = int(0)
    n = float((2 * radius + 1) * (2 * radius + 1))
    for i in range(count):
        r = first_ray + i
        out = ray_out[r]
        best_depth[out] = 0.0
        best_score[out] = 0.0
        vote_point[out] = wp.vec3(0.0, 0.0, 0.0)
        vote_weight[out] = 0.0
        cx = ray_block[r][0] - origin_block[0]
        cy = ray_block[r][1] - origin_block[1]
        span = ray_span[r]
        mean = float(0.0)
        var = float(-1.0)  # no search: no hull along the ray, or too flat a patch
        if span[1] > 0:
            s1 = float(0.0)
            s2 = float(0.0)
            for dy in range(-radius, radius + 1):
                for dx in range(-radius, radius + 1):
                    g = node_ref[ref_base + (cy + dy) * window + cx + dx]
                    s1 += g
                    s2 += g * g
            mean = s1 / n
            var = s2 / n - mean * mean
            if var < min_ref_std * min_ref_std:
                var = -1.0
        ray_stats[state + i] = wp.vec2(mean, var)
        ray_acc[state + i] = vec6(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        ray_best[state + i] = wp.vec3(0.0, -1.0, 0.0)
        for j in range(MAX_NEIGHBOURS):
            ray_prev[(state + i) * MAX_NEIGHBOURS + j] = wp.vec2(NO_SCORE, NO_SCORE)
        if var >= 0.0:
            last = span[0] + span[1] - 1
            s_lo = wp.min(s_lo, span[0])
            s_hi = wp.max(s_hi, last)
            x_lo = wp.min(x_lo, cx - radius)
            y_lo = wp.min(y_lo, cy - radius)
            x_hi = wp.max(x_hi, cx + radius + 1)
            y_hi = wp.max(y_hi, cy + radius + 1)
            for dy in range(-radius, radius + 1):
                for dx in range(-radius, radius + 1):
                    k = ref_base + (cy + dy) * window + cx + dx
                    node_lo[k] = wp.min(node_lo[k], span[0])
                    node_hi[k] = wp.max(node_hi[k], last)
    if s_hi < s_lo:
        return
    # Two planes past the last let the last real samples be maxima and be finalised. The planes
    # go in batches of plane_batch: each neighbour samples a node on all of them in turn, so the
    # part of its photo they read stays in the core's first cache from plane to plane.
    for s0 in range(s_lo, s_hi + 3, plane_batch):
        if s0 <= s_hi:
            for j in range(num_nb):
                nb = cams[neighbours[v, j]]
                b = pair_b[v, j]
                for ky in range(y_lo, y_hi):
                    for kx in range(x_lo, x_hi):
                        k = ky * window + kx
                        k_lo = node_lo[ref_base + k]
                        k_hi = node_hi[ref_base + k]
                        w = node_warp[warp_base + j * cells + k]
                        for p in range(plane_batch):
                            s = s0 + p
                            if k_lo <= s and s <= k_hi:
                                value = NO_SAMPLE
                                if w[3] > 0.0:
                                    q = b + wp.vec3(w[0], w[1], w[2]) * (float(s) * dc)
                                    if q[2] > 1.0e-9:
                                        value = sample_bilinear(grey, nb.pixel_offset, nb.width, nb.height,
                                                                q[0] / q[2], q[1] / q[2])
                                node_sample[sample_base + (j * plane_batch + p) * cells + k] = value
        for p in range(wp.min(plane_batch, s_hi + 3 - s0)):
            s = s0 + p
            c = float(s) * dc
            searching = int(0)
            for i in range(count):
                li = s - ray_span[first_ray + i][0]
                if ray_stats[state + i][1] >= 0.0 and li >= 0 and li < ray_span[first_ray + i][1]:
                    searching += 1
            # Running box sums over the part of the window the rays cover, or each ray its own 49.
            boxed = searching * (2 * radius + 1) * (2 * radius + 1) > box_sums_cost(x_lo, y_lo, x_hi, y_hi, radius)
            if boxed:
                for j in range(num_nb):
                    window_box_sums(node_sample, node_ref, sample_base + (j * plane_batch + p) * cells, ref_base,
                                    window, radius, x_lo, y_lo, x_hi, y_hi, column_sums, column_base, box_sums,
                                    box_base + j * tile * tile)
            for i in range(count):
                r = first_ray + i
                stats = ray_stats[state + i]
                span = ray_span[r]
                li = s - span[0]
                if stats[1] >= 0.0 and li >= 0 and li < span[1] + 2:
                    # ray_pixel of the ray's block, without its divisions
                    u = float(wp.min(ray_block[r][0] * step + step / 2, ref.width - 1)) + 0.5
                    y = float(wp.min(ray_block[r][1] * step + step / 2, ref.height - 1)) + 0.5
                    z = c / wp.dot(m, wp.vec3(u, y, 1.0))
                    cx = ray_block[r][0] - origin_block[0]
                    cy = ray_block[r][1] - origin_block[1]
                    acc = ray_acc[state + i]
                    for j in range(num_nb):
                        score = NO_SCORE
                        if li < span[1]:
                            centre = pair_b[v, j] + (pair_a[v, j] * wp.vec3(u, y, 1.0)) * z
                            if sees_in_blocks(nb_width[j], nb_height[j], nb_stride[j], nb_rays_w[j], nb_rays_h[j],
                                              nb_segments[j], segments, centre, visibility_slack):
                                if boxed:
                                    score = boxed_ncc(box_sums[box_base + j * tile * tile + (cy - radius) * tile
                                                               + cx - radius], radius, stats[0], stats[1])
                                else:
                                    score = window_ncc(node_sample, node_ref,
                                                       sample_base + (j * plane_batch + p) * cells, ref_base, window,
                                                       cx, cy, radius, stats[0], stats[1])
                        prev = ray_prev[(state + i) * MAX_NEIGHBOURS + j]  # (s - 2, s - 1)
                        peak = prev[1]
                        if peak > ncc_threshold and peak > prev[0] and peak >= score:
                            at = float(li - 1) + peak_offset(prev[0], peak, score)
                            acc = acc + vec6(PARZEN_SIDE * peak, peak, PARZEN_SIDE * peak,
                                             PARZEN_SIDE * peak * at, peak * at, PARZEN_SIDE * peak * at)
                        ray_prev[(state + i) * MAX_NEIGHBOURS + j] = wp.vec2(prev[1], score)
                    # Plane li - 2 has all its contributions now: (score, plane, weighted position).
                    best = ray_best[state + i]
                    if li >= 2 and acc[0] > best[0]:
                        ray_best[state + i] = wp.vec3(acc[0], float(li - 2), acc[3])
                    ray_acc[state + i] = vec6(acc[1], acc[2], 0.0, acc[4], acc[5], 0.0)
    for i in range(count):
        r = first_ray + i
        best = ray_best[state + i]
        if best[1] >= 0.0:
            out = ray_out[r]
            pix = ray_pixel(ref, ref_ray, ray_block[r][1] * ref_ray.rays_w + ray_block[r][0])
            uv = wp.vec3(float(pix[0]) + 0.5, float(pix[1]) + 0.5, 1.0)
            z_best = (float(ray_span[r][0]) + best[2] / best[0]) * dc / wp.dot(m, uv)
            best_depth[out] = z_best
            best_score[out] = best[0]
            vote_point[out] = wp.transform_point(w2g, ref.centre) + wp.transform_vector(w2g, ref.rays * uv) * z_best
            vote_weight[out] = best[0] / rays_per_voxel(ref, voxel_size, z_best, step)


# ---------------------------------------------------------------- free space


@wp.kernel
def march_free_space(
    r_begin: int,
    cams: wp.array(dtype=Camera),
    ray_views: wp.array(dtype=RayView),
    ray_view: wp.array(dtype=wp.int32),
    ray_index: wp.array(dtype=wp.int32),
    best_depth: wp.array(dtype=wp.float32),
    occupancy: wp.array3d(dtype=wp.uint8),
    w2g: wp.mat44,
    dims: wp.vec3i,
    voxel_size: float,
    margin_voxels: float,
    free: wp.array(dtype=wp.int64),
):
    """Half-voxel steps from where the ray enters the box to ``margin_voxels`` before its best
    depth; each step adds half the ray's weight to the hull voxel it lands in. The weight is
    1 / (rays of this view crossing a voxel there), so a voxel sums the views that see through it.
    One launch: the sums are fixed point, order-independent."""
    t = wp.tid() + r_begin
    z_best = best_depth[t]
    if z_best <= 0.0:
        return
    v = ray_view[t]
    cam = cams[v]
    ray_v = ray_views[v]
    pix = ray_pixel(cam, ray_v, ray_index[t])
    ray = cam.rays * wp.vec3(float(pix[0]) + 0.5, float(pix[1]) + 0.5, 1.0)
    step_z = voxel_size / wp.length(ray)
    origin = wp.transform_point(w2g, cam.centre)
    direction = wp.transform_vector(w2g, ray)
    span = box_entry_exit(origin, direction, dims, 1.0e-6)
    z_end = wp.min(z_best - margin_voxels * step_z, span[1])
    if span[0] >= z_end:
        return
    w = to_fixed(0.5 / rays_per_voxel(cam, voxel_size, z_best, ray_v.stride))
    steps = int(wp.ceil((z_end - span[0]) / (0.5 * step_z)))
    for s in range(steps):
        z = span[0] + (float(s) + 0.5) * 0.5 * step_z
        if z < z_end:
            g = origin + direction * z
            if occupied_at(occupancy, g, dims):
                i = int(wp.floor(g[0]))
                j = int(wp.floor(g[1]))
                k = int(wp.floor(g[2]))
                wp.atomic_add(free, (i * dims[1] + j) * dims[2] + k, w)


# ---------------------------------------------------------------- slants


@wp.kernel
def smooth_along(i_begin: int, src: wp.array3d(dtype=Any), axis: int, weights: wp.array(dtype=wp.float32),
                 out: wp.array3d(dtype=wp.float32)):
    """One pass of a separable filter along ``axis``: 0 past the grid (scipy's mode "constant")."""
    i, j, k = wp.tid()
    i += i_begin
    radius = (weights.shape[0] - 1) / 2
    n = src.shape[axis]
    at = wp.vec3i(i, j, k)
    total = float(0.0)
    for d in range(-radius, radius + 1):
        a = at[axis] + d
        if a >= 0 and a < n:
            p = wp.vec3i(i, j, k)
            p[axis] = a
            total += weights[d + radius] * float(src[p[0], p[1], p[2]])
    out[i, j, k] = total


# Declared here, not made at the first launch: CPU slab threads making one at once raced in Warp.
for _src in (wp.uint8, wp.float32):
    wp.overload(smooth_along, {"src": wp.array3d(dtype=_src)})


@wp.func
def gradient_at(field: wp.array3d(dtype=wp.float32), i: int, j: int, k: int):
    """numpy.gradient of ``field`` at a voxel: central differences, one-sided at the faces."""
    g = wp.vec3()
    at = wp.vec3i(i, j, k)
    for a in range(3):
        n = field.shape[a]
        lo = wp.max(at[a] - 1, 0)
        hi = wp.min(at[a] + 1, n - 1)
        p = wp.vec3i(i, j, k)
        q = wp.vec3i(i, j, k)
        p[a] = hi
        q[a] = lo
        g[a] = (field[p[0], p[1], p[2]] - field[q[0], q[1], q[2]]) / float(wp.max(hi - lo, 1))
    return g


@wp.func
def gradient_trilinear(field: wp.array3d(dtype=wp.float32), c: wp.vec3):
    """The voxels' gradients read trilinearly at voxel coordinate ``c`` (the edge voxels'
    beyond the grid: scipy's map_coordinates, order 1, mode "nearest")."""
    base = wp.vec3i()
    frac = wp.vec3()
    for a in range(3):
        n = field.shape[a]
        x = wp.clamp(c[a], 0.0, float(n - 1))
        b = wp.max(wp.min(int(wp.floor(x)), n - 2), 0)
        base[a] = b
        frac[a] = x - float(b)
    g = wp.vec3()
    for corner in range(8):
        w = float(1.0)
        p = wp.vec3i(base[0], base[1], base[2])
        for a in range(3):
            up = (corner >> a) & 1
            if up == 1:
                w *= frac[a]
                p[a] = wp.min(p[a] + 1, field.shape[a] - 1)
            else:
                w *= 1.0 - frac[a]
        if w > 0.0:
            g += w * gradient_at(field, p[0], p[1], p[2])
    return g


@wp.kernel
def hull_slants(
    cams: wp.array(dtype=Camera),
    ray_views: wp.array(dtype=RayView),
    ray_view: wp.array(dtype=wp.int32),
    ray_index: wp.array(dtype=wp.int32),
    r_begin: int,
    z_in: wp.array(dtype=wp.float32),
    smooth: wp.array3d(dtype=wp.float32),
    w2g: wp.mat44,
    normal_of_gradient: wp.mat33,
    max_tilt_tan: float,
    slants: wp.array(dtype=wp.vec2),
):
    """Per voting ray, the depth slope per pixel of offset of the plane through its hull entry
    (depth ``z_in``) with the hull's outward normal; 0 where the normal does not face the view;
    the tilt capped at ``max_tilt_tan``."""
    t = wp.tid() + r_begin
    cam = cams[ray_view[t]]
    pix = ray_pixel(cam, ray_views[ray_view[t]], ray_index[t])
    r0 = cam.rays * wp.vec3(float(pix[0]) + 0.5, float(pix[1]) + 0.5, 1.0)
    entry = wp.transform_point(w2g, cam.centre) + wp.transform_vector(w2g, r0) * z_in[t]
    normal = -(normal_of_gradient * gradient_trilinear(smooth, entry - wp.vec3(0.5, 0.5, 0.5)))
    n_r0 = wp.dot(normal, r0)
    g = wp.vec2()
    if wp.length(normal) > 1.0e-6 and n_r0 < -1.0e-9:
        rx = wp.vec3(cam.rays[0, 0], cam.rays[1, 0], cam.rays[2, 0])
        ry = wp.vec3(cam.rays[0, 1], cam.rays[1, 1], cam.rays[2, 1])
        g = wp.vec2(wp.dot(normal, rx) / n_r0, wp.dot(normal, ry) / n_r0)
        # |g| f is the tangent of the tilt from fronto-parallel (f in pixels).
        limit = max_tilt_tan / cam.focal
        g = g * wp.min(1.0, limit / wp.max(wp.length(g), 1.0e-30))
    slants[t] = g


# ---------------------------------------------------------------- skin


SKIN_FAR = wp.constant(1 << 30)  # no voxel off the hull within the reach


@wp.kernel
def skin_first_pass(i_begin: int, hull: wp.array3d(dtype=wp.uint8), reach: int, out: wp.array3d(dtype=wp.int32)):
    """Along x: the squared offset to the nearest voxel off the hull within ``reach`` (SKIN_FAR
    if none; voxels past the grid do not count as off it, as in scipy's distance transform)."""
    i, j, k = wp.tid()
    i += i_begin
    best = SKIN_FAR
    for d in range(-reach, reach + 1):
        a = i + d
        if a >= 0 and a < hull.shape[0]:
            if hull[a, j, k] == wp.uint8(0):
                best = wp.min(best, d * d)
    out[i, j, k] = best


@wp.kernel
def skin_next_pass(i_begin: int, src: wp.array3d(dtype=wp.int32), axis: int, reach: int,
                   out: wp.array3d(dtype=wp.int32)):
    """Along ``axis`` (1 or 2): the least of ``src`` plus the squared offset within ``reach``."""
    i, j, k = wp.tid()
    i += i_begin
    best = SKIN_FAR
    for d in range(-reach, reach + 1):
        jj = j
        kk = k
        if axis == 1:
            jj = j + d
        else:
            kk = k + d
        if jj >= 0 and jj < src.shape[1] and kk >= 0 and kk < src.shape[2]:
            v = src[i, jj, kk]
            if v < SKIN_FAR:
                best = wp.min(best, v + d * d)
    out[i, j, k] = best


@wp.kernel
def skin_beyond(i_begin: int, dist2: wp.array3d(dtype=wp.int32), limit: int, out: wp.array3d(dtype=wp.uint8)):
    """1 where the squared distance exceeds ``limit``, else 0 (``out`` may be the hull's array:
    a voxel off the hull has distance 0)."""
    i, j, k = wp.tid()
    i += i_begin
    out[i, j, k] = wp.uint8(wp.where(dist2[i, j, k] > limit, 1, 0))



# ---------------------------------------------------------------- pool


@wp.kernel
def pool_to_coarse(i_begin: int, votes: wp.array3d(dtype=wp.float32), free: wp.array3d(dtype=wp.float32),
                   first_x: wp.array(dtype=wp.int32), count_x: wp.array(dtype=wp.int32),
                   first_y: wp.array(dtype=wp.int32), count_y: wp.array(dtype=wp.int32),
                   first_z: wp.array(dtype=wp.int32), count_z: wp.array(dtype=wp.int32), area: float,
                   pooled_votes: wp.array3d(dtype=wp.float32), pooled_free: wp.array3d(dtype=wp.float32)):
    """Per coarse voxel (i, j, k): the fine voxels of its runs, summed along x, then y, then z
    (photo.pooled_photo's order); free space averaged, 0 where it holds no fine centre."""
    i, j, k = wp.tid()
    i += i_begin
    vote_sum = float(0.0)
    free_sum = float(0.0)
    for c in range(first_z[k], first_z[k] + count_z[k]):
        vote_y = float(0.0)
        free_y = float(0.0)
        for b in range(first_y[j], first_y[j] + count_y[j]):
            vote_x = float(0.0)
            free_x = float(0.0)
            for a in range(first_x[i], first_x[i] + count_x[i]):
                vote_x += votes[a, b, c]
                free_x += free[a, b, c]
            vote_y += vote_x
            free_y += free_x
        vote_sum += vote_y
        free_sum += free_y
    n = count_x[i] * count_y[j] * count_z[k]
    pooled_votes[i, j, k] = vote_sum * area
    pooled_free[i, j, k] = wp.where(n > 0, free_sum / float(wp.max(n, 1)), 0.0)
