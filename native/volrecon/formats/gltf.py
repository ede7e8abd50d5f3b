"""The result as a file a game engine or another tool reads: binary glTF 2.0 (.glb) and OBJ with
its MTL and PNG, each with the baked texture (or the vertex colours, in glTF, without one).

The solver's world is Blender's (Z up); glTF's is Y up, so positions go out as (x, z, -y), which
Blender's glTF importer turns back. glTF reads a texture with v = 0 at the image's top row, as
the bake writes it; OBJ's v = 0 is the bottom row, so OBJ gets 1 - v.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np

from .common import check_writable

GLB_MAGIC, GLB_VERSION = 0x46546C67, 2
CHUNK_JSON, CHUNK_BIN = 0x4E4F534A, 0x004E4942
FLOAT, UNSIGNED_INT = 5126, 5125
ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER = 34962, 34963


def png_bytes(texture: np.ndarray) -> bytes:
    """An 8-bit sRGB PNG of a float texture in [0, 1]."""
    import imageio.v3 as iio  # scikit-image's own reader and writer

    return iio.imwrite("<bytes>", np.clip(np.round(np.asarray(texture) * 255), 0, 255).astype(np.uint8),
                       extension=".png")


def _y_up(vertices: np.ndarray) -> np.ndarray:
    v = np.asarray(vertices, np.float32)
    return np.stack([v[:, 0], v[:, 2], -v[:, 1]], axis=1)


def write_glb(path, vertices: np.ndarray, faces: np.ndarray, *, colors: np.ndarray | None = None,
              uvs: np.ndarray | None = None, texture: np.ndarray | None = None, name: str = "volrecon") -> Path:
    """One mesh, one material: the texture as its base colour when given (with ``uvs``), else the
    vertex ``colors`` (sRGB in [0, 1], written linear as glTF asks), else grey."""
    check_writable(path, "glTF file")
    path = Path(path)
    if (uvs is None) != (texture is None):
        raise ValueError("write_glb: give the UVs and the texture together")
    blobs, views, accessors = [], [], []

    def add(data: bytes, target: int | None) -> int:
        offset = sum(len(b) for b in blobs)
        blobs.append(data + b"\0" * (-len(data) % 4))
        view = {"buffer": 0, "byteOffset": offset, "byteLength": len(data)}
        if target is not None:
            view["target"] = target
        views.append(view)
        return len(views) - 1

    def accessor(array: np.ndarray, kind: str, component: int, target: int, **extra) -> int:
        accessors.append({"bufferView": add(array.tobytes(), target), "componentType": component,
                          "count": int(len(array)), "type": kind, **extra})
        return len(accessors) - 1

    pos = np.ascontiguousarray(_y_up(vertices))
    attributes = {"POSITION": accessor(pos, "VEC3", FLOAT, ARRAY_BUFFER, min=pos.min(axis=0).tolist(),
                                       max=pos.max(axis=0).tolist())}
    material = {"name": name, "pbrMetallicRoughness": {"metallicFactor": 0.0, "roughnessFactor": 1.0}}
    doc = {"asset": {"version": "2.0", "generator": "volrecon"}, "scene": 0, "scenes": [{"nodes": [0]}],
           "nodes": [{"mesh": 0, "name": name}]}
    if texture is not None:
        attributes["TEXCOORD_0"] = accessor(np.ascontiguousarray(uvs, np.float32), "VEC2", FLOAT, ARRAY_BUFFER)
        image_view = add(png_bytes(texture), None)
        doc.update(images=[{"bufferView": image_view, "mimeType": "image/png", "name": f"{name}_texture"}],
                   samplers=[{"magFilter": 9729, "minFilter": 9987, "wrapS": 33071, "wrapT": 33071}],
                   textures=[{"sampler": 0, "source": 0}])
        material["pbrMetallicRoughness"]["baseColorTexture"] = {"index": 0}
    elif colors is not None:
        srgb = np.clip(np.asarray(colors, np.float32), 0, 1)
        linear = np.where(srgb <= 0.04045, srgb / 12.92, ((srgb + 0.055) / 1.055) ** 2.4).astype(np.float32)
        attributes["COLOR_0"] = accessor(np.ascontiguousarray(linear), "VEC3", FLOAT, ARRAY_BUFFER)
    indices = accessor(np.ascontiguousarray(faces, np.uint32).ravel(), "SCALAR", UNSIGNED_INT, ELEMENT_ARRAY_BUFFER)
    doc["materials"] = [material]
    doc["meshes"] = [{"name": name, "primitives": [{"attributes": attributes, "indices": indices, "material": 0}]}]
    binary = b"".join(blobs)
    doc.update(buffers=[{"byteLength": len(binary)}], bufferViews=views, accessors=accessors)
    text = json.dumps(doc, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 4)
    total = 12 + 8 + len(text) + 8 + len(binary)
    with open(path, "wb") as fh:
        fh.write(struct.pack("<III", GLB_MAGIC, GLB_VERSION, total))
        fh.write(struct.pack("<II", len(text), CHUNK_JSON) + text)
        fh.write(struct.pack("<II", len(binary), CHUNK_BIN) + binary)
    return path


def write_obj(path, vertices: np.ndarray, faces: np.ndarray, *, uvs: np.ndarray, texture: np.ndarray,
              name: str = "volrecon") -> Path:
    """``path`` (.obj) with ``<stem>.mtl`` and ``<stem>.png`` beside it; Z up, as the solver's world."""
    check_writable(path, "OBJ file")
    path = Path(path)
    stem = path.with_suffix("")
    png, mtl = stem.with_suffix(".png"), stem.with_suffix(".mtl")
    png.write_bytes(png_bytes(texture))
    mtl.write_text(f"newmtl {name}\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nillum 1\nmap_Kd {png.name}\n")
    v = np.asarray(vertices, np.float64)
    t = np.asarray(uvs, np.float64)
    f = np.asarray(faces, np.int64) + 1
    with open(path, "w") as fh:
        fh.write(f"# volrecon\nmtllib {mtl.name}\no {name}\n")
        np.savetxt(fh, v, fmt="v %.7g %.7g %.7g")
        np.savetxt(fh, np.stack([t[:, 0], 1.0 - t[:, 1]], axis=1), fmt="vt %.7g %.7g")
        fh.write(f"usemtl {name}\n")
        np.savetxt(fh, np.repeat(f, 2, axis=1), fmt="f %d/%d %d/%d %d/%d")
    return path
