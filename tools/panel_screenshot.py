"""A screenshot of the add-on's sidebar panel in a real Blender window, after a real run:

    xvfb-run -a -s "-screen 0 2000x1500x24" blender --factory-startup --python tools/panel_screenshot.py \
        -- [--out docs/panel.png]

pip's bpy (what the tests use) has no window manager, so this runs a desktop Blender under a
virtual X display (Debian's packages blender and xvfb). The add-on's package is loaded as a
plain add-on from this checkout, and the solver's dependencies from the project's .venv (the
same Python minor version). The Suzanne sample scene's cameras are rendered with Cycles, the
operator reconstructs it (Space Carving at 96^3, 20k faces, a 1k texture), and the 3D view's
sidebar is captured with the Reconstruct tab showing: the other sidebar tabs' Python panels are
taken out and no object is left active (the Item tab's C panels then hide), since Blender's API
before 4.2 cannot choose the active tab. The screen is wide enough that the splash, centred,
stays clear of the sidebar.
"""

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SITE = next((ROOT / ".venv" / "lib").glob("python3.*/site-packages"))
sys.path[:0] = [str(ROOT), str(ROOT / "native"), str(SITE)]

import bpy  # noqa: E402
import numpy as np  # noqa: E402

import addon  # noqa: E402
from sample_scenes import scenes  # noqa: E402
from tools.panel_picture import reconstruct_sample  # noqa: E402

ARGS = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else []
OUT = Path(ARGS[ARGS.index("--out") + 1]) if "--out" in ARGS else ROOT / "docs" / "panel.png"


def _view3d():
    for window in bpy.context.window_manager.windows:
        for area in window.screen.areas:
            if area.type == "VIEW_3D":
                return window, area
    raise RuntimeError("no 3D view in the window")


def _clear_in_place() -> None:
    """The sample scene's clearing without reloading the startup file, which would replace the
    window this script draws into."""
    for collection in (bpy.data.objects, bpy.data.meshes, bpy.data.cameras, bpy.data.lights, bpy.data.materials):
        for block in list(collection):
            collection.remove(block)


def _only_our_tab() -> None:
    """Takes out the 3D view sidebar's Python panels that are not the add-on's."""
    ours = {cls.bl_idname for cls in addon.panels.CLASSES}
    for cls in list(bpy.types.Panel.__subclasses__()):
        if (getattr(cls, "bl_space_type", "") == "VIEW_3D" and getattr(cls, "bl_region_type", "") == "UI"
                and getattr(cls, "bl_idname", cls.__name__) not in ours):
            try:
                bpy.utils.unregister_class(cls)
            except RuntimeError:
                pass  # not registered


def reconstruct() -> None:
    window, area = _view3d()
    # A timer runs without a window in its context; the scene's operators need one.
    with bpy.context.temp_override(window=window, area=area):
        reconstruct_sample()
    area.spaces.active.show_region_ui = True
    # The Item tab's panels (defined in C, they cannot be taken out) show only for an active
    # object: with none, the Reconstruct tab is the sidebar's only one.
    bpy.context.view_layer.objects.active = None
    _only_our_tab()
    for region in area.regions:
        region.tag_redraw()
    bpy.app.timers.register(capture, first_interval=2.0)


def capture():
    window, area = _view3d()
    sidebar = next(r for r in area.regions if r.type == "UI")
    with bpy.context.temp_override(window=window, area=area):
        bpy.ops.screen.screenshot_area(filepath=str(OUT))
    image = bpy.data.images.load(str(OUT))
    # The area's picture, cropped to its sidebar (pixels count from the bottom left).
    w, h = image.size
    pixels = np.array(image.pixels[:], np.float32).reshape(h, w, 4)
    x0 = sidebar.x - area.x
    crop = pixels[:, max(x0, 0):max(x0, 0) + sidebar.width]
    out = bpy.data.images.new("panel", crop.shape[1], crop.shape[0], alpha=True)
    out.pixels[:] = crop.ravel()
    out.filepath_raw, out.file_format = str(OUT), "PNG"
    out.save()
    print(f"{OUT}: the sidebar, {crop.shape[1]}x{crop.shape[0]} pixels")
    bpy.ops.wm.quit_blender()


# Blender 4.2 added command-line commands for add-ons; the panel has no use for one.
if not hasattr(bpy.utils, "register_cli_command"):
    bpy.utils.register_cli_command = lambda *args: None
addon.register()


scenes._clear = _clear_in_place
bpy.app.timers.register(reconstruct, first_interval=1.0)
