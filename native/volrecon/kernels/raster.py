"""Warp kernels that draw a mesh into the views: a depth buffer per view.

Its coverage is the mesh's silhouette (for silhouette IoU) and its depth says which views see a
vertex (for vertex colours).

silhouette: per row of each view, the pixels where the mesh's silhouette and the mask's object
            meet and where either is (unknown mask pixels left out of both).
"""

import warp as wp
from .common import Camera, project, sample_bilinear

wp.set_module_options({"enable_backward": False})


BOX_SLACK = wp.constant(1.0e-3)


@wp.func
def edge(ax: float, ay: float, bx: float, by: float, px: float, py: float):
    return (bx - ax) * (py - ay) - (by - ay) * (px - ax)


@wp.kernel
def project_vertices(
    v_begin: int,
    chunk_begin: int,
    cams: wp.array(dtype=Camera),
    vertices: wp.array(dtype=wp.vec3),
    projected: wp.array(dtype=wp.vec3),
):
    """(u, y, 1 / z) of every vertex in views chunk_begin.. (1 / z = 0 behind the camera): each
    vertex is projected once per view, not once per face that holds it."""
    v, i = wp.tid()
    v = v + v_begin
    q = project(cams[v], vertices[i])
    out = wp.vec3(0.0, 0.0, 0.0)
    if q[2] > 1.0e-6:
        inv_z = 1.0 / q[2]
        out = wp.vec3(q[0] * inv_z, q[1] * inv_z, inv_z)
    projected[(v - chunk_begin) * vertices.shape[0] + i] = out


@wp.kernel
def rasterize_depth(
    v_begin: int,
    chunk_begin: int,
    cams: wp.array(dtype=Camera),
    projected: wp.array(dtype=wp.vec3),
    num_vertices: int,
    faces: wp.array2d(dtype=wp.int32),
    facing_sign: wp.array(dtype=wp.float32),
    closed: int,
    exclusive: int,
    depth: wp.array(dtype=wp.float32),
):
    """Each face's depth (1 / z interpolated in the image) into the views' depth buffers, from
    the vertices' projections (:func:`project_vertices`).

    ``closed``: the mesh is closed with outward normals, so only faces turned to the camera are
    drawn. A face in front of the camera is turned to it exactly when its image's signed area
    has the sign ``facing_sign[v]`` (that of det(K R)) opposite. ``exclusive``: each view is drawn
    by one thread (CPU slabs by view), so a plain compare and store does what the atomic minimum
    must do where threads share a view."""
    v, f = wp.tid()
    v = v + v_begin
    first_vertex = (v - chunk_begin) * num_vertices
    us = wp.vec3()
    ys = wp.vec3()
    inv_zs = wp.vec3()
    for c in range(3):
        p = projected[first_vertex + faces[f, c]]
        if p[2] <= 0.0:
            return
        us[c] = p[0]
        ys[c] = p[1]
        inv_zs[c] = p[2]
    area = edge(us[0], ys[0], us[1], ys[1], us[2], ys[2])
    # The nearest surface of a closed, outward-facing mesh is always a face turned to the
    # camera, and those faces cover its silhouette: the others need not be drawn.
    if closed != 0 and area * facing_sign[v] > 0.0:
        return
    cam = cams[v]  # a struct copy: not before the face is known to be drawn
    width = cam.width
    height = cam.height
    # The pixels whose centres (px + 0.5) the triangle's box holds, a hair wider for rounding:
    # a box a pixel wider each side would test twice as many pixels for nothing.
    x0 = wp.max(int(wp.ceil(wp.min(us[0], wp.min(us[1], us[2])) - 0.5 - BOX_SLACK)), 0)
    x1 = wp.min(int(wp.floor(wp.max(us[0], wp.max(us[1], us[2])) - 0.5 + BOX_SLACK)), width - 1)
    y0 = wp.max(int(wp.ceil(wp.min(ys[0], wp.min(ys[1], ys[2])) - 0.5 - BOX_SLACK)), 0)
    y1 = wp.min(int(wp.floor(wp.max(ys[0], wp.max(ys[1], ys[2])) - 0.5 + BOX_SLACK)), height - 1)
    if wp.abs(area) < 1.0e-12:
        return
    # Closed meshes must cover every pixel inside their silhouette: accept pixel centres on edges.
    tol = -1.0e-6 * wp.abs(area)
    # Divisions hoisted out of the pixel loop: one per pixel is left.
    inv_area = 1.0 / wp.abs(area)
    sign = wp.sign(area)
    base = cam.pixel_offset
    # Each edge's value is affine along a row: where it crosses tol bounds the row's span, so only
    # the pixels between the bounds (a hair wider for rounding) are tested. Edges nearly along the
    # row would divide rounding into whole pixels: they bound nothing, and their test alone decides.
    # Coordinates from the box's corner keep the values small, so float32 rounding stays far
    # below the slack.
    ox = float(x0) + 0.5
    oy = float(y0) + 0.5
    lo0, step0, bounds0 = edge_span(us[1] - ox, ys[1] - oy, us[2] - ox, ys[2] - oy, sign, tol)
    lo1, step1, bounds1 = edge_span(us[2] - ox, ys[2] - oy, us[0] - ox, ys[0] - oy, sign, tol)
    lo2, step2, bounds2 = edge_span(us[0] - ox, ys[0] - oy, us[1] - ox, ys[1] - oy, sign, tol)
    for py in range(y0, y1 + 1):
        cy = float(py) + 0.5
        row = float(py - y0)
        first = x0
        last = x1
        first, last = clip_span(first, last, x0, lo0 + step0 * row, bounds0)
        first, last = clip_span(first, last, x0, lo1 + step1 * row, bounds1)
        first, last = clip_span(first, last, x0, lo2 + step2 * row, bounds2)
        for px in range(first, last + 1):
            cx = float(px) + 0.5
            w0 = edge(us[1], ys[1], us[2], ys[2], cx, cy) * sign
            w1 = edge(us[2], ys[2], us[0], ys[0], cx, cy) * sign
            w2 = edge(us[0], ys[0], us[1], ys[1], cx, cy) * sign
            if w0 >= tol and w1 >= tol and w2 >= tol:
                z = 1.0 / ((w0 * inv_zs[0] + w1 * inv_zs[1] + w2 * inv_zs[2]) * inv_area)
                at = base + wp.int64(py * width + px)
                if exclusive != 0:
                    if z < depth[at]:
                        depth[at] = z
                else:
                    wp.atomic_min(depth, at, z)


