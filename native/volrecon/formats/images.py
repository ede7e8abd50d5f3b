"""Photos and masks from disk: reading, the three-state mask convention, keyed and thresholded
silhouettes, and where the tools people use put a photo's mask."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from ..viewset import BACKGROUND, OBJECT

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".exr")


def read_image(path) -> np.ndarray:
    """An image file as float32 in [0, 1], (H, W, C) with C in 1..4 (as stored, not linearised)."""
    from skimage import io

    try:
        img = io.imread(str(path))
    except Exception as exc:  # imageio raises many kinds; the user needs the path
        raise InputError(f"cannot read image {path}: {exc}") from exc
    if img.ndim == 2:
        img = img[..., None]
    if img.dtype == np.uint8:
        return img.astype(np.float32) / 255.0
    if img.dtype == np.uint16:
        return img.astype(np.float32) / 65535.0
    return np.clip(img.astype(np.float32), 0.0, 1.0)


def image_size(path) -> tuple[int, int]:
    """(width, height) of an image file, from its header."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            return im.size
    except (OSError, ValueError) as exc:
        raise InputError(f"cannot read image {path}: {exc}") from None


def rgb_of(img: np.ndarray) -> np.ndarray:
    """The colour channels of a read image: its first three, or a grey one repeated."""
    return img[..., :3] if img.shape[-1] >= 3 else np.repeat(img[..., :1], 3, axis=-1)


def mask_from_image(img: np.ndarray, *, threshold: float = 0.5) -> np.ndarray:
    """A mask image (grey or its alpha/first channel) to the 0/255/unknown convention.

    Values exactly 0 or 1 are certain; a mid-grey stored value (as 128/255) stays unknown.
    """
    ch = img[..., 3] if img.shape[-1] == 4 else img[..., 0]
    out = np.where(ch >= threshold, OBJECT, BACKGROUND).astype(np.uint8)
    unknown = np.abs(ch - 128.0 / 255.0) < 0.5 / 255.0
    out[unknown] = 128
    return out


def threshold_mask(img: np.ndarray, *, threshold: float, dilate: int = 0, erode: int = 0,
                   fill_holes: bool = True) -> np.ndarray:
    """Silhouette of an object on a dark background: brightest channel above ``threshold``,
    then dilated and eroded by discs of the given radii (pixels)."""
    from scipy import ndimage
    from skimage.morphology import disk

    fg = img[..., :3].max(axis=-1) > threshold
    if dilate > 0:
        fg = ndimage.binary_dilation(fg, structure=disk(dilate))
    if fill_holes:
        fg = ndimage.binary_fill_holes(fg)
    if erode > 0:
        fg = ndimage.binary_erosion(fg, structure=disk(erode), border_value=1)
    return np.where(fg, OBJECT, BACKGROUND).astype(np.uint8)


def chroma_key_mask(img: np.ndarray, *, key_hue: float = 1.0 / 3.0, hue_tolerance: float = 0.08,
                    min_saturation: float = 0.3, min_value: float = 0.15, edge: int = 2,
                    largest_only: bool = True) -> np.ndarray:
    """Silhouette of an object before a coloured screen, keyed in HSV (skimage.color).

    Parameters
    ----------
    img : (H, W, 3+) float array in [0, 1]
    key_hue : float
        The screen's hue in [0, 1) (green 1/3, blue 2/3).
    hue_tolerance, min_saturation, min_value : float
        A pixel is screen when its hue is within the tolerance of the key (on the hue circle)
        and it is saturated and bright enough to have a hue at all.
    edge : int
        Pixels within this many of the silhouette's outline are marked unknown (128): spill
        and blur make them neither, and an unknown pixel constrains nothing.
    largest_only : bool
        Keep only the largest object region (drops specks the keying left).

    Returns
    -------
    (H, W) uint8 mask: 0 background, 255 object, 128 unknown.
    """
    from scipy import ndimage
    from skimage.color import rgb2hsv
    from skimage.measure import label
    from skimage.morphology import disk

    rgb = np.clip(np.asarray(img, np.float64)[..., :3], 0.0, 1.0)
    hsv = rgb2hsv(rgb)
    dh = np.abs(hsv[..., 0] - key_hue % 1.0)
    dh = np.minimum(dh, 1.0 - dh)
    screen = (dh <= hue_tolerance) & (hsv[..., 1] >= min_saturation) & (hsv[..., 2] >= min_value)
    obj = ndimage.binary_fill_holes(~screen)
    if largest_only and obj.any():
        labels = label(obj, connectivity=2)
        sizes = np.bincount(labels.ravel())
        sizes[0] = 0
        obj = labels == int(np.argmax(sizes))
    out = np.where(obj, OBJECT, BACKGROUND).astype(np.uint8)
    if edge > 0:
        fp = disk(edge)
        band = ndimage.binary_dilation(obj, structure=fp) & ~ndimage.binary_erosion(obj, structure=fp, border_value=1)
        out[band] = 128
    return out


