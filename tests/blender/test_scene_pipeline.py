"""Scene -> views -> result mesh, the operator, and bad input that must leave the scene alone."""

import json

import bpy
from mathutils import Vector
import numpy as np
import pytest

import volrecon as vr
from addon import scene_io
from sample_scenes import scenes
from volrecon import metrics
from volrecon.grid import make_grid

from ..conftest import DINO
from .conftest import snapshot


def _mesh_arrays(obj):
    me = obj.data
    me.calc_loop_triangles()
    v = np.empty(len(me.vertices) * 3, np.float32)
    me.vertices.foreach_get("co", v)
    t = np.empty(len(me.loop_triangles) * 3, np.int32)
    me.loop_triangles.foreach_get("vertices", t)
    M = np.array(obj.matrix_world)
    v = v.reshape(-1, 3) @ M[:3, :3].T + M[:3, 3]
    return v, t.reshape(-1, 3)


def test_blender_sphere_scene_reconstructs(empty_scene):
    scene = scenes.build("sphere", cameras=24, size=(240, 180), samples=1)
    obj, report = scene_io.reconstruct_scene(scene, scene_io.Options(resolution=128, box="Reconstruction Box"))
    m = report["metrics"]
    assert report["views"] == 24 and m["silhouette_iou_min"] >= 0.98
    gv, gf = _mesh_arrays(scene.objects["GT"])
    grid = make_grid(np.array(scene.objects["Reconstruction Box"].matrix_world), 128)
    occ = metrics.occupancy_from_mesh(*_mesh_arrays(obj), grid)
    iou = metrics.occupancy_iou(occ, metrics.occupancy_from_mesh(gv, gf, grid))
    print(f"Blender sphere scene, 24 views 240x180, 128^3: silhouette IoU min {m['silhouette_iou_min']:.4f}, "
          f"IoU vs GT {iou:.4f}")
    assert iou > 0.95
    assert obj.users_collection[0].name == "Reconstructions"
    assert json.loads(obj[scene_io.REPORT_KEY])["grid"] == report["grid"]
    assert "Color" in obj.data.color_attributes


def test_running_again_replaces_only_its_own_object(empty_scene):
    scene = scenes.build("sphere", cameras=8, size=(96, 72), samples=1)
    bpy.ops.volrecon.reconstruct()
    first = scene.volrecon.result
    other = bpy.data.objects.new("UserThing", bpy.data.meshes.new("UserThing"))
    scene.collection.objects.link(other)
    scene.volrecon.resolution = 40
    assert bpy.ops.volrecon.reconstruct() == {"FINISHED"}
    assert scene.volrecon.result == first
    assert json.loads(first[scene_io.REPORT_KEY])["grid"] == [40, 40, 40]
    recon = [o for o in bpy.data.objects if o.name.startswith("Reconstruction") and o.type == "MESH"
             and o.name != "Reconstruction Box"]
    assert recon == [first] and "UserThing" in bpy.data.objects


def test_image_folder_source(tmp_path, empty_scene):
    scene = scenes.build("sphere", cameras=8, size=(96, 72), samples=1)
    views = scene_io.gather_views(scene, scene_io.Options(box="Reconstruction Box"))
    from skimage import io

    for name, img, mask in zip(views.names, views.images, views.masks):
        rgba = np.dstack([img, mask / 255.0])
        io.imsave(tmp_path / f"{name}.png", (rgba * 255).astype(np.uint8), check_contrast=False)
    opts = scene_io.Options(source="FOLDER", folder=str(tmp_path), mask_mode="ALPHA", box="Reconstruction Box",
                            resolution=48)
    folder_views = scene_io.gather_views(scene, opts)
    np.testing.assert_array_equal(folder_views.masks[2], views.masks[2])
    obj, report = scene_io.reconstruct_scene(scene, opts)
    assert report["metrics"]["silhouette_iou_min"] > 0.95


