"""Scene data to numpy and back: cameras, renders and photos in; the result mesh out.

No numerics here: the camera model lives in ``volrecon.camera``, the solver in ``volrecon``.
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import bpy
from mathutils import Matrix, Vector
import numpy as np

import volrecon as vr
from volrecon.camera import blender_from_intrinsics, matrix_world_from_opencv
from volrecon.formats import IMAGE_SUFFIXES, mask_from_image, read_camera_model, read_image, rgb_of

from . import render_cache
from .cameras import camera_model, matrix_of, scene_cameras
from .masks import photo_mask

COLLECTION = "Reconstructions"
COLOUR_MATERIAL = "Reconstruction Colors"
REPORT_KEY = "volrecon_report"


@dataclass
class Options:
    """What a run needs from the settings, as plain values (usable outside the UI)."""

    method: str = "visual_hull"
    # The method's options by name (vr.methods()[method].Options); a pair of views as two camera names.
    method_options: dict = field(default_factory=dict)
    voxels: str = "NONE"  # methods that make voxels: also show them as POINTS or CUBES
    resolution: int = 128
    device: str = "auto"
    keep_pieces: bool = False  # keep the pieces fewer than half the views see
    faces: int = 0  # decimate the mesh to about this many faces (0: keep them all)
    texture: int = 0  # bake a texture of this many texels a side (0: vertex colours only)
    source: str = "RENDER"
    selected_only: bool = False
    folder: str = ""
    mask_mode: str = "ALPHA"
    threshold: float = 0.19
    dilate: int = 10
    key_color: tuple[float, float, float] = (0.1, 0.75, 0.15)  # CHROMA masks: the screen's colour
    key_tolerance: float = 0.08
    frame_step: int = 1  # FOOTAGE: every k-th frame of the scene's range is a view
    mask_datablock: str | None = None  # DATABLOCK masks: the Mask datablock's name
    box: str | None = None

    @classmethod
    def from_settings(cls, s) -> "Options":
        from .preferences import preferences

        from .properties import property_name, shown_options

        method_options = {}
        for name, _, meta in shown_options(s.method):
            prop = property_name(s.method, name)
            if meta["kind"] == "pair":
                a, b = getattr(s, prop + "_a"), getattr(s, prop + "_b")
                if a and b:
                    method_options[name] = (a.name, b.name)
            else:
                method_options[name] = getattr(s, prop)
        prefs = preferences()
        device = prefs.device if s.device == "auto" and prefs is not None else s.device
        return cls(method=s.method, method_options=method_options, voxels=s.voxels,
                   resolution=s.resolution, device=device, keep_pieces=s.keep_pieces,
                   faces=s.faces, texture=int(s.texture), source=s.source,
                   selected_only=s.selected_only, folder=bpy.path.abspath(s.folder), mask_mode=s.mask_mode,
                   threshold=s.threshold, dilate=s.dilate, key_color=tuple(s.key_color), key_tolerance=s.key_tolerance,
                   frame_step=s.frame_step, mask_datablock=s.mask_datablock.name if s.mask_datablock else None,
                   box=s.box.name if s.box else None)


def boxmatrix_of(scene, box_name: str | None) -> np.ndarray | tuple:
    """The box object's matrix_world (a unit cube of +-1), or the bounds of the visible meshes."""
    if box_name:
        obj = scene.objects.get(box_name)
        if obj is None:
            raise vr.InputError(f"the box object {box_name!r} is not in the scene")
        lo = np.array([min(c[i] for c in obj.bound_box) for i in range(3)])
        hi = np.array([max(c[i] for c in obj.bound_box) for i in range(3)])
        local = np.eye(4)
        local[:3, :3] = np.diag((hi - lo) / 2)
        local[:3, 3] = (hi + lo) / 2
        return matrix_of(obj.matrix_world) @ local
    pts = [(matrix_of(o.matrix_world) @ np.append(c, 1.0))[:3] for o in scene.objects
           if o.type == "MESH" and o.visible_get() and not o.hide_render for c in (tuple(v) for v in o.bound_box)]
    if not pts:
        raise vr.InputError("no box object is set and the scene has no visible mesh to bound: set Box")
    pts = np.array(pts)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    pad = 0.05 * (hi - lo).max()
    return (lo - pad, hi + pad)


