"""The visual hull: a smooth, clamped level set of the intersection of silhouette cones.

Coarse to fine: cells of 4^k voxels are decided OUTSIDE or INSIDE by exact pixel counts under
their footprints (a summed-area table per view), and only voxels in undecided cells project into
every view.
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np

from .device import Device, launch_slabs, map_on_cores, warp, warp_mat44
from .errors import InputError
from .grid import Grid
from .resident import DeviceViews, upload_views
from .sampling import bilinear, project_points
from .viewset import BACKGROUND, OBJECT, ViewSet

MAX_COVERAGE_LEVEL = 12
# Coverage texel edge in voxel footprints, at the box's nearest point to each camera.
COVERAGE_TEXEL_VOXELS = 1.0


def check_box_in_view(views: ViewSet, grid: Grid) -> np.ndarray:
    """Depth range of the grid in each view; refuse a box that no camera sees.

    Returns
    -------
    (V,) array of the nearest positive depth of the grid per view (inf if all behind).
    """
    corners = grid.corners()
    E = views.world_to_cam
    depth = np.einsum("vj,cj->vc", E[:, 2, :3], corners) + E[:, 2, 3][:, None]
    if np.all(depth <= 0):
        raise InputError("the reconstruction box is behind every camera: move the box in front of the views")
    P = views.projection_matrices()
    in_front = depth.max(axis=1) > 0
    # A box that projects outside every image leaves nothing to reconstruct.
    hom = np.concatenate([corners, np.ones((8, 1))], axis=1)
    seen_any = False
    for v in range(len(views)):
        if not in_front[v]:
            continue
        pts = hom @ P[v].T
        front = pts[:, 2] > 0
        if not np.all(front):
            seen_any = True  # the camera is inside or next to the box
            break
        uv = pts[:, :2] / pts[:, 2:3]
        w, h = views.image_sizes[v]
        if uv[:, 0].max() >= 0 and uv[:, 1].max() >= 0 and uv[:, 0].min() < w and uv[:, 1].min() < h:
            seen_any = True
            break
    if not seen_any:
        raise InputError("the reconstruction box lies outside every view's image: no camera sees it")
    near = np.where(depth > 0, depth, np.inf).min(axis=1)
    return near


# The search for where the object can be: cells per box axis at the start, and at most so many
# halvings, while the cells to test stay under the budget (an object that fills much of its box
# is bounded well by coarse cells; one in a vast box is small in it, and its cells few).
OBJECT_SEARCH_CELLS = 8
OBJECT_SEARCH_ROUNDS = 4
OBJECT_SEARCH_BUDGET = 6000
# Views whose tests of a round are held at once (memory: about a MB per view at the budget).
OBJECT_SEARCH_VIEWS_AT_ONCE = 6
# Longest side of the coarse occupancy image each mask is pooled to for that search.
OBJECT_SEARCH_PIXELS = 256


def search_levels(views: ViewSet) -> np.ndarray:
    """Per view, the level whose blocks (2^(level-1) pixels) pool its mask to at most
    OBJECT_SEARCH_PIXELS on a side for the object search: the hull's own block counts, so that a
    GPU builds them with the pyramid's kernels."""
    longest = np.array([max(m.shape) for m in views.masks], np.int64)
    block = np.maximum(1, -(-longest // OBJECT_SEARCH_PIXELS))
    return (1 + np.ceil(np.log2(block))).astype(np.int32)


def _pooled_masks(views: ViewSet) -> tuple[list[np.ndarray], np.ndarray]:
    """Per view, the summed-area table of non-background pixel counts in blocks of b pixels at
    :func:`search_levels` (pixels past the edge unknown), and the b's: the search's numpy twin."""
    blocks = (1 << (search_levels(views) - 1)).astype(np.int64)
    # Whether a block holds any non-background pixel, not how many: the search asks only that.
    return [reference_table(_any_in_blocks(m, int(b))) for m, b in zip(views.masks, blocks)], blocks


def _any_in_blocks(mask: np.ndarray, b: int) -> np.ndarray:
    """Blocks of b pixels holding a non-background pixel (pixels past the edge unknown, as in
    :func:`reference_blocks`)."""
    h, w = mask.shape
    hb, wb = -(-h // b), -(-w // b)
    if b in (2, 4, 8) and w % b == 0 and BACKGROUND == 0:
        # b neighbouring uint8 pixels read as one wider integer are non-zero together: the
        # row-wise "any" without a pass over each pixel (a tenth of the time at 1024x768).
        rows = np.ascontiguousarray(mask).view({2: np.uint16, 4: np.uint32, 8: np.uint64}[b]) != 0
        pad = np.ones((hb * b, wb), bool)
        pad[:h] = rows
        return pad.reshape(hb, b, wb).any(axis=1)
    pad = np.ones((hb * b, wb * b), bool)
    pad[:h, :w] = mask != BACKGROUND
    return pad.reshape(hb, b, wb, b).any(axis=(1, 3))


_CORNERS = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], np.float64)


def object_near_depth(views: ViewSet, grid: Grid, device: Device | None = None) -> np.ndarray:
    """Per view, the nearest depth at which the object can lie inside the box.

    A coarse, conservative hull: the box is cut into cells, and a cell goes when some view sees
    all of it in front, inside its image, over background only; the cells left on the boundary
    of what is left are halved and tested again (an enclosed cell is never the nearest). The
    nearest corner of what is left that most views see, per view, bounds the object's depth there
    from below (inf where nothing is left: the hull is empty). A box much larger than the object,
    or reaching close to a camera, then leaves the level of detail where the object is.

    ``device``: where the cells are tested (a Warp kernel); None tests them in numpy, the plain
    reference (float64; the kernel's float32 keeps a cell on a hair's doubt, never lets one go
    that numpy keeps).
    """
    if device is not None:
        return _object_near_depth_kernels(views, device)
    seen_empty, nearest_of = _cells_seen_empty_numpy(views, *_pooled_masks(views)), _cells_near_depth_numpy(views)
    nearest = np.full(len(views), np.inf)

    def settle(cells: np.ndarray, n: int) -> None:
        """Fold the corners of ``cells`` (of a box cut n^3) that most views see into ``nearest``."""
        if len(cells):
            np.minimum(nearest, nearest_of(cells, n), out=nearest)

    n = OBJECT_SEARCH_CELLS
    lo = np.argwhere(np.ones((n, n, n), bool)).astype(np.float64)  # cells of the unit cube [-1, 1]^3 cut n^3
    for round_ in range(OBJECT_SEARCH_ROUNDS + 1):
        lo = lo[~seen_empty(lo, n)]
        if len(lo) == 0:
            break
        idx = lo.astype(np.int64)
        kept = np.zeros((n + 2, n + 2, n + 2), bool)
        kept[tuple((idx + 1).T)] = True
        enclosed = np.ones(len(lo), bool)
        for axis in range(3):
            for step in (-1, 1):
                shifted = idx + 1
                shifted[:, axis] += step
                enclosed &= kept[tuple(shifted.T)]
        settle(lo[enclosed], n)
        lo = lo[~enclosed]
        if round_ == OBJECT_SEARCH_ROUNDS or 8 * len(lo) > OBJECT_SEARCH_BUDGET:
            break
        lo = (lo[:, None, :] * 2 + _CORNERS[None]).reshape(-1, 3)
        n *= 2
    settle(lo, n)
    return nearest


def _object_near_depth_kernels(views: ViewSet, device: Device, *, stop_early: bool = True) -> np.ndarray:
    """:func:`object_near_depth`'s rounds in kernels on ``device``: each round's cells marked on
    the box cut n^3 (at most 128^3 bytes), settled there, and the search's end decided there; the
    host reads that end after each round and stops (``stop_early``). Without it every round is
    launched (those after the end test no cell) and the host never waits until the nearest corners
    come back: the two give the same depths, and on an H200 stopping early measured faster
    (1.12-1.51 ms against 1.56-1.69 ms on cup and sphere, three runs), so it is the default."""
    wp = warp()
    from .kernels import hull as k

    dev = device.name
    dv = upload_views(views, device)
    kept_of = _search_cells_kept(views, dv)
    finest = OBJECT_SEARCH_CELLS << OBJECT_SEARCH_ROUNDS
    nearest = wp.full((finest, len(views)), np.inf, dtype=wp.float32, device=dev)
    state = wp.zeros(3, dtype=wp.int32, device=dev)
    most = max(2, (len(views) + 1) // 2)
    n = OBJECT_SEARCH_CELLS
    kept = wp.empty((0, 0, 0), dtype=wp.uint8, device=dev)
    def settle(kept, n: int, boundary: int) -> None:
        wp.launch(k.search_settle, dim=kept.shape, device=dev,
                  inputs=[kept, boundary, warp_mat44(_search_lattice_to_world(views, n)), len(views), dv.cameras,
                          most, nearest, state])

    for round_ in range(OBJECT_SEARCH_ROUNDS + 1):
        kept = kept_of(kept, n, state)
        settle(kept, n, 0)  # the enclosed cells, and the boundary ones counted
        wp.launch(k.search_decide, dim=1, device=dev,
                  inputs=[state, int(round_ == OBJECT_SEARCH_ROUNDS), OBJECT_SEARCH_BUDGET])
        settle(kept, n, 1)  # the boundary cells, if this round ended the search
        if stop_early and state.numpy()[0]:
            break
        n *= 2
    return nearest.numpy().astype(np.float64).min(axis=0)


def _search_lattice_to_world(views: ViewSet, n: int) -> np.ndarray:
    """Lattice point (i, j, k) of the box cut n^3 (the search's cells' corners) to world."""
    lattice_to_unit = np.diag([2.0 / n, 2.0 / n, 2.0 / n, 1.0])
    lattice_to_unit[:3, 3] = -1.0
    return views.box_to_world @ lattice_to_unit


def _search_cells_kept(views: ViewSet, dv: DeviceViews):
    """The object search's cell test in a kernel on the views' device, over the block counts the
    pyramid's kernels make there: ``kept_of(coarser, n, state)``, the cells of the box cut n^3
    (uint8 on the device) that no view sees over background only, of the halves of ``coarser``'s
    boundary cells (of all of them when ``coarser`` is empty; of none once ``state`` says the
    search ended)."""
    wp = warp()
    from .kernels import hull as k

    covers, table = _search_tables(views, dv)
    unit_to_world = warp_mat44(views.box_to_world)

    def kept_of(coarser, n: int, state=None):
        kept = wp.empty((n, n, n), dtype=wp.uint8, device=dv.device.name)
        going = state if state is not None else wp.zeros(1, dtype=wp.int32, device=dv.device.name)
        launch_slabs(k.search_cells_kept, kept.shape, dv.device,
                     lambda c0: [c0, coarser, unit_to_world, dv.cameras, covers, table, len(views), going, kept],
                     cost_per_item=len(views))
        return kept

    return kept_of


def _search_tables(views: ViewSet, dv: DeviceViews):
    """The object search's block tables on the views' device, in the pyramid's layout: a GPU
    builds them with the pyramid's kernels; on the CPU numpy is faster (Warp's scans run on one
    thread), and blocks that hold anything (0/1) answer the search as counts do."""
    wp = warp()
    from .kernels import hull as k

    levels = search_levels(views)
    if dv.device.is_cuda:
        pyr = build_pyramid(views, dv, levels, coverage=False)
        return pyr.covers, pyr.table
    tables, _ = _pooled_masks(views)
    covers, _, _ = _pyramid_layout(dv, levels)
    dev = dv.device.name
    return (wp.array(covers, dtype=k.HullCoverage, device=dev),
            wp.array(np.concatenate([t.ravel() for t in tables]), dtype=wp.int32, device=dev))


def _cells_near_depth_numpy(views: ViewSet):
    """Per view, the nearest corner of the cells (of the box cut n^3) that most views see: the
    plain reference (a cell reaching behind a camera gives its corner there, a bound <= 0)."""
    E = views.world_to_cam
    to_world = views.box_to_world

    def nearest_of(cells: np.ndarray, n: int) -> np.ndarray:
        centres = ((cells + 0.5) * (2.0 / n) - 1.0) @ to_world[:3, :3].T + to_world[:3, 3]
        cells = cells[_seen_by_most(views, centres)]
        if len(cells) == 0:
            return np.full(len(views), np.inf)
        unit = ((cells[:, None, :] + _CORNERS[None]) * (2.0 / n) - 1.0).reshape(-1, 3)
        return ((unit @ to_world[:3, :3].T + to_world[:3, 3]) @ E[:, 2, :3].T + E[:, 2, 3]).min(axis=0)

    return nearest_of


def _cells_seen_empty_numpy(views: ViewSet, tables: list[np.ndarray], blocks: np.ndarray):
    """The cell test of :func:`object_near_depth` in numpy (float64): the plain reference."""
    Pm = views.projection_matrices()
    to_world = views.box_to_world
    # Every view's blocks in one flat table, so that each round tests all views at once.
    sat_offset = np.cumsum([0] + [t.size for t in tables])[:-1]
    flat_sat = np.concatenate([t.ravel() for t in tables])
    block = blocks.astype(np.float64)[:, None, None]
    cols = np.array([t.shape[1] for t in tables], np.int64)[:, None]
    last_col, last_row = (cols - 2).astype(np.float64), np.array([t.shape[0] - 2 for t in tables],
                                                                  np.float64)[:, None]
    wh = np.array(views.image_sizes, np.float64)

    def seen_empty(lo: np.ndarray, n: int) -> np.ndarray:
        # Neighbouring cells share corners: project each lattice corner once.
        corner = (lo[:, None, :] + _CORNERS[None]).reshape(-1, 3).astype(np.int64)
        keys, which = np.unique((corner[:, 0] * (n + 1) + corner[:, 1]) * (n + 1) + corner[:, 2], return_inverse=True)
        lattice = np.stack([keys // ((n + 1) ** 2), keys // (n + 1) % (n + 1), keys % (n + 1)], axis=1)
        world = (lattice * (2.0 / n) - 1.0) @ to_world[:3, :3].T + to_world[:3, 3]
        empty = np.zeros(len(lo), bool)
        # A few views at a time: all of them at once would hold tens of MB per round.
        for at in range(0, len(Pm), OBJECT_SEARCH_VIEWS_AT_ONCE):
            vs = slice(at, at + OBJECT_SEARCH_VIEWS_AT_ONCE)
            q = np.matmul(world, Pm[vs, :, :3].transpose(0, 2, 1)) + Pm[vs, None, :, 3]  # (views, corners, xyz)
            z = q[..., 2]
            safe = np.where(z > 1e-9, z, 1.0)
            cells_of = (len(q), len(lo), 8)
            front = np.all((z > 1e-9)[:, which].reshape(cells_of), axis=2)
            u, v = (q[..., 0] / safe)[:, which].reshape(cells_of), (q[..., 1] / safe)[:, which].reshape(cells_of)
            u0, u1, v0, v1 = u.min(axis=2), u.max(axis=2), v.min(axis=2), v.max(axis=2)
            inside = front & (u0 >= 0) & (v0 >= 0) & (u1 < wh[vs, :1]) & (v1 < wh[vs, 1:])
            b = block[vs, :, 0]
            c0 = np.clip(np.floor(u0 / b), 0, last_col[vs]).astype(np.int64)
            c1 = np.clip(np.floor(u1 / b), 0, last_col[vs]).astype(np.int64) + 1
            r0 = np.clip(np.floor(v0 / b), 0, last_row[vs]).astype(np.int64) * cols[vs] + sat_offset[vs, None]
            r1 = np.clip(np.floor(v1 / b), 0, last_row[vs]).astype(np.int64) * cols[vs] + sat_offset[vs, None] + cols[vs]
            hits = flat_sat[r1 + c1] - flat_sat[r0 + c1] - flat_sat[r1 + c0] + flat_sat[r0 + c0]
            empty |= np.any(inside & (hits == 0), axis=0)
        return empty

    return seen_empty


def _views_count(views: ViewSet, points: np.ndarray, *, z_min: float) -> np.ndarray:
    """Per point, how many views have it in front of them (past ``z_min``) and inside their image."""
    count = np.zeros(len(points), np.int32)
    for P, (w, h) in zip(views.projection_matrices(), views.image_sizes):
        u, y, _, front = project_points(P, points, z_min=z_min)
        count += front & (u >= 0) & (y >= 0) & (u < w) & (y < h)
    return count


def _seen_by_most(views: ViewSet, points: np.ndarray) -> np.ndarray:
    """Which points at least half the views (and two) have in front of them, inside their image:
    what fewer see is no part of the object the result keeps (see ``pieces``)."""
    return _views_count(views, points, z_min=1e-9) >= max(2, (len(views) + 1) // 2)


# The methods take the object's depth over the box's only where it is this many times deeper.
METHODS_NEAR_FACTOR = 1.5
# Carve again when the hull shows the levels of detail should be this many levels finer.
RECARVE_LEVELS = 2
# Blocks of voxels the hull's occupancy is pooled to when its depth per view is taken.
OCCUPIED_BLOCK = 4


def occupied_near_depth(occupancy: np.ndarray, grid: Grid, views: ViewSet) -> np.ndarray:
    """Per view, the nearest depth of the occupied voxels' blocks (OCCUPIED_BLOCK voxels on a side,
    their corners: a bound from below within a block)."""
    b = OCCUPIED_BLOCK
    shape = [-(-n // b) for n in occupancy.shape]
    if b == 4 and all(n % b == 0 for n in occupancy.shape):
        # Four voxels along z read as one uint32 are non-zero together (a tenth of the time).
        along_z = np.ascontiguousarray(occupancy, dtype=bool).view(np.uint32) != 0
        return blocks_near_depth(along_z.reshape(shape[0], b, shape[1], b, shape[2]).any(axis=(1, 3)), grid, views)
    pad = np.zeros([n * b for n in shape], bool)
    pad[tuple(slice(0, n) for n in occupancy.shape)] = occupancy
    return blocks_near_depth(pad.reshape(shape[0], b, shape[1], b, shape[2], b).any(axis=(1, 3, 5)), grid, views)


def blocks_near_depth(blocks: np.ndarray, grid: Grid, views: ViewSet) -> np.ndarray:
    """Per view, the nearest depth of the marked blocks of OCCUPIED_BLOCK voxels that most views
    see (the corners of each block: a bound from below within it); inf where none is marked."""
    b = OCCUPIED_BLOCK
    lo = np.argwhere(blocks).astype(np.float64) * b
    lo = lo[_seen_by_most(views, (lo + b / 2) @ grid.grid_to_world[:3, :3].T + grid.grid_to_world[:3, 3])]
    E = views.world_to_cam
    per_index = grid.grid_to_world[:3, :3].T @ E[:, 2, :3].T  # (3, V): depth per grid step
    at_origin = grid.grid_to_world[:3, 3] @ E[:, 2, :3].T + E[:, 2, 3]
    offsets = np.array([[x, y, z] for x in (0, b) for y in (0, b) for z in (0, b)], np.float64)
    nearest = np.full(len(views), np.inf)
    # Blocks a chunk at a time: a 1024^3 hull has millions of blocks, and a depth per block and
    # view for all of them at once took gigabytes.
    for c0 in range(0, len(lo), NEAR_DEPTH_CHUNK):
        chunk = lo[c0:c0 + NEAR_DEPTH_CHUNK]
        first = chunk @ per_index + at_origin
        nearest_corner = first + b * np.minimum(per_index, 0.0).sum(axis=0)
        farthest_corner = first + b * np.maximum(per_index, 0.0).sum(axis=0)
        if np.all((nearest_corner > 0) | (farthest_corner <= 0)):  # no block reaches behind a camera
            depth = nearest_corner
        else:
            depth = (chunk[:, None, :] + offsets[None]).reshape(-1, 3) @ per_index + at_origin
        np.minimum(nearest, np.where(depth > 0, depth, np.inf).min(axis=0), out=nearest)
    return nearest


# Blocks whose depths blocks_near_depth takes at once (a few tens of MB at 36 views).
NEAR_DEPTH_CHUNK = 1 << 16


def device_blocks_near_depth(blocks, grid_to_world: np.ndarray, dv: DeviceViews, *, block: int = OCCUPIED_BLOCK,
                             in_front_only: bool = True) -> np.ndarray:
    """:func:`blocks_near_depth` of blocks marked in a device array (uint8, one per block of
    ``block`` voxels of a grid), in a kernel on the views' device: at 1024^3 numpy took seconds
    over the hull's millions of blocks. Without ``in_front_only`` a block reaching behind a
    camera gives its corner there (the object search's bound)."""
    wp = warp()
    from .kernels import hull as k

    shape = tuple(int(n) for n in blocks.shape)
    views = dv.num_views
    nearest = wp.full((shape[0], views), np.inf, dtype=wp.float32, device=dv.device.name)
    launch_slabs(k.blocks_near_depth, shape, dv.device,
                 lambda b0: [b0, blocks, float(block), warp_mat44(grid_to_world), views, dv.cameras,
                             max(2, (views + 1) // 2), int(in_front_only), nearest],
                 cost_per_item=views)
    return nearest.numpy().astype(np.float64).min(axis=0)


def device_occupied_near_depth(occupancy, grid: Grid, dv: DeviceViews) -> np.ndarray:
    """:func:`occupied_near_depth` of an occupancy grid on the device (uint8)."""
    wp = warp()
    from .kernels import hull as k

    b = OCCUPIED_BLOCK
    blocks = wp.empty(tuple(-(-int(n) // b) for n in occupancy.shape), dtype=wp.uint8, device=dv.device.name)
    launch_slabs(k.occupied_blocks, blocks.shape, dv.device, lambda b0: [b0, occupancy, blocks], cost_per_item=64)
    return device_blocks_near_depth(blocks, grid.grid_to_world, dv)


def check_cameras_outside_box(views: ViewSet) -> None:
    """Refuse a box that holds a camera: what lies behind that camera would be carved by none of
    its pixels, and its near voxels project without bound."""
    local = np.linalg.inv(views.box_to_world)
    for v in range(len(views)):
        R, t = views.world_to_cam[v, :3, :3], views.world_to_cam[v, :3, 3]
        centre = local @ np.append(-R.T @ t, 1.0)
        if np.all(np.abs(centre[:3]) < 1.0):
            raise InputError(f"camera {_name(views, v)} is inside the reconstruction box: shrink the box to the "
                             "object (Auto Box finds one) so that every camera is outside it")


def check_masks_not_all_full(views: ViewSet, method: str = "visual_hull") -> None:
    """Refuse masks that are object everywhere for a method that needs silhouettes: they leave
    only the box. The message names the methods that need none."""
    if all(np.all(m == OBJECT) for m in views.masks):
        raise InputError(f"every mask is full: every pixel of every view is object, which leaves {method} only the "
                         "box; the masks are missing or inverted. Without silhouettes, use graph_cut with the "
                         "cameras on one side of the box (a wall, a face, a terrain) or space_carving with "
                         "start='box'")


def _name(views: ViewSet, v: int) -> str:
    return repr(views.names[v]) if views.names is not None else str(v)


def disagreeing_view(views: ViewSet, samples: int = 24) -> str:
    """Why a hull came out empty, in words: the view without which the other silhouettes still
    share voxels (on a coarse lattice of the box), or that no single view explains it."""
    axis = (np.arange(samples) + 0.5) / samples * 2.0 - 1.0
    unit = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1).reshape(-1, 3)
    points = unit @ views.box_to_world[:3, :3].T + views.box_to_world[:3, 3]
    inside = np.zeros((len(views), len(points)), bool)
    for v, P in enumerate(views.projection_matrices()):
        uvw = np.concatenate([points, np.ones((len(points), 1))], axis=1) @ P.T
        front = uvw[:, 2] > 0
        uv = np.floor(uvw[:, :2] / np.where(front, uvw[:, 2], 1.0)[:, None]).astype(np.int64)
        h, w = views.masks[v].shape
        ok = front & (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] < w) & (uv[:, 1] < h)
        inside[v, ok] = views.masks[v][uv[ok, 1], uv[ok, 0]] != BACKGROUND
    count = inside.sum(axis=0)
    without = [int(np.sum((count == len(views) - 1) & ~inside[v])) for v in range(len(views))]
    worst = int(np.argmax(without))
    if without[worst] == 0:
        return ("no single view explains it: check that the box holds the object and the masks are not "
                "inverted")
    return (f"view {_name(views, worst)} disagrees with the others: without it the other silhouettes share "
            f"{100.0 * without[worst] / len(points):.1f}% of the box (check its mask and its camera)")


def pixels_per_voxel(views: ViewSet, grid: Grid, near_depth: np.ndarray) -> np.ndarray:
    """Per view, a voxel's footprint in pixels at the box's nearest point (1 if all behind)."""
    focal = np.sqrt(views.K[:, 0, 0] * views.K[:, 1, 1])
    with np.errstate(divide="ignore"):
        return np.where(np.isfinite(near_depth), focal * grid.voxel_size / near_depth, 1.0)


def coverage_levels(views: ViewSet, grid: Grid, near_depth: np.ndarray) -> np.ndarray:
    """Per-view level L of the coverage boxes (2^L pixels, at least 2): about one voxel's footprint.

    The per-view level set then ramps over about a voxel either side of the silhouette edge:
    enough for marching cubes to place vertices to a small fraction of a voxel, while the
    coarse passes still decide cells only a few voxels from the surface.
    """
    ppv = pixels_per_voxel(views, grid, near_depth)
    levels = np.round(np.log2(np.maximum(ppv * COVERAGE_TEXEL_VOXELS, 1.0)))
    return np.clip(levels, 1, MAX_COVERAGE_LEVEL).astype(np.int32)


@dataclass
class Pyramid:
    """Per-view coverage texels and the summed-area table of their counts, on the device."""

    cams: object  # wp.array of kernels.common.Camera (the view set's)
    covers: object  # wp.array of kernels.hull.HullCoverage
    coverage: object
    table: object


class KernelTimes:
    """Seconds per named launch, with the device synchronised around each (profiling only)."""

    def __init__(self, device: Device | None):
        self.device = device
        self.seconds: dict[str, float] = {}

    @contextmanager
    def __call__(self, name: str):
        wp = warp()
        wp.synchronize_device(self.device.name)
        t0 = time.perf_counter()
        yield
        wp.synchronize_device(self.device.name)
        self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - t0


@contextmanager
def _untimed(name: str):
    yield


def _pyramid_layout(dv: DeviceViews, levels: np.ndarray):
    """Where each view's coverage texels and table lie in the pyramid's flat arrays: the
    HullCoverage records (numpy), and the texels and table entries per view."""
    from .kernels import hull as k

    scale = (1 << (levels.astype(np.int64) - 1))
    cov_dims = np.stack([-(-dv.sizes[:, 0] // scale), -(-dv.sizes[:, 1] // scale)], axis=1)
    cov_counts = cov_dims[:, 0] * cov_dims[:, 1]
    table_counts = (cov_dims[:, 0] + 1) * (cov_dims[:, 1] + 1)
    # One structured array and one copy: building Warp structs field by field costs ~1 ms.
    covers = np.zeros(len(levels), dtype=np.dtype(k.HullCoverage.numpy_dtype()))
    covers["level"] = levels
    covers["cov_offset"] = np.concatenate([[0], np.cumsum(cov_counts)[:-1]])
    covers["cov_w"], covers["cov_h"] = cov_dims[:, 0], cov_dims[:, 1]
    covers["table_offset"] = np.concatenate([[0], np.cumsum(table_counts)[:-1]])
    return covers, cov_counts, table_counts


def build_pyramid(views: ViewSet, dv: DeviceViews, levels: np.ndarray, *, times: KernelTimes | None = None,
                  kernels: bool | None = None, coverage: bool = True) -> Pyramid:
    """Block counts, their summed-area table and the coverage texels at each view's level (not
    the texels without ``coverage``: the object search reads the table only).

    On the CPU numpy does this about twice as fast as Warp's one-thread launches (measured in
    the bench), so ``kernels=None`` takes numpy there and the kernels on a GPU; tests force both.
    """
    wp = warp()
    from .kernels import hull as k

    dev = dv.device.name
    covers, cov_counts, table_counts = _pyramid_layout(dv, levels)
    scale = (1 << (levels.astype(np.int64) - 1))
    pyr = Pyramid(
        cams=dv.cameras,
        covers=wp.array(covers, dtype=k.HullCoverage, device=dev),
        coverage=wp.empty(int(cov_counts.sum()) if coverage else 0, dtype=wp.float32, device=dev),
        table=wp.empty(int(table_counts.sum()), dtype=wp.int32, device=dev),
    )
    if kernels is None:
        kernels = dv.device.is_cuda
    if not kernels:
        if dv.device.is_cuda:
            raise ValueError("the numpy prepare writes through zero-copy views of CPU arrays only")
        with (times or _untimed)("prepare_numpy"):
            _fill_pyramid_on_host(views, pyr, levels)
        return pyr
    V = dv.num_views
    n_blocks = int(cov_counts.sum())
    if int((cov_counts * (scale * scale)).sum()) >= 2**31:
        raise InputError("the views hold more than 2^31 pixels in all: use fewer or smaller images")
    counts, scanned = (wp.empty(n_blocks, dtype=wp.int32, device=dev) for _ in range(2))
    widest = int(cov_counts.max())
    step = times or _untimed
    with step("count_blocks"):
        launch_slabs(k.count_blocks, (V, widest), dv.device,
                     lambda v0: [v0, dv.masks, pyr.cams, pyr.covers, counts])
    # The table from two device-wide scans: rows of every view in one, then columns in another.
    with step("scan_rows"):
        wp.utils.array_scan(counts, scanned, inclusive=True)
        launch_slabs(k.row_sums_transposed, (V, widest), dv.device, lambda v0: [v0, pyr.covers, scanned, counts])
    with step("scan_columns"):
        wp.utils.array_scan(counts, scanned, inclusive=True)
        launch_slabs(k.table_from_columns, (V, widest), dv.device, lambda v0: [v0, pyr.covers, scanned, pyr.table])
    if not coverage:
        return pyr
    with step("coverage"):
        launch_slabs(k.coverage_from_table, (V, widest), dv.device,
                     lambda v0: [v0, pyr.covers, pyr.table, pyr.coverage])
    return pyr


def cell_sizes(shape: tuple[int, int, int]) -> list[int]:
    """Cell edge lengths, coarse to fine, each a quarter of the one before, down to 4 voxels."""
    n = max(shape)
    top = 4
    while top * 4 * 8 <= n:
        top *= 4
    sizes = []
    s = top
    while s >= 4:
        sizes.append(s)
        s //= 4
    return sizes


@dataclass
class HullField:
    field: np.ndarray
    occupancy: np.ndarray
    stats: dict
    near_depth: np.ndarray | None = None  # per view, the depth the methods size rays and blocks by


def _fill_pyramid_on_host(views: ViewSet, pyr: Pyramid, levels: np.ndarray) -> None:
    """The CPU twin of the prepare kernels, written into the same flat layout."""
    covers = pyr.covers.numpy()
    coverage = pyr.coverage.numpy()
    table = pyr.table.numpy()

    def one(v):
        blocks = reference_blocks(views.masks[v], int(levels[v]))
        h, w = blocks.shape
        c0, t0 = covers["cov_offset"][v], covers["table_offset"][v]
        if coverage.size:
            coverage[c0:c0 + h * w] = reference_coverage(None, int(levels[v]), blocks).ravel()
        table[t0:t0 + (h + 1) * (w + 1)] = reference_table(blocks).ravel()

    map_on_cores(one, range(len(views)))


_LEVEL_TABLES: dict = {}


def _cell_levels(shape, device: Device):
    """Cell sizes, per-level offsets and shapes for a grid, with their device copies (cached)."""
    key = (tuple(shape), device.name)
    if key not in _LEVEL_TABLES:
        wp = warp()
        sizes = cell_sizes(shape)
        level_shape = np.array([[-(-n // s) for n in shape] for s in sizes], np.int32)
        counts = level_shape.prod(axis=1)
        level_offset = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int32)
        on_device = tuple(wp.array(a, dtype=wp.int32, device=device.name)
                          for a in (np.array(sizes, np.int32), level_offset, level_shape))
        _LEVEL_TABLES[key] = (sizes, level_offset, level_shape, on_device)
    return _LEVEL_TABLES[key]


def carve(dv: DeviceViews, pyr: Pyramid, grid: Grid, *, brute_force: bool = False, times: KernelTimes | None = None,
          check_cancel=None):
    """Run the classification passes and the final level-set pass; returns device arrays.
    ``check_cancel`` is called between passes and between batches of the last (it raises to stop)."""
    wp = warp()
    from .kernels import hull as k

    dev = dv.device.name
    shape = grid.shape
    g2w = warp_mat44(grid.grid_to_world)
    field = wp.empty(shape, dtype=wp.float32, device=dev)
    view_args = [dv.num_views, pyr.cams, pyr.covers, pyr.coverage]
    if brute_force:
        no_views = wp.zeros((1, (dv.num_views + 31) // 32), dtype=wp.uint32, device=dev)
        launch_slabs(k.brute_force_field, shape, dv.device,
                     lambda i0: [i0, g2w, float(grid.voxel_size)] + view_args + [no_views, field])
        return field, None, None
    status, level_offset, level_shape, edge_views = classify(dv, pyr, grid, times=times, check_cancel=check_cancel)
    sizes, _, _, (cell_size, level_offset_d, level_shape_d) = _cell_levels(shape, dv.device)
    occupancy = wp.empty(shape, dtype=wp.uint8, device=dev)
    with (times or _untimed)("finalize"):
        launch_slabs(k.finalize_field, shape, dv.device,
                     lambda i0: [i0, len(sizes), cell_size, level_offset_d, level_shape_d, status, g2w,
                                 float(grid.voxel_size)] + view_args + [edge_views, field, occupancy],
                     check_cancel=check_cancel, batch_rows=_rows_per_batch(shape, dv.device))
    return field, occupancy, (status, level_offset, level_shape, edge_views)


# Voxels the last pass computes between two looks at the cancel button (about 0.1 s on two CPU
# cores at 36 views; a GPU does a 512^3 grid in milliseconds).
CANCEL_BATCH_VOXELS_CPU = 1 << 22


def _rows_per_batch(shape, device: Device) -> int | None:
    if device.is_cuda:
        return None
    return max(1, CANCEL_BATCH_VOXELS_CPU // max(int(shape[1]) * int(shape[2]), 1))


def classify(dv: DeviceViews, pyr: Pyramid, grid: Grid, *, times: KernelTimes | None = None, check_cancel=None):
    """The classification passes, coarse to fine: every cell's status at every level (device),
    the levels' offsets and shapes (host), and per finest cell the views that may still matter
    there (device bit sets)."""
    wp = warp()
    from .kernels import hull as k

    dev = dv.device.name
    shape = grid.shape
    g2w = warp_mat44(grid.grid_to_world)
    words = (dv.num_views + 31) // 32
    sizes, level_offset, level_shape, (cell_size, level_offset_d, level_shape_d) = _cell_levels(shape, dv.device)
    status = wp.empty(int(level_shape.prod(axis=1).sum()), dtype=wp.uint8, device=dev)
    # Per finest cell, the views that may matter there; the coarser passes need none.
    edge_views = wp.empty((int(level_shape[-1].prod()), words), dtype=wp.uint32, device=dev)
    step = times or _untimed
    for level in range(len(sizes)):
        if check_cancel is not None:
            check_cancel()
        finest = int(level == len(sizes) - 1)
        with step(f"classify_{sizes[level]}"):
            launch_slabs(k.classify_cells, tuple(int(x) for x in level_shape[level]), dv.device,
                         lambda a0: [a0, level, cell_size, level_offset_d, level_shape_d, status, wp.vec3i(*shape),
                                     g2w, dv.num_views, pyr.cams, pyr.covers, pyr.table, finest, edge_views],
                         cost_per_item=dv.num_views * sizes[level] ** 2)
    return status, level_offset, level_shape, edge_views


def visual_hull(views: ViewSet, grid: Grid, device: Device, clock) -> HullField:
    """The smooth visual hull of ``views`` on ``grid``.

    Returns
    -------
    HullField
        ``field`` float32 level set clamped to [-1, 1] voxels (negative inside), ``occupancy``
        bool (field < 0), and ``stats`` on how many cells the coarse passes decided.
    """
    with clock.stage("upload"):
        dv = upload_views(views, device)
    with clock.stage("prepare"):
        box_near, near, levels = prepare_levels(views, grid, device)
        pyr = build_pyramid(views, dv, levels)
    def carve_and_download(pyr):
        with clock.stage("carve"):
            field_d, occ_d, passes = carve(dv, pyr, grid, check_cancel=clock.check_cancel)
        with clock.stage("download"):
            return field_d.numpy(), occ_d, passes

    field, occ_d, (status, level_offset, level_shape, edge_views) = carve_and_download(pyr)
    occupancy = occ_d.numpy().view(bool)
    if occupancy.any():
        with clock.stage("carve"):
            seen_near = device_occupied_near_depth(occ_d, grid, dv)
        sharper = sharper_levels(views, grid, near, levels, seen_near) if np.isfinite(seen_near).any() else None
        if sharper is not None:
            near, levels = sharper
            # The first carve's field goes before the second is made: two at once at 1024^3 is 8 GB.
            del field, occupancy, occ_d, status, edge_views
            with clock.stage("prepare"):
                pyr = build_pyramid(views, dv, levels)
            field, occ_d, (status, level_offset, level_shape, edge_views) = carve_and_download(pyr)
            occupancy = occ_d.numpy().view(bool)
    del occ_d
    stats = hull_stats(grid, status.numpy()[level_offset[-1]:], edge_views.numpy(), levels)
    return HullField(field=field, occupancy=occupancy, stats=stats, near_depth=methods_near_depth(box_near, near))


def prepare_levels(views: ViewSet, grid: Grid, device: Device):
    """The box's nearest depth per view, the object's (where it can be, searched on ``device``),
    and the coverage levels of detail from the latter."""
    box_near = near = check_box_in_view(views, grid)
    # Levels of detail from where the object can be, not from the box's nearest corner.
    object_near = object_near_depth(views, grid, device)
    near = np.where(np.isfinite(object_near) & (object_near > near), object_near, near)
    return box_near, near, coverage_levels(views, grid, near)


def sharper_levels(views: ViewSet, grid: Grid, near: np.ndarray, levels: np.ndarray, seen_near: np.ndarray):
    """(near, levels) to carve again with, or None. Where the hull came out (``seen_near``, the
    nearest depth of its blocks) tells the object's depth better than the coarse search could (it
    keeps cells only one view sees); much finer levels there mean carving again."""
    sharper = coverage_levels(views, grid, np.maximum(near, seen_near))
    if np.any(sharper <= levels - RECARVE_LEVELS):
        return np.maximum(near, seen_near), sharper
    return None


def methods_near_depth(box_near: np.ndarray, near: np.ndarray) -> np.ndarray:
    """The depth the methods size rays and blocks by: the box's, unless the box reaches well past
    the object towards a camera (their tuning, issue 15, was measured so)."""
    return np.where(near > METHODS_NEAR_FACTOR * box_near, near, box_near)


def hull_stats(grid: Grid, finest: np.ndarray, edge_views: np.ndarray, levels: np.ndarray) -> dict:
    """How much the coarse passes decided: ``finest``, the finest cells' status; ``edge_views``,
    per finest cell, the views it still projects into."""
    undecided = finest >= 2
    return counted_hull_stats(grid, int(np.count_nonzero(undecided)),
                              int(np.unpackbits(edge_views[undecided].view(np.uint8), axis=1).sum()), levels)


def counted_hull_stats(grid: Grid, mixed: int, edge_views_sum: int, levels: np.ndarray) -> dict:
    """:func:`hull_stats` from its counts: the undecided finest cells, and the views they still
    project into summed over them."""
    sizes = cell_sizes(grid.shape)
    return {
        "cell_sizes": sizes,
        "finest_cells_mixed": int(mixed),
        "finest_cells": int(np.prod([-(-n // sizes[-1]) for n in grid.shape])),
        "voxels_projected_fraction": float(mixed * (sizes[-1] ** 3) / max(grid.num_voxels, 1)),
        "coverage_levels": levels.tolist(),
        # Views each undecided finest cell still projects into, out of all of them.
        "edge_views_mean": float(edge_views_sum / mixed) if mixed else 0.0,
    }


# ---------------------------------------------------------------- plain reference


_BYTE_SUMS = {2: (np.uint16, np.uint16(0x0101), np.uint16(8)), 4: (np.uint32, np.uint32(0x01010101), np.uint32(24)),
              8: (np.uint64, np.uint64(0x0101010101010101), np.uint64(56))}


def reference_blocks(mask: np.ndarray, level: int) -> np.ndarray:
    """Non-background pixel counts in blocks of 2^(level-1) pixels; pixels past the edge count as unknown."""
    s = 1 << (level - 1)
    h, w = mask.shape
    if s in _BYTE_SUMS and h % s == 0 and w % s == 0 and BACKGROUND == 0:
        # s neighbouring 0/1 bytes read as one integer: a multiply adds them into its top byte.
        wide, ones, shift = _BYTE_SUMS[s]
        across = (np.ascontiguousarray(mask != BACKGROUND).view(wide) * ones) >> shift
        return across.reshape(h // s, s, w // s).sum(axis=1, dtype=np.int32)
    H, W = -(-h // s) * s, -(-w // s) * s
    b = np.ones((H, W), np.uint16)
    b[:h, :w] = mask != BACKGROUND
    while s > 1:  # halving by strided adds beats a reshape-sum over short axes several times
        b = b[0::2, 0::2] + b[1::2, 0::2] + b[0::2, 1::2] + b[1::2, 1::2]
        s //= 2
    return b.astype(np.int32)


def reference_table(blocks: np.ndarray) -> np.ndarray:
    """Summed-area table of block counts, (h + 1) x (w + 1) with a zero first row and column
    (int32, as the kernels keep it: the views' pixels in all are refused past 2^31)."""
    table = np.zeros((blocks.shape[0] + 1, blocks.shape[1] + 1), np.int32)
    inner = table[1:, 1:]
    np.cumsum(blocks, axis=1, dtype=np.int32, out=inner)  # along rows first: a third faster
    np.cumsum(inner, axis=0, out=inner)
    return table


def reference_coverage(mask: np.ndarray, level: int, blocks: np.ndarray | None = None) -> np.ndarray:
    """Coverage texel j: the mean over blocks j and j + 1 per axis (blocks past the edge unknown)."""
    blocks = reference_blocks(mask, level) if blocks is None else blocks
    s = 1 << (level - 1)
    padded = np.pad(blocks, ((0, 1), (0, 1)), constant_values=s * s)
    # float32, as the kernels keep it: sums of integers over a power of two, exact in either.
    return (padded[:-1, :-1] + padded[1:, :-1] + padded[:-1, 1:] + padded[1:, 1:]).astype(np.float32) * np.float32(
        1.0 / (4.0 * s * s))


def reference_level_set(views: ViewSet, grid: Grid, levels: np.ndarray) -> np.ndarray:
    """Numpy twin of ``voxel_level_set`` on every voxel (small grids only)."""

    pts = grid.voxel_centers().reshape(-1, 3)
    P = views.projection_matrices()
    focal = np.sqrt(views.K[:, 0, 0] * views.K[:, 1, 1])
    best = np.full(len(pts), -np.inf)
    seen = np.zeros(len(pts), bool)
    for v in range(len(views)):
        u, y, z, ok = project_points(P[v], pts, z_min=1e-6)
        w, h = views.image_sizes[v]
        ok &= (u >= 0) & (y >= 0) & (u < w) & (y < h)
        cov = reference_coverage(views.masks[v], int(levels[v]))
        s = float(1 << int(levels[v]))
        c = bilinear(cov, u / (s / 2) - 1.0, y / (s / 2) - 1.0)
        f = (0.5 - c) * np.maximum(s * z / (focal[v] * grid.voxel_size), 2.0)
        best = np.where(ok, np.maximum(best, f), best)
        seen |= ok
    best = np.where(seen, best, 1.0)
    return np.clip(best, -1.0, 1.0).reshape(grid.shape).astype(np.float32)



def auto_box(views: ViewSet, *, resolution: int = 48, margin: float = 0.05, device: str = "auto",
             max_rounds: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """A world box around the object, from a coarse visual hull of ``views``.

    The views' own box is the search region. The coarse hull's bounds, padded by ``margin`` of
    their size and a voxel, become the next region until they settle; a hull that touches the
    region's side means the object may reach past it, and the region doubles there.

    Returns
    -------
    (lo, hi) : world corners of an axis-aligned box.

    Raises
    ------
    InputError
        When the silhouettes share no voxel in the region, even grown.
    """
    from .device import resolve_device
    from .grid import make_grid
    from .timing import StageClock

    dev = resolve_device(device)
    corners = views.box_corners()
    lo, hi = corners.min(axis=0), corners.max(axis=0)
    for _ in range(int(max_rounds)):
        region = views.with_box((lo, hi))
        grid = make_grid(region.box_to_world, int(resolution))
        occ = visual_hull(region, grid, dev, StageClock(dev)).occupancy
        # A voxel no view sees is not constrained by any silhouette; only what most views see
        # and keep counts (the space around and behind the cameras would grow the box forever).
        occ &= _views_seeing(region, grid) >= max(2, (len(region) + 1) // 2)
        if not occ.any():
            raise InputError("the silhouettes share no voxel in the box: no box can be found from these views "
                             "(check the masks, or place the box by hand)")
        idx = np.argwhere(occ)
        first, last = idx.min(axis=0), idx.max(axis=0)
        pts = np.array([[x, y, z] for x in (first[0], last[0] + 1) for y in (first[1], last[1] + 1)
                        for z in (first[2], last[2] + 1)], dtype=np.float64)
        world = pts @ grid.grid_to_world[:3, :3].T + grid.grid_to_world[:3, 3]
        new_lo, new_hi = world.min(axis=0), world.max(axis=0)
        pad = margin * (new_hi - new_lo).max() + grid.voxel_size
        new_lo, new_hi = new_lo - pad, new_hi + pad
        # Where the hull reaches the region's side, the object may go on past it: grow that side.
        size = hi - lo
        touch_lo = first == 0
        touch_hi = last == np.array(grid.shape) - 1
        new_lo = np.where(touch_lo, lo - size, new_lo)
        new_hi = np.where(touch_hi, hi + size, new_hi)
        settled = not (touch_lo.any() or touch_hi.any()) and np.abs(np.r_[new_lo - lo, new_hi - hi]).max() < grid.voxel_size
        lo, hi = new_lo, new_hi
        if settled:
            break
    return lo, hi


def _views_seeing(views: ViewSet, grid: Grid) -> np.ndarray:
    """Per voxel, how many views have its centre in front of them and inside their image."""
    return _views_count(views, grid.voxel_centers().reshape(-1, 3), z_min=1e-6).reshape(grid.shape)
