"""Views from disk, in the camera formats users bring: what a folder or file holds decides how it is
read. Each format's reader gives a :class:`CameraModel` (shots and the bounds its data give);
:func:`views_of_model` turns one into a ViewSet (photos and masks read, distortion undone, a box
found when the format states none)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..viewset import ViewSet
from .bundler import bundle_files, read_bundler
from .colmap import model_folder, read_colmap, save_colmap
from .common import CameraModel, Shot, box_around_focus, check_writable
from .distortion import undistort_view
from .idr import camera_file, read_idr
from .images import IMAGE_SUFFIXES, mask_from_image, photo_and_mask, read_image, rgb_of
from .meshroom import read_meshroom
from .metashape import read_metashape
from .middlebury import load_middlebury, read_middlebury, read_middlebury_par
from .nerf import read_transforms, transforms_files
from .views_folder import load_views_folder, save_views

__all__ = ["CameraModel", "FORMATS", "IMAGE_SUFFIXES", "Shot", "check_writable", "holds_camera_model",
           "load_frame_views", "load_views", "mask_from_image", "read_camera_model", "read_image",
           "read_middlebury_par", "rgb_of", "save_colmap", "save_views",
           "views_of_model"]


def _meshroom_file(d: Path) -> Path | None:
    for pattern in ("cameras.sfm", "*.sfm", "MeshroomCache/StructureFromMotion/*/cameras.sfm"):
        found = sorted(d.glob(pattern))
        if found:
            return found[0]
    return None


def _metashape_file(d: Path) -> Path | None:
    for p in sorted(d.glob("*.xml")):
        try:
            with open(p, "rb") as fh:
                head = fh.read(4096)
        except OSError:
            continue
        if b"<chunk" in head or b"<document" in head:
            return p
    return None


def _first(found):
    return found[0] if isinstance(found, (list, tuple)) and found else (found or None)


# Each format: its name, what marks it in a folder, and the finder of that mark (or None).
FORMATS = [
    ("volrecon view set", "views.json", lambda d: d / "views.json" if (d / "views.json").is_file() else None),
    ("Middlebury", "*_par.txt", lambda d: _first(sorted(d.glob("*_par.txt")))),
    ("COLMAP (text or binary)", "cameras.txt + images.txt or cameras.bin + images.bin, at the top, in sparse/0/ "
     "or sparse/", lambda d: _first(model_folder(d))),
    ("NeRF / instant-ngp / nerfstudio", "transforms.json or transforms_train.json",
     lambda d: _first(transforms_files(d))),
    ("IDR / NeuS", "cameras.npz or cameras_sphere.npz", camera_file),
    ("Meshroom", "cameras.sfm (or MeshroomCache/StructureFromMotion/*/cameras.sfm)", _meshroom_file),
    ("Metashape", "cameras.xml (a camera export)", _metashape_file),
    ("Bundler", "bundle.out with list.txt", lambda d: _first(bundle_files(d))),
]


def holds_camera_model(d) -> bool:
    """Whether the folder ``d`` holds a camera model of a format in :data:`FORMATS`."""
    d = Path(d)
    return d.is_dir() and any(finder(d) is not None for _, _, finder in FORMATS)


# The formats whose readers take the photos from another folder than the model's.
FRAME_FORMATS = ("volrecon view set", "COLMAP", "NeRF")


def load_frame_views(model_folder_path, frame_folder, *, device: str = "auto") -> ViewSet:
    """One frame of a capture whose cameras stay put: the camera model in ``model_folder_path``
    (a views.json, a COLMAP model or a transforms.json), each shot's photo and mask read from
    ``frame_folder`` under the path the model gives it. A model that states no box gets one
    found per frame (it follows the performer)."""
    root, frame = Path(model_folder_path), Path(frame_folder)
    if (root / "views.json").is_file():
        return load_views_folder(frame, model=root / "views.json")
    for name, _, finder in FORMATS[1:]:
        if finder(root) is None:
            continue
        if not name.startswith(FRAME_FORMATS):
            raise InputError(f"{root}: a {name} model cannot name the photos of frames/{frame.name}/; give "
                             f"each frame its own model folder, or use one of {', '.join(FRAME_FORMATS)}")
        model = (read_colmap(root, photos_in=frame) if name.startswith("COLMAP")
                 else read_transforms(_first(transforms_files(root)), photos_in=frame))
        try:
            return views_of_model(model, device=device)
        except InputError as exc:
            raise InputError(f"frame {frame.name}: {exc}") from None
    raise _not_a_views_folder(root)


def _what_is_there(d: Path) -> str:
    entries = sorted(d.iterdir(), key=lambda p: (not p.is_dir(), p.name))
    if not entries:
        return "the folder is empty"
    names = [p.name + ("/" if p.is_dir() else "") for p in entries[:12]]
    more = f" and {len(entries) - 12} more" if len(entries) > 12 else ""
    return "it holds " + ", ".join(names) + more


def _not_a_views_folder(d: Path) -> InputError:
    looked = "; ".join(f"{name}: {mark}" for name, mark, _ in FORMATS)
    return InputError(f"{d} holds no camera model volrecon reads. It looked for {looked}. Instead {_what_is_there(d)}")


def read_camera_model(path, *, split: str | None = None) -> CameraModel:
    """The cameras of a folder or camera file of any format in :data:`FORMATS`.

    Raises
    ------
    InputError
        The path does not exist, holds no format (the message lists what was looked for and
        what is there), or its file is malformed (the message names the file, line or view).
    """
    p = Path(os.fspath(path)).expanduser()
    if not p.exists():
        raise InputError(f"{p} does not exist")
    if p.is_file():
        name, suffix = p.name.lower(), p.suffix.lower()
        if suffix == ".json" and name.startswith("transforms"):
            return read_transforms(p, split=split)
        if suffix == ".sfm":
            return read_meshroom(p)
        if suffix == ".xml":
            return read_metashape(p)
        if suffix == ".npz":
            return read_idr(p.parent)
        if suffix == ".out":
            return read_bundler(p.parent)
        if name.endswith("_par.txt"):
            return read_middlebury(p.parent)
        if name in ("cameras.txt", "images.txt", "cameras.bin", "images.bin"):
            return read_colmap(p.parent if model_folder(p.parent) else p.parent.parent)
        raise InputError(f"{p} is not a camera file volrecon reads: give its folder, or one of transforms*.json, "
                         "*.sfm, cameras.xml, cameras*.npz, bundle.out, *_par.txt, or a COLMAP model's folder")
    if split and transforms_files(p):
        return read_transforms(p, split=split)
    for name, _, finder in FORMATS[1:]:
        found = finder(p)
        if found is None:
            continue
        if name == "Middlebury":
            return read_middlebury(p)
        if name.startswith("COLMAP"):
            return read_colmap(p)
        if name.startswith("NeRF"):
            return read_transforms(p, split=split)
        if name.startswith("IDR"):
            return read_idr(p)
        if name == "Meshroom":
            return read_meshroom(found)
        if name == "Metashape":
            return read_metashape(found)
        return read_bundler(p)
    raise _not_a_views_folder(p)


def box_holds_camera(box_to_world: np.ndarray, world_to_cam: np.ndarray) -> int | None:
    """The index of a camera inside the box, or None."""
    local = np.linalg.inv(box_to_world)
    R, t = world_to_cam[:, :3, :3], world_to_cam[:, :3, 3]
    centres = -np.einsum("vji,vj->vi", R, t)
    inside = np.all(np.abs(centres @ local[:3, :3].T + local[:3, 3]) < 1.0, axis=1)
    return int(np.argmax(inside)) if inside.any() else None


def views_of_model(model: CameraModel, *, device: str = "auto") -> ViewSet:
    """A camera model's views: each photo and its mask read (mask file, the usual places, or the
    alpha), distortion undone, and the model's bounds as the box, or :func:`volrecon.auto_box`
    (searched from the point the cameras look at) when it states none or its box holds a camera."""
    from ..viewset import box_to_world_matrix

    from ..device import map_on_cores

    def files_of(shot):
        photo, mask = photo_and_mask(shot.photo, root=model.root, name=shot.name, mask_path=shot.mask)
        return undistort_view(shot.K, shot.distortion, photo, mask)

    images, masks = (list(x) for x in zip(*map_on_cores(files_of, model.shots)))  # decoding on every core
    K = [shot.K for shot in model.shots]
    E = model.world_to_cam
    names = [s.name for s in model.shots]
    bounds = model.bounds
    if bounds is not None and box_holds_camera(box_to_world_matrix(bounds), E) is not None:
        bounds = None
    if bounds is not None:
        return ViewSet(K=K, world_to_cam=E, masks=masks, images=images, bbox=bounds, names=names)
    from ..hull import auto_box

    views = ViewSet(K=K, world_to_cam=E, masks=masks, images=images, bbox=box_around_focus(E), names=names)
    return views.with_box(auto_box(views, device=device))


def load_views(path_or_name, **options) -> ViewSet:
    """Views from a folder or camera file of any format in :data:`FORMATS`, or ``sample:NAME``.

    Options: ``split`` (a transforms_<split>.json beside the one found, e.g. "test"), ``device``
    (where a box is searched for), and for Middlebury ``threshold``, ``dilate``, ``erode`` (the
    masks' recipe). ``sample:NAME`` renders a :mod:`volrecon.synthetic` scene; ``views`` and
    ``size`` pass through (``sample:sphere`` has 36 views of 400x300 by default).
    """
    s = os.fspath(path_or_name)
    if s.startswith("sample:"):
        from ..synthetic import make_scene

        return make_scene(s.split(":", 1)[1], **options)
    p = Path(s).expanduser()
    if p.is_file() and p.name == "views.json":
        p = p.parent
    if p.is_dir() and (p / "views.json").is_file():
        return load_views_folder(p)
    if p.is_dir() and any(p.glob("*_par.txt")):
        known = {k: options[k] for k in ("threshold", "dilate", "erode") if k in options}
        return load_middlebury(p, **known)
    unknown = sorted(set(options) - {"split", "device"})
    if unknown:
        raise InputError(f"load_views: unknown option(s) {', '.join(unknown)} for {p} (takes split, device)")
    model = read_camera_model(p, split=options.get("split"))
    return views_of_model(model, device=options.get("device", "auto"))