def alpha_mask(alpha: np.ndarray) -> np.ndarray:
    """A rendered photo's alpha as a mask: below 0.05 background, above 0.95 object, the
    anti-aliased edge between unknown (it constrains nothing)."""
    mask = np.full(alpha.shape, 128, np.uint8)
    mask[alpha < 0.05] = BACKGROUND
    mask[alpha > 0.95] = OBJECT
    return mask


def mask_candidates(photo: Path, root: Path | None = None) -> list[Path]:
    """Where the tools people use put the mask of ``photo``, in the order they are tried.

    COLMAP: ``masks/<image name>.png`` (the photo's whole name, extension kept) beside the
    ``images/`` folder; NeRD and many NeRF captures: ``masks/<stem>.png`` or ``.jpg``; IDR and
    NeuS: ``mask/<stem>.png``; Meshroom and hand-made sets: ``<stem>_mask.png`` beside the photo.
    ``root`` is the data set's folder when the photos are in a subfolder of it.
    """
    photo = Path(photo)
    folders = [photo.parent, photo.parent.parent]
    if root is not None and Path(root) not in folders:
        folders.insert(0, Path(root))
    out = [photo.with_name(photo.stem + "_mask.png")]
    for folder in folders:
        for sub in ("masks", "mask"):
            out += [folder / sub / f"{photo.name}.png", folder / sub / f"{photo.stem}.png",
                    folder / sub / f"{photo.stem}.jpg", folder / sub / photo.name]
    seen, unique = set(), []
    for c in out:
        if c != photo and c not in seen:
            seen.add(c)
            unique.append(c)
    return unique


def find_mask(photo: Path, root: Path | None = None) -> Path | None:
    """The first of :func:`mask_candidates` that exists, or None."""
    return next((c for c in mask_candidates(photo, root) if c.is_file()), None)


def photo_and_mask(photo: Path, *, root: Path | None = None, name: str | None = None,
                   mask_path: Path | None = None) -> tuple[np.ndarray, np.ndarray]:
    """A view's RGB photo and its mask: the mask file given, one of :func:`mask_candidates`, or
    the photo's alpha, in that order; an InputError that lists where it looked otherwise."""
    img = read_image(photo)
    found = mask_path if mask_path is not None and Path(mask_path).is_file() else find_mask(photo, root)
    if found is not None:
        mask = mask_from_image(read_image(found))
        if mask.shape != img.shape[:2]:
            raise InputError(f"the mask {found} is {mask.shape[1]}x{mask.shape[0]} but its photo {photo.name} is "
                             f"{img.shape[1]}x{img.shape[0]}")
    elif img.shape[-1] == 4:
        mask = alpha_mask(img[..., 3])
    else:
        looked = ", ".join(str(c.relative_to(root)) if root and c.is_relative_to(root) else str(c)
                           for c in mask_candidates(photo, root)[:6])
        raise InputError(f"no mask for view {name or photo.name}: the photo has no alpha channel and none of "
                         f"{looked}, ... exists")
    return np.ascontiguousarray(rgb_of(img), dtype=np.float32), mask
