"""How good a reconstruction is: against the masks, and against ground truth when known."""

from __future__ import annotations

import numpy as np

from .device import map_on_cores
from .grid import Grid
from .viewset import BACKGROUND, OBJECT, ViewSet


def silhouette_iou(masks: list[np.ndarray], depths: list[np.ndarray]) -> np.ndarray:
    """Per view, IoU of the mesh's silhouette (finite depth) with the mask's object pixels.

    Unknown mask pixels are left out of both sets. A view with no object and no mesh scores 1.
    """
    out = np.ones(len(masks))
    for i, (m, d) in enumerate(zip(masks, depths)):
        known = (m == BACKGROUND) | (m == OBJECT)
        drawn = np.isfinite(d) & known
        obj = (m == OBJECT)
        union = np.count_nonzero(drawn | obj)
        if union:
            out[i] = np.count_nonzero(drawn & obj) / union
    return out


def silhouette_iou_on(views: ViewSet, depth, device) -> np.ndarray:
    """:func:`silhouette_iou` of the flat device ``depth`` of :func:`~volrecon.mesh.depth_buffers`
    (``keep_on_device``), counted on ``device`` in one pass over the pixels."""
    from .device import launch_slabs, warp
    from .kernels import raster
    from .resident import upload_views

    wp = warp()
    dv = upload_views(views, device)
    rows = int(dv.sizes[:, 1].max())
    counts = wp.empty((len(views), rows, 2), dtype=wp.int32, device=device.name)
    launch_slabs(raster.silhouette_rows, (len(views), rows), device,
                 lambda v0: [v0, dv.cameras, dv.masks, depth, counts], cost_per_item=int(dv.sizes[:, 0].max()))
    both, either = counts.numpy().sum(axis=1, dtype=np.int64).T
    return np.where(either > 0, both / np.maximum(either, 1), 1.0)


