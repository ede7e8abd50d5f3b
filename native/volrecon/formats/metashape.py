"""Agisoft Metashape (and PhotoScan) cameras.xml, as File > Export Cameras writes it.

Conventions, following Agisoft's manual (appendix "Camera models"): a camera's ``transform`` is
4x4 camera-to-chunk, OpenCV axes; the chunk's (or, since 1.6, its component's) ``transform``
maps chunk to world as X = s R x + T. A ``frame`` sensor's calibration: ``f`` (and ``b1``
affinity, ``b2`` skew) in pixels, ``cx cy`` offsets from the image centre, pixel (0, 0) the
top-left corner as ours; ``k1``-``k4`` radial and ``p1 p2`` tangential with Agisoft's order
(its P1 is OpenCV's p2). Fisheye, spherical and cylindrical sensors are refused. The chunk's
``region`` (centre, size, rotation) is the box. Photos are found beside the file (or in images/)
by each camera's ``label``.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from ..errors import InputError
from .common import CameraModel, Shot, check_intrinsics, rigid
from .distortion import Distortion
from .images import IMAGE_SUFFIXES


def _floats(node, where: str, count: int) -> np.ndarray:
    try:
        vals = np.array([float(x) for x in (node.text or "").split()], np.float64)
    except ValueError as exc:
        raise InputError(f"{where}: {exc}") from None
    if len(vals) != count or not np.all(np.isfinite(vals)):
        raise InputError(f"{where}: expected {count} finite numbers, got {(node.text or '').strip()[:80]!r}")
    return vals


def _number(node, tag: str, default: float = 0.0) -> float:
    child = node.find(tag) if node is not None else None
    if child is None or child.text is None:
        return default
    try:
        return float(child.text)
    except ValueError:
        raise InputError(f"cameras.xml: <{tag}> is not a number: {child.text!r}") from None


def _chunk_to_world(node, where: str) -> np.ndarray:
    """The 4x4 chunk-to-world similarity of a <transform> with rotation, translation and scale."""
    out = np.eye(4)
    if node is None:
        return out
    R = _floats(node.find("rotation"), f"{where} rotation", 9).reshape(3, 3) if node.find("rotation") is not None \
        else np.eye(3)
    T = _floats(node.find("translation"), f"{where} translation", 3) if node.find("translation") is not None \
        else np.zeros(3)
    s = _number(node, "scale", 1.0)
    out[:3, :3], out[:3, 3] = s * R, T
    return out


def _sensor(node, where: str) -> tuple[np.ndarray, Distortion | None]:
    kind = node.get("type", "frame")
    if kind != "frame":
        raise InputError(f"{where}: sensor type {kind!r} is not one volrecon reads (frame); undistort the photos "
                         "in Metashape (Export > Undistort Photos) and use a frame camera")
    res = node.find("resolution")
    calib = node.find("calibration")
    if res is None or calib is None:
        raise InputError(f"{where}: the sensor has no resolution or no calibration (align the photos first)")
    w, h = float(res.get("width", 0)), float(res.get("height", 0))
    f = _number(calib, "f")
    cx, cy = _number(calib, "cx"), _number(calib, "cy")
    b1, b2 = _number(calib, "b1"), _number(calib, "b2")
    K = np.array([[f + b1, b2, w / 2.0 + cx], [0.0, f, h / 2.0 + cy], [0.0, 0.0, 1.0]])
    check_intrinsics(K, where)
    # The distortion acts on x' before the affinity and skew are applied, as K does here.
    dist = Distortion.of(k=[_number(calib, k) for k in ("k1", "k2", "k3", "k4")],
                         p1=_number(calib, "p2"), p2=_number(calib, "p1"), where=where)
    return K, dist


def _photo(d: Path, label: str) -> Path | None:
    for folder in (d, d / "images", d / "photos"):
        p = folder / label
        if p.is_file():
            return p
        for suffix in IMAGE_SUFFIXES + tuple(s.upper() for s in IMAGE_SUFFIXES):
            if (folder / (label + suffix)).is_file():
                return folder / (label + suffix)
    return None


def read_metashape(path: Path) -> CameraModel:
    """The shots of a Metashape cameras.xml: its aligned cameras (those with a transform)."""
    path = Path(path)
    try:
        root = ET.parse(path).getroot()
    except (OSError, ET.ParseError) as exc:
        raise InputError(f"cannot read {path} as Metashape XML: {exc}") from None
    chunk = root.find("chunk") if root.tag == "document" else root
    if chunk is None or chunk.find("cameras") is None:
        raise InputError(f"{path} has no <chunk> with <cameras>: not a Metashape camera export")
    sensors = {s.get("id"): s for s in chunk.iter("sensor")}
    components = {c.get("id"): c for c in chunk.iter("component")}
    chunk_world = _chunk_to_world(chunk.find("transform"), f"{path.name} chunk transform")
    shots, unaligned = [], 0
    for cam in chunk.find("cameras").iter("camera"):
        label = cam.get("label", cam.get("id", "?"))
        where = f"{path.name} camera {label!r}"
        node = cam.find("transform")
        if node is None or cam.get("enabled", "true") in ("false", "0"):
            unaligned += 1
            continue
        sensor = sensors.get(cam.get("sensor_id"))
        if sensor is None:
            raise InputError(f"{where}: sensor {cam.get('sensor_id')} is not in the file")
        K, dist = _sensor(sensor, f"{path.name} sensor {sensor.get('label', sensor.get('id'))!r}")
        to_world = chunk_world
        comp = components.get(cam.get("component_id"))
        if comp is not None and comp.find("transform") is not None:
            to_world = _chunk_to_world(comp.find("transform"), f"{where} component transform")
        cam_to_world = to_world @ _floats(node, f"{where} transform", 16).reshape(4, 4)
        M = cam_to_world[:3, :3]
        s = np.cbrt(np.linalg.det(M))
        if not s > 1e-12:
            raise InputError(f"{where}: its transform is singular or mirrored")
        R_c2w = M / s
        if np.abs(R_c2w.T @ R_c2w - np.eye(3)).max() > 1e-3:
            raise InputError(f"{where}: its transform is not a rotation, a translation and a scale")
        photo = _photo(path.parent, label)
        if photo is None:
            raise InputError(f"{where}: no photo named {label!r} beside {path.name} or in images/")
        shots.append(Shot(name=photo.name, K=K, world_to_cam=rigid(R_c2w.T, -R_c2w.T @ cam_to_world[:3, 3]),
                          photo=photo, distortion=dist))
    if not shots:
        raise InputError(f"{path} has no aligned camera ({unaligned} without a transform)")
    bounds = None
    owner = next(iter(components.values())) if components else None
    region = owner.find("region") if owner is not None else None
    region = region if region is not None else chunk.find("region")
    if region is not None and region.find("center") is not None and region.find("size") is not None:
        centre = _floats(region.find("center"), f"{path.name} region center", 3)
        size = _floats(region.find("size"), f"{path.name} region size", 3)
        R = _floats(region.find("R"), f"{path.name} region R", 9).reshape(3, 3) if region.find("R") is not None \
            else np.eye(3)
        if np.all(size > 0):
            local = np.eye(4)
            local[:3, :3], local[:3, 3] = R @ np.diag(size / 2.0), centre
            owner_transform = owner.find("transform") if owner is not None else None
            region_world = (_chunk_to_world(owner_transform, f"{path.name} component transform")
                            if owner_transform is not None else chunk_world)
            bounds = region_world @ local
    notes = [f"{unaligned} cameras are not aligned and are left out"] if unaligned else []
    return CameraModel(format="Metashape cameras.xml", source=path, shots=shots, bounds=bounds, root=path.parent,
                       notes=notes)
