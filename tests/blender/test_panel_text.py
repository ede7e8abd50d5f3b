"""The panel explains itself: every setting and every menu entry has a tooltip of one line, the
masks' settings say their units, the Method menu says when to use each method, no option's
entry reads as a method's name, and the mask preview is there whatever the views' source."""

import json

import bpy
import pytest

from addon import properties

from .conftest import panel_rows


def _settings_properties():
    s = bpy.context.scene.volrecon
    return [p for p in s.bl_rna.properties if p.identifier not in ("rna_type", "name")]


def test_every_setting_and_menu_entry_has_a_one_line_tooltip():
    missing = []
    for p in _settings_properties():
        if not p.description.strip() or "\n" in p.description:
            missing.append(p.identifier)
        if p.type == "ENUM":
            missing += [f"{p.identifier}:{i.identifier}" for i in p.enum_items
                        if not i.description.strip() or "\n" in i.description]
    assert not missing, missing


def test_the_mask_settings_say_their_units():
    props = bpy.context.scene.volrecon.bl_rna.properties
    assert "0 black, 1 white" in props["threshold"].description
    assert "pixels" in props["dilate"].description and props["dilate"].subtype == "PIXEL"


def test_the_method_menu_says_when_to_use_each_and_no_option_reads_as_a_method():
    items = bpy.context.scene.volrecon.bl_rna.properties["method"].enum_items
    for item in items:
        assert item.description == properties.WHEN_TO_USE[item.identifier]
    method_labels = {item.name for item in items}
    for p in _settings_properties():
        if p.type == "ENUM" and p.identifier != "method":
            clash = method_labels & {i.name for i in p.enum_items}
            assert not clash, (p.identifier, clash)


def test_the_mask_preview_is_offered_for_every_source(empty_scene):
    for source in ("RENDER", "FOLDER", "BACKGROUND", "FOOTAGE"):
        empty_scene.volrecon.source = source
        assert "volrecon.preview_mask" in panel_rows(empty_scene), source


def test_the_mask_preview_of_render_cameras_renders_the_active_camera(empty_scene):
    from addon import scene_io
    from sample_scenes import scenes

    scene = scenes.build("sphere", cameras=2, size=(64, 48), samples=1)
    scene.volrecon.source = "RENDER"
    assert bpy.ops.volrecon.preview_mask() == {"FINISHED"}
    image = bpy.data.images[scene_io.PREVIEW_IMAGE]
    assert tuple(image.size) == (64, 48)


def test_the_method_options_and_the_output_have_panels_of_their_own(empty_scene):
    s = empty_scene.volrecon
    s.method = "graph_cut"
    main = panel_rows(empty_scene)
    assert "graph_cut_smoothing" not in main and "faces" not in main
    options = panel_rows(empty_scene, "VOLRECON_PT_method_options")
    assert "graph_cut_smoothing" in options and "label:Graph Cut" in options
    assert panel_rows(empty_scene, "VOLRECON_PT_output") == ["faces", "texture", "keep_pieces"]


def test_presets_set_the_resolution_faces_and_texture(empty_scene):
    s = empty_scene.volrecon
    assert "volrecon.apply_preset:Draft" in panel_rows(empty_scene)
    assert bpy.ops.volrecon.apply_preset(preset="FINAL") == {"FINISHED"}
    assert (s.resolution, s.faces, s.texture) == (256, 100000, "4096")
    assert bpy.ops.volrecon.apply_preset(preset="DRAFT") == {"FINISHED"}
    assert (s.resolution, s.faces, s.texture) == (96, 20000, "0")


def test_the_result_panel_lists_the_warnings_and_the_worst_cameras_a_click_selects(empty_scene):
    from addon import operators, scene_io
    from sample_scenes import scenes

    scene = scenes.build("sphere", cameras=6, size=(64, 48), samples=1)
    s = scene.volrecon
    s.resolution, s.faces = 24, 300
    from types import SimpleNamespace

    from addon.panels import VOLRECON_PT_result

    assert not VOLRECON_PT_result.poll(SimpleNamespace(scene=scene))  # no result yet
    assert bpy.ops.volrecon.reconstruct() == {"FINISHED"}
    report = operators.report_of(s.result)
    report["warnings"] = ["a warning the user must see"]
    s.result[scene_io.REPORT_KEY] = json.dumps(report)
    rows = panel_rows(scene, "VOLRECON_PT_result")
    assert "label:a warning the user must see" in rows
    assert any(r.startswith("label:Decimated from") for r in rows)
    worst = sorted(report["metrics"]["per_view"], key=lambda v: v["silhouette_iou"])[0]["camera"]
    buttons = [r for r in rows if r.startswith("volrecon.select_camera:")]
    assert len(buttons) == 3 and buttons[0].startswith(f"volrecon.select_camera:{worst}: IoU")
    assert bpy.ops.volrecon.select_camera(camera=worst) == {"FINISHED"}
    assert bpy.context.view_layer.objects.active.name == worst and scene.camera.name == worst
    assert bpy.data.objects[worst].select_get() and not bpy.data.objects["GT"].select_get()
    with pytest.raises(RuntimeError, match="no camera named 'no such camera'"):
        bpy.ops.volrecon.select_camera(camera="no such camera")


def test_the_panel_shows_a_running_reconstruction_s_progress(empty_scene):
    from addon import operators

    assert not any(r.startswith("progress:") for r in panel_rows(empty_scene))
    operators._RUNNING = {"stage": "carve", "progress": 0.4}
    try:
        assert "progress:carve (Esc to cancel)" in panel_rows(empty_scene)
    finally:
        operators._RUNNING = None
