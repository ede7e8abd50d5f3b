"""Warp kernels that draw a mesh into the views: a depth buffer per view.

Its coverage is the mesh's silhouette (for silhouette IoU) and its depth says which views see a
vertex (for vertex colours).
"""

from ..device import warp

wp = warp()
wp.set_module_options({"enable_backward": False})


@wp.func
def edge(ax: float, ay: float, bx: float, by: float, px: float, py: float):
    return (bx - ax) * (py - ay) - (by - ay) * (px - ax)


@wp.kernel
def rasterize_depth(
    proj: wp.array2d(dtype=wp.float32),
    image_size: wp.array2d(dtype=wp.int32),
    depth_offset: wp.array(dtype=wp.int64),
    vertices: wp.array(dtype=wp.vec3),
    faces: wp.array2d(dtype=wp.int32),
    depth: wp.array(dtype=wp.float32),
):
    v, f = wp.tid()
    us = wp.vec3()
    ys = wp.vec3()
    zs = wp.vec3()
    for c in range(3):
        p = vertices[faces[f, c]]
        x = proj[v, 0] * p[0] + proj[v, 1] * p[1] + proj[v, 2] * p[2] + proj[v, 3]
        y = proj[v, 4] * p[0] + proj[v, 5] * p[1] + proj[v, 6] * p[2] + proj[v, 7]
        z = proj[v, 8] * p[0] + proj[v, 9] * p[1] + proj[v, 10] * p[2] + proj[v, 11]
        if z <= 1.0e-6:
            return
        us[c] = x / z
        ys[c] = y / z
        zs[c] = z
    width = image_size[v, 0]
    height = image_size[v, 1]
    x0 = wp.max(int(wp.floor(wp.min(us[0], wp.min(us[1], us[2])) - 0.5)), 0)
    x1 = wp.min(int(wp.ceil(wp.max(us[0], wp.max(us[1], us[2])) - 0.5)), width - 1)
    y0 = wp.max(int(wp.floor(wp.min(ys[0], wp.min(ys[1], ys[2])) - 0.5)), 0)
    y1 = wp.min(int(wp.ceil(wp.max(ys[0], wp.max(ys[1], ys[2])) - 0.5)), height - 1)
    area = edge(us[0], ys[0], us[1], ys[1], us[2], ys[2])
    if wp.abs(area) < 1.0e-12:
        return
    # Closed meshes must cover every pixel inside their silhouette: accept pixel centres on edges.
    tol = -1.0e-6 * wp.abs(area)
    sign = wp.sign(area)
    base = depth_offset[v]
    for py in range(y0, y1 + 1):
        cy = float(py) + 0.5
        for px in range(x0, x1 + 1):
            cx = float(px) + 0.5
            w0 = edge(us[1], ys[1], us[2], ys[2], cx, cy) * sign
            w1 = edge(us[2], ys[2], us[0], ys[0], cx, cy) * sign
            w2 = edge(us[0], ys[0], us[1], ys[1], cx, cy) * sign
            if w0 >= tol and w1 >= tol and w2 >= tol:
                inv = (w0 / zs[0] + w1 / zs[1] + w2 / zs[2]) / wp.abs(area)
                wp.atomic_min(depth, base + wp.int64(py * width + px), 1.0 / inv)
