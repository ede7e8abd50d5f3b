"""COLMAP models, text (cameras.txt, images.txt, points3D.txt) or binary (the same names in .bin),
at the top of the folder or in sparse/0/ (or sparse/); photos in images/.

Conventions: world_to_cam is COLMAP's cam_from_world (quaternion w, x, y, z and t), OpenCV axes;
pixel (0, 0) is the top-left pixel's corner, as ours. Distortion of the models COLMAP documents
for perspective cameras is undone (SIMPLE_RADIAL, RADIAL, OPENCV, FULL_OPENCV); fisheye and
the other models are refused by name.
"""

from __future__ import annotations

import re
import struct
from pathlib import Path

import numpy as np

from ..errors import InputError
from .common import CameraModel, Shot, check_intrinsics, numbers, points_box, quat_to_rot, rigid, rot_to_quat
from .distortion import Distortion

# Model name -> (COLMAP's model id, number of parameters); the order is COLMAP's own.
COLMAP_MODEL_IDS = {"SIMPLE_PINHOLE": (0, 3), "PINHOLE": (1, 4), "SIMPLE_RADIAL": (2, 4), "RADIAL": (3, 5),
                    "OPENCV": (4, 8), "OPENCV_FISHEYE": (5, 8), "FULL_OPENCV": (6, 12), "FOV": (7, 5),
                    "SIMPLE_RADIAL_FISHEYE": (8, 4), "RADIAL_FISHEYE": (9, 5), "THIN_PRISM_FISHEYE": (10, 12),
                    "RAD_TAN_THIN_PRISM_FISHEYE": (11, 16)}
# The models taken: the name and how many parameters it has.
COLMAP_MODELS = {name: count for name, (_, count) in COLMAP_MODEL_IDS.items()
                 if name in ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV")}
_NAME_OF_ID = {mid: name for name, (mid, _) in COLMAP_MODEL_IDS.items()}


def camera_of(kind: str, params: np.ndarray, where: str) -> tuple[np.ndarray, Distortion | None]:
    """K and the distortion of one COLMAP camera model's parameters."""
    if kind not in COLMAP_MODELS:
        raise InputError(f"{where}: camera model {kind[:40]!r} is not one volrecon reads (it reads "
                         f"{', '.join(COLMAP_MODELS)}); undistort the images first (colmap image_undistorter) "
                         "so every camera is PINHOLE")
    if len(params) != COLMAP_MODELS[kind]:
        raise InputError(f"{where}: the {kind} model takes {COLMAP_MODELS[kind]} parameters, got {len(params)}")
    p = [float(x) for x in params]
    if kind in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
        fx = fy = p[0]
        cx, cy = p[1], p[2]
    else:
        fx, fy, cx, cy = p[:4]
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], float)
    check_intrinsics(K, where)
    if kind == "SIMPLE_RADIAL":
        dist = Distortion.of(k=p[3:4], where=where)
    elif kind == "RADIAL":
        dist = Distortion.of(k=p[3:5], where=where)
    elif kind == "OPENCV":
        dist = Distortion.of(k=p[4:6], p1=p[6], p2=p[7], where=where)
    elif kind == "FULL_OPENCV":
        k1, k2, p1, p2, k3, k4, k5, k6 = p[4:]
        dist = Distortion.of(k=(k1, k2, k3), rational=(k4, k5, k6), p1=p1, p2=p2, where=where)
    else:
        dist = None
    return K, dist


# ---------------------------------------------------------------- text


def parse_colmap_cameras(text: str, *, source: str = "cameras.txt") -> dict:
    """camera id -> (K, width, height, distortion) from a COLMAP cameras.txt's text."""
    cams = {}
    for n, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        where = f"{source}, line {n}"
        p = line.split()
        if len(p) < 4:
            raise InputError(f"{where}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS..., got {line[:80]!r}")
        head = numbers([p[0], p[2], p[3]], where)
        if np.any(head != np.round(head)) or head[0] < 0 or head[1] < 1 or head[2] < 1 or head.max() > 2 ** 31:
            raise InputError(f"{where}: the camera id, width and height must be whole numbers (size at least 1)")
        if p[1] not in COLMAP_MODELS:
            camera_of(p[1], np.zeros(0), where)  # refuses, naming the model
        K, dist = camera_of(p[1], numbers(p[4:], where), where)
        cams[int(head[0])] = (K, int(head[1]), int(head[2]), dist)
    return cams


