"""Blender camera -> K, world_to_cam, checked against bpy_extras' projection."""

import bpy
import numpy as np
import pytest
from bpy_extras.object_utils import world_to_camera_view
from mathutils import Euler, Vector

import volrecon as vr
from addon import scene_io


def _random_camera(scene, rng):
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    scene.collection.objects.link(cam)
    d, r = cam.data, scene.render
    d.lens = rng.uniform(15, 120)
    d.sensor_width = rng.uniform(10, 40)
    d.sensor_height = rng.uniform(10, 40)
    d.sensor_fit = rng.choice(["AUTO", "HORIZONTAL", "VERTICAL"])
    d.shift_x, d.shift_y = rng.uniform(-0.3, 0.3, 2)
    # Multiples of 4 scale to whole pixels at every percentage used. Where they do not (499 px at
    # 50%), Blender renders the rounded size, which K follows, while world_to_camera_view keeps the
    # unrounded aspect; the two then differ by up to a pixel, and the render is what counts.
    r.resolution_x, r.resolution_y = 4 * int(rng.integers(50, 300)), 4 * int(rng.integers(50, 300))
    r.resolution_percentage = int(rng.choice([25, 50, 100, 150]))
    r.pixel_aspect_x, r.pixel_aspect_y = rng.uniform(1, 2, 2)
    cam.location = rng.uniform(-5, 5, 3)
    cam.rotation_euler = Euler(rng.uniform(-np.pi, np.pi, 3))
    cam.scale = rng.uniform(0.5, 2, 3)
    bpy.context.view_layer.update()
    return cam


def test_projection_matches_world_to_camera_view(empty_scene):
    rng = np.random.default_rng(7)
    worst, counted = 0.0, 0
    for trial in range(60):
        cam = _random_camera(empty_scene, rng)
        K, E, (w, h) = scene_io.camera_model(empty_scene, cam)
        R = np.array(cam.matrix_world.normalized().to_3x3())
        centre = np.array(cam.matrix_world.translation)
        forward = -R[:, 2]
        for _ in range(20):
            p = centre + forward * rng.uniform(1, 20) + rng.normal(0, 0.6, 3)
            ndc = world_to_camera_view(empty_scene, cam, Vector(p))
            # mathutils works in float32: far outside the frame its own rounding exceeds 0.01 px.
            if ndc.z <= 0 or not (0 <= ndc.x <= 1 and 0 <= ndc.y <= 1):
                continue
            counted += 1
            ref = np.array([ndc.x * w, (1 - ndc.y) * h])
            q = K @ (E[:3, :3] @ p + E[:3, 3])
            worst = max(worst, np.abs(q[:2] / q[2] - ref).max())
        bpy.data.objects.remove(cam)
    assert counted > 300 and worst < 0.01, (counted, worst)


@pytest.mark.parametrize("kind", ["ORTHO", "PANO"])
def test_orthographic_and_panoramic_are_refused(empty_scene, kind):
    cam = bpy.data.objects.new("Odd", bpy.data.cameras.new("Odd"))
    cam.data.type = kind
    empty_scene.collection.objects.link(cam)
    with pytest.raises(vr.InputError, match="'Odd' is (orthographic|panoramic)"):
        scene_io.camera_model(empty_scene, cam)
