"""Meshroom (AliceVision) cameras.sfm, the JSON SfMData its StructureFromMotion node writes.

Conventions, following AliceVision's own reader: a pose's ``rotation`` is R (world to camera)
stored column by column, and ``center`` the camera centre, so world_to_cam = [R | -R C]; camera
axes are OpenCV's. Pixel coordinates are taken as ours: AliceVision's principal point is an
offset from (w/2, h/2), the image centre when (0, 0) is the top-left corner. The focal length is ``pxFocalLength`` (file versions before 1.2.2) or ``focalLength``
in mm over ``sensorWidth`` times the width (with ``pixelRatio``); the principal point is
absolute before version 1.2.1 and an offset from the image centre since. Distortion of the
pinhole types (radial1, radial3, brown) is undone; fisheye types are refused. ``structure``
landmarks give the box. Photos are at each view's ``path``, or beside the file by name.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import InputError
from .common import CameraModel, Shot, check_intrinsics, check_rotation, points_box, rigid
from .distortion import Distortion

PINHOLE_TYPES = ("pinhole", "radial1", "radial3", "brown", "3deradial4", "3deanamorphic4")


def _version(meta: dict) -> tuple:
    try:
        return tuple(int(x) for x in meta.get("version", ["1", "0", "0"]))
    except (TypeError, ValueError):
        return (1, 0, 0)


def _intrinsic(it: dict, version: tuple, where: str) -> tuple[np.ndarray, Distortion | None, tuple[int, int]]:
    kind = str(it.get("type", "pinhole"))
    if kind not in PINHOLE_TYPES[:4]:
        raise InputError(f"{where}: intrinsic type {kind!r} is not one volrecon reads ({', '.join(PINHOLE_TYPES[:4])}); "
                         "undistort the photos with Meshroom's ExportAnimatedCamera or PrepareDenseScene first")
    try:
        w, h = int(it["width"]), int(it["height"])
        pp = np.array([float(x) for x in it["principalPoint"]], np.float64)
        if version < (1, 2, 1):
            pp = pp - (w / 2.0, h / 2.0)
        if version < (1, 2, 0):
            fx = fy = float(it["pxFocalLength"])
        elif version < (1, 2, 2):
            fx, fy = (float(x) for x in it["pxFocalLength"])
        else:
            fx = float(it["focalLength"]) / float(it.get("sensorWidth", 36.0)) * w
            ratio = float(it.get("pixelRatio", 1.0))
            fy = fx * ratio if version >= (1, 2, 5) else fx / ratio
        params = [float(x) for x in it.get("distortionParams", [])]
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"{where}: {exc!r} in the intrinsic") from None
    K = np.array([[fx, 0.0, w / 2.0 + pp[0]], [0.0, fy, h / 2.0 + pp[1]], [0.0, 0.0, 1.0]])
    check_intrinsics(K, where)
    if kind == "radial1":
        dist = Distortion.of(k=params[:1], where=where)
    elif kind == "radial3":
        dist = Distortion.of(k=params[:3], where=where)
    elif kind == "brown":
        k1, k2, k3, t1, t2 = (params + [0.0] * 5)[:5]
        dist = Distortion.of(k=(k1, k2, k3), p1=t1, p2=t2, where=where)
    else:
        dist = None
    return K, dist, (w, h)


def read_meshroom(path: Path) -> CameraModel:
    """The shots of a Meshroom cameras.sfm (the views that have a pose)."""
    path = Path(path)
    try:
        meta = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"cannot read {path} as Meshroom SfMData JSON: {exc}") from None
    version = _version(meta)
    intrinsics = {str(it.get("intrinsicId")): it for it in meta.get("intrinsics", [])}
    poses = {str(p.get("poseId")): p for p in meta.get("poses", [])}
    shots, unposed = [], []
    for view in meta.get("views", []):
        where = f"{path.name} view {view.get('viewId')}"
        raw = str(view.get("path", ""))
        pose = poses.get(str(view.get("poseId")))
        if pose is None:
            unposed.append(Path(raw.replace("\\", "/")).name)
            continue
        it = intrinsics.get(str(view.get("intrinsicId")))
        if it is None:
            raise InputError(f"{where}: intrinsic {view.get('intrinsicId')} is not in the file")
        K, dist, _ = _intrinsic(it, version, where)
        try:
            transform = pose["pose"]["transform"]
            R = np.array([float(x) for x in transform["rotation"]], np.float64).reshape(3, 3).T
            C = np.array([float(x) for x in transform["center"]], np.float64)
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"{where}: its pose has no rotation and center ({exc!r})") from None
        check_rotation(R, where)
        photo = Path(raw)
        if not photo.is_file():
            photo = path.parent / Path(raw.replace("\\", "/")).name
        if not photo.is_file():
            raise InputError(f"{where}: its photo {raw} is not there, nor beside {path.name}")
        shots.append(Shot(name=photo.name, K=K, world_to_cam=rigid(R, -R @ C), photo=photo, distortion=dist))
    if not shots:
        raise InputError(f"{path} has no view with a pose ({len(unposed)} without): run StructureFromMotion first")
    points = [lm["X"] for lm in meta.get("structure", []) if "X" in lm]
    try:
        bounds = points_box(np.array(points, np.float64)) if points else None
    except (TypeError, ValueError):
        bounds = None
    notes = [f"{len(unposed)} views have no pose and are left out"] if unposed else []
    return CameraModel(format="Meshroom cameras.sfm", source=path, shots=shots, bounds=bounds, root=path.parent,
                       notes=notes)
