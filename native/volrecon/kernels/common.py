"""Warp helpers that several stages share: projecting through a 3x4 matrix, bilinear weights."""

from typing import Any

from ..device import warp

wp = warp()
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
