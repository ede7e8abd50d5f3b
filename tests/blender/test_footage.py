"""Footage and rotoscoped masks: a camera that moves over the frame range, its frames in a Movie
Clip, and Mask datablocks drawn per frame."""

import bpy
import numpy as np
import pytest

import volrecon as vr
from addon import masks, scene_io
from sample_scenes import scenes
from volrecon import spline_mask
from volrecon.synthetic import camera_ring

from .conftest import snapshot

FRAMES = 24


def _tracked_shot(tmp_path, *, size=(160, 120)):
    """The sample tracked shot, its frames in a folder whose name has a space and a non-ASCII letter;
    the user stands at frame 7."""
    scene, cam, clip = scenes.build_tracked_shot(tmp_path / "Aufnahme ü", frames=FRAMES, size=size)
    scene.frame_set(7)
    return scene, cam, clip


def test_tracked_footage_reconstructs(tmp_path, empty_scene):
    scene, cam, clip = _tracked_shot(tmp_path)
    assert clip.source == "SEQUENCE" and clip.frame_duration == FRAMES
    opts = scene_io.Options(source="FOOTAGE", mask_mode="ALPHA", box="Reconstruction Box", resolution=96)
    views = scene_io.gather_views(scene, opts)
    assert len(views) == FRAMES and views.names[4] == "Tracked Camera frame 5"
    assert scene.frame_current == 7  # the user's frame is put back
    # Each view is the camera where it was at its frame, read back from the keyframes.
    ring = camera_ring(FRAMES, distance=3.2)
    for i in (0, 9, 23):
        centre = -views.world_to_cam[i][:3, :3].T @ views.world_to_cam[i][:3, 3]
        np.testing.assert_allclose(centre, ring[i], atol=1e-4)
    obj, report = scene_io.reconstruct_scene(scene, opts)
    iou = report["metrics"]["silhouette_iou_min"]
    print(f"footage: {FRAMES} frames 160x120 from a Movie Clip, 96^3 hull: silhouette IoU min {iou:.4f} "
          f"mean {report['metrics']['silhouette_iou_mean']:.4f}")
    assert iou >= 0.98
    every_third = scene_io.gather_views(scene, scene_io.Options(source="FOOTAGE", frame_step=3,
                                                                box="Reconstruction Box"))
    assert every_third.names == [f"Tracked Camera frame {f}" for f in range(1, FRAMES + 1, 3)]


def test_image_sequence_background_is_footage_too(tmp_path, empty_scene):
    """The same frames as an image sequence instead of a Movie Clip; an offset in the image user
    shifts which file each frame reads."""
    scene, cam, clip = _tracked_shot(tmp_path, size=(48, 36))
    from_clip = scene_io.gather_views(scene, scene_io.Options(source="FOOTAGE", box="Reconstruction Box"))
    sequence = bpy.data.images.load(bpy.path.abspath(clip.filepath))
    sequence.source = "SEQUENCE"
    cam.data.background_images.clear()
    bg = cam.data.background_images.new()
    bg.image = sequence
    with pytest.raises(vr.InputError, match="shows no frames"):
        scene_io.gather_views(scene, scene_io.Options(source="FOOTAGE", box="Reconstruction Box"))
    bg.image_user.frame_start, bg.image_user.frame_duration = 1, FRAMES  # what loading it in the panel sets
    from_sequence = scene_io.gather_views(scene, scene_io.Options(source="FOOTAGE", box="Reconstruction Box"))
    for i in (0, 11, 23):
        np.testing.assert_array_equal(from_sequence.masks[i], from_clip.masks[i])
        np.testing.assert_array_equal(from_sequence.images[i], from_clip.images[i])
    bg.image_user.frame_offset = 2  # frame f shows file f + 2
    bg.image_user.frame_duration = FRAMES - 2
    with pytest.raises(vr.InputError, match="frame 23 is outside the image sequence"):
        scene_io.gather_views(scene, scene_io.Options(source="FOOTAGE", box="Reconstruction Box"))
    scene.frame_end = FRAMES - 2
    shifted = scene_io.gather_views(scene, scene_io.Options(source="FOOTAGE", box="Reconstruction Box"))
    np.testing.assert_array_equal(shifted.images[0], from_clip.images[2])


