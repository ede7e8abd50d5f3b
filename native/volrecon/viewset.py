"""Calibrated views: intrinsics, extrinsics, masks and photos, validated once.

Masks follow one three-state convention throughout the solver: 0 is certainly background,
255 is certainly object, any other value is unknown and constrains nothing.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from .errors import InputError

BACKGROUND = 0
OBJECT = 255
UNKNOWN = 128


def _view_name(names: Sequence[str] | None, index: int) -> str:
    if names is not None and index < len(names):
        return f"view {index} ({names[index]})"
    return f"view {index}"


def box_to_world_matrix(bbox: Any) -> np.ndarray:
    """Return the 4x4 matrix that maps the unit cube [-1, 1]^3 onto the reconstruction box.

    Parameters
    ----------
    bbox : (lo, hi) pair of 3-vectors, or a 4x4 box-to-world matrix
        An axis-aligned world box, or the ``matrix_world`` of a Blender cube object.
    """
    if bbox is None:
        raise InputError("no reconstruction box: pass bbox=(lo, hi) or a 4x4 box-to-world matrix")
    arr = np.asarray(bbox, dtype=np.float64)
    if arr.shape == (4, 4):
        if not np.all(np.isfinite(arr)):
            raise InputError("the box matrix has non-finite entries")
        if not np.allclose(arr[3], [0, 0, 0, 1]):
            raise InputError(f"the box matrix's last row must be (0, 0, 0, 1), got {arr[3].tolist()}")
        axes = arr[:3, :3]
        lengths = np.linalg.norm(axes, axis=0)
        if np.any(lengths <= 0):
            raise InputError(f"the box has a zero-length axis (scale {lengths.tolist()})")
        unit = axes / lengths
        if np.abs(unit.T @ unit - np.eye(3)).max() > 1e-4:
            raise InputError("the box object is sheared: its axes must be at right angles")
        return arr.copy()
    if arr.shape == (2, 3):
        lo, hi = arr
        if not np.all(np.isfinite(arr)):
            raise InputError(f"the box corners must be finite, got lo={lo.tolist()} hi={hi.tolist()}")
        if np.any(hi <= lo):
            raise InputError(f"the box must have hi > lo on every axis, got lo={lo.tolist()} hi={hi.tolist()}")
        out = np.eye(4)
        out[:3, :3] = np.diag((hi - lo) / 2.0)
        out[:3, 3] = (hi + lo) / 2.0
        return out
    raise InputError(f"bbox must be (lo, hi) or a 4x4 matrix, got an array of shape {arr.shape}")


def _packed(arrays: list[np.ndarray], dtype) -> tuple[np.ndarray, list[np.ndarray]]:
    """``arrays`` copied one after another into one flat buffer, and each as a view of it."""
    flat = np.empty(sum(a.size for a in arrays), dtype)
    views, at = [], 0
    for a in arrays:
        window = flat[at:at + a.size].reshape(a.shape)
        window[...] = a
        views.append(window)
        at += a.size
    return flat, views


@dataclass
class ViewSet:
    """A set of calibrated views of one object.

    Parameters
    ----------
    K : (V, 3, 3) array_like
        Pixel intrinsics per view.
    world_to_cam : (V, 4, 4) array_like
        OpenCV-convention extrinsics (x right, y down, z forward).
    masks : sequence of (H, W) uint8 or bool arrays
        0 background, 255 object, anything else unknown. Bool masks map to 0/255.
    images : sequence of (H, W, 3) float arrays in [0, 1], optional
        sRGB-encoded photos, each the size of its mask.
    bbox : (lo, hi) or 4x4 matrix
        The reconstruction box (see :func:`box_to_world_matrix`).
    names : sequence of str, optional
        A name per view, used in messages and reports.
    ground_truth : object, optional
        Anything with ``occupancy(grid)`` and ``mesh()`` (vertices, faces); enables IoU and chamfer.
    """

    K: Any
    world_to_cam: Any
    masks: Any
    images: Any = None
    bbox: Any = None
    names: Any = None
    ground_truth: Any = None
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        K = np.array(self.K, dtype=np.float64)
        E = np.array(self.world_to_cam, dtype=np.float64)
        self.names = _checked_cameras(K, E, self.names)
        n = K.shape[0]
        if self.masks is None or len(self.masks) != n:
            got = 0 if self.masks is None else len(self.masks)
            raise InputError(f"{got} masks for {n} views: every view needs a mask")
        masks = []
        for i, m in enumerate(self.masks):
            who = _view_name(self.names, i)
            m = np.asarray(m)
            if m.ndim != 2 or min(m.shape) == 0:
                raise InputError(f"{who}: a mask must be a 2-D (H, W) array, got shape {m.shape}")
            if m.dtype == bool:
                m = np.where(m, OBJECT, BACKGROUND).astype(np.uint8)
            elif m.dtype != np.uint8:
                raise InputError(f"{who}: masks must be uint8 (0 background, 255 object) or bool, got {m.dtype}")
            masks.append(np.ascontiguousarray(m))
        if all(not np.any(m != BACKGROUND) for m in masks):
            raise InputError("all masks are empty: every pixel of every view is background")
        images = None
        if self.images is not None:
            if len(self.images) != n:
                raise InputError(f"{len(self.images)} images for {n} views")
            images = []
            for i, img in enumerate(self.images):
                who = _view_name(self.names, i)
                img = np.asarray(img)
                if img.ndim != 3 or img.shape[2] not in (3, 4):
                    raise InputError(f"{who}: an image must be (H, W, 3), got shape {img.shape}")
                if img.shape[:2] != masks[i].shape:
                    raise InputError(f"{who}: image is {img.shape[1]}x{img.shape[0]} but its mask is "
                                     f"{masks[i].shape[1]}x{masks[i].shape[0]}")
                rgb = np.ascontiguousarray(img[..., :3], dtype=np.float32)
                bad = int(np.count_nonzero(~np.isfinite(rgb).all(axis=2)))
                if bad:
                    raise InputError(f"{who}: {bad} pixel(s) of the image are NaN or infinite")
                images.append(rgb)
        # One buffer each for all masks and all photos, the views' arrays windows into it: the
        # kernels read them flat, and on the CPU they then need no copy (``resident``).
        self._flat_masks, masks = _packed(masks, np.uint8)
        self._flat_images = None
        if images is not None:
            self._flat_images, images = _packed(images, np.float32)
        self.K, self.world_to_cam, self.masks, self.images = K, E, masks, images
        self.box_to_world = box_to_world_matrix(self.bbox)
        self._cameras = CameraSet(K=K, world_to_cam=E, image_sizes=self.image_sizes, box_to_world=self.box_to_world,
                                  names=self.names)

    def __len__(self) -> int:
        return self.K.shape[0]

    def box_corners(self) -> np.ndarray:
        """(8, 3) world corners of the reconstruction box."""
        return self._cameras.box_corners()

    def with_box(self, bbox) -> "ViewSet":
        """The same views with another reconstruction box (nothing copied, no cache carried over)."""
        import dataclasses

        return dataclasses.replace(self, bbox=bbox, _cache={})

    @property
    def image_sizes(self) -> list[list[int]]:
        """[width, height] per view."""
        return [[int(m.shape[1]), int(m.shape[0])] for m in self.masks]

    def view_name(self, index: int) -> str:
        return _view_name(self.names, index)

    def projection_matrices(self) -> np.ndarray:
        """(V, 3, 4) pixel projection matrices K [R | t]."""
        return self._cameras.projection_matrices()

    def camera_centers(self) -> np.ndarray:
        """(V, 3) camera centres in world coordinates."""
        return self._cameras.camera_centers()

    @property
    def cameras(self) -> "CameraSet":
        """The pixel-free part of this view set."""
        return self._cameras


@dataclass(frozen=True)
class CameraSet:
    """The pixel-free part of a view set: cameras, image sizes and the box. Everything that can be
    checked before a photo is read or a camera rendered works on this."""

    K: np.ndarray
    world_to_cam: np.ndarray
    image_sizes: list  # [width, height] per view
    box_to_world: np.ndarray
    names: list

    @classmethod
    def of(cls, K, world_to_cam, image_sizes, bbox, names=None) -> "CameraSet":
        """Checked cameras: the same rules as :class:`ViewSet`'s, without masks."""
        K = np.array(K, dtype=np.float64)
        E = np.array(world_to_cam, dtype=np.float64)
        names = _checked_cameras(K, E, names)
        sizes = [[int(w), int(h)] for w, h in image_sizes]
        if len(sizes) != len(K):
            raise InputError(f"{len(sizes)} image sizes for {len(K)} views")
        if any(w <= 0 or h <= 0 for w, h in sizes):
            bad = next(i for i, (w, h) in enumerate(sizes) if w <= 0 or h <= 0)
            raise InputError(f"{_view_name(names, bad)}: its image is {sizes[bad][0]}x{sizes[bad][1]} pixels")
        return cls(K=K, world_to_cam=E, image_sizes=sizes, box_to_world=box_to_world_matrix(bbox), names=names)

    def __len__(self) -> int:
        return self.K.shape[0]

    def view_name(self, index: int) -> str:
        return _view_name(self.names, index)

    def projection_matrices(self) -> np.ndarray:
        """(V, 3, 4) pixel projection matrices K [R | t]."""
        return self.K @ self.world_to_cam[:, :3, :]

    def camera_centers(self) -> np.ndarray:
        """(V, 3) camera centres in world coordinates."""
        R = self.world_to_cam[:, :3, :3]
        t = self.world_to_cam[:, :3, 3]
        return -np.einsum("vji,vj->vi", R, t)

    def box_corners(self) -> np.ndarray:
        """(8, 3) world corners of the reconstruction box."""
        unit = np.array([[sx, sy, sz, 1.0] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        return (unit @ self.box_to_world.T)[:, :3]

    @property
    def num_pixels(self) -> int:
        return int(sum(w * h for w, h in self.image_sizes))


def _checked_cameras(K: np.ndarray, E: np.ndarray, names) -> list[str]:
    """The views' names, after checking every camera's matrices (InputError naming the view)."""
    if K.ndim != 3 or K.shape[1:] != (3, 3):
        raise InputError(f"K must have shape (V, 3, 3), got {K.shape}")
    n = K.shape[0]
    if n == 0:
        raise InputError("no views: the view set has no cameras")
    if E.shape != (n, 4, 4):
        raise InputError(f"world_to_cam must have shape ({n}, 4, 4) to match K, got {E.shape}")
    names = None if names is None else [str(s) for s in names]
    if names is not None and len(names) != n:
        raise InputError(f"{len(names)} names for {n} views")
    names = names or [f"view{i}" for i in range(n)]
    for i in range(n):
        who = _view_name(names, i)
        if not np.all(np.isfinite(K[i])) or not np.all(np.isfinite(E[i])):
            raise InputError(f"{who}: camera matrices contain NaN or infinity")
        if K[i, 0, 0] <= 0 or K[i, 1, 1] <= 0:
            raise InputError(f"{who}: focal lengths must be positive, got fx={K[i,0,0]}, fy={K[i,1,1]}")
        if not np.allclose(K[i, 2], [0, 0, 1]):
            raise InputError(f"{who}: K's last row must be (0, 0, 1), got {K[i, 2].tolist()}")
        R = E[i, :3, :3]
        if np.abs(R @ R.T - np.eye(3)).max() > 1e-4 or np.linalg.det(R) < 0:
            raise InputError(f"{who}: world_to_cam's rotation is not a proper rotation")
    return names
