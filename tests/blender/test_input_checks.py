"""A run that says when its input is wrong, renders each camera once, and a batch CLI that reads
paths from where the user is."""

import bpy
import numpy as np

from addon import cli, render_cache, scene_io
from sample_scenes import scenes


def _renders_of(action) -> int:
    before = render_cache.renders_done
    action()
    return render_cache.renders_done - before


def _hull(scene, **kw):
    options = scene_io.Options(resolution=40, box="Reconstruction Box", **kw)
    return scene_io.reconstruct_scene(scene, options)[1]


def test_render_cameras_renders_each_camera_once(empty_scene):
    scene = scenes.build("sphere", cameras=6, size=(80, 60), samples=1)
    assert _renders_of(lambda: _hull(scene)) == 6
    assert _renders_of(lambda: _hull(scene)) == 0  # the result object and the box do not count
    assert _renders_of(lambda: bpy.ops.volrecon.auto_box()) == 0
    report = _hull(scene)
    assert report["metrics"]["silhouette_iou_min"] > 0.9
    scene.objects["GT"].location.x += 0.05  # the object moved: every view changed
    assert _renders_of(lambda: _hull(scene)) == 6
    cam = sorted((o for o in scene.objects if o.type == "CAMERA"), key=lambda o: o.name)[2]
    cam.data.lens *= 1.05  # one camera changed: only it is rendered again
    assert _renders_of(lambda: _hull(scene)) == 1
    scene.objects["GT"].data.materials[0].node_tree.nodes["Noise Texture"].inputs["Scale"].default_value = 3.0
    assert _renders_of(lambda: _hull(scene)) == 6  # a material changed what the photos show
    scene.render.resolution_percentage = 50
    assert _renders_of(lambda: _hull(scene)) == 6


def _warned(report) -> tuple[list, str]:
    suspects = report.get("suspect_views") or []
    return [s["camera"] for s in suspects], " ".join(report.get("warnings", []))


def test_a_box_off_the_object_or_too_small_ends_with_a_warning(empty_scene):
    scene = scenes.build("sphere", cameras=8, size=(96, 72), samples=1)
    box = scene.objects["Reconstruction Box"]
    cameras = {o.name for o in scene.objects if o.type == "CAMERA"}
    good = _hull(scene)
    assert "suspect_views" not in good and not good.get("warnings")
    box.location = (1.6, 0.0, 0.0)  # beside the object
    names, warning = _warned(_hull(scene))
    assert names and set(names) <= cameras and "outside the reconstruction box" in warning and "Auto Box" in warning
    assert names[0] in warning
    box.location = (0.0, 0.0, 0.0)
    box.scale = (0.15, 0.15, 0.15)  # far too small
    names, warning = _warned(_hull(scene))
    assert names and "outside the reconstruction box" in warning


def test_swapped_photos_end_with_a_warning_naming_both_cameras(tmp_path, empty_scene):
    from skimage import io

    scene = scenes.build("sphere", cameras=10, size=(96, 72), samples=1)
    scene.objects["GT"].scale = (1.0, 0.45, 0.8)  # not round: each view's silhouette differs
    bpy.context.view_layer.update()
    rendered = scene_io.gather_views(scene, scene_io.Options(box="Reconstruction Box"))
    swap = {2: 6, 6: 2}
    for i, name in enumerate(rendered.names):
        j = swap.get(i, i)
        rgba = np.dstack([rendered.images[j], rendered.masks[j] / 255.0])
        path = tmp_path / f"photo{i}.png"
        io.imsave(path, np.round(rgba * 255).astype(np.uint8), check_contrast=False)
        cam = scene.objects[name]
        cam.data.background_images.new().image = bpy.data.images.load(str(path))
    names, warning = _warned(_hull(scene, source="BACKGROUND", mask_mode="ALPHA"))
    assert set(names) == {rendered.names[2], rendered.names[6]}, warning
    assert "swap" in warning


def test_the_batch_cli_reads_paths_where_the_user_is_and_exits_3_on_a_suspect_result(tmp_path, empty_scene,
                                                                                       monkeypatch, capsys):
    scene = scenes.build("sphere", cameras=6, size=(64, 48), samples=1)
    scene.objects["Reconstruction Box"].location = (1.6, 0.0, 0.0)
    scene.volrecon.box = scene.objects["Reconstruction Box"]
    scene.volrecon.resolution = 32
    blend = tmp_path / "junk.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend), copy=True)
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    assert cli.run(["../junk.blend", "--report", "r.json"]) == cli.EXIT_SUSPECT_VIEWS
    assert (work / "r.json").is_file()
    assert "outside the reconstruction box" in capsys.readouterr().err
    assert cli.run(["missing.blend"]) == 2
    err = capsys.readouterr().err
    assert "does not exist" in err and str(work / "missing.blend") in err and "Traceback" not in err
    (work / "broken.blend").write_bytes(b"not a blend file")
    assert cli.run(["broken.blend"]) == 2
    assert "cannot open" in capsys.readouterr().err
