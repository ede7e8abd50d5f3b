"""A view set's cameras and masks kept on a device between solves (cached on the view set)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .device import Device, warp
from .viewset import ViewSet


@dataclass
class DeviceViews:
    """The view set's cameras and masks resident on one device (cached per view set)."""

    device: Device
    num_views: int
    proj: object
    image_size: object
    masks: object
    mask_offset: object
    sizes: np.ndarray  # host copy, (V, 2) width, height


def upload_views(views: ViewSet, device: Device) -> DeviceViews:
    """Copy cameras and masks to ``device`` once per view set."""
    key = ("device_views", device.name)
    if key in views._cache:
        return views._cache[key]
    wp = warp()
    proj = views.projection_matrices().reshape(len(views), 12).astype(np.float32)
    sizes = np.array(views.image_sizes, dtype=np.int32)
    counts = sizes[:, 0].astype(np.int64) * sizes[:, 1]
    offsets = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    flat = np.concatenate([m.ravel() for m in views.masks])
    dv = DeviceViews(
        device=device,
        num_views=len(views),
        proj=wp.array(proj, dtype=wp.float32, device=device.name),
        image_size=wp.array(sizes, dtype=wp.int32, device=device.name),
        masks=wp.array(flat, dtype=wp.uint8, device=device.name),
        mask_offset=wp.array(offsets, dtype=wp.int64, device=device.name),
        sizes=sizes,
    )
    views._cache[key] = dv
    return dv
