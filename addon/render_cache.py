"""Renders of the scene's cameras, kept while nothing they show has changed.

A render is reused while its camera (placement and lens), the render settings and the rest of the
scene are as they were: a depsgraph handler notes any change to something a render shows (objects,
meshes, materials, lights, the world, images), leaving out volrecon's own results and box, which
renders never show. Opening another file drops every render. Without the handler (the add-on
not registered) nothing is kept.
"""

from __future__ import annotations

import hashlib
from contextlib import contextmanager

import bpy
import numpy as np
from bpy.app.handlers import persistent

# Collections and names of what volrecon itself puts in the scene (kept out of renders).
OWN_COLLECTIONS = ("Reconstructions",)
OWN_IDS = ("Reconstruction Colors", "volrecon Mask Preview", "Render Result", "Viewer Node")

_renders: dict[tuple[str, str], tuple[str, np.ndarray, np.ndarray]] = {}
_generation: dict[str, int] = {}
_watching = False
_quiet = False
renders_done = 0  # how many renders were made (not taken from here), for tests and the report


def own_objects(scene) -> set:
    """Objects volrecon made or uses as its box: left out of renders and of the change watch."""
    out = set()
    for name in OWN_COLLECTIONS:
        coll = bpy.data.collections.get(name)
        if coll is not None:
            out.update(coll.all_objects)
    settings = getattr(scene, "volrecon", None)
    if settings is not None:
        for obj in (settings.result, settings.voxel_result, settings.box):
            if obj is not None:
                out.add(obj)
    box = scene.objects.get("Reconstruction Box")
    if box is not None:
        out.add(box)
    return out


def _changes_what_renders_show(update, own_names: set) -> bool:
    """Whether one depsgraph update can change a render: not volrecon's own things, not cameras
    and render settings (each render's fingerprint holds those), and not the shading tag every
    object gets when any material is added (the material's own update says when one changes)."""
    id_ = getattr(update.id, "original", update.id)
    if id_ is None or isinstance(id_, (bpy.types.Scene, bpy.types.Camera, bpy.types.Collection)):
        return False  # collections: which objects render is in the fingerprint
    if getattr(id_, "is_embedded_data", False):
        return False  # a material's or world's node tree: its owner's update comes with it
    if isinstance(id_, bpy.types.Object):
        if id_.type == "CAMERA" or id_.name in own_names:
            return False
        return update.is_updated_transform or update.is_updated_geometry
    return id_.name not in own_names and id_.name not in OWN_IDS


@persistent
def _note_changes(scene, depsgraph):
    if _quiet:
        return
    own = own_objects(scene)
    own_names = {o.name for o in own} | {o.data.name for o in own if o.data is not None}
    if any(_changes_what_renders_show(u, own_names) for u in depsgraph.updates):
        _generation[scene.name] = _generation.get(scene.name, 0) + 1


@persistent
def _forget_all(*_):
    _renders.clear()
    _generation.clear()


def watch() -> None:
    global _watching
    if _note_changes not in bpy.app.handlers.depsgraph_update_post:
        bpy.app.handlers.depsgraph_update_post.append(_note_changes)
    if _forget_all not in bpy.app.handlers.load_post:
        bpy.app.handlers.load_post.append(_forget_all)
    _watching = True


def unwatch() -> None:
    global _watching
    for handlers, fn in ((bpy.app.handlers.depsgraph_update_post, _note_changes),
                         (bpy.app.handlers.load_post, _forget_all)):
        if fn in handlers:
            handlers.remove(fn)
    _forget_all()
    _watching = False


@contextmanager
def quiet():
    """While volrecon renders (switching the active camera, hiding its own objects), the updates
    it causes are its own; the caller flushes them before leaving."""
    global _quiet
    _quiet = True
    try:
        yield
    finally:
        _quiet = False


def scene_state(scene) -> tuple:
    """What every render of ``scene`` depends on besides its camera: the changes noted, which
    objects render, the render settings. Taken once per gathering of views."""
    r = scene.render
    own = own_objects(scene)
    shown = sorted(o.name for o in scene.objects if o.type != "CAMERA" and o not in own and not o.hide_render
                   and o.visible_get())
    return (scene.name, _generation.get(scene.name, 0), tuple(shown), r.resolution_x, r.resolution_y,
            r.resolution_percentage, r.pixel_aspect_x, r.pixel_aspect_y, scene.frame_current,
            getattr(scene.cycles, "samples", None) if hasattr(scene, "cycles") else None,
            scene.view_settings.view_transform, scene.world.name if scene.world else None)


def fingerprint(state: tuple, cam) -> str:
    """What one render of ``cam`` depends on: the scene's state and the camera's placement and lens."""
    d = cam.data
    parts = [state, tuple(tuple(row) for row in cam.matrix_world), d.type, d.lens, d.sensor_width, d.sensor_height,
             d.sensor_fit, d.shift_x, d.shift_y, d.clip_start, d.clip_end]
    return hashlib.sha1(repr(parts).encode()).hexdigest()


def cached(scene, cam, state: tuple):
    """The (image, mask) rendered for ``cam`` while nothing it shows has changed, or None."""
    if not _watching:
        return None
    hit = _renders.get((scene.name, cam.name))
    if hit is None or hit[0] != fingerprint(state, cam):
        return None
    return hit[1], hit[2]


def keep(scene, cam, state: tuple, image: np.ndarray, mask: np.ndarray) -> None:
    if _watching:
        _renders[(scene.name, cam.name)] = (fingerprint(state, cam), image, mask)