def test_image_folder_mask_files_and_threshold(tmp_path, empty_scene):
    scene = scenes.build("sphere", cameras=6, size=(96, 72), samples=1)
    views = scene_io.gather_views(scene, scene_io.Options(box="Reconstruction Box"))
    from skimage import io

    (tmp_path / "masks").mkdir()
    for name, img, mask in zip(views.names, views.images, views.masks):
        # A photo on black, its mask in masks/: both other sources must recover the same mask.
        io.imsave(tmp_path / f"{name}.png", (img * (mask[..., None] > 0) * 255).astype(np.uint8), check_contrast=False)
        io.imsave(tmp_path / "masks" / f"{name}.png", mask, check_contrast=False)
    from_files = scene_io.gather_views(scene, scene_io.Options(source="FOLDER", folder=str(tmp_path),
                                                               mask_mode="MASK_FILE", box="Reconstruction Box"))
    for a, b in zip(from_files.masks, views.masks):
        np.testing.assert_array_equal(a, b)
    thresholded = scene_io.gather_views(scene, scene_io.Options(source="FOLDER", folder=str(tmp_path), dilate=0,
                                                                mask_mode="THRESHOLD", threshold=0.02,
                                                                box="Reconstruction Box"))
    for a, b in zip(thresholded.masks, views.masks):
        # Dark shading near the rim may fall under the threshold: nearly all pixels agree.
        assert np.mean(a == b) > 0.98


def test_middlebury_import_reproduces_the_calibration(empty_scene):
    cams = scene_io.import_camera_model(empty_scene, DINO)
    assert len(cams) == 16 and cams[0].data.background_images[0].image is not None
    ref = vr.load_views(DINO)
    bpy.context.view_layer.update()
    for i, cam in enumerate(cams):
        K, E, size = scene_io.camera_model(empty_scene, cam)
        assert size == (640, 480)
        np.testing.assert_allclose(K, ref.K[i], rtol=1e-5, atol=1e-3)
        np.testing.assert_allclose(E, ref.world_to_cam[i], atol=1e-5)


# ---------------------------------------------------------------- bad input leaves the scene alone


def _run(scene, **kw):
    return scene_io.reconstruct_scene(scene, scene_io.Options(**kw))


def test_no_cameras(empty_scene):
    before = snapshot(empty_scene)
    with pytest.raises(vr.InputError, match="no cameras"):
        _run(empty_scene)
    assert snapshot(empty_scene) == before


def test_orthographic_camera_in_scene(empty_scene):
    scene = scenes.build("sphere", cameras=4, size=(64, 48), samples=1)
    scene.objects["Cam02"].data.type = "ORTHO"
    before = snapshot(scene)
    with pytest.raises(vr.InputError, match="Cam02"):
        _run(scene, box="Reconstruction Box")
    assert snapshot(scene) == before


def test_wrong_size_photo(tmp_path, empty_scene):
    scene = scenes.build("sphere", cameras=3, size=(64, 48), samples=1)
    from skimage import io

    for i in range(3):
        w = 64 if i != 1 else 50
        io.imsave(tmp_path / f"Cam{i:02d}.png", np.full((48, w, 4), 255, np.uint8), check_contrast=False)
    before = snapshot(scene)
    with pytest.raises(vr.InputError, match="Cam01.*50x48"):
        _run(scene, source="FOLDER", folder=str(tmp_path), box="Reconstruction Box")
    assert snapshot(scene) == before


def test_missing_and_unreadable_photos_name_the_camera(tmp_path, empty_scene):
    scene = scenes.build("sphere", cameras=3, size=(64, 48), samples=1)
    from skimage import io

    io.imsave(tmp_path / "Cam00.png", np.full((48, 64, 4), 255, np.uint8), check_contrast=False)
    (tmp_path / "Cam01.png").write_bytes(b"\x89PNG this is not a picture")
    before = snapshot(scene)
    with pytest.raises(vr.InputError, match="Cam01.png"):
        _run(scene, source="FOLDER", folder=str(tmp_path), box="Reconstruction Box")
    (tmp_path / "Cam01.png").unlink()
    with pytest.raises(vr.InputError, match="no photo for camera 'Cam01'"):
        _run(scene, source="FOLDER", folder=str(tmp_path), box="Reconstruction Box")
    assert snapshot(scene) == before


def test_mask_file_of_another_size_names_the_camera(tmp_path, empty_scene):
    scene = scenes.build("sphere", cameras=2, size=(64, 48), samples=1)
    from skimage import io

    for i in range(2):
        io.imsave(tmp_path / f"Cam0{i}.png", np.full((48, 64, 3), 200, np.uint8), check_contrast=False)
        io.imsave(tmp_path / f"Cam0{i}_mask.png", np.full((48 if i == 0 else 40, 64), 255, np.uint8),
                  check_contrast=False)
    with pytest.raises(vr.InputError, match="Cam01.*image is 64x48 but its mask is 64x40"):
        _run(scene, source="FOLDER", folder=str(tmp_path), mask_mode="MASK_FILE", box="Reconstruction Box")


