"""View sets from disk: our own views.json folders, Middlebury, COLMAP text models, samples."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np

from .errors import InputError
from .viewset import BACKGROUND, OBJECT, ViewSet

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".exr")


def check_writable(path, what: str) -> None:
    """Refuse, before any work, an output path that cannot be written (and say why)."""
    if not path:
        return
    parent = Path(path).resolve().parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot write the {what} to {path}: {exc.strerror or exc} ({parent})") from None
    if Path(path).is_dir():
        raise InputError(f"cannot write the {what} to {path}: it is a folder")
    if not os.access(parent, os.W_OK):
        raise InputError(f"cannot write the {what} to {path}: the folder {parent} is read-only")


def read_image(path) -> np.ndarray:
    """An image file as float32 in [0, 1], (H, W, C) with C in 1..4 (as stored, not linearised)."""
    from skimage import io

    try:
        img = io.imread(str(path))
    except Exception as exc:  # imageio raises many kinds; the user needs the path
        raise InputError(f"cannot read image {path}: {exc}") from exc
    if img.ndim == 2:
        img = img[..., None]
    if img.dtype == np.uint8:
        return img.astype(np.float32) / 255.0
    if img.dtype == np.uint16:
        return img.astype(np.float32) / 65535.0
    return np.clip(img.astype(np.float32), 0.0, 1.0)


def rgb_of(img: np.ndarray) -> np.ndarray:
    """The colour channels of a read image: its first three, or a grey one repeated."""
    return img[..., :3] if img.shape[-1] >= 3 else np.repeat(img[..., :1], 3, axis=-1)


def mask_from_image(img: np.ndarray, *, threshold: float = 0.5) -> np.ndarray:
    """A mask image (grey or its alpha/first channel) to the 0/255/unknown convention.

    Values exactly 0 or 1 are certain; a mid-grey stored value (as 128/255) stays unknown.
    """
    ch = img[..., 3] if img.shape[-1] == 4 else img[..., 0]
    out = np.where(ch >= threshold, OBJECT, BACKGROUND).astype(np.uint8)
    unknown = np.abs(ch - 128.0 / 255.0) < 0.5 / 255.0
    out[unknown] = 128
    return out


def threshold_mask(img: np.ndarray, *, threshold: float, dilate: int = 0, erode: int = 0,
                   fill_holes: bool = True) -> np.ndarray:
    """Silhouette of an object on a dark background: brightest channel above ``threshold``,
    then dilated and eroded by discs of the given radii (pixels)."""
    from scipy import ndimage
    from skimage.morphology import disk

    fg = img[..., :3].max(axis=-1) > threshold
    if dilate > 0:
        fg = ndimage.binary_dilation(fg, structure=disk(dilate))
    if fill_holes:
        fg = ndimage.binary_fill_holes(fg)
    if erode > 0:
        fg = ndimage.binary_erosion(fg, structure=disk(erode), border_value=1)
    return np.where(fg, OBJECT, BACKGROUND).astype(np.uint8)


def chroma_key_mask(img: np.ndarray, *, key_hue: float = 1.0 / 3.0, hue_tolerance: float = 0.08,
                    min_saturation: float = 0.3, min_value: float = 0.15, edge: int = 2,
                    largest_only: bool = True) -> np.ndarray:
    """Silhouette of an object before a coloured screen, keyed in HSV (skimage.color).

    Parameters
    ----------
    img : (H, W, 3+) float array in [0, 1]
    key_hue : float
        The screen's hue in [0, 1) (green 1/3, blue 2/3).
    hue_tolerance, min_saturation, min_value : float
        A pixel is screen when its hue is within the tolerance of the key (on the hue circle)
        and it is saturated and bright enough to have a hue at all.
    edge : int
        Pixels within this many of the silhouette's outline are marked unknown (128): spill
        and blur make them neither, and an unknown pixel constrains nothing.
    largest_only : bool
        Keep only the largest object region (drops specks the keying left).

    Returns
    -------
    (H, W) uint8 mask: 0 background, 255 object, 128 unknown.
    """
    from scipy import ndimage
    from skimage.color import rgb2hsv
    from skimage.measure import label
    from skimage.morphology import disk

    rgb = np.clip(np.asarray(img, np.float64)[..., :3], 0.0, 1.0)
    hsv = rgb2hsv(rgb)
    dh = np.abs(hsv[..., 0] - key_hue % 1.0)
    dh = np.minimum(dh, 1.0 - dh)
    screen = (dh <= hue_tolerance) & (hsv[..., 1] >= min_saturation) & (hsv[..., 2] >= min_value)
    obj = ndimage.binary_fill_holes(~screen)
    if largest_only and obj.any():
        labels = label(obj, connectivity=2)
        sizes = np.bincount(labels.ravel())
        sizes[0] = 0
        obj = labels == int(np.argmax(sizes))
    out = np.where(obj, OBJECT, BACKGROUND).astype(np.uint8)
    if edge > 0:
        fp = disk(edge)
        band = ndimage.binary_dilation(obj, structure=fp) & ~ndimage.binary_erosion(obj, structure=fp, border_value=1)
        out[band] = 128
    return out


# ---------------------------------------------------------------- volrecon view-set folders


def save_views(views: ViewSet, directory) -> Path:
    """Write ``views`` as a view-set folder: views.json, images/*.png, masks/*.png."""
    from skimage import io

    d = Path(directory)
    (d / "masks").mkdir(parents=True, exist_ok=True)
    entries = []
    for i in range(len(views)):
        name = re.sub(r"[^A-Za-z0-9_.-]", "_", views.names[i]) or f"view{i}"
        entry = {"name": views.names[i], "K": views.K[i].tolist(), "world_to_cam": views.world_to_cam[i].tolist(),
                 "mask": f"masks/{name}.png"}
        io.imsave(d / entry["mask"], views.masks[i], check_contrast=False)
        if views.images is not None:
            (d / "images").mkdir(exist_ok=True)
            entry["image"] = f"images/{name}.png"
            img8 = np.clip(np.round(views.images[i] * 255), 0, 255).astype(np.uint8)
            io.imsave(d / entry["image"], img8, check_contrast=False)
        entries.append(entry)
    doc = {"format": "volrecon-views", "version": 1, "box_to_world": views.box_to_world.tolist(), "views": entries}
    (d / "views.json").write_text(json.dumps(doc, indent=1))
    return d


def _load_viewset_dir(d: Path) -> ViewSet:
    try:
        doc = json.loads((d / "views.json").read_text())
    except json.JSONDecodeError as exc:
        raise InputError(f"{d / 'views.json'} is not valid JSON: {exc}") from exc
    entries = doc.get("views")
    if not entries:
        raise InputError(f"{d / 'views.json'} lists no views")
    K, E, masks, images, names = [], [], [], [], []
    for i, e in enumerate(entries):
        for key in ("K", "world_to_cam", "mask"):
            if key not in e:
                raise InputError(f"{d / 'views.json'}: view {i} has no {key!r}")
        K.append(e["K"])
        E.append(e["world_to_cam"])
        names.append(e.get("name", f"view{i}"))
        masks.append(mask_from_image(read_image(d / e["mask"])))
        images.append(read_image(d / e["image"])[..., :3] if "image" in e else None)
    has_images = all(im is not None for im in images)
    bbox = doc.get("box_to_world") or doc.get("bbox")
    return ViewSet(K=K, world_to_cam=E, masks=masks, images=images if has_images else None, bbox=bbox, names=names)


# ---------------------------------------------------------------- Middlebury


def read_middlebury_par(path) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """Rows of a Middlebury ``*_par.txt``: (image name, K, world_to_cam)."""
    return parse_middlebury_par(Path(path).read_text(errors="replace"), source=str(path))


def _numbers(fields, where: str) -> np.ndarray:
    """Fields as finite floats, or an InputError naming ``where``."""
    try:
        vals = np.array([float(x) for x in fields], dtype=np.float64)
    except ValueError as exc:
        raise InputError(f"{where}: {exc}") from None
    if not np.all(np.isfinite(vals)):
        raise InputError(f"{where}: numbers must be finite, got {' '.join(fields)}")
    return vals


def _check_intrinsics(K: np.ndarray, where: str) -> None:
    if K[0, 0] <= 0 or K[1, 1] <= 0 or abs(K[2, 2]) < 1e-12 or abs(np.linalg.det(K)) < 1e-12:
        raise InputError(f"{where}: the intrinsics are degenerate (focal lengths must be positive), K = {K.tolist()}")


def parse_middlebury_par(text: str, *, source: str = "*_par.txt") -> list[tuple[str, np.ndarray, np.ndarray]]:
    """The rows of a Middlebury camera file's text: a count, then per image its name, K (9), R (9), t (3)."""
    rows = []
    lines = text.split("\n")
    for n, line in enumerate(lines[1:], start=2):
        parts = line.split()
        if not parts:
            continue
        where = f"{source}, line {n}"
        if len(parts) != 22:
            raise InputError(f"{where}: expected an image name and 21 numbers, got {len(parts)} fields")
        vals = _numbers(parts[1:], where)
        K = vals[:9].reshape(3, 3)
        _check_intrinsics(K, where)
        R = vals[9:18].reshape(3, 3)
        if np.abs(R @ R.T - np.eye(3)).max() > 1e-3 or np.linalg.det(R) < 0:
            raise InputError(f"{where}: R is not a rotation")
        E = np.eye(4)
        E[:3, :3] = R
        E[:3, 3] = vals[18:21]
        rows.append((parts[0], K, E))
    return rows


def _readme_box(d: Path) -> tuple | None:
    """The bounding box a data set's README states, grown by 5%, if it states one."""
    for readme in sorted(d.glob("README*")):
        nums = re.findall(r"\(\s*(-?[\d.]+)\s+(-?[\d.]+)\s+(-?[\d.]+)\s*\)", readme.read_text(errors="replace"))
        if len(nums) >= 2:
            lo, hi = np.array(nums[0], float), np.array(nums[1], float)
            pad = 0.05 * (hi - lo)
            return (lo - pad, hi + pad)
    return None


def box_around_focus(E: np.ndarray) -> tuple:
    """The point nearest every optical axis, and a box a third of the mean camera distance wide."""
    R, t = E[:, :3, :3], E[:, :3, 3]
    C = -np.einsum("vji,vj->vi", R, t)
    axes = R[:, 2, :]
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for c, a in zip(C, axes):
        P = np.eye(3) - np.outer(a, a)
        A += P
        b += P @ c
    focus = np.linalg.lstsq(A, b, rcond=None)[0]
    half = np.linalg.norm(C - focus, axis=1).mean() / 6.0
    return (focus - half, focus + half)


def load_middlebury(directory, *, threshold: float = 0.19, dilate: int = 10, erode: int = 7) -> ViewSet:
    """A Middlebury multi-view folder (``*_par.txt`` beside the photos).

    Masks follow the data set's README: brightest channel above ``threshold``, dilated by
    ``dilate`` px, holes filled, eroded by ``erode`` px. ``good_views`` on the result lists the
    views in ``*_good_silhouette_images.txt`` when that file exists.
    """
    d = Path(directory)
    pars = sorted(d.glob("*_par.txt"))
    if not pars:
        raise InputError(f"{d} holds no Middlebury *_par.txt file")
    rows = read_middlebury_par(pars[0])
    if not rows:
        raise InputError(f"{pars[0]} lists no cameras")
    K, E, masks, images, names = [], [], [], [], []
    for name, k, e in rows:
        p = d / name
        if not p.exists():
            raise InputError(f"{pars[0]} names {name}, which is not in {d}")
        img = read_image(p)[..., :3]
        if img.shape[-1] == 1:
            img = np.repeat(img, 3, axis=-1)
        K.append(k)
        E.append(e)
        names.append(name)
        images.append(img)
        masks.append(threshold_mask(img, threshold=threshold, dilate=dilate, erode=erode))
    E = np.array(E)
    views = ViewSet(K=K, world_to_cam=E, masks=masks, images=images, bbox=_readme_box(d) or box_around_focus(E), names=names)
    good = sorted(d.glob("*_good_silhouette_images.txt"))
    if good:
        listed = set(good[0].read_text().split())
        views.good_views = [i for i, n in enumerate(names) if n in listed or Path(n).stem in listed]
    return views


# ---------------------------------------------------------------- COLMAP text models


def _quat_to_rot(qw, qx, qy, qz) -> np.ndarray:
    q = np.array([qw, qx, qy, qz], float)
    norm = np.linalg.norm(q)
    if not np.isfinite(norm) or norm < 1e-12:
        raise InputError(f"the rotation quaternion ({qw}, {qx}, {qy}, {qz}) has no direction")
    w, x, y, z = q / norm
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _rot_to_quat(R: np.ndarray) -> np.ndarray:
    """The unit quaternion (w, x, y, z) of a rotation matrix, w >= 0 (Shepperd's method: the
    largest of the four squares first, so no division by a small number)."""
    R = np.asarray(R, np.float64)
    squares = np.array([1 + np.trace(R), 1 + R[0, 0] - R[1, 1] - R[2, 2], 1 - R[0, 0] + R[1, 1] - R[2, 2],
                        1 - R[0, 0] - R[1, 1] + R[2, 2]])
    k = int(np.argmax(squares))
    r = np.sqrt(squares[k]) / 2
    d = 4 * r
    if k == 0:
        q = [r, (R[2, 1] - R[1, 2]) / d, (R[0, 2] - R[2, 0]) / d, (R[1, 0] - R[0, 1]) / d]
    elif k == 1:
        q = [(R[2, 1] - R[1, 2]) / d, r, (R[0, 1] + R[1, 0]) / d, (R[0, 2] + R[2, 0]) / d]
    elif k == 2:
        q = [(R[0, 2] - R[2, 0]) / d, (R[0, 1] + R[1, 0]) / d, r, (R[1, 2] + R[2, 1]) / d]
    else:
        q = [(R[1, 0] - R[0, 1]) / d, (R[0, 2] + R[2, 0]) / d, (R[1, 2] + R[2, 1]) / d, r]
    q = np.array(q)
    return -q if q[0] < 0 else q


def save_colmap(views: ViewSet, directory) -> Path:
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
        q = _rot_to_quat(E[:3, :3])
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


# Parameters per camera model, and where the distortion terms start.
COLMAP_MODELS = {"SIMPLE_PINHOLE": (3, 3), "PINHOLE": (4, 4), "SIMPLE_RADIAL": (4, 3), "RADIAL": (5, 3),
                 "OPENCV": (8, 4)}


def parse_colmap_cameras(text: str, *, source: str = "cameras.txt") -> dict:
    """camera id -> (K, width, height) from a COLMAP cameras.txt's text; distortion is refused."""
    cams = {}
    for n, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        where = f"{source}, line {n}"
        p = line.split()
        if len(p) < 4:
            raise InputError(f"{where}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS..., got {line[:80]!r}")
        kind = p[1]
        if kind not in COLMAP_MODELS:
            raise InputError(f"{where}: camera model {kind[:40]!r} is not one of {', '.join(COLMAP_MODELS)}")
        count, distortion_from = COLMAP_MODELS[kind]
        head = _numbers([p[0], p[2], p[3]], where)
        if np.any(head != np.round(head)) or head[0] < 0 or head[1] < 1 or head[2] < 1 or head.max() > 2 ** 31:
            raise InputError(f"{where}: the camera id, width and height must be whole numbers (size at least 1)")
        params = _numbers(p[4:], where)
        if len(params) != count:
            raise InputError(f"{where}: the {kind} model takes {count} parameters, got {len(params)}")
        if np.any(np.abs(params[distortion_from:]) > 1e-12):
            raise InputError(f"{where}: camera {int(head[0])} uses the {kind} model with distortion; undistort the "
                             f"images first (colmap image_undistorter) so every camera is PINHOLE")
        if kind in ("PINHOLE", "OPENCV"):
            fx, fy, cx, cy = params[:4]
        else:
            fx, cx, cy = params[:3]
            fy = fx
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], float)
        _check_intrinsics(K, where)
        cams[int(head[0])] = (K, int(head[1]), int(head[2]))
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
        vals = _numbers(p[:9], where)
        if vals[8] != round(vals[8]):
            raise InputError(f"{where}: the camera id must be a whole number, got {p[8]}")
        try:
            R = _quat_to_rot(*vals[1:5])
        except InputError as exc:
            raise InputError(f"{where}: {exc}") from None
        e = np.eye(4)
        e[:3, :3] = R
        e[:3, 3] = vals[5:8]
        rows.append((" ".join(p[9:]), int(vals[8]), e))
        i += 2
    return rows


def _colmap_lines(path: Path):
    for line in path.read_text(errors="replace").splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            yield line


def colmap_rows(directory) -> tuple[Path, list[tuple[str, np.ndarray, np.ndarray, Path]]]:
    """The model folder of a COLMAP text model (cameras.txt and images.txt at the top or in
    sparse/0/) and its images as (name, K, world_to_cam, photo path), photos in images/."""
    d = Path(directory)
    model = d if (d / "cameras.txt").exists() else d / "sparse" / "0"
    if not (model / "cameras.txt").exists() or not (model / "images.txt").exists():
        raise InputError(f"{d} has no COLMAP cameras.txt and images.txt (at the top or in sparse/0/)")
    cams = parse_colmap_cameras((model / "cameras.txt").read_text(errors="replace"), source=str(model / "cameras.txt"))
    rows = []
    for name, cid, e in parse_colmap_images((model / "images.txt").read_text(errors="replace"),
                                            source=str(model / "images.txt")):
        if cid not in cams:
            raise InputError(f"COLMAP image {name} refers to camera {cid}, which cameras.txt lacks")
        img_path = d / "images" / name
        if not img_path.exists():
            raise InputError(f"COLMAP image {name} is not in {d / 'images'}")
        rows.append((name, cams[cid][0], e, img_path))
    if not rows:
        raise InputError(f"{model / 'images.txt'} lists no images")
    return model, rows


def load_colmap(directory) -> ViewSet:
    """A COLMAP text model: cameras.txt and images.txt at the top or in sparse/0/, photos in
    images/, masks in masks/ as "<image name>.png". Only undistorted pinhole models are taken."""
    d = Path(directory)
    model, rows = colmap_rows(d)
    K, E, masks, images, names = [], [], [], [], []
    for name, k, e, img_path in rows:
        img = read_image(img_path)
        mask_path = d / "masks" / f"{name}.png"
        if mask_path.exists():
            mask = mask_from_image(read_image(mask_path))
        elif img.shape[-1] == 4:
            mask = mask_from_image(img)
        else:
            raise InputError(f"no mask for COLMAP image {name}: expected {mask_path} or an alpha channel")
        rgb = rgb_of(img)
        K.append(k); E.append(e); names.append(name); images.append(rgb); masks.append(mask)
    bbox = None
    pts_file = model / "points3D.txt"
    if pts_file.exists():
        rows = [line.split()[1:4] for line in _colmap_lines(pts_file)]
        if any(len(r) != 3 for r in rows):
            raise InputError(f"{pts_file}: every point needs POINT3D_ID X Y Z ...")
        pts = _numbers([x for r in rows for x in r], str(pts_file)).reshape(-1, 3)
        if len(pts) >= 8:
            lo, hi = np.percentile(pts, 2, axis=0), np.percentile(pts, 98, axis=0)
            pad = 0.15 * (hi - lo)
            bbox = (lo - pad, hi + pad)
    if bbox is None:
        bbox = box_around_focus(np.array(E))
    return ViewSet(K=K, world_to_cam=E, masks=masks, images=images, bbox=bbox, names=names)


# ---------------------------------------------------------------- NeRF synthetic (transforms.json)

# Blender's camera axes (x right, y up, looking down -z) to OpenCV's (x right, y down, looking down +z).
_BLENDER_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])


def load_nerf_synthetic(directory, *, split: str = "train", box=((-1.5, -1.5, -1.5), (1.5, 1.5, 1.5))) -> ViewSet:
    """Views of a NeRF-synthetic folder: ``transforms_<split>.json`` (``camera_angle_x``, one
    camera-to-world ``transform_matrix`` per frame, in Blender's camera axes) and RGBA photos.

    The mask is the alpha: 0 (below 0.05) is background, 1 (above 0.95) object, the
    anti-aliased edge between unknown. The default box is the data set's scene bounds.
    """
    import json

    d = Path(directory)
    path = d / f"transforms_{split}.json"
    if not path.exists():
        raise InputError(f"{path} does not exist (split {split!r})")
    try:
        meta = json.loads(path.read_text())
        angle = float(meta["camera_angle_x"])
        frames = list(meta["frames"])
    except (ValueError, KeyError, TypeError) as exc:
        raise InputError(f"{path}: not a NeRF transforms file ({exc})") from exc
    if not frames:
        raise InputError(f"{path} lists no frames")
    if not 0.0 < angle < np.pi:
        raise InputError(f"{path}: camera_angle_x must be in (0, pi) radians, got {angle}")
    Ks, Es, masks, images, names = [], [], [], [], []
    for i, frame in enumerate(frames):
        where = f"{path.name} frame {i}"
        try:
            c2w = np.asarray(frame["transform_matrix"], dtype=np.float64)
            name = str(frame["file_path"])
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"{where}: {exc}") from exc
        if c2w.shape != (4, 4) or not np.all(np.isfinite(c2w)):
            raise InputError(f"{where}: transform_matrix must be a finite 4x4 matrix")
        photo = d / (name + ".png") if not name.lower().endswith(".png") else d / name
        img = read_image(photo)
        if img.shape[-1] != 4:
            raise InputError(f"{photo} has no alpha channel: the mask comes from it")
        h, w = img.shape[:2]
        f = 0.5 * w / np.tan(0.5 * angle)
        Ks.append(np.array([[f, 0.0, w / 2.0], [0.0, f, h / 2.0], [0.0, 0.0, 1.0]]))
        Es.append(np.linalg.inv(c2w @ _BLENDER_TO_OPENCV))
        alpha = img[..., 3]
        mask = np.full(alpha.shape, 128, np.uint8)
        mask[alpha < 0.05] = BACKGROUND
        mask[alpha > 0.95] = OBJECT
        masks.append(mask)
        images.append(np.ascontiguousarray(img[..., :3], dtype=np.float32))
        names.append(Path(name).name)
    return ViewSet(K=np.stack(Ks), world_to_cam=np.stack(Es), masks=masks, images=images, bbox=box, names=names)


# ---------------------------------------------------------------- dispatch


def load_views(path_or_name, **options) -> ViewSet:
    """Load views from a view-set folder, a Middlebury folder, a COLMAP model, a NeRF-synthetic
    folder (``transforms_train.json``; option ``split``) or ``sample:NAME``.

    ``sample:NAME`` renders a :mod:`volrecon.synthetic` scene; options ``views`` and ``size``
    pass through (``sample:sphere`` has 36 views of 400x300 by default).
    """
    s = os.fspath(path_or_name)
    if s.startswith("sample:"):
        from .synthetic import make_scene

        return make_scene(s.split(":", 1)[1], **options)
    d = Path(s)
    if not d.exists():
        raise InputError(f"{d} does not exist")
    if d.is_file() and d.name == "views.json":
        d = d.parent
    if not d.is_dir():
        raise InputError(f"{d} is not a folder of views")
    if (d / "views.json").exists():
        return _load_viewset_dir(d)
    if any(d.glob("*_par.txt")):
        return load_middlebury(d, **options)
    if (d / "cameras.txt").exists() or (d / "sparse" / "0" / "cameras.txt").exists():
        return load_colmap(d)
    if any(d.glob("transforms_*.json")):
        return load_nerf_synthetic(d, **options)
    raise InputError(f"{d} holds neither views.json, a Middlebury *_par.txt, a COLMAP text model nor a NeRF "
                     "transforms_*.json")