# Edges whose value changes less than this per pixel along a row bound no span (see above).
SPAN_SLOPE = wp.constant(0.05)
SPAN_SLACK = wp.constant(1.0e-3)


@wp.func
def edge_span(ax: float, ay: float, bx: float, by: float, sign: float, tol: float):
    """For the edge a -> b (coordinates from the first pixel centre of the box), the pixel offset
    along row 0 where its value reaches ``tol``, that offset's change per row, and which side it
    bounds: 1 from below, -1 from above, 0 none."""
    along = -(by - ay) * sign  # d value / d x
    across = (bx - ax) * sign  # d value / d y
    at_origin = edge(ax, ay, bx, by, 0.0, 0.0) * sign
    if wp.abs(along) < SPAN_SLOPE:
        return 0.0, 0.0, 0
    side = int(1)
    if along < 0.0:
        side = -1
    return (tol - at_origin) / along, -across / along, side


@wp.func
def clip_span(first: int, last: int, x0: int, crossing: float, bounds: int):
    if bounds > 0:
        first = wp.max(first, x0 + int(wp.ceil(wp.clamp(crossing - SPAN_SLACK, -1.0, 1.0e6))))
    elif bounds < 0:
        last = wp.min(last, x0 + int(wp.floor(wp.clamp(crossing + SPAN_SLACK, -1.0e6, 1.0e6))))
    return first, last


@wp.func
def image_point(cam: Camera, p: wp.vec3):
    """(u, y, depth) of world point ``p`` in the view; depth 0 when it is behind the camera or
    outside the image."""
    q = project(cam, p)
    z = q[2]
    if z <= 1.0e-9:
        return wp.vec3(0.0, 0.0, 0.0)
    u = q[0] / z
    y = q[1] / z
    if u < 0.0 or y < 0.0 or u >= float(cam.width) or y >= float(cam.height):
        return wp.vec3(0.0, 0.0, 0.0)
    return wp.vec3(u, y, z)