def test_all_masks_empty(empty_scene):
    scene = scenes.build("sphere", cameras=3, size=(64, 48), samples=1)
    scene.objects["GT"].hide_render = True
    before = snapshot(scene)
    with pytest.raises(vr.InputError, match="all masks are empty"):
        _run(scene, box="Reconstruction Box")
    assert snapshot(scene) == before


def test_box_behind_every_camera_and_huge_grid(empty_scene):
    scene = scenes.build("sphere", cameras=1, size=(64, 48), samples=1)
    box = scene.objects["Reconstruction Box"]
    cam = scene.objects["Cam00"]
    box.location = cam.matrix_world.translation * 3  # beyond the camera, looking away from it
    box.scale = (0.1, 0.1, 0.1)
    before = snapshot(scene)
    with pytest.raises(vr.InputError, match="behind every camera"):
        _run(scene, box=box.name)
    box.location = (0, 0, 0)
    box.scale = (0.75, 0.75, 0.75)
    with pytest.raises(vr.InputError, match="needs a 5000x5000x5000 grid.*the largest resolution that fits visual_hull is"):
        _run(scene, box=box.name, resolution=5000)
    assert snapshot(scene)[:2] == before[:2]


def test_cancel_leaves_nothing(empty_scene):
    scene = scenes.build("sphere", cameras=4, size=(64, 48), samples=1)
    before = snapshot(scene)
    with pytest.raises(vr.Cancelled):
        scene_io.reconstruct_scene(scene, scene_io.Options(box="Reconstruction Box"), cancel=lambda: True)
    assert snapshot(scene) == before


def test_convex_from_the_panel_lands_like_the_hull(empty_scene):
    scene = scenes.build("sphere", cameras=12, size=(120, 90), samples=1)
    scene.volrecon.method = "convex"
    scene.volrecon.convex_projection = "iterative"
    scene.volrecon.resolution = 32
    assert bpy.ops.volrecon.reconstruct() == {"FINISHED"}
    obj = scene.volrecon.result
    report = json.loads(obj[scene_io.REPORT_KEY])
    assert report["method"] == "convex" and report["energy"]["projection"] == "iterative"
    assert obj.users_collection[0].name == "Reconstructions" and len(obj.data.polygons) > 100
    assert report["metrics"]["silhouette_iou_min"] > 0.85


def test_cancel_during_the_convex_optimisation_leaves_nothing(empty_scene):
    scene = scenes.build("sphere", cameras=6, size=(96, 72), samples=1)
    before = snapshot(scene)
    asked, stages = [], []

    def cancel():
        asked.append(1)
        return bool(stages) and stages[-1] == "optimize" and len(asked) > 10

    with pytest.raises(vr.Cancelled):
        scene_io.reconstruct_scene(scene, scene_io.Options(method="convex", resolution=24, box="Reconstruction Box"),
                                   cancel=cancel, progress=lambda f, s: stages.append(s))
    assert stages[-1] == "optimize" and snapshot(scene) == before


