"""Numpy twins of the kernels' projection and texture sampling (references for tests)."""

from __future__ import annotations

import numpy as np


def project_points(P: np.ndarray, points: np.ndarray, *, z_min: float):
    """Pixel (u, y), depth z and an in-front flag of world points through a 3x4 matrix; points
    behind ``z_min`` get u = y = -1 (outside every image)."""
    q = points @ P[:, :3].T + P[:, 3]
    z = q[:, 2]
    front = z > z_min
    safe = np.where(front, z, 1.0)
    return np.where(front, q[:, 0] / safe, -1.0), np.where(front, q[:, 1] / safe, -1.0), z, front


def bilinear(image: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear samples of a (H, W) or (H, W, C) array at texel coordinates (centres at integers),
    the edge texels repeated beyond the border: the numpy twin of the kernels' sampling."""
    h, w = image.shape[:2]
    x0f, y0f = np.floor(x), np.floor(y)
    ax, ay = x - x0f, y - y0f
    x0 = np.clip(x0f.astype(int), 0, w - 1)
    x1 = np.clip(x0f.astype(int) + 1, 0, w - 1)
    y0 = np.clip(y0f.astype(int), 0, h - 1)
    y1 = np.clip(y0f.astype(int) + 1, 0, h - 1)
    if image.ndim == 3:
        ax, ay = ax[:, None], ay[:, None]
    return ((image[y0, x0] * (1 - ax) + image[y0, x1] * ax) * (1 - ay)
            + (image[y1, x0] * (1 - ax) + image[y1, x1] * ax) * ay)
