"""Footage as views: a camera that moves over the frame range (keyframes, or the Camera Solver
constraint of a solved Movie Clip), with a Movie Clip or an image sequence as its frames, and
masks from the frames or from a Blender Mask datablock rasterised at each frame."""

from __future__ import annotations

import re
from pathlib import Path

import bpy
import numpy as np

import volrecon as vr

from .cameras import camera_model, matrix_of
from .masks import datablock_mask, photo_mask

# The coefficients of each lens-distortion model of Blender's tracking camera.
DISTORTION_COEFFICIENTS = {
    "POLYNOMIAL": ("k1", "k2", "k3"),
    "DIVISION": ("division_k1", "division_k2"),
    "NUKE": ("nuke_k1", "nuke_k2"),
    "BROWN": ("brown_k1", "brown_k2", "brown_k3", "brown_k4", "brown_p1", "brown_p2"),
}


def footage_camera(scene):
    """The camera that films the footage: the scene's active camera."""
    cam = scene.camera
    if cam is None or cam.type != "CAMERA":
        raise vr.InputError(f"the scene {scene.name!r} has no active camera to read the footage through: "
                            "set the tracked camera as the scene camera")
    return cam


def footage_of(scene, cam):
    """The camera's footage and, for an image sequence, its image user (which frame shows when):
    its background Movie Clip (or the scene's active clip) or image sequence."""
    for bg in cam.data.background_images:
        if bg.source == "MOVIE_CLIP":
            clip = scene.active_clip if bg.use_camera_clip else bg.clip
            if clip is not None:
                return clip, None
        elif bg.image is not None and bg.image.source in ("SEQUENCE", "MOVIE"):
            return bg.image, bg.image_user
    if scene.active_clip is not None:
        return scene.active_clip, None
    raise vr.InputError(f"camera {cam.name!r} has no footage: give it a Movie Clip or an image sequence as "
                        "background image, or set the scene's active clip")


def solved_clip(scene, cam):
    """The solved Movie Clip of the camera's Camera Solver constraint, if any."""
    for con in cam.constraints:
        if con.type == "CAMERA_SOLVER" and con.enabled and not con.mute:
            clip = scene.active_clip if con.use_active_clip else con.clip
            if clip is not None and clip.tracking.reconstruction.is_valid:
                return clip
    return None


def check_undistorted(footage) -> None:
    """Refuse footage whose tracking camera says the lens distorts: its frames would not fit a
    pinhole camera."""
    if not isinstance(footage, bpy.types.MovieClip):
        return
    tc = footage.tracking.camera
    names = DISTORTION_COEFFICIENTS.get(tc.distortion_model, ())
    nonzero = {n: getattr(tc, n) for n in names if abs(getattr(tc, n)) > 1e-9}
    if nonzero:
        values = ", ".join(f"{n}={v:g}" for n, v in nonzero.items())
        raise vr.InputError(
            f"footage {footage.name!r}: its tracking camera has {tc.distortion_model.lower()} lens distortion "
            f"({values}); volrecon reads undistorted frames only: render the clip undistorted to an image "
            "sequence (compositor: Movie Distortion node, Undistort) and use that, or set the coefficients to 0 "
            "if the frames are already undistorted")


def _numbered(path: Path) -> tuple[str, int, int, str]:
    """A sequence file name split into its head, number, digits and tail."""
    m = re.match(r"^(.*?)(\d+)(\D*)$", path.name)
    if m is None:
        raise vr.InputError(f"footage file {path.name!r} has no frame number in its name")
    return m.group(1), int(m.group(2)), len(m.group(2)), m.group(3)


