"""What several stages share: the one camera struct every kernel reads a view through, projecting
through it, bilinear sampling, and fixed-point sums."""

from typing import Any

import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.struct
class Camera:
    """One view on the device: every stage reads the views through an array of these, uploaded
    once per view set (``volrecon.resident``); a stage's own per-view data sits beside it."""

    proj: wp.mat44  # rows 0-2: K [R | t]; row 3 (0, 0, 0, 1)
    rays: wp.mat33  # R^T K^-1: world direction of pixel (u, y) per unit depth
    centre: wp.vec3  # in world coordinates
    focal: float  # sqrt(fx fy), pixels
    width: int
    height: int
    pixel_offset: wp.int64  # the view's first pixel in the flat per-pixel arrays (masks, photos, depth)


@wp.func
def project(cam: Camera, p: wp.vec3):
    """(x, y, z) of world point ``p`` through the view's K [R | t]: pixel (x / z, y / z)."""
    m = cam.proj
    x = m[0, 0] * p[0] + m[0, 1] * p[1] + m[0, 2] * p[2] + m[0, 3]
    y = m[1, 0] * p[0] + m[1, 1] * p[1] + m[1, 2] * p[2] + m[1, 3]
    z = m[2, 0] * p[0] + m[2, 1] * p[1] + m[2, 2] * p[2] + m[2, 3]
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
