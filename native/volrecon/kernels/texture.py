"""Warp kernels of the texture bake, grouped by stage.

texels: each face's triangle drawn into the atlas (its UVs in texels): every texel whose centre
        lies in it gets the face's 3D point there (barycentric) and the face's normal. The atlas's
        charts do not overlap, so a texel belongs to one face (or to two along a shared edge:
        either gives the same point).
The texels' colours then come from the views as the vertices' do (raster.vertex_colors), their
weight the viewing angle over the squared distance.
"""

import warp as wp

wp.set_module_options({"enable_backward": False})

# A texel centre this far outside a triangle (in barycentric terms) still counts as in it, so that
# the edges between faces of one chart leave no texel out.
EDGE_SLACK = wp.constant(1.0e-4)


@wp.kernel
def texel_points(f_begin: int, vertices: wp.array(dtype=wp.vec3), uvs: wp.array(dtype=wp.vec2),
                 faces: wp.array2d(dtype=wp.int32), size: int, points: wp.array(dtype=wp.vec3),
                 normals: wp.array(dtype=wp.vec3), face_of: wp.array(dtype=wp.int32)):
    f = wp.tid() + f_begin
    ia = faces[f, 0]
    ib = faces[f, 1]
    ic = faces[f, 2]
    s = float(size)
    a = uvs[ia] * s
    b = uvs[ib] * s
    c = uvs[ic] * s
    area = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
    if wp.abs(area) < 1.0e-12:
        return
    pa = vertices[ia]
    pb = vertices[ib]
    pc = vertices[ic]
    n = wp.cross(pb - pa, pc - pa)
    if wp.length(n) > 0.0:
        n = wp.normalize(n)
    x0 = wp.max(int(wp.floor(wp.min(a[0], wp.min(b[0], c[0])) - 0.5)), 0)
    x1 = wp.min(int(wp.ceil(wp.max(a[0], wp.max(b[0], c[0])) - 0.5)), size - 1)
    y0 = wp.max(int(wp.floor(wp.min(a[1], wp.min(b[1], c[1])) - 0.5)), 0)
    y1 = wp.min(int(wp.ceil(wp.max(a[1], wp.max(b[1], c[1])) - 0.5)), size - 1)
    for y in range(y0, y1 + 1):
        for x in range(x0, x1 + 1):
            px = float(x) + 0.5
            py = float(y) + 0.5
            # Barycentric weights of the texel centre.
            wb = ((px - a[0]) * (c[1] - a[1]) - (py - a[1]) * (c[0] - a[0])) / area
            wc = ((b[0] - a[0]) * (py - a[1]) - (b[1] - a[1]) * (px - a[0])) / area
            wa = 1.0 - wb - wc
            if wa >= -EDGE_SLACK and wb >= -EDGE_SLACK and wc >= -EDGE_SLACK:
                t = y * size + x
                points[t] = pa * wa + pb * wb + pc * wc
                normals[t] = n
                face_of[t] = f
