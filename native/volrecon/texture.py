"""A texture for the result's mesh: a UV atlas, and an image baked from the photos.

The atlas is xatlas's (charts cut and packed into a square of the texture's size, with a padding
of texels between them; MIT). It splits the vertices along the charts' seams. The bake gives each
texel the 3D point of its face there and the face's normal (Warp kernels, on the run's device),
and colours it as the vertices are coloured: the mean of the photos in which it is the nearest
surface and faces the camera, each weighted by how squarely it is seen over its squared distance.
Texels no chart covers take their nearest covered texel's colour, so that filtering at the
seams never reads the background.

Texel (x, y) has its centre at UV ((x + 0.5) / size, (y + 0.5) / size); row 0 of the image is
v = 0, at the top, as glTF reads a texture.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .device import Device, launch_slabs, warp
from .errors import InputError
from .viewset import ViewSet

SIZES = (256, 512, 1024, 2048, 4096, 8192)
PADDING_TEXELS = 4


@dataclass
class Atlas:
    vertices: np.ndarray  # (n', 3) float32: the mesh's vertices, split along the seams
    faces: np.ndarray  # (m, 3) int32, the same faces in the same order
    uvs: np.ndarray  # (n', 2) float32 in [0, 1]
    source_vertex: np.ndarray  # (n',) int: the input vertex each one came from
    size: int


def check_photos(views: ViewSet) -> None:
    if views.images is None:
        raise InputError("a texture is baked from the photos, but this view set has masks only")


def check_size(size) -> int:
    if isinstance(size, bool) or size not in SIZES:
        raise InputError(f"texture must be one of {', '.join(map(str, SIZES))} texels a side, got {size!r}")
    return int(size)


def uv_atlas(vertices: np.ndarray, faces: np.ndarray, *, size: int, padding: int = PADDING_TEXELS) -> Atlas:
    """The mesh's charts cut and packed for a ``size`` x ``size`` texture (xatlas)."""
    import xatlas

    size = check_size(size)
    atlas = xatlas.Atlas()
    atlas.add_mesh(np.ascontiguousarray(vertices, np.float32), np.ascontiguousarray(faces, np.uint32))
    pack = xatlas.PackOptions()
    pack.resolution = size
    pack.padding = int(padding)
    atlas.generate(xatlas.ChartOptions(), pack)
    source, indices, uvs = atlas[0]
    # xatlas packs into its own width and height, near the resolution asked for (over it, at times):
    # its UVs (of that rectangle) scaled into the square, the longer side filling it.
    uvs = np.asarray(uvs, np.float64) * np.array([atlas.width, atlas.height], np.float64) / float(
        max(atlas.width, atlas.height))
    return Atlas(vertices=np.asarray(vertices, np.float32)[source], faces=np.asarray(indices, np.int32),
                 uvs=uvs.astype(np.float32), source_vertex=np.asarray(source, np.int64), size=size)


def bake(views: ViewSet, atlas: Atlas, depth, device: Device, *, depth_tolerance: float,
         depth_maps: list[np.ndarray] | None = None) -> tuple[np.ndarray, dict]:
    """The (size, size, 3) float32 sRGB texture of ``atlas`` from the views' photos, seen through
    the flat device ``depth`` of the same surface (:func:`volrecon.mesh.depth_buffers`), and its
    report (texels covered, the photos' exposure gains).

    With ``depth_maps`` (the same buffers per view on the host) the photos' exposures are evened
    out first (:func:`exposure_gains`), so that a brighter photo does not leave a brighter patch
    where it sees most squarely."""
    check_photos(views)
    report, gains = {"size": atlas.size}, None
    if depth_maps is not None:
        from .mesh import vertex_normals

        gains = exposure_gains(views, atlas.vertices, vertex_normals(atlas.vertices, atlas.faces), depth_maps,
                               depth_tolerance=depth_tolerance)
        report["exposure_gain_range"] = [float(gains.min()), float(gains.max())]
        if np.abs(gains - 1.0).max() <= EVEN_EXPOSURE_FROM:
            gains = None
    points, normals, covered = texel_points(atlas, device)
    from .mesh import point_colors

    colours = np.zeros((atlas.size * atlas.size, 3), np.float32)
    inside = np.flatnonzero(covered)
    colours[inside] = point_colors(views, points[inside], normals[inside], depth, device,
                                   depth_tolerance=depth_tolerance, by_distance=True, gains=gains)
    texture = _pad(colours.reshape(atlas.size, atlas.size, 3), covered.reshape(atlas.size, atlas.size))
    report.update(texels_covered=int(len(inside)), coverage=float(len(inside)) / float(atlas.size * atlas.size))
    return texture, report


# Gains within this of 1 leave the photos as they are.
EVEN_EXPOSURE_FROM = 0.005
# A view with fewer surface points seen keeps its exposure.
EXPOSURE_MIN_POINTS = 50


