"""A sequence's meshes in Blender (issue 18): one object that shows each frame's mesh in turn.

`volrecon sequence` writes a mesh per frame and sequence.json; importing them makes a mesh
datablock per frame (kept with a fake user, since only the current one is on the object) and one
object whose mesh a frame-change handler swaps as the playhead moves. The handler is persistent,
so a saved file plays back when it is opened again.
"""

from __future__ import annotations

import json
from pathlib import Path

import bpy

from volrecon import mesh as volrecon_mesh
from volrecon.errors import InputError

from . import scene_io

SEQUENCE_KEY = "volrecon_sequence"  # on the object: JSON {"start", "frames", "meshes"}


def import_sequence(scene, folder, *, name: str | None = None, start_frame: int | None = None):
    """One object playing the finished frames of a `volrecon sequence` output ``folder`` from
    ``start_frame`` (the scene's start by default), a frame each; the scene's range is widened to
    hold them. Raises InputError naming the file when sequence.json or a mesh cannot be read; then
    nothing is added."""
    folder = Path(folder)
    listing = folder / "sequence.json"
    try:
        doc = json.loads(listing.read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"cannot read {listing} (write it with `volrecon sequence`): {exc}") from exc
    frames = [f for f in doc.get("frames", ()) if f.get("status") in ("done", "skipped") and f.get("mesh")]
    if not frames:
        raise InputError(f"{listing} lists no finished frame")
    name = name or folder.name
    start = scene.frame_start if start_frame is None else int(start_frame)
    meshes = []
    try:
        for f in frames:
            vertices, faces, colors = volrecon_mesh.read_ply(folder / f["mesh"], colors=True)
            me = scene_io._mesh_from_arrays(f"{name}.{f['frame']}", vertices, faces, colors)
            me.use_fake_user = True
            meshes.append(me)
    except Exception:
        for me in meshes:
            bpy.data.meshes.remove(me)
        raise
    obj = scene_io._place_mesh(scene, meshes[0], name, None)
    obj[SEQUENCE_KEY] = json.dumps({"start": start, "frames": [f["frame"] for f in frames],
                                    "meshes": [me.name for me in meshes]})
    scene.frame_end = max(scene.frame_end, start + len(meshes) - 1)
    show_frame(scene)
    return obj


_LOOKED: dict = {}  # (folder, its mtime) -> whether it holds a sequence: the panel asks every redraw


def is_sequence(folder: str) -> bool:
    """Whether ``folder`` holds a sequence's frames (listed once per change of the folder)."""
    from volrecon.sequence import sequence_frames

    path = Path(bpy.path.abspath(folder)) if folder else None
    try:
        key = (str(path), path.stat().st_mtime_ns) if path is not None else None
    except OSError:
        return False
    if key is None:
        return False
    if key not in _LOOKED:
        try:
            _LOOKED[key] = len(sequence_frames(path)) > 0
        except (InputError, OSError):
            _LOOKED[key] = False
    return _LOOKED[key]


def reconstruct_frames(options, *, folder: Path, out: Path, workers: int, progress=None, cancel=None) -> dict:
    """Every frame of the sequence ``folder`` with the panel's settings (``options``, a
    scene_io.Options) on a local Dask cluster; absolute paths, no bpy (a worker thread may call
    it). Returns the sequence's listing."""
    import volrecon as vr

    return vr.reconstruct_sequence(folder, out=out, workers=workers, method=options.method,
                                   resolution=options.resolution, device=options.device,
                                   options=dict(options.method_options), progress=progress, cancel=cancel)


def run_sequence(scene, options, *, folder: str, out: str, workers: int):
    """:func:`reconstruct_frames`, then the frames imported as one playing object. Returns
    (object, the sequence's listing)."""
    out_dir = Path(bpy.path.abspath(out))
    doc = reconstruct_frames(options, folder=Path(bpy.path.abspath(folder)), out=out_dir, workers=workers)
    return import_sequence(scene, out_dir), doc


def mesh_for_frame(obj, frame: int) -> str:
    """The name of the mesh ``obj`` shows at ``frame``: the first before the start, the last after."""
    info = json.loads(obj[SEQUENCE_KEY])
    i = min(max(int(frame) - int(info["start"]), 0), len(info["meshes"]) - 1)
    return info["meshes"][i]


@bpy.app.handlers.persistent
def show_frame(scene, _depsgraph=None) -> None:
    """Put each sequence object's mesh for the scene's current frame on it."""
    for obj in scene.objects:
        if obj.type != "MESH" or SEQUENCE_KEY not in obj:
            continue
        target = bpy.data.meshes.get(mesh_for_frame(obj, scene.frame_current))
        if target is not None and obj.data != target:
            obj.data = target


def watch() -> None:
    if show_frame not in bpy.app.handlers.frame_change_post:
        bpy.app.handlers.frame_change_post.append(show_frame)


def unwatch() -> None:
    if show_frame in bpy.app.handlers.frame_change_post:
        bpy.app.handlers.frame_change_post.remove(show_frame)