def iter_rendered_views(scene, cameras):
    """Each camera's render with Cycles on the CPU (film transparent); yields (index, image, mask).

    A camera rendered before is not rendered again while it, the render settings and the scene
    are unchanged (see ``render_cache``). volrecon's own results and box are hidden from the
    renders. Every setting touched is put back afterwards, also on error or cancel.
    """
    todo = []
    state = render_cache.scene_state(scene)
    for i, cam in enumerate(cameras):
        hit = render_cache.cached(scene, cam, state)
        if hit is None:
            todo.append((i, cam))
        else:
            yield i, hit[0], hit[1]
    if not todo:
        return
    with render_cache.quiet():
        r = scene.render
        saved = dict(camera=scene.camera, engine=r.engine, film=r.film_transparent, path=r.filepath,
                     fmt=r.image_settings.file_format, mode=r.image_settings.color_mode,
                     depth=r.image_settings.color_depth)
        saved_device = scene.cycles.device if hasattr(scene, "cycles") else None
        hidden = [o for o in render_cache.own_objects(scene) if not o.hide_render]
        tmp = tempfile.mkdtemp(prefix="volrecon_")
        try:
            for o in hidden:
                o.hide_render = True
            r.engine = "CYCLES"
            scene.cycles.device = "CPU"
            r.film_transparent = True
            r.image_settings.file_format = "PNG"
            r.image_settings.color_mode = "RGBA"
            r.image_settings.color_depth = "8"
            for i, cam in todo:
                scene.camera = cam
                r.filepath = os.path.join(tmp, f"view{i:04d}.png")
                bpy.ops.render.render(write_still=True, scene=scene.name)
                render_cache.renders_done += 1
                img = read_image(r.filepath)
                os.remove(r.filepath)
                image, mask = img[..., :3], mask_from_image(img)
                render_cache.keep(scene, cam, state, image, mask)
                yield i, image, mask
        finally:
            for o in hidden:
                o.hide_render = False
            scene.camera = saved["camera"]
            r.engine, r.film_transparent, r.filepath = saved["engine"], saved["film"], saved["path"]
            r.image_settings.file_format = saved["fmt"]
            r.image_settings.color_mode = saved["mode"]
            r.image_settings.color_depth = saved["depth"]
            if saved_device is not None:
                scene.cycles.device = saved_device
            bpy.context.view_layer.update()  # the updates of the switches above are ours, not the user's
            try:
                os.rmdir(tmp)
            except OSError:
                pass


def _find_photo(folder: Path, name: str) -> Path:
    for suffix in IMAGE_SUFFIXES:
        for stem in (name, name.replace(".", "_")):
            p = folder / f"{stem}{suffix}"
            if p.exists():
                return p
    raise vr.InputError(f"no photo for camera {name!r} in {folder} (expected {name}.png or .jpg)")


def folder_view(folder: Path, cam_name: str, options: Options):
    """The photo and mask of one camera from an image folder."""
    path = _find_photo(folder, cam_name)
    img = read_image(path)
    return rgb_of(img), photo_mask(img, path, options)


def background_view(cam, options: Options):
    """The photo and mask of one camera from its first background image (sRGB-encoded, top row first)."""
    entries = list(cam.data.background_images)
    images = [b for b in entries if b.source == "IMAGE" and b.image is not None]
    if not images:
        if any(b.source == "MOVIE_CLIP" for b in entries):
            raise vr.InputError(f"camera {cam.name!r}: its background is a movie clip, which is footage: choose the "
                                "Footage view source (each frame a view) instead of Camera Backgrounds")
        raise vr.InputError(f"camera {cam.name!r} has no background image")
    image = images[0].image
    w, h = image.size
    if w == 0 or h == 0:
        raise vr.InputError(f"camera {cam.name!r}: its background image {image.name!r} has no pixels "
                            f"(missing file {image.filepath!r}?)")
    px = np.empty(w * h * 4, np.float32)
    image.pixels.foreach_get(px)
    img = px.reshape(h, w, 4)[::-1].copy()
    if image.is_float:  # float images hold linear light; photos are compared sRGB-encoded
        img[..., :3] = _linear_to_srgb(np.clip(img[..., :3], 0.0, 1.0))
    path = Path(bpy.path.abspath(image.filepath)) if image.filepath else Path(image.name)
    return rgb_of(img), photo_mask(img, path, options)


