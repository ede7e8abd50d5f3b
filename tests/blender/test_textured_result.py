"""A textured result in Blender: the .glb the solver writes read back by Blender's own glTF
importer (the mesh where it was, its faces, its texture), and the add-on's object with the UV map
and a material whose packed image is the bake."""

import bpy
import numpy as np

import volrecon as vr
from addon import scene_io
from volrecon.formats import gltf
from volrecon.synthetic import make_scene

from ..conftest import HOST


def test_blenders_gltf_importer_reads_the_mesh_and_its_texture(tmp_path):
    views = make_scene("sphere", views=12, size=(160, 120), device=HOST)
    res = vr.reconstruct(views, resolution=32, device=HOST, faces=1500, texture=256)
    path = gltf.write_glb(tmp_path / "sphere.glb", res.vertices, res.faces, uvs=res.uvs, texture=res.texture)
    bpy.ops.import_scene.gltf(filepath=str(path))
    objs = [o for o in bpy.context.scene.objects if o.type == "MESH"]
    assert len(objs) == 1
    me = objs[0].data
    assert len(me.polygons) == len(res.faces)
    co = np.empty(len(me.vertices) * 3, np.float32)
    me.vertices.foreach_get("co", co)
    world = np.asarray(objs[0].matrix_world)
    co = co.reshape(-1, 3) @ world[:3, :3].T + world[:3, 3]
    # Back in Blender's Z-up world, where the solver put it.
    np.testing.assert_allclose(co.min(axis=0), res.vertices.min(axis=0), atol=1e-4)
    np.testing.assert_allclose(co.max(axis=0), res.vertices.max(axis=0), atol=1e-4)
    assert me.uv_layers, "the importer found no UVs"
    nodes = me.materials[0].node_tree.nodes
    images = [n.image for n in nodes if n.type == "TEX_IMAGE" and n.image is not None]
    assert len(images) == 1 and tuple(images[0].size) == (256, 256)
    bsdf = next(n for n in nodes if n.type == "BSDF_PRINCIPLED")
    assert bsdf.inputs["Base Color"].is_linked
    # The image's pixels are the bake's (8-bit, sRGB as stored; Blender's rows start at the bottom).
    pixels = np.empty(256 * 256 * 4, np.float32)
    images[0].pixels.foreach_get(pixels)
    pixels = pixels.reshape(256, 256, 4)[::-1, :, :3]
    assert np.abs(pixels - res.texture).max() < 1.0 / 255 + 1e-6


def test_the_addon_places_the_result_with_its_uv_map_and_packed_texture(empty_scene, tmp_path):
    views = make_scene("sphere", views=12, size=(160, 120), device=HOST)
    options = scene_io.Options(resolution=32, device=HOST, faces=1200, texture=512)
    res = scene_io.solve_views(views, options)
    assert res.report["texture"]["size"] == 512 and res.report["decimation"]["faces"] <= 1200
    obj = scene_io.place_result(empty_scene, res)
    me = obj.data
    assert len(me.polygons) == len(res.faces) and me.uv_layers.active is not None
    uv = np.empty(len(me.loops) * 2, np.float32)
    me.uv_layers.active.data.foreach_get("uv", uv)
    uv = uv.reshape(-1, 2)
    np.testing.assert_allclose(uv[:, 0], res.uvs[res.faces.ravel(), 0], atol=1e-6)
    np.testing.assert_allclose(uv[:, 1], 1 - res.uvs[res.faces.ravel(), 1], atol=1e-6)
    image = next(n.image for n in me.materials[0].node_tree.nodes if n.type == "TEX_IMAGE")
    assert tuple(image.size) == (512, 512) and image.packed_file is not None
    name = image.name
    # Saved and opened again, the file carries the image.
    path = tmp_path / "textured.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.open_mainfile(filepath=str(path))
    image = bpy.data.images[name]
    assert image.packed_file is not None and tuple(image.size) == (512, 512)
