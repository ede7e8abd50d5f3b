"""Warp helpers that several stages share: projecting through a 3x4 matrix, bilinear sampling."""

from typing import Any

import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.func
def project_row_major(proj: wp.array2d(dtype=wp.float32), v: int, p: wp.vec3):
    """(x, y, z) of point ``p`` through view ``v``'s K [R | t], stored as 12 row-major floats."""
    x = proj[v, 0] * p[0] + proj[v, 1] * p[1] + proj[v, 2] * p[2] + proj[v, 3]
    y = proj[v, 4] * p[0] + proj[v, 5] * p[1] + proj[v, 6] * p[2] + proj[v, 7]
    z = proj[v, 8] * p[0] + proj[v, 9] * p[1] + proj[v, 10] * p[2] + proj[v, 11]
    return wp.vec3(x, y, z)


@wp.func
def bilerp(c00: Any, c10: Any, c01: Any, c11: Any, ax: float, ay: float):
    return (c00 * (1.0 - ax) + c10 * ax) * (1.0 - ay) + (c01 * (1.0 - ax) + c11 * ax) * ay


@wp.func
def sample_bilinear(images: wp.array(dtype=Any), base: wp.int64, width: int, height: int, u: float, y: float):
    """Bilinear sample of one image in a flat array of images, at pixel coordinates (centres at
    +0.5), the edge pixels repeated beyond the border."""
    x = wp.clamp(u - 0.5, 0.0, float(width - 1))
    yy = wp.clamp(y - 0.5, 0.0, float(height - 1))
    x0 = int(wp.floor(x))
    y0 = int(wp.floor(yy))
    x1 = wp.min(x0 + 1, width - 1)
    y1 = wp.min(y0 + 1, height - 1)
    ax = x - float(x0)
    ay = yy - float(y0)
    c00 = images[base + wp.int64(y0 * width + x0)]
    c10 = images[base + wp.int64(y0 * width + x1)]
    c01 = images[base + wp.int64(y1 * width + x0)]
    c11 = images[base + wp.int64(y1 * width + x1)]
    return bilerp(c00, c10, c01, c11, ax, ay)


# Sums that many threads add into use 32.32 fixed point: integer additions give the same total in
# any order, so a run repeats bit for bit on a GPU (float atomics do not).
FIXED_ONE = wp.constant(4294967296.0)


@wp.func
def to_fixed(x: float):
    return wp.int64(wp.round(wp.float64(x) * wp.float64(FIXED_ONE)))


@wp.kernel
def fixed_to_float(src: wp.array(dtype=wp.int64), dst: wp.array(dtype=wp.float32)):
    t = wp.tid()
    dst[t] = wp.float32(wp.float64(src[t]) / wp.float64(FIXED_ONE))
