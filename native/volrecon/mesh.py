"""Surfaces out of level sets, their colours from the views, and PLY files."""

from __future__ import annotations

import numpy as np

from .device import Device, host_array_on, launch_slabs, warp
from .errors import InputError
from .grid import Grid
from .resident import upload_views
from .sampling import bilinear, project_points
from .viewset import ViewSet


def surface_field(occupancy: np.ndarray, hull_field: np.ndarray | None, *, device: Device | None = None) -> np.ndarray:
    """Level set of the kept voxels: -0.5 in, +0.5 out, and the hull's smooth field where the
    kept voxels reach the hull's boundary, so silhouette edges stay where the hull's are.

    The hull's field is taken outside the hull (+0.5 there drew the edges up to half a voxel
    inside: on the NeRF lego at 64^3 the test views' mean silhouette IoU was 0.9805 for graph
    cut, the hull's 0.9873) and in the hull's outer layer of voxels next to a kept voxel: a
    result one voxel inside the hull's boundary is the hull's surface quantised, and its
    staircase left up to a voxel of every silhouette edge bare (the Middlebury dino at 96^3,
    convex: mean silhouette IoU 0.9822 against the hull's 0.9856; 0.9847 with the outer layer).

    On a CUDA ``device`` a Warp kernel makes it there; else numpy (at 368^3 on two CPU cores the
    kernel took as long as numpy's passes, 0.5 s).
    """
    occupancy = np.asarray(occupancy, bool)
    if hull_field is None:
        return np.where(occupancy, np.float32(-0.5), np.float32(0.5))
    if device is not None and device.is_cuda:
        return surface_field_on(occupancy, hull_field, device)
    inside_hull = hull_field < 0
    outer_layer = inside_hull & touches(~inside_hull)
    shown = occupancy | (outer_layer & touches(occupancy))
    # Outside the hull its field, inside +0.5; where shown, the hull's field up to -0.5.
    hull_field = np.asarray(hull_field, np.float32)
    field = np.where(inside_hull, np.float32(0.5), hull_field)
    np.maximum(hull_field, np.float32(-0.5), out=field, where=shown)
    return field


def touches(mask: np.ndarray, *, outside: bool = False) -> np.ndarray:
    """Voxels with a 6-neighbour in ``mask``; beyond the grid counts as ``outside``."""
    # Shifted slices in place: np.roll of a padded copy took 0.86 s in four calls at 368^3.
    mask = np.asarray(mask, bool)
    out = np.zeros(mask.shape, bool)
    for axis in range(3):
        ahead = [slice(None)] * 3
        behind = [slice(None)] * 3
        ahead[axis], behind[axis] = slice(1, None), slice(None, -1)
        out[tuple(ahead)] |= mask[tuple(behind)]
        out[tuple(behind)] |= mask[tuple(ahead)]
        if outside:
            for face in (0, -1):
                at = [slice(None)] * 3
                at[axis] = face
                out[tuple(at)] = True
    return out


def surface_voxels(occupancy: np.ndarray, *, device: Device | None = None) -> np.ndarray:
    """(n, 3) indices of the occupied voxels with an empty 6-neighbour (or on the grid's border),
    in C order. On a CUDA ``device`` a Warp kernel flags them there; else numpy (at 368^3 on two
    CPU cores 0.24 s, the kernel 0.48 s)."""
    occ = np.asarray(occupancy, bool)
    if device is not None and device.is_cuda:
        return surface_voxels_on(occ, device)
    return np.argwhere(occ & touches(~occ, outside=True))


def surface_field_on(occupancy: np.ndarray, hull_field: np.ndarray, device: Device) -> np.ndarray:
    """:func:`surface_field` with a hull field, by the Warp kernel on ``device`` (any device: the tests')."""
    from .kernels import surface

    return _voxel_kernel(surface.level_set, device, occupancy, np.asarray(hull_field, np.float32), out_dtype=np.float32)


def surface_voxels_on(occupancy: np.ndarray, device: Device) -> np.ndarray:
    """:func:`surface_voxels` by the Warp kernel on ``device`` (any device: the tests')."""
    from .kernels import surface

    # nonzero over bools: over the same bytes as uint8 it took twice as long.
    flags = _voxel_kernel(surface.surface_flags, device, occupancy, out_dtype=np.uint8).view(bool)
    return np.stack(np.unravel_index(np.flatnonzero(flags), flags.shape), axis=1)