def parse_colmap_images(text: str, *, source: str = "images.txt") -> list[tuple[str, int, np.ndarray]]:
    """(image name, camera id, world_to_cam) per image of a COLMAP images.txt's text.

    Each image is a header line (IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME) followed by a line
    of 2-D points, which is blank when it has none.
    """
    rows = []
    lines = [(n, ln.strip()) for n, ln in enumerate(text.splitlines(), start=1) if not ln.lstrip().startswith("#")]
    i = 0
    while i < len(lines):
        n, line = lines[i]
        p = line.split()
        if len(p) < 10:
            i += 1
            continue
        where = f"{source}, line {n}"
        vals = numbers(p[:9], where)
        if vals[8] != round(vals[8]):
            raise InputError(f"{where}: the camera id must be a whole number, got {p[8]}")
        try:
            R = quat_to_rot(*vals[1:5])
        except InputError as exc:
            raise InputError(f"{where}: {exc}") from None
        rows.append((" ".join(p[9:]), int(vals[8]), rigid(R, vals[5:8])))
        i += 2
    return rows


def parse_colmap_points(text: str, *, source: str = "points3D.txt") -> np.ndarray:
    """(n, 3) positions of a COLMAP points3D.txt's text."""
    rows = [line.split()[1:4] for line in text.splitlines() if line.strip() and not line.lstrip().startswith("#")]
    if any(len(r) != 3 for r in rows):
        raise InputError(f"{source}: every point needs POINT3D_ID X Y Z ...")
    return numbers([x for r in rows for x in r], source).reshape(-1, 3)


# ---------------------------------------------------------------- binary


class _Reader:
    """Little-endian fields of a COLMAP .bin file, with the file and offset in every error."""

    def __init__(self, path: Path):
        self.path, self.data, self.at = path, path.read_bytes(), 0

    def take(self, fmt: str):
        size = struct.calcsize("<" + fmt)
        if self.at + size > len(self.data):
            raise InputError(f"{self.path} ends early (at byte {self.at} of {len(self.data)}): the file is cut "
                             "short or is not a COLMAP binary model")
        out = struct.unpack_from("<" + fmt, self.data, self.at)
        self.at += size
        return out

    def name(self) -> str:
        end = self.data.find(b"\0", self.at)
        if end < 0:
            raise InputError(f"{self.path}: an image name has no end (byte {self.at})")
        raw, self.at = self.data[self.at:end], end + 1
        return raw.decode("utf-8", errors="replace")

    def count(self, what: str, limit: int) -> int:
        (n,) = self.take("Q")
        if n > limit:
            raise InputError(f"{self.path}: {n} {what} cannot fit in a file of {len(self.data)} bytes")
        return n


