"""The connected pieces of a result, and which views see each one.

A stray piece (a blob the photo-consistency left inside a cavity, a speck of mask noise) is seen
by few views: the rest see the object in front of it, or nothing there. A piece counts as seen
by a view when one of its surface voxels' centres is the nearest surface at its pixel (within a
tolerance) in the depth buffer of the whole result.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .grid import Grid
from .mesh import surface_voxels
from .sampling import project_points
from .viewset import ViewSet


@dataclass
class Pieces:
    labels: np.ndarray  # (nx, ny, nz) int32: 0 outside, 1..count the piece of each voxel
    count: int
    seen_by: np.ndarray  # (count,) views that see each piece
    voxels: np.ndarray  # (count,) voxels in each piece


def find_pieces(occupancy: np.ndarray, grid: Grid, views: ViewSet, depths: list[np.ndarray], *,
                tolerance: float) -> Pieces:
    """The 26-connected pieces of ``occupancy`` and, per piece, the views whose depth buffer
    (``depths``, of the result's own mesh) shows one of its surface voxels within ``tolerance``."""
    from scipy.ndimage import label

    occ = np.asarray(occupancy, bool)
    labels, count = label(occ, structure=np.ones((3, 3, 3), bool))
    labels = labels.astype(np.int32)
    voxels = np.bincount(labels.ravel(), minlength=count + 1)[1:]
    seen_by = np.zeros(count, np.int64)
    if count == 0:
        return Pieces(labels=labels, count=0, seen_by=seen_by, voxels=voxels)
    idx = surface_voxels(occ)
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
    return Pieces(labels=labels, count=int(count), seen_by=seen_by, voxels=voxels)


def stray_pieces(pieces: Pieces, num_views: int) -> np.ndarray:
    """Labels of the pieces fewer than half the views see; the most-seen piece is never one."""
    stray = np.flatnonzero(2 * pieces.seen_by < num_views) + 1
    if len(stray) == pieces.count and pieces.count:
        best = int(np.lexsort((pieces.voxels, pieces.seen_by))[-1]) + 1
        stray = stray[stray != best]
    return stray