def test_space_carving_from_the_panel_lands_coloured(empty_scene):
    scene = scenes.build("sphere", cameras=12, size=(120, 90), samples=4)
    s = scene.volrecon
    s.method, s.resolution, s.space_carving_threshold, s.voxels = "space_carving", 32, 0.25, "CUBES"
    assert bpy.ops.volrecon.reconstruct() == {"FINISHED"}
    obj = s.result
    report = json.loads(obj[scene_io.REPORT_KEY])
    assert report["method"] == "space_carving" and report["carved"]["converged"]
    assert obj.users_collection[0].name == "Reconstructions" and len(obj.data.polygons) > 100
    assert report["metrics"]["silhouette_iou_min"] > 0.8
    # Material Preview shows the voxel colours: the material's base colour reads the "Color" attribute.
    assert "Color" in obj.data.color_attributes
    mat = obj.data.materials[0]
    links = [(ln.from_node.bl_idname, ln.to_socket.name) for ln in mat.node_tree.links]
    assert ("ShaderNodeVertexColor", "Base Color") in links
    assert next(n for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeVertexColor").layer_name == "Color"
    colours = np.empty(len(obj.data.vertices) * 4, np.float32)
    obj.data.color_attributes["Color"].data.foreach_get("color", colours)
    assert np.ptp(colours.reshape(-1, 4)[:, :3], axis=0).max() > 0.1  # textured, not one flat grey
    cubes = s.voxel_result
    assert cubes is not None and cubes.users_collection[0].name == "Reconstructions"
    n_cubes = len(cubes.data.vertices) // 8
    assert 0 < n_cubes <= report["carved"]["kept_voxels"] and len(cubes.data.vertices) == 8 * n_cubes
    assert len(cubes.data.polygons) == 12 * n_cubes
    assert "Color" in cubes.data.color_attributes
    # Running again replaces both objects' meshes rather than adding objects.
    assert bpy.ops.volrecon.reconstruct() == {"FINISHED"}
    assert s.result == obj and s.voxel_result == cubes


def test_graph_cut_from_the_panel_chooses_and_takes_reference_cameras(empty_scene):
    """Cameras on the upper side only: Graph Cut lays its height field from the two farthest
    cameras by itself, takes the two the user names instead, and lands its mesh like the others."""
    scene = scenes.build("sphere", cameras=16, size=(160, 120), samples=4)
    upper = [o for o in scene.objects if o.type == "CAMERA" and o.matrix_world.translation.z > 1.5]
    assert len(upper) >= 6
    for o in scene.objects:
        o.select_set(o in upper)
    s = scene.volrecon
    s.method, s.resolution, s.selected_only = "graph_cut", 40, True
    assert bpy.ops.volrecon.reconstruct() == {"FINISHED"}
    obj = s.result
    report = json.loads(obj[scene_io.REPORT_KEY])
    flow = report["flow"]
    assert report["method"] == "graph_cut" and flow["formulation"] == "height_field"
    names = [c.name for c in sorted(upper, key=lambda c: c.name)]
    auto = flow["reference_cameras"]
    assert len(set(auto)) == 2 and obj.users_collection[0].name == "Reconstructions" and len(obj.data.polygons) > 100
    s.graph_cut_reference_cameras_a, s.graph_cut_reference_cameras_b = scene.objects[names[0]], scene.objects[names[1]]
    assert bpy.ops.volrecon.reconstruct() == {"FINISHED"}
    chosen = json.loads(s.result[scene_io.REPORT_KEY])["flow"]["reference_cameras"]
    assert chosen == [0, 1] and chosen != auto and s.result == obj


def test_graph_cut_height_field_around_the_object_is_refused(empty_scene):
    scene = scenes.build("sphere", cameras=8, size=(96, 72), samples=1)
    before = snapshot(scene)
    with pytest.raises(vr.InputError, match="no plane separates"):
        _run(scene, box="Reconstruction Box", method="graph_cut", method_options={"formulation": "height_field"}, resolution=24)
    assert snapshot(scene) == before
    obj, report = scene_io.reconstruct_scene(scene, scene_io.Options(method="graph_cut", resolution=24,
                                                                     box="Reconstruction Box"))
    assert report["flow"]["formulation"] == "volumetric"


def test_camera_background_images_are_views(tmp_path, empty_scene):
    """Photos set as the cameras' background images (as photogrammetry importers do), in a folder
    whose names hold spaces and non-ASCII letters, read back exactly and reconstruct."""
    from skimage import io

    scene = scenes.build("sphere", cameras=8, size=(120, 90), samples=1)
    rendered = scene_io.gather_views(scene, scene_io.Options(box="Reconstruction Box"))
    folder = tmp_path / "prises de vue é"
    folder.mkdir()
    for i, name in enumerate(rendered.names):
        rgba = np.dstack([rendered.images[i], rendered.masks[i] / 255.0])
        path = folder / f"photo {i} ü.png"
        io.imsave(path, np.round(rgba * 255).astype(np.uint8), check_contrast=False)
        cam = scene.objects[name]
        cam.data.background_images.new().image = bpy.data.images.load(str(path))
        cam.data.show_background_images = True
    options = scene_io.Options(source="BACKGROUND", mask_mode="ALPHA", resolution=48, box="Reconstruction Box")
    views = scene_io.gather_views(scene, options)
    for i in range(len(views)):
        np.testing.assert_allclose(views.images[i], rendered.images[i], atol=0.5 / 255 + 1e-6)
        np.testing.assert_array_equal(views.masks[i], rendered.masks[i])
    obj, report = scene_io.reconstruct_scene(scene, options)
    assert report["views"] == 8 and report["metrics"]["silhouette_iou_min"] > 0.95
    cam = scene.objects[rendered.names[2]]
    cam.data.background_images.clear()
    cam.data.background_images.new().source = "MOVIE_CLIP"
    before = snapshot(scene)
    with pytest.raises(vr.InputError, match=f"camera '{cam.name}': its background is a movie clip"):
        scene_io.reconstruct_scene(scene, options)
    assert snapshot(scene) == before


def test_auto_box_makes_a_wire_cube_around_the_object(empty_scene):
    scene = scenes.build("sphere", cameras=8, size=(96, 72), samples=1)
    bpy.data.objects.remove(scene.objects["Reconstruction Box"])
    s = scene.volrecon
    s.box = None
    assert bpy.ops.volrecon.auto_box() == {"FINISHED"}
    box = s.box
    assert box is not None and box.display_type == "WIRE" and box.hide_render
    lo = np.array([min((box.matrix_world @ Vector(c))[i] for c in box.bound_box) for i in range(3)])
    hi = np.array([max((box.matrix_world @ Vector(c))[i] for c in box.bound_box) for i in range(3)])
    assert np.all(lo < -0.5) and np.all(hi > 0.5) and np.all(lo > -0.8) and np.all(hi < 0.8), (lo, hi)
    assert bpy.ops.volrecon.reconstruct() == {"FINISHED"}  # the run takes the new box
    report = json.loads(s.result[scene_io.REPORT_KEY])
    assert report["metrics"]["silhouette_iou_min"] > 0.9


def test_voxels_setting_survives_a_switch_to_every_other_method(empty_scene):
    """Space Carving with Voxels: Cubes, then each other method with the setting left on: each
    runs, and only Space Carving makes voxels."""
    scene = scenes.build("sphere", cameras=10, size=(96, 72), samples=2)
    s = scene.volrecon
    s.method, s.resolution, s.voxels = "space_carving", 24, "CUBES"
    assert bpy.ops.volrecon.reconstruct() == {"FINISHED"}
    assert s.voxel_result is not None
    cubes = s.voxel_result.name
    for method in [m for m in vr.methods() if m != "space_carving"]:
        s.method = method
        assert bpy.ops.volrecon.reconstruct() == {"FINISHED"}, method
        assert json.loads(s.result[scene_io.REPORT_KEY])["method"] == method
        assert s.voxel_result.name == cubes  # not replaced by a method that makes no voxels


def test_camera_inside_the_box_is_refused_before_any_camera_is_rendered(empty_scene, monkeypatch):
    scene = scenes.build("sphere", cameras=6, size=(64, 48), samples=1)
    box = scene.objects["Reconstruction Box"]
    box.scale = (10.0, 10.0, 10.0)
    rendered = []
    monkeypatch.setattr(bpy.ops.render, "render", lambda *a, **k: rendered.append(1) or {"FINISHED"})
    with pytest.raises(vr.InputError, match="inside the reconstruction box"):
        _run(scene, box=box.name)
    assert rendered == []
    box.scale = (0.75, 0.75, 0.75)  # and a grid too large for the method: also before any render
    with pytest.raises(vr.InputError, match="the largest resolution that fits graph_cut is"):
        _run(scene, box=box.name, method="graph_cut", resolution=4000)
    assert rendered == []


def test_panel_lists_the_registry_and_its_shown_options(empty_scene):
    from addon.properties import METHOD_ITEMS, property_name, shown_options

    assert [item[0] for item in METHOD_ITEMS] == list(vr.methods())
    s = empty_scene.volrecon
    for method, m in vr.methods().items():
        for name, default, meta in shown_options(method):
            prop = property_name(method, name)
            if meta["kind"] == "pair":
                assert hasattr(s, prop + "_a") and hasattr(s, prop + "_b")
            else:
                assert getattr(s, prop) == pytest.approx(default), prop
    s.method, s.space_carving_threshold = "space_carving", 0.3
    assert scene_io.Options.from_settings(s).method_options == {"threshold": pytest.approx(0.3), "start": "hull"}
