"""Middlebury multi-view folders: ``*_par.txt`` (a count, then per photo its name, K, R and t in
OpenCV's axes) beside the photos, and the bounding box the README states."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..viewset import ViewSet
from .common import CameraModel, Shot, box_around_focus, check_intrinsics, numbers
from .images import read_image, rgb_of, threshold_mask


def read_middlebury_par(path) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """Rows of a Middlebury ``*_par.txt``: (image name, K, world_to_cam)."""
    return parse_middlebury_par(Path(path).read_text(errors="replace"), source=str(path))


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
        vals = numbers(parts[1:], where)
        K = vals[:9].reshape(3, 3)
        check_intrinsics(K, where)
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


def read_middlebury(d: Path) -> CameraModel:
    """The shots of a Middlebury folder; its README's box as bounds when it states one."""
    pars = sorted(Path(d).glob("*_par.txt"))
    if not pars:
        raise InputError(f"{d} holds no Middlebury *_par.txt file")
    rows = read_middlebury_par(pars[0])
    if not rows:
        raise InputError(f"{pars[0]} lists no cameras")
    shots = []
    for name, K, E in rows:
        if not (d / name).is_file():
            raise InputError(f"{pars[0]} names {name}, which is not in {d}")
        shots.append(Shot(name=name, K=K, world_to_cam=E, photo=d / name))
    return CameraModel(format="Middlebury *_par.txt", source=pars[0], shots=shots, bounds=_readme_box(d), root=d)


def load_middlebury(directory, *, threshold: float = 0.19, dilate: int = 10, erode: int = 7) -> ViewSet:
    """A Middlebury multi-view folder (``*_par.txt`` beside the photos).

    Masks follow the data set's README: brightest channel above ``threshold``, dilated by
    ``dilate`` px, holes filled, eroded by ``erode`` px. ``good_views`` on the result lists the
    views in ``*_good_silhouette_images.txt`` when that file exists.
    """
    d = Path(directory)
    model = read_middlebury(d)
    images, masks = [], []
    for shot in model.shots:
        img = rgb_of(read_image(shot.photo))
        images.append(img)
        masks.append(threshold_mask(img, threshold=threshold, dilate=dilate, erode=erode))
    E, names = model.world_to_cam, [s.name for s in model.shots]
    views = ViewSet(K=[s.K for s in model.shots], world_to_cam=E, masks=masks, images=images,
                    bbox=model.bounds if model.bounds is not None else box_around_focus(E), names=names)
    good = sorted(d.glob("*_good_silhouette_images.txt"))
    if good:
        listed = set(good[0].read_text().split())
        views.good_views = [i for i, n in enumerate(names) if n in listed or Path(n).stem in listed]
    return views