def test_movie_file_footage_is_decoded_by_blender(tmp_path, empty_scene):
    """The shot rendered again to an H.264 movie: each frame Blender decodes is the frame of the
    image sequence with the same number (and not its neighbour's)."""
    scene, cam, clip = _tracked_shot(tmp_path, size=(160, 120))
    stills = scene_io.gather_views(scene, scene_io.Options(source="FOOTAGE", box="Reconstruction Box"))
    r = scene.render
    r.image_settings.media_type = "VIDEO"
    r.image_settings.file_format = "FFMPEG"
    r.ffmpeg.format, r.ffmpeg.codec, r.ffmpeg.constant_rate_factor = "MPEG4", "H264", "PERC_LOSSLESS"
    r.filepath = str(tmp_path / "Aufnahme ü" / "shot.mp4")
    bpy.ops.render.render(animation=True, scene=scene.name)
    movie = bpy.data.movieclips.load(next(str(p) for p in (tmp_path / "Aufnahme ü").glob("shot*.mp4")))
    assert movie.source == "MOVIE" and movie.frame_duration == FRAMES
    cam.data.background_images[0].clip = movie
    before = sorted(s.name for s in bpy.data.scenes), sorted(n.name for n in bpy.data.node_groups)
    opts = scene_io.Options(source="FOOTAGE", mask_mode="THRESHOLD", threshold=0.05, dilate=0, box="Reconstruction Box",
                            resolution=96)
    decoded = scene_io.gather_views(scene, opts)
    assert (sorted(s.name for s in bpy.data.scenes), sorted(n.name for n in bpy.data.node_groups)) == before
    assert scene.frame_current == 7
    for i in (0, 5, 17):
        same = np.abs(decoded.images[i] - stills.images[i]).mean()
        neighbour = np.abs(decoded.images[i] - stills.images[i + 1]).mean()
        assert same < 0.02 and same < neighbour / 3, (i, same, neighbour)
    obj, report = scene_io.reconstruct_scene(scene, opts)
    print(f"movie-file footage: {FRAMES} H.264 frames 160x120, threshold masks, hull at 96: silhouette IoU min "
          f"{report['metrics']['silhouette_iou_min']:.4f}")
    assert report["metrics"]["silhouette_iou_min"] >= 0.95


def test_distorted_footage_is_refused(tmp_path, empty_scene):
    scene, cam, clip = _tracked_shot(tmp_path, size=(32, 24))
    clip.tracking.camera.distortion_model = "POLYNOMIAL"
    clip.tracking.camera.k1 = -0.05
    before = snapshot(scene)
    with pytest.raises(vr.InputError, match=r"'shot_0001.png'.*polynomial lens distortion \(k1=-0.05\)"):
        scene_io.reconstruct_scene(scene, scene_io.Options(source="FOOTAGE", box="Reconstruction Box"))
    assert snapshot(scene) == before and scene.frame_current == 7


def test_missing_footage_frame_names_the_file(tmp_path, empty_scene):
    scene, cam, clip = _tracked_shot(tmp_path, size=(32, 24))
    scene.frame_end = FRAMES + 2
    with pytest.raises(vr.InputError, match=r"frame 25 should be .*shot_0025.png"):
        scene_io.gather_views(scene, scene_io.Options(source="FOOTAGE", box="Reconstruction Box"))
    assert scene.frame_current == 7


def test_camera_without_footage(empty_scene):
    scene = scenes.build("sphere", cameras=1, size=(32, 24), samples=1)
    with pytest.raises(vr.InputError, match="Cam00.*has no footage"):
        scene_io.gather_views(scene, scene_io.Options(source="FOOTAGE", box="Reconstruction Box"))


# ---------------------------------------------------------------- Mask datablocks


def _polygon_reference(polygon_px: np.ndarray, shape) -> np.ndarray:
    """Pixels whose centres lie inside the polygon, by the even-odd rule (plain numpy)."""
    h, w = shape
    y, x = np.mgrid[0:h, 0:w] + 0.5
    inside = np.zeros(shape, bool)
    n = len(polygon_px)
    for i in range(n):
        (x0, y0), (x1, y1) = polygon_px[i], polygon_px[(i + 1) % n]
        crosses = (y0 > y) != (y1 > y)
        at = x0 + (y - y0) * (x1 - x0) / np.where(y1 != y0, y1 - y0, 1.0)
        inside ^= crosses & (x < at)
    return inside


def _spline(layer, points, handles="straight"):
    s = layer.splines.new()
    s.points.add(len(points) - 1)
    s.use_cyclic = True
    n = len(points)
    for i, p in enumerate(s.points):
        here, prev, nxt = (np.array(points[k]) for k in (i, (i - 1) % n, (i + 1) % n))
        p.handle_type = "FREE"
        p.co = here
        # Handles a third of the way along each edge make every Bezier segment that straight edge.
        p.handle_left, p.handle_right = here + (prev - here) / 3, here + (nxt - here) / 3
    return s


def _mask_value(mask, size):
    return spline_mask.rasterize(masks.mask_layers(mask), size)


