"""A texture for the result's mesh: a UV atlas, and an image baked from the photos.

The atlas is xatlas's (charts cut and packed into a square of the texture's size, with a padding
of texels between them; MIT). It splits the vertices along the charts' seams. The bake gives each
texel the 3D point of its face there and the face's normal (Warp kernels, on the run's device),
and colours it as the vertices are coloured: the mean of the photos in which it is the nearest
surface and faces the camera, each weighted by how squarely it is seen over its squared distance.
Texels no chart covers take the colour of the covered ones around them (a pull-push fill),
so that filtering at the seams never reads the background.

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


# xatlas cuts charts one mesh at a time, and a chart's growth costs more than its size: the mesh
# goes in as compact pieces of about this many faces (by their count alone, so that every machine
# cuts the same atlas), which xatlas charts on every core and packs into one atlas.
ATLAS_PIECE_FACES = 6000


def _atlas_pieces(vertices: np.ndarray, faces: np.ndarray) -> list[np.ndarray]:
    """The faces' indices in spatially compact pieces: halved along their centres' longest extent
    (at the median) until each has at most ATLAS_PIECE_FACES."""
    centres = vertices[faces].mean(axis=1)
    pieces, done = [np.arange(len(faces))], []
    while pieces:
        part = pieces.pop()
        if len(part) <= ATLAS_PIECE_FACES:
            done.append(part)
            continue
        c = centres[part]
        order = np.argsort(c[:, int(np.argmax(np.ptp(c, axis=0)))], kind="stable")
        half = len(part) // 2
        pieces += [part[order[half:]], part[order[:half]]]
    return done


def uv_atlas(vertices: np.ndarray, faces: np.ndarray, *, size: int, padding: int = PADDING_TEXELS) -> Atlas:
    """The mesh's charts cut and packed for a ``size`` x ``size`` texture (xatlas)."""
    import xatlas

    size = check_size(size)
    vertices = np.asarray(vertices, np.float32)
    faces = np.asarray(faces, np.int64)
    atlas = xatlas.Atlas()
    pieces = _atlas_pieces(vertices, faces) if len(faces) else []
    used_of = []
    for part in pieces:
        used, local = np.unique(faces[part], return_inverse=True)
        used_of.append(used)
        atlas.add_mesh(vertices[used], local.reshape(-1, 3).astype(np.uint32))
    pack = xatlas.PackOptions()
    pack.resolution = size
    pack.padding = int(padding)
    if pieces:
        atlas.generate(xatlas.ChartOptions(), pack)
    out_faces = np.zeros((len(faces), 3), np.int32)
    sources, uv_parts, start = [], [], 0
    for i, (part, used) in enumerate(zip(pieces, used_of)):
        mapping, indices, uvs = atlas[i]
        sources.append(used[np.asarray(mapping, np.int64)])
        uv_parts.append(np.asarray(uvs, np.float64))
        out_faces[part] = np.asarray(indices, np.int64) + start
        start += len(mapping)
    source = np.concatenate(sources) if sources else np.zeros(0, np.int64)
    uvs = np.concatenate(uv_parts) if uv_parts else np.zeros((0, 2))
    if pieces:
        # xatlas packs into its own width and height, near the resolution asked for (over it, at
        # times): its UVs (of that rectangle) scaled into the square, the longer side filling it.
        uvs = uvs * np.array([atlas.width, atlas.height], np.float64) / float(max(atlas.width, atlas.height))
    return Atlas(vertices=vertices[source], faces=out_faces, uvs=uvs.astype(np.float32),
                 source_vertex=source.astype(np.int64), size=size)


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
    (a mean over the views per point, a median over the points per view, in turn; then again
    without the points the views disagree on most); the gains' geometric mean is 1."""
    from .mesh import view_samples

    view_of, point_of, logs = [], [], []
    for v in range(len(views)):
        idx, colour, z, near, facing = view_samples(views, v, points, normals, depth_maps[v], plus=False)
        keep = (facing > 0.3) & (z <= near + depth_tolerance)
        idx, colour = idx[keep], colour[keep]
        ok = np.all(colour > 0.02, axis=1)  # the log of a black pixel says nothing
        if ok.sum() >= EXPOSURE_MIN_POINTS:
            view_of.append(np.full(int(ok.sum()), v, np.int64))
            point_of.append(idx[ok])
            logs.append(np.log(colour[ok]))
    if not view_of:
        return np.ones((len(views), 3))
    view_of, point_of, logs = np.concatenate(view_of), np.concatenate(point_of), np.concatenate(logs)
    shared = np.bincount(point_of, minlength=len(points))[point_of] >= 2  # points two views or more see
    view_of, point_of, logs = view_of[shared], point_of[shared], logs[shared]
    if len(view_of) == 0:
        return np.ones((len(views), 3))
    gain, albedo = _fit_gains(view_of, point_of, logs, len(views), len(points), rounds)
    # Points the views still disagree on once their exposures are out (a surface the hull
    # misplaces shows each view a different point of the object) say nothing of the exposures:
    # those far off the typical disagreement are dropped and the gains fitted again.
    rest = logs - gain[view_of] - albedo[point_of]
    spread = np.bincount(point_of, (rest ** 2).mean(axis=1), minlength=len(points)) / np.maximum(
        np.bincount(point_of, minlength=len(points)), 1)
    typical = np.median(spread[np.unique(point_of)])
    agree = spread[point_of] <= EXPOSURE_OUTLIER_SPREAD ** 2 * typical
    if agree.any() and not agree.all():
        gain, _ = _fit_gains(view_of[agree], point_of[agree], logs[agree], len(views), len(points), rounds)
    return np.exp(gain)