def iter_views(scene, options: Options, *, bbox=None):
    """Yield progress fractions while gathering views; the last item is the ViewSet (its box
    ``bbox`` when given, else the box object's or the visible meshes')."""
    bpy.context.view_layer.update()  # matrices of objects moved by a script are stale until then
    if options.source != "FOOTAGE":
        scene_cameras(scene, selected_only=options.selected_only)  # no cameras: say so before anything else
    box = boxmatrix_of(scene, options.box) if bbox is None else bbox
    if options.mask_mode == "DATABLOCK" and options.source != "FOOTAGE":
        raise vr.InputError("mask datablocks are drawn per frame of footage: choose the Footage view source, "
                            "or another mask source for still views")
    if options.source == "FOOTAGE":
        from . import footage

        check_before_pixels(options, footage.footage_cameras(scene, options, box))
        for step in footage.iter_footage_views(scene, options):
            if isinstance(step, float):
                yield step
        Ks, Es, images, masks, names = step
        yield vr.ViewSet(K=Ks, world_to_cam=Es, masks=masks, images=images, bbox=box, names=names)
        return
    cameras = scene_cameras(scene, selected_only=options.selected_only)
    models = [camera_model(scene, c) for c in cameras]
    check_before_pixels(options, vr.CameraSet.of([m[0] for m in models], [m[1] for m in models],
                                                 [m[2] for m in models], box, [c.name for c in cameras]))
    images, masks = [None] * len(cameras), [None] * len(cameras)
    if options.source == "RENDER":
        for i, img, mask in iter_rendered_views(scene, cameras):
            images[i], masks[i] = img, mask
            yield (i + 1) / len(cameras)
    elif options.source == "BACKGROUND":
        for i, cam in enumerate(cameras):
            images[i], masks[i] = background_view(cam, options)
            yield (i + 1) / len(cameras)
    else:
        folder = Path(options.folder)
        if not folder.is_dir():
            raise vr.InputError(f"the image folder {options.folder!r} does not exist")
        for i, cam in enumerate(cameras):
            images[i], masks[i] = folder_view(folder, cam.name, options)
            yield (i + 1) / len(cameras)
    for i, (cam, (K, E, size)) in enumerate(zip(cameras, models)):
        h, w = masks[i].shape
        if images[i].shape[:2] != (h, w):
            raise vr.InputError(f"camera {cam.name!r}: its image is {images[i].shape[1]}x{images[i].shape[0]} "
                                f"but its mask is {w}x{h}")
        if (w, h) != size:
            raise vr.InputError(f"camera {cam.name!r}: its image is {w}x{h} but the scene renders {size[0]}x{size[1]}: "
                                f"set the output resolution to the photos' size")
    yield vr.ViewSet(K=[m[0] for m in models], world_to_cam=[m[1] for m in models], masks=masks, images=images,
                     bbox=box, names=[c.name for c in cameras])


def gather_views(scene, options: Options, *, bbox=None) -> vr.ViewSet:
    *_, views = iter_views(scene, options, bbox=bbox)
    return views


PREVIEW_IMAGE = "volrecon Mask Preview"