class MovieDecoder:
    """A movie-file clip's frames as PNG files, decoded by Blender itself, one frame per call (a
    view per timer tick): a throw-away scene whose compositor shows the clip renders them into a
    temporary folder. The user's scene is not touched; :meth:`close` removes it all."""

    def __init__(self, clip):
        import tempfile

        self.clip = clip
        self._folder = tempfile.TemporaryDirectory(prefix="volrecon_frames_")
        self.scene = bpy.data.scenes.new("volrecon decode")
        self.tree = bpy.data.node_groups.new("volrecon decode", "CompositorNodeTree")
        self.camera = bpy.data.cameras.new("volrecon decode")
        self.holder = bpy.data.objects.new("volrecon decode", self.camera)
        self.scene.compositing_node_group = self.tree
        node = self.tree.nodes.new("CompositorNodeMovieClip")
        node.clip = clip
        self.tree.interface.new_socket("Image", in_out="OUTPUT", socket_type="NodeSocketColor")
        self.tree.links.new(node.outputs["Image"], self.tree.nodes.new("NodeGroupOutput").inputs[0])
        self.scene.collection.objects.link(self.holder)
        self.scene.camera = self.holder  # a render needs a camera, though nothing is rendered through it
        r = self.scene.render
        r.engine = "BLENDER_WORKBENCH"
        r.resolution_x, r.resolution_y = clip.size
        r.resolution_percentage = 100
        self.scene.view_settings.view_transform = "Standard"  # the frames' own colours, not a film look
        r.image_settings.file_format, r.image_settings.color_mode = "PNG", "RGB"

    def frame(self, frame: int) -> Path:
        path = Path(self._folder.name) / f"frame_{frame:06d}.png"
        self.scene.frame_set(frame)
        self.scene.render.filepath = str(path)
        bpy.ops.render.render(write_still=True, scene=self.scene.name)
        if not path.exists():
            raise vr.InputError(f"footage {self.clip.name!r}: Blender could not decode frame {frame} of "
                                f"{bpy.path.abspath(self.clip.filepath)}")
        return path

    def close(self) -> None:
        bpy.data.objects.remove(self.holder)
        bpy.data.cameras.remove(self.camera)
        bpy.data.scenes.remove(self.scene)
        bpy.data.node_groups.remove(self.tree)
        self._folder.cleanup()


def frame_file(footage, frame: int, image_user=None) -> Path:
    """The file that holds scene frame ``frame`` of an image-sequence clip, or of an image
    sequence shown through ``image_user``."""
    first = Path(bpy.path.abspath(footage.filepath))
    if footage.source == "MOVIE":
        raise vr.InputError(f"footage {footage.name!r} is a movie file ({first.name}) as an image; load it as a "
                            "Movie Clip instead (Movie Clip editor > Open) and set that as the camera's background")
    head, number, digits, tail = _numbered(first)
    if isinstance(footage, bpy.types.MovieClip):
        n = number + frame - footage.frame_start + footage.frame_offset
    else:  # an image sequence: its files carry the image frame's own number, as Blender counts it
        start, offset, duration = ((image_user.frame_start, image_user.frame_offset, image_user.frame_duration)
                                   if image_user is not None else (1, 0, 0))
        if duration < 1:
            raise vr.InputError(f"footage {footage.name!r}: the image sequence shows no frames (its Frames count "
                                "is 0): set Frames in the camera's background image panel")
        if not 1 <= frame - start + 1 <= duration:
            raise vr.InputError(f"footage {footage.name!r}: frame {frame} is outside the image sequence, which "
                                f"runs from frame {start} for {duration} frames")
        n = frame - start + 1 + offset
    path = first.with_name(f"{head}{n:0{digits}d}{tail}")
    if not path.exists():
        raise vr.InputError(f"footage {footage.name!r}: frame {frame} should be {path}, which does not exist")
    return path


