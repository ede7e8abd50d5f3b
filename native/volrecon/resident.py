"""A view set on a device: one array of :class:`~volrecon.kernels.common.Camera` structs, the
masks and (when a stage needs them) the photos, each uploaded once and cached on the view set."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .device import Device, host_array_on, warp
from .viewset import ViewSet


def camera_records(views) -> np.ndarray:
    """The views' cameras as a structured array of the Camera struct's fields (host side)."""
    from .kernels.common import Camera

    n = len(views)
    proj = np.zeros((n, 4, 4), np.float32)
    proj[:, :3] = views.projection_matrices()
    proj[:, 3, 3] = 1.0
    R = views.world_to_cam[:, :3, :3]
    rays = np.einsum("vji,vjk->vik", R, np.linalg.inv(views.K))  # R^T K^-1
    sizes = np.array(views.image_sizes, dtype=np.int64).reshape(n, 2)
    counts = sizes[:, 0] * sizes[:, 1]
    cams = np.zeros(n, dtype=np.dtype(Camera.numpy_dtype()))
    cams["proj"] = proj
    cams["rays"] = rays.astype(np.float32)
    cams["centre"] = views.camera_centers().astype(np.float32)
    cams["focal"] = np.sqrt(views.K[:, 0, 0] * views.K[:, 1, 1])
    cams["width"], cams["height"] = sizes[:, 0], sizes[:, 1]
    cams["pixel_offset"] = np.concatenate([[0], np.cumsum(counts)[:-1]])
    return cams


@dataclass
class DeviceViews:
    """The view set resident on one device (cached per view set and device)."""

    device: Device
    views: ViewSet = field(repr=False)
    num_views: int
    cameras: object  # wp.array of kernels.common.Camera
    masks: object  # flat uint8, view after view
    sizes: np.ndarray  # host copy, (V, 2) width, height
    offsets: np.ndarray  # host copy, (V,) first pixel of each view
    _images: object = None

    @property
    def num_pixels(self) -> int:
        return int((self.sizes[:, 0].astype(np.int64) * self.sizes[:, 1]).sum())

    @property
    def images(self):
        """All photos as one flat array of RGB, view after view (uploaded on first use)."""
        if self._images is None:
            self._images = host_array_on(self.views._flat_images.reshape(-1, 3), self.device, warp().vec3)
        return self._images

    def per_pixel(self, flat: np.ndarray) -> list[np.ndarray]:
        """A flat per-pixel host array cut into one (H, W) image per view."""
        return [flat[o:o + w * h].reshape(h, w) for o, (w, h) in zip(self.offsets, self.sizes)]


def upload_views(views: ViewSet, device: Device) -> DeviceViews:
    """The cameras and masks on ``device``, copied once per view set."""
    key = ("device_views", device.name)
    if key in views._cache:
        return views._cache[key]
    wp = warp()
    from .kernels.common import Camera

    records = camera_records(views)
    dv = DeviceViews(
        device=device,
        views=views,
        num_views=len(views),
        cameras=wp.array(records, dtype=Camera, device=device.name),
        masks=host_array_on(views._flat_masks, device, wp.uint8),
        sizes=np.array(views.image_sizes, dtype=np.int32),
        offsets=records["pixel_offset"].copy(),
    )
    views._cache[key] = dv
    return dv