def preview_mask(scene, options: Options):
    """The mask of the active camera's view (the footage's current frame for Footage) as an image
    datablock: the photo where the mask says object, dimmed where background, tinted where unknown."""
    if options.source == "FOOTAGE":
        from . import footage

        frame = scene.frame_current
        with footage.Footage(scene, options) as shot:
            _, _, img, mask, name = shot.view_at(frame)
    else:
        cam = scene.camera
        if cam is None or cam.type != "CAMERA":
            raise vr.InputError(f"the scene {scene.name!r} has no active camera to preview the mask of")
        name = cam.name
        if options.source == "RENDER":
            renders = iter_rendered_views(scene, [cam])
            try:
                _, img, mask = next(renders)
            finally:
                renders.close()  # puts the render settings back
        elif options.source == "BACKGROUND":
            img, mask = background_view(cam, options)
        else:
            img, mask = folder_view(Path(options.folder), cam.name, options)
    h, w = mask.shape
    m = (mask.astype(np.float32) / 255.0)[..., None]
    unknown = ((mask > 0) & (mask < 255))[..., None]
    rgb = np.where(unknown, 0.5 * img + 0.5 * np.array([1.0, 0.0, 1.0]), img * (0.2 + 0.8 * m))
    image = bpy.data.images.get(PREVIEW_IMAGE)
    if image is None or tuple(image.size) != (w, h):
        if image is not None:
            bpy.data.images.remove(image)
        image = bpy.data.images.new(PREVIEW_IMAGE, w, h, alpha=True)
    rgba = np.ones((h, w, 4), np.float32)
    rgba[..., :3] = rgb
    image.pixels.foreach_set(rgba[::-1].ravel())
    image.update()
    return image, name


AUTO_BOX_NAME = "Reconstruction Box"


def auto_box_object(scene, options: Options):
    """Find the box from a coarse visual hull of the views and show it as a wire cube the user can
    edit: the box object set in the settings, or a new one. The search starts from that object, or
    from the point the cameras look at."""
    from volrecon.formats.common import box_around_focus

    if options.box:
        region = boxmatrix_of(scene, options.box)
    else:
        cameras = scene_cameras(scene, selected_only=options.selected_only)
        region = box_around_focus(np.array([camera_model(scene, c)[1] for c in cameras]))
    lo, hi = vr.auto_box(gather_views(scene, options, bbox=region), device=options.device)
    obj = scene.objects.get(options.box) if options.box else None
    if obj is None:
        me = bpy.data.meshes.new(AUTO_BOX_NAME)
        corners = [(x, y, z) for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]
        quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
        me.from_pydata(corners, [], quads)
        obj = bpy.data.objects.new(AUTO_BOX_NAME, me)
        scene.collection.objects.link(obj)
    obj.matrix_world = Matrix.LocRotScale(Vector(((lo + hi) / 2).tolist()), None, Vector(((hi - lo) / 2).tolist()))
    obj.display_type = "WIRE"
    obj.hide_render = True
    settings = getattr(scene, "volrecon", None)
    if settings is not None:
        settings.box = obj
    return obj, (lo, hi)


def _srgb_to_linear(c: np.ndarray) -> np.ndarray:
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def _linear_to_srgb(c: np.ndarray) -> np.ndarray:
    return np.where(c <= 0.0031308, 12.92 * c, 1.055 * np.power(c, 1.0 / 2.4) - 0.055)


def _mesh_from_arrays(name: str, vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None):
    """A mesh datablock from (n, 3) vertices, (m, 3) triangles and optional sRGB vertex colours."""
    n, m = len(vertices), len(faces)
    me = bpy.data.meshes.new(name)
    me.vertices.add(n)
    me.vertices.foreach_set("co", np.ascontiguousarray(vertices, np.float32).ravel())
    me.loops.add(3 * m)
    me.loops.foreach_set("vertex_index", np.ascontiguousarray(faces, np.int32).ravel())
    me.polygons.add(m)
    me.polygons.foreach_set("loop_start", np.arange(0, 3 * m, 3, dtype=np.int32))
    if bpy.app.version < (4, 0, 0):  # each polygon's loop count too (tools/panel_screenshot.py runs 3.4)
        me.polygons.foreach_set("loop_total", np.full(m, 3, np.int32))
    if colors is not None:
        if np.shape(colors) != (n, 3):
            raise ValueError(f"colours have shape {np.shape(colors)}, the mesh {n} vertices")
        attr = me.color_attributes.new("Color", "FLOAT_COLOR", "POINT")
        rgba = np.ones((n, 4), np.float32)
        rgba[:, :3] = _srgb_to_linear(colors)
        attr.data.foreach_set("color", rgba.ravel())
        me.materials.append(_colour_material())
    me.update()
    me.validate()
    if len(me.vertices) != n or len(me.polygons) != m:
        raise RuntimeError(f"mesh lost geometry on validation: {len(me.vertices)}/{n} vertices, "
                           f"{len(me.polygons)}/{m} faces")
    return me


