"""The connected pieces of a result, and which views see each one.

A stray piece (a blob the photo-consistency left inside a cavity, a speck of mask noise) is seen
by few views: the rest see the object in front of it, or nothing there. A piece counts as seen
by a view when one of its surface voxels' centres is the nearest surface at its pixel (within a
tolerance) in the depth buffer of the whole result. A speck is a piece that fits in 2x2x2 voxels:
finer than the grid resolves, and next to the body it passes that tolerance in every view that
sees the body (a lone voxel Space Carving kept beside the NeRF lego at 64^3 was "seen" by more
than half its views).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from .device import Device, warp, warp_mat44
from .grid import Grid
from .mesh import surface_voxels
from .resident import upload_views
from .sampling import project_points
from .viewset import ViewSet


@dataclass
class Pieces:
    labels: np.ndarray  # (nx, ny, nz) int32: 0 outside, 1..count the piece of each voxel
    count: int
    seen_by: np.ndarray | None  # (count,) views that see each piece; None for one piece (none to tell apart)
    voxels: np.ndarray  # (count,) voxels in each piece
    extent: np.ndarray | None = None  # (count, 3) each piece's bounding box, in voxels
    corner: np.ndarray | None = None  # (count, 3) the box's lowest voxel
    # The labels where the kernels left them (None: on the host only), for the views' question.
    device_labels: object | None = field(default=None, repr=False, compare=False)


def find_pieces(occupancy: np.ndarray, grid: Grid, views: ViewSet, depths, *, tolerance: float,
                device: Device | None = None) -> Pieces:
    """The 26-connected pieces of ``occupancy`` and, per piece, the views whose depth buffer
    (``depths``, of the result's own mesh) shows one of its surface voxels within ``tolerance``:
    :func:`label_pieces`, then :func:`views_seeing`.

    ``device``: where the kernels label the pieces and ask the views, ``depths`` then being the
    flat device depth of :func:`volrecon.mesh.depth_buffers`; None: scipy's label and numpy on
    the host, from the per-view (H, W) buffers (the plain reference, and the CPU's path: 3 s of a
    Space Carving run's host time at 368^3, where the kernels take milliseconds on a GPU)."""
    found = label_pieces(occupancy, device=device)
    return views_seeing(found, grid, views, depths, tolerance=tolerance, device=device)


def label_pieces(occupancy: np.ndarray, *, device: Device | None = None) -> Pieces:
    """The 26-connected pieces of ``occupancy``, their sizes and boxes; the views not asked yet
    (``seen_by`` None). ``device``: where the kernels label them (None: scipy's label)."""
    occ = np.asarray(occupancy, bool)
    if device is not None:
        return _label_pieces_on(occ, device)
    from scipy.ndimage import find_objects, label

    labels, count = label(occ, structure=np.ones((3, 3, 3), bool))
    labels = labels.astype(np.int32, copy=False)  # label gives int32 already: no second 4 GB at 1024^3
    voxels = _label_counts(labels, count)
    boxes = find_objects(labels)
    extent = np.array([[s.stop - s.start for s in box] for box in boxes], np.int64).reshape(-1, 3)
    corner = np.array([[s.start for s in box] for box in boxes], np.int64).reshape(-1, 3)
    return Pieces(labels=labels, count=int(count), seen_by=None, voxels=voxels, extent=extent, corner=corner)


def views_seeing(found: Pieces, grid: Grid, views: ViewSet, depths, *, tolerance: float,
                 device: Device | None = None) -> Pieces:
    """``found`` with ``seen_by``: per piece, the views whose depth buffer shows one of its
    surface voxels within ``tolerance`` (None for one piece or none: the main piece is never
    dropped, so the views need not be asked). ``device`` and ``depths`` as :func:`find_pieces`'s."""
    if found.count <= 1:
        return found
    if device is not None:
        return replace(found, seen_by=_seen_by_on(found, grid, views, depths, float(tolerance), device))
    labels, count = found.labels, found.count
    seen_by = np.zeros(count, np.int64)
    idx = surface_voxels(labels > 0)
    piece = labels[tuple(idx.T)]
    centres = grid.voxel_centers(idx)
    for v, P in enumerate(views.projection_matrices()):
        u, y, z, front = project_points(P, centres, z_min=0.0)
        h, w = depths[v].shape
        inside = front & (u >= 0) & (y >= 0) & (u < w) & (y < h)
        ui, yi = u[inside].astype(np.int64), y[inside].astype(np.int64)
        nearest = z[inside] <= depths[v][yi, ui] + tolerance
        seen = np.zeros(count + 1, bool)
        seen[piece[inside][nearest]] = True
        seen_by += seen[1:]
    return replace(found, seen_by=seen_by)


def _label_pieces_on(occ: np.ndarray, device: Device) -> Pieces:
    wp = warp()
    from .kernels import pieces as k

    dev = device.name
    shape, n = occ.shape, occ.size
    occ_d = wp.array(np.ascontiguousarray(occ).view(np.uint8), dtype=wp.uint8, device=dev)
    parent = wp.empty(n, dtype=wp.int32, device=dev)
    # One launch each, on one thread on the CPU: the joins' compare-and-swap must hold across threads.
    wp.launch(k.pieces_start, dim=shape, inputs=[occ_d, parent], device=dev)
    wp.launch(k.pieces_join, dim=shape, inputs=[occ_d, parent], device=dev)
    labels = wp.empty(n, dtype=wp.int32, device=dev)
    wp.launch(k.pieces_roots, dim=n, inputs=[parent, labels], device=dev)
    rank = wp.empty(n, dtype=wp.int32, device=dev)
    wp.utils.array_scan(labels, rank, inclusive=True)
    count = int(rank[n - 1:n].numpy()[0]) if n else 0
    wp.launch(k.pieces_number, dim=n, inputs=[parent, rank, labels], device=dev)
    del parent, rank
    labels = labels.reshape(shape)
    voxels = wp.zeros(max(count, 1), dtype=wp.int64, device=dev)
    lo = wp.full((max(count, 1), 3), np.iinfo(np.int32).max, dtype=wp.int32, device=dev)
    hi = wp.full((max(count, 1), 3), -1, dtype=wp.int32, device=dev)
    wp.launch(k.pieces_tally, dim=shape, inputs=[labels, voxels, lo, hi], device=dev)
    corner = lo.numpy().astype(np.int64)[:count]
    extent = hi.numpy().astype(np.int64)[:count] - corner + 1
    return Pieces(labels=labels.numpy(), count=count, seen_by=None, voxels=voxels.numpy()[:count], extent=extent,
                  corner=corner, device_labels=labels)


def _seen_by_on(found: Pieces, grid: Grid, views: ViewSet, depth, tolerance: float, device: Device) -> np.ndarray:
    wp = warp()
    from .kernels import pieces as k

    dev = device.name
    labels = found.device_labels
    if labels is None:
        labels = wp.array(found.labels, dtype=wp.int32, device=dev)
    seen = wp.zeros((found.count, len(views)), dtype=wp.int32, device=dev)
    wp.launch(k.pieces_seen, dim=found.labels.shape, device=dev,
              inputs=[labels, upload_views(views, device).cameras, len(views), warp_mat44(grid.grid_to_world), depth,
                      tolerance, seen])
    return seen.numpy().sum(axis=1).astype(np.int64)


# Voxels counted per slab of labels: bincount casts its input to int64, a second copy of the
# labels at twice their size (7 GB at 1024^3) if taken whole.
COUNT_SLAB_VOXELS = 1 << 24


def _label_counts(labels: np.ndarray, count: int) -> np.ndarray:
    """(count,) voxels of each label 1..count."""
    flat = labels.reshape(-1)
    counts = np.zeros(count + 1, np.int64)
    for start in range(0, flat.size, COUNT_SLAB_VOXELS):
        counts += np.bincount(flat[start:start + COUNT_SLAB_VOXELS], minlength=count + 1)
    return counts[1:]


def stray_pieces(pieces: Pieces, num_views: int, *, dropped=()) -> np.ndarray:
    """Labels of the pieces fewer than half the views see; the most-seen piece is never one.
    ``dropped``: pieces gone already (the specks, before the mesh was drawn), left out: they are
    neither asked about nor the most seen."""
    if pieces.seen_by is None:
        return np.zeros(0, np.int64)
    pieces = _asked(pieces, dropped)
    return np.setdiff1d(_never_the_main_piece(pieces, np.flatnonzero(2 * pieces.seen_by < num_views) + 1), dropped)


def speck_pieces(pieces: Pieces, *, dropped=()) -> np.ndarray:
    """Labels of the pieces that fit in 2x2x2 voxels; the most-seen piece is never one. Before
    the views are asked (``seen_by`` None), none where every piece is a speck: the views choose
    the one kept. ``dropped`` as :func:`stray_pieces`'s."""
    if pieces.extent is None or pieces.count == 0:
        return np.zeros(0, np.int64)
    specks = np.flatnonzero((pieces.extent <= 2).all(axis=1)) + 1
    if pieces.seen_by is None and len(specks) == pieces.count:
        return np.zeros(0, np.int64)
    return np.setdiff1d(_never_the_main_piece(_asked(pieces, dropped), specks), dropped)


def pieces_to_drop(pieces: Pieces, num_views: int, *, dropped=()) -> np.ndarray:
    """Labels of the stray pieces and the specks; the most-seen piece is never one. ``dropped``
    as :func:`stray_pieces`'s."""
    pieces = _asked(pieces, dropped)
    flagged = np.union1d(np.union1d(stray_pieces(pieces, num_views), speck_pieces(pieces)), dropped)
    return np.setdiff1d(_never_the_main_piece(pieces, flagged), dropped)


def _asked(pieces: Pieces, dropped) -> Pieces:
    """``pieces`` with the ``dropped`` ones seen by -1 views: below any piece the views were asked about."""
    dropped = np.asarray(dropped, np.int64)
    if len(dropped) == 0 or pieces.seen_by is None:
        return pieces
    seen_by = pieces.seen_by.copy()
    seen_by[dropped - 1] = -1
    return replace(pieces, seen_by=seen_by)


def box_of(found: Pieces, label: int) -> tuple[slice, slice, slice]:
    """The slices of piece ``label``'s bounding box."""
    lo, size = found.corner[label - 1], found.extent[label - 1]
    return tuple(slice(int(a), int(a + n)) for a, n in zip(lo, size))


def _never_the_main_piece(pieces: Pieces, labels: np.ndarray) -> np.ndarray:
    if len(labels) == pieces.count and pieces.count:
        best = int(np.lexsort((pieces.voxels, pieces.seen_by))[-1]) + 1
        labels = labels[labels != best]
    return labels
