"""transforms.json, as the original NeRF, instant-ngp and nerfstudio write it.

Conventions: ``transform_matrix`` is camera-to-world in Blender's (OpenGL's) camera axes (x right,
y up, looking down -z); it is turned into OpenCV's. Intrinsics are ``camera_angle_x`` (and
``camera_angle_y``) with the principal point at the image centre, or ``fl_x fl_y cx cy w h``
in pixels (corner-origin, as ours), at the top of the file or per frame (a frame's own keys win).
``k1 k2 k3 k4 p1 p2`` are undone (nerfstudio's ``camera_model`` OPENCV); fisheye models are
refused. ``file_path`` may lack its extension. The mask is the photo's alpha, or a mask file in
the usual places. The box: ``aabb`` when given; else instant-ngp's ``aabb_scale`` box mapped back
through its ``scale`` (0.33) and ``offset`` (0.5); else the original NeRF-synthetic scenes'
[-1.5, 1.5]^3 when the file has ``camera_angle_x`` only; else none (the box is searched for).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import InputError
from .common import CameraModel, Shot, check_intrinsics
from .distortion import Distortion
from .images import IMAGE_SUFFIXES, image_size

# Blender's camera axes (x right, y up, looking down -z) to OpenCV's (x right, y down, looking down +z).
BLENDER_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])
NERF_SYNTHETIC_BOX = ((-1.5, -1.5, -1.5), (1.5, 1.5, 1.5))
NGP_SCALE, NGP_OFFSET = 0.33, 0.5
_INTRINSIC_KEYS = ("camera_angle_x", "camera_angle_y", "fl_x", "fl_y", "cx", "cy", "w", "h", "k1", "k2", "k3",
                   "k4", "p1", "p2", "camera_model")


def transforms_files(d: Path) -> list[Path]:
    return [p for p in (d / "transforms.json", d / "transforms_train.json") if p.is_file()]


def _photo_path(d: Path, file_path: str) -> Path:
    p = d / file_path
    if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file():
        return p
    for suffix in (".png", ".jpg", ".jpeg", ".PNG", ".JPG", ".exr"):
        cand = p.with_name(p.name + suffix)
        if cand.is_file():
            return cand
    return p


def _camera(keys: dict, photo: Path, where: str) -> tuple[np.ndarray, Distortion | None]:
    model = str(keys.get("camera_model", "OPENCV"))
    if "FISHEYE" in model.upper() or model.upper() == "EQUIRECTANGULAR":
        raise InputError(f"{where}: camera_model {model!r} is not one volrecon reads (OPENCV or PINHOLE); "
                         "undistort the photos first")
    try:
        w, h = (float(keys["w"]), float(keys["h"])) if "w" in keys and "h" in keys else image_size(photo)
        if "fl_x" in keys:
            fx = float(keys["fl_x"])
            fy = float(keys.get("fl_y", fx))
        elif "camera_angle_x" in keys:
            fx = 0.5 * w / np.tan(0.5 * float(keys["camera_angle_x"]))
            fy = 0.5 * h / np.tan(0.5 * float(keys["camera_angle_y"])) if "camera_angle_y" in keys else fx
            for key in ("camera_angle_x", "camera_angle_y"):
                if key in keys and not 0.0 < float(keys[key]) < np.pi:
                    raise InputError(f"{where}: {key} must be in (0, pi) radians, got {keys[key]}")
        else:
            raise InputError(f"{where}: no focal length: give camera_angle_x, or fl_x (and fl_y) in pixels")
        cx, cy = float(keys.get("cx", w / 2.0)), float(keys.get("cy", h / 2.0))
        dist = Distortion.of(k=[float(keys.get(k, 0.0)) for k in ("k1", "k2", "k3", "k4")],
                             p1=float(keys.get("p1", 0.0)), p2=float(keys.get("p2", 0.0)), where=where)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{where}: {exc}") from None
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    if not np.all(np.isfinite(K)):
        raise InputError(f"{where}: the intrinsics must be finite numbers, K = {K.tolist()}")
    check_intrinsics(K, where)
    return K, dist


def _ngp_box(meta: dict, where: str):
    """instant-ngp's box in the file's own coordinates: ngp maps x to x * scale + offset (its axes
    cycled) and keeps the cube of side ``aabb_scale`` about (0.5, 0.5, 0.5)."""
    try:
        side = float(meta["aabb_scale"])
        scale = float(meta.get("scale", NGP_SCALE))
        offset = np.broadcast_to(np.asarray(meta.get("offset", NGP_OFFSET), np.float64), (3,))
    except (TypeError, ValueError) as exc:
        raise InputError(f"{where}: aabb_scale, scale and offset must be numbers ({exc})") from None
    if not (side > 0 and scale > 0 and np.isfinite(side) and np.isfinite(scale)):
        raise InputError(f"{where}: aabb_scale and scale must be positive, got {side} and {scale}")
    # ngp's axes (0, 1, 2) are the file's (y, z, x).
    centre = (0.5 - offset[[2, 0, 1]]) / scale
    half = 0.5 * side / scale
    return (centre - half, centre + half)


def read_transforms(path: Path, *, split: str | None = None, photos_in: Path | None = None) -> CameraModel:
    """The shots of a transforms.json (or of ``transforms_<split>.json`` beside it); the photos and
    masks its frames name found under ``photos_in`` (default the file's folder)."""
    path = Path(path)
    if path.is_dir():
        files = [path / f"transforms_{split}.json"] if split else transforms_files(path)
        if not files or not files[0].is_file():
            raise InputError(f"{path} has no {files[0].name if files else 'transforms.json'}")
        path = files[0]
    elif split:
        path = path.with_name(f"transforms_{split}.json")
    d = path.parent
    photos = Path(photos_in or d)
    try:
        meta = json.loads(path.read_text())
        frames = list(meta["frames"])
    except FileNotFoundError:
        raise InputError(f"{path} does not exist (split {split!r})") from None
    except (ValueError, KeyError, TypeError) as exc:
        raise InputError(f"{path}: not a NeRF transforms file ({exc})") from None
    if not frames:
        raise InputError(f"{path} lists no frames")
    shared = {k: meta[k] for k in _INTRINSIC_KEYS if k in meta}
    shots = []
    for i, frame in enumerate(frames):
        where = f"{path.name} frame {i}"
        try:
            c2w = np.asarray(frame["transform_matrix"], dtype=np.float64)
            name = str(frame["file_path"])
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"{where}: {exc}") from None
        if c2w.shape != (4, 4) or not np.all(np.isfinite(c2w)):
            raise InputError(f"{where}: transform_matrix must be a finite 4x4 matrix")
        R = c2w[:3, :3]
        scale = np.cbrt(abs(np.linalg.det(R)))
        if scale < 1e-12 or np.abs(R.T @ R / scale ** 2 - np.eye(3)).max() > 1e-3:
            raise InputError(f"{where}: transform_matrix is not a rotation and a translation")
        photo = _photo_path(photos, name)
        if not photo.is_file():
            raise InputError(f"{where}: its photo {photo} does not exist")
        K, dist = _camera({**shared, **{k: frame[k] for k in _INTRINSIC_KEYS if k in frame}}, photo, where)
        cam_to_world = c2w.copy()
        cam_to_world[:3, :3] = R / scale
        mask = frame.get("mask_path")
        shots.append(Shot(name=Path(name).name, K=K, world_to_cam=np.linalg.inv(cam_to_world @ BLENDER_TO_OPENCV),
                          photo=photo, distortion=dist, mask=photos / str(mask) if mask else None))
    if "aabb" in meta:
        try:
            lo, hi = np.asarray(meta["aabb"], np.float64).reshape(2, 3)
        except (TypeError, ValueError) as exc:
            raise InputError(f"{path.name}: aabb must be [[x, y, z], [x, y, z]] ({exc})") from None
        bounds = (lo, hi)
    elif "aabb_scale" in meta:
        bounds = _ngp_box(meta, path.name)
    elif "camera_angle_x" in meta and "fl_x" not in meta:
        bounds = NERF_SYNTHETIC_BOX
    else:
        bounds = None
    return CameraModel(format="transforms.json", source=path, shots=shots, bounds=bounds, root=photos)