def occupancy_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two boolean grids."""
    union = np.count_nonzero(a | b)
    return float(np.count_nonzero(a & b) / union) if union else 1.0


def sample_surface(vertices: np.ndarray, faces: np.ndarray, n: int, *, seed: int = 0) -> np.ndarray:
    """``n`` points uniformly by area on a triangle mesh (deterministic for a seed)."""
    v = np.asarray(vertices, np.float64)
    if len(faces) == 0:
        return np.zeros((0, 3))
    a, b, c = v[faces[:, 0]], v[faces[:, 1]], v[faces[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    rng = np.random.default_rng(seed)
    tri = rng.choice(len(faces), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    return (1 - s)[:, None] * a[tri] + (s * (1 - r2))[:, None] * b[tri] + (s * r2)[:, None] * c[tri]


def _closest_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Closest points on triangles (a, b, c) to points p, all (n, 3): Ericson's region tests."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = np.einsum("ij,ij->i", ab, ap), np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3, d4 = np.einsum("ij,ij->i", ab, bp), np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5, d6 = np.einsum("ij,ij->i", ab, cp), np.einsum("ij,ij->i", ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    denom = va + vb + vc
    with np.errstate(divide="ignore", invalid="ignore"):
        v = vb / denom
        w = vc / denom
    out = a + ab * v[:, None] + ac * w[:, None]  # inside the face
    with np.errstate(divide="ignore", invalid="ignore"):
        # Edge regions, then vertex regions (later assignments win, as in the sequential tests).
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        m = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)
        out[m] = (b + (c - b) * t_bc[:, None])[m]
        t_ac = d2 / (d2 - d6)
        m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        out[m] = (a + ac * t_ac[:, None])[m]
        t_ab = d1 / (d1 - d3)
        m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        out[m] = (a + ab * t_ab[:, None])[m]
    m = (d6 >= 0) & (d5 <= d6)
    out[m] = c[m]
    m = (d3 >= 0) & (d4 <= d3)
    out[m] = b[m]
    m = (d1 <= 0) & (d2 <= 0)
    out[m] = a[m]
    bad = ~np.isfinite(out).all(axis=1)  # degenerate triangles: their nearest vertex
    if np.any(bad):
        cand = np.stack([a[bad], b[bad], c[bad]], axis=1)
        k = np.argmin(np.linalg.norm(cand - p[bad][:, None], axis=2), axis=1)
        out[bad] = cand[np.arange(len(k)), k]
    return out


def point_mesh_distance(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, *, k: int = 8) -> np.ndarray:
    """Distance from each point to a triangle mesh: exact to the nearest of the ``k`` triangles
    whose centroids are closest (enough for meshes of even triangle size, as ours are)."""
    from scipy.spatial import cKDTree

    v = np.asarray(vertices, np.float64)
    a, b, c = v[faces[:, 0]], v[faces[:, 1]], v[faces[:, 2]]
    k = min(k, len(faces))
    _, idx = cKDTree((a + b + c) / 3.0).query(points, k=k)
    idx = idx.reshape(len(points), k)
    p = np.repeat(np.asarray(points, np.float64), k, axis=0)
    t = idx.ravel()
    d = np.linalg.norm(_closest_on_triangles(p, a[t], b[t], c[t]) - p, axis=1).reshape(len(points), k)
    return d.min(axis=1)


def chamfer_voxels(vertices_a, faces_a, vertices_b, faces_b, voxel_size: float, *, samples: int = 60000,
                   seed: int = 0) -> float:
    """Symmetric chamfer distance between two meshes, in voxels: the mean of both directions'
    mean distance from points sampled on one surface to the other surface."""
    if len(faces_a) == 0 or len(faces_b) == 0:
        return float("inf")
    pa = sample_surface(vertices_a, faces_a, samples, seed=seed)
    pb = sample_surface(vertices_b, faces_b, samples, seed=seed + 1)
    d_ab = point_mesh_distance(pa, vertices_b, faces_b)
    d_ba = point_mesh_distance(pb, vertices_a, faces_a)
    return float(0.5 * (d_ab.mean() + d_ba.mean()) / voxel_size)


def occupancy_from_mesh(vertices: np.ndarray, faces: np.ndarray, grid: Grid) -> np.ndarray:
    """Voxels whose centres lie inside a closed mesh, by crossing parity along the grid's k axis."""
    nx, ny, nz = grid.shape
    g = grid.to_grid(vertices)  # continuous grid coordinates
    a, b, c = g[faces[:, 0]], g[faces[:, 1]], g[faces[:, 2]]
    # Marching-cubes vertices sit exactly on voxel-centre columns of their own grid; a column
    # through a vertex would cross its triangles ambiguously, so columns are nudged off them.
    nudge = np.array([1.37e-4, 2.71e-4])
    lo = np.floor(np.minimum(np.minimum(a, b), c)[:, :2] - 0.5 - nudge).astype(np.int64) + 1
    hi = np.floor(np.maximum(np.maximum(a, b), c)[:, :2] - 0.5 - nudge).astype(np.int64)
    lo = np.maximum(lo, 0)
    hi = np.minimum(hi, [nx - 1, ny - 1])
    span = np.maximum(hi - lo + 1, 0)
    counts = span[:, 0] * span[:, 1]
    toggles = np.zeros((nx, ny, nz + 1), np.int32)
    tri = np.repeat(np.arange(len(faces)), counts)
    if len(tri) == 0:
        return np.zeros(grid.shape, bool)
    start = np.repeat(np.cumsum(counts) - counts, counts)
    local = np.arange(len(tri)) - start
    ci = lo[tri, 0] + local // np.maximum(span[tri, 1], 1)
    cj = lo[tri, 1] + local % np.maximum(span[tri, 1], 1)
    px, py = ci + 0.5 + nudge[0], cj + 0.5 + nudge[1]
    A, B, C = a[tri], b[tri], c[tri]
    d = (B[:, 0] - A[:, 0]) * (C[:, 1] - A[:, 1]) - (C[:, 0] - A[:, 0]) * (B[:, 1] - A[:, 1])
    ok = np.abs(d) > 1e-14
    dd = np.where(ok, d, 1.0)
    w1 = ((px - A[:, 0]) * (C[:, 1] - A[:, 1]) - (C[:, 0] - A[:, 0]) * (py - A[:, 1])) / dd
    w2 = ((B[:, 0] - A[:, 0]) * (py - A[:, 1]) - (px - A[:, 0]) * (B[:, 1] - A[:, 1])) / dd
    w0 = 1 - w1 - w2
    # Half-open tests so a column through a shared edge crosses exactly once.
    hit = ok & (w0 >= 0) & (w1 >= 0) & (w2 >= 0) & ~((w0 == 0) & (w1 == 0)) & (w1 < 1) & (w2 < 1)
    z = w0 * A[:, 2] + w1 * B[:, 2] + w2 * C[:, 2]
    first = np.clip(np.ceil(z - 0.5), 0, nz).astype(np.int64)  # first voxel centre above the crossing
    np.add.at(toggles, (ci[hit], cj[hit], first[hit]), 1)
    return (np.cumsum(toggles, axis=2)[:, :, :nz] % 2).astype(bool)