def exposure_gains(views: ViewSet, points: np.ndarray, normals: np.ndarray, depth_maps: list[np.ndarray], *,
                   depth_tolerance: float, rounds: int = 12) -> np.ndarray:
    """(V, 3) per view and channel, how much brighter its photo is than the others where they see
    the same surface points: log colour = log gain (view) + log albedo (point), fitted robustly
    (a mean over the views per point, a median over the points per view, in turn); the gains'
    geometric mean is 1."""
    from .mesh import view_samples

    logs = np.full((len(views), len(points), 3), np.nan, np.float32)
    for v in range(len(views)):
        idx, colour, z, near, facing = view_samples(views, v, points, normals, depth_maps[v], plus=False)
        keep = (facing > 0.3) & (z <= near + depth_tolerance)
        idx, colour = idx[keep], colour[keep]
        ok = np.all(colour > 0.02, axis=1)  # the log of a black pixel says nothing
        if ok.sum() >= EXPOSURE_MIN_POINTS:
            logs[v, idx[ok]] = np.log(colour[ok])
    seen = ~np.isnan(logs[..., 0])
    shared = seen.sum(axis=0) >= 2  # points two views or more see
    logs = logs[:, shared]
    gain = np.zeros((len(views), 3), np.float32)
    if logs.shape[1] == 0:
        return np.ones((len(views), 3))
    import warnings

    # nanmean and nanmedian warn of points or views with nothing to average: expected here.
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for _ in range(int(rounds)):
            albedo = np.nanmean(logs - gain[:, None, :], axis=0)
            gain = np.nanmedian(logs - albedo[None], axis=1)
            gain = np.where(np.isnan(gain), 0.0, gain)
            gain -= gain.mean(axis=0, keepdims=True)
    return np.exp(gain).astype(np.float64)


def texel_points(atlas: Atlas, device: Device) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per texel (flat, row by row), the 3D point of the face it lies in, that face's normal, and
    whether a face covers it."""
    wp = warp()
    from .kernels import texture as k

    dev, n = device.name, atlas.size * atlas.size
    points = wp.zeros(n, dtype=wp.vec3, device=dev)
    normals = wp.zeros(n, dtype=wp.vec3, device=dev)
    face_of = wp.full(n, -1, dtype=wp.int32, device=dev)
    args = [wp.array(atlas.vertices, dtype=wp.vec3, device=dev), wp.array(atlas.uvs, dtype=wp.vec2, device=dev),
            wp.array(atlas.faces, dtype=wp.int32, device=dev), atlas.size, points, normals, face_of]
    if len(atlas.faces):
        launch_slabs(k.texel_points, (len(atlas.faces),), device, lambda f0: [f0] + args, cost_per_item=16)
    return points.numpy(), normals.numpy(), face_of.numpy() >= 0


def reference_texel_points(atlas: Atlas) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Numpy twin of :func:`texel_points` (small atlases: a loop over the faces)."""
    size = atlas.size
    points, normals = np.zeros((size * size, 3)), np.zeros((size * size, 3))
    covered = np.zeros(size * size, bool)
    v = atlas.vertices.astype(np.float64)
    for ia, ib, ic in atlas.faces:
        a, b, c = (atlas.uvs[i].astype(np.float64) * size for i in (ia, ib, ic))
        area = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
        if abs(area) < 1e-12:
            continue
        n = np.cross(v[ib] - v[ia], v[ic] - v[ia])
        n = n / np.linalg.norm(n) if np.linalg.norm(n) > 0 else n
        lo = np.maximum(np.floor(np.minimum(np.minimum(a, b), c) - 0.5), 0).astype(int)
        hi = np.minimum(np.ceil(np.maximum(np.maximum(a, b), c) - 0.5), size - 1).astype(int)
        if np.any(hi < lo):
            continue
        y, x = np.mgrid[lo[1]:hi[1] + 1, lo[0]:hi[0] + 1]
        px, py = x.ravel() + 0.5, y.ravel() + 0.5
        wb = ((px - a[0]) * (c[1] - a[1]) - (py - a[1]) * (c[0] - a[0])) / area
        wc = ((b[0] - a[0]) * (py - a[1]) - (b[1] - a[1]) * (px - a[0])) / area
        wa = 1.0 - wb - wc
        ok = (wa >= -1e-4) & (wb >= -1e-4) & (wc >= -1e-4)
        t = (y.ravel() * size + x.ravel())[ok]
        points[t] = wa[ok, None] * v[ia] + wb[ok, None] * v[ib] + wc[ok, None] * v[ic]
        normals[t] = n
        covered[t] = True
    return points, normals, covered


def _pad(texture: np.ndarray, covered: np.ndarray) -> np.ndarray:
    """Every uncovered texel takes the colour of its nearest covered one."""
    if covered.all() or not covered.any():
        return texture
    from scipy.ndimage import distance_transform_edt

    _, (iy, ix) = distance_transform_edt(~covered, return_indices=True)
    return texture[iy, ix]


def sample_texture(texture: np.ndarray, uvs: np.ndarray) -> np.ndarray:
    """Bilinear reads of the texture at UVs (texel centres at (x + 0.5) / size), edges repeated."""
    from .sampling import bilinear

    h, w = texture.shape[:2]
    uvs = np.asarray(uvs, np.float64)
    return bilinear(texture, uvs[:, 0] * w - 0.5, uvs[:, 1] * h - 0.5)
