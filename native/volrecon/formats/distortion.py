"""Lens distortion the camera formats state, and undoing it: each photo and mask is resampled to
the pinhole camera with the same K, so the solver's one camera model holds for every format.

One model covers what COLMAP (SIMPLE_RADIAL, RADIAL, OPENCV, FULL_OPENCV), Meshroom (radial1,
radial3, brown), Metashape (k1-k4, p1-p2) and Bundler (k1, k2) write, on normalised image
coordinates x = X/Z, y = Y/Z and r^2 = x^2 + y^2:

    radial = (1 + k1 r^2 + k2 r^4 + k3 r^6 + k4 r^8) / (1 + k5 r^2 + k6 r^4 + k7 r^6)
    x_d = x radial + 2 p1 x y + p2 (r^2 + 2 x^2)
    y_d = y radial + p1 (r^2 + 2 y^2) + 2 p2 x y

(OpenCV's tangential convention; Metashape's P1 and P2 are swapped into it when read).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..viewset import UNKNOWN


@dataclass(frozen=True)
class Distortion:
    radial: tuple = ()  # k1, k2, k3, k4 of the numerator
    rational: tuple = ()  # k5, k6, k7 of the denominator (FULL_OPENCV's k4, k5, k6)
    tangential: tuple = (0.0, 0.0)  # p1, p2, OpenCV's convention

    @classmethod
    def of(cls, *, k=(), rational=(), p1=0.0, p2=0.0, where: str = "camera") -> "Distortion | None":
        """The distortion of these terms, or None when every term is zero."""
        terms = np.array([*k, *rational, p1, p2], np.float64)
        if not np.all(np.isfinite(terms)):
            raise InputError(f"{where}: the distortion terms must be finite, got {terms.tolist()}")
        if not np.any(terms):
            return None
        return cls(radial=tuple(float(x) for x in k), rational=tuple(float(x) for x in rational),
                   tangential=(float(p1), float(p2)))

    def apply(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distorted normalised coordinates of undistorted ones."""
        r2 = x * x + y * y
        num, power = np.ones_like(r2), np.ones_like(r2)
        for k in self.radial:
            power = power * r2
            num = num + k * power
        den, power = np.ones_like(r2), np.ones_like(r2)
        for k in self.rational:
            power = power * r2
            den = den + k * power
        radial = num / den
        p1, p2 = self.tangential
        return (x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
                y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y)


def distorted_pixels(K: np.ndarray, distortion: Distortion, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """For each pixel centre of the undistorted (pinhole ``K``) image of ``size`` (w, h), where it
    lies in the distorted photo, in pixel coordinates (corner of the top-left pixel at 0)."""
    w, h = size
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    Kinv = np.linalg.inv(K)
    x = Kinv[0, 0] * u + Kinv[0, 1] * v + Kinv[0, 2]
    y = Kinv[1, 1] * v + Kinv[1, 2]
    xd, yd = distortion.apply(x, y)
    return K[0, 0] * xd + K[0, 1] * yd + K[0, 2], K[1, 1] * yd + K[1, 2]


def undistort_view(K: np.ndarray, distortion: Distortion | None, photo: np.ndarray | None,
                   mask: np.ndarray) -> tuple[np.ndarray | None, np.ndarray]:
    """The photo (bilinear) and mask (nearest) as the pinhole camera ``K`` sees them.

    Pixels whose distorted position falls outside the photo get an unknown mask value and a
    black photo: nothing was seen there.
    """
    if distortion is None:
        return photo, mask
    from scipy.ndimage import map_coordinates

    h, w = mask.shape
    ud, vd = distorted_pixels(np.asarray(K, np.float64), distortion, (w, h))
    # map_coordinates samples at integer pixel centres; ours are at +0.5.
    rows, cols = vd - 0.5, ud - 0.5
    outside = (ud < 0) | (vd < 0) | (ud >= w) | (vd >= h) | ~np.isfinite(ud) | ~np.isfinite(vd)
    rows, cols = np.where(outside, 0.0, rows), np.where(outside, 0.0, cols)
    out_mask = map_coordinates(mask, [rows, cols], order=0, mode="nearest").astype(np.uint8)
    out_mask[outside] = UNKNOWN
    out_photo = None
    if photo is not None:
        out_photo = np.stack([map_coordinates(photo[..., c], [rows, cols], order=1, mode="nearest")
                              for c in range(photo.shape[-1])], axis=-1).astype(np.float32)
        out_photo[outside] = 0.0
    return out_photo, out_mask
