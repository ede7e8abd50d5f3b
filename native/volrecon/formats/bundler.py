"""Bundler: bundle.out (v0.3) and the list of its photos (list.txt, or bundle.out's own folder's
list), as Bundler, VisualSFM and RealityCapture export it.

Conventions, following Bundler's manual: a camera is ``f k1 k2``, R (3 rows) and t, with
X_cam = R X + t in Bundler's camera axes (x right, y up, looking down -z), turned into OpenCV's;
the image origin is the image centre with y up, so u = w/2 + x and v = h/2 - y in ours. The
radial distortion 1 + k1 r^2 + k2 r^4 acts on the projection before the focal length (r in
units of f) and is undone. A camera with f = 0 was not reconstructed and is left out. The
points give the box.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from .common import CameraModel, Shot, check_rotation, numbers, points_box, rigid
from .distortion import Distortion
from .images import image_size

_BUNDLER_TO_OPENCV = np.diag([1.0, -1.0, -1.0])


def bundle_files(d: Path) -> tuple[Path, Path] | None:
    """bundle.out and its list of photos in ``d`` (or d/bundle/), or None."""
    for folder in (d, d / "bundle"):
        outs = sorted(folder.glob("*.out"))
        if outs:
            for lst in (folder / "list.txt", d / "list.txt", outs[0].with_suffix(".list.txt"),
                        folder / "bundle.list.txt"):
                if lst.is_file():
                    return outs[0], lst
    return None


def _photo(d: Path, entry: str) -> Path:
    p = Path(entry)
    for base in (d, d.parent):
        if (base / p).is_file():
            return base / p
    return d / p


def read_bundler(d: Path) -> CameraModel:
    found = bundle_files(d)
    if found is None:
        raise InputError(f"{d} has no Bundler *.out with a list.txt beside it")
    out, lst = found
    lines = [ln for ln in out.read_text(errors="replace").splitlines() if ln.strip() and not ln.startswith("#")]
    photos = [ln.split()[0] for ln in lst.read_text(errors="replace").splitlines() if ln.strip()]
    if not lines:
        raise InputError(f"{out} is empty")
    head = numbers(lines[0].split()[:2], f"{out.name}, line 1")
    n_cams, n_points = int(head[0]), int(head[1])
    if n_cams != len(photos):
        raise InputError(f"{out.name} has {n_cams} cameras but {lst.name} lists {len(photos)} photos")
    if len(lines) < 1 + 5 * n_cams:
        raise InputError(f"{out.name} ends before its {n_cams} cameras do")
    shots, skipped = [], 0
    for i in range(n_cams):
        block = lines[1 + 5 * i: 6 + 5 * i]
        where = f"{out.name} camera {i} ({photos[i]})"
        vals = numbers(" ".join(block).split(), where)
        if len(vals) != 15:
            raise InputError(f"{where}: expected f k1 k2, three rows of R and t (15 numbers), got {len(vals)}")
        f, k1, k2 = vals[:3]
        if f == 0:
            skipped += 1
            continue
        if f < 0:
            raise InputError(f"{where}: the focal length must be positive, got {f}")
        R, t = vals[3:12].reshape(3, 3), vals[12:15]
        check_rotation(R, where)
        photo = _photo(out.parent, photos[i])
        if not photo.is_file():
            raise InputError(f"{where}: its photo {photo} does not exist")
        w, h = image_size(photo)
        K = np.array([[f, 0.0, w / 2.0], [0.0, f, h / 2.0], [0.0, 0.0, 1.0]])
        shots.append(Shot(name=photo.name, K=K, world_to_cam=rigid(_BUNDLER_TO_OPENCV @ R, _BUNDLER_TO_OPENCV @ t),
                          photo=photo, distortion=Distortion.of(k=(k1, k2), where=where)))
    if not shots:
        raise InputError(f"{out} has no reconstructed camera (every f is 0)")
    points = []
    at = 1 + 5 * n_cams
    for _ in range(n_points):
        if at + 2 >= len(lines):
            break
        xyz = lines[at].split()
        if len(xyz) == 3:
            points.append(xyz)
        at += 3  # position, colour, view list
    try:
        bounds = points_box(np.array(points, np.float64)) if points else None
    except ValueError:
        bounds = None
    notes = [f"{skipped} cameras were not reconstructed (f = 0) and are left out"] if skipped else []
    return CameraModel(format="Bundler bundle.out", source=out, shots=shots, bounds=bounds, root=d, notes=notes)