def surface_report(views: ViewSet, depths: list[np.ndarray], good_views=None, *, on_device=None) -> dict:
    """Silhouette IoU min/mean over ``good_views`` (all by default), plus the per-view list.
    ``on_device``: (flat device depth, device) to count the IoU where the depth was drawn."""
    ious = silhouette_iou(views.masks, depths) if on_device is None else silhouette_iou_on(views, *on_device)
    sel = np.arange(len(views)) if good_views is None else np.asarray(good_views, int)
    return {"silhouette_iou_min": float(ious[sel].min()), "silhouette_iou_mean": float(ious[sel].mean()),
            "silhouette_iou_per_view": [round(float(x), 5) for x in ious]}


def reprojection_colour_error(views: ViewSet, depths: list[np.ndarray], colour_at, *, step: float = 0.0,
                              check_cancel=None, on_cores: bool = True) -> dict:
    """The coloured result drawn into every view against the photo, inside the masks.

    Each object pixel the mesh covers (finite ``depths``) is lifted to its surface point,
    ``step`` further along its ray (into the solid), and coloured by ``colour_at(points)``.

    Returns
    -------
    dict
        ``colour_error_mean``: mean absolute difference per channel (sRGB, 0-1) over those
        pixels of all views; ``colour_error_per_view``; ``colour_error_coverage``: the share of
        object pixels the mesh covers (the others have no colour to compare).

    ``on_cores``: the views on a thread per core (``colour_at`` must then be safe to call from
    several threads at once: numpy, or Warp on the CPU); else one after another.
    """
    if views.images is None:
        return {}

    def one_view(v: int):
        """(mean error or None, sum of the per-pixel means, pixels covered, object pixels) of view v."""
        if check_cancel is not None:  # a view's lookups take tenths of a second at 368^3
            check_cancel()
        mask, depth = views.masks[v], depths[v]
        obj = mask == OBJECT
        hit = obj & np.isfinite(depth)
        counted, covered = int(np.count_nonzero(obj)), int(np.count_nonzero(hit))
        if not covered:
            return None, 0.0, covered, counted
        y, x = np.nonzero(hit)
        rays_cam = np.stack([x + 0.5, y + 0.5, np.ones(len(x))], axis=1) @ np.linalg.inv(views.K[v]).T
        E = views.world_to_cam[v]
        points_cam = rays_cam * depth[y, x][:, None]
        dirs = rays_cam / np.linalg.norm(rays_cam, axis=1, keepdims=True)
        world = (points_cam + step * dirs - E[:3, 3]) @ E[:3, :3]
        diff = np.abs(np.asarray(colour_at(world), np.float64) - views.images[v][y, x])
        return round(float(diff.mean()), 5), float(diff.mean(axis=1).sum()), covered, counted

    # The views on every core: their numpy work lets go of the interpreter (1.75 s on one core
    # of two for 36 views of 1024x768 at 64^3). The sums are taken in view order, as before.
    per_view = map_on_cores(one_view, range(len(views))) if on_cores else [one_view(v) for v in range(len(views))]
    total, covered, counted = 0.0, 0, 0
    for _, view_total, view_covered, view_counted in per_view:
        total += view_total
        covered += view_covered
        counted += view_counted
    return {"colour_error_mean": total / max(covered, 1), "colour_error_per_view": [e for e, _, _, _ in per_view],
            "colour_error_coverage": covered / max(counted, 1)}