# A point whose views disagree (RMS of their log colours about the fit) by more than this many
# times the median point's is dropped from the exposure fit's second pass.
EXPOSURE_OUTLIER_SPREAD = 2.5


def _fit_gains(view_of, point_of, logs, n_views: int, n_points: int, rounds: int):
    """log colour = log gain (view) + log albedo (point) over the (view, point) pairs, sorted by
    view: a mean over the views per point, a median over the points per view, in turn; the log
    gains' mean is 0, a view with no pairs counting as 0 before it."""
    # The pairs come view by view: each view's median is over one run of them.
    runs = np.bincount(view_of, minlength=n_views)
    ends = np.cumsum(runs)
    seen_by = np.maximum(np.bincount(point_of, minlength=n_points), 1)[:, None]
    gain = np.zeros((n_views, 3))
    albedo = np.zeros((n_points, 3))
    for _ in range(int(rounds)):
        albedo = np.stack([np.bincount(point_of, logs[:, c] - gain[view_of, c], minlength=n_points)
                           for c in range(3)], axis=1) / seen_by
        rest = logs - albedo[point_of]
        for v in np.flatnonzero(runs):
            gain[v] = np.median(rest[ends[v] - runs[v]:ends[v]], axis=0)
        gain[runs == 0] = 0.0
        gain -= gain.mean(axis=0, keepdims=True)
    return gain, albedo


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
    """Every uncovered texel takes the mean colour of the covered ones around it, over the smallest
    block of a mip pyramid that holds any (a pull-push fill): the texels beside a chart take its
    edge's colour, so that filtering across a seam never reads the background."""
    if covered.all() or not covered.any():
        return texture

    def halve(a):
        h, w = a.shape[:2]
        a = np.pad(a, ((0, h % 2), (0, w % 2)) + ((0, 0),) * (a.ndim - 2))
        return a.reshape((a.shape[0] // 2, 2, a.shape[1] // 2, 2) + a.shape[2:]).sum(axis=(1, 3))

    # Up the pyramid: per block, the sum of its covered texels' colours and their count.
    colour = [halve(np.multiply(texture, covered[..., None], dtype=np.float32))]
    weight = [halve(covered.astype(np.float32))]
    while min(weight[-1].shape) > 1:
        colour.append(halve(colour[-1]))
        weight.append(halve(weight[-1]))
    # Down again: a block's mean where it holds covered texels, else its parent's.
    mean = colour[-1] / np.maximum(weight[-1], 1e-12)[..., None]
    for w, c in zip(weight[-2::-1], colour[-2::-1]):
        parent = np.repeat(np.repeat(mean, 2, axis=0), 2, axis=1)[:w.shape[0], :w.shape[1]]
        mean = np.where((w > 0)[..., None], c / np.maximum(w, 1e-12)[..., None], parent)
    out = texture.copy()
    iy, ix = np.nonzero(~covered)
    out[iy, ix] = mean[iy // 2, ix // 2]
    return out


def sample_texture(texture: np.ndarray, uvs: np.ndarray) -> np.ndarray:
    """Bilinear reads of the texture at UVs (texel centres at (x + 0.5) / size), edges repeated."""
    from .sampling import bilinear

    h, w = texture.shape[:2]
    uvs = np.asarray(uvs, np.float64)
    return bilinear(texture, uvs[:, 0] * w - 0.5, uvs[:, 1] * h - 0.5)
