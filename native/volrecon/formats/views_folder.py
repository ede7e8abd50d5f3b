"""volrecon's own view-set folders: views.json, masks/ and images/ (what :func:`save_views` writes)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from ..device import map_on_cores
from ..errors import InputError
from ..viewset import ViewSet
from .images import mask_from_image, read_image


def save_views(views: ViewSet, directory) -> Path:
    """Write ``views`` as a view-set folder: views.json, images/*.png, masks/*.png."""
    from skimage import io

    d = Path(directory)
    (d / "masks").mkdir(parents=True, exist_ok=True)
    entries = []
    for i in range(len(views)):
        name = re.sub(r"[^A-Za-z0-9_.-]", "_", views.names[i]) or f"view{i}"
        entry = {"name": views.names[i], "K": views.K[i].tolist(), "world_to_cam": views.world_to_cam[i].tolist(),
                 "mask": f"masks/{name}.png"}
        io.imsave(d / entry["mask"], views.masks[i], check_contrast=False)
        if views.images is not None:
            (d / "images").mkdir(exist_ok=True)
            entry["image"] = f"images/{name}.png"
            img8 = np.clip(np.round(views.images[i] * 255), 0, 255).astype(np.uint8)
            io.imsave(d / entry["image"], img8, check_contrast=False)
        entries.append(entry)
    doc = {"format": "volrecon-views", "version": 1, "box_to_world": views.box_to_world.tolist(), "views": entries}
    (d / "views.json").write_text(json.dumps(doc, indent=1))
    return d


def load_views_folder(d: Path, *, model: Path | None = None) -> ViewSet:
    """A folder :func:`save_views` wrote (or one written by hand to the same layout). ``model``:
    a views.json elsewhere that names the cameras and files, the files read from ``d`` (a
    sequence's frame: one camera model, a folder of photos and masks per frame)."""
    d = Path(d)
    model = d / "views.json" if model is None else Path(model)
    try:
        doc = json.loads(model.read_text())
    except json.JSONDecodeError as exc:
        raise InputError(f"{model} is not valid JSON: {exc}") from exc
    except OSError as exc:
        raise InputError(f"cannot read {model}: {exc}") from exc
    entries = doc.get("views")
    if not entries:
        raise InputError(f"{model} lists no views")
    for i, e in enumerate(entries):
        for key in ("K", "world_to_cam", "mask"):
            if key not in e:
                raise InputError(f"{model}: view {i} has no {key!r}")
    K, E = [e["K"] for e in entries], [e["world_to_cam"] for e in entries]
    names = [e.get("name", f"view{i}") for i, e in enumerate(entries)]

    def files_of(e):
        return mask_from_image(read_image(d / e["mask"])), read_image(d / e["image"])[..., :3] if "image" in e else None

    # On every core: decoding a frame's 32 PNGs took 0.36 s of its 1.1 s on one (a sequence's GPU worker).
    masks, images = (list(x) for x in zip(*map_on_cores(files_of, entries)))
    has_images = all(im is not None for im in images)
    bbox = doc.get("box_to_world") or doc.get("bbox")
    return ViewSet(K=K, world_to_cam=E, masks=masks, images=images if has_images else None, bbox=bbox, names=names)