def footage_intrinsics(scene, cam, clip, size) -> np.ndarray:
    """K at the current frame: from the solved clip's tracking camera, else from the camera."""
    if clip is not None:
        tc = clip.tracking.camera
        w, h = size
        f = tc.focal_length_pixels
        ppx, ppy = tc.principal_point_pixels
        # Clip coordinates grow upwards from the bottom-left corner; image rows grow downwards.
        return np.array([[f, 0.0, ppx], [0.0, f * tc.pixel_aspect, h - ppy], [0.0, 0.0, 1.0]])
    K, _, render_size = camera_model(scene, cam)
    if tuple(render_size) != tuple(size):
        raise vr.InputError(f"camera {cam.name!r}: the footage is {size[0]}x{size[1]} but the scene renders "
                            f"{render_size[0]}x{render_size[1]}: set the output resolution to the footage's size")
    return K


def footage_frames(scene, options) -> list[int]:
    step = int(options.frame_step)
    if step < 1:
        raise vr.InputError(f"frame step must be at least 1, got {step}")
    frames = list(range(scene.frame_start, scene.frame_end + 1, step))
    if len(frames) < 2:
        raise vr.InputError(f"frames {scene.frame_start}-{scene.frame_end} every {step} give {len(frames)} view; "
                            "a reconstruction needs at least 2")
    return frames


class Footage:
    """The footage camera, its frames and its solved clip, checked once. Use it in a ``with``
    block: a movie file's decoded frames live in a temporary folder until it ends."""

    def __init__(self, scene, options):
        self.scene, self.options = scene, options
        self.camera = footage_camera(scene)
        self.frames_of, self.image_user = footage_of(scene, self.camera)
        check_undistorted(self.frames_of)
        self.clip = solved_clip(scene, self.camera)
        if self.clip is not None:
            check_undistorted(self.clip)
        self._decoder = None
        if isinstance(self.frames_of, bpy.types.MovieClip) and self.frames_of.source == "MOVIE":
            self._decoder = MovieDecoder(self.frames_of)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if self._decoder is not None:
            self._decoder.close()

    def _file(self, frame: int) -> Path:
        if self._decoder is not None:
            return self._decoder.frame(frame)
        return frame_file(self.frames_of, frame, self.image_user)

    def view_at(self, frame: int):
        """(K, world_to_cam, image, mask, name) of the view at ``frame``; leaves the scene there."""
        from volrecon.camera import world_to_cam_from_blender
        from volrecon.formats import read_image, rgb_of

        self.scene.frame_set(frame)
        path = self._file(frame)
        img = read_image(path)
        h, w = img.shape[:2]
        K = footage_intrinsics(self.scene, self.camera, self.clip, (w, h))
        E = world_to_cam_from_blender(matrix_of(self.camera.matrix_world))
        if self.options.mask_mode == "DATABLOCK":
            mask = datablock_mask(self.options.mask_datablock or "", (w, h))
        else:
            mask = photo_mask(img, path, self.options)
        return K, E, rgb_of(img), mask, f"{self.camera.name} frame {frame}"


def footage_cameras(scene, options, box):
    """The footage camera at every frame that becomes a view, with the render size: what the
    checks before any frame is read need. The current frame is put back."""
    frames = footage_frames(scene, options)
    cam = footage_camera(scene)
    saved = scene.frame_current
    rows = []
    try:
        for frame in frames:
            scene.frame_set(frame)
            rows.append(camera_model(scene, cam))
    finally:
        scene.frame_set(saved)
    return vr.CameraSet.of([r[0] for r in rows], [r[1] for r in rows], [r[2] for r in rows], box,
                           [f"{cam.name} frame {f}" for f in frames])


def iter_footage_views(scene, options):
    """Yield progress fractions, then (K, world_to_cam, images, masks, names): one view per frame.

    The scene's current frame is put back afterwards."""
    frames = footage_frames(scene, options)
    saved = scene.frame_current
    rows = []
    try:
        with Footage(scene, options) as shot:
            for i, frame in enumerate(frames):
                rows.append(shot.view_at(frame))
                yield (i + 1) / len(frames)
    finally:
        scene.frame_set(saved)
    yield tuple(list(column) for column in zip(*rows))
