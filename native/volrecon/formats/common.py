"""What every camera format reads into: shots (a name, K, world_to_cam, where the photo is, its
distortion) and the model's bounds; and the number checks the parsers share."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError
from .distortion import Distortion


@dataclass
class Shot:
    """One calibrated photo of a camera model, in the solver's conventions (OpenCV axes, pixel
    (0, 0) the top-left pixel's corner)."""

    name: str
    K: np.ndarray
    world_to_cam: np.ndarray
    photo: Path
    distortion: Distortion | None = None
    mask: Path | None = None  # a mask file the format names; else the usual places are searched


@dataclass
class CameraModel:
    """The shots of one camera file or folder, and the box its own data bounds (or None)."""

    format: str
    source: Path
    shots: list[Shot]
    bounds: object = None  # (lo, hi) or a 4x4 box-to-world matrix
    root: Path | None = None  # the data set's folder, where masks/ may sit
    notes: list[str] = field(default_factory=list)

    @property
    def world_to_cam(self) -> np.ndarray:
        return np.array([s.world_to_cam for s in self.shots])


def rigid(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The 4x4 world_to_cam of a rotation and translation."""
    E = np.eye(4)
    E[:3, :3] = R
    E[:3, 3] = t
    return E


def check_rotation(R: np.ndarray, where: str) -> None:
    if not np.all(np.isfinite(R)) or np.abs(R @ R.T - np.eye(3)).max() > 1e-3 or np.linalg.det(R) < 0:
        raise InputError(f"{where}: the rotation is not a rotation matrix ({np.round(R, 4).tolist()})")


def points_box(points: np.ndarray, *, pad: float = 0.15) -> tuple | None:
    """A box around a point cloud's 2nd-98th percentiles (an SfM cloud has outliers), grown by
    ``pad`` of its size; None for fewer than 8 points."""
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if len(pts) < 8:
        return None
    lo, hi = np.percentile(pts, 2, axis=0), np.percentile(pts, 98, axis=0)
    grow = pad * (hi - lo) + 1e-9 * np.abs(hi - lo).max()
    return (lo - grow, hi + grow)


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


def numbers(fields, where: str) -> np.ndarray:
    """Fields as finite floats, or an InputError naming ``where``."""
    try:
        vals = np.array([float(x) for x in fields], dtype=np.float64)
    except ValueError as exc:
        raise InputError(f"{where}: {exc}") from None
    if not np.all(np.isfinite(vals)):
        raise InputError(f"{where}: numbers must be finite, got {' '.join(fields)}")
    return vals


def check_intrinsics(K: np.ndarray, where: str) -> None:
    if K[0, 0] <= 0 or K[1, 1] <= 0 or abs(K[2, 2]) < 1e-12 or abs(np.linalg.det(K)) < 1e-12:
        raise InputError(f"{where}: the intrinsics are degenerate (focal lengths must be positive), K = {K.tolist()}")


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


def quat_to_rot(qw, qx, qy, qz) -> np.ndarray:
    q = np.array([qw, qx, qy, qz], float)
    norm = np.linalg.norm(q)
    if not np.isfinite(norm) or norm < 1e-12:
        raise InputError(f"the rotation quaternion ({qw}, {qx}, {qy}, {qz}) has no direction")
    w, x, y, z = q / norm
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def rot_to_quat(R: np.ndarray) -> np.ndarray:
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
