"""Camera objects as the solver's cameras: OpenCV intrinsics and extrinsics under the scene's
render settings (the camera model itself lives in ``volrecon.camera``)."""

from __future__ import annotations

import numpy as np

import volrecon as vr
from volrecon.camera import intrinsics_from_blender, world_to_cam_from_blender


def matrix_of(m) -> np.ndarray:
    return np.array([list(row) for row in m], dtype=np.float64)


def scene_cameras(scene, *, selected_only: bool = False) -> list:
    cams = [o for o in scene.objects if o.type == "CAMERA" and (not selected_only or o.select_get())]
    if not cams:
        which = "selected cameras" if selected_only else "cameras"
        raise vr.InputError(f"the scene {scene.name!r} has no {which}: add camera objects that see the object")
    return sorted(cams, key=lambda o: o.name)


def camera_model(scene, cam) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """K, world_to_cam and the render size of one camera object under the scene's render settings."""
    d, r = cam.data, scene.render
    K, size = intrinsics_from_blender(
        lens=d.lens, sensor_width=d.sensor_width, sensor_height=d.sensor_height, sensor_fit=d.sensor_fit,
        shift_x=d.shift_x, shift_y=d.shift_y, resolution_x=r.resolution_x, resolution_y=r.resolution_y,
        percentage=r.resolution_percentage, pixel_aspect_x=r.pixel_aspect_x, pixel_aspect_y=r.pixel_aspect_y,
        camera_type=d.type, name=cam.name)
    return K, world_to_cam_from_blender(matrix_of(cam.matrix_world)), size