def read_colmap_cameras_bin(path: Path) -> dict:
    r = _Reader(path)
    cams = {}
    for _ in range(r.count("cameras", len(r.data) // 24)):
        cid, mid, w, h = r.take("iiQQ")
        where = f"{path}, camera {cid}"
        if mid not in _NAME_OF_ID:
            raise InputError(f"{where}: unknown camera model id {mid}")
        kind = _NAME_OF_ID[mid]
        params = np.array(r.take(f"{COLMAP_MODEL_IDS[kind][1]}d"))
        if not (1 <= w <= 2 ** 31 and 1 <= h <= 2 ** 31):
            raise InputError(f"{where}: the image size {w}x{h} is not one a photo can have")
        K, dist = camera_of(kind, params, where)
        cams[cid] = (K, int(w), int(h), dist)
    return cams


def read_colmap_images_bin(path: Path) -> list[tuple[str, int, np.ndarray]]:
    r = _Reader(path)
    rows = []
    for _ in range(r.count("images", len(r.data) // 64)):
        vals = r.take("I7dI")
        name = r.name()
        (points,) = r.take("Q")
        if points * 24 > len(r.data) - r.at:
            raise InputError(f"{path}: image {name} claims {points} 2-D points, more than the file holds")
        r.at += 24 * points  # x, y (double) and the 3-D point id (int64) of each
        try:
            R = quat_to_rot(*vals[1:5])
        except InputError as exc:
            raise InputError(f"{path}, image {name}: {exc}") from None
        rows.append((name, int(vals[8]), rigid(R, np.array(vals[5:8]))))
    return rows


def read_colmap_points_bin(path: Path) -> np.ndarray:
    r = _Reader(path)
    pts = []
    for _ in range(r.count("points", len(r.data) // 43)):
        vals = r.take("Q3d3BdQ")
        pts.append(vals[1:4])
        if vals[8] * 8 > len(r.data) - r.at:
            raise InputError(f"{path}: a point claims a track of {vals[8]}, longer than the file")
        r.at += 8 * vals[8]  # image id and 2-D point index (int32 each) per track element
    return np.array(pts, np.float64).reshape(-1, 3)


# ---------------------------------------------------------------- the model folder


def model_folder(d: Path) -> tuple[Path, str] | None:
    """The folder of a COLMAP model under ``d`` and its kind ("text" or "binary"), or None."""
    for folder in (d, d / "sparse" / "0", d / "sparse"):
        if (folder / "cameras.txt").is_file() and (folder / "images.txt").is_file():
            return folder, "text"
        if (folder / "cameras.bin").is_file() and (folder / "images.bin").is_file():
            return folder, "binary"
    return None


def read_colmap(d: Path, *, photos_in: Path | None = None) -> CameraModel:
    """The shots of a COLMAP model (text or binary), its points' box as bounds when it has points;
    the photos in ``images/`` of ``photos_in`` (default ``d``)."""
    found = model_folder(d)
    if found is None:
        raise InputError(f"{d} has no COLMAP model: cameras.txt and images.txt, or cameras.bin and images.bin "
                         "(at the top, in sparse/0/ or in sparse/)")
    model, kind = found
    photos = Path(photos_in or d)
    if kind == "text":
        cams = parse_colmap_cameras((model / "cameras.txt").read_text(errors="replace"),
                                    source=str(model / "cameras.txt"))
        rows = parse_colmap_images((model / "images.txt").read_text(errors="replace"),
                                   source=str(model / "images.txt"))
        pts_file = model / "points3D.txt"
        points = (parse_colmap_points(pts_file.read_text(errors="replace"), source=str(pts_file))
                  if pts_file.is_file() else None)
    else:
        cams = read_colmap_cameras_bin(model / "cameras.bin")
        rows = read_colmap_images_bin(model / "images.bin")
        pts_file = model / "points3D.bin"
        points = read_colmap_points_bin(pts_file) if pts_file.is_file() else None
    shots = []
    for name, cid, e in rows:
        if cid not in cams:
            raise InputError(f"COLMAP image {name} refers to camera {cid}, which {model.name}/cameras.{kind[:3]} "
                             "lacks")
        photo = photos / "images" / name
        if not photo.is_file():
            raise InputError(f"COLMAP image {name} is not in {photo.parent}")
        K, _, _, dist = cams[cid]
        shots.append(Shot(name=name, K=K, world_to_cam=e, photo=photo, distortion=dist))
    if not shots:
        raise InputError(f"the COLMAP model in {model} lists no images")
    return CameraModel(format=f"COLMAP ({kind})", source=model, shots=shots,
                       bounds=points_box(points) if points is not None else None, root=photos)


def save_colmap(views, directory) -> Path:
    """Write ``views`` as a COLMAP text model: sparse/0/cameras.txt (one PINHOLE camera per view)
    and images.txt, photos in images/, masks in masks/ as "<image name>.png"."""
    from skimage import io

    d = Path(directory)
    model = d / "sparse" / "0"
    for sub in (model, d / "images", d / "masks"):
        sub.mkdir(parents=True, exist_ok=True)
    cams = ["# Camera list: CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[] (written by volrecon)"]
    imgs = ["# Image list: IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME; then POINTS2D[] (none here)"]
    for i in range(len(views)):
        K, E = views.K[i], views.world_to_cam[i]
        w, h = views.image_sizes[i]
        name = (re.sub(r"[^A-Za-z0-9_.-]", "_", views.names[i]) or f"view{i}") + ".png"
        cams.append(f"{i + 1} PINHOLE {w} {h} {K[0, 0]!r} {K[1, 1]!r} {K[0, 2]!r} {K[1, 2]!r}")
        q = rot_to_quat(E[:3, :3])
        imgs.append(f"{i + 1} {' '.join(repr(float(v)) for v in q)} {' '.join(repr(float(v)) for v in E[:3, 3])} "
                    f"{i + 1} {name}")
        imgs.append("")
        if views.images is not None:
            img8 = np.clip(np.round(views.images[i] * 255), 0, 255).astype(np.uint8)
            io.imsave(d / "images" / name, img8, check_contrast=False)
        io.imsave(d / "masks" / f"{name}.png", views.masks[i], check_contrast=False)
    (model / "cameras.txt").write_text("\n".join(cams) + "\n")
    (model / "images.txt").write_text("\n".join(imgs) + "\n")
    return d
