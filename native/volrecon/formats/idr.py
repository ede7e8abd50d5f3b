"""IDR and NeuS captures: cameras.npz (or cameras_sphere.npz) beside image/ and mask/.

Conventions: ``world_mat_i`` is the 3x4 (or 4x4) projection K [R | t] of view i in pixels,
corner-origin as ours; ``scale_mat_i`` maps the unit sphere that holds the object into the world,
so the box is ``scale_mat_0`` applied to [-1, 1]^3 (a box-to-world matrix). The views are the
sorted photos of image/ in order; masks are the sorted files of mask/ in the same order
(IDR's DTU names them 000.png while the photos are 000000.png). The projection is split into K
and a rotation by an RQ decomposition with K's diagonal positive.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from .common import CameraModel, Shot, check_intrinsics, check_rotation, rigid
from .images import IMAGE_SUFFIXES

CAMERA_FILES = ("cameras_sphere.npz", "cameras.npz", "cameras_large.npz")


def decompose_projection(P: np.ndarray, where: str) -> tuple[np.ndarray, np.ndarray]:
    """K (K[2, 2] = 1, positive diagonal) and world_to_cam of a 3x4 projection matrix."""
    P = np.asarray(P, np.float64)[:3, :4]
    M = P[:, :3]
    if not np.all(np.isfinite(P)) or abs(np.linalg.det(M)) < 1e-12:
        raise InputError(f"{where}: the projection matrix is singular or not finite")
    # RQ of M from the QR of its rows reversed: M = K R with K upper triangular.
    flip = np.eye(3)[::-1]
    q, r = np.linalg.qr((flip @ M).T)
    K = flip @ r.T @ flip
    R = flip @ q.T
    signs = np.diag(np.sign(np.diag(K)))
    K, R = K @ signs, signs @ R
    t = np.linalg.solve(K, P[:, 3])
    if np.linalg.det(R) < 0:  # the projection was given up to sign: -P is the same camera
        R, t = -R, -t
    K = K / K[2, 2]
    check_intrinsics(K, where)
    check_rotation(R, where)
    return K, rigid(R, t)


def _sorted_images(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES) if folder.is_dir() else []


def camera_file(d: Path) -> Path | None:
    return next((d / f for f in CAMERA_FILES if (d / f).is_file()), None)


def read_idr(d: Path) -> CameraModel:
    """The shots of an IDR/NeuS folder, the box from its scale matrix."""
    path = camera_file(d)
    if path is None:
        raise InputError(f"{d} has no {' or '.join(CAMERA_FILES)}")
    try:
        cams = dict(np.load(path))
    except (OSError, ValueError) as exc:
        raise InputError(f"cannot read {path}: {exc}") from None
    photos = _sorted_images(d / "image") or _sorted_images(d / "images")
    masks = _sorted_images(d / "mask") or _sorted_images(d / "masks")
    if not photos:
        raise InputError(f"{d} has {path.name} but no photos in image/")
    count = sum(1 for k in cams if k.startswith("world_mat_") and not k.startswith("world_mat_inv"))
    if count != len(photos):
        raise InputError(f"{path.name} has {count} world_mat_i but image/ holds {len(photos)} photos")
    if masks and len(masks) != len(photos):
        raise InputError(f"mask/ holds {len(masks)} masks but image/ holds {len(photos)} photos")
    shots = []
    for i, photo in enumerate(photos):
        where = f"{path.name} world_mat_{i}"
        if f"world_mat_{i}" not in cams:
            raise InputError(f"{path.name} has no world_mat_{i} (for {photo.name})")
        K, E = decompose_projection(cams[f"world_mat_{i}"], where)
        shots.append(Shot(name=photo.name, K=K, world_to_cam=E, photo=photo, mask=masks[i] if masks else None))
    bounds = None
    if "scale_mat_0" in cams:
        S = np.asarray(cams["scale_mat_0"], np.float64)
        if S.shape != (4, 4) or not np.all(np.isfinite(S)):
            raise InputError(f"{path.name}: scale_mat_0 must be a finite 4x4 matrix")
        bounds = S
    return CameraModel(format="IDR/NeuS cameras.npz", source=path, shots=shots, bounds=bounds, root=d)