def _voxel_kernel(kernel, device: Device, occupancy: np.ndarray, *grids: np.ndarray, out_dtype) -> np.ndarray:
    """A kernel of ``kernels.surface`` over every voxel: the occupancy (bool) and ``grids`` in,
    one grid out, on the host. The CPU reads the host arrays in place; a GPU gets a copy."""
    wp = warp()
    as_uint8 = np.ascontiguousarray(occupancy, bool).view(np.uint8)
    inputs = [host_array_on(a, device) for a in (as_uint8,) + tuple(np.ascontiguousarray(g) for g in grids)]
    out = wp.empty(occupancy.shape, dtype=wp.dtype_from_numpy(np.dtype(out_dtype)), device=device.name)
    launch_slabs(kernel, occupancy.shape, device, lambda i0: [i0] + inputs + [out], cost_per_item=6)
    return out.numpy()


def extract_surface(field: np.ndarray, grid: Grid, *, device: Device | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Zero level of ``field`` as a closed, outward-facing triangle mesh in world coordinates.

    The field is padded with an outside value where it touches the grid's border, so that such
    shapes still close. On a CUDA ``device`` Warp's marching cubes makes it there (the same
    vertices; scikit-image's Lewiner variant adds a few inside ambiguous cubes); else
    scikit-image on the host.
    """
    # The minimum, not np.any(field < 0): no boolean copy of the field (1 GB at 1024^3). fmin
    # passes NaNs over, as the comparison did.
    if np.size(field) == 0 or not np.fmin.reduce(field, axis=None) < 0:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32)
    if device is not None and device.is_cuda:
        from .band import dense_surface

        return dense_surface(field, grid, device)
    from skimage.measure import marching_cubes

    field = np.asarray(field, np.float32)
    if _outside_on_every_face(field):
        # No cube between the grid's border and an outside padding changes sign: the padding
        # would add no face, only a copy of the field (4 GB at 1024^3).
        verts, faces, _, _ = marching_cubes(field, level=0.0, allow_degenerate=False)
        g = verts.astype(np.float64) + 0.5  # index p is the voxel whose centre is at p + 0.5
    else:
        padded = np.pad(field, 1, constant_values=1.0)
        verts, faces, _, _ = marching_cubes(padded, level=0.0, allow_degenerate=False)
        g = verts.astype(np.float64) - 0.5  # padded index p is voxel p - 1
    world = g @ grid.grid_to_world[:3, :3].T + grid.grid_to_world[:3, 3]
    faces = faces.astype(np.int32)
    if signed_volume(world, faces) < 0:
        faces = faces[:, ::-1].copy()
    return world.astype(np.float32), np.ascontiguousarray(faces)


def _outside_on_every_face(field: np.ndarray) -> bool:
    """Whether every voxel on the grid's six faces is strictly outside (positive)."""
    return all(bool((np.take(field, i, axis=a) > 0).all()) for a in range(3) for i in (0, -1))


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Volume enclosed by a closed mesh, positive when its normals face outward."""
    if len(faces) == 0:
        return 0.0
    v = np.asarray(vertices, np.float64)
    a, b, c = v[faces[:, 0]], v[faces[:, 1]], v[faces[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    v = np.asarray(vertices, np.float64)
    fn = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    # Sums per vertex by bincount: np.add.at takes ten times as long on a 100k-face mesh.
    corners = np.asarray(faces, np.int64).ravel()
    n = np.stack([np.bincount(corners, weights=np.repeat(fn[:, axis], 3), minlength=len(v)) for axis in range(3)],
                 axis=1)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-20)


# Bytes the vertices' projections may take at once (views are drawn in chunks beyond it).
RASTER_PROJECTED_BYTES = 64 << 20


def depth_buffers(views: ViewSet, vertices: np.ndarray, faces: np.ndarray, device: Device,
                  *, keep_on_device: bool = False, closed: bool = False, reuse=None):
    """Per view, the (H, W) depth of the nearest mesh surface (inf where the mesh is absent).

    With ``keep_on_device`` the flat device array is returned too, for :func:`vertex_colors`.
    ``closed``: the mesh is closed with outward normals (as :func:`extract_surface` makes), so
    faces turned away from a camera are skipped; the depths are the same, for half the work.
    ``reuse``: a flat device array an earlier call returned, drawn into again (the maps it gave
    are then overwritten): on the CPU a new buffer's first touch of each page took 0.14 s of the
    0.46 s of 36 views of 1024x768.
    """
    wp = warp()
    from .kernels import raster

    dv = upload_views(views, device)
    if reuse is not None and reuse.shape[0] == dv.num_pixels:
        depth = reuse
        depth.fill_(np.inf)
    else:
        # Warp's own buffer on the CPU too: numpy asks for huge pages for so large an array, and
        # after a run's photo stage the kernel took 0.22-0.36 s to fault in the 113 MB of 36 views
        # of 1024x768 (convex and Space Carving at 128^3; 7 ms in a fresh process), Warp's 0.04 s.
        depth = wp.full(dv.num_pixels, np.inf, dtype=wp.float32, device=device.name)
    if len(faces):
        verts_d = wp.array(np.asarray(vertices, np.float32), dtype=wp.vec3, device=device.name)
        faces_d = wp.array(np.asarray(faces, np.int32), dtype=wp.int32, device=device.name)
        KR = np.einsum("vij,vjk->vik", views.K, views.world_to_cam[:, :3, :3])
        facing_sign = wp.array(np.sign(np.linalg.det(KR)).astype(np.float32), dtype=wp.float32, device=device.name)
        # The vertices' projections for as many views at a time as fit in the allowance.
        per_view = len(vertices) * 12
        chunk = int(max(1, min(len(views), RASTER_PROJECTED_BYTES // max(per_view, 1))))
        projected = wp.empty(chunk * len(vertices), dtype=wp.vec3, device=device.name)
        for c0 in range(0, len(views), chunk):
            n = min(chunk, len(views) - c0)
            launch_slabs(raster.project_vertices, (n, len(vertices)), device,
                         lambda v0, c0=c0: [c0 + v0, c0, dv.cameras, verts_d, projected])
            # CPU slabs split the views, so no two threads draw into one view.
            launch_slabs(raster.rasterize_depth, (n, len(faces)), device,
                         lambda v0, c0=c0: [c0 + v0, c0, dv.cameras, projected, len(vertices), faces_d, facing_sign,
                                            int(bool(closed)), int(not device.is_cuda), depth])
    maps = dv.per_pixel(depth.numpy())
    return (maps, depth) if keep_on_device else maps


def vertex_colors(views: ViewSet, vertices: np.ndarray, faces: np.ndarray, depth, device: Device,
                  *, depth_tolerance: float) -> np.ndarray | None:
    """Colour of each vertex: the mean of the photos that see it, weighted by how squarely.

    A view sees a vertex when the vertex is the nearest surface at its pixel (within
    ``depth_tolerance``, from the flat device ``depth`` of :func:`depth_buffers`) and faces the
    camera. Colours stay sRGB-encoded, as the photos are.
    """
    if views.images is None or len(vertices) == 0:
        return None
    return point_colors(views, vertices, vertex_normals(vertices, faces), depth, device,
                        depth_tolerance=depth_tolerance)


def point_colors(views: ViewSet, points: np.ndarray, normals: np.ndarray, depth, device: Device, *,
                 depth_tolerance: float, by_distance: bool = False, gains: np.ndarray | None = None) -> np.ndarray:
    """:func:`vertex_colors` of surface points with their normals; ``by_distance``: each view's
    weight over its squared distance too (a texel's footprint in it); ``gains`` (V, 3): each
    photo divided by its own (exposures evened out)."""
    wp = warp()
    from .kernels import raster

    dv = upload_views(views, device)
    dev = device.name
    args = [len(views), dv.cameras, depth, dv.images, wp.array(np.asarray(points, np.float32), dtype=wp.vec3, device=dev),
            wp.array(np.asarray(normals, np.float32), dtype=wp.vec3, device=dev), float(depth_tolerance),
            int(bool(by_distance)), wp.array(_gains_or_ones(gains, len(views)), dtype=wp.vec3, device=dev)]
    colors = wp.empty(len(points), dtype=wp.vec3, device=dev)
    if len(points):
        launch_slabs(raster.vertex_colors, (len(points),), device, lambda i0: [i0] + args + [colors],
                     cost_per_item=len(views))
    return np.clip(colors.numpy(), 0, 1).astype(np.float32)


def _gains_or_ones(gains, num_views: int) -> np.ndarray:
    return np.ones((num_views, 3), np.float32) if gains is None else np.asarray(gains, np.float32).reshape(num_views, 3)


def reference_vertex_colors(views: ViewSet, vertices: np.ndarray, faces: np.ndarray, depths: list[np.ndarray],
                            *, depth_tolerance: float) -> np.ndarray:
    """Numpy twin of the ``vertex_colors`` kernel (for tests)."""
    return reference_point_colors(views, vertices, vertex_normals(np.asarray(vertices, np.float64), faces), depths,
                                  depth_tolerance=depth_tolerance)


def reference_point_colors(views: ViewSet, points: np.ndarray, normals: np.ndarray, depths: list[np.ndarray],
                           *, depth_tolerance: float, by_distance: bool = False,
                           gains: np.ndarray | None = None) -> np.ndarray:
    """Numpy twin of :func:`point_colors`."""
    gains = _gains_or_ones(gains, len(views))
    v = np.asarray(points, np.float64)
    acc = np.zeros((len(v), 3))
    weight = np.zeros(len(v))
    fallback = np.zeros((len(v), 3))
    fallback_n = np.zeros(len(v))
    for i in range(len(views)):
        idx, color, z, near, facing = view_samples(views, i, v, normals, depths[i], plus=True)
        color = color / gains[i]
        fallback[idx] += color
        fallback_n[idx] += 1
        wgt = np.where((z <= near + depth_tolerance) & (facing > 0.05), facing / z ** 2 if by_distance else facing, 0.0)
        acc[idx] += color * wgt[:, None]
        weight[idx] += wgt
    out = np.where(weight[:, None] > 0, acc / np.maximum(weight, 1e-12)[:, None],
                   np.where(fallback_n[:, None] > 0, fallback / np.maximum(fallback_n, 1)[:, None], 0.5))
    return np.clip(out, 0, 1).astype(np.float32)


def view_samples(views: ViewSet, i: int, points: np.ndarray, normals: np.ndarray, depth: np.ndarray, *,
                 plus: bool):
    """Of surface ``points`` (with ``normals``), those view ``i`` projects into its image: their
    indices, the photo's colour there (bilinear), their depth, the surface's nearest depth at
    their pixel in ``depth`` (over the pixel and its four neighbours with ``plus``: points on a
    silhouette edge), and how squarely they face the camera (the cosine)."""
    points = np.asarray(points, np.float64)
    u, y, z, front = project_points(views.projection_matrices()[i], points, z_min=1e-9)
    h, w = depth.shape
    idx = np.flatnonzero(front & (u >= 0) & (y >= 0) & (u < w) & (y < h))
    color = bilinear(views.images[i], np.clip(u[idx] - 0.5, 0, w - 1), np.clip(y[idx] - 0.5, 0, h - 1))
    px = np.clip(u[idx].astype(int), 0, w - 1)
    py = np.clip(y[idx].astype(int), 0, h - 1)
    near = depth[py, px]
    if plus:
        for dx, dy in ((-1, 0), (1, 0), (0, -1), (0, 1)):
            near = np.minimum(near, depth[np.clip(py + dy, 0, h - 1), np.clip(px + dx, 0, w - 1)])
    to_cam = views.camera_centers()[i] - points[idx]
    facing = np.einsum("ij,ij->i", np.asarray(normals, np.float64)[idx], to_cam) / np.linalg.norm(to_cam, axis=1)
    return idx, color, z[idx], near, facing


def write_ply(path, vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None = None) -> None:
    """Binary little-endian PLY; colours as 8-bit sRGB."""
    vertices = np.asarray(vertices, np.float32)
    faces = np.asarray(faces, np.int32)
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(vertices)}",
              "property float x", "property float y", "property float z"]
    if colors is not None:
        header += ["property uchar red", "property uchar green", "property uchar blue"]
    header += [f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    vdtype = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if colors is not None:
        vdtype += [("r", "u1"), ("g", "u1"), ("b", "u1")]
    vrec = np.empty(len(vertices), dtype=vdtype)
    vrec["x"], vrec["y"], vrec["z"] = vertices.T
    if colors is not None:
        c8 = np.clip(np.round(np.asarray(colors) * 255), 0, 255).astype(np.uint8)
        vrec["r"], vrec["g"], vrec["b"] = c8.T
    frec = np.empty(len(faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    frec["n"] = 3
    frec["i"] = faces
    with open(path, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(vrec.tobytes())
        f.write(frec.tobytes())


_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


def read_ply(path, *, colors: bool = False):
    """Vertices and triangles of a PLY file (ASCII or binary; polygons are fanned into triangles).
    With ``colors``, also the vertices' red, green and blue as floats in [0, 1] (None without them)."""
    with open(path, "rb") as f:
        if f.readline().strip() != b"ply":
            raise InputError(f"{path} is not a PLY file")
        fmt, elements = None, []
        while True:
            line = f.readline()
            if not line:
                raise InputError(f"{path}: PLY header has no end_header")
            parts = line.decode("ascii", "replace").split()
            if not parts:
                continue
            if parts[0] == "format":
                fmt = parts[1]
            elif parts[0] == "element":
                elements.append((parts[1], int(parts[2]), []))
            elif parts[0] == "property":
                elements[-1][2].append(parts[1:])
            elif parts[0] == "end_header":
                break
        body = f.read()
    verts = faces = rgb = None
    vertex_props = next((props for name, _, props in elements if name == "vertex"), [])
    rgb_scale = 255.0 if any(p[-1] == "red" and p[0] in ("uchar", "uint8") for p in vertex_props) else 1.0
    if fmt == "ascii":
        tokens = body.split()
        pos = 0
        for name, count, props in elements:
            rows = []
            for _ in range(count):
                row = []
                for prop in props:
                    if prop[0] == "list":
                        n = int(tokens[pos]); pos += 1
                        row.append([float(t) for t in tokens[pos:pos + n]]); pos += n
                    else:
                        row.append(float(tokens[pos])); pos += 1
                rows.append(row)
            if name == "vertex":
                names = [p[-1] for p in props]
                verts = np.array([[r[names.index(a)] for a in "xyz"] for r in rows], np.float32)
                if all(c in names for c in ("red", "green", "blue")):
                    rgb = np.array([[r[names.index(c)] for c in ("red", "green", "blue")] for r in rows], np.float32)
            elif name == "face":
                faces = _fan([np.array(r[0], np.int64) for r in rows])
    else:
        endian = "<" if fmt == "binary_little_endian" else ">"
        pos = 0
        for name, count, props in elements:
            if all(p[0] != "list" for p in props):
                dt = np.dtype([(p[1], endian + _PLY_TYPES[p[0]]) for p in props])
                rec = np.frombuffer(body, dtype=dt, count=count, offset=pos)
                pos += dt.itemsize * count
                if name == "vertex":
                    verts = np.stack([rec[a] for a in "xyz"], axis=1).astype(np.float32)
                    if all(c in rec.dtype.names for c in ("red", "green", "blue")):
                        rgb = np.stack([rec[c] for c in ("red", "green", "blue")], axis=1).astype(np.float32)
                continue
            if name == "face" and len(props) == 1 and props[0][0] == "list":
                # Triangles only (what write_ply writes): one record each, read at once.
                ct, it = endian + _PLY_TYPES[props[0][1]], endian + _PLY_TYPES[props[0][2]]
                tri = np.dtype([("n", ct), ("i", it, (3,))])
                if len(body) - pos >= tri.itemsize * count:
                    rec = np.frombuffer(body, dtype=tri, count=count, offset=pos)
                    if np.all(rec["n"] == 3):
                        faces = rec["i"].astype(np.int32)
                        pos += tri.itemsize * count
                        continue
            polys = []
            for _ in range(count):
                for p in props:
                    if p[0] == "list":
                        ct, it = np.dtype(endian + _PLY_TYPES[p[1]]), np.dtype(endian + _PLY_TYPES[p[2]])
                        n = int(np.frombuffer(body, ct, 1, pos)[0]); pos += ct.itemsize
                        polys.append(np.frombuffer(body, it, n, pos).astype(np.int64)); pos += it.itemsize * n
                    else:
                        pos += np.dtype(_PLY_TYPES[p[0]]).itemsize
            if name == "face":
                faces = _fan(polys)
    if verts is None or faces is None:
        raise InputError(f"{path}: PLY needs vertex and face elements")
    if not colors:
        return verts, faces
    return verts, faces, None if rgb is None else rgb / np.float32(rgb_scale)


def _fan(polys) -> np.ndarray:
    tris = [(p[0], p[i], p[i + 1]) for p in polys for i in range(1, len(p) - 1)]
    return np.array(tris, np.int32).reshape(-1, 3)