def test_mask_datablock_matches_a_polygon_fill(empty_scene):
    size = (200, 120)
    mask = bpy.data.masks.new("Roto")
    layer = mask.layers.new(name="Outline")
    star = [(0.5 + 0.35 * np.cos(a) * r, 0.5 + 0.35 * np.sin(a) * r)
            for a, r in zip(np.linspace(0, 2 * np.pi, 14, endpoint=False), [1.0, 0.45] * 7)]
    _spline(layer, star)
    ours = _mask_value(mask, size) >= 0.5
    reference = _polygon_reference(spline_mask.mask_to_pixels(np.array(star), size), size[::-1])
    iou = (ours & reference).sum() / (ours | reference).sum()
    print(f"mask datablock, 14-point star at 200x120: IoU {iou:.4f} against a numpy polygon fill")
    assert iou >= 0.99
    # A second layer that subtracts a square, then inverted: the blend and invert of each layer count.
    hole = mask.layers.new(name="Hole")
    square = [(0.45, 0.45), (0.55, 0.45), (0.55, 0.55), (0.45, 0.55)]
    _spline(hole, square)
    hole.blend = "MERGE_SUBTRACT"
    square_px = _polygon_reference(spline_mask.mask_to_pixels(np.array(square), size), size[::-1])
    ours = _mask_value(mask, size) >= 0.5
    expected = reference & ~square_px
    assert (ours & expected).sum() / (ours | expected).sum() >= 0.99
    hole.invert = True  # the inverted square removes everything outside it
    ours = _mask_value(mask, size) >= 0.5
    expected = reference & square_px
    assert (ours & expected).sum() / (ours | expected).sum() >= 0.98


def test_mask_datablock_matches_blenders_compositor(tmp_path, empty_scene):
    """Curved (automatic) handles: our rasterisation against Blender's own Mask node."""
    scene = empty_scene
    size = (160, 100)
    mask = bpy.data.masks.new("Roto")
    layer = mask.layers.new(name="Blob")
    s = layer.splines.new()
    s.points.add(3)
    s.use_cyclic = True
    for p, co in zip(s.points, [(0.2, 0.3), (0.8, 0.25), (0.75, 0.75), (0.3, 0.7)]):
        p.co, p.handle_type = co, "AUTO"
    bpy.context.view_layer.update()
    ours = masks.datablock_mask("Roto", size)
    tree = bpy.data.node_groups.new("Mask Reference", "CompositorNodeTree")
    scene.compositing_node_group = tree
    node = tree.nodes.new("CompositorNodeMask")
    node.mask = mask
    tree.interface.new_socket("Image", in_out="OUTPUT", socket_type="NodeSocketColor")
    tree.links.new(node.outputs[0], tree.nodes.new("NodeGroupOutput").inputs[0])
    r = scene.render
    r.resolution_x, r.resolution_y, r.resolution_percentage = *size, 100
    r.engine = "BLENDER_WORKBENCH"
    scene.view_settings.view_transform = "Standard"
    r.image_settings.file_format = "OPEN_EXR"
    r.filepath = str(tmp_path / "reference.exr")
    scene.camera = bpy.data.objects.new("C", bpy.data.cameras.new("C"))
    scene.collection.objects.link(scene.camera)
    bpy.ops.render.render(write_still=True, scene=scene.name)
    img = bpy.data.images.load(r.filepath)
    reference = np.array(img.pixels[:], np.float32).reshape(size[1], size[0], 4)[::-1, :, 0] >= 0.5
    ours = ours >= 128
    iou = (ours & reference).sum() / (ours | reference).sum()
    print(f"mask datablock with automatic handles at 160x100: IoU {iou:.4f} against Blender's compositor")
    assert iou >= 0.99


def test_footage_with_a_mask_datablock(tmp_path, empty_scene):
    """The rotoscoped mask replaces the frames' own alpha: a mask that covers the frame's left
    half gives the left half, at every frame."""
    scene, cam, clip = _tracked_shot(tmp_path, size=(48, 36))
    mask = bpy.data.masks.new("Left Half")
    _spline(mask.layers.new(name="L"), [(0.0, -0.5), (0.5, -0.5), (0.5, 1.5), (0.0, 1.5)])
    views = scene_io.gather_views(scene, scene_io.Options(source="FOOTAGE", mask_mode="DATABLOCK",
                                                          mask_datablock="Left Half", box="Reconstruction Box"))
    for m in views.masks:
        assert m[:, :24].min() == 255 and m[:, 24:].max() == 0
    # The preview shows the current frame's mask: the photo on the left, dimmed on the right.
    image, name = scene_io.preview_mask(scene, scene_io.Options(source="FOOTAGE", mask_mode="DATABLOCK",
                                                                mask_datablock="Left Half"))
    assert name == "Tracked Camera frame 7" and scene.frame_current == 7
    px = np.empty(48 * 36 * 4, np.float32)
    image.pixels.foreach_get(px)
    shown = px.reshape(36, 48, 4)[::-1, :, :3]
    np.testing.assert_allclose(shown[:, :24], views.images[6][:, :24], atol=1 / 255)  # a byte image
    np.testing.assert_allclose(shown[:, 24:], 0.2 * views.images[6][:, 24:], atol=1 / 255)
    with pytest.raises(vr.InputError, match="no mask datablock named 'Nope'"):
        scene_io.gather_views(scene, scene_io.Options(source="FOOTAGE", mask_mode="DATABLOCK", mask_datablock="Nope",
                                                      box="Reconstruction Box"))
    with pytest.raises(vr.InputError, match="choose the Footage view source"):
        scene_io.gather_views(scene, scene_io.Options(mask_mode="DATABLOCK", mask_datablock="Left Half",
                                                      box="Reconstruction Box"))