@wp.kernel
def vertex_colors(
    i_begin: int,
    num_views: int,
    cams: wp.array(dtype=Camera),
    depth: wp.array(dtype=wp.float32),
    images: wp.array(dtype=wp.vec3),
    vertices: wp.array(dtype=wp.vec3),
    normals: wp.array(dtype=wp.vec3),
    depth_tolerance: float,
    by_distance: int,
    gains: wp.array(dtype=wp.vec3),
    colors: wp.array(dtype=wp.vec3),
):
    """Mean of the photos where a vertex is the nearest surface and faces the camera, weighted
    by how squarely (``by_distance``: over the squared distance too, as a texel's footprint
    shrinks), each photo divided by its ``gains`` (its exposure against the others'); vertices no
    view sees take the mean over the views they project into."""
    i = wp.tid() + i_begin
    p = vertices[i]
    n = normals[i]
    acc = wp.vec3()
    weight = float(0.0)
    for v in range(num_views):
        cam = cams[v]
        # Whether the vertex faces the camera needs no memory: ask it before the depth and photo.
        facing = wp.dot(n, wp.normalize(cam.centre - p))
        if facing <= 0.05:
            continue
        q = image_point(cam, p)
        if q[2] <= 0.0:
            continue
        u = q[0]
        yy = q[1]
        z = q[2]
        w = cam.width
        h = cam.height
        base = cam.pixel_offset
        px = wp.clamp(int(u), 0, w - 1)
        py = wp.clamp(int(yy), 0, h - 1)
        near = depth[base + wp.int64(py * w + px)]
        # The nearest surface over a plus-shaped neighbourhood: vertices sit on silhouette edges.
        near = wp.min(near, depth[base + wp.int64(py * w + wp.max(px - 1, 0))])
        near = wp.min(near, depth[base + wp.int64(py * w + wp.min(px + 1, w - 1))])
        near = wp.min(near, depth[base + wp.int64(wp.max(py - 1, 0) * w + px)])
        near = wp.min(near, depth[base + wp.int64(wp.min(py + 1, h - 1) * w + px)])
        if z <= near + depth_tolerance:
            wgt = facing
            if by_distance != 0:
                wgt = facing / (z * z)
            acc = acc + wp.cw_div(sample_bilinear(images, base, w, h, u, yy), gains[v]) * wgt
            weight = weight + wgt
    if weight > 0.0:
        colors[i] = acc / weight
        return
    # Seen by no view: the mean over the views it projects into.
    fallback = wp.vec3()
    count = float(0.0)
    for v in range(num_views):
        cam = cams[v]
        q = image_point(cam, p)
        if q[2] <= 0.0:
            continue
        fallback = fallback + wp.cw_div(sample_bilinear(images, cam.pixel_offset, cam.width, cam.height, q[0], q[1]),
                                        gains[v])
        count = count + 1.0
    if count > 0.0:
        colors[i] = fallback / count
    else:
        colors[i] = wp.vec3(0.5, 0.5, 0.5)


# ---------------------------------------------------------------- silhouette

BACKGROUND = wp.constant(0)  # as viewset.BACKGROUND
OBJECT = wp.constant(255)  # as viewset.OBJECT


@wp.kernel
def silhouette_rows(
    v_begin: int,
    cams: wp.array(dtype=Camera),
    masks: wp.array(dtype=wp.uint8),
    depth: wp.array(dtype=wp.float32),
    counts: wp.array3d(dtype=wp.int32),
):
    """counts[v, row] = (intersection, union) of the drawn silhouette (finite depth) and the
    mask's object pixels along one image row; zero past the view's last row."""
    v, row = wp.tid()
    v = v + v_begin
    cam = cams[v]
    both = int(0)
    either = int(0)
    if row < cam.height:
        start = cam.pixel_offset + wp.int64(row * cam.width)
        for x in range(cam.width):
            m = int(masks[start + wp.int64(x)])
            obj = wp.where(m == OBJECT, 1, 0)
            drawn = wp.where(depth[start + wp.int64(x)] < 1.0e38, 1, 0) * wp.where(m == BACKGROUND, 1, obj)
            both += drawn * obj
            either += drawn | obj
    counts[v, row, 0] = both
    counts[v, row, 1] = either
