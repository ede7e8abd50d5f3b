"""Warp kernels of the graph-cut surface (Paris, Sillion & Quan, section IV), grouped by stage.

consistency: every voxel of the surface layout (planes of constant depth from the scaling
             centre, each a scaled copy of the first) projects into every view; a certain-
             background pixel rules it out, an occluded pixel (flagged by an earlier pass) is
             skipped, and the colours of the others, in HSV, give its photo-consistency: the
             spread of their HSV-cone coordinates (S V cos H, S V sin H, V), which treats hue as
             the angle it is.
occupancy: the regular grid's voxels behind a pass's surface, as the result's occupancy.
"""

import warp as wp
from ...kernels.common import Camera, project, sample_bilinear

wp.set_module_options({"enable_backward": False})

INCONSISTENT = wp.constant(1.0e30)
TWO_PI = wp.constant(6.283185307179586)


@wp.struct
class SurfaceLayout:
    """Voxel (i, j, k) sits at origin + d (s X + t Y + Z), with s, t, d at its centre."""

    origin: wp.vec3
    x_axis: wp.vec3
    y_axis: wp.vec3
    z_axis: wp.vec3
    s0: float  # s of the first voxel's centre
    t0: float
    d0: float
    ds: float
    dt: float
    dd: float
    dims: wp.vec3i
    world_to_box: wp.mat44  # into the box's unit cube [-1, 1]^3


@wp.func
def layout_point(g: SurfaceLayout, i: int, j: int, k: int):
    d = g.d0 + float(k) * g.dd
    s = g.s0 + float(i) * g.ds
    t = g.t0 + float(j) * g.dt
    return g.origin + d * (s * g.x_axis + t * g.y_axis + g.z_axis)


@wp.func
def hsv_cone(c: wp.vec3):
    """RGB -> (S V cos H, S V sin H, V): skimage's HSV, placed on the cone."""
    hi = wp.max(c[0], wp.max(c[1], c[2]))
    lo = wp.min(c[0], wp.min(c[1], c[2]))
    delta = hi - lo
    h = float(0.0)
    if delta > 0.0:
        if hi == c[0]:
            h = (c[1] - c[2]) / delta
        elif hi == c[1]:
            h = 2.0 + (c[2] - c[0]) / delta
        else:
            h = 4.0 + (c[0] - c[1]) / delta
        h = h / 6.0
        h = h - wp.floor(h)
    s = float(0.0)
    if hi > 0.0:
        s = delta / hi
    return wp.vec3(s * hi * wp.cos(TWO_PI * h), s * hi * wp.sin(TWO_PI * h), hi)


@wp.kernel
def consistency(
    g: SurfaceLayout,
    num_views: int,
    cams: wp.array(dtype=Camera),
    masks: wp.array(dtype=wp.uint8),
    occluded: wp.array(dtype=wp.uint8),
    images: wp.array(dtype=wp.vec3),
    min_views: int,
    c_out: wp.array3d(dtype=wp.float32),
    colour_out: wp.array3d(dtype=wp.vec3),
    views_out: wp.array3d(dtype=wp.int32),
):
    i, j, k = wp.tid()
    p = layout_point(g, i, j, k)
    b = wp.transform_point(g.world_to_box, p)
    c_out[i, j, k] = INCONSISTENT
    colour_out[i, j, k] = wp.vec3(0.0, 0.0, 0.0)
    views_out[i, j, k] = 0
    if wp.abs(b[0]) > 1.0 or wp.abs(b[1]) > 1.0 or wp.abs(b[2]) > 1.0:
        return
    n = int(0)
    q_sum = wp.vec3(0.0, 0.0, 0.0)
    q_sq = float(0.0)
    rgb_sum = wp.vec3(0.0, 0.0, 0.0)
    for v in range(num_views):
        cam = cams[v]
        x = project(cam, p)
        if x[2] <= 1.0e-6:
            continue
        u = x[0] / x[2]
        y = x[1] / x[2]
        w = cam.width
        h = cam.height
        if u < 0.0 or y < 0.0 or u >= float(w) or y >= float(h):
            continue
        pix = cam.pixel_offset + wp.int64(int(y) * w + int(u))
        if masks[pix] == wp.uint8(0):
            return  # certainly background in this view: not on the object
        if occluded[pix] != wp.uint8(0):
            continue
        rgb = sample_bilinear(images, cam.pixel_offset, w, h, u, y)
        q = hsv_cone(rgb)
        q_sum = q_sum + q
        q_sq = q_sq + wp.dot(q, q)
        rgb_sum = rgb_sum + rgb
        n = n + 1
    views_out[i, j, k] = n
    if n < min_views:
        return
    mean = q_sum / float(n)
    c_out[i, j, k] = wp.sqrt(wp.max(q_sq / float(n) - wp.dot(mean, mean), 0.0))
    colour_out[i, j, k] = rgb_sum / float(n)


# ---------------------------------------------------------------- occupancy


@wp.kernel
def behind_passes(
    i_begin: int,
    local_first: wp.vec3d,
    local_step_i: wp.vec3d,
    local_step_j: wp.vec3d,
    local_step_k: wp.vec3d,
    layout_first: wp.vec3d,
    layout_step: wp.vec3d,
    domains: wp.array3d(dtype=wp.uint8),
    heights: wp.array3d(dtype=wp.float64),
    occupancy: wp.array3d(dtype=wp.uint8),
):
    """As height_field.occupancy_behind, in float64 as numpy: grid voxel (i, j, k)'s centre in
    the layout's frame (local = first + i step_i + j step_j + k step_k), its layout column
    (rounded) and depth, and whether it lies at or behind some pass's height in that pass's domain."""
    i, j, k = wp.tid()
    i += i_begin
    local = local_first + local_step_i * wp.float64(i) + local_step_j * wp.float64(j) + local_step_k * wp.float64(k)
    d = local[2]
    column_i = wp.round((local[0] / d - layout_first[0]) / layout_step[0])
    column_j = wp.round((local[1] / d - layout_first[1]) / layout_step[1])
    depth = (d - layout_first[2]) / layout_step[2]
    behind = wp.uint8(0)
    # Compared as floats before any cast: a centre level with the layout's origin divides by zero.
    if (column_i >= wp.float64(0.0) and column_j >= wp.float64(0.0) and column_i < wp.float64(domains.shape[1])
            and column_j < wp.float64(domains.shape[2])):
        ci = int(column_i)
        cj = int(column_j)
        for p in range(domains.shape[0]):
            if domains[p, ci, cj] != wp.uint8(0) and depth >= heights[p, ci, cj]:
                behind = wp.uint8(1)
    occupancy[i, j, k] = behind