def _add_texture(me, result: vr.Result, name: str) -> None:
    """The result's atlas as the mesh's UV map and its texture as a material's base colour; the
    image is packed into the .blend, so the file carries it."""
    faces = np.asarray(result.faces, np.int64)
    uv = np.asarray(result.uvs, np.float32)[faces.ravel()]
    uv[:, 1] = 1.0 - uv[:, 1]  # Blender's v = 0 is the image's bottom row
    layer = me.uv_layers.new(name="UVMap")
    layer.data.foreach_set("uv", uv.ravel())
    size = result.texture.shape[0]
    image = bpy.data.images.new(f"{name} Texture", size, size, alpha=False)
    rgba = np.ones((size, size, 4), np.float32)
    rgba[..., :3] = result.texture[::-1]  # Blender's rows start at the bottom
    image.pixels.foreach_set(rgba.ravel())
    image.pack()
    mat, bsdf = _principled_material(f"{name} Texture")
    tex = mat.node_tree.nodes.new("ShaderNodeTexImage")
    tex.image = image
    mat.node_tree.links.new(tex.outputs["Color"], bsdf.inputs["Base Color"])
    me.materials.clear()
    me.materials.append(mat)


def _colour_material():
    """One shared material whose base colour is the "Color" attribute (Material Preview shows it)."""
    mat = bpy.data.materials.get(COLOUR_MATERIAL)
    if mat is not None:
        return mat
    mat, bsdf = _principled_material(COLOUR_MATERIAL)
    attr = mat.node_tree.nodes.new("ShaderNodeVertexColor")
    attr.layer_name = "Color"
    mat.node_tree.links.new(attr.outputs["Color"], bsdf.inputs["Base Color"])
    return mat


def _principled_material(name: str):
    """A new material and its Principled BSDF (node trees are on by default in Blender 5)."""
    mat = bpy.data.materials.new(name)
    if mat.node_tree is None:
        mat.use_nodes = True
    return mat, next(n for n in mat.node_tree.nodes if n.type == "BSDF_PRINCIPLED")


def _place_mesh(scene, me, name: str, previous):
    """Put ``me`` in the scene: on ``previous`` (the object a previous run made), else on a new
    object in "Reconstructions"; only that object is touched."""
    if previous is not None and previous.name in bpy.data.objects and previous.type == "MESH":
        old = previous.data
        previous.data = me
        if old.users == 0:
            bpy.data.meshes.remove(old)
        return previous
    obj = bpy.data.objects.new(name, me)
    coll = bpy.data.collections.get(COLLECTION)
    if coll is None:
        coll = bpy.data.collections.new(COLLECTION)
    if coll.name not in scene.collection.children:
        scene.collection.children.link(coll)
    coll.objects.link(obj)
    return obj


def result_to_object(scene, result: vr.Result, *, previous=None, name: str = "Reconstruction"):
    """Put the result mesh in the scene: a new object in "Reconstructions", or a new mesh for
    the object a previous run made (only that object is touched)."""
    me = _mesh_from_arrays(name, result.vertices, result.faces, result.colors)
    if result.texture is not None:
        _add_texture(me, result, name)
    obj = _place_mesh(scene, me, name, previous)
    obj[REPORT_KEY] = json.dumps(result.report)
    return obj


# The 8 corners and 12 outward triangles of a unit cube.
_CUBE_CORNERS = np.array([[x, y, z] for z in (0, 1) for y in (0, 1) for x in (0, 1)], np.float64)
_CUBE_TRIANGLES = np.array([[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4],
                            [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]], np.int32)


