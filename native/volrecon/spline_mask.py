"""Rasterise rotoscoped masks: layers of filled Bezier splines with feather, as Blender's Mask
datablocks hold them (the add-on copies them out as plain arrays; no bpy here).

Mask space is Blender's: the frame's width spans x in [0, 1], y grows upwards, and the shorter
side is squeezed about 0.5 so that one unit is the same length along both axes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import InputError

BLENDS = ("MERGE_ADD", "MERGE_SUBTRACT", "ADD", "SUBTRACT", "LIGHTEN", "DARKEN", "MUL", "REPLACE", "DIFFERENCE")
# Feather falloff: t is 1 on the spline and 0 on the feather's outer edge.
FALLOFFS = {
    "SMOOTH": lambda t: t * t * (3.0 - 2.0 * t),
    "SPHERE": lambda t: np.sqrt(np.clip(2.0 * t - t * t, 0.0, 1.0)),
    "ROOT": np.sqrt,
    "INVERSE_SQUARE": lambda t: t * (2.0 - t),
    "SHARP": lambda t: t * t,
    "LINEAR": lambda t: t,
}


@dataclass
class Spline:
    """One spline: control points ``co`` (n, 2) with their Bezier handles (n, 2) each, and a
    feather width per point (mask units, outwards)."""

    co: np.ndarray
    handle_left: np.ndarray
    handle_right: np.ndarray
    feather: np.ndarray | None = None
    cyclic: bool = True
    fill: bool = True


@dataclass
class Layer:
    splines: list = field(default_factory=list)
    alpha: float = 1.0
    blend: str = "MERGE_ADD"
    invert: bool = False
    falloff: str = "SMOOTH"
    fill_holes: bool = False  # overlapping splines cut holes in each other (even-odd)


def bezier_outline(spline: Spline, *, samples_per_segment: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """Points along the closed spline (k, 2) and the feather width at each, in mask space."""
    co = np.asarray(spline.co, np.float64).reshape(-1, 2)
    left = np.asarray(spline.handle_left, np.float64).reshape(-1, 2)
    right = np.asarray(spline.handle_right, np.float64).reshape(-1, 2)
    n = len(co)
    feather = np.zeros(n) if spline.feather is None else np.asarray(spline.feather, np.float64).reshape(n)
    t = np.linspace(0.0, 1.0, samples_per_segment, endpoint=False)[:, None]
    pts, widths = [], []
    for i in range(n if spline.cyclic else n - 1):
        j = (i + 1) % n
        p0, c0, c1, p1 = co[i], right[i], left[j], co[j]
        pts.append((1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * c0 + 3 * (1 - t) * t ** 2 * c1 + t ** 3 * p1)
        widths.append((1 - t[:, 0]) * feather[i] + t[:, 0] * feather[j])
    return np.concatenate(pts), np.concatenate(widths)


def mask_to_pixels(points: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Mask-space points as (column, row) pixel coordinates of a (w, h) frame, row 0 on top."""
    w, h = size
    x, y = points[:, 0].copy(), points[:, 1].copy()
    if w > h:
        y = (y - 0.5) * (w / h) + 0.5
    elif h > w:
        x = (x - 0.5) * (h / w) + 0.5
    return np.stack([x * w, h - y * h], axis=1)


def _fill(polygon_px: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Pixels whose centres lie inside the polygon (even-odd)."""
    from skimage.draw import polygon

    out = np.zeros(shape, bool)
    # skimage puts pixel (r, c)'s centre at (r, c); ours is at (r + 0.5, c + 0.5).
    rr, cc = polygon(polygon_px[:, 1] - 0.5, polygon_px[:, 0] - 0.5, shape)
    out[rr, cc] = True
    return out


def _outward_offset(points: np.ndarray, widths: np.ndarray) -> np.ndarray:
    """The closed outline moved outwards by ``widths`` along its normals."""
    tangent = np.roll(points, -1, axis=0) - np.roll(points, 1, axis=0)
    normal = np.stack([tangent[:, 1], -tangent[:, 0]], axis=1)
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
    x, y = points[:, 0], points[:, 1]
    clockwise = np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) < 0
    return points + (normal if not clockwise else -normal) * widths[:, None]


def _spline_value(spline: Spline, size, falloff) -> np.ndarray:
    from scipy.ndimage import distance_transform_edt

    w, h = size
    points, widths = bezier_outline(spline)
    inside = _fill(mask_to_pixels(points, size), (h, w))
    value = inside.astype(np.float32)
    if np.any(widths > 0):
        outer = _fill(mask_to_pixels(_outward_offset(points, widths), size), (h, w)) | inside
        band = outer & ~inside
        if band.any():
            to_inside = distance_transform_edt(~inside)
            to_outside = distance_transform_edt(outer)
            t = to_outside[band] / np.maximum(to_outside[band] + to_inside[band], 1e-9)
            value[band] = falloff(np.clip(t, 0.0, 1.0))
    return value


def _layer_value(layer: Layer, size) -> np.ndarray:
    w, h = size
    falloff = FALLOFFS[layer.falloff]
    value = np.zeros((h, w), np.float32)
    for spline in layer.splines:
        if not spline.fill or len(spline.co) < 3:
            continue  # an open or degenerate spline bounds no area
        v = _spline_value(spline, size, falloff)
        value = np.abs(value - v) if layer.fill_holes else np.maximum(value, v)
    return 1.0 - value if layer.invert else value


def rasterize(layers, size: tuple[int, int]) -> np.ndarray:
    """The mask's value in [0, 1] at each pixel of a (w, h) frame, (h, w) float32, row 0 on top.

    Layers combine in order, each by its blend mode as Blender's compositor does.
    """
    w, h = (int(s) for s in size)
    if w < 1 or h < 1:
        raise InputError(f"a mask frame must have pixels, got {w}x{h}")
    value = np.zeros((h, w), np.float32)
    for number, layer in enumerate(layers):
        if layer.blend not in BLENDS:
            raise InputError(f"mask layer {number}: unknown blend {layer.blend!r}; known: {', '.join(BLENDS)}")
        if layer.falloff not in FALLOFFS:
            raise InputError(f"mask layer {number}: unknown falloff {layer.falloff!r}")
        v = _layer_value(layer, (w, h))
        alpha = float(layer.alpha)
        if layer.blend != "REPLACE":
            v = v * alpha
        if layer.blend == "MERGE_ADD":
            value = value + v * (1.0 - value)
        elif layer.blend == "MERGE_SUBTRACT":
            value = value - v * value
        elif layer.blend == "ADD":
            value = value + v
        elif layer.blend == "SUBTRACT":
            value = value - v
        elif layer.blend == "LIGHTEN":
            value = np.maximum(value, v)
        elif layer.blend == "DARKEN":
            value = np.minimum(value, v)
        elif layer.blend == "MUL":
            value = value * v
        elif layer.blend == "REPLACE":
            value = value * (1.0 - alpha) + v * alpha
        else:
            value = np.abs(value - v)
        value = np.clip(value, 0.0, 1.0)
    return value.astype(np.float32)


def silhouette(value: np.ndarray) -> np.ndarray:
    """A rasterised mask as a view's mask: 255 object, 0 background, the feather in between unknown."""
    return np.round(np.clip(value, 0.0, 1.0) * 255.0).astype(np.uint8)
