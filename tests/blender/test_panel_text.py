"""The panel explains itself: every setting and every menu entry has a tooltip of one line, the
masks' settings say their units, the Method menu says when to use each method, no option's
entry reads as a method's name, and the mask preview is there whatever the views' source."""

import bpy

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
