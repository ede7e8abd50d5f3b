"""Where a view's mask comes from: the photo (alpha, a mask file beside it, threshold, chroma key)
or a Mask datablock drawn at the current frame."""

from __future__ import annotations

from pathlib import Path

import bpy
import numpy as np

import volrecon as vr
from volrecon import spline_mask
from volrecon.formats.images import chroma_key_mask, mask_from_image, read_image, threshold_mask


def photo_mask(img: np.ndarray, path: Path, options) -> np.ndarray:
    """The mask of one photo (``path``: where it lives, for mask files beside it) by the chosen mode."""
    mode = options.mask_mode
    if mode == "ALPHA":
        if img.shape[-1] != 4:
            raise vr.InputError(f"photo {path.name} has no alpha channel; choose another mask source")
        return mask_from_image(img)
    if mode == "MASK_FILE":
        folder = path.parent
        cands = [path.with_name(path.stem + "_mask.png"), folder / "masks" / f"{path.name}.png",
                 folder / "masks" / f"{path.stem}.png", folder.parent / "masks" / f"{path.name}.png"]
        found = next((c for c in cands if c.exists()), None)
        if found is None:
            raise vr.InputError(f"no mask for {path.name}: looked for {', '.join(c.name for c in cands)}")
        return mask_from_image(read_image(found))
    if mode == "CHROMA":
        from skimage.color import rgb2hsv

        hue = float(rgb2hsv(np.array([[options.key_color]], np.float64))[0, 0, 0])
        return chroma_key_mask(img, key_hue=hue, hue_tolerance=options.key_tolerance)
    if mode == "THRESHOLD":
        return threshold_mask(img, threshold=options.threshold, dilate=options.dilate, erode=0)
    if mode == "DATABLOCK":
        raise vr.InputError("mask datablocks are drawn per frame of footage: choose the Footage view source, "
                            "or another mask source for still views")
    raise vr.InputError(f"unknown mask mode {mode!r}: use ALPHA, MASK_FILE, THRESHOLD, CHROMA or DATABLOCK")


def mask_layers(mask) -> list:
    """A Mask datablock's visible layers as plain arrays, at the current frame."""
    layers = []
    for layer in mask.layers:
        if layer.hide_render:
            continue
        splines = []
        for s in layer.splines:
            pts = list(s.points)
            splines.append(spline_mask.Spline(
                co=np.array([p.co[:] for p in pts]), handle_left=np.array([p.handle_left[:] for p in pts]),
                handle_right=np.array([p.handle_right[:] for p in pts]), feather=np.array([p.weight for p in pts]),
                cyclic=s.use_cyclic, fill=s.use_fill))
        layers.append(spline_mask.Layer(splines=splines, alpha=layer.alpha, blend=layer.blend, invert=layer.invert,
                                        falloff=layer.falloff, fill_holes=layer.use_fill_holes))
    return layers


def datablock_mask(mask_name: str, size) -> np.ndarray:
    """The named Mask datablock rasterised at the current frame as a view's mask."""
    mask = bpy.data.masks.get(mask_name)
    if mask is None:
        raise vr.InputError(f"there is no mask datablock named {mask_name!r}")
    evaluated = mask.evaluated_get(bpy.context.evaluated_depsgraph_get())  # animation and tracking parents
    return spline_mask.silhouette(spline_mask.rasterize(mask_layers(evaluated), size))
