"""A COLMAP text model written from a synthetic scene: imported as Blender cameras with their
photos as backgrounds, it gives back the same cameras and reconstructs."""

import bpy
from mathutils import Matrix
import numpy as np
import pytest

import volrecon as vr
from addon import cli, scene_io
from volrecon.formats import save_colmap
from volrecon.synthetic import make_scene

from ..conftest import HOST


def _project(K, E, points):
    cam = points @ E[:3, :3].T + E[:3, 3]
    px = cam @ np.asarray(K).T
    return px[:, :2] / px[:, 2:3]


@pytest.fixture
def cup_model(tmp_path):
    views = make_scene("cup", views=12, size=(320, 240), device=HOST)
    folder = tmp_path / "Modèle COLMAP"
    save_colmap(views, folder)
    return views, folder


def test_colmap_model_round_trips_through_blender_cameras(cup_model, empty_scene):
    views, folder = cup_model
    scene = empty_scene
    cams = scene_io.import_camera_model(scene, folder)
    assert [c.name for c in cams] == [n for n in views.names]
    bpy.context.view_layer.update()
    corners = views.box_corners()
    rng = np.random.default_rng(0)
    points = np.concatenate([corners, corners.min(0) + rng.random((500, 3)) * (corners.max(0) - corners.min(0))])
    worst = 0.0
    for i, cam in enumerate(cams):
        K, E, size = scene_io.camera_model(scene, cam)
        assert size == tuple(views.image_sizes[i])
        worst = max(worst, np.abs(_project(K, E, points) - _project(views.K[i], views.world_to_cam[i], points)).max())
    print(f"COLMAP -> Blender cameras -> volrecon, 12 cameras 320x240: worst reprojection difference {worst:.2e} px")
    assert worst < 0.01
    # Reconstruct from the imported cameras: photos from their backgrounds, masks beside them.
    opts = scene_io.Options(source="BACKGROUND", mask_mode="MASK_FILE", resolution=64, device=HOST)
    from_blender = scene_io.gather_views(scene, opts, bbox=views.box_to_world)
    for i in (0, 7):
        np.testing.assert_array_equal(from_blender.masks[i], views.masks[i])
        np.testing.assert_allclose(from_blender.images[i], views.images[i], atol=0.5 / 255 + 1e-6)
    blender_result = scene_io.solve_views(from_blender, opts)
    direct = vr.reconstruct(views, resolution=64, device=HOST)
    a, b = blender_result.occupancy, direct.occupancy
    iou = (a & b).sum() / (a | b).sum()
    print(f"  hull from the imported cameras vs from the model: occupancy IoU {iou:.4f}, silhouette IoU min "
          f"{blender_result.report['metrics']['silhouette_iou_min']:.4f}")
    assert iou >= 0.995 and blender_result.report["metrics"]["silhouette_iou_min"] >= 0.95


def test_colmap_import_from_the_command_line(cup_model, empty_scene, tmp_path, capsys):
    views, folder = cup_model
    box = bpy.data.objects.new("Box", bpy.data.meshes.new("Box"))
    box.matrix_world = Matrix(views.box_to_world.tolist())
    box.data.from_pydata([(x, y, z) for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], [], [])
    empty_scene.collection.objects.link(box)
    code = cli.run(["--import-colmap", str(folder), "--source", "BACKGROUND", "--mask-mode", "MASK_FILE",
                    "--resolution", "40", "--box", "Box", "--device", HOST, "--report", str(tmp_path / "r.json")])
    assert code == 0, capsys.readouterr().err
    assert len(bpy.data.collections["COLMAP Cameras"].objects) == 12


def test_colmap_photos_of_different_sizes_are_refused(cup_model, empty_scene):
    views, folder = cup_model
    from skimage import io

    io.imsave(folder / "images" / f"{views.names[3]}.png", np.zeros((100, 80, 3), np.uint8), check_contrast=False)
    before = sorted(o.name for o in bpy.data.objects), sorted(i.name for i in bpy.data.images)
    with pytest.raises(vr.InputError, match=r"differ in size \(320x240: .*; 80x100: cup_003"):
        scene_io.import_camera_model(empty_scene, folder)
    assert (sorted(o.name for o in bpy.data.objects), sorted(i.name for i in bpy.data.images)) == before


def test_a_distorted_model_imports_undistorted_and_reconstructs(tmp_path, empty_scene):
    """A COLMAP binary model with OPENCV distortion, written by pycolmap: the imported cameras'
    backgrounds are the undistorted photos, packed, their masks as alpha; the hull from them
    matches the pinhole scene's."""
    from ..solver.test_formats import OPENCV_TERMS, _pycolmap_model, _write_photos

    views = make_scene("cup", views=10, size=(160, 120), device=HOST)
    _, names = _pycolmap_model(views, tmp_path, binary=True)
    _write_photos(tmp_path / "images", views, names, terms=OPENCV_TERMS, masks_as="masks")
    cams = scene_io.import_camera_model(empty_scene, tmp_path)
    image = cams[0].data.background_images[0].image
    assert image.packed_file is not None and image.name.endswith("(undistorted)")
    opts = scene_io.Options(source="BACKGROUND", mask_mode="ALPHA", resolution=48, device=HOST)
    imported = scene_io.gather_views(empty_scene, opts, bbox=views.box_to_world)
    for a, b in zip(imported.masks, views.masks):
        known = (a != 128) & (b != 128)
        assert np.mean((a != b)[known]) < 0.02
    result = scene_io.solve_views(imported, opts)
    assert result.report["metrics"]["silhouette_iou_min"] > 0.9