def reference_depth_error(views: ViewSet, reference: int, vertices: np.ndarray, faces: np.ndarray, device) -> dict:
    """Depth error of a surface against the ground truth in the reference view, in pixels.

    Both meshes are drawn into view ``reference``; at every object pixel that both cover, the
    depth difference is divided by the width of one pixel at the true depth (depth / focal), so
    1.0 means the surface is off by one pixel's footprint: the paper's "1/10 pixel" measure.

    Returns
    -------
    dict
        ``depth_rms_pixels``, ``depth_median_pixels``, ``depth_p90_pixels``, ``depth_within_1px``
        (share of the compared pixels off by less than one), ``depth_rms_world``,
        ``depth_coverage`` (share of the view's object pixels the surface covers);
        ``surface_rms_pixels`` and ``surface_median_pixels``: points sampled on the surface, their
        distance to the true surface over one pixel's footprint at their depth (the accuracy
        measure of multi-view stereo benchmarks; unlike the depth maps it does not blow up where a
        ridge's occluding edge shifts sideways by a fraction of a pixel). Empty without ground truth.
    """
    from .mesh import depth_buffers

    if views.ground_truth is None or len(faces) == 0:
        return {}
    one = ViewSet(K=views.K[reference:reference + 1], world_to_cam=views.world_to_cam[reference:reference + 1],
                  masks=[views.masks[reference]], bbox=views.box_to_world)
    got = depth_buffers(one, vertices, faces, device)[0]
    want = depth_buffers(one, *views.ground_truth.mesh(), device)[0]
    obj = (views.masks[reference] == OBJECT) & np.isfinite(want)
    both = obj & np.isfinite(got)
    if not both.any():
        return {"depth_coverage": 0.0}
    focal = 0.5 * (views.K[reference, 0, 0] + views.K[reference, 1, 1])
    points = sample_surface(vertices, faces, 60000, seed=0)
    depth_at = points @ views.world_to_cam[reference, 2, :3] + views.world_to_cam[reference, 2, 3]
    in_front = depth_at > 0
    accuracy = point_mesh_distance(points[in_front], *views.ground_truth.mesh()) * focal / depth_at[in_front]
    diff = got[both] - want[both]
    pixels = np.abs(diff) * focal / want[both]
    return {"depth_rms_pixels": float(np.sqrt(np.mean(pixels ** 2))),
            "depth_median_pixels": float(np.median(pixels)),
            "depth_p90_pixels": float(np.percentile(pixels, 90)),
            "depth_within_1px": float(np.mean(pixels < 1.0)),
            "depth_rms_world": float(np.sqrt(np.mean(diff ** 2))),
            "depth_coverage": float(both.sum() / max(obj.sum(), 1)),
            "surface_rms_pixels": float(np.sqrt(np.mean(accuracy ** 2))),
            "surface_median_pixels": float(np.median(accuracy)),
            "depth_reference_view": views.view_name(reference)}


def held_out_silhouettes(views: ViewSet, vertices: np.ndarray, faces: np.ndarray, device) -> dict:
    """Silhouette IoU of a mesh drawn into views it was not made from (their masks' certain
    pixels), min, mean and per view."""
    from .mesh import depth_buffers

    ious = silhouette_iou(views.masks, depth_buffers(views, vertices, faces, device))
    return {"silhouette_iou_min": float(ious.min()), "silhouette_iou_mean": float(ious.mean()),
            "silhouette_iou_per_view": [round(float(x), 5) for x in ious]}
