"""Blender scenes to reconstruct: an object, 24+ cameras around it, a light, a box; the object
itself stays as ground truth. Run ``python sample_scenes/scenes.py suzanne out.blend`` (pip bpy)."""

from __future__ import annotations

import sys

import bpy
from mathutils import Matrix

from volrecon.camera import matrix_world_from_opencv
from volrecon.synthetic import camera_ring, look_at

SCENES = ("sphere", "suzanne")


def _clear():
    bpy.ops.wm.read_homefile(use_empty=True)


def _material(name):
    mat = bpy.data.materials.new(name)
    if mat.node_tree is None:  # Blender before 5.0 (the panel's screenshot runs Debian's 3.4)
        mat.use_nodes = True
    nodes, links = mat.node_tree.nodes, mat.node_tree.links
    bsdf = nodes.get("Principled BSDF")
    noise = nodes.new("ShaderNodeTexNoise")
    noise.inputs["Scale"].default_value = 6.0
    ramp = nodes.new("ShaderNodeValToRGB")
    ramp.color_ramp.elements[0].color = (0.8, 0.25, 0.1, 1)
    ramp.color_ramp.elements[1].color = (0.1, 0.5, 0.8, 1)
    links.new(noise.outputs["Fac"], ramp.inputs["Fac"])
    links.new(ramp.outputs["Color"], bsdf.inputs["Base Color"])
    return mat


def build(name: str = "suzanne", *, cameras: int = 24, size=(320, 240), samples: int = 4):
    """A new scene named after the object, ready to reconstruct; returns the scene."""
    if name not in SCENES:
        raise ValueError(f"unknown sample scene {name!r}; choose one of {SCENES}")
    _clear()
    scene = bpy.context.scene
    scene.name = name
    if name == "sphere":
        bpy.ops.mesh.primitive_uv_sphere_add(segments=96, ring_count=48, radius=0.5)
    else:
        bpy.ops.mesh.primitive_monkey_add(size=1.0)
        bpy.ops.object.modifier_add(type="SUBSURF")
        bpy.context.object.modifiers[0].levels = 2
        bpy.ops.object.modifier_apply(modifier=bpy.context.object.modifiers[0].name)
    obj = bpy.context.object
    obj.name = "GT"
    bpy.ops.object.shade_smooth()
    obj.data.materials.append(_material("Texture"))
    bpy.ops.mesh.primitive_cube_add(size=2.0)
    box = bpy.context.object
    box.name = "Reconstruction Box"
    box.display_type = "WIRE"
    box.hide_render = True
    box.scale = (0.75, 0.75, 0.75) if name == "sphere" else (0.8, 0.7, 0.6)
    sun = bpy.data.objects.new("Sun", bpy.data.lights.new("Sun", "SUN"))
    sun.data.energy = 5.0
    sun.rotation_euler = (0.6, 0.2, 0.8)
    scene.collection.objects.link(sun)
    world = bpy.data.worlds.new("World")
    world.color = (0.6, 0.6, 0.6)
    scene.world = world
    r = scene.render
    r.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = samples
    scene.cycles.use_denoising = False
    r.resolution_x, r.resolution_y = size
    r.resolution_percentage = 100
    r.film_transparent = True
    coll = bpy.data.collections.new("Cameras")
    scene.collection.children.link(coll)
    for i, centre in enumerate(camera_ring(cameras, distance=3.2)):
        cam = bpy.data.objects.new(f"Cam{i:02d}", bpy.data.cameras.new(f"Cam{i:02d}"))
        cam.data.lens = 50.0
        cam.matrix_world = Matrix(matrix_world_from_opencv(look_at(centre)).tolist())
        coll.objects.link(cam)
    scene.camera = coll.objects[0]
    scene.volrecon.box = box
    bpy.context.view_layer.update()
    return scene


def build_tracked_shot(folder, *, frames: int = 24, size=(160, 120), samples: int = 1):
    """A tracked-video stand-in: a keyframed camera orbiting the textured Suzanne over frames
    1..``frames``, rendered to an image sequence in ``folder``, loaded back as a Movie Clip and set
    as the camera's background footage. Returns the scene, the camera and the clip."""
    from pathlib import Path

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    scene = build("suzanne", cameras=1, size=size, samples=samples)
    cam = scene.camera
    cam.name = "Tracked Camera"
    for frame, centre in enumerate(camera_ring(frames, distance=3.2), start=1):
        cam.matrix_world = Matrix(matrix_world_from_opencv(look_at(centre)).tolist())
        cam.keyframe_insert("location", frame=frame)
        cam.keyframe_insert("rotation_euler", frame=frame)
    scene.frame_start, scene.frame_end = 1, frames
    r = scene.render
    r.image_settings.file_format, r.image_settings.color_mode = "PNG", "RGBA"
    saved = r.filepath
    r.filepath = str(folder / "shot_")
    bpy.ops.render.render(animation=True, scene=scene.name)
    r.filepath = saved
    clip = bpy.data.movieclips.load(str(folder / "shot_0001.png"))
    bg = cam.data.background_images.new()
    bg.source, bg.clip = "MOVIE_CLIP", clip
    cam.data.show_background_images = True
    return scene, cam, clip


if __name__ == "__main__":
    import addon

    addon.register()
    build(sys.argv[1] if len(sys.argv) > 1 else "suzanne")
    out = sys.argv[2] if len(sys.argv) > 2 else f"{bpy.context.scene.name}.blend"
    bpy.ops.wm.save_as_mainfile(filepath=out)
    print(f"scene: {out}")