def voxels_to_object(scene, result: vr.Result, style: str, *, previous=None, name: str = "Reconstruction Voxels"):
    """The result's coloured surface voxels as a mesh: one vertex per voxel ("POINTS") or one
    cube per voxel ("CUBES"), for inspection beside the surface."""
    idx = np.asarray(result.surface_voxels, np.float64)
    g2w = np.asarray(result.grid_to_world)
    if style == "POINTS":
        grid_points, faces = idx + 0.5, np.zeros((0, 3), np.int32)
        colors = result.voxel_colors
    elif style == "CUBES":
        grid_points = (idx[:, None, :] + _CUBE_CORNERS[None]).reshape(-1, 3)
        faces = (_CUBE_TRIANGLES[None] + 8 * np.arange(len(idx), dtype=np.int32)[:, None, None]).reshape(-1, 3)
        colors = np.repeat(result.voxel_colors, 8, axis=0)
    else:
        raise vr.InputError(f"voxels must be NONE, POINTS or CUBES, got {style!r}")
    world = grid_points @ g2w[:3, :3].T + g2w[:3, 3]
    return _place_mesh(scene, _mesh_from_arrays(name, world, faces, colors), name, previous)


def import_cameras(scene, rows, collection: str) -> list:
    """Camera objects in ``collection`` for rows of (name, K, world_to_cam, photo path), each with
    its photo as background image; the scene's output size becomes the photos'."""
    sizes = {}
    images = []
    existing = set(bpy.data.images)
    try:
        for name, K, E, path in rows:
            try:
                img = path if isinstance(path, bpy.types.Image) else bpy.data.images.load(str(path),
                                                                                          check_existing=True)
            except RuntimeError as exc:
                raise vr.InputError(f"camera {name!r}: its photo {path} cannot be read ({exc})") from None
            images.append(img)
            sizes.setdefault(tuple(img.size), []).append(name)
        if len(sizes) > 1:
            listed = "; ".join(f"{w}x{h}: {', '.join(names[:3])}" for (w, h), names in sizes.items())
            raise vr.InputError(f"the photos differ in size ({listed}); Blender's cameras share the scene's output "
                                "size: import photos of one size")
    except vr.InputError:
        for img in set(images) - existing:  # a refused import leaves no images behind
            bpy.data.images.remove(img)
        raise
    coll = bpy.data.collections.get(collection) or bpy.data.collections.new(collection)
    if coll.name not in scene.collection.children:
        scene.collection.children.link(coll)
    cams = []
    for (name, K, E, _), img in zip(rows, images):
        w, h = img.size
        s = blender_from_intrinsics(K, (w, h))
        data = bpy.data.cameras.new(Path(name).stem)
        data.lens, data.sensor_width, data.sensor_fit = s["lens"], s["sensor_width"], s["sensor_fit"]
        data.shift_x, data.shift_y = s["shift_x"], s["shift_y"]
        data.show_background_images = True
        bg = data.background_images.new()
        bg.image = img
        bg.alpha = 1.0
        obj = bpy.data.objects.new(Path(name).stem, data)
        obj.matrix_world = Matrix(matrix_world_from_opencv(E).tolist())
        coll.objects.link(obj)
        cams.append(obj)
        scene.render.resolution_x, scene.render.resolution_y = s["resolution_x"], s["resolution_y"]
        scene.render.resolution_percentage = 100
        scene.render.pixel_aspect_x, scene.render.pixel_aspect_y = s["pixel_aspect_x"], s["pixel_aspect_y"]
    return cams


