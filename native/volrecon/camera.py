"""Blender's perspective camera as pixel intrinsics and OpenCV extrinsics (plain numbers, no bpy).

Blender's film: the sensor's fitted side spans the image's fitted side; ``shift`` is in units of
that side; pixel aspect scales the other side; the resolution percentage scales pixels only.
"""

from __future__ import annotations

import numpy as np

from .errors import InputError

# Blender's camera looks down -Z with +Y up; OpenCV's looks down +Z with +Y down.
BLENDER_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])


def render_size(resolution_x: int, resolution_y: int, percentage: int) -> tuple[int, int]:
    """Pixels Blender renders at a resolution percentage."""
    return int(resolution_x * percentage / 100), int(resolution_y * percentage / 100)


def intrinsics_from_blender(*, lens: float, sensor_width: float, sensor_height: float, sensor_fit: str,
                            shift_x: float, shift_y: float, resolution_x: int, resolution_y: int,
                            percentage: int = 100, pixel_aspect_x: float = 1.0, pixel_aspect_y: float = 1.0,
                            camera_type: str = "PERSP", name: str = "camera") -> tuple[np.ndarray, tuple[int, int]]:
    """K (3x3, pixels) and the rendered (width, height) of a Blender camera.

    Raises
    ------
    InputError
        For orthographic and panoramic cameras, or non-positive lens, sensor or resolution.
    """
    if camera_type != "PERSP":
        kind = {"ORTHO": "orthographic", "PANO": "panoramic"}.get(camera_type, camera_type)
        raise InputError(f"camera {name!r} is {kind}: only perspective cameras can be used; "
                         f"set its Lens > Type to Perspective or leave it out")
    if lens <= 0 or sensor_width <= 0 or sensor_height <= 0:
        raise InputError(f"camera {name!r}: lens and sensor sizes must be positive")
    w, h = render_size(resolution_x, resolution_y, percentage)
    if w <= 0 or h <= 0:
        raise InputError(f"camera {name!r}: the render size is {w}x{h} pixels")
    if pixel_aspect_x <= 0 or pixel_aspect_y <= 0:
        raise InputError(f"camera {name!r}: pixel aspect must be positive")
    fit = sensor_fit
    if fit == "AUTO":
        fit = "HORIZONTAL" if pixel_aspect_x * w >= pixel_aspect_y * h else "VERTICAL"
        sensor = sensor_width
    else:
        sensor = sensor_width if fit == "HORIZONTAL" else sensor_height
    aspect = pixel_aspect_y / pixel_aspect_x
    view = w if fit == "HORIZONTAL" else aspect * h
    fx = lens / sensor * view
    fy = fx / aspect
    cx = w / 2.0 - shift_x * view
    cy = h / 2.0 + shift_y * view / aspect
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return K, (w, h)


def world_to_cam_from_blender(matrix_world) -> np.ndarray:
    """OpenCV world_to_cam of a camera object's ``matrix_world`` (its scale is ignored)."""
    M = np.array(matrix_world, dtype=np.float64).reshape(4, 4)
    R = M[:3, :3]
    scale = np.linalg.norm(R, axis=0)
    if np.any(scale <= 0):
        raise InputError("a camera has zero scale")
    rigid = np.eye(4)
    rigid[:3, :3] = R / scale
    rigid[:3, 3] = M[:3, 3]
    return BLENDER_TO_OPENCV @ np.linalg.inv(rigid)


def blender_from_intrinsics(K: np.ndarray, size: tuple[int, int], *, sensor_width: float = 36.0) -> dict:
    """Camera and render settings that reproduce K at ``size`` (horizontal sensor fit)."""
    w, h = size
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    return {"lens": fx * sensor_width / w, "sensor_width": sensor_width, "sensor_fit": "HORIZONTAL",
            "shift_x": (w / 2.0 - cx) / w, "shift_y": (cy - h / 2.0) * (fx / fy) / w,
            # Blender keeps both pixel aspects >= 1.
            "pixel_aspect_x": max(fy / fx, 1.0), "pixel_aspect_y": max(fx / fy, 1.0),
            "resolution_x": int(w), "resolution_y": int(h)}


def matrix_world_from_opencv(world_to_cam: np.ndarray) -> np.ndarray:
    """A camera object's ``matrix_world`` for OpenCV extrinsics."""
    return np.linalg.inv(BLENDER_TO_OPENCV @ np.asarray(world_to_cam, np.float64))