def _undistorted_image(shot, root) -> "bpy.types.Image":
    """The photo of a shot with lens distortion as the pinhole camera sees it, its mask (when
    one is found) as alpha, packed into the .blend: Blender's cameras have no distortion."""
    from volrecon.formats.distortion import undistort_view
    from volrecon.formats.images import find_mask

    img = read_image(shot.photo)
    found = shot.mask if shot.mask is not None and Path(shot.mask).is_file() else find_mask(shot.photo, root)
    if found is not None:
        mask = mask_from_image(read_image(found))
    elif img.shape[-1] == 4:
        mask = np.where(img[..., 3] >= 0.5, 255, 0).astype(np.uint8)
    else:
        mask = np.full(img.shape[:2], 255, np.uint8)
    photo, mask = undistort_view(shot.K, shot.distortion, rgb_of(img), mask)
    h, w = mask.shape
    image = bpy.data.images.new(f"{Path(shot.name).stem} (undistorted)", w, h, alpha=True)
    rgba = np.concatenate([photo, (mask.astype(np.float32) / 255.0)[..., None]], axis=-1)
    image.pixels.foreach_set(np.ascontiguousarray(rgba[::-1]).ravel())
    image.pack()
    return image


def import_camera_model(scene, path) -> list:
    """Cameras of a folder or camera file in any format volrecon reads (see
    ``volrecon.formats.FORMATS``), each with its photo as background image. Photos with lens
    distortion are undistorted (their mask, when found, as alpha) and packed into the .blend."""
    model = read_camera_model(bpy.path.abspath(str(path)))
    rows = []
    for shot in model.shots:
        photo = shot.photo if shot.distortion is None else _undistorted_image(shot, model.root)
        rows.append((shot.name, shot.K, shot.world_to_cam, photo))
    return import_cameras(scene, rows, f"{model.format.split()[0]} Cameras")


def run_options(options: Options, names):
    """The solver's Options of ``options.method``, with camera names turned into view indices."""
    m = vr.get_method(options.method)
    values = dict(options.method_options)
    for name, _, meta in m.Options.specs():
        if meta["kind"] == "pair" and values.get(name) is not None:
            indices = []
            for cam in values[name]:
                if str(cam) in names:
                    indices.append(names.index(str(cam)))
                elif str(cam).strip().isdigit():
                    indices.append(int(cam))
                else:
                    raise vr.InputError(f"{m.name} option {name}: camera {cam!r} is not among the views "
                                        f"({', '.join(names)})")
            values[name] = tuple(indices)
    return vr.method_options(m, **values)


def check_before_pixels(options: Options, cameras: vr.CameraSet):
    """Every check of the run that needs no pixel, before any camera is rendered or photo read."""
    return vr.plan_run(cameras, options.method, options.resolution, run_options(options, list(cameras.names)))


def solve_views(views: vr.ViewSet, options: Options, *, progress=None, cancel=None) -> vr.Result:
    return vr.reconstruct(views, method=options.method, resolution=options.resolution, device=options.device,
                          progress=progress, cancel=cancel, options=run_options(options, list(views.names)),
                          keep_pieces=options.keep_pieces, faces=options.faces or None,
                          texture=options.texture or None)


def place_result(scene, result: vr.Result, *, voxels: str = "NONE"):
    """The result as the scene's reconstruction object, replacing the one the last run made;
    with ``voxels`` POINTS or CUBES (Space Carving) its coloured voxels too."""
    settings = getattr(scene, "volrecon", None)
    obj = result_to_object(scene, result, previous=settings.result if settings is not None else None)
    if settings is not None:
        settings.result = obj
    if voxels != "NONE" and result.surface_voxels is not None:  # only methods that make voxels give them
        vox = voxels_to_object(scene, result, voxels,
                               previous=settings.voxel_result if settings is not None else None)
        if settings is not None:
            settings.voxel_result = vox
    return obj


def solve_scene(scene, options: Options, *, progress=None, cancel=None) -> vr.Result:
    """Scene -> views -> solver, synchronously; the scene is not changed."""
    return solve_views(gather_views(scene, options), options, progress=progress, cancel=cancel)


def reconstruct_scene(scene, options: Options, *, progress=None, cancel=None):
    """Scene -> views -> solver -> mesh object: the whole run, synchronously."""
    result = solve_scene(scene, options, progress=progress, cancel=cancel)
    return place_result(scene, result, voxels=options.voxels), result.report
